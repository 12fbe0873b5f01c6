"""The campaign's report: one self-contained HTML page (figures embedded, no network).

It opens with the summary box (deployable or not, why, and what changed against the paper's
tuning), then the verdict of the verification runs against the campaign's targets
(``remsa_tune.verdict``), the paper's tuning measured on the same bench beside the optimised one,
a plot of every run, the identification, the tuning and the provenance. Whether the runs were
made on the bench or on its digital twin is said as it was.
"""

from __future__ import annotations

import base64
import html
import math
import platform
from datetime import UTC, datetime
from pathlib import Path

from .margins import phase_margin_note
from .verdict import Targets, evaluate, failures, summary_line, table_rows

CSS = (
    "body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222;line-height:1.4}table{border-collapse:collapse;"
    "margin:1em 0}td,th{border:1px solid #bbb;padding:3px 8px;text-align:right}th{background:#eee}td:first-child{text-align:left}"
    "img{max-width:100%}code{background:#f4f4f4;padding:1px 4px}.box{border:3px solid;padding:0.6em 1.2em;margin:1em 0}"
    ".pass{border-color:#009e73;background:#eef8f3}.fail{border-color:#d55e00;background:#fcf0e8}"
    ".note{font-size:90%;color:#444}.bad{color:#b23c00;font-weight:bold}"
)


def img(path: str | Path) -> str:
    p = Path(path)
    if not p.exists():
        return "<p><em>(figure missing)</em></p>"
    data = base64.b64encode(p.read_bytes()).decode()
    return f'<img alt="{html.escape(p.name)}" src="data:image/png;base64,{data}">'


