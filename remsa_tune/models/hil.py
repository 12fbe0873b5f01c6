"""The HiL loop of Fig 4 / Fig 7 as ONE discrete-time step function at Ts.

Sequence of one step k (what the real-time target does every 0.25 ms):

1. sample the bench: lever angle theta_l (eq 11) and load-cell force F_p (eq 10);
2. real-time model: stroke reference theta_l,ref = (z_s - z_u)/l_r (eq 12), compensation and
   PID give the current command, saturated by the drive (eq 13);
3. the bench integrates eqs (1)-(3) over Ts with that current held (RK4);
4. the quarter car (eqs 4-5) and road (eq 14) integrate over Ts with F_p and the road noise
   sample held (RK4).

``rt_step`` is steps 1-2 and 4 (the code that runs on the real-time target and that code
generation emits, see ``codegen.build.rt_tick``); ``hil_step`` closes it with the bench model. ``bench_loop_step`` is the
position-controlled bench alone with an external reference (Fig 5, sweeps).
All take the flat parameter vector ``theta`` (see :class:`remsa_tune.params.Params`) and the
controller coefficient vector from ``design`` as inputs, so one compiled function serves any
parameter set.
"""

from __future__ import annotations

from functools import cache

import casadi as ca
import numpy as np

from . import bench, modes, observer, quarter_car, road
from .bench import bench_step  # the bench over one tick (its home is models.bench; used here by name)
from .lti import rk4
from .symbols import ParamView, theta_symbol

HIL_OUTPUTS = (
    "theta_ref_rad",
    "theta_d_rad",
    "theta_l_rad",
    "i_cmd_A",
    "i_in_A",
    "i_ff_A",
    "F_p_N",
    "z_road_m",
    "z_s_m",
    "z_u_m",
    "x_p_m",
    "v_p_m_s",
    "p_h_Pa",
    "i_r_A",
)
BENCH_LOOP_OUTPUTS = ("theta_ref_rad", "theta_d_rad", "theta_l_rad", "i_cmd_A", "i_in_A", "F_p_N", "p_h_Pa")
SCENARIO = ("c_em_N_s_m", "road_gain", "omega0_rad_s")
RT_OUTPUTS = ("theta_ref_rad", "theta_d_rad", "i_cmd_A", "i_in_A", "i_ff_A")  # rt_step's y
MEASUREMENTS = ("theta_l_rad", "F_p_N")  # what the real-time side samples (rt_step's meas)
#: hil_step_u's per-step input u: the road sample, the sensor noise, and the REmSA damping of the tick
#: (a c_em profile: the plant's damping and what the self-scheduling step receives alike)
HIL_INPUTS = ("road_white_noise", "angle_noise_rad", "force_noise_N", "c_em_N_s_m")


def bench_measurements(xb, c_em, p):
    """What the rig's sensors give at the start of a step: (theta_l [rad], F_p [N]).

    dv_p/dt in eq (10) does not depend on the input current (eq 3), so F_p is a function of the
    bench state alone.
    """
    return bench.lever_angle(xb, p), bench.load_cell_force(xb, 0, c_em, p)


def vehicle_step(xv, F_p, w, b, omega0, p):
    """Quarter car + road over one Ts with F_p and the noise sample held: RK4 of eqs (4), (5), (14).
    ``F_p`` may be a function (x_q, z_road, dz_road) -> F_p of the stage state instead (a prediction)."""

    def rhs(x):
        z_r = x[quarter_car.NX]
        dz_r = road.road_rhs(z_r, w, b, omega0)
        f = F_p(x[: quarter_car.NX], z_r, dz_r) if callable(F_p) else F_p
        return ca.vertcat(quarter_car.quarter_car_rhs(x[: quarter_car.NX], f, z_r, dz_r, p), dz_r)

    return rk4(rhs, xv, p.Ts)


def preview_size(n_preview: int) -> int:
    """The size of the step's road input: 1 (w_k), or H + 2 ([w_k .. w_{k+H}, preview valid])."""
    return n_preview + 2 if n_preview else 1


def preview_inputs(n_preview: int) -> tuple[str, ...]:
    """The names of the preview's per-step inputs after HIL_INPUTS: the samples ahead and the flag."""
    return (*(f"road_white_noise_ahead_{j}" for j in range(1, n_preview + 1)), "preview_valid") if n_preview else ()


