"""The REmSA damping c_em over a test: a constant, a square wave, a skyhook-like continuous law, or
a file of time and c_em. One profile gives the c_em of every tick, which the rig sends in REMSA_CMD
and feeds to the step, and which ``simulate`` gives the plant and the controller alike."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import UserError
from .inputs import regular_file

KINDS = ("constant", "square", "skyhook", "file")
#: the REMSA_CMD frame carries 0..6553.5 N*s/m (16 bits at 0.1); a profile stays within a REmSA's range
MAX_CEM_N_S_M = 6553.5


@dataclass(frozen=True)
class CemProfile:
    """c_em(t) [N*s/m]. ``square``: ``low``/``high`` alternating every half ``period_s``;
    ``skyhook``: ``low + (high - low) (1 + sin(2 pi t / period_s)) / 2`` shaped like a semi-active
    law's continuous command; ``file``: linear interpolation of (time_s, c_em_N_s_m) held at its ends."""

    kind: str = "constant"
    low_N_s_m: float = 0.0
    high_N_s_m: float = 0.0
    period_s: float = 0.1
    path: str | None = None

    @staticmethod
    def constant(c_em: float) -> CemProfile:
        return CemProfile("constant", c_em, c_em)

    @staticmethod
    def parse(text: str) -> CemProfile:
        """``750``, ``square:0:1500:0.1`` (low, high, period in s), ``skyhook:0:1500:0.5``, or a file path."""
        parts = text.split(":")
        try:
            if len(parts) == 1 and _is_number(text):
                return CemProfile.constant(float(text)).validate()
            if parts[0] in ("square", "skyhook") and len(parts) == 4:
                return CemProfile(parts[0], float(parts[1]), float(parts[2]), float(parts[3])).validate()
        except ValueError:
            pass
        if len(parts) == 1 or (len(parts) == 2 and parts[0] == "file"):
            return CemProfile("file", path=parts[-1]).validate()
        raise UserError(
            f"cem_profile {text!r}: use a number (N*s/m), square:LOW:HIGH:PERIOD_S, skyhook:LOW:HIGH:PERIOD_S or a CSV file",
            "cem_profile",
        )

    def validate(self) -> CemProfile:
        if self.kind not in KINDS:
            raise UserError(f"cem_profile kind {self.kind!r}: unknown (use one of {', '.join(KINDS)})", "cem_profile")
        for name in ("low_N_s_m", "high_N_s_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0 <= v <= MAX_CEM_N_S_M):
                raise UserError(f"cem_profile {name} = {v!r}: must be 0 to {MAX_CEM_N_S_M:g} N*s/m (the REMSA_CMD range)", "cem_profile")
        if self.kind in ("square", "skyhook") and not (math.isfinite(self.period_s) and 1e-3 <= self.period_s <= 3600):
            raise UserError(f"cem_profile period_s = {self.period_s!r}: must be 0.001 to 3600 s", "cem_profile")
        if self.kind == "file":
            self._table()
        return self

    def _table(self) -> tuple[np.ndarray, np.ndarray]:
        import pandas as pd

        path = regular_file(Path(str(self.path)), "c_em profile")
        try:
            df = pd.read_csv(path, comment="#")
        except Exception as exc:  # noqa: BLE001 - any unreadable file is one line
            raise UserError(f"{path}: not a readable CSV c_em profile ({type(exc).__name__})", "cem_profile") from None
        if list(df.columns[:2]) != ["time_s", "c_em_N_s_m"] or len(df) < 1:
            raise UserError(f"{path}: a c_em profile needs the columns time_s, c_em_N_s_m", "cem_profile")
        t, c = (np.asarray(df[k], dtype=float) for k in ("time_s", "c_em_N_s_m"))
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(c))) or np.any(np.diff(t) <= 0):
            raise UserError(f"{path}: time_s must be finite and increasing, c_em_N_s_m finite", "cem_profile")
        if c.min() < 0 or c.max() > MAX_CEM_N_S_M:
            raise UserError(f"{path}: c_em_N_s_m must be 0 to {MAX_CEM_N_S_M:g} N*s/m (the REMSA_CMD range)", "cem_profile")
        return t, c

    def samples(self, n: int, Ts: float) -> np.ndarray:
        """c_em [N*s/m] at the ticks 0..n-1 of sample time Ts."""
        t = np.arange(n) * Ts
        if self.kind == "constant":
            return np.full(n, float(self.low_N_s_m))
        if self.kind == "square":
            return np.where(np.floor(2 * t / self.period_s) % 2 == 0, self.low_N_s_m, self.high_N_s_m).astype(float)
        if self.kind == "skyhook":
            return self.low_N_s_m + (self.high_N_s_m - self.low_N_s_m) * 0.5 * (1 + np.sin(2 * np.pi * t / self.period_s))
        tt, cc = self._table()
        return np.interp(t, tt, cc)

    def label(self) -> str:
        if self.kind == "constant":
            return f"{self.low_N_s_m:g} N*s/m"
        if self.kind == "file":
            return f"file {self.path}"
        return f"{self.kind} {self.low_N_s_m:g}-{self.high_N_s_m:g} N*s/m, period {self.period_s:g} s"


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True
