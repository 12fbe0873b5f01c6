"""Verification of a deployed build on a plant that is not the model: a separately written bench.

``drive_build`` loads a codegen build folder exactly as deployed (its own theta, coefficients and
limits: ``codegen.binding.RtStep``) and drives it tick by tick against the digital twin's plant
(``twin.plant_step``: the bench with its truth file's seal friction, pump leakage, oil temperature,
drive lag, noisy and quantised sensors, and the structural variants the truth file selects:
Stribeck friction with stiction, sensor latency, a second-order current loop, backlash). Nothing is
redesigned for the load: the c_em of every tick goes to the plant and to the step alike, as the
rig sends it in REMSA_CMD. The loop is plain Python around two compiled functions, so it is
independent of the simulation engine that the tuning was optimised on.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from . import metrics, twin
from .codegen.binding import RtStep
from .models.control import DEG_PER_RAD
from .models.hil import RT_OUTPUTS
from .names import index_map
from .params import Params
from .road_file import road_sequence
from .sim.compiled import NativeFunction
from .sim.simulate import Scenario

Y = index_map("Output", RT_OUTPUTS)


def drive_build(
    folder: str | Path,
    truth: Params,
    scenario: Scenario,
    road_params: Params | None = None,
    signals: dict | None = None,
    withdraw_preview: bool = False,
) -> dict:
    """Run the build in ``folder`` for ``scenario`` (its c_em profile, road and seed) on the twin of
    ``truth``; the figures of the run (``metrics``: g, RMS, applied and commanded peaks, time at the limit).

    ``road_params``: the parameters the road coefficients come from (default: the truth's; the
    road is a test input, the same for every controller). ``signals``: a dict that, if given, receives
    the run's per-tick signals (the step's outputs RT_OUTPUTS, the lever angle, the applied current).
    ``withdraw_preview``: a preview step gets no samples ahead and its flag down from the first tick."""
    sc = scenario.validate()
    rt = RtStep.from_build(folder)
    plant = twin.effective_params(truth)
    Ts = plant.controller.Ts
    n = int(round(sc.duration_s / Ts))
    w, b, om, _ = road_sequence(sc, road_params or plant, n, rt.n_preview)  # rows [w_k .. w_{k+H}, valid] for a preview step
    cem = sc.cem_samples(n, Ts).tolist()
    if withdraw_preview and rt.n_preview:
        w = np.array(w, dtype=float)
        w[:, 1:] = 0.0
    w = w.tolist()
    rt.set_scenario(float(cem[0]), b, om)
    nf = NativeFunction.of(twin.plant_step(twin.variants(plant)))  # (x_b, u, c_em, theta, twin) -> (x_b_next, sensors)
    xb, u, c_in, th_in, tv_in = nf.inputs
    xn, sens = nf.outputs
    th_in[:] = list(plant.vector())
    tv_in[:] = list(twin.twin_vector(plant))
    nx = len(xb)
    noise = np.random.default_rng([sc.seed, 2]).standard_normal((n, len(twin.PLANT_INPUTS) - 1)).tolist()
    out = {k: np.empty(n) for k in ("theta_ref_rad", "theta_l_rad", "i_cmd_A", "i_in_A")}
    if signals is not None:
        out |= {k: np.empty(n) for k in RT_OUTPUTS}
    S, i_cmd_at = twin.S, twin.U.i_cmd_A
    done = n
    for k in range(n):
        u[1:] = noise[k]
        u[i_cmd_at] = 0.0
        c_in[0] = rt.scen[0] = cem[k]
        nf.call()  # the readings at the start of the tick
        i_cmd = rt.step(sens[S.theta_m_rad], sens[S.force_N], sens[S.p_a_Pa], sens[S.p_b_Pa], w[k])
        theta_l = sens[S.theta_l_rad]
        u[i_cmd_at] = i_cmd
        nf.call()
        xb[:] = xn[:nx]
        out["theta_ref_rad"][k] = rt.y[Y.theta_ref_rad]
        out["theta_l_rad"][k] = theta_l
        out["i_cmd_A"][k] = rt.y[Y.i_cmd_A]
        out["i_in_A"][k] = sens[S.i_in_A]
        if signals is not None:
            for j, name in enumerate(RT_OUTPUTS):
                out[name][k] = rt.y[j]
        if not (abs(theta_l) < 1.0 and np.isfinite(i_cmd)):  # diverged (a lever beyond 57 deg)
            done = k + 1
            break
    sig = {k: v[:done] for k, v in out.items()}
    if signals is not None:
        signals.update(sig)
    return {
        "fit_ratio_pct": metrics.fit_ratio_pct(sig["theta_ref_rad"], sig["theta_l_rad"]) if done == n else float("nan"),
        "rms_current_A": metrics.rms(sig["i_in_A"]),
        "peak_current_A": float(np.max(np.abs(sig["i_in_A"]))),
        "peak_command_A": float(np.max(np.abs(sig["i_cmd_A"]))),
        "saturated_pct": metrics.saturated_pct(sig["i_cmd_A"], plant.bench.i_sat),
        "peak_lever_angle_deg": float(np.max(np.abs(sig["theta_l_rad"]))) * DEG_PER_RAD,
        "stable": done == n,
        "completed_steps": done,
        "c_em_N_s_m": (float(min(cem)), float(max(cem))),
        "scenario": replace(sc).__dict__ | {"cem_profile": sc.cem_profile.label() if sc.cem_profile else None},
    }