def followed_force(c_em, p):
    """(x_q, z_road, dz_road) -> the load-cell force F_p (eq 10) if the bench followed the stroke
    reference exactly: v_p = dz_s - dz_u (eqs 11, 12), its rate from the quarter car (eqs 4-5) with
    that same force (the REmSA inertia's algebraic loop, solved: the car is linear in F_p)."""
    m_eq, c_load = bench.remsa_force_on_piston_coeffs(c_em, p)

    def force(xq, z_r, dz_r):
        a0 = quarter_car.quarter_car_rhs(xq, 0, z_r, dz_r, p)
        a1 = quarter_car.quarter_car_rhs(xq, 1, z_r, dz_r, p)
        rel0, per_N = a0[1] - a0[3], (a1[1] - a1[3]) - (a0[1] - a0[3])  # relative acceleration, and per newton
        return (-c_load * (xq[1] - xq[3]) - m_eq * rel0) / (1 + m_eq * per_N)

    return force


def preview_references(xv, F_p, w, b, omega0, p, n_preview: int):
    """[theta_ref at k, k+1, .., k+H+1, valid]: the stroke reference (eq 12) predicted by the quarter car
    and road (:func:`vehicle_step`, the step's own) from the state ``xv`` with the road samples ahead
    w = [w_k .. w_{k+H}, valid] and the force F_p (a value held, or a function of the state:
    :func:`followed_force`)."""
    refs = [quarter_car.stroke_reference(xv, p)]
    x = xv
    for j in range(n_preview + 1):
        x = vehicle_step(x, F_p, w[j], b, omega0, p)
        refs.append(quarter_car.stroke_reference(x, p))
    return ca.vertcat(*refs, w[n_preview + 1])


#: time constant [s] of each of the two filters through which a preview's predictor follows c_em
PREVIEW_DAMPING_FILTER_S = 0.005


def preview_controller(xv, xc, xq, meas, w, b, omega0, c_em, coeffs, st, p, comp, f_dist=None):
    """The controller step of a preview mode: (xc_next, outputs, xq_next).

    The references ahead come from ``xq``, a predictor's own quarter car and road that the step runs
    beside the real-time one (:func:`vehicle_step`, driven by ``comp.preview_force``: "model", the
    force of a bench that follows, or "measured", F_p). Its increments theta_ref,q(k+j) -
    theta_ref,q(k) are added to the real-time theta_ref(k). With the model force the prediction is
    a function of the road alone, so the bench's own response (the load cell's m_eq dv_p) does not
    come back through it, amplified by the lead, into the current. ``f_dist``: the disturbance
    observer's force to cancel (``controller_step``'s)."""
    # the predictor's damping: c_em through two first-order filters (PREVIEW_DAMPING_FILTER_S each).
    # A switch of c_em taken at once would change the whole predicted increment in one tick, a jump
    # of the reference that G_p^-1 G_d rings on (270 A commanded at 0 <-> 1500 N*s/m, 10 Hz)
    nv = quarter_car.NX + 1
    c1, c2 = xq[nv], xq[nv + 1]
    alpha = p.Ts / (PREVIEW_DAMPING_FILTER_S + p.Ts)
    c1_next, c2_next = c1 + alpha * (c_em - c1), c2 + alpha * (c1 - c2)
    force = meas[1] if comp.preview_force == "measured" else followed_force(c2, p)
    refs_q = preview_references(xq[:nv], force, w, b, omega0, p, comp.n_preview)
    n_refs = comp.n_preview + 2
    refs = ca.vertcat(quarter_car.stroke_reference(xv, p) + refs_q[:n_refs] - refs_q[0], refs_q[n_refs])
    xc_next, out = modes.controller_step(xc, refs, meas[0], coeffs, st, p, c_em, f_dist)
    return xc_next, out, ca.vertcat(vehicle_step(xq[:nv], force, w[0], b, omega0, p), c1_next, c2_next)


