"""ISO 8608 road profile: paper eq (14) in its dimensionally consistent form.

    dz_road/dt = -omega_0 z_road + b w(t),   omega_0 = 2 pi n_min v

Two named amplitude conventions set ``b`` and the discrete noise ``w_k = randn * scale``:

* ``iso8608`` (default): b = 2 pi sqrt(G_r v), w of unit ONE-SIDED PSD, i.e. in discrete time
  w_k = randn / sqrt(2 Ts). The spatial PSD is G_r / (n^2 + n_min^2) ~= G_d(n0) (n0/n)^2.
* ``paper``: eq (14) exactly as printed, b = 2 pi sqrt(G_r) v, driven by unit-variance samples at
  every step (w_k = randn). It equals iso8608 scaled in amplitude by sqrt(v) sqrt(2 Ts)
  (about 0.099 at 70 km/h and Ts = 0.25 ms); it reproduces the paper's operating point.

G_r = G_d(n0) n0^2 with n0 = 0.1 cycles/m (class B: 6.4e-7, the paper's value).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from ..errors import UserError
from ..scenario import CONVENTIONS, ISO8608_GD_N0  # noqa: F401 (the road's value data live with the Road type)

if TYPE_CHECKING:
    from ..params import Params


def road_rhs(z_road, w, b, omega0):
    """Eq (14), consistent form: dz_road/dt = -omega_0 z_road + b w [m/s]."""
    return -omega0 * z_road + b * w


def roughness_coefficient(road_class: str, n0: float) -> float:
    """G_r = G_d(n0) n0^2 [m] for an ISO 8608 class A..H."""
    key = road_class.strip().upper()
    if key not in ISO8608_GD_N0:
        raise UserError(f"road_class {road_class}: unknown ISO 8608 class (use one of A-H)", "road_class")
    return ISO8608_GD_N0[key] * n0**2


def speed_m_s(speed_kmh: float) -> float:
    if not (isinstance(speed_kmh, (int, float)) and math.isfinite(speed_kmh) and speed_kmh > 0):
        raise UserError(f"speed_kmh {speed_kmh}: must be a positive number of km/h", "speed_kmh")
    return speed_kmh / 3.6


def filter_pole_rad_s(speed_kmh: float, n_min: float) -> float:
    """The road filter's pole omega_0 = 2 pi n_min v [rad/s] (the lowest spatial frequency at speed v)."""
    return 2 * math.pi * n_min * speed_m_s(speed_kmh)


def road_coefficients(road_class: str, speed_kmh: float, convention: str, n0: float, n_min: float, Ts: float):
    """(b, omega_0, noise_scale): the filter gain, pole [rad/s] and the factor on randn samples."""
    if convention not in CONVENTIONS:
        raise UserError(f"road_convention {convention}: unknown (use one of {', '.join(CONVENTIONS)})", "road_convention")
    v = speed_m_s(speed_kmh)
    G_r = roughness_coefficient(road_class, n0)
    omega0 = filter_pole_rad_s(speed_kmh, n_min)
    if convention == "iso8608":
        return 2 * math.pi * math.sqrt(G_r * v), omega0, 1.0 / math.sqrt(2 * Ts)
    return 2 * math.pi * math.sqrt(G_r) * v, omega0, 1.0


class RoadCoefficients(NamedTuple):
    """The road filter of a scenario: gain b, pole omega_0 [rad/s], factor on randn samples."""

    gain: float
    omega0_rad_s: float
    noise_scale: float


def coefficients(params: Params, road_class: str, speed_kmh: float, convention: str) -> RoadCoefficients:
    """:func:`road_coefficients` with the parameter file's road (n0, n_min) and sample time."""
    return RoadCoefficients(*road_coefficients(road_class, speed_kmh, convention, params.road.n0, params.road.n_min, params.controller.Ts))


def amplitude_ratio_paper_to_iso(speed_kmh: float, Ts: float) -> float:
    """Amplitude ratio of the ``paper`` convention to ``iso8608``: sqrt(v) sqrt(2 Ts)."""
    return math.sqrt(speed_m_s(speed_kmh)) * math.sqrt(2 * Ts)


def white_noise(n_steps: int, seed: int) -> np.ndarray:
    """Seeded, reproducible standard-normal samples (numpy PCG64)."""
    return np.random.default_rng(seed).standard_normal(n_steps)


def iso_spatial_psd(n, road_class: str, n0: float, waviness: float = 2.0):
    """ISO 8608 reference spatial displacement PSD G_d(n) = G_d(n0) (n/n0)^-w [m^3]."""
    return ISO8608_GD_N0[road_class.upper()] * (np.asarray(n) / n0) ** (-waviness)
