"""Digital twin of the rig: the one symbolic bench model plus what a real rig adds.

On top of eqs (1)-(3), (10), (11), (13) (``models.bench``) the twin has

* Coulomb seal friction F_c on the piston, smoothed by tanh near zero speed (in ``bench_rhs``);
* oil temperature moving k_h and c_h (``[twin]`` table, see :class:`params.TwinParams`);
* sensor noise and quantisation on lever angle, load-cell force and both line pressures
  (the ``[sensors]`` table, :class:`params.SensorParams`);
* the drive's current-loop lag (``bench.tau_drive``, ``models.drive``; in the one bench step);
* the drive's +-i_sat saturation (eq 13);
* a finer integration (RK4 with substeps) than the 1-step model the tools fit;
* structural variants that the model does not have, each switched on in the ``[twin]`` table
  (:data:`VARIANTS`, docs/twin-variants.md): Stribeck friction with stiction, one tick of sensor
  latency, a second-order current loop, lever backlash. Each is built on the model's functions
  (``bench_rhs`` with an external force, ``load_cell_force``, ``drive_lag_step``, ``rk4``); with
  every variant off the twin is the plain one, bit for bit;
* the truth's internal leakage across the pump (``[twin] leakage_L_min_bar``, in the lab's unit):
  the model's own term (``[bench] C_l``, eq 2), added to the file's C_l by :func:`effective_params`.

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
from .models import bench, modes
from .models.control import DEG_PER_RAD
from .models.drive import drive_lag_step
from .models.hil import bench_measurements, bench_step, design_coeffs
from .models.lti import rk4
from .models.symbols import ParamView, theta_symbol
from .names import index_map
from .params import Params, TwinParams
from .sim.compiled import compiled_loop

#: plant_step's per-step input u and its output, the rig's readings, by name
PLANT_INPUTS = ("i_cmd_A", "noise_angle", "noise_force", "noise_p_a", "noise_p_b")
PLANT_SENSORS = ("theta_m_rad", "force_N", "p_a_Pa", "p_b_Pa", "i_in_A", "theta_l_rad")
TWIN_VECTOR = (
    "angle_noise_rad",
    "angle_lsb_rad",
    "force_noise_N",
    "force_lsb_N",
    "pressure_noise_Pa",
    "pressure_lsb_Pa",
    "precharge_Pa",
    "breakaway_force_N",
    "stribeck_velocity_m_s",
    "current_loop_rad_s",
    "current_loop_damping",
    "backlash_rad",
)
#: the structural variants, in the order of their names in a function's name
VARIANTS = ("stribeck", "latency", "current_loop", "backlash")
#: the twin's state with a variant on: the bench's, the second-order current loop's rate, the angle
#: the sensor sees through the backlash, and the raw readings of the last tick (sensor latency)
HELD = ("held_theta_rad", "held_force_N", "held_p_h_Pa", "held_noise_angle", "held_noise_force", "held_noise_p_a", "held_noise_p_b")
TWIN_STATES = (*bench.STATES, "di_m_A_s", "theta_seen_rad", *HELD)
U = index_map("PlantInput", PLANT_INPUTS)
S = index_map("PlantSensor", PLANT_SENSORS)
TV = index_map("TwinVector", TWIN_VECTOR)
TX = index_map("TwinState", TWIN_STATES)
SUBSTEPS = 4
BAR = 1e5
L_MIN_BAR = 1e-3 / 60 / BAR  # 1 L/(min*bar) in m^3/(s*Pa)
#: largest |pole| * substep the twin's RK4 integrates a second-order current loop at (stable to 2.78)
RK4_POLE_STEP = 2.0


def twin_settings(params: Params) -> TwinParams:
    return params.twin if params.twin is not None else TwinParams()


def variants(params: Params) -> tuple[str, ...]:
    """The structural variants (:data:`VARIANTS`) that ``params``' [twin] table switches on."""
    tw = twin_settings(params)
    on = {
        "stribeck": tw.breakaway_force_N > 0,
        "latency": tw.sensor_latency_ticks > 0,
        "current_loop": tw.current_loop_hz > 0,
        "backlash": tw.backlash_deg > 0,
    }
    return tuple(v for v in VARIANTS if on[v])


