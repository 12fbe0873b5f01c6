"""Time-domain runs of the HiL loop: the compiled step function over a seeded road."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np

from .. import analysis, metrics
from ..cem_profile import CemProfile
from ..errors import UserError
from ..models import road
from ..models.control import DEG_PER_RAD
from ..models.hil import HIL_INPUTS, HIL_OUTPUTS, design_coeffs, hil_model
from ..names import index_map
from ..params import Params
from ..road_file import road_sequence
from .compiled import compiled_loop

UI = index_map("HilInput", HIL_INPUTS)


@dataclass(frozen=True)
class Scenario:
    """One HiL test: REmSA load, compensation, road and duration (SI units, speed in km/h)."""

    c_em_N_s_m: float = 0.0
    compensation: str = "mf"
    road_class: str = "B"
    speed_kmh: float = 70.0
    road_convention: str = "paper"  # the paper's operating point; see DEFAULT in the README
    duration_s: float = 20.0
    seed: int = 0
    #: std of the lever-angle [deg] and load-cell [N] readings the real-time side gets (white);
    #: None: the plant's [sensors] table, noise and quantisation (params.SensorParams)
    sensor_noise_deg: float | None = None
    sensor_noise_N: float | None = None
    #: c_em over the run (a square wave, a skyhook-like law, a file); None: c_em_N_s_m throughout
    cem_profile: CemProfile | None = None
    #: a road profile file (``road_file``: z_road over time or distance); None: the seeded ISO 8608 road
    road_file: str | None = None

    def cem_samples(self, n: int, Ts: float) -> np.ndarray:
        """The REmSA damping [N*s/m] of every tick."""
        return (self.cem_profile or CemProfile.constant(self.c_em_N_s_m)).samples(n, Ts)

    def sensor_noise(self, plant: Params) -> tuple[float, float]:
        """(angle [deg], force [N]) noise std of this scenario on ``plant``."""
        sn = plant.sensors
        return (
            sn.angle_std_deg if self.sensor_noise_deg is None else self.sensor_noise_deg,
            sn.force_std_N if self.sensor_noise_N is None else self.sensor_noise_N,
        )

    def validate(self) -> Scenario:
        """This scenario if every field is usable; else one UserError naming the field."""
        from ..models.control import modes

        if self.compensation not in modes():
            raise UserError(f"compensation {self.compensation!r}: unknown (use one of {', '.join(modes())})", "compensation")
        if not isinstance(self.road_class, str) or self.road_class.strip().upper() not in road.ISO8608_GD_N0:
            raise UserError(f"road_class {self.road_class!r}: unknown ISO 8608 class (use one of A-H)", "road_class")
        if self.road_convention not in road.CONVENTIONS:
            raise UserError(
                f"road_convention {self.road_convention!r}: unknown (use one of {', '.join(road.CONVENTIONS)})", "road_convention"
            )
        _bounded("speed_kmh", self.speed_kmh, MIN_SPEED_KMH, MAX_SPEED_KMH, "km/h")
        _bounded("c_em_N_s_m", self.c_em_N_s_m, 0.0, MAX_CEM_N_S_M, "N*s/m")
        _bounded(
            "duration_s",
            self.duration_s,
            0.0,
            MAX_DURATION_S,
            "s",
            low_open=True,
            why=" (one run holds every sample in memory; split longer tests)",
        )
        if self.cem_profile is not None:
            self.cem_profile.validate()
        if self.sensor_noise_deg is not None:  # None: the plant's [sensors]
            _bounded("sensor_noise_deg", self.sensor_noise_deg, 0.0, 10.0, "deg")
        if self.sensor_noise_N is not None:
            _bounded("sensor_noise_N", self.sensor_noise_N, 0.0, 1e5, "N")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or not 0 <= self.seed < 2**63:
            raise UserError(f"seed {self.seed!r}: must be an integer from 0 to 2**63-1", "seed")
        return self


#: bounds of a scenario: a test longer than an hour at 4 kHz (14.4 M samples, ~2 GB of history)
#: does not fit one in-memory run; speeds and loads beyond these are no road and no damper.
MAX_DURATION_S = 3600.0
MAX_SPEED_KMH = 400.0
MIN_SPEED_KMH = 1.0  # below walking pace the road filter's pole and gain vanish: no road to follow
MAX_CEM_N_S_M = 1e6


def _bounded(name: str, v, lo: float, hi: float, unit: str, low_open: bool = False, why: str = "") -> None:
    ok = not isinstance(v, bool) and isinstance(v, (int, float, np.number)) and math.isfinite(v)
    ok = ok and (v > lo if low_open else v >= lo) and v <= hi
    if not ok:
        rel = ">" if low_open else ">="
        raise UserError(f"{name} = {v!r}: must be a number {rel} {lo:g} and <= {hi:g} {unit}{why}", name)


@dataclass
class SimResult:
    scenario: Scenario
    time_s: np.ndarray
    signals: dict  # name (with unit suffix) -> array; theta_gd_rad is G_d * theta_ref
    metrics: dict
    completed_steps: int
    n_steps: int

    def columns(self) -> dict:
        """Time history in user units (angles in degrees, the paper's reporting unit): name -> array."""
        cols = {"time_s": self.time_s}
        for k, v in self.signals.items():
            if k.endswith("_rad"):
                cols[k[:-4] + "_deg"] = v * DEG_PER_RAD
            else:
                cols[k] = v
        return cols

    def frame(self):
        """:meth:`columns` as a pandas DataFrame."""
        import pandas as pd

        return pd.DataFrame(self.columns())

    def summary(self) -> dict:
        return {**self.metrics, "settings": asdict(self.scenario)}


def gd_filtered_reference(params: Params, theta_ref) -> np.ndarray:  # params: the design model
    """theta_ref through the discretised G_d of the MF design (the target of MF and inverse)."""
    import casadi as ca
    from scipy.signal import dlsim

    from ..models.control import gd_tf, tustin_tf
    from ..models.symbols import ParamView

    A, B, C, D = [np.array(ca.evalf(ca.SX(M))) for M in tustin_tf(*gd_tf(ParamView(ca.DM(params.vector()))), params.controller.Ts)]
    if len(theta_ref) == 0:
        return np.asarray(theta_ref)
    _, y, _ = dlsim((A, B, C, D, params.controller.Ts), np.asarray(theta_ref))
    return y.ravel()


def simulate(params: Params, scenario: Scenario, tuning=None) -> SimResult:
    """Run the HiL loop for a scenario. A diverging run is a result (``stable: False``).

    ``params`` is the plant (the bench that is there). Without a tuning the controller and its
    compensation come from ``params`` too; with one (:class:`remsa_tune.tuning.Tuning`), the
    controller is the tuning's and G_p comes from the tuning's model.
    """
    from ..tuning import controller_setup

    if tuning is not None:
        scenario = replace(scenario, compensation=tuning.compensation)
    sc = scenario.validate()
    # the deployed design: one for every load (a linear analysis of it at a load: controller_setup)
    plant, design_model = (tuning.plant(params), tuning.model_params(params)) if tuning is not None else (params, params)
    linear_model = controller_setup(params, sc.compensation, sc.c_em_N_s_m, tuning)[1]
    params = plant
    Ts = params.controller.Ts
    model = hil_model(sc.compensation)
    loop = compiled_loop(model.hil_step_u)
    theta = np.array(params.vector())
    coeffs = design_coeffs(design_model, sc.compensation)
    n = int(round(sc.duration_s / Ts))
    if n < 2:
        raise UserError(f"duration_s = {sc.duration_s:g}: shorter than two samples of Ts = {Ts:g} s", "duration_s")
    W, b, omega0, known = road_sequence(sc, params, n, model.n_preview)
    u = np.zeros((n, len(model.hil_inputs)))
    if model.n_preview:  # [w_k, the samples ahead, valid]: HIL_INPUTS first, then the preview
        u[:, UI.road_white_noise], u[:, len(HIL_INPUTS) :] = W[:, 0], W[:, 1:]
    else:
        u[:, UI.road_white_noise] = W
    u[:, UI.c_em_N_s_m] = sc.cem_samples(n, Ts)
    noise_deg, noise_N = sc.sensor_noise(params)
    sc = replace(sc, sensor_noise_deg=noise_deg, sensor_noise_N=noise_N)  # the settings say what was used
    if noise_deg or noise_N:  # an independent stream: the road does not change
        angle_draw, force_draw = np.random.default_rng([sc.seed, 1]).standard_normal((n, 2)).T
        u[:, UI.angle_noise_rad] = angle_draw * noise_deg / DEG_PER_RAD
        u[:, UI.force_noise_N] = force_draw * noise_N
    _, Y, done = loop.run(np.zeros(model.nx), u, np.array([sc.c_em_N_s_m, b, omega0]), theta, coeffs)
    sig = {name: Y[:done, i] for i, name in enumerate(HIL_OUTPUTS)}  # contiguous columns (signal-major)
    sig["theta_gd_rad"] = gd_filtered_reference(design_model, sig["theta_ref_rad"]) if sc.compensation == "inverse" else sig["theta_d_rad"]
    poles = analysis.hil_poles(params, sc.compensation, sc.c_em_N_s_m, sc.speed_kmh, model=linear_model)
    unstable = analysis.unstable_poles(poles)
    finite = done == n and bool(np.all(np.isfinite(Y)))
    m = {
        "fit_ratio_pct": metrics.fit_ratio_pct(sig["theta_ref_rad"], sig["theta_l_rad"]) if done else float("nan"),
        "fit_ratio_gd_pct": metrics.fit_ratio_pct(sig["theta_gd_rad"], sig["theta_l_rad"]) if done else float("nan"),
        "rms_current_A": metrics.rms(sig["i_in_A"]),
        "peak_current_A": float(np.max(np.abs(sig["i_in_A"]))) if done else float("nan"),
        "peak_current_demand_A": float(np.max(np.abs(sig["i_cmd_A"]))) if done else float("nan"),
        "saturated_pct": metrics.saturated_pct(sig["i_cmd_A"], params.bench.i_sat),
        "rms_stroke_demand_mm": metrics.rms(sig["z_s_m"] - sig["z_u_m"]) * 1e3,
        "rms_road_mm": metrics.rms(sig["z_road_m"]) * 1e3,
        "peak_lever_angle_deg": float(np.max(np.abs(np.r_[sig["theta_ref_rad"], sig["theta_l_rad"]]))) * DEG_PER_RAD
        if done
        else float("nan"),
        "stable": bool(finite and not unstable),
        "linear_stable": not unstable,
        "unstable_poles": [p.as_dict() for p in unstable],
        "completed_steps": int(done),
        "road_samples_known": int(known),
        "preview_lost_at_s": (float(np.argmin(W[:, -1]) * Ts) if model.n_preview and W[-1, -1] == 0 else None),
        "sensor_noise": {"angle_std_deg": noise_deg, "force_std_N": noise_N},
    }
    m["warnings"] = metrics.result_warnings(m, i_sat_A=params.bench.i_sat)
    return SimResult(sc, np.arange(done) * Ts, sig, m, done, n)
