"""Typed, validated model parameters (paper Appendices A-D) and their TOML file format.

The file format is one TOML table per group (``[bench]``, ``[remsa]``, ``[quarter_car]``,
``[controller]``, ``[compensation]``, ``[road]``) plus an optional free ``[meta]`` table of
strings. Every value is a plain number in SI units (the unit is in the schema below and in the
comments of the files this module writes), except the PID gains, which act on the lever-angle
error in degrees, as the paper's Appendix C does (see ``docs/model.md``).

Every value is checked when it is read: a number, finite, of the right sign and within
:data:`PLAUSIBLE`, a range no real bench leaves (a k_h of 1e300 N/m^5 is a typing error, and it
would otherwise surface much later as a singular matrix).

Identification writes files in exactly this format, so every command that takes ``--params``
accepts them.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import UserError
from .inputs import bounded, parse_toml, regular_file
from .resources import data_path

#: the REmSA loads of the paper's figures and tables (Fig 6, Fig 8, Table 1) [N*s/m]: the range
#: 0-1.5 kN*s/m a tuning must hold on, and the default load grid of analyse, optimise and campaigns
PAPER_LOADS_N_S_M = (0.0, 500.0, 1000.0, 1500.0)

POSITIVE = "positive"
NONNEG = "non-negative"


def _p(unit: str, doc: str, check: str = POSITIVE) -> Any:
    return field(metadata={"unit": unit, "doc": doc, "check": check})


@dataclass(frozen=True)
class BenchParams:
    """Appendix A: electro-hydrostatic test bench (plus seal friction, which the paper omits)."""

    K_in: float = _p("N*m/A", "input-motor torque constant (eq 13)")
    i_sat: float = _p("A", "input-motor current saturation (eq 13)")
    J_theta: float = _p("kg*m^2", "motor-pump inertia (eq 1)")
    c_theta: float = _p("N*m*s/rad", "pump viscous damping (eq 1)", NONNEG)
    D_p: float = _p("m^3/rad", "pump displacement (eqs 1-3)")
    A_p: float = _p("m^2", "piston area (eqs 1-3)")
    c_h: float = _p("N*s/m^5", "fluid viscous damping (eqs 1-3); > 0: G_p's zero k_h/c_h is its inverse's pole")
    k_h: float = _p("N/m^5", "fluid stiffness (eq 2)")
    m_p: float = _p("kg", "piston mass (eq 3)")
    c_p: float = _p("N*s/m", "piston viscous damping (eq 3)", NONNEG)
    F_c: float = _p("N", "Coulomb seal friction on the piston (not in the paper; 0 = off)", NONNEG)
    v_c: float = _p("m/s", "speed below which the Coulomb friction is smoothed (tanh)")
    tau_drive: float = field(
        default=0.0,
        metadata={"unit": "s", "check": NONNEG, "doc": "drive current-loop lag, first order (not in the paper; 0 = none; optional key)"},
    )
    C_l: float = field(
        default=0.0,
        metadata={
            "unit": "m^3/(s*Pa)",
            "check": NONNEG,
            "doc": "internal leakage across the pump, a flow C_l p_h from line A to B (eq 2; not in the paper; "
            "0 = none; 1 L/(min*bar) = 1.667e-10; optional key)",
        },
    )


@dataclass(frozen=True)
class RemsaParams:
    """Appendix B: the REmSA and its lever."""

    l_r: float = _p("m", "lever length (eqs 8, 10-12)")
    tau_r: float = _p("1", "gearbox transmission ratio (eqs 8, 10)")
    K_r: float = _p("N*m/A", "REmSA motor torque constant (eq 9)")
    m_eq: float = _p("kg", "REmSA equivalent mass J_eq/(tau_r*l_r)^2 (eq 10)", NONNEG)
    c_eq: float = _p("N*s/m", "REmSA equivalent viscous damping (eq 10)", NONNEG)


@dataclass(frozen=True)
class QuarterCarParams:
    """Appendix B: quarter-car model, eqs (4)-(7)."""

    m_s: float = _p("kg", "sprung mass")
    m_u: float = _p("kg", "unsprung mass")
    k_s: float = _p("N/m", "suspension spring stiffness")
    k_u: float = _p("N/m", "tyre stiffness")
    c_s: float = _p("N*s/m", "passive suspension damping", NONNEG)
    c_u: float = _p("N*s/m", "tyre damping", NONNEG)


@dataclass(frozen=True)
class ControllerParams:
    """Appendix C: position PID on the lever angle. Gains act on the error in DEGREES."""

    P: float = _p("A/deg", "proportional gain", NONNEG)
    I: float = _p("A/(deg*s)", "integral gain", NONNEG)  # noqa: E741 (the paper's P, I, D)
    D: float = _p("A*s/deg", "derivative gain", NONNEG)
    N: float = _p("1/s", "derivative filter coefficient")
    Ts: float = _p("s", "controller sample time")
    K_aw: float = _p("1/s", "anti-windup back-calculation gain (not in the paper)", NONNEG)


@dataclass(frozen=True)
class CompensationParams:
    """Appendix D: desired model G_d (eq 16), and the load at which G_p (eq 15) is built."""

    k2: float = _p("rad^4/s^4", "G_d gain (eq 16)")
    p3: float = _p("rad/s", "G_d real pole (eq 16)")
    p4: float = _p("rad/s", "G_d real pole (eq 16)")
    a3: float = _p("rad/s", "G_d complex pair, s^1 coefficient (eq 16)")
    a4: float = _p("rad^2/s^2", "G_d complex pair, s^0 coefficient (eq 16)")
    gp_cem: float = _p("N*s/m", "REmSA damping c_em at which G_p is derived from the model", NONNEG)
    gp_scheduled: float = field(
        default=0.0,
        metadata={
            "unit": "1",
            "check": NONNEG,
            "doc": "1: the MF step derives G_p at the c_em it receives each tick (one build, every load); "
            "0: at gp_cem (the paper's fixed G_p; optional key)",
        },
    )
    friction_ff_form: float = field(
        default=0.0,
        metadata={
            "unit": "1",
            "check": NONNEG,
            "doc": "MF's seal-friction feed-forward: 0 slew-limited estimate, 1 smoothing scheduled on the desired "
            "acceleration (docs/limits.md; optional key)",
        },
    )
    preview_lead_s: float = field(
        default=0.001,
        metadata={
            "unit": "s",
            "check": NONNEG,
            "doc": "mode preview: how far ahead the predicted stroke reference feeds MF (optional key)",
        },
    )
    preview_lq_rho: float = field(
        default=1e-8,
        metadata={
            "unit": "deg^2/A^2",
            "check": POSITIVE,
            "doc": "mode preview_lq: weight of the current against the angle error in the LQ preview cost (optional key)",
        },
    )
    dist_observer: float = field(
        default=0.0,
        metadata={
            "unit": "1",
            "check": NONNEG,
            "switch": True,
            "doc": "mode preview: 1 cancels the disturbance force a Kalman filter estimates from the angle and the "
            "load cell (models.observer); 0 off (optional key)",
        },
    )
    dist_observer_noise_N_sqrt_s: float = field(
        default=30.0,
        metadata={
            "unit": "N/sqrt(s)",
            "check": POSITIVE,
            "doc": "mode preview's disturbance observer: intensity of the disturbance force's random walk, its "
            "process noise (higher: faster, noisier estimate; optional key)",
        },
    )


@dataclass(frozen=True)
class RoadParams:
    """ISO 8608 road model constants (eq 14, dimensionally consistent form)."""

    n0: float = _p("cycles/m", "reference spatial frequency")
    n_min: float = _p("cycles/m", "low cut-off spatial frequency (omega_0 = 2*pi*n_min*v)")


def _t(default: float, unit: str, doc: str, check: str = NONNEG) -> Any:
    return field(default=default, metadata={"unit": unit, "doc": doc, "check": check})


@dataclass(frozen=True)
class TwinParams:
    """Digital-twin extras (optional [twin] table of a truth file): what a real rig adds.

    The file's k_h and c_h hold at ``ref_temp_C``; at ``oil_temp_C`` the twin uses
    k_h (1 + k_h_per_K dT) and c_h exp(-c_h_per_K dT) (hot oil: stiffer, less damped circuit,
    as the paper observes in section III-A).

    The keys after ``precharge_bar`` switch on structural variants of the twin's plant that the
    model does not have (each 0 = off; docs/twin-variants.md); ``twin.effective_params`` checks
    them against the rest of the file (breakaway >= F_c, a whole tick, a current loop the twin can
    integrate). The last, ``leakage_L_min_bar``, is not one: it is the truth's pump leakage in the
    lab's unit, which the twin adds to the model's own leakage term [bench] C_l (eq 2).
    """

    oil_temp_C: float = _t(40.0, "degC", "oil temperature during the test", "any")
    ref_temp_C: float = _t(40.0, "degC", "temperature at which [bench] k_h and c_h hold", "any")
    k_h_per_K: float = _t(0.008, "1/K", "relative change of k_h per kelvin", "any")
    c_h_per_K: float = _t(0.03, "1/K", "viscosity exponent of c_h per kelvin", "any")
    precharge_bar: float = _t(18.0, "bar", "static pre-charge pressure of both lines")
    # structural variants: plant features the model does not have (0 = off; docs/twin-variants.md)
    breakaway_force_N: float = _t(0.0, "N", "static (breakaway) seal friction, >= [bench] F_c: Stribeck friction with stiction (0 = off)")
    stribeck_velocity_m_s: float = _t(0.001, "m/s", "Stribeck velocity: the friction falls from breakaway to F_c over it")
    sensor_latency_ticks: float = _t(0.0, "ticks", "sensor latency: the readings are this many controller ticks old (0 or 1)")
    current_loop_hz: float = _t(0.0, "Hz", "drive current loop as second order of this natural frequency, replacing tau_drive (0 = off)")
    current_loop_damping: float = _t(0.7, "1", "damping ratio of the second-order current loop")
    backlash_deg: float = _t(0.0, "deg", "play between the lever and its angle sensor: a dead zone of this width (0 = off)")
    # not a structural variant: the truth's leakage, added to the model's own term [bench] C_l (eq 2)
    leakage_L_min_bar: float = _t(
        0.0, "L/(min*bar)", "the truth's internal leakage across the pump, per bar of p_h, added to [bench] C_l (0 = off)"
    )


@dataclass(frozen=True)
class SensorParams:
    """Sensors of the rig: noise (std) and quantisation step of what the real-time side reads.

    Optional [sensors] table; its defaults are a typical rig's. The twin draws its sensor noise
    from it, and simulate, optimise, capability and run's predictions assume it by default.
    """

    angle_noise_deg: float = _t(0.002, "deg", "lever-angle sensor noise (std)")
    angle_lsb_deg: float = _t(0.0005, "deg", "lever-angle quantisation step (0 = none)")
    force_noise_N: float = _t(2.0, "N", "load-cell noise (std)")
    force_lsb_N: float = _t(0.5, "N", "load-cell quantisation step (0 = none)")
    pressure_noise_bar: float = _t(0.05, "bar", "line-pressure sensor noise (std)")
    pressure_lsb_bar: float = _t(0.01, "bar", "line-pressure quantisation step (0 = none)")

    @property
    def angle_std_deg(self) -> float:
        """Effective white-noise std of the angle reading: noise and quantisation (lsb/sqrt 12)."""
        return math.hypot(self.angle_noise_deg, self.angle_lsb_deg / math.sqrt(12))

    @property
    def force_std_N(self) -> float:
        """Effective white-noise std of the load-cell reading: noise and quantisation."""
        return math.hypot(self.force_noise_N, self.force_lsb_N / math.sqrt(12))

    def scaled(self, factor: float) -> SensorParams:
        return SensorParams(**{f.name: getattr(self, f.name) * factor for f in dataclasses.fields(self)})

    def as_dict(self) -> dict[str, float]:
        return {**dataclasses.asdict(self), "angle_std_deg": self.angle_std_deg, "force_std_N": self.force_std_N}


def drive_cmd_range_A() -> float:
    """The largest current magnitude the DRIVE_CMD frame carries (data/remsa_rig.dbc:
    DRV_Current's range, the smaller of its two ends): no drive rating can be above it."""
    from .can_frames import database

    sig = database().get_message_by_name("DRIVE_CMD").get_signal_by_name("DRV_Current")
    assert sig.minimum is not None and sig.maximum is not None, "the DBC gives DRIVE_CMD.DRV_Current no range"
    return float(min(-sig.minimum, sig.maximum))


@dataclass(frozen=True)
class DriveParams:
    """The input-motor drive on the bench (optional [drive] table): what the hardware can carry.

    ``i_rated`` is the drive's current rating, stated once, here (data/nominal.toml says 70 A); a
    file without it gets what DRIVE_CMD carries (the DBC's range). On the bus (run, sweep,
    campaign, codegen: ``rig.safety.Limits``) it must be within that range, i_sat must not exceed
    it, and the watchdog's current limit is bounded by it. (Checked there, not when a file is
    read: reading the DBC imports cantools and python-can, seconds that a parameter file need not
    cost.) Simulation alone may raise i_sat beyond it (an ideal,
    unlimited drive for linear studies).
    """

    i_rated: float = field(
        default_factory=drive_cmd_range_A,
        metadata={"unit": "A", "check": POSITIVE, "doc": "the drive's current rating (at most the DBC's DRIVE_CMD range)"},
    )


#: plausible magnitudes per key [SI, as the schema]: generous (about 1e-3 to 1e3 times the
#: paper's value), they exist to refuse typing errors and overflow, not to second-guess a bench.
PLAUSIBLE: dict[str, tuple[float, float]] = {
    "K_in": (1e-3, 1e3),
    "i_sat": (1e-2, 1e12),  # a huge i_sat lifts the drive limit (linear analysis)
    "J_theta": (1e-5, 1e2),
    "c_theta": (0.0, 1e3),
    "D_p": (1e-9, 1e-3),
    "A_p": (1e-7, 1e-1),
    "c_h": (1e6, 1e15),
    "k_h": (1e9, 1e17),
    "m_p": (1e-3, 1e4),
    "c_p": (0.0, 1e7),
    "F_c": (0.0, 1e5),
    "v_c": (1e-6, 1.0),
    "tau_drive": (0.0, 0.1),
    "C_l": (0.0, 1e-8),  # 60 L/(min*bar): a pump that leaks its whole displacement at a few bar
    "l_r": (1e-3, 10.0),
    "tau_r": (1e-4, 1e2),
    "K_r": (1e-5, 1e2),
    "m_eq": (0.0, 1e4),
    "c_eq": (0.0, 1e7),
    "m_s": (1.0, 1e5),
    "m_u": (0.1, 1e4),
    "k_s": (1.0, 1e8),
    "k_u": (1.0, 1e9),
    "c_s": (0.0, 1e7),
    "c_u": (0.0, 1e7),
    "P": (0.0, 1e4),
    "I": (0.0, 1e6),
    "D": (0.0, 1e3),
    "N": (1e-3, 1e7),
    "Ts": (1e-7, 0.1),
    "K_aw": (0.0, 1e7),
    "k2": (1e-6, 1e30),
    "p3": (1e-3, 1e8),
    "p4": (1e-3, 1e8),
    "a3": (1e-3, 1e8),
    "a4": (1e-6, 1e16),
    "gp_cem": (0.0, 1e6),
    "gp_scheduled": (0.0, 1.0),
    "friction_ff_form": (0.0, 1.0),
    "preview_lead_s": (0.0, 0.1),
    "preview_lq_rho": (1e-16, 1e6),
    "dist_observer": (0.0, 1.0),
    "dist_observer_noise_N_sqrt_s": (1e-3, 1e7),
    "n0": (1e-3, 10.0),
    "n_min": (1e-5, 10.0),
    "oil_temp_C": (-60.0, 250.0),
    "ref_temp_C": (-60.0, 250.0),
    "k_h_per_K": (-1.0, 1.0),
    "c_h_per_K": (-1.0, 1.0),
    "angle_noise_deg": (0.0, 10.0),
    "angle_lsb_deg": (0.0, 10.0),
    "force_noise_N": (0.0, 1e5),
    "force_lsb_N": (0.0, 1e5),
    "pressure_noise_bar": (0.0, 100.0),
    "pressure_lsb_bar": (0.0, 100.0),
    "precharge_bar": (0.0, 1e3),
    "breakaway_force_N": (0.0, 1e5),
    "stribeck_velocity_m_s": (1e-6, 1.0),
    "sensor_latency_ticks": (0.0, 1.0),
    "current_loop_hz": (0.0, 1e5),
    "current_loop_damping": (0.01, 10.0),
    "backlash_deg": (0.0, 1.0),
    "leakage_L_min_bar": (0.0, 10.0),
    "i_rated": (1e-2, 1e4),  # and at most the DBC's DRIVE_CMD range (checked on the bus: rig.safety.Limits)
}


GROUPS: dict[str, type] = {
    "bench": BenchParams,
    "remsa": RemsaParams,
    "quarter_car": QuarterCarParams,
    "controller": ControllerParams,
    "compensation": CompensationParams,
    "road": RoadParams,
}


OPTIONAL_GROUPS: dict[str, type] = {"twin": TwinParams}
#: tables that may be left out of a file and then take their defaults (always present in Params)
DEFAULTED_GROUPS: dict[str, type] = {"sensors": SensorParams, "drive": DriveParams}
#: keys that moved to another table: a file that still has them is told where they are now
MOVED = {f"twin.{f.name}": "sensors" for f in dataclasses.fields(SensorParams)}


def _fields(group: str):
    return dataclasses.fields(GROUPS.get(group) or OPTIONAL_GROUPS.get(group) or DEFAULTED_GROUPS[group])


def _required(f) -> bool:
    return f.default is dataclasses.MISSING


@dataclass(frozen=True)
class Params:
    """All model parameters. ``vector()`` / ``names()`` give the flat order the models use."""

    bench: BenchParams
    remsa: RemsaParams
    quarter_car: QuarterCarParams
    controller: ControllerParams
    compensation: CompensationParams
    road: RoadParams
    twin: TwinParams | None = None
    sensors: SensorParams = field(default_factory=SensorParams)
    drive: DriveParams = field(default_factory=DriveParams)
    meta: Mapping[str, str] = field(default_factory=dict)
    source: str = "<built-in>"

    @staticmethod
    def names() -> list[str]:
        """Flat parameter names, in vector order (group order, then field order)."""
        return [f.name for cls in GROUPS.values() for f in dataclasses.fields(cls)]

    def vector(self) -> list[float]:
        return [getattr(getattr(self, g), f.name) for g, cls in GROUPS.items() for f in dataclasses.fields(cls)]

    def as_dict(self) -> dict[str, float]:
        return dict(zip(self.names(), self.vector()))

    def replace(self, _where: str | None = None, **values: float) -> Params:
        """A copy with some parameters changed, by bare name (``k_h=2e13``). Validated; an error
        names ``_where`` (what asked for the change), by default these parameters' source."""
        return apply_overrides(self, values, where=_where or f"{self.source}, changed by replace()")

    def __getitem__(self, name: str) -> float:
        return self.as_dict()[name]


def param_info() -> dict[str, dict[str, str]]:
    """name -> {group, unit, doc, check}."""
    out = {}
    for g, cls in GROUPS.items():
        for f in dataclasses.fields(cls):
            out[f.name] = {"group": g, **f.metadata}
    return out


def _check_value(group: str, name: str, value: Any, where: str) -> float:
    meta = {f.name: f.metadata for f in _fields(group)}[name]
    u = meta["unit"]
    key = f"{where}: {group}.{name}"
    basic = {
        "type": f"{key} must be a number in {u}, got {{value!r}}",
        "overflow": f"{key} = {{value!r}} is too large to be a number in {u}",
        "finite": f"{key} must be finite, got {{value!r}}",
    }
    if meta["check"] in (POSITIVE, NONNEG):
        rel = ">" if meta["check"] == POSITIVE else ">="
        sign = f"{key} = {{value!r}} is not physical: it must be {rel} 0 {u}"
        bounded(where, value, 0.0, low_open=meta["check"] == POSITIVE, say={**basic, "*": sign})
    lo, hi = PLAUSIBLE[name]
    if meta.get("switch"):  # an on/off field: a value between would be read as one of the two, silently
        bounded(where, value, lo, hi, integer=True, say={**basic, "*": f"{key} = {{value!r}} is a switch: it must be 0 (off) or 1 (on)"})
    return bounded(where, value, lo, hi, u, say={**basic, "*": f"{key} = {{value!r}} is implausible: expected {{lo:g}} to {{hi:g}} {u}"})


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        text = regular_file(path, "parameter file").read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: cannot read parameter file ({exc})") from None
    try:
        return parse_toml(text, str(path))
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{path}: not valid TOML ({exc})") from None


def _parse_tables(data: Mapping[str, Any], where: str, partial: bool) -> tuple[dict[str, dict[str, float]], dict[str, str]]:
    tables: dict[str, dict[str, float]] = {}
    meta: dict[str, str] = {}
    for key, val in data.items():
        if key == "meta":
            if not isinstance(val, dict):
                raise UserError(f"{where}: [meta] must be a table")
            meta = {str(k): str(v) for k, v in val.items()}
            continue
        if key not in GROUPS and key not in OPTIONAL_GROUPS and key not in DEFAULTED_GROUPS:
            raise UserError(
                f"{where}: unknown key '{key}' (known tables: {', '.join([*GROUPS, *OPTIONAL_GROUPS, *DEFAULTED_GROUPS])}, meta)"
            )
        if not isinstance(val, dict):
            raise UserError(f"{where}: '{key}' must be a table [{key}]")
        known = [f.name for f in _fields(key)]
        tables[key] = {}
        for name, v in val.items():
            if name not in known:
                moved = MOVED.get(f"{key}.{name}")
                hint = f" (it is now in the [{moved}] table)" if moved else ""
                raise UserError(f"{where}: unknown key '{key}.{name}'{hint}")
            tables[key][name] = _check_value(key, name, v, where)
    if not partial:
        for g, cls in GROUPS.items():
            for f in dataclasses.fields(cls):
                if f.name not in tables.get(g, {}) and _required(f):
                    raise UserError(f"{where}: missing key '{g}.{f.name}' ({f.metadata['unit']}, {f.metadata['doc']})")
    return tables, meta


def _build(tables: Mapping[str, Mapping[str, float]], meta: Mapping[str, str], source: str) -> Params:
    groups = {g: cls(**tables[g]) for g, cls in GROUPS.items()}
    opt = {g: cls(**tables[g]) for g, cls in OPTIONAL_GROUPS.items() if tables.get(g) is not None}
    dflt = {g: cls(**tables.get(g, {})) for g, cls in DEFAULTED_GROUPS.items()}
    return Params(**groups, **opt, **dflt, meta=dict(meta), source=source)


def params_from_tables(data: Mapping[str, Any], where: str, source: str) -> Params:
    """A complete parameter set from nested tables (a parsed parameter file, or the model a tuning
    carries), checked exactly as a file is."""
    tables, meta = _parse_tables(data, where, partial=False)
    return _build(tables, meta, source)


def params_tables(params: Params) -> dict[str, Any]:
    """``params`` as the nested tables of its file (the inverse of :func:`params_from_tables`)."""
    return tomllib.loads(dumps_params(params))


def load_params(path: str | Path) -> Params:
    """Load a complete parameter file. Any defect raises UserError naming the key and the file."""
    path = Path(path)
    tables, meta = _parse_tables(_read_toml(path), str(path), partial=False)
    return _build(tables, meta, str(path))


def nominal_path() -> Path:
    return data_path("nominal.toml")


def nominal() -> Params:
    """The paper's nominal parameters, data/nominal.toml."""
    return load_params(nominal_path())


def _lookup(name: str, where: str) -> tuple[str, str]:
    if "." in name:
        g, n = name.split(".", 1)
        if (g in GROUPS or g in OPTIONAL_GROUPS or g in DEFAULTED_GROUPS) and n in [f.name for f in _fields(g)]:
            return g, n
        raise UserError(f"{where}: unknown parameter '{name}'", where)
    hits = [(g, f.name) for g, cls in GROUPS.items() for f in dataclasses.fields(cls) if f.name == name]
    if not hits:
        raise UserError(f"{where}: unknown parameter '{name}'", where)
    return hits[0]


def apply_overrides(params: Params, values: Mapping[str, Any], where: str) -> Params:
    """Return params with ``values`` (bare or dotted names) replaced, each one validated."""
    tables = {g: dataclasses.asdict(getattr(params, g)) for g in (*GROUPS, *DEFAULTED_GROUPS)}
    for g in OPTIONAL_GROUPS:
        if getattr(params, g) is not None:
            tables[g] = dataclasses.asdict(getattr(params, g))
    for name, v in values.items():
        g, n = _lookup(name, where)
        tables.setdefault(g, {})[n] = _check_value(g, n, v, where)
    return _build(tables, params.meta, params.source)


def apply_override_file(params: Params, path: str | Path) -> Params:
    """Overlay a partial parameter file (any subset of keys) on ``params``."""
    path = Path(path)
    tables, meta = _parse_tables(_read_toml(path), str(path), partial=True)
    flat = {f"{g}.{n}": v for g, t in tables.items() for n, v in t.items()}
    out = apply_overrides(params, flat, str(path))
    return dataclasses.replace(out, meta={**params.meta, **meta}, source=f"{params.source} + {path}")


def parse_set(items: Iterable[str]) -> dict[str, float]:
    """Parse ``name=value`` items into a dict of floats (validated later)."""
    out: dict[str, float] = {}
    for item in items:
        if "=" not in item:
            raise UserError(f"sets {item}: expected name=value, for example k_h=2e13", "sets")
        name, raw = item.split("=", 1)
        try:
            out[name.strip()] = float(raw)
        except ValueError:
            raise UserError(f"sets {item}: '{raw}' is not a number", "sets") from None
    return out


def resolve(params_file: str | Path | None = None, override_files: Iterable[str | Path] = (), sets: Iterable[str] = ()) -> Params:
    """Nominal (or ``params_file``), then each override file, then each ``--set``, in that order."""
    p = load_params(params_file) if params_file else nominal()
    for f in override_files:
        p = apply_override_file(p, f)
    s = parse_set(sets)
    if s:
        p = apply_overrides(p, s, "sets")
    return p


def _fmt(v: float) -> str:
    return repr(float(v))


def dumps_params(params: Params, meta: Mapping[str, str] | None = None) -> str:
    """Serialise to the TOML format that load_params reads, with units as comments."""
    lines = ["# remsa-tune parameter file: SI units (PID gains act on degrees, see [controller])."]
    m = dict(params.meta)
    if meta:
        m.update(meta)
    if m:
        lines += ["", "[meta]"]
        for k, v in m.items():
            lines.append(f"{_toml_str(str(k))} = {_toml_str(str(v))}")
    for g, cls in {**GROUPS, **DEFAULTED_GROUPS, **OPTIONAL_GROUPS}.items():
        grp = getattr(params, g)
        if grp is None:
            continue
        lines += ["", f"[{g}]  # {(cls.__doc__ or '').strip().splitlines()[0]}"]
        for f in dataclasses.fields(cls):
            lines.append(f"{f.name} = {_fmt(getattr(grp, f.name))}  # [{f.metadata['unit']}] {f.metadata['doc']}")
    return "\n".join(lines) + "\n"


def _toml_str(s: str) -> str:
    """A TOML basic string: quotes, backslashes and every control character escaped."""
    out = []
    for ch in s:
        if ch in ('"', "\\"):
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def write_params(params: Params, path: str | Path, meta: Mapping[str, str] | None = None, force: bool = False) -> Path:
    """Write a parameter file. Refuses to overwrite an existing file unless ``force``."""
    path = Path(path)
    if path.exists() and not force:
        raise UserError(f"{path}: exists; set force to overwrite it", "force")
    from .reports.output import write_text

    return write_text(path, dumps_params(params, meta), force=True)
