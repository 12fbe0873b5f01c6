"""The sensor noise of a recording, for the ``[sensors]`` table of identified.toml.

For each sensor the recording has (lever angle; load-cell force, line pressures if present):

* **quantisation step**: the grid the recorded values sit on (``data.quantisation_step``: the
  smallest step between distinct values, if every value is a multiple of it);
* **noise std**: the residual floor above the loop bandwidth. The residual is the recording
  minus the fitted model's noise-free response (angle, eq 11; force, eq 10; pressures, the
  pre-charge plus or minus half of p_h). Above ``f_floor_hz`` the closed loop no longer
  follows anything, so the residual's power spectral density there is the sensor's white floor:
  sigma_total^2 = mean(PSD) * fs / 2, which holds noise and quantisation (lsb^2 / 12), so
  sigma_noise = sqrt(sigma_total^2 - lsb^2 / 12).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from scipy import signal

from ..models.control import DEG_PER_RAD
from ..models.hil import BENCH_LOOP_OUTPUTS, design_coeffs, hil_model
from ..params import Params, SensorParams
from ..sim.compiled import compiled_loop
from .data import Sweep

OUT = {n: i for i, n in enumerate(BENCH_LOOP_OUTPUTS)}
#: sensor -> (SensorParams noise field, lsb field)
FIELDS = {
    "theta_deg": ("angle_noise_deg", "angle_lsb_deg"),
    "force_N": ("force_noise_N", "force_lsb_N"),
    "p_a_bar": ("pressure_noise_bar", "pressure_lsb_bar"),
    "p_b_bar": ("pressure_noise_bar", "pressure_lsb_bar"),
}


@dataclass
class SensorEstimate:
    sensors: SensorParams  # the estimate, defaults kept for sensors the recording lacks
    measured: dict  # per recorded sensor: {noise, lsb, total_std, band_hz}
    kept_default: list  # SensorParams fields not estimated (sensor not in the recording)


def model_response(params: Params, sw: Sweep, x0, c_em: float) -> np.ndarray:
    """The fitted model's noise-free closed-loop outputs (``BENCH_LOOP_OUTPUTS``) on the recording."""
    m = hil_model("none")
    theta = np.array(params.vector())
    _, Y, _ = compiled_loop(m.bench_loop_step).run(
        np.asarray(x0, dtype=float), sw.theta_ref_rad, [c_em], theta, design_coeffs(theta, "none")
    )
    return Y


def floor_std(res: np.ndarray, fs: float, f_floor_hz: float) -> tuple[float, tuple[float, float]]:
    """White-noise std from the PSD floor of ``res`` between f_floor and 0.9 Nyquist."""
    f, S = signal.welch(res, fs=fs, nperseg=min(len(res), 4096), detrend="constant")
    band = (f >= f_floor_hz) & (f <= 0.45 * fs)
    if not band.any():
        band = f >= 0.25 * fs
    return math.sqrt(float(np.mean(S[band])) * fs / 2), (float(f[band][0]), float(f[band][-1]))


def fresh_samples(meas: np.ndarray) -> tuple[slice, int]:
    """(the samples that carry a new reading, the hold factor): all of them, or every other one
    when the signal is held over pairs of samples (a multiplexed frame: the rig's SENSOR frame
    carries line pressure A and B on alternate ticks)."""
    same = np.diff(meas) == 0
    if len(same) >= 4 and same.mean() > 0.4:
        for phase in (0, 1):  # sample 2j + phase + 1 repeats sample 2j + phase
            if same[phase::2].mean() > 0.9:
                return slice(phase, None, 2), 2
    return slice(None), 1


def estimate_sensor_noise(params: Params, sweeps: list[Sweep], x0s, c_ems, f_floor_hz: float = 500.0) -> SensorEstimate:
    """Sensor noise and quantisation of the recordings (pooled), against the fitted ``params``."""
    acc: dict[str, list] = {}
    for sw, x0, c_em in zip(sweeps, x0s, c_ems):
        Y = model_response(params, sw, x0, c_em)
        fs = 1.0 / sw.dt_s
        model = {
            "theta_deg": Y[:, OUT["theta_l_rad"]] * DEG_PER_RAD,
            "force_N": Y[:, OUT["F_p_N"]],
            "p_a_bar": Y[:, OUT["p_h_Pa"]] / 2e5,
            "p_b_bar": -Y[:, OUT["p_h_Pa"]] / 2e5,
        }
        rec = {"theta_deg": sw.theta_rad * DEG_PER_RAD, **sw.extra}
        for name, meas in rec.items():
            if name not in model:
                continue
            sl, hold = fresh_samples(meas)
            total, band = floor_std((meas - model[name])[sl], fs / hold, f_floor_hz)
            acc.setdefault(name, []).append((total, band, sw.quantisation.get(name, 0.0)))
    measured: dict[str, dict] = {}
    values: dict[str, list[float]] = {}
    for name, rows in acc.items():
        total = math.sqrt(float(np.mean([r[0] ** 2 for r in rows])))
        lsb = float(max(r[2] for r in rows))
        lsb = float(f"{lsb:.6g}")
        noise = math.sqrt(max(total**2 - lsb**2 / 12, 0.0))
        noise = float(f"{noise:.4g}")  # 4 digits: the estimate is good to a few per cent
        measured[name] = {"noise": noise, "lsb": lsb, "total_std": total, "band_hz": list(rows[0][1])}
        nf, lf = FIELDS[name]
        values.setdefault(nf, []).append(noise)
        values.setdefault(lf, []).append(lsb)
    est = {k: float(np.mean(v)) if k.endswith("noise_bar") else float(v[0]) for k, v in values.items()}
    kept = [f.name for f in dataclasses.fields(SensorParams) if f.name not in est]
    return SensorEstimate(dataclasses.replace(params.sensors, **est), measured, kept)
