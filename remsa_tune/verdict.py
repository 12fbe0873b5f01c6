"""Is a result good enough? The targets of a tuning, a run or a scenario, and their evaluation.

One definition for ``optimise``, ``run``, ``capability`` and the campaign (layer 0: it imports
nothing of the package but the errors). Each target is a bound on one figure of a result:

=================  ==========================  =========================================
target             figure (key in the result)  default
=================  ==========================  =========================================
fit ratio g        ``fit_ratio_pct``           >= 95 % (the README's goal, eq 17)
RMS current        ``rms_current_A``           <= 12 A (``RobustOptions.rms_max_A``)
commanded peak     ``peak_command_A``          <= 60 % of i_sat (42 A at 70 A)
time at the limit  ``saturated_pct``           <= 0.01 % of the samples
delay margin       ``delay_margin_s``          >= 1 ms at the drive input
=================  ==========================  =========================================

A figure that a result does not carry (``None``, NaN or missing) is *not measured*: it neither
passes nor fails, and the verdict says so. A load passes when every measured figure meets its
target; the whole passes when every load does. ``evaluate`` returns the JSON form::

    {"targets": {...}, "per_load": [{"c_em_N_s_m", "checks": [...], "pass"}, ...], "pass": bool}
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

from .errors import UserError

#: the default commanded-peak target as a share of the drive limit i_sat
PEAK_SHARE_OF_ISAT = 0.6


@dataclass(frozen=True)
class Targets:
    fit_ratio_min_pct: float = 95.0
    rms_current_max_A: float = 12.0
    #: None: PEAK_SHARE_OF_ISAT x the plant's i_sat (``resolved``)
    peak_command_max_A: float | None = None
    saturated_max_pct: float = 0.01
    delay_margin_min_ms: float = 1.0

    def resolved(self, i_sat_A: float) -> Targets:
        """The targets with the peak bound in amperes (60 % of ``i_sat_A`` unless given)."""
        t = self if self.peak_command_max_A is not None else replace(self, peak_command_max_A=PEAK_SHARE_OF_ISAT * i_sat_A)
        return t.checked()

    def checked(self) -> Targets:
        """Every bound finite and in range, else one UserError naming the field."""
        bounds = {
            "fit_ratio_min_pct": (-1e6, 100.0),
            "rms_current_max_A": (0.0, 1e4),
            "peak_command_max_A": (0.0, 1e4),
            "saturated_max_pct": (0.0, 100.0),
            "delay_margin_min_ms": (0.0, 1e3),
        }
        for name, (lo, hi) in bounds.items():
            v = getattr(self, name)
            if v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v <= hi:
                raise UserError(f"target_{name} = {v!r}: must be a number from {lo:g} to {hi:g}", f"target_{name}")
        return self

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_table(cls, table: dict, where: str) -> Targets:
        """A campaign file's ``[targets]`` table (the field names above): unknown keys refused."""
        known = {f.name for f in fields(cls)}
        for k, v in table.items():
            if k not in known:
                raise UserError(f"{where}: unknown key '{k}' (known: {', '.join(sorted(known))})")
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise UserError(f"{where}: '{k}' = {v!r} is not a number")
        try:
            return cls(**{k: float(v) for k, v in table.items()}).checked()
        except UserError as exc:
            raise UserError(f"{where}: {str(exc).removeprefix('target_')}") from None


#: (target field, result key, label, unit, "min" or "max", scale from the result's unit to the target's)
CHECKS = (
    ("fit_ratio_min_pct", "fit_ratio_pct", "fit ratio g", "%", "min", 1.0),
    ("rms_current_max_A", "rms_current_A", "RMS current", "A", "max", 1.0),
    ("peak_command_max_A", "peak_command_A", "commanded peak current", "A", "max", 1.0),
    ("saturated_max_pct", "saturated_pct", "time at the drive limit", "%", "max", 1.0),
    ("delay_margin_min_ms", "delay_margin_s", "delay margin", "ms", "min", 1e3),
)


def figures(m: dict) -> dict:
    """The figures a verdict reads, from a result dict (simulate's metrics, the rig loop's summary,
    a capability row, a table row): the commanded peak is ``peak_command_A`` or, from results
    written before it existed, ``peak_current_demand_A``; anything missing is None."""
    out = {key: m.get(key) for _, key, *_ in CHECKS}
    if out["peak_command_A"] is None:
        out["peak_command_A"] = m.get("peak_current_demand_A")
    return out


