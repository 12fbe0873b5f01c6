"""Linear analysis of the one discrete step function: HiL poles (Fig 6) and bench FRF (Fig 5).

Both come from the Jacobians of the same CasADi step functions that ``simulate`` runs, taken at
rest (where the eq (13) saturation is inactive), so analysis and simulation cannot disagree
about the model. Discrete poles z are mapped to s = ln(z)/Ts.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import casadi as ca
import numpy as np

from .models import control, road
from .models import modes as mode_registry
from .models.hil import BENCH_LOOP_OUTPUTS, design_coeffs, hil_model  # noqa: F401 (design_coeffs: part of this module's API)
from .params import PAPER_LOADS_N_S_M, Params
from .scenario import DEFAULT_ROAD


@cache
def _hil_jacobian(mode: str) -> ca.Function:
    m = hil_model(mode)
    x = ca.SX.sym("x", m.nx)
    scen = ca.SX.sym("scen", 3)
    th = ca.SX.sym("th", len(Params.names()))
    co = ca.SX.sym("co", m.n_coeffs)
    xn, _ = m.hil_step(x, 0, scen, th, co)
    A = ca.substitute(ca.jacobian(xn, x), x, ca.DM.zeros(m.nx))
    return ca.Function("hil_A_" + mode, [scen, th, co], [A])


@cache
def _bench_loop_jacobians(mode: str) -> ca.Function:
    m = hil_model(mode)
    nx = m.bench_loop_step.size1_in(0)
    x = ca.SX.sym("x", nx)
    r = ca.SX.sym("r")
    cem = ca.SX.sym("cem")
    th = ca.SX.sym("th", len(Params.names()))
    co = ca.SX.sym("co", m.n_coeffs)
    xn, y = m.bench_loop_step(x, r, cem, th, co)
    yl = y[BENCH_LOOP_OUTPUTS.index("theta_l_rad")]
    at0 = (ca.vertcat(x, r), ca.DM.zeros(nx + 1))
    mats = [ca.substitute(ca.jacobian(e, v), *at0) for e, v in ((xn, x), (xn, r), (yl, x), (yl, r))]
    return ca.Function("bench_loop_ABCD_" + mode, [cem, th, co], mats)


def linear_params(params: Params) -> Params:
    """The parameters for linear analysis: Coulomb friction left out.

    A tanh-smoothed Coulomb force linearised at rest would act as a huge viscous damper
    (F_c/v_c); once the piston slides its incremental stiffness is zero, so the linear loop
    (poles, FRFs, G_p) is taken without it. Simulations keep it.
    """
    return params.replace(F_c=0.0) if params.bench.F_c else params


@dataclass(frozen=True)
class Pole:
    s: complex  # continuous-equivalent pole [1/s]

    @property
    def freq_hz(self) -> float:
        """Natural frequency |s|/(2 pi)."""
        return float(abs(self.s) / (2 * np.pi))

    @property
    def real_per_s(self) -> float:
        return float(self.s.real)

    @property
    def damping(self) -> float:
        return float(-self.s.real / abs(self.s)) if abs(self.s) > 0 else 1.0

    def as_dict(self) -> dict:
        return {"freq_hz": self.freq_hz, "real_per_s": self.real_per_s, "imag_rad_s": float(self.s.imag), "damping_ratio": self.damping}


def hil_poles(params: Params, mode: str, c_em: float, speed_kmh: float = DEFAULT_ROAD.speed_kmh, model: Params | None = None) -> list[Pole]:
    """All poles of the linearised HiL loop (Fig 4/7 with quarter car) at REmSA damping c_em.

    ``params`` is the plant; the compensation is designed from ``model`` (default: the plant).
    The road filter contributes its own real pole at -omega_0 (speed dependent); the others do
    not depend on the road.
    """
    omega0 = road.filter_pole_rad_s(speed_kmh, params.road.n_min)
    params = linear_params(params)
    co = design_coeffs(linear_params(model) if model is not None else params, mode)  # friction ff: see margins
    A = np.array(_hil_jacobian(mode)([c_em, 0.0, omega0], params.vector(), co))
    z = np.linalg.eigvals(A).astype(complex)
    z = z[np.abs(z) > 1e-12]  # exact zeros (deadbeat states) have no continuous equivalent
    return [Pole(complex(s)) for s in np.log(z) / params.controller.Ts]


def unstable_poles(poles: list[Pole]) -> list[Pole]:
    """Poles with positive real part, one per complex-conjugate pair (imaginary part >= 0)."""
    return sorted([p for p in poles if p.s.real > 0 and p.s.imag >= 0], key=lambda p: -p.s.real)


def stability_margin_per_s(poles: list[Pole]) -> float:
    """Largest real part of the loop poles [1/s]: negative means stable."""
    return max(p.s.real for p in poles)


def bench_frf(params: Params, mode: str, c_em: float, freqs_hz, model: Params | None = None) -> np.ndarray:
    """Closed-loop bench FRF theta_l/theta_l,ref (Fig 5) of the discrete loop at z = exp(j w Ts).

    ``params`` is the plant; the compensation is designed from ``model`` (default: the plant).
    """
    co = design_coeffs(linear_params(model or params), mode)
    params = linear_params(params)
    A, B, C, D = [np.array(M) for M in _bench_loop_jacobians(mode)(c_em, params.vector(), co)]
    Ts = params.controller.Ts
    n = A.shape[0]
    out = np.empty(len(freqs_hz), dtype=complex)
    for k, f in enumerate(np.asarray(freqs_hz, dtype=float)):
        z = np.exp(2j * np.pi * f * Ts)
        out[k] = (C @ np.linalg.solve(z * np.eye(n) - A, B)).item() + D.item()
    return out


def frf_peak(freqs_hz, H) -> dict:
    mag = 20 * np.log10(np.abs(H))
    k = int(np.argmax(mag))
    return {"freq_hz": float(freqs_hz[k]), "db": float(mag[k])}


def default_freqs(params: Params, n: int = 600) -> np.ndarray:
    return np.logspace(-1, np.log10(0.45 / params.controller.Ts), n)


def gp_report(params: Params) -> dict:
    """G_p (eq 15) derived from the model at c_em = gp_cem, in the paper's coefficient form."""
    from .models.symbols import ParamView

    num, den = control.gp_tf(ParamView(ca.DM(params.vector())))
    return control.gp_coefficients([float(c) for c in num], [float(c) for c in den])


def analyse(params: Params, cems=PAPER_LOADS_N_S_M, modes=None, freqs_hz=None, tuning=None) -> dict:
    """Poles and FRF peak for every compensation mode and c_em; JSON-ready.

    With a tuning, its controller runs every mode and its model designs the compensation.
    """
    from .tuning import controller_setup

    freqs = default_freqs(params) if freqs_hz is None else np.asarray(freqs_hz)
    rows = []
    for mode in modes or mode_registry.modes():
        for cem in cems:
            plant, model = controller_setup(params, mode, cem, tuning)
            poles = hil_poles(plant, mode, cem, model=model)
            H = bench_frf(plant, mode, cem, freqs, model=model)
            rows.append(
                {
                    "compensation": mode,
                    "cem": float(cem),
                    "unstable_poles": [p.as_dict() for p in unstable_poles(poles)],
                    "stability_margin_per_s": stability_margin_per_s(poles),
                    "frf_peak": frf_peak(freqs, H),
                }
            )
    gp_src = controller_setup(params, "mf", params.compensation.gp_cem, tuning)[1] if tuning else params
    return {"hil": rows, "gp": gp_report(gp_src)}
