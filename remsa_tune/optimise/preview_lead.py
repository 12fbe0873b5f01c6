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

LEADS_S = (0.0, 0.0005, 0.001, 0.0015, 0.002, 0.0025, 0.003)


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
