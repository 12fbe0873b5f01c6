"""Readers of the files a bench records, into one raw table that ``data.load_sweep`` validates.

One dispatch by the file's content (magic bytes) and, failing that, its extension:

=================  ===========================================  =====================================
format             library                                      signals / units
=================  ===========================================  =====================================
CSV (``.csv.gz``)  pandas (C parser), gzip                      columns; units through ``--map``
Parquet            pyarrow                                      columns; a field's ``unit`` metadata
MATLAB v5 .mat     scipy.io                                     variables (or one struct's fields)
MATLAB v7.3 .mat   h5py                                         datasets at the root
MDF4 (``.mf4``)    asammdf                                      channels, with their units
BLF / ASC          python-can readers, the rig DBC's codecs     SENSOR and DRIVE_CMD frames
=================  ===========================================  =====================================

Every reader returns a :class:`RawTable`: float columns by the file's names (NaN where a cell is
empty or not a number), the units the file declares, metadata (``key = value``: header comments,
MDF header comment, Parquet schema metadata, scalar .mat variables, the REmSA damping frame of a
CAN log), and how to name a sample in a message ("line 12" in a CSV, "sample 12" elsewhere).
Library errors of the readers become one :class:`UserError` line naming the file.
"""

from __future__ import annotations

import codecs
import csv
import gc
import gzip
import re
import sys
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import UserError
from ..inputs import regular_file

CHUNK = 1 << 20
META_RE = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_.]*)\s*=\s*(.+?)\s*$")


@dataclass
class RawTable:
    kind: str
    columns: dict[str, np.ndarray | None]  # None: the file has the signal, not loaded
    units: dict[str, str] = field(default_factory=dict)
    meta: dict[str, str] = field(default_factory=dict)
    comments: list[str] = field(default_factory=list)
    first_line: int | None = None  # CSV: file line of row 0; None: positions are 0-based samples
    time_from: str | None = None  # a reader that builds the time base itself says how
    timestamps: dict[str, np.ndarray] = field(default_factory=dict)  # MDF: each channel's own time base
    quantisation: dict[str, float] = field(default_factory=dict)  # CAN: each signal's DBC scale

    def where(self, idx, k: int = 5) -> str:
        idx = np.asarray(idx)
        off = self.first_line if self.first_line is not None else 0
        pos = ", ".join(str(int(i) + off) for i in idx[:k])
        more = f" (and {len(idx) - k} more)" if len(idx) > k else ""
        return f"{'line' if self.first_line is not None else 'sample'} {pos}{more}"


def meta_from_lines(lines) -> dict[str, str]:
    """``key = value`` pairs of comment lines (``# c_em_N_s_m = 1500``)."""
    out = {}
    for ln in lines:
        m = META_RE.match(ln)
        if m and " " not in m.group(1):
            out[m.group(1)] = m.group(2)
    return out


# --- sniffing -----------------------------------------------------------------------------------


def sniff(path: Path) -> str:
    """The format of ``path``: by magic bytes where they are distinctive, else by extension."""
    try:
        with open(regular_file(path, "sweep file", max_bytes=None), "rb") as fh:
            head = fh.read(1024)
    except OSError as exc:
        raise UserError(f"{path}: cannot read ({exc.strerror})") from None
    if head[:4] == b"PAR1":
        return "parquet"
    if head[:3] == b"MDF":
        return "mdf"
    if head[:4] == b"LOGG":
        return "blf"
    if head[:10] == b"MATLAB 5.0" or head[:10] == b"MATLAB 7.3":
        return "mat73" if head[512:520] == b"\x89HDF\r\n\x1a\n" or b"7.3" in head[:20] else "mat"
    if head[:8] == b"\x89HDF\r\n\x1a\n":
        return "mat73"
    name = path.name.lower()
    for ext, kind in (
        (".parquet", "parquet"),
        (".pq", "parquet"),
        (".mf4", "mdf"),
        (".mdf", "mdf"),
        (".blf", "blf"),
        (".asc", "asc"),
        (".mat", "mat"),
    ):
        if name.endswith(ext):
            if kind in ("parquet", "mdf", "blf", "mat"):  # binary formats start with their magic
                raise UserError(
                    f"{path}: not a {kind.upper() if kind != 'mat' else 'MATLAB'} file "
                    f"(its first bytes are not the format's signature; truncated or wrong extension?)"
                )
            return kind
    return "csv"