def check_variants(params: Params) -> None:
    """A UserError naming the first [twin] variant setting that does not fit the rest of the file."""
    tw, b, where = twin_settings(params), params.bench, params.source
    if 0 < tw.breakaway_force_N < b.F_c:
        raise UserError(
            f"{where}: twin.breakaway_force_N = {tw.breakaway_force_N:g} is below bench.F_c = {b.F_c:g}: "
            "the static (breakaway) friction is at least the Coulomb level (0 = no stiction)",
            where,
        )
    if tw.sensor_latency_ticks not in (0.0, 1.0):
        raise UserError(f"{where}: twin.sensor_latency_ticks = {tw.sensor_latency_ticks:g}: the twin delays by 0 or 1 tick", where)
    if tw.current_loop_hz > 0:
        wn, z = 2 * math.pi * tw.current_loop_hz, tw.current_loop_damping
        fastest = wn * (z + math.sqrt(max(z * z - 1, 0.0)))  # |the loop's fastest pole| [rad/s]
        dt = params.controller.Ts / SUBSTEPS
        if fastest * dt > RK4_POLE_STEP:
            hz = tw.current_loop_hz * RK4_POLE_STEP / (fastest * dt)
            raise UserError(
                f"{where}: twin.current_loop_hz = {tw.current_loop_hz:g} with damping {z:g} is too fast for the twin's "
                f"integration (RK4 at Ts/{SUBSTEPS}): at most {hz:.0f} Hz at this damping",
                where,
            )


def effective_params(params: Params) -> Params:
    """The plant the twin really is at its oil temperature: k_h and c_h moved, the truth's leakage
    ``[twin] leakage_L_min_bar`` added to the model's leakage term C_l (eq 2, m^3/(s*Pa)) and
    zeroed in the [twin] table it returns (so it is counted once), the rest of [twin] kept (its
    variants checked, :func:`check_variants`)."""
    tw = twin_settings(params)
    check_variants(params)
    dT = tw.oil_temp_C - tw.ref_temp_C
    k_h = params.bench.k_h * (1 + tw.k_h_per_K * dT)
    c_h = params.bench.c_h * math.exp(-tw.c_h_per_K * dT)
    if k_h <= 0:
        raise UserError(f"{params.source}: twin.oil_temp_C = {tw.oil_temp_C} gives a non-physical k_h = {k_h:.3g}")
    C_l = params.bench.C_l + tw.leakage_L_min_bar * L_MIN_BAR
    eff = params.replace(f"{params.source}: the twin at twin.oil_temp_C = {tw.oil_temp_C:g}", k_h=k_h, c_h=c_h, C_l=C_l)
    return dataclasses.replace(eff, twin=dataclasses.replace(tw, leakage_L_min_bar=0.0))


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
            tw.breakaway_force_N,
            tw.stribeck_velocity_m_s,
            2 * math.pi * tw.current_loop_hz,
            tw.current_loop_damping,
            tw.backlash_deg / DEG_PER_RAD,
        ]
    )


def _quantise(x, lsb):
    safe = ca.fmax(lsb, 1e-300)
    return ca.if_else(lsb > 0, safe * ca.floor(x / safe + 0.5), x)


def readings(th, F, p_h, noise, tv):
    """Sensor readings from the raw values the sensors see (angle [rad], force [N], p_h [Pa]) and
    the noise samples ``noise`` (PLANT_INPUTS' four): noisy, quantised angle, force, pressures."""
    th_m = _quantise(th + tv[TV.angle_noise_rad] * noise[0], tv[TV.angle_lsb_rad])
    F_m = _quantise(F + tv[TV.force_noise_N] * noise[1], tv[TV.force_lsb_N])
    p_a, p_b = bench.line_pressures(p_h, tv[TV.precharge_Pa])
    p_a = _quantise(p_a + tv[TV.pressure_noise_Pa] * noise[2], tv[TV.pressure_lsb_Pa])
    p_b = _quantise(p_b + tv[TV.pressure_noise_Pa] * noise[3], tv[TV.pressure_lsb_Pa])
    return th_m, F_m, p_a, p_b


