"""The sweep recording: loading any format a bench records, with validation, and writing.

A sweep file is CSV (optionally gzip-compressed, ``.csv.gz``) with leading ``#`` comment lines
allowed, and the columns

    time_s, theta_ref_deg, theta_deg, i_in_A      required
    force_N, p_a_bar, p_b_bar                     optional

``i_in_A`` is the current the drive was commanded (after its saturation), held over each
sample. Comment lines of the form ``# key = value`` are the recording's conditions, for example
``# c_em_N_s_m = 1500`` (the REmSA damping during the sweep; identification uses it). The same
signals are read from Parquet, MATLAB .mat (v5 and v7.3), MDF4 and the rig loop's BLF/ASC CAN
logs (``formats``). Files with other signal names or units are read with a column map
(``--map theta_deg=LeverAngle:rad,i_in_A=Iq:mA``). Every defect ends in a :class:`UserError`
that says what is wrong and where (file, signal, line or sample).
"""

from __future__ import annotations

import gzip
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import UserError
from ..models.control import DEG_PER_RAD
from ..reports.output import atomic_path, claim
from .formats import RawTable, read_table

REQUIRED = ("time_s", "theta_ref_deg", "theta_deg", "i_in_A")
OPTIONAL = ("force_N", "p_a_bar", "p_b_bar")
QUANTITY = {
    "time_s": "time",
    "theta_ref_deg": "angle",
    "theta_deg": "angle",
    "i_in_A": "current",
    "force_N": "force",
    "p_a_bar": "pressure",
    "p_b_bar": "pressure",
}
#: unit -> factor to the sweep column's unit (s, deg, A, N, bar)
UNITS = {
    "time": {"s": 1.0, "ms": 1e-3, "us": 1e-6},
    "angle": {"deg": 1.0, "°": 1.0, "rad": DEG_PER_RAD, "mrad": DEG_PER_RAD / 1000},
    "current": {"A": 1.0, "mA": 1e-3, "kA": 1e3},
    "force": {"N": 1.0, "kN": 1e3, "daN": 10.0},
    "pressure": {"bar": 1.0, "mbar": 1e-3, "Pa": 1e-5, "kPa": 1e-2, "MPa": 10.0, "hPa": 1e-3, "psi": 0.0689475729},
}
#: the longest record a resample may produce (1000 s at 4 kHz, ~230 MB of columns)
MAX_SAMPLES = 4_000_000


@dataclass
class Sweep:
    """A validated, uniformly sampled sweep recording (SI units inside: angles in rad)."""

    path: str
    time_s: np.ndarray
    theta_ref_rad: np.ndarray
    theta_rad: np.ndarray
    i_in_A: np.ndarray
    extra: dict = field(default_factory=dict)  # optional columns, by sweep name (force_N, p_a_bar, p_b_bar)
    comments: list = field(default_factory=list)
    meta: dict = field(default_factory=dict)  # the recording's conditions (key = value)
    kind: str = "CSV"
    quantisation: dict = field(default_factory=dict)  # known signal grids (CAN logs: the DBC scale)

    @property
    def dt_s(self) -> float:
        return float(self.time_s[1] - self.time_s[0])

    @property
    def n(self) -> int:
        return len(self.time_s)

    @property
    def duration_s(self) -> float:
        return float(self.time_s[-1] - self.time_s[0] + self.dt_s)

    @property
    def c_em_N_s_m(self) -> float | None:
        """The REmSA damping the recording states (header ``c_em_N_s_m = ...``), or None."""
        v = self.meta.get("c_em_N_s_m")
        if v is None:
            return None
        try:
            c = float(v)
        except ValueError:
            raise UserError(f"{self.path}: c_em_N_s_m = {v!r} in its header is not a number") from None
        from ..inputs import bounded
        from ..sim.simulate import MAX_CEM_N_S_M

        # checked as identify --cem is: a damping >= 0, and no larger than any other load
        return bounded(
            "c_em_N_s_m",
            c,
            0.0,
            MAX_CEM_N_S_M,
            "N*s/m",
            fields=(),
            say=f"{self.path}: c_em_N_s_m = {v} in its header: must be a damping >= 0 and <= {{hi:g}} N*s/m",
        )