def read_table(path: Path, wanted: list[str], *, Ts: float | None = None, reference=None) -> RawTable:
    kind = sniff(path)
    if kind == "mdf" and _mdf_can_log(path):  # the rig loop's MDF4 log: its CAN frames, read as a BLF's
        return read_can_log(path, "mf4", Ts=Ts, reference=reference)
    if kind in ("blf", "asc"):
        return read_can_log(path, kind, Ts=Ts, reference=reference)
    return {"csv": read_csv, "parquet": read_parquet, "mat": read_mat, "mat73": read_mat73, "mdf": read_mdf}[kind](path, wanted)


def _bad_file(path: Path, kind: str, exc: BaseException):
    first = (str(exc).strip().splitlines() or [""])[0][:160]
    return UserError(f"{path}: not a readable {kind} file ({type(exc).__name__}{': ' + first if first else ''}; truncated or corrupt?)")


def _dupes(path: Path, names, where: str) -> None:
    seen = set()
    for n in names:
        if n in seen:
            raise UserError(f"{path}: {where} '{n}' appears more than once (each signal must be named once)")
        seen.add(n)


# --- CSV ------------------------------------------------------------------------------------------


def _open_bytes(path: Path):
    with open(path, "rb") as fh:
        gz = fh.read(2) == b"\x1f\x8b"
    return (gzip.open(path, "rb") if gz else open(path, "rb")), gz


def _scan_text(path: Path) -> tuple[list[str], str | None, int, bool]:
    """Stream the file once (bounded memory): gzip integrity, UTF-8 with the position of a bad
    byte, no NUL bytes; returns (leading comment texts, header line, its 1-based number, gz)."""
    fh, gz = _open_bytes(path)
    dec = codecs.getincrementaldecoder("utf-8-sig")("strict")
    comments: list[str] = []
    header = None
    header_no = 0
    line_no = 1
    offset = 0
    pending = ""
    try:
        with fh:
            while True:
                try:
                    chunk = fh.read(CHUNK)
                except (EOFError, zlib.error, gzip.BadGzipFile, OSError) as exc:
                    why = (
                        "ends before its end-of-stream marker (truncated)"
                        if isinstance(exc, EOFError)
                        else f"is corrupt ({type(exc).__name__}: {exc})"
                    )
                    raise UserError(f"{path}: the gzip stream {why}; nothing was read from it") from None
                if offset == 0 and chunk[:2] in (b"\xff\xfe", b"\xfe\xff"):
                    raise UserError(f"{path}: not a text (CSV) file in UTF-8: it is UTF-16 (save it as UTF-8)")
                nul = chunk.find(b"\x00")
                if nul >= 0:
                    ln = line_no + chunk[:nul].count(b"\n")
                    raise UserError(
                        f"{path}: not a text (CSV) file: NUL byte at byte {offset + nul} (line {ln}); "
                        "binary, or a file that was never completely written"
                    )
                try:
                    text = dec.decode(chunk, final=not chunk)
                except UnicodeDecodeError as exc:
                    pos = exc.start
                    ln = line_no + chunk[:pos].count(b"\n")
                    col = pos - (chunk.rfind(b"\n", 0, pos) + 1) + 1 if b"\n" in chunk[:pos] else None
                    where = f"line {ln}, column {col}" if col is not None else f"line {ln}"
                    raise UserError(
                        f"{path}: not a text (CSV) file in UTF-8: byte 0x{chunk[pos]:02x} at byte "
                        f"{offset + pos} ({where}); latin-1 or another encoding? save it as UTF-8"
                    ) from None
                if header is None:
                    pending += text
                    *done, pending = pending.split("\n")
                    for ln_text in done:
                        s = ln_text.strip()
                        if header is None:
                            if s.startswith("#"):
                                comments.append(s[1:].strip())
                            elif s:
                                header, header_no = ln_text.rstrip("\r"), line_no
                        line_no += 1
                    if len(pending) > CHUNK:
                        raise UserError(f"{path}: line {line_no} is longer than {CHUNK} characters: not a sweep table")
                else:
                    line_no += chunk.count(b"\n")
                offset += len(chunk)
                if not chunk:
                    break
    except OSError as exc:
        raise UserError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if header is None and pending.strip() and not pending.strip().startswith("#"):
        header, header_no = pending.rstrip("\r"), line_no
    elif header is None and pending.strip():
        comments.append(pending.strip()[1:].strip())
    return comments, header, header_no, gz


