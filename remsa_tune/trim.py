"""Hand trimming that keeps the safety checks (`remsa-tune tuning set`).

``trim`` applies named changes (``pid.P=3.2``, ``gd.p4=600``, ``gp.c_em_N_s_m=500``,
``gp.params.k_h=2e13``) to a verified tuning, checks every value as a tuning file's value is
checked, re-runs the deployment gate (``gate.check``) and the robustness checks of ``optimise``
(every HiL pole damped >= ``RobustOptions.min_damping`` on the oil-temperature plant variants)
at every load the tuning was made for, and writes a new tuning: its own digest, the figures it
achieved, and a ``history`` entry saying what changed, who changed it and when.

Refusals: an unknown name or an out-of-range value is a UserError (exit 2); a trim the gate or
the robustness checks refuse is :class:`gate.GateRefused` (exit 1), naming the load and the figure.
"""

from __future__ import annotations

import dataclasses
import getpass
import math
from datetime import UTC, datetime
from pathlib import Path

from . import gate
from .errors import UserError
from .params import GROUPS, PAPER_LOADS_N_S_M, Params, param_info
from .tuning import GD_KEYS, MODEL_GROUPS, PID_KEYS, Tuning

TOOL = "remsa-tune tuning set"


def trimmable() -> list[str]:
    """The names a trim may change."""
    model = [f.name for g in MODEL_GROUPS for f in dataclasses.fields(GROUPS[g])]
    return [*(f"pid.{k}" for k in PID_KEYS), *(f"gd.{k}" for k in GD_KEYS), "gp.c_em_N_s_m", *(f"gp.params.{k}" for k in model)]


def parse_changes(items) -> dict[str, float]:
    """``NAME=VALUE`` items -> {name: value}; an item that is not one, or a value that is not a number: UserError."""
    out: dict[str, float] = {}
    for item in items:
        name, eq, raw = str(item).partition("=")
        if not eq or not name.strip():
            raise UserError(f"trim {item}: expected NAME=VALUE, for example pid.P=3.2")
        try:
            out[name.strip()] = float(raw)
        except ValueError:
            raise UserError(f"trim {item}: '{raw}' is not a number") from None
    if not out:
        raise UserError("trim: nothing to change (give NAME=VALUE, for example pid.P=3.2)")
    return out


def apply(tuning: Tuning, changes: dict[str, float]) -> tuple[Tuning, dict]:
    """(the trimmed tuning, {name: {"from": old, "to": new}}). An unknown name or a value a tuning file
    could not hold (not finite, wrong sign, outside the plausible range) is one UserError naming it."""
    from .params import _check_value
    from .sim.simulate import MAX_CEM_N_S_M

    known = trimmable()
    info = param_info()
    pid, gd, model, gp_cem = dict(tuning.pid), dict(tuning.gd), dict(tuning.model), tuning.gp_cem
    diff = {}
    for name, v in changes.items():
        if name not in known:
            raise UserError(f"trim: unknown name '{name}' (known: pid.*, gd.*, gp.c_em_N_s_m, gp.params.*)")
        key = name.rsplit(".", 1)[1]
        if name == "gp.c_em_N_s_m":
            if not (math.isfinite(v) and 0.0 <= v <= MAX_CEM_N_S_M):
                raise UserError(f"trim: gp.c_em_N_s_m = {v!r} must be 0 to {MAX_CEM_N_S_M:g} N*s/m")
            old, gp_cem = gp_cem, v
        else:
            _check_value(info[key]["group"], key, v, f"trim {name}")
            table = pid if name.startswith("pid.") else gd if name.startswith("gd.") else model
            old, table[key] = table[key], v
        diff[name] = {"from": old, "to": v}
    return tuning.with_values(pid=pid, gd=gd, model=model, gp_cem=gp_cem), diff


