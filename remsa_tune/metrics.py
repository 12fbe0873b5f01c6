"""Performance figures: fit ratio (eq 17), RMS and saturation statistics."""

from __future__ import annotations

import numpy as np


def fit_ratio_pct(reference, measured) -> float:
    """Eq (17): g = (1 - ||ref - meas|| / ||ref - mean(ref)||) * 100 [%] (MATLAB ``compare`` fit)."""
    ref = np.asarray(reference, dtype=float)
    meas = np.asarray(measured, dtype=float)
    if ref.shape != meas.shape or ref.size == 0:
        raise ValueError("fit_ratio_pct: reference and measured must be non-empty and of equal length")
    spread = np.linalg.norm(ref - ref.mean())
    if spread == 0:
        return float("nan")
    return float((1.0 - np.linalg.norm(ref - meas) / spread) * 100.0)


def rms(x) -> float:
    x = np.asarray(x, dtype=float)
    return float(np.sqrt(np.mean(x**2))) if x.size else float("nan")


def saturated_pct(i_cmd, i_sat: float) -> float:
    """Share of samples [%] where the commanded current exceeds the drive limit."""
    i_cmd = np.asarray(i_cmd, dtype=float)
    return float(np.mean(np.abs(i_cmd) > i_sat) * 100.0) if i_cmd.size else float("nan")