def read_csv(path: Path, wanted: list[str]) -> RawTable:
    import pandas as pd

    comments, header, header_no, gz = _scan_text(path)
    if header is None:
        raise UserError(f"{path}: no header line and no data")
    names = [c.strip() for c in next(csv.reader([header]))]
    _dupes(path, names, f"column (header line {header_no})")
    use = [n for n in names if n in wanted]
    try:
        with gzip.open(path, "rt", encoding="utf-8-sig") if gz else open(path, encoding="utf-8-sig") as fh:
            df = pd.read_csv(
                fh, skiprows=header_no - 1, header=0, skip_blank_lines=False, float_precision="round_trip", low_memory=False
            )  # all columns: a ragged row is an error
            df.columns = [str(c).strip() for c in df.columns]
            df = df[[c for c in df.columns if c in use]]
    except (pd.errors.ParserError, pd.errors.EmptyDataError, ValueError) as exc:
        raise UserError(f"{path}: not a valid CSV table ({str(exc).strip().splitlines()[0]})") from None
    cols: dict[str, np.ndarray | None] = {n: None for n in names}  # present; None: not loaded
    for c in df.columns:
        s = df[c]
        if s.dtype.kind not in "fiu":
            s = pd.to_numeric(s.astype(str).str.strip(), errors="coerce")
        cols[c.strip()] = s.to_numpy(dtype=float)
    return RawTable("CSV", cols, meta=meta_from_lines(comments), comments=comments, first_line=header_no + 1)


# --- Parquet ------------------------------------------------------------------------------------


def read_parquet(path: Path, wanted: list[str]) -> RawTable:
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise UserError(f"{path}: reading Parquet needs pyarrow (pip install 'remsa-tune[parquet]')") from None

    try:
        pf = pq.ParquetFile(path)
        schema = pf.schema_arrow
        names = list(schema.names)
        _dupes(path, names, "column")
        use = [n for n in names if n in wanted]
        tab = pf.read(columns=use)
    except (pa.ArrowException, OSError) as exc:
        raise _bad_file(path, "Parquet", exc) from None
    cols: dict[str, np.ndarray | None] = {n: None for n in names}
    units = {}
    for n in use:
        f = schema.field(n)
        if f.metadata and b"unit" in f.metadata:
            units[n] = f.metadata[b"unit"].decode()
        col = tab.column(n)
        if not (pa.types.is_floating(col.type) or pa.types.is_integer(col.type)):
            raise UserError(f"{path}: column '{n}' holds {col.type}, not numbers")
        cols[n] = col.to_numpy(zero_copy_only=False).astype(float)
    meta = {k.decode(): v.decode() for k, v in (schema.metadata or {}).items() if not k.startswith(b"pandas")}
    return RawTable("Parquet", cols, units, meta)


# --- MATLAB ---------------------------------------------------------------------------------------


def _mat_columns(path: Path, variables: dict, wanted) -> RawTable:
    structs = [v for v in variables.values() if isinstance(v, dict)]
    if not any(n in variables for n in wanted) and len(structs) == 1:
        variables = structs[0]
    cols: dict[str, np.ndarray | None] = {}
    meta: dict[str, str] = {}
    for n, v in variables.items():
        if isinstance(v, str):
            meta[n] = v
            continue
        a = np.asarray(v)
        if a.dtype.kind not in "fiub":
            continue
        if a.size == 1:
            meta[n] = repr(float(a.ravel()[0]))
        elif a.ndim == 1 or (a.ndim == 2 and 1 in a.shape):
            cols[n] = a.ravel().astype(float)
        elif n in wanted:
            raise UserError(f"{path}: variable '{n}' is a {a.shape[0]}x{a.shape[1]} matrix, not a vector")
    return RawTable("MATLAB", cols, meta=meta)


def read_mat(path: Path, wanted: list[str]) -> RawTable:
    import scipy.io

    try:
        variables = scipy.io.loadmat(path, squeeze_me=True, simplify_cells=True)
    except NotImplementedError:  # v7.3 without the HDF5 signature where we looked
        return read_mat73(path, wanted)
    except Exception as exc:  # noqa: BLE001 - scipy raises many types for a corrupt file
        raise _bad_file(path, "MATLAB", exc) from None
    return _mat_columns(path, {k: v for k, v in variables.items() if not k.startswith("__")}, wanted)