def parse_map(items) -> dict[str, tuple[str, str | None]]:
    """``["theta_deg=LeverAngle:rad,i_in_A=Iq:mA", ...]`` -> {standard name: (file column, unit or None)}."""
    out: dict[str, tuple[str, str | None]] = {}
    for item in items or ():
        for part in str(item).split(","):
            if not part.strip():
                continue
            if "=" not in part:
                raise UserError(f"column_map {part}: expected standard=column[:unit], for example theta_deg=LeverAngle:rad", "column_map")
            std, col = (s.strip() for s in part.split("=", 1))
            if std not in REQUIRED + OPTIONAL:
                raise UserError(
                    f"column_map {part}: '{std}' is not a sweep column (use one of {', '.join(REQUIRED + OPTIONAL)})", "column_map"
                )
            unit = None
            if ":" in col:
                col, unit = (s.strip() for s in col.rsplit(":", 1))
                q = QUANTITY[std]
                if unit not in UNITS[q]:
                    raise UserError(f"column_map {part}: '{unit}' is not a unit of {q} (use one of {', '.join(UNITS[q])})", "column_map")
            if not col:
                raise UserError(f"column_map {part}: empty column name", "column_map")
            out[std] = (col, unit)
    return out


def _norm_map(column_map) -> dict[str, tuple[str, str | None]]:
    cmap: dict[str, tuple[str, str | None]] = {std: (std, None) for std in REQUIRED + OPTIONAL}
    for std, v in (column_map or {}).items():
        cmap[std] = (v, None) if isinstance(v, str) else (v[0], v[1])
    return cmap


def _factor(path, std: str, col: str, unit_map: str | None, unit_file: str | None) -> float:
    q = QUANTITY[std]
    unit = unit_map if unit_map is not None else (unit_file.strip() if unit_file and unit_file.strip() else None)
    if unit is None:
        return 1.0
    if unit not in UNITS[q]:
        raise UserError(
            f"{path}: signal '{col}' is in '{unit}', not a unit of {q} ({', '.join(UNITS[q])}); "
            f"if that is wrong, give its unit with column_map {std}={col}:UNIT",
            "column_map",
        )
    return UNITS[q][unit]


def load_sweep(
    path: str | Path,
    column_map: dict | None = None,
    *,
    Ts: float | None = None,
    i_sat: float | None = None,
    band_hz: tuple[float, float] = (1.0, 30.0),
    resample: bool = False,
    reference=None,
) -> Sweep:
    """Load and validate a sweep of any supported format. ``Ts``: the model's sample time (the
    record must match it or be resampled); ``i_sat``: the drive limit for the saturation check;
    ``band_hz``: the band the record must cover; ``reference``: for CAN logs, where the
    reference comes from (``formats.parse_reference``)."""
    path = Path(path)
    cmap = _norm_map(column_map)
    table = read_table(path, [c for c, _ in cmap.values()], Ts=Ts, reference=reference)
    if table.kind in ("BLF", "ASC", "MF4") and column_map:
        raise UserError(f"{path}: a CAN log is decoded through the rig's DBC; column_map does not apply to it", "column_map")
    return _validate(path, table, cmap, Ts=Ts, i_sat=i_sat, band_hz=band_hz, resample=resample)


