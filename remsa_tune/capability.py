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
from .scenario import DEFAULT_ROAD, Scenario
from .tuning import Tuning, controller_setup


def capability_map(
    params: Params,
    tuning: Tuning | None = None,
    classes=("A", "B", "C", "D"),
    speeds_kmh=(30.0, 50.0, 70.0, 90.0, 110.0, 130.0),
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
        feasible = bool(r["stable"] and r["saturated_pct"] <= max_saturated_pct)
        row.update(
            fit_ratio_pct=r["fit_ratio_pct"] if feasible else None,
            rms_current_A=r["rms_current_A"],
            peak_current_demand_A=r["peak_current_demand_A"],
            saturated_pct=r["saturated_pct"],
            peak_lever_angle_deg=r["peak_lever_angle_deg"],
            feasible=feasible,
            stable=r["stable"],
            warnings=r["warnings"],
        )
        if not feasible:
            why = (
                (f"needs {r['peak_current_demand_A']:.0f} A peaks (limit {i_sat:g} A), saturated {r['saturated_pct']:.1f} % of the time")
                if r["stable"]
                else "the HiL loop is unstable"
            )
            row["reason"] = why
    return rows


def plot_map(rows: list[dict], path: Path, c_em: float, title: str) -> Path:
    from .reports.plots import _figure, _save

    sel = [r for r in rows if r["c_em_N_s_m"] == c_em]
    classes = list(dict.fromkeys(r["road_class"] for r in sel))
    speeds = list(dict.fromkeys(r["speed_kmh"] for r in sel))
    G = np.full((len(classes), len(speeds)), np.nan)
    fig = _figure(figsize=(1.3 * len(speeds) + 2, 0.8 * len(classes) + 1.8))
    ax = fig.subplots()
    for r in sel:
        i, j = classes.index(r["road_class"]), speeds.index(r["speed_kmh"])
        if r["feasible"]:
            G[i, j] = r["fit_ratio_pct"]
    im = ax.imshow(G, cmap="RdYlGn", vmin=80, vmax=100, aspect="auto")
    for r in sel:
        i, j = classes.index(r["road_class"]), speeds.index(r["speed_kmh"])
        txt = (
            f"{r['fit_ratio_pct']:.1f} %\n{r['rms_current_A']:.1f} A"
            if r["feasible"]
            else f"SATURATES\n{r['peak_current_demand_A']:.0f} A pk"
        )
        ax.text(j, i, txt, ha="center", va="center", fontsize=7, color="k" if r["feasible"] else "#b00000")
    ax.set_xticks(range(len(speeds)), [f"{s:g}" for s in speeds])
    ax.set_yticks(range(len(classes)), [f"ISO-{c}" for c in classes])
    ax.set_xlabel("speed [km/h]")
    import textwrap

    ax.set_title(textwrap.fill(title, width=max(30, int(fig.get_figwidth() * 10))), fontsize=9)
    fig.colorbar(im, ax=ax, label="fit ratio g [%] (feasible only)")
    return _save(fig, path)
