"""Tuning of mode preview (issue 16): the lead on an MF tuning.

Mode preview is MF fed with the stroke reference ``preview_lead_s`` ahead (``models.modes.preview``),
so on a robust MF tuning (PID, G_d) the one new parameter is the lead. This scans it over a few
values on the design model (``simulate``: seal friction, drive lag and the [sensors] noise the model
has) at every load and seed, and takes the lead with the best worst g whose RMS current and
commanded peak stay within the caps (or within 10 % of MF's own figures where MF exceeds them).
"""

from __future__ import annotations

from ..params import Params, params_tables
from ..tuning import Tuning

LEADS_S = (0.0, 0.0005, 0.001, 0.0015, 0.002, 0.0025, 0.003, 0.0035)


def choose_lead(
    model: Params,
    mf: Tuning,
    cems,
    seeds=(0,),
    duration_s: float = 4.0,
    leads=LEADS_S,
    rms_max_A: float = 10.0,
    peak_max_A: float = 45.0,
    **scenario,
) -> tuple[Tuning, dict]:
    """(the preview tuning, the scan: lead -> load -> worst g, max RMS, max commanded peak)."""
    from ..sim.simulate import Scenario, simulate

    pv = mf.with_values(compensation="preview")
    scan: dict[float, dict[float, dict]] = {}
    best, caps = None, (rms_max_A, peak_max_A)
    for lead in leads:
        p = model.replace(f"{model.source} with preview_lead_s = {lead:g}", preview_lead_s=lead)
        t = pv.with_values(carried=params_tables(p))
        per = {}
        for c in cems:
            ms = [simulate(p, Scenario(c_em_N_s_m=c, duration_s=duration_s, seed=s, **scenario), tuning=t).metrics for s in seeds]
            per[c] = {
                "fit_ratio_pct_worst": min(m["fit_ratio_pct"] for m in ms),
                "rms_current_A_max": max(m["rms_current_A"] for m in ms),
                "peak_current_demand_A_max": max(m["peak_current_demand_A"] for m in ms),
            }
        scan[lead] = per
        worst = min(v["fit_ratio_pct_worst"] for v in per.values())
        rms, peak = max(v["rms_current_A_max"] for v in per.values()), max(v["peak_current_demand_A_max"] for v in per.values())
        if lead == leads[0]:  # the first lead (0: MF) sets the caps where MF itself exceeds them
            caps = (max(rms_max_A, 1.1 * rms), max(peak_max_A, 1.1 * peak))
        if rms <= caps[0] and peak <= caps[1] and (best is None or worst > best[1]):
            best = (lead, worst, t)
    assert best is not None  # the first lead is always within its own caps
    return best[2], {"lead_s": best[0], "caps_A": {"rms": caps[0], "peak": caps[1]}, "scan": scan}


def _window(plant: Params, c_em: float, tuning: Tuning, seed: int, start_s: float, horizon_s: float, road_convention: str) -> tuple:
    """(g [%], RMS current [A]) of ``tuning`` over [start_s, start_s + horizon_s] of its run on ``plant``."""
    from .. import metrics
    from ..sim.simulate import Scenario, simulate

    Ts = plant.controller.Ts
    sc = Scenario(c_em_N_s_m=c_em, road_convention=road_convention, seed=seed, duration_s=start_s + horizon_s + 4 * Ts)
    s = simulate(plant, sc, tuning=tuning).signals
    k0, n = int(round(start_s / Ts)), int(round(horizon_s / Ts))
    window = slice(k0, k0 + n + 1)
    return metrics.fit_ratio_pct(s["theta_ref_rad"][window], s["theta_l_rad"][window]), metrics.rms(s["i_in_A"][k0 : k0 + n])


def four_way(
    model: Params,
    mf: Tuning,
    pv: Tuning,
    cems,
    *,
    bound: bool = True,
    seed: int = 0,
    start_s: float = 5.0,
    horizon_s: float = 1.0,
    road_convention: str | None = None,
    **_road,
) -> list[dict]:
    """The report's four-way table of ``optimise --compensation preview``, one row per load: the
    optimal-control bound (``optimise.bound``: full preview, |i| <= i_sat) over ``horizon_s`` of the
    preview tuning's own run, the preview tuning's g there, and the causal MF tuning's and the
    paper's g over the same stretch of their runs (same road and seed), on ``model``. ``bound=False``
    leaves the bound out (the NLP takes tens of seconds per load)."""
    from ..scenario import DEFAULT_ROAD
    from .bound import tracking_bound

    conv = road_convention or DEFAULT_ROAD.road_convention
    carried = pv.carried_params()
    plant = model  # the model, with the preview tuning's own settings (its lead rides on the parameters)
    if carried is not None:
        cc = carried.compensation
        plant = model.replace("with the preview tuning's settings", preview_lead_s=cc.preview_lead_s, preview_lq_rho=cc.preview_lq_rho)
    paper = Tuning.from_params(model, "mf", scheduled=False)
    rows = []
    for c in cems:
        row: dict = {"c_em_N_s_m": float(c), "start_s": start_s, "horizon_s": horizon_s, "seed": seed}
        if bound:
            b = tracking_bound(plant, c, tuning=pv, seed=seed, start_s=start_s, horizon_s=horizon_s, road_convention=conv)
            row |= {"bound_g_pct": b["fit_ratio_pct"], "bound_rms_A": b["rms_current_A"], "bound_converged": b["converged"]}
        for lab, t in (("preview", pv), ("mf", mf), ("paper", paper)):
            g, rms = _window(plant if lab == "preview" else model, c, t, seed, start_s, horizon_s, conv)
            row |= {f"{lab}_g_pct": g, f"{lab}_rms_A": rms}
        rows.append(row)
    return rows


def four_way_markdown(rows: list[dict]) -> list[str]:
    """The four-way table as a report section (markdown lines)."""
    if not rows:
        return []
    r0 = rows[0]
    lines = [
        "",
        "## Preview: the bound, causal MF, preview and the paper's tuning at every load",
        "",
        f"g [%] (RMS current [A]) over {r0['horizon_s']:g} s from {r0['start_s']:g} s of each tuning's run on the model "
        f"(seed {r0['seed']}); the bound (`remsa_tune/optimise/bound.py`: full preview, |i| <= i_sat, on the preview "
        "tuning's stretch) is the best any current sequence reaches.",
        "",
        "| c_em [kN·s/m] | bound | causal MF | preview | paper | preview to bound [points] |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        b = f"{r['bound_g_pct']:.2f} ({r['bound_rms_A']:.2f})" if "bound_g_pct" in r else "—"
        gap = f"{r['bound_g_pct'] - r['preview_g_pct']:.2f}" if "bound_g_pct" in r else "—"
        cells = [f"{r[f'{k}_g_pct']:.2f} ({r[f'{k}_rms_A']:.2f})" for k in ("mf", "preview", "paper")]
        lines.append(f"| {r['c_em_N_s_m'] / 1000:g} | {b} | " + " | ".join(cells) + f" | {gap} |")
    return lines


def append_four_way(report_md, rows: list[dict]) -> None:
    """Append the four-way table to an optimise report (report.md), atomically."""
    from pathlib import Path

    from ..reports.output import write_text

    path = Path(report_md)
    write_text(path, path.read_text(encoding="utf-8").rstrip("\n") + "\n" + "\n".join(four_way_markdown(rows)) + "\n", force=True)
