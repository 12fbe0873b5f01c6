"""What a scenario will need and whether the bench can do it: road class x speed maps.

For each ISO 8608 class and speed (and REmSA load), two views of the same loop:

* the linear covariance (``covariance``): the expected g and RMS current if the
  drive had no limit, and the peak that implies (4.3 sigma: the largest of ~80,000 samples);
* a time-domain run with the +-i_sat limit (a Dask map over the grid): g, RMS and peak current,
  and the share of time saturated.

A scenario is infeasible when the drive would saturate for more than ``max_saturated_pct`` of
the time: its g then describes the saturation, not the bench, and is not reported as a result.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .covariance import expected_performance
from .metrics import PEAK_SIGMA
from .models import road
from .optimise.scenarios import Case, run_cases
from .params import Params
from .scenario import DEFAULT_ROAD, MAP_CLASSES, MAP_SPEEDS_KMH, Scenario
from .tuning import Tuning, controller_setup


def capability_map(
    params: Params,
    tuning: Tuning | None = None,
    classes=MAP_CLASSES,
    speeds_kmh=MAP_SPEEDS_KMH,
    cems=(0.0,),
    convention: str = DEFAULT_ROAD.road_convention,
    duration_s: float = 20.0,
    seed: int = 0,
    max_saturated_pct: float = 0.1,
    scheduler: str | None = None,
    progress: bool = True,
) -> list[dict]:
    mode = tuning.compensation if tuning else "mf"
    rows, cases = [], []
    for c_em in cems:
        plant, model = controller_setup(params, mode, c_em, tuning)
        for cls in classes:
            for v in speeds_kmh:
                b, om, scale = road.coefficients(params, cls, v, convention)
                lin = expected_performance(
                    plant, model, mode, c_em, b, om, scale, (math.radians(plant.sensors.angle_std_deg), plant.sensors.force_std_N)
                )
                rows.append(
                    {
                        "road_class": cls,
                        "speed_kmh": float(v),
                        "c_em_N_s_m": float(c_em),
                        "expected_fit_ratio_pct": lin["fit_ratio_pct"],
                        "expected_rms_current_A": lin["rms_current_A"],
                        "expected_peak_current_A": PEAK_SIGMA * lin["rms_current_A"],
                        "linear_stable": lin["stable"],
                    }
                )
                cases.append(
                    Case(
                        params,
                        tuning,
                        Scenario(
                            c_em_N_s_m=c_em,
                            compensation=mode,
                            road_class=cls,
                            speed_kmh=v,
                            road_convention=convention,
                            duration_s=duration_s,
                            seed=seed,
                        ),
                    )
                )
    results = run_cases(cases, scheduler=scheduler, progress=progress)
    i_sat = params.bench.i_sat
    for row, r in zip(rows, results):
        r = {"peak_command_A": r.get("peak_current_demand_A"), **r}  # the commanded peak (optimise.scenarios.KEEP: its old name)
        feasible = bool(r["stable"] and r["saturated_pct"] <= max_saturated_pct)
        row.update(
            fit_ratio_pct=r["fit_ratio_pct"] if feasible else None,
            rms_current_A=r["rms_current_A"],
            peak_current_A=r["peak_current_A"],
            peak_command_A=r["peak_command_A"],
            saturated_pct=r["saturated_pct"],
            peak_lever_angle_deg=r["peak_lever_angle_deg"],
            feasible=feasible,
            stable=r["stable"],
            warnings=r["warnings"],
        )
        if not feasible:
            why = (
                (f"needs {r['peak_command_A']:.0f} A peaks (limit {i_sat:g} A), saturated {r['saturated_pct']:.1f} % of the time")
                if r["stable"]
                else "the HiL loop is unstable"
            )
            row["reason"] = why
    return rows


def scenario_label(r: dict) -> str:
    """'ISO-B 70 km/h, c_em = 0 N·s/m': one capability row."""
    return f"ISO-{r['road_class']} {r['speed_kmh']:g} km/h, c_em = {r['c_em_N_s_m']:g} N·s/m"


def map_verdict(rows: list[dict], targets, margins: dict | None = None) -> dict:
    """The verdict (``verdict.evaluate``) of every scenario of the map: its time-domain g (None when
    infeasible), RMS current, commanded peak and time at the limit, and the delay margin of the
    tuning at its load (``margins``: c_em -> delay margin [s], from ``margins.margins_over_loads``)."""
    from .verdict import evaluate

    loads = [
        {
            **{k: r.get(k) for k in ("fit_ratio_pct", "rms_current_A", "peak_command_A", "peak_current_demand_A", "saturated_pct")},
            "delay_margin_s": (margins or {}).get(r["c_em_N_s_m"]),
            "c_em_N_s_m": r["c_em_N_s_m"],
            "label": scenario_label(r),
        }
        for r in rows
    ]
    return evaluate(loads, targets)


def plot_map(rows: list[dict], path: Path, c_em: float, title: str, verdict: dict | None = None) -> Path:
    """The map at one load: each feasible cell coloured by its time-domain g on viridis (perceptually
    uniform, colour-blind safe), over the range the cells span, and labelled with g and the RMS
    current; infeasible cells hatched grey with their commanded peak. With ``verdict`` (``map_verdict``),
    a cell that misses a target has a heavy orange frame."""
    import textwrap

    from matplotlib.patches import Rectangle

    from .reports.plots import LEGEND, OKABE_ITO, TITLE, _figure, _save

    sel = [r for r in rows if r["c_em_N_s_m"] == c_em]
    classes = list(dict.fromkeys(r["road_class"] for r in sel))
    speeds = list(dict.fromkeys(r["speed_kmh"] for r in sel))
    G = np.full((len(classes), len(speeds)), np.nan)
    fig = _figure(figsize=(1.35 * len(speeds) + 2.6, 0.85 * len(classes) + 2.2))
    ax = fig.subplots()
    for r in sel:
        i, j = classes.index(r["road_class"]), speeds.index(r["speed_kmh"])
        if r["feasible"]:
            G[i, j] = r["fit_ratio_pct"]
    vals = G[np.isfinite(G)]
    # the scale spans the cells' own range (at least 0.1 point of g): the colour shows their differences
    lo, hi = (float(vals.min()), float(vals.max())) if vals.size else (0.0, 100.0)
    if hi - lo < 0.1:
        mid = 0.5 * (lo + hi)
        lo, hi = mid - 0.05, mid + 0.05
    import matplotlib

    cmap = matplotlib.colormaps["viridis"].with_extremes(bad="#d9d9d9")  # infeasible: grey, hatched below
    im = ax.imshow(np.ma.masked_invalid(G), cmap=cmap, vmin=lo, vmax=hi, aspect="auto")
    fails = {}
    if verdict is not None:
        fails = {r["label"]: not r["pass"] for r in verdict["per_load"]}
    for r in sel:
        i, j = classes.index(r["road_class"]), speeds.index(r["speed_kmh"])
        if r["feasible"]:
            g = r["fit_ratio_pct"]
            txt = f"g {g:.1f} %\n{r['rms_current_A']:.1f} A RMS"
            colour = "k" if (g - lo) / (hi - lo) > 0.55 else "w"
        else:
            ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, hatch="///", edgecolor="#7f7f7f", lw=0))
            txt = f"SATURATES\n{r['peak_command_A']:.0f} A peak"
            colour = "#7a2800"
        ax.text(j, i, txt, ha="center", va="center", fontsize=LEGEND - 1, color=colour, fontweight="bold" if not r["feasible"] else None)
        if fails.get(scenario_label(r)):
            ax.add_patch(Rectangle((j - 0.46, i - 0.46), 0.92, 0.92, fill=False, edgecolor=OKABE_ITO["orange"], lw=2.5))
    ax.set_xticks(range(len(speeds)), [f"{s:g}" for s in speeds])
    ax.set_yticks(range(len(classes)), [f"ISO-{c}" for c in classes])
    ax.set_xlabel("vehicle speed [km/h]", fontsize=LEGEND)
    ax.set_ylabel("road class (ISO 8608)", fontsize=LEGEND)
    note = "grey hatched: infeasible (the drive saturates); A RMS: RMS of the applied current"
    if verdict is not None:
        note += "; orange frame: misses a verdict target"
    head = "Capability: time-domain fit ratio g and RMS current per road and speed"
    ax.set_title(head + "\n" + textwrap.fill(title + "; " + note, width=max(40, int(fig.get_figwidth() * 12))), fontsize=TITLE - 1)
    fig.colorbar(im, ax=ax, label="fit ratio g [%] (time domain, feasible cells)")
    return _save(fig, path)
