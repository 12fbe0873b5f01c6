"""Regenerate the paper's figures and put the project's numbers beside the paper's.

Paper: Tornabene et al., IEEE Access 12 (2024), hardware-in-the-loop testing of a rotary
electromagnetic shock absorber (REmSA). Writes into one folder:

* ``fig5_bench_frf.png``: closed-loop bench theta_l/theta_l,ref, no / inverse / MF compensation;
* ``fig6_hil_poles.png``: poles of the linearised HiL loop, none and MF, c_em = 0..1.5 kNs/m;
* ``fig8a_tracking_mf_cem0.png``, ``fig8b_tracking_mf_cem1500.png``: MF tracking, ISO-B 70 km/h
  (paper road convention), seed 0;
* ``tracking_mf_cem0_iso8608.png``: the same with the correctly scaled ISO 8608 road;
* ``summary.md``: every anchor number of the paper beside ours, each discrepancy named with
  its cause (the causes are explained in docs/model.md).

    python3 experiments/reproduce_paper.py [--out DIR] [--force] [--seeds N]

(with the environment remsa-tune is installed in, e.g. after ``python3 -m pip install .``).

The folder defaults to ``remsa-out/reproduce-<timestamp>``. An existing non-empty folder is
refused (exit 2) unless ``--force``.
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

import numpy as np

import remsa_tune
from remsa_tune import analysis
from remsa_tune.errors import UserError
from remsa_tune.models import control, modes, quarter_car, road
from remsa_tune.params import Params, nominal
from remsa_tune.reports import output, plots
from remsa_tune.sim.simulate import Scenario, simulate

CEMS = (0.0, 500.0, 1000.0, 1500.0)  # N*s/m: Fig 6 and Table 1 loads
FIG8_LETTER = {0.0: "a", 1500.0: "b"}  # c_em [N*s/m] -> Fig 8 panel
FIG8_CEMS = tuple(FIG8_LETTER)
NOTES = "docs/model.md"

# The paper's anchor numbers (docs/model.md, § Anchors) and Appendix D's G_p.
PAPER_FIG5_PEAK_HZ = 15.0  # uncompensated model; 17 Hz measured (Fig 9)
PAPER_FIG5_MEASURED_PEAK_HZ = 17.0
PAPER_MF_BANDWIDTH_HZ = 100.0  # "heavy attenuation ... above 100 Hz"
PAPER_UNSTABLE_HZ = 12.6
PAPER_FIG8_G = {0.0: 95.5, 1500.0: 75.2}
PAPER_TABLE1 = {0.0: (84.7, 11.12), 500.0: (83.1, 19.07), 1000.0: (87.6, 21.07), 1500.0: (82.4, 21.66)}  # g %, RMS A
PAPER_GP = {"k1": 2.145e9, "z1_rad_s": 211.9, "p1_rad_s": 11.3, "a1_rad_s": 114.9, "a2_rad2_s2": 1.082e4}
PAPER_GP_P2 = 6.283e4
NOTES_FIG5 = (4.5, 10.0, 18.0)  # docs/model.md: peak Hz, peak dB, phase margin deg
NOTES_ISO_RMS_A = 50.0


def prepare_out(out: Path | None, force: bool) -> Path:
    """The output folder (default a fresh remsa-out/reproduce-<timestamp>), created if needed.

    Raises UserError if ``out`` is a folder that already holds files and ``force`` is not set.
    """
    if out is not None and out.is_dir() and any(out.iterdir()) and not force:
        raise UserError(f"--out {out}: folder exists and is not empty; pass --force to write into it")
    return output.run_dir(out, "reproduce")


def git_revision() -> str:
    """Short commit of the checkout this script runs from, marked if the tree has changes."""
    repo = Path(__file__).resolve().parent.parent
    try:
        rev = subprocess.run(
            ["git", "-C", str(repo), "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(repo), "status", "--porcelain"], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return rev + (" (with uncommitted changes)" if dirty else "")


def bandwidth_hz(freqs, H) -> float:
    """Lowest frequency where |H| falls below -3 dB (after any resonance), nan if never."""
    below = np.flatnonzero(20 * np.log10(np.abs(H)) < -3.0)
    return float(freqs[below[0]]) if below.size else float("nan")


def campaign(params: Params, seeds, plot_path: Path | None = None, **scenario) -> list[dict]:
    """Metrics of one scenario over several road seeds; the first seed's tracking is plotted."""
    out = []
    for k, seed in enumerate(seeds):
        # the paper's simulations have ideal sensors: no [sensors] noise in the reproduction
        res = simulate(params, Scenario(seed=seed, **{"sensor_noise_deg": 0.0, "sensor_noise_N": 0.0, **scenario}))
        if k == 0 and plot_path is not None:
            plots.tracking(res, plot_path)
        out.append(res.metrics)
    return out


