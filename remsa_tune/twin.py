"""Digital twin of the rig: the one symbolic bench model plus what a real rig adds.

On top of eqs (1)-(3), (10), (11), (13) (``models.bench``) the twin has

* Coulomb seal friction F_c on the piston, smoothed by tanh near zero speed (in ``bench_rhs``);
* oil temperature moving k_h and c_h (``[twin]`` table, see :class:`params.TwinParams`);
* sensor noise and quantisation on lever angle, load-cell force and both line pressures
  (the ``[sensors]`` table, :class:`params.SensorParams`);
* the drive's current-loop lag (``bench.tau_drive``, ``models.drive``; in the one bench step);
* the drive's +-i_sat saturation (eq 13);
* a finer integration (RK4 with substeps) than the 1-step model the tools fit.

``plant_step`` is the reusable part: bench + sensors, driven by the current command, as the rig
loop puts it on a CAN bus (``rig.twin_node``). ``sweep_step`` closes it with the rig's own position PID for the
closed-loop sine sweep of section III-A, through the CAN frames' encoding (what a sweep over the bus records).
"""

from __future__ import annotations

import dataclasses
import math
from functools import cache

import casadi as ca
import numpy as np
import pandas as pd

from .errors import UserError
from .models import bench, control
from .models.control import DEG_PER_RAD
from .models.hil import bench_measurements, bench_step, design_coeffs
from .models.symbols import ParamView, theta_symbol
from .names import index_map
from .params import Params, TwinParams
from .sim.compiled import compiled_loop

#: plant_step's per-step input u and its output, the rig's readings, by name
PLANT_INPUTS = ("i_cmd_A", "noise_angle", "noise_force", "noise_p_a", "noise_p_b")
PLANT_SENSORS = ("theta_m_rad", "force_N", "p_a_Pa", "p_b_Pa", "i_in_A", "theta_l_rad")
TWIN_VECTOR = ("angle_noise_rad", "angle_lsb_rad", "force_noise_N", "force_lsb_N", "pressure_noise_Pa", "pressure_lsb_Pa", "precharge_Pa")
U = index_map("PlantInput", PLANT_INPUTS)
S = index_map("PlantSensor", PLANT_SENSORS)
TV = index_map("TwinVector", TWIN_VECTOR)
SUBSTEPS = 4
BAR = 1e5


def twin_settings(params: Params) -> TwinParams:
    return params.twin if params.twin is not None else TwinParams()


def effective_params(params: Params) -> Params:
    """The plant the twin really is at its oil temperature: k_h and c_h moved, [twin] kept."""
    tw = twin_settings(params)
    dT = tw.oil_temp_C - tw.ref_temp_C
    k_h = params.bench.k_h * (1 + tw.k_h_per_K * dT)
    c_h = params.bench.c_h * math.exp(-tw.c_h_per_K * dT)
    if k_h <= 0:
        raise UserError(f"{params.source}: twin.oil_temp_C = {tw.oil_temp_C} gives a non-physical k_h = {k_h:.3g}")
    eff = params.replace(f"{params.source}: the twin at twin.oil_temp_C = {tw.oil_temp_C:g}", k_h=k_h, c_h=c_h)
    return dataclasses.replace(eff, twin=tw)


def twin_vector(params: Params) -> np.ndarray:
    tw, sn = twin_settings(params), params.sensors
    return np.array(
        [
            sn.angle_noise_deg / DEG_PER_RAD,
            sn.angle_lsb_deg / DEG_PER_RAD,
            sn.force_noise_N,
            sn.force_lsb_N,
            sn.pressure_noise_bar * BAR,
            sn.pressure_lsb_bar * BAR,
            tw.precharge_bar * BAR,
        ]
    )


def _quantise(x, lsb):
    safe = ca.fmax(lsb, 1e-300)
    return ca.if_else(lsb > 0, safe * ca.floor(x / safe + 0.5), x)


