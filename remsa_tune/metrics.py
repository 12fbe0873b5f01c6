"""Performance figures: fit ratio (eq 17), RMS, peak current and saturation statistics."""

from __future__ import annotations

import math

import numpy as np

from .limits import LEVER_ANGLE_LIMIT_DEG, Limits

#: the peak of a Gaussian signal as a multiple of its RMS: the largest of ~80,000 samples (20 s at 4 kHz)
PEAK_SIGMA = 4.3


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


def current_figures(i_in, i_cmd, i_sat: float) -> dict[str, float]:
    """The drive current's figures of a run, as every report names them in JSON:

    * ``rms_current_A``: RMS of the applied current i_in (after the drive's limit, eq 13);
    * ``peak_current_A``: largest |i_in|, the applied peak (at most i_sat);
    * ``peak_command_A``: largest |i_cmd|, the commanded peak (before the limit: what the
      controller asks for, which the limit hides from the applied one);
    * ``saturated_pct``: share of samples with |i_cmd| beyond i_sat (:func:`saturated_pct`).

    NaN for an empty run.
    """
    i_in = np.asarray(i_in, dtype=float)
    i_cmd = np.asarray(i_cmd, dtype=float)
    return {
        "rms_current_A": rms(i_in),
        "peak_current_A": float(np.max(np.abs(i_in))) if i_in.size else float("nan"),
        "peak_command_A": float(np.max(np.abs(i_cmd))) if i_cmd.size else float("nan"),
        "saturated_pct": saturated_pct(i_cmd, i_sat),
    }


#: share of time [%] the drive may sit at its current limit before a result is flagged
SATURATION_WARN_PCT = 1.0


def result_warnings(m: dict, i_sat_A: float | None = None, angle_limit_deg: float = LEVER_ANGLE_LIMIT_DEG) -> list[str]:
    """The reasons not to trust a result's figures, one sentence each (empty: none).

    ``m`` holds a run's figures: ``saturated_pct`` (share of samples with the commanded current
    beyond the drive limit) and ``peak_lever_angle_deg`` (largest |lever angle| demanded or
    reached). simulate, capability and the rig loop's summary put this list in their JSON as
    ``warnings`` and print each entry on stderr.
    """
    out = []
    sat = m.get("saturated_pct")
    if sat is not None and np.isfinite(sat) and sat > SATURATION_WARN_PCT:
        lim = f" at {i_sat_A:g} A" if i_sat_A is not None else ""
        out.append(
            f"the drive saturates{lim} {sat:.1f} % of the time (more than {SATURATION_WARN_PCT:g} %): "
            "g and the RMS current describe the saturation, not the bench"
        )
    ang = m.get("peak_lever_angle_deg")
    if ang is not None and np.isfinite(ang) and ang > angle_limit_deg:
        out.append(
            f"the stroke needs a lever angle of {ang:.1f} deg, beyond the bench's {angle_limit_deg:g} deg: "
            "the rig's watchdog would stop this test"
        )
    lo, hi = m.get("line_pressure_min_bar"), m.get("line_pressure_max_bar")
    wd = Limits()
    if lo is not None and np.isfinite(lo) and (lo < wd.pressure_min_bar or (hi is not None and hi > wd.pressure_max_bar)):
        out.append(
            f"the lines' pressure spans {lo:.1f} to {hi:.1f} bar, beyond the watchdog's {wd.pressure_min_bar:g} to "
            f"{wd.pressure_max_bar:g} bar: the rig's watchdog would stop this test"
        )
    return out


class RunningFit:
    """The fit ratio g of eq (17), ``metrics.fit_ratio_pct``, of every sample seen so far,
    updated block by block from running sums (shifted by the first reference sample, so the
    spread is not lost to cancellation)."""

    def __init__(self):
        self.n, self.shift, self.s1, self.s2, self.e2 = 0, None, 0.0, 0.0, 0.0

    def update(self, ref: np.ndarray, meas: np.ndarray) -> None:
        if ref.size == 0:
            return
        if self.shift is None:
            self.shift = float(ref[0])
        r = ref - self.shift
        self.n += ref.size
        self.s1 += float(r.sum())
        self.s2 += float(r @ r)
        e = ref - meas
        self.e2 += float(e @ e)

    @property
    def pct(self) -> float:
        spread2 = self.s2 - self.s1 * self.s1 / self.n if self.n else 0.0
        if spread2 <= 0:
            return math.nan
        return (1.0 - math.sqrt(self.e2 / spread2)) * 100.0