def _validate(path: Path, table: RawTable, cmap, *, Ts, i_sat, band_hz, resample) -> Sweep:
    where = table.where
    names = list(table.columns)
    noun = "channel" if table.kind == "MDF" else ("variable" if table.kind == "MATLAB" else "column")
    for std in REQUIRED:
        col = cmap[std][0]
        if col not in table.columns:
            hint = f" (mapped from column_map {std}={col})" if col != std else f"; map it with column_map {std}=NAME[:UNIT]"
            shown = ", ".join(names[:20]) + (f" (and {len(names) - 20} more)" if len(names) > 20 else "")
            raise UserError(f"{path}: missing {noun} '{col}'{hint}; the file has: {shown or 'nothing'}", "column_map")
    cols, raw_cols = {}, {}
    for std in REQUIRED + OPTIONAL:
        col, unit = cmap[std]
        v = table.columns.get(col)
        if v is None:
            continue
        if len(v) < 2:
            raise UserError(f"{path}: fewer than 2 samples in {noun} '{col}'")
        bad = np.flatnonzero(~np.isfinite(v))
        if bad.size:
            raise UserError(f"{path}: {noun} '{col}' has empty, NaN or non-numeric cells at {where(bad)}")
        raw_cols[std] = v
        cols[std] = v * _factor(path, std, col, unit, table.units.get(col))
    if table.timestamps:  # MDF: every channel on the time base of the lever angle, or resampled onto it
        base = table.timestamps[cmap["theta_deg"][0]]
        for std in list(cols):
            ts = table.timestamps.get(cmap[std][0])
            if ts is not None and not (len(ts) == len(base) and np.array_equal(ts, base)):
                raise UserError(
                    f"{path}: channel '{cmap[std][0]}' is sampled on another time base than "
                    f"'{cmap['theta_deg'][0]}'; export the signals on one raster"
                )
    lengths = {std: len(v) for std, v in cols.items()}
    if len(set(lengths.values())) > 1:
        raise UserError(f"{path}: signals of different lengths ({', '.join(f'{cmap[s][0]}: {n}' for s, n in lengths.items())})")
    t = cols["time_s"]
    dt = np.diff(t)
    nonincr = np.flatnonzero(dt <= 0)
    if nonincr.size:
        tname = "time_s" if cmap["time_s"][0] == "time_s" else f"time_s ('{cmap['time_s'][0]}')"
        raise UserError(f"{path}: {tname} does not increase at {where(nonincr + 1)}")
    dt_med = float(np.median(dt))
    uneven = np.flatnonzero(np.abs(dt - dt_med) > 0.01 * dt_med)
    target = Ts if Ts is not None else dt_med
    ms_hint = ""
    if 900 * target < dt_med < 1100 * target and cmap["time_s"][1] is None:
        ms_hint = f" (it looks like milliseconds: column_map time_s={cmap['time_s'][0]}:ms)"
    if uneven.size or abs(dt_med - target) > 1e-4 * target:  # a 1 % rate error would bias k_h by ~2 %
        if uneven.size:
            why = f"is not uniformly sampled (step {dt[uneven[0]]:.6g} s instead of {dt_med:.6g} s at {where(uneven + 1)})"
        else:
            why = f"is sampled every {dt_med:.6g} s but the model runs at Ts = {target:.6g} s{ms_hint}"
        if not resample:
            raise UserError(f"{path}: time_s {why}; resample = True puts it onto a uniform {target:.6g} s grid", "resample", "column_map")
        n_new = int(np.floor((t[-1] - t[0]) / target)) + 1
        if n_new > MAX_SAMPLES or n_new > 20 * len(t):
            raise UserError(
                f"{path}: resampling {len(t)} samples over {t[-1] - t[0]:.6g} s onto Ts = {target:g} s "
                f"would make {n_new} samples{ms_hint or ' (is the time column in another unit?)'}; "
                f"refused (at most {MAX_SAMPLES} samples and 20x the record)",
                "column_map",
            )
        t_new = t[0] + np.arange(n_new) * target
        for std, v in list(cols.items()):
            if std == "i_in_A":  # held over each sample: zero-order hold
                cols[std] = v[np.clip(np.searchsorted(t, t_new, side="right") - 1, 0, len(t) - 1)]
            else:
                cols[std] = np.interp(t_new, t, v)
        cols["time_s"] = t = t_new
        raw_cols = {}  # the recorded grid is gone
    dt_s = float(t[1] - t[0])
    duration = float(t[-1] - t[0] + dt_s)
    f_lo, f_hi = band_hz
    if duration < 5.0 / f_lo:
        raise UserError(
            f"{path}: record of {duration:.3g} s is too short for the band {f_lo:g}-{f_hi:g} Hz "
            f"(need at least {5.0 / f_lo:.3g} s, 5 periods of the lowest frequency)"
        )
    if 1.0 / dt_s < 4.0 * f_hi:
        raise UserError(f"{path}: sampled at {1 / dt_s:.4g} Hz, too slow for the band up to {f_hi:g} Hz (need >= {4 * f_hi:g} Hz)")
    for std in ("theta_ref_deg", "theta_deg"):
        amp = float(np.max(np.abs(cols[std] - np.mean(cols[std]))))
        if amp < 0.02:
            raise UserError(
                f"{path}: {noun} '{cmap[std][0]}' peaks at {amp:.3g} deg, implausibly small "
                f"(radians written as degrees? 0.5 deg = 0.0087 rad; give the unit: column_map {std}=NAME:rad)",
                "column_map",
            )
        if amp > 45.0:
            raise UserError(
                f"{path}: {noun} '{cmap[std][0]}' reaches {amp:.3g} deg, beyond any lever stroke "
                f"(wrong unit or scale? give it: column_map {std}=NAME:UNIT)",
                "column_map",
            )
    i_in = cols["i_in_A"]
    for std in ("theta_ref_deg", "theta_deg", "i_in_A"):
        if np.ptp(cols[std]) == 0:
            raise UserError(f"{path}: {noun} '{cmap[std][0]}' is constant: the record carries no excitation to fit")
    if i_sat is not None:
        if float(np.max(np.abs(i_in))) > 10 * i_sat:
            raise UserError(
                f"{path}: {noun} '{cmap['i_in_A'][0]}' reaches {np.max(np.abs(i_in)):.4g} A, implausible "
                f"for a drive limited to {i_sat:g} A (wrong unit? column_map i_in_A=NAME:mA)",
                "column_map",
            )
        sat = np.flatnonzero(np.abs(i_in) >= 0.995 * i_sat)
        if sat.size > 0.005 * len(i_in):
            raise UserError(
                f"{path}: the motor sits at the ±{i_sat:g} A saturation in {100 * sat.size / len(i_in):.1f} % "
                f"of the samples (first at {where(sat, 3)}): not usable for a fit"
            )
    extra = {std: cols[std] for std in OPTIONAL if std in cols}
    quant = dict(table.quantisation)
    for std, v in raw_cols.items():  # grids seen in the recorded values, in the sweep's units
        if std in ("theta_deg", "force_N", "p_a_bar", "p_b_bar", "i_in_A") and std not in quant:
            f = _factor(path, std, cmap[std][0], cmap[std][1], table.units.get(cmap[std][0]))
            step = quantisation_step(v)
            if step:
                quant[std] = step * f
    return Sweep(
        str(path),
        t,
        cols["theta_ref_deg"] / DEG_PER_RAD,
        cols["theta_deg"] / DEG_PER_RAD,
        i_in,
        extra,
        table.comments,
        table.meta,
        table.kind,
        quant,
    )