def stats(runs: list[dict], key: str) -> dict:
    """Mean, sample standard deviation, min and max of one metric over runs."""
    v = np.array([r[key] for r in runs], dtype=float)
    return {"mean": float(v.mean()), "sd": float(v.std(ddof=1)), "min": float(v.min()), "max": float(v.max())}


def fmt_stats(s: dict, digits: int = 1) -> str:
    """'mean ± sd (min to max)'."""
    return f"{s['mean']:.{digits}f} ± {s['sd']:.{digits}f} ({s['min']:.{digits}f} to {s['max']:.{digits}f})"


def spread_verdict(paper: float, s: dict) -> str:
    """Whether a paper value lies within the min-max of our seeds."""
    if s["min"] <= paper <= s["max"]:
        return "agrees: within the seed spread"
    side = "below" if paper < s["mean"] else "above"
    return f"differs: the paper's value is {abs(paper - s['mean']):.1f} points {side} our mean, outside the seed spread"


def md_table(headers, rows) -> str:
    """A Markdown table."""
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def reproduce_fig5(params: Params, out: Path) -> dict:
    """Bench FRF for every compensation mode at c_em = 0: plot, and peak and bandwidth per mode."""
    freqs = np.logspace(-1, np.log10(0.45 / params.controller.Ts), 3000)
    frfs = {mode: (freqs, analysis.bench_frf(params, mode, 0.0, freqs)) for mode in modes.modes()}
    plots.bode(frfs, out / "fig5_bench_frf.png")
    return {mode: {**analysis.frf_peak(f, H), "bandwidth_hz": bandwidth_hz(f, H)} for mode, (f, H) in frfs.items()}


def reproduce_fig6(params: Params, out: Path) -> dict:
    """HiL poles for none/MF at each c_em (mode -> c_em -> [Pole]), plotted."""
    poles = {mode: {cem: analysis.hil_poles(params, mode, cem) for cem in CEMS} for mode in ("none", "mf")}
    plots.poles(poles, out / "fig6_hil_poles.png")
    return poles


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, help="output folder (default remsa-out/reproduce-<timestamp>)")
    ap.add_argument("--force", action="store_true", help="write into an existing non-empty folder")
    ap.add_argument("--seeds", type=int, default=5, help="road seeds 0..N-1 per scenario, N >= 2 (default 5)")
    args = ap.parse_args(argv)
    if args.seeds < 2:
        ap.error("--seeds must be >= 2: the spread across seeds is part of the comparison")
    try:
        out = prepare_out(args.out, args.force)
    except UserError as exc:
        print(f"reproduce_paper: {exc}", file=sys.stderr)
        return exc.exit_code
    t0 = time.perf_counter()
    params = nominal()
    seeds = range(args.seeds)
    base = dict(road_class="B", speed_kmh=70.0, duration_s=20.0)
    paper_road = dict(base, road_convention="paper")

    fig5 = reproduce_fig5(params, out)
    fig6 = reproduce_fig6(params, out)
    mf = {
        cem: campaign(
            params,
            seeds,
            out / f"fig8{FIG8_LETTER[cem]}_tracking_mf_cem{cem:g}.png" if cem in FIG8_LETTER else None,
            c_em_N_s_m=cem,
            compensation="mf",
            **paper_road,
        )
        for cem in CEMS
    }
    inverse = {cem: campaign(params, seeds, c_em_N_s_m=cem, compensation="inverse", **paper_road) for cem in FIG8_CEMS}
    uncompensated = campaign(params, seeds[:1], c_em_N_s_m=0.0, compensation="none", **paper_road)[0]
    iso = campaign(
        params, seeds, out / "tracking_mf_cem0_iso8608.png", c_em_N_s_m=0.0, compensation="mf", road_convention="iso8608", **base
    )
    unlimited = params.replace(i_sat=1e6)
    iso_linear = campaign(unlimited, seeds, c_em_N_s_m=0.0, compensation="mf", road_convention="iso8608", **base)
    gp = analysis.gp_report(params)
    elapsed = time.perf_counter() - t0

    text = summary(params, args.seeds, fig5, fig6, mf, inverse, uncompensated, iso, iso_linear, gp, elapsed)
    path = out / "summary.md"
    path.write_text(text, encoding="utf-8")
    print(path)
    return 0


