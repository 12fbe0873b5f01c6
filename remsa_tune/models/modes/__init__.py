"""The registry of compensation modes: each mode is one module that declares its blocks
(:class:`~remsa_tune.models.control.Structure`), its design from the model parameters and its
part of the real-time step (:class:`Compensation`). A new mode is a new module here plus one
line below; every consumer (simulation, analysis, tuning, codegen, the rig, the CLI) reads the
modes from this registry.
"""

from __future__ import annotations

import casadi as ca

from ...errors import UserError
from .. import control as C
from . import inverse, mf, none, preview, preview_lq
from .base import Compensation

REGISTRY: dict[str, Compensation] = {m.name: m for m in (none.MODE, inverse.MODE, mf.MODE, preview.MODE, preview_lq.MODE)}


def modes() -> dict:
    """The registry: name -> :class:`Compensation`."""
    return REGISTRY


def compensation(mode: str) -> Compensation:
    reg = modes()
    if mode not in reg:
        raise UserError(f"compensation {mode}: unknown (use one of {', '.join(reg)})", "compensation")
    return reg[mode]


def structure(mode: str) -> C.Structure:
    return compensation(mode).structure


def n_coeffs(st: C.Structure) -> int:
    return st.layout.size + C.PID_LAYOUT.size


def design_vector(p, mode: str) -> ca.SX:
    """The controller coefficient vector of a compensation mode, designed from the model ``p``:
    the mode's own coefficients, then the PID's."""
    comp = compensation(mode)
    return ca.vertcat(comp.structure.layout.pack(comp.design(p)), C.PID_LAYOUT.pack(C.block_values("pid", C.pid_block(p))))


def controller_step(xc, theta_ref, theta_meas, coeffs, st: C.Structure, p, c_em=0.0, f_dist=None):
    """One Ts step of the compensated position controller (Fig 4 / Fig 7).

    theta_ref, theta_meas in rad; ``c_em`` [N*s/m] is the REmSA damping commanded this tick (a
    self-scheduling mode designs its compensation from it). Returns (xc_next, dict of outputs);
    i_in is the current the drive applies after the eq (13) saturation, with back-calculation
    anti-windup (gain K_aw) on the PID integrator. ``f_dist`` [N]: a force resisting the piston's
    motion that a mode with an observer cancels besides its own (``models.observer.cancelled_force``).
    """
    comp = compensation(st.mode)
    n = st.layout.size
    co = st.layout.unpack(coeffs[:n])
    pid = C.PID_LAYOUT.unpack(coeffs[n : n + C.PID_LAYOUT.size])
    xm, xp = xc[: st.n_mode], xc[st.n_mode : st.nx]
    extra = {} if f_dist is None else {"f_dist": f_dist}
    theta_d, i_ff, xm_next = comp.reference_and_feedforward(xm, theta_ref, c_em, co, p, **extra)
    e_deg = (theta_d - theta_meas) * C.DEG_PER_RAD
    i_pid, xp_next = C.block_step(pid, "pid", xp, e_deg)
    i_cmd = i_pid + i_ff
    i_in = C.bench.saturate_current(i_cmd, p)
    aw = ca.if_else(p.I > 0, p.Ts * p.K_aw * (i_in - i_cmd) / ca.fmax(p.I, 1e-300), 0)
    out = {"theta_d": theta_d, "i_ff": i_ff, "i_pid": i_pid, "i_cmd": i_cmd, "i_in": i_in, "e_deg": e_deg}
    return ca.vertcat(xm_next, xp_next + ca.vertcat(aw, 0)), out


__all__ = ["REGISTRY", "Compensation", "compensation", "controller_step", "design_vector", "modes", "n_coeffs", "structure"]
