"""Road profiles from files, and the road input sequence a step takes (issue 16).

A file gives z_road over time (columns ``time_s, z_road_m``) or over distance (``distance_m,
z_road_m``, driven at the scenario's speed), as CSV (any compression pandas infers), Parquet or
MATLAB .mat (variables of those names). It is resampled linearly to the tick.

No new road path in the step: with road_gain b = 1 and omega0 = 0 the step's road state
integrates dz_road/dt = w (eq 14), and RK4 with w held is exact for a pure integrator, so the file
road is the sequence w_k = (z_{k+1} - z_k) / Ts and the quarter car sees the file's z_road (taken
relative to its first sample: the step's road state starts at 0) to rounding.

:func:`road_sequence` gives the step's road input for every tick of a run, for any mode: the
scalar w_k, or for a preview mode (``HilModel.n_preview`` = H) the rows [w_k .. w_{k+H}, valid].
Beyond the end of the known road the samples are zeros and valid = 0: the step falls back to
causal compensation (and the road stays at its last height).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import UserError
from .models import road

TIME_COLUMNS = ("time_s", "z_road_m")
DISTANCE_COLUMNS = ("distance_m", "z_road_m")


def _columns(path: Path) -> dict:
    from .inputs import regular_file

    regular_file(path, "road file", max_bytes=None)  # a FIFO or /dev/zero would be read for ever
    suffix = path.name.lower()
    try:
        if suffix.endswith(".mat"):
            from scipy.io import loadmat

            raw = loadmat(path)
            return {k: np.asarray(v, dtype=float).ravel() for k, v in raw.items() if not k.startswith("__")}
        import pandas as pd

        df = pd.read_parquet(path) if suffix.endswith(".parquet") else pd.read_csv(path)
        return {str(c).strip(): df[c].to_numpy(dtype=float) for c in df.columns}
    except (OSError, ValueError, TypeError, KeyError, NotImplementedError) as exc:
        why = str(exc).splitlines()[0] if str(exc) else ""
        raise UserError(f"road_file {path}: cannot read it ({type(exc).__name__}: {why})", "road_file") from None


def load_profile(path: str | Path, speed_kmh: float) -> tuple[np.ndarray, np.ndarray]:
    """(time [s], z_road [m]) of a road file; a distance profile is driven at ``speed_kmh``."""
    path = Path(path)
    cols = _columns(path)
    if "z_road_m" not in cols or not ({"time_s", "distance_m"} & cols.keys()):
        raise UserError(
            f"road_file {path}: needs the columns {', '.join(TIME_COLUMNS)} or {', '.join(DISTANCE_COLUMNS)};"
            f" has {', '.join(cols) or 'none'}",
            "road_file",
        )
    z = cols["z_road_m"]
    t = cols["time_s"] if "time_s" in cols else cols["distance_m"] / road.speed_m_s(speed_kmh)
    if len(t) < 2 or len(t) != len(z) or not (np.all(np.isfinite(t)) and np.all(np.isfinite(z))):
        raise UserError(f"road_file {path}: needs at least two rows of finite numbers", "road_file")
    if np.any(np.diff(t) <= 0):
        raise UserError(f"road_file {path}: time (or distance) must increase from row to row", "road_file")
    return t - t[0], z


def increments(t, z, Ts: float) -> np.ndarray:
    """w_k = (z_{k+1} - z_k) / Ts [m/s] of the profile resampled at k Ts (k Ts within the file),
    relative to its first sample."""
    n = int(np.floor(t[-1] / Ts + 1e-9)) + 1
    zk = np.interp(np.arange(n) * Ts, t, z)
    return np.diff(zk) / Ts


def road_sequence(scenario, params, n: int, n_preview: int = 0):
    """(W, road_gain, omega0, known): the step's road input for each of n ticks of ``scenario``
    (its ``road_file`` or its seeded ISO 8608 generator on ``params``' road), W of shape (n,) for a
    causal step or (n, H + 2) = [w_k .. w_{k+H}, valid] for a preview step; ``known`` is the
    number of road samples the test knows (a file's length; n + H for the generator)."""
    H = n_preview
    if getattr(scenario, "road_file", None):
        t, z = load_profile(scenario.road_file, scenario.speed_kmh)
        w, b, omega0 = increments(t, z, params.controller.Ts), 1.0, 0.0
    else:
        b, omega0, scale = road.coefficients(params, scenario.road_class, scenario.speed_kmh, scenario.road_convention)
        w = road.white_noise(n + H, scenario.seed) * scale  # the first n: the causal run's own samples
    known = len(w)
    padded = np.zeros(n + H)
    padded[: min(known, n + H)] = w[: n + H]
    if not H:
        return padded[:n], b, omega0, known
    W = np.empty((n, H + 2))
    for j in range(H + 1):
        W[:, j] = padded[j : j + n]
    W[:, H + 1] = (np.arange(n) + H < known).astype(float)  # every sample of the window is known
    return W, b, omega0, known
