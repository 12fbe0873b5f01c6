"""A controller tuning: everything needed to rebuild the real-time controller (tuning.json).

It holds the PID gains, the desired model G_d, where G_p comes from (the model parameters it
is derived from and the load c_em it is built at, or "scheduled": built at the commanded c_em
of each test), the scenario set and objective it was optimised for, and the figures achieved.
``simulate --tuning``, ``analyse --tuning`` and code generation read it.

A tuning separates the two parameter sets of a HiL test: the PLANT (the bench that is really
there: nominal, identified or a twin's truth) and the MODEL the compensation is derived from.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import UserError
from .inputs import bounded, parse_json, regular_file
from .params import GROUPS, Params, params_from_tables, params_tables
from .reports.output import to_json, write_text
from .scenario import Scenario

FORMAT = "remsa-tune tuning 2"
FORMATS = ("remsa-tune tuning 1", FORMAT)  # 1: carries only G_p's bench and remsa parameters, not the whole model
PID_KEYS = ("P", "I", "D", "N", "K_aw")
GD_KEYS = ("k2", "p3", "p4", "a3", "a4")
MODEL_GROUPS = ("bench", "remsa")
#: model keys added after tunings were written, with the value every earlier tuning had: a tuning
#: leaves them out of its file, and so of its digest, at that value (a tuning written before them,
#: or a build of it, keeps its digest; reading the file gives them that value again)
LATE_MODEL_KEYS = {"C_l": 0.0}


def _without_late_defaults(values: dict) -> dict:
    return {k: v for k, v in values.items() if not (k in LATE_MODEL_KEYS and v == LATE_MODEL_KEYS[k])}


_FIELD_DEFAULTS = {f.name: f.default for f in dataclasses.fields(GROUPS["compensation"])}
#: the [compensation] settings of a mode's step that the tuning carries and its step follows, whatever
#: plant file it is run with (the tuning's digest covers them): MF's friction feed-forward form, the
#: preview's lead, preview_lq's weight, and the disturbance observer's switch and process noise
CARRIED_SETTINGS = ("friction_ff_form", "preview_lead_s", "preview_lq_rho", "dist_observer", "dist_observer_noise_N_sqrt_s")


@dataclass(frozen=True)
class Tuning:
    compensation: str
    pid: dict
    gd: dict
    gp_cem: float
    scheduled: bool
    model: dict  # bench + remsa parameters G_p is derived from
    model_source: str = ""
    #: statistical linearisation of the model's seal friction: c_em [N*s/m] -> equivalent viscous
    #: damping sqrt(2/pi) F_c / sigma_v [N*s/m] added to c_p when G_p is derived (empty: none)
    friction_damping: dict = field(default_factory=dict)
    scenarios: dict = field(default_factory=dict)
    objective: dict = field(default_factory=dict)
    achieved: dict = field(default_factory=dict)
    baseline: dict = field(default_factory=dict)
    #: the whole parameter set the tuning was made on, as the nested tables of its file: the model
    #: the controller carries (codegen, run, simulate and the gate use it unless told the plant
    #: differs). Empty for a format-1 tuning, which carried only ``model``.
    carried: dict = field(default_factory=dict)
    #: hand trims applied since optimise (``remsa_tune.trim``): what changed, who, when; not in the digest
    history: list = field(default_factory=list)
    #: the limits the tuning was made under, which the deployment gate holds its build to (in the
    #: digest): ``peak_command_max_fraction`` (of i_sat), ``peak_command_max_A`` (at the model's
    #: i_sat, for the reader), ``saturated_max_pct``. Empty: a tuning made before they existed
    limits: dict = field(default_factory=dict)

    @staticmethod
    def from_params(params: Params, compensation: str = "mf", scheduled: bool = False) -> Tuning:
        """The tuning a parameter file describes (the paper's, for the nominal file)."""
        d = params.as_dict()
        model = {k: d[k] for g in MODEL_GROUPS for k in (f.name for f in dataclasses.fields(GROUPS[g]))}
        return Tuning(
            compensation,
            {k: d[k] for k in PID_KEYS},
            {k: d[k] for k in GD_KEYS},
            params.compensation.gp_cem,
            scheduled,
            model,
            params.source,
            carried=params_tables(params),
        )

    def carried_params(self) -> Params | None:
        """The model this tuning carries (its whole parameter set), or None for a format-1 tuning."""
        if not self.carried:
            return None
        return params_from_tables(self.carried, f"the model carried by tuning {self.digest()}", self.model_source)

    def params_for(self, given: Params | None = None, plant_differs: bool = False) -> Params:
        """The parameters a command uses with this tuning: the model it carries, unless ``given``.

        A ``given`` set that is not the carried model is refused unless ``plant_differs`` (the user
        states that the plant is not the model the tuning was made on); a format-1 tuning carries no
        whole model and needs ``given``."""
        carried = self.carried_params()
        if carried is None:
            if given is None:
                raise UserError(
                    f"tuning {self.digest()} does not carry its model (a format-1 tuning); pass params, or re-run optimise", "params"
                )
            return given
        if given is None:
            return carried
        if not plant_differs:
            diff = differing_params(carried, given)
            if diff:
                k = diff[0]
                raise UserError(
                    f"params {given.source}: not the model tuning {self.digest()} was made on ({carried.source}): "
                    f"{k} = {given[k]:.6g} there, {carried[k]:.6g} in the tuning"
                    + (f" (and {len(diff) - 1} more)" if len(diff) > 1 else "")
                    + "; leave params out to use the tuning's model, or set plant_differs = True",
                    "params",
                    "plant_differs",
                )
        return given

    def with_values(self, **kw) -> Tuning:
        return dataclasses.replace(self, **kw)

    # --- the two parameter sets -----------------------------------------------------------
    def plant(self, plant: Params) -> Params:
        """The plant with this tuning's controller settings (the real-time target's own)."""
        return plant.replace(
            f"{plant.source} with the tuning's pid, gd and gp.c_em_N_s_m",
            **self.pid,
            **self.gd,
            gp_cem=self.gp_cem,
            gp_scheduled=1.0 if self.scheduled else 0.0,  # a mode that cannot schedule (inverse) does not read it
            **(self.carried_settings if self.carried else {}),
        )

    @property
    def carried_settings(self) -> dict:
        """The compensation's own settings as the tuning was made with them (``CARRIED_SETTINGS`` of
        the model it carries, under its digest; the defaults for a tuning made before they existed):
        the step's friction form, preview lead and weight, and observer follow the tuning, not the
        plant's file."""
        comp = self.carried.get("compensation", {})
        return {k: float(comp[k]) if k in comp else _FIELD_DEFAULTS[k] for k in CARRIED_SETTINGS}

    @property
    def friction_ff_form(self) -> float:
        """The form of MF's friction feed-forward the tuning was made with (``compensation.friction_ff_form``
        of the model it carries, under its digest; 0, slew-limited, for a tuning that carries none)."""
        return self.carried_settings["friction_ff_form"]

    def model_params(self, plant: Params, at_load: float | None = None) -> Params:
        """The model the compensation is designed from: one design for every load. A scheduled MF
        tuning follows the c_em of each tick inside the step (``gp_scheduled``); any other is built
        at gp_cem. The statistical friction linearisation, where the tuning has one, is one value:
        the mean over its loads (a step cannot carry a load table of it).

        ``at_load``: the load of a LINEAR analysis (poles, margins, covariance), which linearises
        at rest. A scheduled step's damping filter then sits at its steady state at that load,
        which is the design at that load (equivalent to 1e-9, ``tests/test_modes.py``)."""
        sched = self.scheduled and self.compensation not in FIXED_LOAD_MODES
        gp_cem = at_load if (sched and at_load is not None) else self.gp_cem
        model = {k: v for k, v in self.model.items() if k not in PLANT_LIMITS}  # the drive's limit is the plant's
        m = self.plant(plant).replace("the tuning's gp.params", **model, gp_cem=gp_cem)
        if self.friction_damping:
            m = m.replace(
                "the tuning's gp.friction_damping_N_s_m added to bench.c_p",
                c_p=m.bench.c_p + float(np.mean(list(self.friction_damping.values()))),
            )
        return m

    def digest(self) -> str:
        return hashlib.sha256(json.dumps(self.as_dict(with_figures=False), sort_keys=True).encode()).hexdigest()[:16]

    # --- file -------------------------------------------------------------------------------
    def as_dict(self, with_figures: bool = True) -> dict:
        d: dict = {
            "format": FORMAT if self.carried else FORMATS[0],
            "compensation": self.compensation,
            "pid": self.pid,
            "gd": self.gd,
            "gp": {
                "c_em_N_s_m": self.gp_cem,
                "scheduled": self.scheduled,
                "source": self.model_source,
                "params": _without_late_defaults(self.model),
                "friction_damping_N_s_m": self.friction_damping,
            },
        }
        if self.carried:  # the whole model; gp.params is its bench and remsa part, for a reader of G_p
            carried = {g: _without_late_defaults(t) if g in MODEL_GROUPS else t for g, t in self.carried.items()}
            d["model"] = {"source": self.model_source, "params": carried}
        if self.limits:  # only when there are: a tuning made without them keeps its digest
            d["limits"] = self.limits
        if with_figures:
            d.update(scenarios=self.scenarios, objective=self.objective, achieved=self.achieved, baseline=self.baseline)
            if self.history:
                d["history"] = self.history
        return d

    def write(self, path: str | Path, force: bool = False) -> Path:
        d = self.as_dict()
        d["digest"] = self.digest()
        return write_text(path, to_json(d) + "\n", force)


#: bench keys that are the hardware's limits, not the model's: the step carries the plant's (the
#: parameter file's drive limit, which the watchdog bounds by the drive's rating), not the tuning's
PLANT_LIMITS = ("i_sat",)
#: the modes built at one load whatever ``scheduled`` says (G_p sits inside their filters); every other
#: mode follows the c_em of each tick when scheduled (``models.modes``: ``Compensation.scheduled``;
#: tests/test_modes.py holds the two to each other)
FIXED_LOAD_MODES = ("none", "inverse")

TOP_KEYS = (
    *("format", "compensation", "pid", "gd", "gp", "model", "limits"),
    *("scenarios", "objective", "achieved", "baseline", "history", "digest"),
)


def differing_params(a: Params, b: Params, rtol: float = 1e-9) -> list[str]:
    """Names of the parameters in which two sets differ (beyond rounding)."""
    return [k for k, x, y in zip(a.names(), a.vector(), b.vector()) if abs(x - y) > rtol * max(abs(x), abs(y), 1e-300)]


GP_KEYS = ("c_em_N_s_m", "scheduled", "source", "params", "friction_damping_N_s_m")


def _known(d: dict, known, where: str, prefix: str) -> None:
    """Refuse unknown keys, as parameter files do (a misspelt key would silently be ignored)."""
    for k in d:
        if k not in known:
            raise UserError(f"{where}: unknown key '{prefix}{k}' (known: {', '.join(known)})")


def _num(d: dict, key: str, where: str, positive: bool = True) -> float:
    if key not in d:
        raise UserError(f"{where}: missing key '{key}'")
    return bounded(
        key,
        d[key],
        0.0 if positive else -math.inf,
        low_open=True,
        fields=(),
        say={"*": f"{where}: '{key}' must be a finite number, got {{value!r}}", "low": f"{where}: '{key}' = {{value!r}} must be > 0"},
    )


def _check_scenarios(sc: dict, path: Path) -> None:
    """The loads and the road a tuning was made for (codegen's deployment gate runs them) are
    usable scenarios; else one UserError naming the file and the key."""
    loads = sc.get("c_em_N_s_m", [])
    if not isinstance(loads, list):
        raise UserError(f"{path}: scenarios.c_em_N_s_m must be a list of loads in N*s/m, got {loads!r}")
    road = {k: sc[k] for k in ("road_class", "speed_kmh", "road_convention") if k in sc}
    try:
        for c in loads or [0.0]:
            Scenario(c_em_N_s_m=c, **road).validate()
    except UserError as exc:
        raise UserError(f"{path}: scenarios.{exc}") from None


def load_tuning(path: str | Path) -> Tuning:
    """Read tuning.json; any defect is one UserError naming the key and the file."""
    path = Path(path)
    try:
        d = parse_json(regular_file(path, "tuning file").read_text(encoding="utf-8"), str(path))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise UserError(f"{path}: not a readable JSON tuning file ({exc})") from None
    if not isinstance(d, dict) or d.get("format") not in FORMATS:
        raise UserError(f"{path}: not a remsa-tune tuning file (format must be '{FORMAT}')")
    for sect in ("pid", "gd", "gp"):
        if not isinstance(d.get(sect), dict):
            raise UserError(f"{path}: missing table '{sect}'")
    _known(d, TOP_KEYS, str(path), "")
    _known(d["pid"], PID_KEYS, str(path), "pid.")
    _known(d["gd"], GD_KEYS, str(path), "gd.")
    _known(d["gp"], GP_KEYS, str(path), "gp.")
    for sect in ("scenarios", "objective", "achieved", "baseline"):
        if not isinstance(d.get(sect, {}), dict):
            raise UserError(f"{path}: '{sect}' must be a table")
    _check_scenarios(d.get("scenarios", {}), path)
    history = d.get("history", [])
    if not isinstance(history, list) or not all(isinstance(h, dict) for h in history):
        raise UserError(f"{path}: 'history' must be a list of tables (the trims applied to the tuning)")
    from .params import _check_value, param_info

    info = param_info()

    def checked(table: dict, k: str, where: str) -> float:
        v = _num(table, k, where, positive=False)
        return _check_value(info[k]["group"], k, v, where)

    pid = {k: checked(d["pid"], k, f"{path}: pid") for k in PID_KEYS}
    gd = {k: checked(d["gd"], k, f"{path}: gd") for k in GD_KEYS}
    gp = d["gp"]
    if not isinstance(gp.get("params"), dict):
        raise UserError(f"{path}: missing table 'gp.params'")
    fields = [f for g in MODEL_GROUPS for f in dataclasses.fields(GROUPS[g])]
    _known(gp["params"], [f.name for f in fields], str(path), "gp.params.")
    model = {
        f.name: checked(gp["params"], f.name, f"{path}: gp.params")
        if f.name in gp["params"] or f.default is dataclasses.MISSING
        else f.default
        for f in fields
    }  # optional keys take their default
    comp = d.get("compensation", "mf")
    if not isinstance(comp, str) or not comp.isidentifier():  # which names are modes: the registry's (models.modes)
        raise UserError(f"{path}: compensation {comp!r} is not the name of a compensation mode")
    carried = {}
    if d["format"] == FORMAT:
        mdl = d.get("model")
        if not isinstance(mdl, dict) or not isinstance(mdl.get("params"), dict):
            raise UserError(f"{path}: missing table 'model.params' (the model the tuning carries)")
        _known(mdl, ("source", "params"), str(path), "model.")
        carried_p = params_from_tables(mdl["params"], f"{path}: model.params", str(mdl.get("source", "")))
        cd = carried_p.as_dict()
        for k, v in model.items():
            if abs(cd[k] - v) > 1e-9 * max(abs(v), 1e-300):
                raise UserError(f"{path}: gp.params.{k} = {v!r} is not model.params' {cd[k]!r} (the file was edited)")
        carried = params_tables(carried_p)
    fd = gp.get("friction_damping_N_s_m", {}) or {}
    if not isinstance(fd, dict):
        raise UserError(f"{path}: gp.friction_damping_N_s_m must be a table of c_em -> N*s/m")
    try:
        fd = {str(float(k)): _num(fd, k, f"{path}: gp.friction_damping_N_s_m", positive=False) for k in fd}
    except ValueError:
        raise UserError(f"{path}: gp.friction_damping_N_s_m keys must be loads in N*s/m") from None
    sched = gp.get("scheduled", False)
    if not isinstance(sched, bool):
        raise UserError(f"{path}: gp.scheduled must be true or false, got {sched!r}")
    cem = _num(gp, "c_em_N_s_m", f"{path}: gp", positive=False)
    if cem < 0:
        raise UserError(f"{path}: gp.c_em_N_s_m = {cem!r} must be >= 0 N*s/m")
    return Tuning(
        comp,
        pid,
        gd,
        cem,
        sched,
        model,
        str(gp.get("source", "")),
        fd,
        d.get("scenarios", {}),
        d.get("objective", {}),
        d.get("achieved", {}),
        d.get("baseline", {}),
        carried,
        history,
        _limits(d.get("limits", {}), path),
    )


#: a tuning's ``limits`` table: key -> (low, high, low end open)
LIMIT_KEYS = {
    "peak_command_max_fraction": (0.0, 1.0, True),
    "peak_command_max_A": (0.0, 1e4, True),
    "saturated_max_pct": (0.0, 100.0, False),
}


def _limits(table, path) -> dict:
    """A tuning file's ``limits`` table, checked (unknown keys and values out of range refused)."""
    from .inputs import bounded

    if not isinstance(table, dict):
        raise UserError(f"{path}: 'limits' must be a table")
    _known(table, tuple(LIMIT_KEYS), str(path), "limits.")
    out = {}
    for k, v in table.items():
        lo, hi, low_open = LIMIT_KEYS[k]
        out[k] = bounded(f"{path}: limits.{k}", v, lo, hi, low_open=low_open, fields=())
    return out


def controller_setup(params: Params, mode: str, c_em: float, tuning: Tuning | None = None):
    """(plant Params, model Params) for a LINEAR analysis at c_em: the one place tuning meets plant
    (a time-domain run uses the deployed design, ``Tuning.model_params(plant)``)."""
    if tuning is None:  # a parameter file's own controller: scheduled if it says so
        sched = mode not in FIXED_LOAD_MODES and params.compensation.gp_scheduled > 0
        return params, (params.replace(f"{params.source} linearised at c_em = {c_em:g} N*s/m", gp_cem=c_em) if sched else params)
    return tuning.plant(params), tuning.model_params(params, at_load=c_em)