class HilModel:
    """Symbolic functions of the HiL loop for one compensation mode (``models.modes.REGISTRY``)."""

    def __init__(self, mode: str = "mf"):
        self.structure = modes.structure(mode)
        self.mode = mode
        st = self.structure
        theta = theta_symbol()
        p = ParamView(theta)
        self.n_coeffs = modes.n_coeffs(st)
        self.design = ca.Function("design_" + mode, [theta], [modes.design_vector(p, mode)], ["theta"], ["coeffs"])
        coeffs = ca.SX.sym("coeffs", self.n_coeffs)
        #: road samples ahead the step takes (the mode's n_preview); its road input is then the
        #: vector road_preview = [w_k .. w_{k+H}, preview valid] (n_road = H + 2), else the scalar w
        self.n_preview = modes.compensation(mode).n_preview
        nv = quarter_car.NX + 1
        comp = modes.compensation(mode)
        #: the disturbance observer's states (``models.observer``; modes that declare one), last in x_rt
        self.n_obs = observer.NX if comp.observer else 0
        #: x_rt = [vehicle + road, the controller's states, (preview modes) the predictor's vehicle + road
        #: and its two damping filter states, (observer modes) the observer's bench and disturbance]
        self.nx_rt = nv + st.nx + (nv + 2 if self.n_preview else 0) + self.n_obs
        self.nx = bench.NX + self.nx_rt
        self.n_road = preview_size(self.n_preview)
        self.road_input = "road_preview" if self.n_preview else "w"
        #: hil_step_u's u: HIL_INPUTS, then the samples ahead and the flag (preview modes only)
        self.hil_inputs = HIL_INPUTS + preview_inputs(self.n_preview)

        # --- real-time step (quarter car + road + compensation + PID) ---
        xrt = ca.SX.sym("x_rt", self.nx_rt)
        meas = ca.SX.sym("meas", 2)  # theta_l [rad], F_p [N]
        w = ca.SX.sym(self.road_input, self.n_road)
        scen = ca.SX.sym("scenario", len(SCENARIO))
        c_em, b, omega0 = scen[0], scen[1], scen[2]
        xv = xrt[:nv]
        xc = xrt[nv : nv + st.nx]
        theta_ref = quarter_car.stroke_reference(xv, p)
        xv_next = vehicle_step(xv, meas[1], w[0], b, omega0, p)
        f_dist = None
        if self.n_obs:  # the observer: corrected with this tick's readings; its force cancelled through H_F
            co_m = st.layout.unpack(coeffs[: st.layout.size])
            xo = observer.correct(xrt[self.nx_rt - self.n_obs :], meas, c_em, co_m, p)
            f_dist = observer.cancelled_force(xo, co_m)
        if self.n_preview:
            xq = xrt[nv + st.nx : nv + st.nx + nv + 2]
            xc_next, out, xq_next = preview_controller(xv, xc, xq, meas, w, b, omega0, c_em, coeffs, st, p, comp, f_dist)
            xc_next = ca.vertcat(xc_next, xq_next)
        else:
            xc_next, out = modes.controller_step(xc, theta_ref, meas[0], coeffs, st, p, c_em, f_dist)
        if self.n_obs:  # predicted with the current the drive is commanded (saturated) and the tick's c_em
            xc_next = ca.vertcat(xc_next, observer.predict(xo, out["i_in"], c_em, co_m, p))
        rt_y = ca.vertcat(theta_ref, out["theta_d"], out["i_cmd"], out["i_in"], out["i_ff"])
        self.rt_step = ca.Function(
            "rt_step_" + mode,
            [xrt, meas, w, scen, theta, coeffs],
            [ca.vertcat(xv_next, xc_next), out["i_in"], rt_y],
            ["x_rt", "meas", self.road_input, "scenario", "theta", "coeffs"],
            ["x_rt_next", "i_in", "y"],
        )

        # --- full HiL step: rt_step closed with the bench model ---
        # (hil_step_noisy adds sensor noise [angle rad, force N] to what the real-time side
        # measures; the linear covariance uses it to see the current that sensor noise costs)
        x = ca.SX.sym("x", self.nx)
        noise = ca.SX.sym("sensor_noise", 2)
        xb = x[: bench.NX]
        th_l, F_p = bench_measurements(xb, c_em, p)
        xrt_next, i_in, y_rt = self.rt_step(x[bench.NX :], ca.vertcat(th_l, F_p) + noise, w, scen, theta, coeffs)
        xb_next = bench_step(xb, i_in, c_em, p)
        y = ca.vertcat(
            y_rt[0],
            y_rt[1],
            th_l,
            y_rt[2],
            y_rt[3],
            y_rt[4],
            F_p,
            x[bench.NX + quarter_car.NX],
            x[bench.NX],
            x[bench.NX + 2],
            xb[0],
            xb[3],
            xb[2],
            bench.remsa_current(xb, c_em, p),
        )
        self.hil_step_noisy = ca.Function(
            "hil_step_noisy_" + mode,
            [x, w, noise, scen, theta, coeffs],
            [ca.vertcat(xb_next, xrt_next), y],
            ["x", self.road_input, "sensor_noise", "scenario", "theta", "coeffs"],
            ["x_next", "y"],
        )
        u3 = ca.SX.sym("u", len(self.hil_inputs))  # HIL_INPUTS: the road sample, the sensor noise, c_em; then the preview
        w_u = ca.vertcat(u3[0], u3[len(HIL_INPUTS) :]) if self.n_preview else u3[0]
        xu, yu = self.hil_step_noisy(x, w_u, u3[1:3], ca.vertcat(u3[3], scen[1:]), theta, coeffs)
        self.hil_step_u = ca.Function(
            "hil_step_u_" + mode, [x, u3, scen, theta, coeffs], [xu, yu], ["x", "u", "scenario", "theta", "coeffs"], ["x_next", "y"]
        )
        xn0, y0 = self.hil_step_noisy(x, w, ca.DM.zeros(2), scen, theta, coeffs)
        self.hil_step = ca.Function(
            "hil_step_" + mode,
            [x, w, scen, theta, coeffs],
            [xn0, y0],
            ["x", self.road_input, "scenario", "theta", "coeffs"],
            ["x_next", "y"],
        )

        # --- position-controlled bench with an external reference (Fig 5, sweeps) ---
        # (bench_loop_step_noisy: u = [theta_ref, angle-sensor noise, drive-current disturbance]: the
        # angle noise reaches the PID only; the current disturbance [A] is what the drive applies
        # beyond the command, e.g. the rounding of the command to the drive frame's resolution)
        xl = ca.SX.sym("x", bench.NX + st.nx)
        ul = ca.SX.sym("u", 3)
        cem = ca.SX.sym("c_em")
        xb = xl[: bench.NX]
        th_l, F_p = bench_measurements(xb, cem, p)
        xc_next, out = modes.controller_step(xl[bench.NX :], ul[0], th_l + ul[1], coeffs, st, p, cem)
        xb_next = bench_step(xb, out["i_in"] + ul[2], cem, p)
        yl = ca.vertcat(ul[0], out["theta_d"], th_l, out["i_cmd"], out["i_in"], F_p, xb[bench.IX["p_h_Pa"]])
        self.bench_loop_step_noisy = ca.Function(
            "bench_loop_step_noisy_" + mode,
            [xl, ul, cem, theta, coeffs],
            [ca.vertcat(xb_next, xc_next), yl],
            ["x", "u", "c_em", "theta", "coeffs"],
            ["x_next", "y"],
        )
        ref = ca.SX.sym("theta_ref")
        xn_l, y_l = self.bench_loop_step_noisy(xl, ca.vertcat(ref, 0, 0), cem, theta, coeffs)
        self.bench_loop_step = ca.Function(
            "bench_loop_step_" + mode,
            [xl, ref, cem, theta, coeffs],
            [xn_l, y_l],
            ["x", "theta_ref", "c_em", "theta", "coeffs"],
            ["x_next", "y"],
        )


@cache
def hil_model(mode: str = "mf") -> HilModel:
    """Cached :class:`HilModel` per compensation mode (building costs ~20 ms)."""
    return HilModel(mode)


def design_coeffs(params, mode: str) -> np.ndarray:
    """The controller coefficients that ``params`` (the design model: Params or its vector) give. A mode
    with a disturbance observer gets its Kalman gain from Params' [sensors] (``observer.fill_gain``);
    from a bare vector it is left 0 (an observer that never corrects)."""
    vec = params.vector() if hasattr(params, "vector") else params
    coeffs = np.array(hil_model(mode).design(vec)).ravel()
    if hil_model(mode).n_obs and hasattr(params, "sensors"):
        coeffs = observer.fill_gain(coeffs, params, modes.structure(mode).layout)
    return coeffs