def table(head, rows, raw: bool = False) -> str:
    """An HTML table; ``raw``: the cells are already HTML."""
    esc = (lambda x: str(x)) if raw else (lambda x: html.escape(str(x)))
    h = "".join(f"<th>{html.escape(str(x))}</th>" for x in head)
    body = "".join("<tr>" + "".join(f"<td>{esc(x)}</td>" for x in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table>"


def f(v, spec=".2f") -> str:
    return "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def where_run(spec) -> str:
    """'the digital twin (truth_hot.toml, python-can virtual bus)' or 'the bench (socketcan can0)'."""
    b = spec.bench
    truth = spec.verify.truth or b.truth or "truth_hot.toml"  # the verification's twin (the sweeps' is b.truth)
    if b.interface == "offline":
        return f"the digital twin ({truth}), simulated without a bus"
    if b.interface == "virtual":
        return f"the digital twin ({truth}) on python-can's virtual bus"
    return f"the bench ({b.interface} {b.channel or ''})".replace(" )", ")")


def _table_csv(o: dict) -> Path | None:
    t = (o.get("files") or {}).get("table")
    return Path(t) if t and Path(t).exists() else None


def run_figures(o: dict) -> dict:
    """A run's figures for the verdict: the stage's record, with the commanded peak read from its
    recording (max |i_cmd_A|) where the run's summary does not carry it."""
    m = dict(o.get("measured") or {})
    if m.get("peak_command_A") is None and m.get("peak_current_demand_A") is None:
        csv = _table_csv(o)
        if csv is not None:
            import pandas as pd

            m["peak_command_A"] = float(pd.read_csv(csv, usecols=["i_cmd_A"])["i_cmd_A"].abs().max())
    return m


def _load(o: dict) -> str:
    """A run's c_em: its constant load [N·s/m], or its c_em profile."""
    return f"{o['c_em_N_s_m']:g}" if o.get("c_em_N_s_m") is not None else str(o.get("cem_profile") or "—")


def _where(o: dict) -> str:
    return f"c_em = {o['c_em_N_s_m']:g} N·s/m" if o.get("c_em_N_s_m") is not None else f"c_em {o.get('cem_profile')}"


def _runs(recs: dict, prefix: str) -> list[tuple[str, dict]]:
    return [(n, r["outputs"]) for n, r in recs.items() if n.startswith(prefix)]


def _margins_by_load(tune: dict) -> dict:
    # Margins.as_dict writes an infinite margin (no gain crossover) as None
    margins = tune["achieved"].get("margins", [])
    return {m["c_em_N_s_m"]: (math.inf if m["delay_margin_s"] is None else m["delay_margin_s"]) for m in margins}


def campaign_verdict(recs: dict, targets: Targets, prefix: str = "verify-") -> dict:
    """The verdict of the runs ``prefix`` (verify- or baseline-): each measured run one row."""
    if prefix == "verify-":
        dm = _margins_by_load(recs["tune"]["outputs"])
    else:  # the paper's tuning's own margins, on the identified model
        from .margins import margins_over_loads
        from .params import load_params
        from .tuning import Tuning

        ident = load_params(recs["identify"]["outputs"]["identified"])
        cems = sorted({o["c_em_N_s_m"] for _, o in _runs(recs, prefix) if o.get("c_em_N_s_m") is not None})
        dm = {m.c_em_N_s_m: m.delay_margin_s for m in margins_over_loads(ident, Tuning.from_params(ident, "mf", scheduled=False), cems)}
    loads = []
    for _, o in _runs(recs, prefix):
        if "measured" not in o:
            continue  # a baseline the gate refused: not run
        loads.append(
            {
                **run_figures(o),
                "c_em_N_s_m": o["c_em_N_s_m"],
                "label": f"{_where(o)}, seed {o['seed']}",
                "delay_margin_s": dm.get(o["c_em_N_s_m"]),
            }
        )
    return evaluate(loads, targets)


def _changes(ident, tuning) -> list[list[str]]:
    """What the optimised tuning changed against the paper's: each PID and G_d value, and G_p."""
    from .tuning import Tuning

    paper = Tuning.from_params(ident, "mf", scheduled=False)
    rows = []
    for group, a, b in (("PID", paper.pid, tuning.pid), ("G_d", paper.gd, tuning.gd)):
        for k in b:
            pa, pb = a.get(k), b[k]
            ratio = f"×{pb / pa:.3g}" if pa not in (None, 0) else "new"
            rows.append([f"{group} {k}", f(pa, ".4g"), f(pb, ".4g"), ratio])
    gp = lambda t: "scheduled on the commanded c_em" if t.scheduled else f"built at c_em = {t.gp_cem:g} N·s/m"  # noqa: E731
    rows.append(["G_p", gp(paper), gp(tuning), "" if gp(paper) == gp(tuning) else "changed"])
    return rows


def _verdict_html(v: dict, what: str) -> str:
    head, rows = table_rows(v)
    return f"<p><strong>{html.escape(summary_line(v, what))}</strong></p>" + table(head, rows)


def render(c, recs: dict) -> str:
    """The report of campaign ``c`` (remsa_tune.campaign.Campaign) from its stage records ``recs``."""
    import casadi
    import numpy

    from . import __version__
    from .identify.fit import residual_colour
    from .params import load_params, param_info
    from .reports import plots
    from .tuning import load_tuning

    spec = c.spec
    casadi_version = casadi.__version__  # type: ignore[attr-defined]  # the stubs casadi ships omit it
    ident_out = recs["identify"]["outputs"]
    ident = load_params(ident_out["identified"])
    i_sat = ident.bench.i_sat
    targets = spec.targets.resolved(i_sat)
    tune = recs["tune"]["outputs"]
    tuning = load_tuning(tune["tuning"])
    cg = recs["codegen"]["outputs"]
    where = where_run(spec)
    twin = spec.bench.interface in ("virtual", "offline")
    ver = campaign_verdict(recs, targets, "verify-")
    base = campaign_verdict(recs, targets, "baseline-")
    deployable = bool(cg["gate"]["ok"] and ver["pass"])
    now = datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")
    bench_id = spec.bench.id or "not given (set [bench] id in the campaign file)"

    # --- the summary box -------------------------------------------------------------------
    why = [f"the deployment gate {'passed' if cg['gate']['ok'] else 'FAILED'}"]
    why += [html.escape(m) for m in failures(ver)] or ["every verification run meets every measured target"]
    rob = tune["achieved"].get("robustness", {})
    rob_miss = [
        f"{name}: worst g {v['fit_ratio_pct_worst']:.1f} % (target ≥ {targets.fit_ratio_min_pct:g} %)"
        for name, v in rob.items()
        if v["fit_ratio_pct_worst"] < targets.fit_ratio_min_pct
    ]
    base_by = {(o["c_em_N_s_m"], o["seed"]): o for _, o in _runs(recs, "baseline-")}
    effect = []
    for _, o in _runs(recs, "verify-"):
        b = base_by.get((o["c_em_N_s_m"], o["seed"]), {})
        bm = b.get("measured") or {}
        effect.append(
            f"{_where(o)}: g {f(bm.get('fit_ratio_pct'), '.1f')} → {f(o['measured']['fit_ratio_pct'], '.1f')} %, "
            f"RMS current {f(bm.get('rms_current_A'))} → {f(o['measured']['rms_current_A'])} A"
        )
    box = [
        f"<div class='box {'pass' if deployable else 'fail'}'>",
        f"<h2>{'DEPLOYABLE' if deployable else 'NOT DEPLOYABLE'}</h2>",
        f"<p>Verification on {html.escape(where)}{' (a twin, not the bench)' if twin else ''}. Why:</p><ul>",
        *[f"<li>{w}</li>" for w in why],
        "</ul>",
    ]
    if rob_miss:
        box += [
            "<p>Flagged (plant variants identification cannot see; not part of the verdict):</p><ul>",
            *[f"<li class='bad'>{html.escape(m)}</li>" for m in rob_miss],
            "</ul>",
        ]
    box += [
        "<p>What changed against the paper's tuning (measured on the same "
        + ("twin" if twin else "bench")
        + ", paper → optimised):</p><ul>",
        *[f"<li>{html.escape(e)}</li>" for e in effect],
        "</ul>",
        table(["value", "paper", "optimised", "change"], _changes(ident, tuning)),
        "</div>",
    ]

    # --- the verification runs, with the paper baseline ------------------------------------
    ver_rows = []
    for _name, o in _runs(recs, "verify-"):
        b = base_by.get((o["c_em_N_s_m"], o["seed"]), {})
        bm, m = b.get("measured") or {}, run_figures(o)
        bfig = run_figures(b) if bm else {}
        pk = lambda d: d.get("peak_command_A", d.get("peak_current_demand_A"))  # noqa: E731
        ver_rows.append(
            [
                _load(o),
                o["seed"],
                f(bm.get("fit_ratio_pct"), ".1f"),
                f(m.get("fit_ratio_pct"), ".1f"),
                f(o["predicted"].get("fit_ratio_pct"), ".1f"),
                f(bm.get("rms_current_A")),
                f(m.get("rms_current_A")),
                f(o["predicted"].get("rms_current_A")),
                f(bfig.get("peak_current_A"), ".1f") + " / " + f(pk(bfig), ".1f"),
                f(m.get("peak_current_A"), ".1f") + " / " + f(pk(m), ".1f"),
                f(o["predicted"].get("peak_current_A"), ".1f") + " / " + f(pk(o["predicted"]), ".1f"),
                f(bm.get("saturated_pct"), ".3f"),
                f(m.get("saturated_pct"), ".3f"),
                o["reason"] + ("" if not b else f"; paper: {b.get('reason', '—')}"),
            ]
        )
    run_figs = []
    fig_dir = c.stage_dir(c.stage("report")) / "figures"
    for prefix, label in (("verify-", "optimised"), ("baseline-", "paper (baseline)")):
        for name, o in _runs(recs, prefix):
            csv = _table_csv(o)
            if csv is None:
                run_figs.append(f"<p><em>{html.escape(name)}: no recording to plot ({html.escape(o.get('reason', ''))})</em></p>")
                continue
            p = plots.run_record(
                csv,
                fig_dir / f"{name}.png",
                i_sat_A=i_sat,
                peak_target_A=targets.peak_command_max_A,
                title=f"{label} tuning on {'the twin' if twin else 'the bench'}: {_where(o)}, "
                f"seed {o['seed']}, ISO-{spec.verify.road_class} {spec.verify.speed_kmh:g} km/h ({spec.verify.road_convention} road)",
            )
            run_figs.append(img(p))

    # --- identification --------------------------------------------------------------------
    rep = ident_out["report"]
    info = param_info()
    par_rows = [
        [
            n,
            f"{v['value']:.6g}",
            info.get(n, {}).get("unit", ""),
            f"[{v['ci95'][0]:.6g}, {v['ci95'][1]:.6g}]",
            f((rep.get("error_pct") or {}).get(n), "+.2f"),
        ]
        for n, v in rep["parameters"].items()
    ]
    fit = rep["fit_pct"] if isinstance(rep["fit_pct"], float) else None
    val = rep.get("validation_fit_pct") if isinstance(rep.get("validation_fit_pct"), float) else None

    # --- tuning ----------------------------------------------------------------------------
    tabs = tune["tables"]
    t1 = []
    for cem, v in tabs["optimised"].items():
        p = tabs["paper"].get(cem, {})
        t1.append(
            [
                f"{float(cem) / 1000:g}",
                f(p.get("rms_current_A_mean")),
                f(p.get("fit_ratio_pct_mean"), ".1f"),
                f(v["rms_current_A_mean"]),
                f"{v['fit_ratio_pct_mean']:.1f} ({v['fit_ratio_pct_worst']:.1f})",
            ]
        )
    for cem, v in tabs.get("optimised held-out", {}).items():
        t1.append(
            [
                f"{float(cem) / 1000:g} (held out)",
                "—¹",
                "—¹",
                f(v["rms_current_A_mean"]),
                f"{v['fit_ratio_pct_mean']:.1f} ({v['fit_ratio_pct_worst']:.1f})",
            ]
        )
    rob_rows = [
        [
            k,
            ("<span class='bad'>" if v["fit_ratio_pct_worst"] < targets.fit_ratio_min_pct else "<span>")
            + f(v["fit_ratio_pct_worst"], ".1f")
            + "</span>",
            f(v["rms_current_A_max"]),
            f(v["saturated_pct_max"], ".3f"),
        ]
        for k, v in rob.items()
    ]
    margins = tune["achieved"].get("margins", [])
    mar = [
        [
            f"{m['c_em_N_s_m'] / 1000:g}",
            f(m["gain_margin_db"]),
            f(m["phase_margin_deg"]) + ("²" if m["phase_margin_deg"] is not None and m["phase_margin_deg"] < 0 else ""),
            f(None if m["delay_margin_s"] is None else m["delay_margin_s"] * 1e3),
            "yes" if m.get("closed_loop_stable") else "NO",
            f(m["noise_current_A_per_deg"], ".1f"),
        ]
        for m in margins
    ]
    pm_notes = [html.escape(n) for n in (phase_margin_note(m) for m in margins) if n]
    tuning_report = Path(tune["report_md"]).parent
    sweeps = [[n, r["outputs"]["sweep"], r["outputs"]["sha256"]] for n, r in recs.items() if n.startswith("sweep-")]

    parts = [
        f"<!doctype html><html><head><meta charset='utf-8'><title>remsa-tune campaign</title><style>{CSS}</style></head><body>",
        "<h1>remsa-tune campaign report</h1>",
        f"<p>{now}; bench ID <code>{html.escape(bench_id)}</code>; runs on {html.escape(where)}; campaign file "
        f"<code>{html.escape(spec.source)}</code>; folder <code>{html.escape(str(c.folder))}</code>.</p>",
        *box,
        "<h2>1. Verdict of the verification runs</h2>",
        f"<p>Measured on {html.escape(where)}, each run against the campaign's targets ([targets] in the campaign file; "
        "defaults: g ≥ 95 %, RMS ≤ 12 A, commanded peak ≤ 60 % of i_sat, time at the drive limit ≤ 0.01 %, delay margin "
        "≥ 1 ms). The delay margin is the tuning's, computed on the identified model at that load (optimised: at the tuned "
        "loads, —: not one).</p>",
        _verdict_html(ver, "run"),
        "<p>The paper's tuning on the same runs, against the same targets:</p>",
        _verdict_html(base, "run") if base["per_load"] else "<p><em>(no baseline run)</em></p>",
        f"<h2>2. Verification runs on {'the twin' if twin else 'the bench'}: paper tuning beside the optimised tuning</h2>",
        table(
            [
                "c_em [N·s/m] or profile",
                "seed",
                "paper g [%]",
                "optimised g [%]",
                "predicted g [%]",
                "paper RMS [A]",
                "optimised RMS [A]",
                "predicted RMS [A]",
                "paper peak applied / commanded [A]",
                "optimised peak applied / commanded [A]",
                "predicted peak applied / commanded [A]",
                "paper time at limit [%]",
                "optimised time at limit [%]",
                "end",
            ],
            ver_rows,
        ),
        f"<p class='note'>The drive limit i_sat is {i_sat:g} A; the applied current cannot exceed it, the commanded one "
        "can (the time at the limit is the share of samples where it does). The prediction is the identified model's "
        "simulation of the same road.</p>",
        *run_figs,
        "<h2>3. Identification</h2>",
        table(["parameter", "value", "unit", "95 % interval", "error vs truth [%]"], par_rows),
        f"<p>Fit (1 − NRMSE) of the lever angle {f(fit)} %, validation {f(val)} %; residual "
        f"{html.escape(residual_colour(rep['whiteness']))} (the same test as <code>remsa-tune identify</code>).</p>",
        img(ident_out["frf_png"]),
        "<h2>4. Tuning (simulated on the identified model)</h2>",
        table(["c_em [kN·s/m]", "paper RMS [A]", "paper g [%]", "optimised RMS [A]", "optimised g mean (worst) [%]"], t1),
        "<p class='note'>¹ The paper's tuning is simulated on the tuned loads only; held-out loads test the optimised "
        "tuning between them.</p>",
        "<p>Plant variants identification cannot see (the optimised tuning; below the g target in bold):</p>",
        table(["plant variant", "worst g [%]", "max RMS [A]", "max time at limit [%]"], rob_rows, raw=True),
        table(["c_em [kN·s/m]", "gain margin [dB]", "phase margin [deg]", "delay margin [ms]", "closed loop stable", "noise [A/deg]"], mar),
        *[f"<p class='note'>² {n}</p>" for n in pm_notes],
        *[img(p) for p in sorted(tuning_report.glob("tracking_*.png"))],
        "<h2>5. Provenance</h2>",
        table(["sweep", "file", "sha256"], sweeps),
        f"<p>Tuning digest <code>{html.escape(str(cg.get('tuning_digest')))}</code>; build "
        f"<code>{html.escape(cg['build'])}</code>; deployment gate {'passed' if cg['gate']['ok'] else 'FAILED'}.</p>",
        f"<p>remsa-tune {__version__}, CasADi {casadi_version}, numpy {numpy.__version__}, Python "
        f"{platform.python_version()} on {html.escape(platform.platform())}.</p>",
        "<p>Reproduce: <code>remsa-tune campaign "
        + html.escape(spec.source)
        + " --out "
        + html.escape(str(c.folder))
        + "</code> (finished stages are reused; delete a stage's folder to redo it).</p>",
        "</body></html>",
    ]
    return "\n".join(parts)