def sensors(xb, c_em, u, tv, p):
    """Sensor readings of the rig at bench state xb with the noise samples of u (PLANT_INPUTS):
    noisy, quantised angle, force, pressures."""
    th_l, F_p = bench_measurements(xb, c_em, p)
    p_h = xb[bench.IX["p_h_Pa"]]
    th_m = _quantise(th_l + tv[TV.angle_noise_rad] * u[U.noise_angle], tv[TV.angle_lsb_rad])
    F_m = _quantise(F_p + tv[TV.force_noise_N] * u[U.noise_force], tv[TV.force_lsb_N])
    p_a = _quantise(tv[TV.precharge_Pa] + p_h / 2 + tv[TV.pressure_noise_Pa] * u[U.noise_p_a], tv[TV.pressure_lsb_Pa])
    p_b = _quantise(tv[TV.precharge_Pa] - p_h / 2 + tv[TV.pressure_noise_Pa] * u[U.noise_p_b], tv[TV.pressure_lsb_Pa])
    return th_m, F_m, p_a, p_b, th_l


@cache
def plant_step() -> ca.Function:
    """(x_b, u = PLANT_INPUTS, c_em, theta, twin) -> (x_b_next, PLANT_SENSORS): the rig as seen from CAN."""
    theta = theta_symbol()
    p = ParamView(theta)
    xb = ca.SX.sym("x_b", bench.NX)
    u = ca.SX.sym("u", len(PLANT_INPUTS))
    cem = ca.SX.sym("c_em")
    tv = ca.SX.sym("twin", len(TWIN_VECTOR))
    readings = dict(zip(("theta_m_rad", "force_N", "p_a_Pa", "p_b_Pa", "theta_l_rad"), sensors(xb, cem, u, tv, p)))
    readings["i_in_A"] = bench.saturate_current(u[U.i_cmd_A], p)
    xn = bench_step(xb, readings["i_in_A"], cem, p, n_sub=SUBSTEPS)
    return ca.Function(
        "twin_plant_step",
        [xb, u, cem, theta, tv],
        [xn, ca.vertcat(*(readings[n] for n in PLANT_SENSORS))],
        ["x_b", "u", "c_em", "theta", "twin"],
        ["x_b_next", "sensors"],
    )


def pressure_in_frame(k):
    """The SENSOR frame's multiplexer (SNS_PressureSel) at step k: line A on even steps, B on odd ones
    (the twin node's rule; the rig loop holds the line a frame does not carry)."""
    return k % 2


def sensor_frame(sens):
    """What the SENSOR frame carries of the readings ``sens`` (plant_step's output): lever angle
    [deg], force [N], line pressures A and B [bar], each at its frame resolution and range
    (``can_frames.frame_value``: the codec's rounding, symbolically)."""
    from .can_frames import frame_value

    return (
        frame_value(sens[S.theta_m_rad] * DEG_PER_RAD, "SENSOR", "SNS_LeverAngle"),
        frame_value(sens[S.force_N], "SENSOR", "SNS_Force"),
        frame_value(sens[S.p_a_Pa] / BAR, "SENSOR", "SNS_PressureA"),
        frame_value(sens[S.p_b_Pa] / BAR, "SENSOR", "SNS_PressureB"),
    )


SWEEP_OUTPUTS = ("theta_ref_rad", "angle_deg", "force_N", "p_a_bar", "p_b_bar", "i_drive_A", "theta_true_rad")