def summary(params, n_seeds, fig5, fig6, mf, inverse, uncompensated, iso, iso_linear, gp, elapsed) -> str:
    """The summary.md text: the paper's numbers beside ours, each discrepancy with its cause."""
    g = {cem: stats(runs, "fit_ratio_pct") for cem, runs in mf.items()}
    g_gd = {cem: stats(runs, "fit_ratio_gd_pct") for cem, runs in mf.items()}
    rms = {cem: stats(runs, "rms_current_A") for cem, runs in mf.items()}
    peak = {cem: stats(runs, "peak_current_demand_A") for cem, runs in mf.items()}
    sat = {cem: stats(runs, "saturated_pct") for cem, runs in mf.items()}
    g_inv = {cem: stats(runs, "fit_ratio_pct") for cem, runs in inverse.items()}
    iso_g, iso_rms = stats(iso, "fit_ratio_pct"), stats(iso, "rms_current_A")
    iso_dem, iso_sat = stats(iso, "peak_current_demand_A"), stats(iso, "saturated_pct")
    lin_g, lin_rms, lin_peak = (stats(iso_linear, k) for k in ("fit_ratio_pct", "rms_current_A", "peak_current_A"))
    none5, mf5, inv5 = fig5["none"], fig5["mf"], fig5["inverse"]
    unstable = {mode: {cem: analysis.unstable_poles(ps) for cem, ps in by_cem.items()} for mode, by_cem in fig6.items()}
    unstable0 = unstable["none"][0.0]
    mf_stable = not any(unstable["mf"].values())
    mf_slowest = analysis.stability_margin_per_s(fig6["mf"][0.0])
    pi_zero = -params.controller.I / params.controller.P
    paper_road_saturates = any(sat[cem]["max"] > 0 for cem in CEMS)
    notes_peak_hz, notes_peak_db, notes_pm = NOTES_FIG5
    pm_peak_db = 20 * math.log10(1 / (2 * math.sin(math.radians(notes_pm / 2))))
    amplitude_ratio = road.amplitude_ratio_paper_to_iso(70.0, params.controller.Ts)
    gd_poles = sorted(np.roots(control.gd_tf(params.compensation)[1]), key=abs)
    L: list[str] = []
    add = L.append

    add("# Reproduction of Tornabene et al., IEEE Access 12 (2024) with remsa-tune")
    add("")
    add(
        f"Generated {datetime.now():%Y-%m-%d %H:%M:%S} by `experiments/reproduce_paper.py` in {elapsed:.1f} s; "
        f"remsa-tune {remsa_tune.__version__}, git {git_revision()}; parameters `{params.source}` "
        f"({params.meta.get('source', 'no source note')})."
    )
    add("")
    add(
        f"Time-domain figures are mean ± standard deviation (min to max) over road seeds 0–{n_seeds - 1}: "
        f"ISO class B, 70 km/h, 20 s at Ts = {params.controller.Ts * 1e3:g} ms, MF and inverse compensation "
        f"designed at c_em = {params.compensation.gp_cem:g} N·s/m. g is eq (17) against the quarter-car stroke demand "
        f"θ_l,ref (before G_d); g_Gd is against the G_d-filtered reference. Causes refer to `{NOTES}` "
        f"(§ = its section of that name)."
    )
    add("")

    # --- overview ---
    peak_ok = abs(none5["freq_hz"] - PAPER_FIG5_PEAK_HZ) < 1.5
    bw_ok = abs(mf5["bandwidth_hz"] / PAPER_MF_BANDWIDTH_HZ - 1) < 0.1
    inv_ok = abs(inv5["bandwidth_hz"] / mf5["bandwidth_hz"] - 1) < 0.2
    pole_ok = bool(unstable0) and abs(unstable0[0].freq_hz - PAPER_UNSTABLE_HZ) < 0.5
    rows = [
        [
            "Fig 5: uncompensated bench resonance, c_em = 0",
            f"{PAPER_FIG5_PEAK_HZ:g} Hz (model), {PAPER_FIG5_MEASURED_PEAK_HZ:g} Hz (measured, Fig 9)",
            f"{none5['freq_hz']:.2f} Hz, {none5['db']:+.1f} dB",
            "agrees"
            if peak_ok
            else "**differs**. Appendices A + C give a loop with ≈18° phase margin that peaks near 4.5 Hz. No unit "
            "reading of the PID gives a stable 15 Hz peak, and the nominal parameters are not tuned to force "
            "it (§ Discrepancies). The paper's own 15 vs 17 Hz gap is hot, less viscous oil on the rig (§ Anchors).",
        ],
        [
            "Fig 5: MF bandwidth (−3 dB)",
            f"attenuation above {PAPER_MF_BANDWIDTH_HZ:g} Hz",
            f"{mf5['bandwidth_hz']:.1f} Hz (peak {mf5['db']:+.2f} dB)",
            "agrees: set by G_d's pole at 613 rad/s = 97.6 Hz (§ Discrepancies)" if bw_ok else "**differs**",
        ],
        [
            "Fig 5: inverse compensation",
            "comparable to MF, MF slightly better",
            f"−3 dB at {inv5['bandwidth_hz']:.1f} Hz (peak {inv5['db']:+.2f} dB)",
            "comparable, though not worse than MF: see *Inverse compensation*" if inv_ok else "**differs**",
        ],
        [
            "Fig 6: unstable HiL pole pair, no compensation, c_em = 0",
            f"{PAPER_UNSTABLE_HZ:g} Hz",
            ", ".join(f"{p.freq_hz:.2f} Hz (Re s = {p.real_per_s:+.2f} 1/s)" for p in unstable0) or "none",
            "agrees (§ PID units: the PID gains act on degrees)" if pole_ok else "**differs**",
        ],
        ["Fig 6: MF HiL loop", "stable", "stable at every c_em" if mf_stable else "**unstable**", "agrees" if mf_stable else "**differs**"],
    ]
    for cem, letter in FIG8_LETTER.items():
        verdict = spread_verdict(PAPER_FIG8_G[cem], g[cem])
        if not verdict.startswith("agrees"):
            verdict = (
                (
                    f"**{verdict}**. docs/model.md gives no cause. Candidates: the paper's own G_p (Appendix D, "
                    f"p1 = 11.3 rad/s against our {gp['p1_rad_s']:.2f}) reacts differently to the load "
                    "mismatch, and its road realisation is unknown."
                )
                if cem
                else f"**{verdict}**"
            )
        rows.append(
            [f"Fig 8{letter}: MF g, c_em = {cem / 1000:g} kNs/m (simulated)", f"{PAPER_FIG8_G[cem]:g} %", f"{fmt_stats(g[cem])} %", verdict]
        )
    rows.append(
        [
            "Table 1: measured g and RMS current, c_em = 0–1.5 kNs/m",
            "82.4–87.6 %, 11.1–21.7 A",
            f"simulated {g[CEMS[-1]]['mean']:.1f}–{g[CEMS[0]]['mean']:.1f} %, "
            f"{min(r['mean'] for r in rms.values()):.1f}–{max(r['mean'] for r in rms.values()):.1f} A",
            "for reference only (measurement vs model): see *Fig 8 and Table 1*",
        ]
    )
    rows.append(
        [
            "G_p (eq 15) vs Appendix D",
            "k1 = 2.145e9, p1 = 11.3, p2 = 6.283e4",
            f"k1 = {gp['k1']:.4g}, p1 = {gp['p1_rad_s']:.3g}, no p2",
            "**differs** by design: derived from the model, not copied (§ Discrepancies); see *G_p*",
        ]
    )
    rows.append(
        [
            "ISO 8608 road (correctly scaled), MF, c_em = 0",
            "not reported",
            f"{lin_rms['mean']:.0f} A RMS needed; at the 70 A limit g = {iso_g['min']:.0f} to {iso_g['max']:.0f} %",
            "infeasible at 70 A; the paper's operating point is eq (14) as printed (§ Road); see *Road amplitude*",
        ]
    )
    add("## Paper vs remsa-tune")
    add("")
    add(md_table(["quantity", "paper", "remsa-tune", "agreement / cause"], rows))
    add("")

    # --- Fig 5 ---
    add("## Fig 5: closed-loop bench θ_l/θ_l,ref, c_em = 0 (`fig5_bench_frf.png`)")
    add("")
    add(
        md_table(
            ["compensation", "peak frequency [Hz]", "peak [dB]", "−3 dB bandwidth [Hz]"],
            [[mode, f"{r['freq_hz']:.2f}", f"{r['db']:+.2f}", f"{r['bandwidth_hz']:.1f}"] for mode, r in fig5.items()],
        )
    )
    add("")
    add(
        f"The uncompensated peak is {none5['freq_hz']:.2f} Hz and {none5['db']:+.1f} dB (docs/model.md, § Discrepancies: "
        f"≈{notes_peak_hz:g} Hz, about +{notes_peak_db:g} dB). The ≈{notes_pm:g}° phase margin implies a peak of about "
        f"1/(2 sin(PM/2)) = {pm_peak_db:+.1f} dB, consistent with it."
    )
    add("")

    # --- Fig 6 ---
    add("## Fig 6: HiL loop poles (`fig6_hil_poles.png`)")
    add("")
    prow = [
        [
            mode,
            f"{cem:g}",
            "; ".join(f"{p.freq_hz:.2f} Hz, Re s = {p.real_per_s:+.2f} 1/s, ζ = {p.damping:+.4f}" for p in ups) or "none (stable)",
        ]
        for mode, by_cem in unstable.items()
        for cem, ups in by_cem.items()
    ]
    add(md_table(["compensation", "c_em [N·s/m]", "unstable poles (one per pair)"], prow))
    add("")
    add(
        f"Paper: {PAPER_UNSTABLE_HZ:g} Hz, close to the unsprung-mass resonance. Eqs (6)–(7) with our "
        f"parameters give f_s = {quarter_car.sprung_frequency_hz(params.quarter_car):.2f} Hz and "
        f"f_u = {quarter_car.unsprung_frequency_hz(params.quarter_car):.2f} Hz (paper: 1.13 and 12.5 Hz)."
    )
    if all(unstable["none"][cem] for cem in CEMS):
        worsens = unstable["none"][CEMS[-1]][0].real_per_s > unstable["none"][CEMS[0]][0].real_per_s
        add(
            f"REmSA damping does not stabilise the uncompensated loop: the pair is unstable at every c_em, "
            f"{'more' if worsens else 'less'} so as c_em grows."
        )
    add("")

    # --- Fig 8, Table 1 ---
    add("## Fig 8 and Table 1: MF tracking on the paper road (`fig8a_tracking_mf_cem0.png`, `fig8b_tracking_mf_cem1500.png`: seed 0)")
    add("")
    trow = []
    for cem in CEMS:
        g_meas, rms_meas = PAPER_TABLE1[cem]
        trow.append(
            [
                f"{cem / 1000:g}",
                f"{PAPER_FIG8_G[cem]:g}" if cem in PAPER_FIG8_G else "–",
                f"{g_meas:g}",
                fmt_stats(g[cem]),
                fmt_stats(g_gd[cem]),
                f"{rms_meas:g}",
                fmt_stats(rms[cem], 2),
                f"{peak[cem]['max']:.1f}",
                f"{sat[cem]['max']:.2f}",
            ]
        )
    add(
        md_table(
            [
                "c_em [kNs/m]",
                "paper simulated g [%] (Fig 8)",
                "paper measured g [%] (Table 1)",
                "our g [%]",
                "our g_Gd [%]",
                "paper measured RMS i_in [A] (Table 1)",
                "our RMS i_in [A]",
                "our max \\|i_cmd\\| [A]",
                "our saturated samples [%] (max)",
            ],
            trow,
        )
    )
    add("")
    rms_trend = "falls" if rms[CEMS[-1]]["mean"] < rms[CEMS[0]]["mean"] else "rises"
    add(
        "Table 1 is measured on the rig. Our values are simulations of the nominal model, put beside it for "
        "reference, not as a target. Causes of the differences: in the measured runs the current saturated at "
        "70 A and chattered, and its RMS rose with c_em (§ Anchors); the rig's oil runs hotter, so the circuit is stiffer "
        "and less damped than the nominal model (§ Anchors). "
        + (
            "The simulated loop never reaches the 70 A limit on this road, "
            if not paper_road_saturates
            else "The simulated loop reaches the limit only in a few samples, "
        )
        + f"and its RMS current {rms_trend} with c_em ({rms[CEMS[0]]['mean']:.2f} → {rms[CEMS[-1]]['mean']:.2f} A). "
        "The simulated g falls steadily with the load mismatch (MF is designed at c_em = 0); the measured g "
        "does not."
    )
    add("")
    add(
        f"Without compensation the same scenario (seed 0) gives g = {uncompensated['fit_ratio_pct']:.1f} %, "
        f"{uncompensated['saturated_pct']:.1f} % of samples saturated and a peak demand of "
        f"{uncompensated['peak_current_demand_A']:.0f} A: the linearised loop is "
        f"{'stable' if uncompensated['linear_stable'] else 'unstable'}, and only the current limit keeps the "
        "run bounded."
    )
    add("")

    # --- inverse ---
    add("## Inverse compensation")
    add("")
    add(
        md_table(
            ["c_em [kNs/m]", "inverse g [%]", "MF g [%]"],
            [[f"{cem / 1000:g}", fmt_stats(g_inv[cem]), fmt_stats(g[cem])] for cem in FIG8_CEMS],
        )
    )
    add("")
    add(
        'The paper describes it only in words (§ Discrepancies: "G_d replaced by the inverse of the closed-loop model"). '
        "The causal choice in remsa_tune.models.control is G_d/G_cl: the exact inverse of the continuous "
        "closed-loop bench model, low-passed by G_d itself. Its ideal closed loop is therefore G_d, the same "
        "target as MF. That is why it tracks as well as MF here, and not slightly worse as in the paper."
    )
    add("")

    # --- road amplitude ---
    add("## Road amplitude: ISO 8608 vs eq (14) as printed (`tracking_mf_cem0_iso8608.png`: seed 0)")
    add("")
    add(
        md_table(
            ["MF, c_em = 0", "g [%]", "RMS i_in [A]", "peak \\|i_cmd\\| [A]", "saturated samples [%]"],
            [
                ["paper convention, 70 A limit", fmt_stats(g[0.0]), fmt_stats(rms[0.0], 2), fmt_stats(peak[0.0]), fmt_stats(sat[0.0], 2)],
                ["iso8608, 70 A limit", fmt_stats(iso_g), fmt_stats(iso_rms), fmt_stats(iso_dem, 0), fmt_stats(iso_sat)],
                ["iso8608, limit lifted (i_sat = 1e6 A)", fmt_stats(lin_g), fmt_stats(lin_rms), fmt_stats(lin_peak, 0), "0"],
            ],
        )
    )
    add("")
    add(
        f"The correctly scaled road needs {lin_rms['mean']:.0f} A RMS, with peaks of {lin_peak['mean']:.0f} A, once "
        f"the drive limit is lifted. An estimate of roughly {NOTES_ISO_RMS_A:g} A RMS "
        f"(docs/model.md, § Road) is rather what the saturated drive delivers "
        f"({iso_rms['mean']:.1f} A). Either way it is infeasible at 70 A: {iso_sat['mean']:.0f} % of samples "
        f"saturate, the lever drifts several degrees off the reference (see the plot), and g ranges from "
        f"{iso_g['min']:.0f} to {iso_g['max']:.0f} % across seeds. An offset left by saturation decays only with "
        f"the MF loop's slowest pole, s = {mf_slowest:.4f} 1/s (time constant {-1 / mf_slowest:.0f} s), which sits "
        f"at the PI zero −I/P = {pi_zero:.4f} 1/s."
    )
    if not paper_road_saturates:
        add("")
        add(
            f"In the linear regime g does not depend on the amplitude (paper road {g[0.0]['mean']:.3f} %, ISO road "
            f"with the limit lifted {lin_g['mean']:.3f} %), and the current scales with it: the RMS ratio "
            f"{rms[0.0]['mean'] / lin_rms['mean']:.4f} matches the amplitude ratio √v·√(2 Ts) = "
            f"{amplitude_ratio:.4f} (§ Road)."
        )
    add("")

    # --- G_p, G_d ---
    add("## G_p (eq 15) beside Appendix D")
    add("")
    add(
        f"Ours is θ_l[rad]/i_in[A] of the linearised bench at c_em = {params.compensation.gp_cem:g} N·s/m, "
        "k1 (s + z1) / (s (s + p1)(s² + a1 s + a2)). Appendix D has a further far pole p2 (added for "
        "properness), so its gain comparable with ours is k1/p2."
    )
    add("")
    paper_gain = PAPER_GP["k1"] / PAPER_GP_P2
    gprow = [
        [
            "k1",
            f"{PAPER_GP['k1']:.4g} (k1/p2 = {paper_gain:.4g})",
            f"{gp['k1']:.4g}",
            f"{paper_gain / gp['k1']:.1f} (k1/p2 vs ours)",
            f"gain inconsistent with Appendix A (§ Discrepancies); {paper_gain / (gp['k1'] * control.DEG_PER_RAD):.2f}× our θ[deg]/i gain",
        ]
    ]
    for key, label, note in (
        ("z1_rad_s", "z1 [rad/s]", "= k_h/c_h"),
        ("p1_rad_s", "p1 [rad/s]", "differs (§ Discrepancies)"),
        ("a1_rad_s", "a1 [rad/s]", "complex pair agrees"),
        ("a2_rad2_s2", "a2 [rad²/s²]", "complex pair agrees"),
    ):
        gprow.append([label, f"{PAPER_GP[key]:.4g}", f"{gp[key]:.4g}", f"{PAPER_GP[key] / gp[key]:.3f}", note])
    gprow.append(["p2 [rad/s]", f"{PAPER_GP_P2:.4g}", "–", "–", "far pole (10 kHz) for properness; ours has none"])
    add(md_table(["coefficient", "Appendix D", "remsa-tune", "paper / ours", "note"], gprow))
    add("")
    add(
        "G_d (eq 16) is used as printed in Appendix D (DC gain "
        f"{params.compensation.k2 / np.real(np.prod(-np.array(gd_poles))):.4f}). It is not the 500 Hz "
        "4th-order Bessel filter the text describes (§ Discrepancies). Its poles: "
        + ", ".join(f"{abs(z):.0f} rad/s" + (f" (ζ = {-z.real / abs(z):.2f})" if abs(z.imag) > 0 else "") for z in gd_poles if z.imag >= 0)
        + "."
    )
    add("")

    add("## Other discrepancies in the paper (no figure)")
    add("")
    add(
        "- Piston area: the text gives 6.4 cm², Appendix A 1.05e-4 m². Only the appendix value matches G_p's complex "
        "pair, so it is used (§ Discrepancies)."
    )
    add(
        "- PID units: the Appendix C gains act on the lever-angle error in degrees. Read in A/rad, the bench "
        "could not track anything (≈0.5 Hz bandwidth) (§ PID units)."
    )
    add("- Eq (14) as printed is dimensionally inconsistent. Both road conventions are named and used above (§ Road).")
    add("")
    return "\n".join(L) + "\n"


if __name__ == "__main__":
    sys.exit(main())
