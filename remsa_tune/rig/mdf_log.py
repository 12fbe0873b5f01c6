"""The rig loop's log as MDF4 (``--log run.mf4``): the raw CAN frames and the decoded signals.

During the run python-can's MF4Writer (asammdf) logs every frame as the ASAM bus-logging groups
(``CAN_DataFrame`` with ID, DLC and data bytes). After it, :func:`add_signals` appends the loop's
decoded physical signals (the signal table: reference, measured angle, force, pressures,
currents) as one more channel group, each channel with its unit, and the run's figures in the
header comment; the file is rewritten under a temporary name and renamed, so a failure leaves
the frames logged during the run as they were.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..can_log import mf4_support  # noqa: F401 (re-exported: the rig loop calls it before writing an .mf4)

#: unit of a signal from its name's suffix (the project's names carry their units)
UNITS = (("_deg", "deg"), ("_N", "N"), ("_bar", "bar"), ("_A", "A"), ("_us", "us"), ("_s", "s"), ("_N_s_m", "N*s/m"))
SIGNALS_COMMENT = "remsa-tune rig loop: decoded physical signals, one row per tick"


def unit(name: str) -> str:
    return next((u for suffix, u in sorted(UNITS, key=lambda kv: -len(kv[0])) if name.endswith(suffix)), "")


def add_signals(path: str | Path, df, meta: dict) -> list[str]:
    """Append the decoded signal table ``df`` (a ``time_s`` column and one column per signal) to the
    MDF4 CAN log at ``path``; ``meta``: name -> value lines for the header comment. Returns the
    errors (empty: written)."""
    import asammdf

    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp.mf4")  # asammdf gives a saved file the .mf4 suffix
    try:
        with asammdf.MDF(str(path)) as mdf:
            t = np.asarray(df["time_s"], dtype=float)
            sigs = [
                asammdf.Signal(np.asarray(df[c], dtype=float), t, name=c, unit=unit(c), comment=f"rig loop signal {c}")
                for c in df.columns
                if c != "time_s"
            ]
            if sigs:
                mdf.append(sigs, comment=SIGNALS_COMMENT, common_timebase=True)
            lines = "\n".join(f"{k}: {v}" for k, v in meta.items())
            mdf.header.comment = f"<HDcomment><TX>remsa-tune rig loop\n{lines}</TX></HDcomment>"
            tmp = Path(mdf.save(str(tmp), overwrite=True))
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
        return []
    except Exception as exc:  # noqa: BLE001 - asammdf raises many types; the frames stay as logged
        return [f"{path}: the decoded signals were not added ({type(exc).__name__}: {exc}); the CAN frames are kept"]
    finally:
        tmp.unlink(missing_ok=True)