@cache
def sweep_step() -> ca.Function:
    """Closed-loop sweep of section III-A as the rig loop records it over CAN: the rig's PID (no
    compensation) on the twin's sensors, every value through its CAN frame.

    (x, [theta_ref, 4 noise samples], c_em, theta, coeffs, twin) -> (x_next, y = SWEEP_OUTPUTS).

    Why the frames are in the model: over the bus the PID reads the SENSOR frame (lever angle at
    0.0005 deg, force at 1 N, pressures at 0.05 bar, one line per frame) and the drive applies the
    DRIVE_CMD frame's current (0.04 A), whatever the sensors' own resolution ([sensors]). The twin
    node on the bus is :func:`plant_step` and the rig loop's sweep tick is
    ``codegen.build.sweep_tick`` (the same ``control.controller_step``); this offline step is the
    same two functions with the frames' encoding (``can_frames.frame_value``) between them instead
    of a bus. With the twin node's noise stream (the seed's standard-normal draws, in step order)
    a lockstep sweep over CAN reproduces this recording sample for sample, bit for bit.
    """
    from .can_frames import frame_value

    st = control.structure("none")
    theta = theta_symbol()
    p = ParamView(theta)
    x = ca.SX.sym("x", bench.NX + st.nx)
    u = ca.SX.sym("u", 5)
    cem = ca.SX.sym("c_em")
    co = ca.SX.sym("coeffs", control.n_coeffs(st))
    tv = ca.SX.sym("twin", len(TWIN_VECTOR))
    xb = x[: bench.NX]
    plant = plant_step()
    theta_ref, noise = u[0], u[1:]  # the sweep's u: theta_ref, then PLANT_INPUTS' noise samples
    _, sens = plant(xb, ca.vertcat(0, noise), cem, theta, tv)  # the readings of x_k do not depend on the current
    angle_deg, force_N, p_a_bar, p_b_bar = sensor_frame(sens)
    xc_next, out = control.controller_step(x[bench.NX :], theta_ref, angle_deg / DEG_PER_RAD, co, st, p)
    i_drive = frame_value(out["i_in"], "DRIVE_CMD", "DRV_Current")
    xn, _ = plant(xb, ca.vertcat(i_drive, noise), cem, theta, tv)
    y = ca.vertcat(theta_ref, angle_deg, force_N, p_a_bar, p_b_bar, i_drive, sens[S.theta_l_rad])  # SWEEP_OUTPUTS
    return ca.Function(
        "twin_sweep_step",
        [x, u, cem, theta, co, tv],
        [ca.vertcat(xn, xc_next), y],
        ["x", "u", "c_em", "theta", "coeffs", "twin"],
        ["x_next", "y"],
    )


def chirp_reference_deg(t, amplitude_deg: float, f0_hz: float, f1_hz: float, kind: str) -> np.ndarray:
    """Sine sweep from f0 to f1 over the record: linear or logarithmic frequency law."""
    T = t[-1] if len(t) > 1 else 1.0
    if kind == "lin":
        phase = 2 * np.pi * (f0_hz * t + (f1_hz - f0_hz) * t**2 / (2 * T))
    elif kind == "log":
        k = np.log(f1_hz / f0_hz) / T
        phase = 2 * np.pi * f0_hz * (np.exp(k * t) - 1) / k
    else:
        raise UserError(f"chirp {kind}: unknown (use lin or log)", "chirp")
    return amplitude_deg * np.sin(phase)


def check_sweep(Ts: float, amplitude_deg: float, f0_hz: float, f1_hz: float, chirp: str, duration_s: float, c_em: float) -> None:
    """A UserError naming the first sweep setting that is not usable (its field)."""
    from .scenario import MAX_CEM_N_S_M, MAX_DURATION_S

    finite = all(isinstance(v, (int, float)) and math.isfinite(v) for v in (amplitude_deg, f0_hz, f1_hz, duration_s, c_em))
    if not (finite and 0 < duration_s <= MAX_DURATION_S and round(duration_s / Ts) >= 2):
        raise UserError(f"duration_s {duration_s}: must be > 0 and <= {MAX_DURATION_S:g} s (at least 2 samples of {Ts:g} s)", "duration_s")
    if not (finite and 0 < amplitude_deg <= 10):
        raise UserError(f"amplitude_deg {amplitude_deg}: must be in (0, 10] deg", "amplitude_deg")
    if not (finite and 0 < f0_hz < f1_hz <= 0.25 / Ts):
        raise UserError(f"sweep band {f0_hz}-{f1_hz} Hz: need 0 < f0 < f1 <= {0.25 / Ts:g} Hz (4 samples a period)")
    if chirp not in ("lin", "log"):
        raise UserError(f"chirp {chirp}: unknown (use lin or log)", "chirp")
    if not (finite and 0 <= c_em <= MAX_CEM_N_S_M):
        raise UserError(f"c_em_N_s_m {c_em}: REmSA damping must be >= 0 and <= {MAX_CEM_N_S_M:g} N*s/m", "c_em_N_s_m")