def read_mat73(path: Path, wanted: list[str]) -> RawTable:
    import h5py

    try:
        with h5py.File(path, "r") as f:
            variables = {}
            for n, ds in f.items():
                if isinstance(ds, h5py.Dataset) and ds.dtype.kind in "fiu" and not n.startswith("#"):
                    variables[n] = ds[()]
    except Exception as exc:  # noqa: BLE001 - h5py raises OSError/KeyError/ValueError for a bad file
        raise _bad_file(path, "MATLAB v7.3 (HDF5)", exc) from None
    return _mat_columns(path, variables, wanted)


# --- MDF4 -----------------------------------------------------------------------------------------


def _open_mdf(path: Path):
    """asammdf.MDF(path), or the UserError of a file it cannot read. A half-built MDF4 object of a
    corrupt file fails again in its ``__del__`` (asammdf 8: "Exception ignored in MDF4.__del__"
    with a traceback on stderr); that second, expected failure is kept off the user's screen."""
    import asammdf

    default = sys.unraisablehook

    def hook(u):
        if getattr(u.object, "__qualname__", "") != "MDF4.__del__":
            default(u)

    sys.unraisablehook = hook
    try:
        try:
            return asammdf.MDF(str(path))
        except Exception as exc:  # noqa: BLE001 - asammdf raises many types for a corrupt file
            bad = _bad_file(path, "MDF", exc)
        gc.collect()  # the half-built object goes now, while the hook is in place
    finally:
        sys.unraisablehook = default
    raise bad


def read_mdf(path: Path, wanted: list[str]) -> RawTable:
    mdf = _open_mdf(path)
    try:
        names = [n for n in mdf.channels_db if not n.startswith("$")]
        multi = [n for n in names if n in wanted and len(mdf.channels_db[n]) > 1]
        if multi:
            raise UserError(f"{path}: channel '{multi[0]}' appears more than once (each signal must be named once)")
        cols: dict[str, np.ndarray | None] = {n: None for n in names}
        units, stamps = {}, {}
        for n in names:
            if n not in wanted:
                continue
            try:
                sig = mdf.get(n)
            except Exception as exc:  # noqa: BLE001
                raise _bad_file(path, "MDF", exc) from None
            cols[n] = np.asarray(sig.samples, dtype=float)
            stamps[n] = np.asarray(sig.timestamps, dtype=float)
            if sig.unit:
                units[n] = sig.unit
        comment = str(getattr(mdf.header, "comment", "") or "")
    finally:
        mdf.close()
    if cols.get("time_s") is None and stamps:  # no time channel asked for: the channels' own master time
        first = next(iter(stamps))
        cols["time_s"], units["time_s"] = stamps[first], "s"
    return RawTable("MDF", cols, units, meta_from_lines(re.sub(r"<[^>]+>", "\n", comment).splitlines()), timestamps=stamps)


# --- CAN logs ---------------------------------------------------------------------------------------


def _mdf_can_log(path: Path) -> bool:
    """An MDF4 file with ASAM bus-logging CAN frames (``CAN_DataFrame``), as the rig loop's ``--log x.mf4``."""
    import asammdf

    try:
        with asammdf.MDF(str(path)) as mdf:
            return "CAN_DataFrame.DataBytes" in mdf.channels_db
    except Exception:  # noqa: BLE001 - not readable as MDF: read_mdf says why
        return False


def _mdf_reference(path: Path):
    """The reference a rig-loop MDF4 log carries among its decoded signals (``theta_ref_deg``), else None."""
    import asammdf

    with asammdf.MDF(str(path)) as mdf:
        if "theta_ref_deg" not in mdf.channels_db:
            return None
        return {"values_deg": np.asarray(mdf.get("theta_ref_deg").samples, dtype=float), "source": str(path)}


def parse_reference(spec) -> dict:
    """``chirp:AMP_DEG:F0_HZ:F1_HZ:lin|log`` or a table file with a ``theta_ref_deg`` column."""
    if isinstance(spec, dict):
        return spec
    s = str(spec)
    if s.startswith("chirp:"):
        parts = s.split(":")[1:]
        try:
            amp, f0, f1 = (float(v) for v in parts[:3])
            kind = parts[3] if len(parts) > 3 else "log"
        except (ValueError, IndexError):
            raise UserError(
                f"reference {s}: expected chirp:AMP_DEG:F0_HZ:F1_HZ:lin|log, for example chirp:0.5:1:30:log", "reference"
            ) from None
        if kind not in ("lin", "log") or not (amp > 0 and 0 < f0 < f1):
            raise UserError(f"reference {s}: need amplitude > 0, 0 < f0 < f1 and lin or log", "reference")
        return {"chirp": kind, "amplitude_deg": amp, "f0_hz": f0, "f1_hz": f1}
    return {"table": s}


