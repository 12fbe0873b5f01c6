"""The sweep recording format: loading with validation, and writing.

A sweep file is CSV (optionally gzip-compressed, ``.csv.gz``) with leading ``#`` comment lines
allowed, and the columns

    time_s, theta_ref_deg, theta_deg, i_in_A      required
    force_N, p_a_bar, p_b_bar                     optional

``i_in_A`` is the current the drive applied, held over each sample. Files with other column
names are read with a column map (``--map theta_deg=LeverAngle,i_in_A=Iq``). Every defect ends
in a :class:`UserError` that says what is wrong and where (file, column, row).
"""

from __future__ import annotations

import gzip
import io
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import UserError
from ..models.control import DEG_PER_RAD
from ..reports.output import claim

REQUIRED = ("time_s", "theta_ref_deg", "theta_deg", "i_in_A")
OPTIONAL = ("force_N", "p_a_bar", "p_b_bar")


@dataclass
class Sweep:
    """A validated, uniformly sampled sweep recording (SI units inside: angles in rad)."""

    path: str
    time_s: np.ndarray
    theta_ref_rad: np.ndarray
    theta_rad: np.ndarray
    i_in_A: np.ndarray
    extra: dict = field(default_factory=dict)  # optional columns, by file name
    comments: list = field(default_factory=list)

    @property
    def dt_s(self) -> float:
        return float(self.time_s[1] - self.time_s[0])

    @property
    def n(self) -> int:
        return len(self.time_s)

    @property
    def duration_s(self) -> float:
        return float(self.time_s[-1] - self.time_s[0] + self.dt_s)


def parse_map(items) -> dict[str, str]:
    """``["theta_deg=LeverAngle,i_in_A=Iq", ...]`` -> {standard name: file column}."""
    out: dict[str, str] = {}
    for item in items or ():
        for part in str(item).split(","):
            if not part.strip():
                continue
            if "=" not in part:
                raise UserError(f"--map {part}: expected standard=column, for example --map theta_deg=LeverAngle")
            std, col = (s.strip() for s in part.split("=", 1))
            if std not in REQUIRED + OPTIONAL:
                raise UserError(f"--map {part}: '{std}' is not a sweep column (use one of {', '.join(REQUIRED + OPTIONAL)})")
            out[std] = col
    return out


def _read_text(path: Path) -> str:
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise UserError(f"{path}: sweep file not found") from None
    except OSError as exc:
        raise UserError(f"{path}: cannot read ({exc.strerror})") from None
    if raw[:2] == b"\x1f\x8b":
        try:
            raw = gzip.decompress(raw)
        except OSError:
            raise UserError(f"{path}: corrupt gzip file") from None
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        raise UserError(f"{path}: not a text (CSV) file") from None


def _rows(idx, first_line: int, k: int = 5) -> str:
    lines = [str(int(i) + first_line) for i in idx[:k]]
    more = f" (and {len(idx) - k} more)" if len(idx) > k else ""
    return ", ".join(lines) + more