def sensors(xb, c_em, u, tv, p):
    """Sensor readings of the rig at bench state xb with the noise samples of u (PLANT_INPUTS):
    noisy, quantised angle, force, pressures, and the true lever angle."""
    th_l, F_p = bench_measurements(xb, c_em, p)
    noise = [u[U.noise_angle], u[U.noise_force], u[U.noise_p_a], u[U.noise_p_b]]
    return (*readings(th_l, F_p, xb[bench.IX["p_h_Pa"]], noise, tv), th_l)


# --- the structural variants -------------------------------------------------------------------


def stribeck_friction(xm, c_em, p, tv):
    """Seal friction with stiction and the Stribeck effect [N, opposing motion], replacing the
    model's F_c tanh(v_p/v_c) (variant "stribeck").

    Its limit falls from the breakaway force F_s to the Coulomb level F_c (``[bench] F_c``) over
    the Stribeck velocity v_s: F_max(v) = F_c + (F_s - F_c) exp(-(v_p/v_s)^2). Below that limit the
    seal sticks: it takes the force F_net that eq (3) puts on the piston without friction, plus
    what stops the piston within one tick (m v_p/Ts), so a piston at rest under |F_net| < F_s
    stays at rest (d v_p/dt = -v_p/Ts: no creep):

        F_f = clip(F_net + m v_p / Ts, -F_max(v_p), F_max(v_p)),   m = m_p + m_eq.

    F_net and 1/m are eq (3)'s (``bench_rhs`` without friction: its acceleration and its
    sensitivity to an external force); the friction enters eq (3) and eq (10) as f_ext = -F_f.
    """
    f = ca.SX.sym("f_ext")
    dv = bench.bench_rhs(xm, 0, c_em, p, friction=False, f_ext=f)[3]  # eq (3): dv_p/dt is not a function of i_in
    inv_mass = ca.jacobian(dv, f)  # eq (3) is affine in the external force: 1/(m_p + m_eq)
    F_net = ca.substitute(dv, f, 0) / inv_mass
    v = xm[bench.IX["v_p_m_s"]]
    F_max = p.F_c + (tv[TV.breakaway_force_N] - p.F_c) * ca.exp(-((v / tv[TV.stribeck_velocity_m_s]) ** 2))
    return ca.fmin(ca.fmax(F_net + v / (inv_mass * p.Ts), -F_max), F_max)


def mechanics_rhs(xm, i_in, c_em, p, tv, variants):
    """d/dt of the mechanical states (eqs 1-3, 11): ``bench_rhs``, with the variants' friction
    (external force). (The leakage is the model's own term of eq 2, C_l in theta.)"""
    if "stribeck" in variants:
        return bench.bench_rhs(xm, i_in, c_em, p, friction=False, f_ext=-stribeck_friction(xm, c_em, p, tv))
    return bench.bench_rhs(xm, i_in, c_em, p)