def _sibling_reference(path: Path):
    from ..can_log import run_files, signal_table_beside

    table = signal_table_beside(path)  # the rig loop's table: <stem>.csv
    if table is not None:
        return {"table": str(table)}
    ev = run_files(path).events
    if ev.exists():
        import json

        try:
            sweep = json.loads(ev.read_text()).get("sweep")
        except (ValueError, OSError, AttributeError):
            sweep = None
        if isinstance(sweep, dict) and {"amplitude_deg", "f0_hz", "f1_hz"} <= set(sweep):
            return {"chirp": sweep.get("chirp", "log"), **{k: float(sweep[k]) for k in ("amplitude_deg", "f0_hz", "f1_hz")}}
    return None


def _reference_deg(path: Path, ref: dict, n: int, Ts: float) -> np.ndarray:
    if "values_deg" in ref:  # carried by the log itself (MDF4)
        r = ref["values_deg"]
        if len(r) != n:
            raise UserError(f"{path}: its theta_ref_deg has {len(r)} samples, its CAN frames {n} sensor frames")
        return r
    if "table" in ref:
        tp = Path(ref["table"])
        tab = read_table(tp, ["theta_ref_deg"])
        r = tab.columns.get("theta_ref_deg")
        if r is None:
            raise UserError(f"{tp}: reference table has no column 'theta_ref_deg'")
        if len(r) != n:
            raise UserError(f"{tp}: reference table has {len(r)} samples, the CAN log {path} has {n} sensor frames")
        return r
    from ..twin import chirp_reference_deg

    return chirp_reference_deg(np.arange(n) * Ts, ref["amplitude_deg"], ref["f0_hz"], ref["f1_hz"], ref["chirp"])


def read_can_log(path: Path, kind: str, *, Ts: float | None, reference=None) -> RawTable:
    """A rig-loop log: one sample per SENSOR frame, with the first DRIVE_CMD that follows it,
    until the STATUS frame that starts the safe stop.

    The rig loop logs no reference (theta_ref is computed on the real-time side and never put on
    the bus), so the reference comes from ``reference`` (``parse_reference``), else from the
    log's sibling signal table (``<stem>.csv``, as ``run`` writes it) or a ``sweep`` entry of its
    events file.
    Time is the sample count at Ts (lockstep logs carry no wall time); a lost frame (a gap in
    the sensor counter) or a frame failing its checksum is refused with its sample.
    """
    from ..can_frames import STATES as RIG_STATES
    from ..can_frames import codecs as dbc_codecs
    from ..can_log import CanLog

    sens = dbc_codecs()["SENSOR"]
    ended = {RIG_STATES[s] for s in ("stopping", "safe", "fault")}
    ang: list[float] = []
    frc: list[float] = []
    pa: list[float] = []
    pb: list[float] = []
    cur: list[float] = []
    sel: list[int] = []
    c_em = None
    want_drive = False
    last_ctr = None
    try:
        for frame in CanLog(path, kind):  # refuses a SENSOR frame failing its checksum, naming its sample
            name = frame.name
            if name == "SENSOR":
                d = frame.signals
                ctr = int(d["SNS_Counter"])
                if last_ctr is not None and ctr != (last_ctr + 1) % 16:
                    raise UserError(
                        f"{path}: sensor counter jumps from {last_ctr} to {ctr} at sample {len(ang)}: "
                        "frames were lost, the record has a gap"
                    )
                if want_drive:
                    raise UserError(f"{path}: no DRIVE_CMD frame between the sensor frames of samples {len(ang) - 1} and {len(ang)}")
                last_ctr = ctr
                ang.append(d["SNS_LeverAngle"])
                frc.append(d["SNS_Force"])
                s = int(d["SNS_PressureSel"])
                sel.append(s)
                pa.append(d["SNS_PressureA"] if s == 0 else np.nan)
                pb.append(d["SNS_PressureB"] if s == 1 else np.nan)
                want_drive = True
            elif name == "DRIVE_CMD" and want_drive:
                cur.append(frame.signals["DRV_Current"])
                want_drive = False
            elif name == "STATUS" and ang and int(frame.signals["ST_State"]) in ended:
                break  # the safe stop: later sensor frames answer the ramp, not the run
            elif name == "REMSA_CMD" and c_em is None:
                d = frame.signals
                if d["REM_Enable"]:
                    c_em = float(d["REM_Damping"])
    except UserError:
        raise
    except Exception as exc:  # noqa: BLE001 - python-can readers raise struct.error, zlib.error, ValueError...
        raise _bad_file(path, kind.upper(), exc) from None
    if not ang:
        raise UserError(f"{path}: no SENSOR frames (ID 0x{sens.frame_id:x}) in the log: not a rig-loop log")
    if want_drive:  # the last sensor frame got no command (the run ended): drop it
        for a in (ang, frc, pa, pb, sel):
            a.pop()
    n = len(ang)
    if Ts is None:
        raise UserError(f"{path}: a CAN log needs the model's Ts to build its time base")
    ref = parse_reference(reference) if reference is not None else (kind == "mf4" and _mdf_reference(path)) or _sibling_reference(path)
    if ref is None:
        raise UserError(
            f"{path}: the rig loop does not put theta_ref on CAN; give it with "
            "reference chirp:AMP_DEG:F0_HZ:F1_HZ:lin|log or reference TABLE (theta_ref_deg column), "
            "or keep the run's signal table (<log stem>.csv) beside the log",
            "reference",
        )

    def hold(v):
        a = np.array(v, dtype=float)
        ok = np.flatnonzero(np.isfinite(a))
        if not ok.size:
            return None
        idx = np.maximum.accumulate(np.where(np.isfinite(a), np.arange(n), 0))
        idx[: ok[0]] = ok[0]
        return a[idx]

    cols: dict[str, np.ndarray | None] = {
        "time_s": np.arange(n) * Ts,
        "theta_ref_deg": np.asarray(_reference_deg(path, ref, n, Ts), dtype=float),
        "theta_deg": np.array(ang),
        "i_in_A": np.array(cur, dtype=float),
        "force_N": np.array(frc, dtype=float),
    }
    for name, v in (("p_a_bar", pa), ("p_b_bar", pb)):
        h = hold(v)
        if h is not None:
            cols[name] = h
    meta = {"c_em_N_s_m": repr(c_em)} if c_em is not None else {}
    t = RawTable(kind.upper(), cols, meta=meta, time_from=f"{n} sensor frames at Ts = {Ts:g} s")
    t.quantisation = {
        "theta_deg": sens.sigs["SNS_LeverAngle"].scale,
        "force_N": sens.sigs["SNS_Force"].scale,
        "p_a_bar": sens.sigs["SNS_PressureA"].scale,
        "p_b_bar": sens.sigs["SNS_PressureB"].scale,
    }
    return t