def load_sweep(path: str | Path, column_map: dict[str, str] | None = None, *, Ts: float | None = None,
               i_sat: float | None = None, band_hz: tuple[float, float] = (1.0, 30.0),
               resample: bool = False) -> Sweep:
    """Load and validate a sweep. ``Ts``: the model's sample time (the record must match it or be
    resampled); ``i_sat``: the drive limit for the saturation check; ``band_hz``: the band the
    record must cover."""
    path = Path(path)
    text = _read_text(path)
    lines = text.splitlines()
    comments = []
    k = 0
    while k < len(lines) and (lines[k].lstrip().startswith("#") or not lines[k].strip()):
        if lines[k].strip():
            comments.append(lines[k].lstrip()[1:].strip())
        k += 1
    if k >= len(lines):
        raise UserError(f"{path}: no header line and no data")
    header_line = k + 1  # 1-based line number of the header
    try:
        df = pd.read_csv(io.StringIO("\n".join(lines[k:]).rstrip("\n")), dtype=str, keep_default_na=False,
                         skip_blank_lines=False)
    except (pd.errors.ParserError, pd.errors.EmptyDataError) as exc:
        raise UserError(f"{path}: not a valid CSV table ({str(exc).splitlines()[0]})") from None
    df.columns = [c.strip() for c in df.columns]
    cmap = {std: std for std in REQUIRED + OPTIONAL}
    cmap.update(column_map or {})
    for std in REQUIRED:
        if cmap[std] not in df.columns:
            hint = f" (mapped from --map {std}={cmap[std]})" if cmap[std] != std else f"; map it with --map {std}=COLUMN"
            raise UserError(f"{path}: missing column '{cmap[std]}'{hint}; the file has: {', '.join(df.columns)}")
    if len(df) < 2:
        raise UserError(f"{path}: fewer than 2 data rows")
    first_data_line = header_line + 1
    cols = {}
    for std in REQUIRED + OPTIONAL:
        name = cmap[std]
        if name not in df.columns:
            continue
        vals = pd.to_numeric(df[name].str.strip(), errors="coerce").to_numpy(dtype=float)
        bad = np.flatnonzero(~np.isfinite(vals))
        if bad.size:
            raise UserError(f"{path}: column '{name}' has empty, NaN or non-numeric cells at line "
                            f"{_rows(bad, first_data_line)}")
        cols[std] = vals
    t = cols["time_s"]
    dt = np.diff(t)
    nonincr = np.flatnonzero(dt <= 0)
    if nonincr.size:
        raise UserError(f"{path}: time_s does not increase at line {_rows(nonincr + 1, first_data_line)}")
    dt_med = float(np.median(dt))
    uneven = np.flatnonzero(np.abs(dt - dt_med) > 0.01 * dt_med)
    target = Ts if Ts is not None else dt_med
    if uneven.size or abs(dt_med - target) > 1e-4 * target:  # a 1 % rate error would bias k_h by ~2 %
        if not resample:
            why = (f"is not uniformly sampled (step {dt[uneven[0]]:.6g} s instead of {dt_med:.6g} s at line "
                   f"{_rows(uneven + 1, first_data_line)})") if uneven.size else \
                  f"is sampled every {dt_med:.6g} s but the model runs at Ts = {target:.6g} s"
            raise UserError(f"{path}: time_s {why}; pass --resample to resample onto a uniform {target:.6g} s grid")
        t_new = t[0] + np.arange(int(np.floor((t[-1] - t[0]) / target)) + 1) * target
        for std, v in list(cols.items()):
            if std == "i_in_A":  # held over each sample: zero-order hold
                cols[std] = v[np.clip(np.searchsorted(t, t_new, side="right") - 1, 0, len(t) - 1)]
            else:
                cols[std] = np.interp(t_new, t, v)
        cols["time_s"] = t = t_new
    dt_s = float(t[1] - t[0])
    duration = float(t[-1] - t[0] + dt_s)
    f_lo, f_hi = band_hz
    if duration < 5.0 / f_lo:
        raise UserError(f"{path}: record of {duration:.3g} s is too short for the band {f_lo:g}-{f_hi:g} Hz "
                        f"(need at least {5.0 / f_lo:.3g} s, 5 periods of the lowest frequency)")
    if 1.0 / dt_s < 4.0 * f_hi:
        raise UserError(f"{path}: sampled at {1 / dt_s:.4g} Hz, too slow for the band up to {f_hi:g} Hz "
                        f"(need >= {4 * f_hi:g} Hz)")
    for std in ("theta_ref_deg", "theta_deg"):
        amp = float(np.max(np.abs(cols[std] - np.mean(cols[std]))))
        if amp < 0.02:
            raise UserError(f"{path}: column '{cmap[std]}' peaks at {amp:.3g}, implausibly small for degrees "
                            f"(radians written as degrees? 0.5 deg = 0.0087 rad)")
        if amp > 45.0:
            raise UserError(f"{path}: column '{cmap[std]}' reaches {amp:.3g} deg, beyond any lever stroke "
                            "(wrong unit or scale?)")
    i_in = cols["i_in_A"]
    for std in ("theta_ref_deg", "theta_deg", "i_in_A"):
        if np.ptp(cols[std]) == 0:
            raise UserError(f"{path}: column '{cmap[std]}' is constant: the record carries no excitation to fit")
    if i_sat is not None:
        if float(np.max(np.abs(i_in))) > 10 * i_sat:
            raise UserError(f"{path}: column '{cmap['i_in_A']}' reaches {np.max(np.abs(i_in)):.4g}, implausible for "
                            f"a drive limited to {i_sat:g} A (wrong unit?)")
        sat = np.flatnonzero(np.abs(i_in) >= 0.995 * i_sat)
        if sat.size > 0.005 * len(i_in):
            raise UserError(f"{path}: the motor sits at the ±{i_sat:g} A saturation in {100 * sat.size / len(i_in):.1f} % "
                            f"of the samples (first at line {_rows(sat, first_data_line, 3)}): not usable for a fit")
    extra = {std: cols[std] for std in OPTIONAL if std in cols}
    return Sweep(str(path), t, cols["theta_ref_deg"] / DEG_PER_RAD, cols["theta_deg"] / DEG_PER_RAD, i_in,
                 extra, comments)


def write_sweep(df: pd.DataFrame, path: str | Path, comments=(), force: bool = False) -> Path:
    """Write a recording in the sweep format (``.csv`` or ``.csv.gz``), with ``#`` comment lines."""
    path = claim(path, force)
    head = "".join(f"# {c}\n" for c in comments)
    body = df.to_csv(index=False, float_format="%.9g")
    data = (head + body).encode("utf-8")
    if path.name.endswith(".gz"):
        data = gzip.compress(data, mtime=0)
    tmp = path.with_name(path.name + ".part")
    tmp.write_bytes(data)
    tmp.replace(path)
    return path
