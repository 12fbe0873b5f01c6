"""``remsa-tune demo``: the main job end to end on built-in defaults.

Linear analysis (Fig 5, Fig 6) and HiL simulations (Fig 8) of the nominal model; then the
default campaign (``data/campaign_twin.toml``, ``remsa_tune.campaign``) on the digital twin
(hot oil, seal friction, sensor noise) over the virtual CAN bus: closed-loop sweeps through the
rig loop, identification against the twin's truth (Fig 9), robust tuning on the identified model
with its identified sensor noise and friction (Table 1 style, checked on the twin's true plant),
code generation through the deployment gate, verification runs of the generated code on the
twin, and the campaign's HTML report. Every figure goes to one folder, and every table the
console shows goes to ``summary.md`` there.
"""

from __future__ import annotations

import dataclasses
import re
import time
from datetime import datetime
from pathlib import Path
from typing import Any

from tabulate import tabulate

from . import analysis
from .params import PAPER_LOADS_N_S_M, Params, load_params
from .reports import plots
from .reports.output import run_dir, write_table, write_text
from .sim.simulate import Scenario, simulate


class _Console:
    """The demo's console: steps, lines and tables printed, and kept for ``summary.md``.

    The console shows tables as aligned text; the summary has the same tables in Markdown
    (``tabulate``'s ``simple`` and ``pipe`` formats of the same rows).
    """

    INDENT = "      "

    def __init__(self) -> None:
        self.blocks: list[tuple[str, Any]] = []

    def __call__(self, text: str = "") -> None:
        """One line of text (a paragraph in the summary)."""
        print(self.INDENT + text, flush=True)
        self.blocks.append(("text", text.strip()))

    def step(self, k: int, n: int, text: str) -> float:
        """A stage heading; returns the stage's start time."""
        print(f"[{k}/{n}] {text}", flush=True)
        self.blocks.append(("step", f"{k}/{n}. {text}"))
        return time.perf_counter()

    def log(self, text: str) -> None:
        """A progress line of a long stage (a list item in the summary, once the item is done)."""
        print("    " + text, flush=True)
        if not text.rstrip().endswith("..."):
            self.blocks.append(("log", " ".join(text.split())))

    def table(self, head: list[str], rows: list[list[str]], align: str = "") -> None:
        """A table of formatted cells: aligned text on the console, a Markdown table in the summary.

        ``align`` has one letter per column, ``l`` or ``r``; by default every column is
        right-aligned (numbers).
        """
        align = align or "r" * len(head)
        colalign = tuple({"l": "left", "r": "right"}[a] for a in align)
        kw = dict(headers=head, colalign=colalign, disable_numparse=True)
        text = tabulate(rows, tablefmt="simple", **kw)
        print("\n".join(self.INDENT + line for line in text.splitlines()), flush=True)
        self.blocks.append(("table", tabulate(rows, tablefmt="pipe", **kw)))

    def markdown(self, title: str = "remsa-tune demo") -> str:
        """The summary: a heading per step, its lines as paragraphs, its tables as Markdown tables."""
        out = [f"# {title}", ""]
        prev = ""
        for kind, body in self.blocks:
            if kind == "step":
                out += ["", f"## {body}", ""]
            elif kind == "log":
                out.append(f"- {body}")
            else:
                if prev == "log":
                    out.append("")
                out += [body, ""]
            prev = kind
        return re.sub(r"\n{3,}", "\n\n", "\n".join(out)).strip() + "\n"


say = _Console()