def write_can_log(df, path: str | Path, c_em: float = 0.0) -> Path:
    """Write a sweep table as the rig loop would log it (SENSOR rx, DRIVE_CMD tx; BLF or ASC by
    extension), encoded through the DBC. Values outside a signal's grid are rounded to it."""
    import can

    from ..can_frames import codecs as dbc_codecs

    cd = dbc_codecs()
    sens, drv, rem = cd["SENSOR"], cd["DRIVE_CMD"], cd["REMSA_CMD"]
    path = Path(path)
    with can.Logger(str(path)) as log:
        log(
            can.Message(
                timestamp=0.0,
                arbitration_id=rem.frame_id,
                is_extended_id=False,
                data=rem.encode({"REM_Damping": c_em, "REM_Enable": 1, "REM_Counter": 0}),
            )
        )
        th, fo = df["theta_deg"].to_numpy(), df["force_N"].to_numpy()
        pa, pb, cur = df["p_a_bar"].to_numpy(), df["p_b_bar"].to_numpy(), df["i_in_A"].to_numpy()
        t = df["time_s"].to_numpy()
        for k in range(len(df)):
            sel = k % 2
            v = {
                "SNS_LeverAngle": th[k],
                "SNS_Force": fo[k],
                "SNS_Counter": k % 16,
                "SNS_PressureSel": sel,
                ("SNS_PressureB" if sel else "SNS_PressureA"): (pb if sel else pa)[k],
            }
            log(can.Message(timestamp=float(t[k]), arbitration_id=sens.frame_id, is_extended_id=False, is_rx=True, data=sens.encode(v)))
            log(
                can.Message(
                    timestamp=float(t[k]) + 1e-5,
                    arbitration_id=drv.frame_id,
                    is_extended_id=False,
                    is_rx=False,
                    data=drv.encode({"DRV_Current": cur[k], "DRV_Counter": k % 4}),
                )
            )
    return path
