"""Writes the example road profiles of data/ (issue 16), reproducibly:

* data/road_iso8608_B.csv: an ISO 8608 class B random profile over distance (distance_m, z_road_m),
  100 m at 0.02 m spacing, from the standard's displacement PSD G_d(n) = G_d(n0) (n/n0)^-2
  (G_d(n0) = 64e-6 m^3, n0 = 0.1 cycles/m) by the sum of cosines with random phases (seed 8608),
  over 0.01-10 cycles/m;
* data/road_bump_20mm.csv: a discrete event over time (time_s, z_road_m): 3 s, a 20 mm
  (1 - cos) bump 0.3 s long starting at 0.5 s (its stroke needs a lever angle of 8.9 deg on the
  nominal bench, just beyond the watchdog's 8 deg: simulate says so; a 0.1 s bump needs 15 deg);
* data/road_pothole_10mm.csv: the same shape 10 mm down (a pothole within the bench's stroke).

    python3 experiments/make_road_profiles.py
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from remsa_tune.models.road import ISO8608_GD_N0

DATA = Path(__file__).resolve().parents[1] / "data"


def iso8608(road_class: str = "B", length_m: float = 100.0, dx: float = 0.02, seed: int = 8608) -> pd.DataFrame:
    n0, lo, hi = 0.1, 0.01, 10.0
    n = np.arange(lo, hi, 0.005)  # spatial frequencies [cycles/m]
    dn = 0.005
    amp = np.sqrt(2 * ISO8608_GD_N0[road_class] * (n / n0) ** -2 * dn)
    phase = np.random.default_rng(seed).uniform(0, 2 * np.pi, len(n))
    x = np.arange(0, length_m + dx / 2, dx)
    z = (amp[None, :] * np.cos(2 * np.pi * n[None, :] * x[:, None] + phase[None, :])).sum(axis=1)
    return pd.DataFrame({"distance_m": x, "z_road_m": z - z[0]})


def event(height_m: float, duration_s: float = 3.0, start_s: float = 0.5, length_s: float = 0.3, dt: float = 0.001) -> pd.DataFrame:
    t = np.arange(0, duration_s + dt / 2, dt)
    inside = (t >= start_s) & (t <= start_s + length_s)
    z = np.where(inside, height_m / 2 * (1 - np.cos(2 * np.pi * (t - start_s) / length_s)), 0.0)
    return pd.DataFrame({"time_s": t, "z_road_m": z})


def main() -> None:
    for name, df in (
        ("road_iso8608_B.csv", iso8608()),
        ("road_bump_20mm.csv", event(0.020)),
        ("road_pothole_10mm.csv", event(-0.010)),
    ):
        df.to_csv(DATA / name, index=False, float_format="%.6e")
        print(f"wrote data/{name}: {len(df)} rows, z from {df.z_road_m.min() * 1e3:.2f} to {df.z_road_m.max() * 1e3:.2f} mm")


if __name__ == "__main__":
    main()