def _num(v) -> float | None:
    if v is None or isinstance(v, bool):
        return None
    try:
        v = float(v)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def check_load(m: dict, targets: Targets, c_em_N_s_m: float | None = None, label: str | None = None) -> dict:
    """One load's checks: each figure beside its bound, ``pass`` True/False, or None when not measured.
    A load with an infinite delay margin (a loop that no drive lag destabilises) passes it."""
    fig = figures(m)
    checks: list[dict] = []
    ok = True
    value: float | None
    passed: bool | None
    for tname, key, name, unit, kind, scale in CHECKS:
        limit = getattr(targets, tname)
        raw = fig[key]
        if key == "delay_margin_s" and raw is not None and isinstance(raw, (int, float)) and math.isinf(raw) and raw > 0:
            value, passed = math.inf, True
        else:
            value = _num(raw)
            value = None if value is None else value * scale
            passed = None if value is None or limit is None else bool(value >= limit if kind == "min" else value <= limit)
        if passed is False:
            ok = False
        c = {"target": name, "key": key, "value": value, "limit": limit, "unit": unit, "kind": kind, "pass": passed}
        if value is not None and math.isinf(value):
            c["note"] = "infinite: no gain crossover"  # JSON writes inf as null
        checks.append(c)
    if all(c["pass"] is None for c in checks):
        ok = False  # nothing measured is no evidence of anything
    row: dict = {"c_em_N_s_m": c_em_N_s_m, "checks": checks, "pass": ok}
    if label:
        row["label"] = label
    return row


def evaluate(loads: list[dict], targets: Targets) -> dict:
    """``loads``: one dict per load, its figures plus ``c_em_N_s_m`` (and optionally ``label``).
    Returns {"targets", "per_load", "pass"}: pass when every load passes (and there is one)."""
    per = [check_load(m, targets, m.get("c_em_N_s_m"), m.get("label")) for m in loads]
    return {"targets": targets.as_dict(), "per_load": per, "pass": bool(per) and all(r["pass"] for r in per)}


def failures(v: dict) -> list[str]:
    """One sentence per missed target: 'c_em = 500 N·s/m: fit ratio g 93.1 % < 95 %'."""
    out = []
    for r in v["per_load"]:
        where = r.get("label") or (f"c_em = {r['c_em_N_s_m']:g} N·s/m" if r.get("c_em_N_s_m") is not None else "the run")
        for c in r["checks"]:
            if c["pass"] is False:
                op = "<" if c["kind"] == "min" else ">"
                out.append(f"{where}: {c['target']} {fmt(c['value'], c['unit'])} {op} {fmt(c['limit'], c['unit'])}")
    return out


def not_measured(v: dict) -> list[str]:
    """The targets no load measured (e.g. the delay margin of a single run)."""
    names = []
    for _tname, key, name, *_ in CHECKS:
        if v["per_load"] and all(next(c for c in r["checks"] if c["key"] == key)["pass"] is None for r in v["per_load"]):
            names.append(name)
    return names


def fmt(value, unit: str) -> str:
    """A figure with its unit, at a fixed precision: '93.1 %', '11.84 A', '0.004 %', '1.23 ms', '∞ ms'."""
    if value is None:
        return "not measured"
    if math.isinf(value):
        return f"∞ {unit}"
    digits = {"%": 3 if abs(value) < 0.1 else 1, "A": 2, "ms": 2}.get(unit, 3)
    return f"{value:.{digits}f} {unit}"


def summary_line(v: dict, what: str = "load") -> str:
    """'verdict: PASS (4 of 4 loads meet every measured target)' or 'verdict: FAIL (...): <first misses>'."""
    n = len(v["per_load"])
    good = sum(r["pass"] for r in v["per_load"])
    head = f"verdict: {'PASS' if v['pass'] else 'FAIL'} ({good} of {n} {what}{'s' if n != 1 else ''} meet every measured target)"
    miss = failures(v)
    if miss:
        head += ": " + "; ".join(miss[:3]) + (f"; and {len(miss) - 3} more" if len(miss) > 3 else "")
    nm = not_measured(v)
    if nm:
        head += f" [not measured: {', '.join(nm)}]"
    return head


def table_rows(v: dict) -> tuple[list[str], list[list[str]]]:
    """The verdict as a table: one row per load, one column per target ('93.1 % ✗'), and pass/fail."""
    head = ["load"] + [f"{c[2]} ({'≥' if c[4] == 'min' else '≤'} {fmt(_limit(v, c[0]), c[3])})" for c in CHECKS] + ["verdict"]
    rows = []
    for r in v["per_load"]:
        where = r.get("label") or (f"{r['c_em_N_s_m']:g} N·s/m" if r.get("c_em_N_s_m") is not None else "run")
        cells = ["—" if c["value"] is None else f"{fmt(c['value'], c['unit'])} {'✓' if c['pass'] else '✗'}" for c in r["checks"]]
        rows.append([where, *cells, "PASS" if r["pass"] else "FAIL"])
    return head, rows


def _limit(v: dict, tname: str):
    return v["targets"].get(tname)
