"""Time-domain runs of the HiL loop: the compiled step function over a seeded road."""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np

from .. import analysis, metrics
from ..errors import UserError
from ..models import road
from ..models.control import DEG_PER_RAD
from ..models.hil import HIL_INPUTS, HIL_OUTPUTS, design_coeffs, hil_model
from ..names import index_map
from ..params import Params
from ..scenario import MAX_CEM_N_S_M, MAX_DURATION_S, MAX_SPEED_KMH, MIN_SPEED_KMH, Road, Scenario  # noqa: F401 (re-exported)
from ..tuning import controller_setup
from .compiled import compiled_loop

UI = index_map("HilInput", HIL_INPUTS)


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
    from scipy.signal import dlsim

    from ..models.control import unpack

    mf = hil_model("mf")
    ref_block = unpack(mf.design(params.vector()), mf.structure)[0]
    A, B, C, D = [np.array(M) for M in ref_block]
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
    if tuning is not None:
        scenario = replace(scenario, compensation=tuning.compensation)
    sc = scenario.validate()
    plant, design_model = controller_setup(params, sc.compensation, sc.c_em_N_s_m, tuning)
    params = plant
    Ts = params.controller.Ts
    model = hil_model(sc.compensation)
    loop = compiled_loop(model.hil_step_u)
    theta = np.array(params.vector())
    coeffs = design_coeffs(design_model, sc.compensation)
    b, omega0, scale = road.coefficients(params, sc.road_class, sc.speed_kmh, sc.road_convention)
    n = int(round(sc.duration_s / Ts))
    if n < 2:
        raise UserError(f"duration_s = {sc.duration_s:g}: shorter than two samples of Ts = {Ts:g} s", "duration_s")
    u = np.zeros((n, len(HIL_INPUTS)))
    u[:, UI.road_white_noise] = road.white_noise(n, sc.seed) * scale
    noise_deg, noise_N = sc.sensor_noise(params)
    sc = replace(sc, sensor_noise_deg=noise_deg, sensor_noise_N=noise_N)  # the settings say what was used
    if noise_deg or noise_N:  # an independent stream: the road does not change
        angle_draw, force_draw = np.random.default_rng([sc.seed, 1]).standard_normal((n, 2)).T
        u[:, UI.angle_noise_rad] = angle_draw * noise_deg / DEG_PER_RAD
        u[:, UI.force_noise_N] = force_draw * noise_N
    _, Y, done = loop.run(np.zeros(model.nx), u, np.array([sc.c_em_N_s_m, b, omega0]), theta, coeffs)
    sig = {name: Y[:done, i] for i, name in enumerate(HIL_OUTPUTS)}  # contiguous columns (signal-major)
    sig["theta_gd_rad"] = gd_filtered_reference(design_model, sig["theta_ref_rad"]) if sc.compensation == "inverse" else sig["theta_d_rad"]
    poles = analysis.hil_poles(params, sc.compensation, sc.c_em_N_s_m, sc.speed_kmh, model=design_model)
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
        "sensor_noise": {"angle_std_deg": noise_deg, "force_std_N": noise_N},
    }
    m["warnings"] = metrics.result_warnings(m, i_sat_A=params.bench.i_sat)
    return SimResult(sc, np.arange(done) * Ts, sig, m, done, n)