def quantisation_step(v: np.ndarray, tol: float = 0.01) -> float:
    """The grid a recorded signal sits on: the smallest step between its distinct values, if all
    values are (within ``tol`` of a step) integer multiples of it; 0 when they are not."""
    u = np.unique(np.asarray(v, dtype=float))
    if len(u) < 3:
        return 0.0
    d = np.diff(u)
    step = float(np.min(d[d > 0]))
    span = float(np.max(np.abs(u)))
    if step <= 1e-12 * max(span, 1e-300) or span / step > 1e8:
        return 0.0
    q = u / step
    if np.max(np.abs(q - np.round(q))) > tol:
        return 0.0
    return step


def write_sweep(df: pd.DataFrame, path: str | Path, comments=(), force: bool = False) -> Path:
    """Write a recording in the sweep format (``.csv`` or ``.csv.gz``), with ``#`` comment lines."""
    path = claim(path, force)
    head = "".join(f"# {c}\n" for c in comments)
    body = df.to_csv(index=False, float_format="%.9g")
    data = (head + body).encode("utf-8")
    if path.name.endswith(".gz"):
        data = gzip.compress(data, mtime=0)
    with atomic_path(path) as tmp:  # a full disk leaves neither a truncated sweep nor its temporary file
        tmp.write_bytes(data)
    return path