def twin_bench_step(x, i_in, c_em, p, tv, variants):
    """(bench state next, rate of the applied current next) over one Ts with the command held.

    Without a variant in the dynamics it is the model's ``bench_step``. With "current_loop" the
    drive's current i_m follows the command as a second-order loop, d^2 i_m/dt^2 =
    w_n^2 (i_in - i_m) - 2 zeta w_n d(i_m)/dt, integrated with the mechanics (the model's
    first-order tau_drive is not used); otherwise the model's first-order lag (``drive_lag_step``).
    """
    xb = x[: bench.NX]
    di = x[TX.di_m_A_s] if variants else 0
    if not {"stribeck", "current_loop"} & set(variants):
        return bench_step(xb, i_in, c_em, p, n_sub=SUBSTEPS), di
    nm = bench.NX_MECH
    if "current_loop" not in variants:
        i_m_next, i_mean = drive_lag_step(xb[bench.IX["i_m_A"]], i_in, p.tau_drive, p.Ts)
        xm = rk4(lambda z: mechanics_rhs(z, i_mean, c_em, p, tv, variants), xb[:nm], p.Ts, SUBSTEPS)
        return ca.vertcat(xm, i_m_next), di
    wn, zeta = tv[TV.current_loop_rad_s], tv[TV.current_loop_damping]

    def rhs(z):
        i_m, di_m = z[nm], z[nm + 1]
        return ca.vertcat(mechanics_rhs(z[:nm], i_m, c_em, p, tv, variants), di_m, wn**2 * (i_in - i_m) - 2 * zeta * wn * di_m)

    z = rk4(rhs, ca.vertcat(xb, di), p.Ts, SUBSTEPS)
    return z[: bench.NX], z[bench.NX]


def twin_nx(variants=()) -> int:
    """Size of the twin's state: the bench's alone, or TWIN_STATES with any variant on."""
    return len(TWIN_STATES) if variants else bench.NX


def _suffix(variants) -> str:
    return "".join("_" + v for v in VARIANTS if v in variants)