def _loads_and_road(tuning: Tuning):
    from .sim.simulate import Scenario

    sc, d = tuning.scenarios or {}, Scenario()
    loads = sorted({float(c) for c in sc.get("c_em_N_s_m", [])} or set(PAPER_LOADS_N_S_M))
    return loads, (sc.get("road_class", d.road_class), sc.get("speed_kmh", d.speed_kmh), sc.get("road_convention", d.road_convention))


def robustness(tuning: Tuning, plant: Params, loads, speed_kmh: float) -> list[gate.Check]:
    """optimise's robustness checks: at every load and oil-temperature variant (k_h, c_h of the plant
    scaled as ``RobustOptions.variants``), the least damping ratio of the HiL poles >= min_damping."""
    from . import analysis
    from .optimise.robust import RobustOptions
    from .tuning import controller_setup

    opts = RobustOptions()
    out = []
    for c in loads:
        for kf, cf in opts.variants:
            p = plant.replace(f"{plant.source}, k_h x{kf:g}, c_h x{cf:g}", k_h=plant.bench.k_h * kf, c_h=plant.bench.c_h * cf)
            pl, md = controller_setup(p, tuning.compensation, c, tuning)
            zeta = min(pole.damping for pole in analysis.hil_poles(pl, tuning.compensation, c, speed_kmh, model=md))
            out.append(gate.Check(f"least pole damping (k_h x{kf:g}, c_h x{cf:g})", c, zeta, opts.min_damping, zeta >= opts.min_damping))
    return out


def figures(tuning: Tuning, plant: Params, loads, road) -> dict:
    """g, RMS and peak current of a 20 s run at each load (the gate's scenario: seed 0)."""
    from .sim.simulate import Scenario, simulate

    out = {}
    for c in loads:
        sc = Scenario(c_em_N_s_m=c, road_class=road[0], speed_kmh=road[1], road_convention=road[2], duration_s=20.0, seed=0)
        m = simulate(plant, sc, tuning=tuning).metrics
        out[f"{c:g}"] = {k: m[k] for k in ("fit_ratio_pct", "rms_current_A", "peak_current_A")}
    return out


def user() -> str:
    try:
        return getpass.getuser()
    except (OSError, KeyError):  # no login name (a container without one)
        return "unknown"


def trim(original: Tuning, changes: dict[str, float], plant: Params, out: str | Path, force: bool = False) -> dict:
    """Apply ``changes`` to ``original`` (a verified tuning), check, write ``out``. Returns the report:
    the changes, the gate's figures, the figures before and after at every load, the history entry."""
    from .reports.output import claim

    out = claim(out, force)  # refuse before the checks take their time
    trimmed, diff = apply(original, changes)
    loads, road = _loads_and_road(original)
    rep = gate.check(trimmed, plant, loads, road=road)
    rep.checks += robustness(trimmed, plant, loads, road[1])
    if not rep.ok:  # a trim is never deployed past the gate: no override to offer
        fails = rep.failures
        more = f" (and {len(fails) - 1} more)" if len(fails) > 1 else ""
        raise gate.GateRefused(f"trim refused by the deployment gate: {fails[0].line()}{more}; {out} not written")
    before, after = figures(original, plant, loads, road), figures(trimmed, plant, loads, road)
    entry = {
        "tool": TOOL,
        "changed": diff,
        "by": user(),
        "at": datetime.now(UTC).isoformat(timespec="seconds"),
        "from_digest": original.digest(),
        "to_digest": trimmed.digest(),
        "plant": plant.source,
        "gate": f"passed at c_em = {', '.join(f'{c:g}' for c in loads)} N*s/m",
    }
    achieved = {"source": TOOL, "figures": after, "gate": rep.as_dict()}
    result = trimmed.with_values(achieved=achieved, history=[*original.history, entry])
    path = result.write(out, force=True)
    return {
        "tuning": path,
        "digest": result.digest(),
        "from_digest": original.digest(),
        "changed": diff,
        "loads_N_s_m": loads,
        "before": before,
        "after": after,
        "gate": rep.as_dict(),
        "history_entry": entry,
    }