def run_demo(params: Params, out: str | Path | None = None, bench_interface: str = "virtual") -> dict:
    """Run the demo; returns a dict of its figures and file paths."""
    out = run_dir(out or Path("remsa-demo") / datetime.now().strftime("%Y%m%d-%H%M%S"), "demo")
    say.blocks.clear()
    n = 4
    result: dict = {"folder": out}
    t0 = say.step(1, n, "linear analysis: closed-loop bench FRF (Fig 5) and HiL poles (Fig 6)")
    cems = PAPER_LOADS_N_S_M
    freqs = analysis.default_freqs(params)
    frfs = {m: (freqs, analysis.bench_frf(params, m, 0.0, freqs)) for m in ("none", "inverse", "mf")}
    plots.bode(frfs, out / "bode_fig5.png")
    poles = {m: {c: analysis.hil_poles(params, m, c) for c in cems} for m in ("none", "mf")}
    plots.poles(poles, out / "poles_fig6.png")
    pole_rows = []
    for mode in ("none", "mf"):
        for c in cems:
            up = analysis.unstable_poles(poles[mode][c])
            txt = ", ".join(f"{p.freq_hz:.2f} Hz (Re {p.real_per_s:+.2f}/s)" for p in up) or "stable"
            pole_rows.append([plots.LABELS[mode], f"{c:g}", txt])
    say.table(["compensation", "c_em [N·s/m]", "unstable HiL poles (Fig 6)"], pole_rows, align="lrl")
    pk = analysis.frf_peak(freqs, frfs["none"][1])
    say(
        f"uncompensated bench FRF peak: {pk['db']:+.1f} dB at {pk['freq_hz']:.2f} Hz "
        f"(paper Fig 5: 15 Hz; see the README on this discrepancy)  [{time.perf_counter() - t0:.1f} s]"
    )

    t0 = say.step(2, n, "HiL simulation, model following, ISO-B 70 km/h, paper road convention, 20 s (Fig 8)")
    rows = []
    for c in cems:
        r = simulate(params, Scenario(c_em_N_s_m=c, road_convention="paper"))
        rows.append((c, r.metrics))
        if c in (0.0, 1500.0):
            plots.tracking(r, out / f"tracking_fig8_cem{c:g}.png")
            write_table(r.frame(), out / f"history_cem{c:g}.csv", force=False)
    say.table(
        ["c_em [N·s/m]", "g [%]", "g vs G_d ref [%]", "RMS current [A]", "peak current [A]"],
        [
            [
                f"{c:g}",
                f"{m['fit_ratio_pct']:.1f}",
                f"{m['fit_ratio_gd_pct']:.1f}",
                f"{m['rms_current_A']:.2f}",
                f"{m['peak_current_A']:.1f}",
            ]
            for c, m in rows
        ],
    )
    say(f"paper Fig 8: g = 95.5 % at 0 and 75.2 % at 1500 N·s/m  [{time.perf_counter() - t0:.1f} s]")
    result["paper_road"] = rows

    t0 = say.step(3, n, "the same scenario on a correctly scaled ISO 8608 class B road")
    r = simulate(params, Scenario(road_convention="iso8608"))
    m = r.metrics
    plots.tracking(r, out / "tracking_iso8608_cem0.png")
    say(
        f"RMS road {m['rms_road_mm']:.1f} mm: needs a current peak of {m['peak_command_A']:.0f} A, "
        f"saturated {m['saturated_pct']:.0f} % of the time at ±{params.bench.i_sat:g} A -> g = "
        f"{m['fit_ratio_pct']:.1f} % is not meaningful: this bench cannot run this scenario  "
        f"[{time.perf_counter() - t0:.1f} s]"
    )
    result["iso8608"] = m

    t0 = say.step(
        4,
        n,
        "the default campaign on the digital twin over the virtual CAN bus (data/campaign_twin.toml): "
        "sweeps, identify, tune, codegen, verification runs, report",
    )
    from .campaign import Campaign, load_campaign
    from .resources import data_path

    spec = load_campaign(data_path("campaign_twin.toml"))
    if bench_interface != spec.bench.interface:
        spec = dataclasses.replace(spec, bench=dataclasses.replace(spec.bench, interface=bench_interface))
    camp = Campaign(spec, out / "campaign")
    recs = camp.run(progress=say.log)
    result["campaign"] = recs
    _campaign_tables(recs)
    say(f"campaign report: {recs['report']['outputs']['report']}  [{time.perf_counter() - t0:.1f} s]")
    say(f"figures and time histories in {out}/")
    result["summary"] = write_text(out / "summary.md", say.markdown(), force=False)
    return result


def _campaign_tables(recs: dict) -> None:
    """The campaign's identification, tuning and verification tables, from its stage records."""
    rep = recs["identify"]["outputs"]["report"]
    say.table(
        ["parameter", "identified", "truth", "error [%]", "95 % interval"],
        [
            [k, f"{v['value']:.4g}", f"{rep['truth'][k]:.4g}", f"{rep['error_pct'][k]:+.2f}", f"[{v['ci95'][0]:.5g}, {v['ci95'][1]:.5g}]"]
            for k, v in rep["parameters"].items()
        ],
        align="lrrrr",
    )
    val = rep.get("validation_fit_pct")
    say(f"fit {rep['fit_pct']:.2f} %" + (f", held-out validation fit {val:.2f} %" if isinstance(val, float) else ""))
    ident = load_params(recs["identify"]["outputs"]["identified"])
    say(
        f"tuned with the identified sensor noise: angle {ident.sensors.angle_std_deg:.4g} deg, force "
        f"{ident.sensors.force_std_N:.3g} N (std, quantisation included), and the identified seal friction "
        f"F_c = {ident.bench.F_c:.3g} N (friction feed-forward)"
    )
    tabs = recs["tune"]["outputs"]["tables"]
    nan = {"fit_ratio_pct_mean": float("nan"), "rms_current_A_mean": float("nan")}
    tune_rows = []
    for c, v in tabs["optimised"].items():
        row = [f"{float(c) / 1000:g}"]
        for t in (tabs["paper"][c], v, tabs.get("optimised on truth", {}).get(c, nan)):
            row += [f"{t['fit_ratio_pct_mean']:.1f}", f"{t['rms_current_A_mean']:.2f}"]
        tune_rows.append(row)
    say.table(
        ["c_em [kN·s/m]", "paper: g [%]", "RMS [A]", "optimised: g [%]", "RMS [A]", "optimised, true plant: g [%]", "RMS [A]"],
        tune_rows,
    )
    margins = recs["tune"]["outputs"]["achieved"].get("margins", [])
    if margins:
        say(
            f"delay margin at the drive input: {min(m['delay_margin_s'] for m in margins) * 1e3:.1f} ms or more "
            "at every load (python-control)"
        )
    gate_ok = recs["codegen"]["outputs"]["gate"]["ok"]
    say(f"deployment gate {'passed' if gate_ok else 'FAILED'}; generated code in {recs['codegen']['outputs']['build']}")
    verify_rows = []
    for name, r in recs.items():
        if name.startswith("verify-"):
            o = r["outputs"]
            pr, me = o["predicted"], o["measured"]
            verify_rows.append(
                [
                    f"{o['c_em_N_s_m'] / 1000:g}" if o.get("c_em_N_s_m") is not None else str(o.get("cem_profile")),
                    f"{pr['fit_ratio_pct']:.1f}",
                    f"{pr['rms_current_A']:.2f}",
                    f"{me['fit_ratio_pct']:.1f}",
                    f"{me['rms_current_A']:.2f}",
                    o["reason"],
                ]
            )
    say.table(
        ["c_em [kN·s/m] or profile", "predicted: g [%]", "RMS [A]", "measured on the twin: g [%]", "RMS [A]", "verdict"],
        verify_rows,
        align="rrrrrl",
    )