def sweep_reference_rad(Ts: float, amplitude_deg: float, f0_hz: float, f1_hz: float, chirp: str, duration_s: float) -> np.ndarray:
    """theta_ref [rad] of every step of a sweep (:func:`chirp_reference_deg` on the Ts grid)."""
    t = np.arange(round(duration_s / Ts)) * Ts
    return chirp_reference_deg(t, amplitude_deg, f0_hz, f1_hz, chirp) / DEG_PER_RAD


def sweep_noise(seed: int, n: int) -> np.ndarray:
    """The twin's sensor noise, (n, 4) standard-normal draws of ``seed`` in step order (the twin
    node draws the same stream in blocks)."""
    return np.random.default_rng(seed).standard_normal((n, 4))


def remsa_damping_in_frame(c_em: float) -> float:
    """c_em as the REMSA_CMD frame carries it (0.1 N*s/m): the damping the twin's REmSA applies."""
    from .can_frames import codecs

    c = codecs()["REMSA_CMD"]
    return c.decode(c.encode({"REM_Damping": c_em, "REM_Enable": 1, "REM_Counter": 0}))["REM_Damping"]


def sweep_frame(time_s, theta_ref_deg, theta_deg, i_in_A, force_N, p_a_bar, p_b_bar) -> pd.DataFrame:
    """A recording in the sweep-file schema. A line pressure not received yet (NaN: the first SENSOR
    frame carries one line only) is taken from the first frame that carries it; the rig loop holds
    a line between the frames that carry it (NaN here is also held from the last one)."""
    df = pd.DataFrame(
        {
            "time_s": time_s,
            "theta_ref_deg": theta_ref_deg,
            "theta_deg": theta_deg,
            "i_in_A": i_in_A,
            "force_N": force_N,
            "p_a_bar": p_a_bar,
            "p_b_bar": p_b_bar,
        }
    )
    df[["p_a_bar", "p_b_bar"]] = df[["p_a_bar", "p_b_bar"]].ffill().bfill()
    return df


def record_sweep(
    truth: Params,
    seed: int = 0,
    duration_s: float = 30.0,
    chirp: str = "log",
    amplitude_deg: float = 0.5,
    f0_hz: float = 1.0,
    f1_hz: float = 30.0,
    c_em: float = 0.0,
) -> pd.DataFrame:
    """Run the closed-loop sweep on the twin; returns the recording in the sweep file format: what
    the rig loop records over CAN from the twin node (:func:`sweep_step`)."""
    eff = effective_params(truth)
    Ts = eff.controller.Ts
    check_sweep(Ts, amplitude_deg, f0_hz, f1_hz, chirp, duration_s, c_em)
    ref = sweep_reference_rad(Ts, amplitude_deg, f0_hz, f1_hz, chirp, duration_s)
    n = len(ref)
    noise = sweep_noise(seed, n)
    theta = np.array(eff.vector())
    coeffs = design_coeffs(theta, "none")
    loop = compiled_loop(sweep_step())
    x0 = np.zeros(sweep_step().size1_in(0))
    _, Yarr, done = loop.run(x0, np.column_stack([ref, noise]), [remsa_damping_in_frame(c_em)], theta, coeffs, twin_vector(eff))
    if done < n:
        raise UserError(f"{truth.source}: the twin diverged after {done * Ts:.3f} s of the sweep")
    Y = {name: Yarr[:, i] for i, name in enumerate(SWEEP_OUTPUTS)}
    sel = pressure_in_frame(np.arange(n))
    return sweep_frame(
        np.arange(n) * Ts,
        Y["theta_ref_rad"] * DEG_PER_RAD,
        Y["angle_deg"],
        Y["i_drive_A"],
        Y["force_N"],
        np.where(sel == 0, Y["p_a_bar"], np.nan),
        np.where(sel == 1, Y["p_b_bar"], np.nan),
    )
