"""Time-domain runs of the HiL loop: the compiled step function over a seeded road."""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np

from .. import analysis, metrics
from ..errors import UserError
from ..models import bench
from ..models.control import DEG_PER_RAD
from ..models.hil import HIL_INPUTS, HIL_OUTPUTS, design_coeffs, hil_model
from ..names import index_map
from ..params import Params, TwinParams
from ..road_file import road_sequence
from ..scenario import MAX_CEM_N_S_M, MAX_DURATION_S, MAX_SPEED_KMH, MIN_SPEED_KMH, Road, Scenario  # noqa: F401 (re-exported)
from ..tuning import controller_setup
from .compiled import compiled_loop

UI = index_map("HilInput", HIL_INPUTS)


#: doubles held per simulated step at the peak of a run and its report: the inputs and outputs of
#: the compiled loop, the road and sensor-noise draws, the G_d reference, and as much again for
#: the copies the metrics, the signal table and its file make
DOUBLES_PER_STEP = 2 * (len(HIL_INPUTS) + len(HIL_OUTPUTS) + 4)
#: the share of the machine's available memory one run may plan to use
MEMORY_SHARE = 0.8


def available_memory_bytes() -> int | None:
    """Memory the machine can give now (psutil, which dask.distributed installs), or None if unknown."""
    try:
        import psutil

        return int(psutil.virtual_memory().available)
    except Exception:  # noqa: BLE001 - no estimate is no refusal
        return None


def check_memory(n_steps: int, doubles_per_step: int, what: str, field: str = "duration_s") -> int:
    """The bytes a run of ``n_steps`` would hold (``doubles_per_step`` each); one UserError naming
    the estimate and ``field`` if that exceeds MEMORY_SHARE of the machine's available memory.
    Called before anything of that size is allocated (a MemoryError, or the kernel's OOM killer,
    otherwise ends the command after minutes)."""
    need = int(n_steps) * int(doubles_per_step) * 8
    avail = available_memory_bytes()
    if avail is not None and need > MEMORY_SHARE * avail:
        raise UserError(
            f"{what}: {n_steps:,} steps would need about {need / 2**30:.3g} GiB of memory, more than "
            f"{MEMORY_SHARE:.0%} of the {avail / 2**30:.3g} GiB this machine has available; shorten duration_s or lengthen Ts",
            field,
        )
    return need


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

    A, B, C, D = [np.array(ca.evalf(ca.SX(M))) for M in tustin_tf(gd_tf(ParamView(ca.DM(params.vector()))), params.controller.Ts)]
    if len(theta_ref) == 0:
        return np.asarray(theta_ref)
    _, y, _ = dlsim((A, B, C, D, params.controller.Ts), np.asarray(theta_ref))
    return y.ravel()


def _line_pressures(p_h_Pa, params: Params) -> dict:
    """The lowest and highest line pressure [bar] of the run (``bench.line_pressures``, as the twin
    reads the two lines), for the watchdog's cavitation and over-pressure checks."""
    if not len(p_h_Pa):
        return {"line_pressure_min_bar": float("nan"), "line_pressure_max_bar": float("nan")}
    lines = np.concatenate(bench.line_pressures(np.asarray(p_h_Pa), (params.twin or TwinParams()).precharge_bar * 1e5))
    return {"line_pressure_min_bar": float(lines.min()) / 1e5, "line_pressure_max_bar": float(lines.max()) / 1e5}


def simulate(params: Params, scenario: Scenario, tuning=None) -> SimResult:
    """Run the HiL loop for a scenario. A diverging run is a result (``stable: False``).

    ``params`` is the plant (the bench that is there). Without a tuning the controller and its
    compensation come from ``params`` too; with one (:class:`remsa_tune.tuning.Tuning`), the
    controller is the tuning's and G_p comes from the tuning's model.
    """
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
    check_memory(n, DOUBLES_PER_STEP, f"duration_s = {sc.duration_s:g} s at Ts = {Ts:g} s")
    W, b, omega0, known = road_sequence(sc, params, n, model.n_preview)
    u = np.zeros((n, len(model.hil_inputs)))
    if model.n_preview:  # [w_k, the samples ahead, valid]: HIL_INPUTS first, then the preview
        u[:, UI.road_white_noise], u[:, len(HIL_INPUTS) :] = W[:, 0], W[:, 1:]
    else:
        u[:, UI.road_white_noise] = W
    u[:, UI.c_em_N_s_m] = sc.cem_samples(n, Ts)
    noise_deg, noise_N = sc.sensor_noise(params)
    noise_seed = sc.seed if sc.noise_seed is None else sc.noise_seed
    sc = replace(sc, sensor_noise_deg=noise_deg, sensor_noise_N=noise_N, noise_seed=noise_seed)  # the settings say what was used
    if noise_deg or noise_N:  # an independent stream: the road does not change, whatever its seed
        angle_draw, force_draw = np.random.default_rng([noise_seed, 1]).standard_normal((n, 2)).T
        u[:, UI.angle_noise_rad] = angle_draw * noise_deg / DEG_PER_RAD
        u[:, UI.force_noise_N] = force_draw * noise_N
    _, Y, done = loop.run(np.zeros(model.nx), u, np.array([sc.c_em_N_s_m, b, omega0]), theta, coeffs)
    sig = {name: Y[:done, i] for i, name in enumerate(HIL_OUTPUTS)}  # contiguous columns (signal-major)
    sig["theta_gd_rad"] = gd_filtered_reference(design_model, sig["theta_ref_rad"]) if sc.compensation == "inverse" else sig["theta_d_rad"]
    poles = analysis.hil_poles(params, sc.compensation, sc.c_em_N_s_m, sc.speed_kmh, model=linear_model)
    unstable = analysis.unstable_poles(poles)
    finite = done == n and bool(np.all(np.isfinite(Y)))
    currents = metrics.current_figures(sig["i_in_A"], sig["i_cmd_A"], params.bench.i_sat)
    m: dict = {
        "fit_ratio_pct": metrics.fit_ratio_pct(sig["theta_ref_rad"], sig["theta_l_rad"]) if done else float("nan"),
        "fit_ratio_gd_pct": metrics.fit_ratio_pct(sig["theta_gd_rad"], sig["theta_l_rad"]) if done else float("nan"),
        **currents,
        "peak_current_demand_A": currents["peak_command_A"],  # the commanded peak's former name (optimise.scenarios reads it)
        "rms_stroke_demand_mm": metrics.rms(sig["z_s_m"] - sig["z_u_m"]) * 1e3,
        "rms_road_mm": metrics.rms(sig["z_road_m"]) * 1e3,
        "peak_lever_angle_deg": float(np.max(np.abs(np.r_[sig["theta_ref_rad"], sig["theta_l_rad"]]))) * DEG_PER_RAD
        if done
        else float("nan"),
        **_line_pressures(sig["p_h_Pa"][:done], params),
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