@cache
def plant_step(variants: tuple[str, ...] = ()) -> ca.Function:
    """(x, u = PLANT_INPUTS, c_em, theta, twin) -> (x_next, PLANT_SENSORS): the rig as seen from CAN.

    ``variants`` (:func:`variants` of a truth): the structural variants switched on; x is the
    bench state (``bench.STATES``) without any, TWIN_STATES with some. Backlash: the angle sensor
    sees the lever through a play of ``backlash`` (it moves only when the lever pushes it at either
    side). Latency: the readings sent are those of the previous tick (its raw values and noise
    samples are held in the state; at rest before the first tick)."""
    unknown = set(variants) - set(VARIANTS)
    if unknown:
        raise ValueError(f"unknown twin variants {sorted(unknown)} (known: {', '.join(VARIANTS)})")
    variants = tuple(v for v in VARIANTS if v in variants)
    theta = theta_symbol()
    p = ParamView(theta)
    x = ca.SX.sym("x", twin_nx(variants))
    xb = x[: bench.NX]
    u = ca.SX.sym("u", len(PLANT_INPUTS))
    cem = ca.SX.sym("c_em")
    tv = ca.SX.sym("twin", len(TWIN_VECTOR))
    i_in = bench.saturate_current(u[U.i_cmd_A], p)
    if not variants:
        out = dict(zip(("theta_m_rad", "force_N", "p_a_Pa", "p_b_Pa", "theta_l_rad"), sensors(xb, cem, u, tv, p)))
        out["i_in_A"] = i_in
        xn, _ = twin_bench_step(x, i_in, cem, p, tv, variants)
    else:
        th_l = bench.lever_angle(xb, p)
        if "stribeck" in variants:
            f_ext = -stribeck_friction(xb[: bench.NX_MECH], cem, p, tv)
            F_p = bench.load_cell_force(xb, 0, cem, p, friction=False, f_ext=f_ext)
        else:
            F_p = bench_measurements(xb, cem, p)[1]
        half = tv[TV.backlash_rad] / 2
        th_seen = ca.fmin(ca.fmax(x[TX.theta_seen_rad], th_l - half), th_l + half) if "backlash" in variants else th_l
        raw = ca.vertcat(th_seen, F_p, xb[bench.IX["p_h_Pa"]], u[U.noise_angle], u[U.noise_force], u[U.noise_p_a], u[U.noise_p_b])
        sent = x[TX.held_theta_rad : TX.held_noise_p_b + 1] if "latency" in variants else raw
        out = dict(zip(("theta_m_rad", "force_N", "p_a_Pa", "p_b_Pa"), readings(sent[0], sent[1], sent[2], sent[3:], tv)))
        out["theta_l_rad"], out["i_in_A"] = th_l, i_in
        xb_next, di_next = twin_bench_step(x, i_in, cem, p, tv, variants)
        xn = ca.vertcat(xb_next, di_next, th_seen, raw)
    return ca.Function(
        "twin_plant_step" + _suffix(variants),
        [x, u, cem, theta, tv],
        [xn, ca.vertcat(*(out[n] for n in PLANT_SENSORS))],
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
def sweep_step(variants: tuple[str, ...] = ()) -> ca.Function:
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

    st = modes.structure("none")
    theta = theta_symbol()
    p = ParamView(theta)
    variants = tuple(v for v in VARIANTS if v in variants)
    nxp = twin_nx(variants)
    x = ca.SX.sym("x", nxp + st.nx)
    u = ca.SX.sym("u", 5)
    cem = ca.SX.sym("c_em")
    co = ca.SX.sym("coeffs", modes.n_coeffs(st))
    tv = ca.SX.sym("twin", len(TWIN_VECTOR))
    xb = x[:nxp]
    plant = plant_step(variants)
    theta_ref, noise = u[0], u[1:]  # the sweep's u: theta_ref, then PLANT_INPUTS' noise samples
    _, sens = plant(xb, ca.vertcat(0, noise), cem, theta, tv)  # the readings of x_k do not depend on the current
    angle_deg, force_N, p_a_bar, p_b_bar = sensor_frame(sens)
    xc_next, out = modes.controller_step(x[nxp:], theta_ref, angle_deg / DEG_PER_RAD, co, st, p)
    i_drive = frame_value(out["i_in"], "DRIVE_CMD", "DRV_Current")
    xn, _ = plant(xb, ca.vertcat(i_drive, noise), cem, theta, tv)
    y = ca.vertcat(theta_ref, angle_deg, force_N, p_a_bar, p_b_bar, i_drive, sens[S.theta_l_rad])  # SWEEP_OUTPUTS
    return ca.Function(
        "twin_sweep_step" + _suffix(variants),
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
    from .inputs import bounded, violation
    from .scenario import MAX_CEM_N_S_M, MAX_DURATION_S

    two = f"must be > 0 and <= {MAX_DURATION_S:g} s (at least 2 samples of {Ts:g} s)"
    bounded("duration_s", duration_s, 0.0, MAX_DURATION_S, "s", low_open=True, say="{label} {value}: " + two)
    if round(duration_s / Ts) < 2:
        raise UserError(f"duration_s {duration_s}: {two}", "duration_s")
    bounded("amplitude_deg", amplitude_deg, 0.0, 10.0, "deg", low_open=True, say="{label} {value}: must be in {range}")
    band = f"sweep band {f0_hz}-{f1_hz} Hz: need 0 < f0 < f1 <= {0.25 / Ts:g} Hz (4 samples a period)"
    if violation(f0_hz, 0.0, low_open=True) or violation(f1_hz, f0_hz, 0.25 / Ts, low_open=True):
        raise UserError(band)
    if chirp not in ("lin", "log"):
        raise UserError(f"chirp {chirp}: unknown (use lin or log)", "chirp")
    bounded("c_em_N_s_m", c_em, 0.0, MAX_CEM_N_S_M, say="{label} {value}: REmSA damping must be >= 0 and <= {hi:g} N*s/m")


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
    from .sim.simulate import check_memory

    # the reference, noise and stacked input (10), the outputs and the recording's 7 columns, twice (copies)
    check_memory(round(duration_s / Ts), 2 * (10 + len(SWEEP_OUTPUTS) + 7), f"duration_s = {duration_s:g} s at Ts = {Ts:g} s")
    ref = sweep_reference_rad(Ts, amplitude_deg, f0_hz, f1_hz, chirp, duration_s)
    n = len(ref)
    noise = sweep_noise(seed, n)
    theta = np.array(eff.vector())
    coeffs = design_coeffs(theta, "none")
    step = sweep_step(variants(eff))
    loop = compiled_loop(step)
    x0 = np.zeros(step.size1_in(0))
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
