"""Figures like the paper's: Bode (Fig 5), HiL poles (Fig 6), tracking (Fig 8), sweep FRF (Fig 9),
and a recorded rig run.

Every figure is drawn on a :class:`matplotlib.figure.Figure` with the Agg canvas, so importing
this module selects no backend and touches no global pyplot state; each is written as a 300 dpi
PNG and, beside it, an SVG of the same name (vector, for a paper), each to a temporary name and
renamed (``reports.output.atomic_path``). Every title says which plant (nominal, identified,
truth), which c_em, which road and which sensor noise the figure shows.

Colours are Okabe and Ito's colour-blind-safe set, and every curve that a colour tells apart also
has its own line style or marker, so that the figure reads in grey print too.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: Okabe & Ito (2008), "Color universal design": distinguishable with every common colour-vision deficiency
OKABE_ITO = {
    "black": "#000000",
    "orange": "#E69F00",
    "sky": "#56B4E9",
    "green": "#009E73",
    "yellow": "#F0E442",
    "blue": "#0072B2",
    "vermillion": "#D55E00",
    "purple": "#CC79A7",
}
CYCLE = [OKABE_ITO[k] for k in ("blue", "vermillion", "green", "orange", "purple", "sky", "black")]
LINESTYLES = ["-", "--", "-.", ":", (0, (5, 1, 1, 1, 1, 1)), (0, (1, 1))]
MARKERS = "os^Dv<>P"
LABELS = {
    "none": "no compensation",
    "inverse": "inverse compensation",
    "mf": "model following",
    "preview": "model following with road preview",
    "preview_lq": "LQ preview law on a bench model",
}
COLORS = {
    "none": OKABE_ITO["orange"],
    "inverse": OKABE_ITO["blue"],
    "mf": OKABE_ITO["vermillion"],
    "preview": OKABE_ITO["green"],
    "preview_lq": OKABE_ITO["purple"],
}
STYLES = {"none": ":", "inverse": "--", "mf": "-", "preview": "-.", "preview_lq": (0, (5, 1, 1, 1, 1, 1))}
MODE_MARKERS = {"none": "^", "inverse": "s", "mf": "o", "preview": "D", "preview_lq": "v"}
FILLS = ("full", "none", "left", "bottom", "right", "top")  # one per c_em in the pole map
LINEAR = "linear model: no road, no sensor noise"
LEGEND = 9  # pt: legends and axis labels
TITLE = 10  # pt
#: limit lines (±i_sat, angle limits): drawn where the legend names them
LIMIT = {"color": OKABE_ITO["black"], "lw": 1.0, "ls": (0, (6, 3))}
BUDGET = {"color": OKABE_ITO["orange"], "lw": 1.0, "ls": (0, (2, 2))}
PNG_DPI = 300


def plant_label(params) -> str:
    """'nominal' for the built-in parameters, else the parameter file's name (identified.toml, truth_hot.toml)."""
    from ..resources import data_path  # params.nominal_path(); reports sits below params (params writes with reports.output)

    src = str(getattr(params, "source", "") or "")
    if src in ("", "<built-in>") or Path(src.split(" + ")[0]) == data_path("nominal.toml"):
        return "nominal" + (" + overrides" if " + " in src else "")
    return Path(src.split(" + ")[0]).name + (" + overrides" if " + " in src else "")


def scenario_caption(sc, plant: str | None = None) -> str:
    """'plant nominal, c_em = 0 N·s/m, ISO-B 70 km/h (paper road), sensor noise 0 deg / 0 N'."""
    return (
        f"plant {plant or 'nominal'}, c_em = {sc.c_em_N_s_m:g} N·s/m, ISO-{sc.road_class.upper()} "
        f"{sc.speed_kmh:g} km/h ({sc.road_convention} road), sensor noise {noise_text(sc.sensor_noise_deg, sc.sensor_noise_N)}"
    )


def noise_text(deg, newton) -> str:
    """'0.0020 deg / 1.00 N': sensor noise (std) at a fixed precision (None: not set)."""
    d = "—" if deg is None else f"{deg:.4f}"
    n = "—" if newton is None else f"{newton:.2f}"
    return f"{d} deg / {n} N"


def _figure(**kw):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    kw.setdefault("layout", "constrained")  # titles, labels and legends kept inside the figure
    fig = Figure(**kw)
    FigureCanvasAgg(fig)
    return fig


def svg_path(path: Path) -> Path:
    """The vector copy written beside a figure's PNG."""
    return Path(path).with_suffix(".svg")


def _save(fig, path: Path) -> Path:
    """``path`` as a 300 dpi PNG and ``svg_path(path)`` beside it (the SVG follows its PNG: the
    caller has claimed the PNG's name). Returns the PNG's path."""
    import matplotlib

    from .output import atomic_path

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    engine = fig.get_layout_engine()
    if engine is not None:
        # The layout once, at the PNG's resolution, as savefig would lay it out before the PNG.
        # The PNG and the SVG then share it: savefig would redo it for each of them, each time
        # after a draw of the whole figure (about half of the figure's time).
        fig.set_dpi(PNG_DPI)
        engine.execute(fig)
        with matplotlib.rc_context({"figure.autolayout": False, "figure.constrained_layout.use": False}):
            fig.set_layout_engine(None)  # (the positions stay where the layout put them)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=PNG_DPI, format="png")
    # text stays text (editable, searchable in the SVG); no date: the same figure gives the same file
    with atomic_path(svg_path(path)) as tmp, matplotlib.rc_context({"svg.fonttype": "none", "svg.hashsalt": "remsa-tune"}):
        fig.savefig(tmp, format="svg", metadata={"Date": None})
    return path


def envelope(t, y, bins: int = 2000):
    """(t, min, max) of ``y`` in ``bins`` equal bins: a long record drawn without losing its peaks."""
    t, y = np.asarray(t, dtype=float), np.asarray(y, dtype=float)
    if len(t) <= 2 * bins:
        return t, y, y
    edges = np.linspace(0, len(t), bins + 1).astype(int)
    lo = np.minimum.reduceat(y, edges[:-1])
    hi = np.maximum.reduceat(y, edges[:-1])
    return t[edges[:-1]], lo, hi


def unwrapped_phase_deg(H) -> np.ndarray:
    """Continuous phase [deg], shifted by whole turns so that it starts in (-180, 180]."""
    ph = np.degrees(np.unwrap(np.angle(np.asarray(H))))
    if ph.size:
        ph -= 360.0 * np.round(ph[0] / 360.0)
    return ph


def bode(
    frfs: dict, path: Path, title: str = "Closed-loop bench θ_l/θ_l,ref (Fig 5)", c_em: float | None = None, plant: str | None = None
) -> Path:
    """frfs: label -> (freqs_hz, complex H). Magnitude [dB] and unwrapped phase [deg] against frequency."""
    fig = _figure(figsize=(7, 6.8))
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    for k, (label, (f, H)) in enumerate(frfs.items()):
        mode = label.split(" ")[0]
        # a mode has its colour and line style; otherwise each curve its own colour, style and
        # markers (so that two curves on top of each other both stay visible)
        kw: dict
        if mode in COLORS:
            kw = {"color": COLORS[mode], "ls": STYLES[mode]}
        else:
            kw = {
                "color": CYCLE[k % len(CYCLE)],
                "ls": LINESTYLES[k % len(LINESTYLES)],
                "marker": MARKERS[k % len(MARKERS)],
                "markevery": (0.05 + 0.03 * k, 0.15),
                "markersize": 5,
                "markerfacecolor": "none",
            }
        kw["lw"] = 1.6 if k == 0 else 1.3
        ax1.semilogx(f, 20 * np.log10(np.abs(H)), label=LABELS.get(label, label), **kw)
        ax2.semilogx(f, unwrapped_phase_deg(H), **kw)
    ax1.set_ylabel("magnitude [dB]", fontsize=LEGEND)
    ax1.axhline(0, color="0.4", lw=0.6)
    ax1.set_ylim(-40, 20)
    ax1.legend(fontsize=LEGEND)
    ax1.grid(True, which="both", alpha=0.3)
    cem = f"c_em = {c_em:g} N·s/m" if c_em is not None else "c_em as in the legend"
    ax1.set_title(f"{title}\nplant {plant or 'nominal'}, {cem}; {LINEAR}", fontsize=TITLE)
    ax2.set_ylabel("phase [deg] (unwrapped)", fontsize=LEGEND)
    ax2.set_xlabel("frequency [Hz]", fontsize=LEGEND)
    ax2.grid(True, which="both", alpha=0.3)
    ax2.set_xlim(f[0], f[-1])
    return _save(fig, path)


def _outside(ps, xlim, ylim_hz) -> list:
    return [p for p in ps if not (xlim[0] <= p.s.real <= xlim[1] and ylim_hz[0] <= p.s.imag / (2 * np.pi) <= ylim_hz[1])]


def _re(x: float) -> str:
    """A real part at a fixed precision, never '-0': '-17798', '-3.2', '-0.05'."""
    return f"{x:.0f}" if abs(x) >= 10 else f"{x:.1f}" if abs(x) >= 0.1 else f"{x:.2f}".replace("-0.00", "0.00")


def _outside_note(ps, shown=(), width: int = 70) -> str:
    """'18 more poles outside these axes, all stable (real part -17798 to -230 1/s), 0-2000 Hz'
    (pairs counted once: a pole whose conjugate is ``shown`` is not counted); an unstable one
    among them is said as such. Wrapped to ``width`` characters."""
    import textwrap

    key = lambda p: (round(p.s.real, 1), round(abs(p.s.imag) / (2 * np.pi), 1))  # noqa: E731
    inside = {key(p) for p in shown}
    up = {key(p) for p in ps} - inside
    if not up:
        return "every pole is inside these axes (conjugates: their pair is shown)"
    re_, f = [u[0] for u in up], [u[1] for u in up]
    bad = sum(r > 0 for r in re_)
    state = "all stable" if not bad else f"{bad} of them UNSTABLE (real part > 0)"
    return textwrap.fill(
        f"{len(up)} more pole(s) outside these axes (pairs once), {state}: real part {_re(min(re_))} to "
        f"{_re(max(re_))} 1/s, {min(f):.0f}–{max(f):.0f} Hz",
        width,
    )


def poles(poles_by_mode: dict, path: Path, fmax_hz: float = 40.0, plant: str | None = None) -> Path:
    """poles_by_mode: mode -> {c_em: [Pole]}. s-plane near the origin (left) and a zoom on the
    imaginary axis around wheel hop (right). The compensation mode is the marker's shape (and its
    colour), each c_em its own fill (full, open, left half, bottom half, ...). Each panel says how many poles lie
    outside its axes and whether they are stable."""
    from matplotlib.ticker import MaxNLocator

    fig = _figure(figsize=(11, 6.0))
    axes = fig.subplots(1, 2, gridspec_kw={"width_ratios": [3, 2]})
    everything = [p for by_cem in poles_by_mode.values() for ps in by_cem.values() for p in ps]
    wide = [p for p in everything if abs(p.s) < 2 * np.pi * fmax_hz]
    re_min = min([p.s.real for p in wide] + [-1.0])
    lims = [((1.1 * re_min, max(5.0, 0.1 * -re_min)), (-fmax_hz, fmax_hz)), ((-15.0, 5.0), (9.0, 15.0))]
    cems = sorted({c for by_cem in poles_by_mode.values() for c in by_cem})
    for ax, (xl, yl) in zip(axes, lims):
        for mode, by_cem in poles_by_mode.items():
            col = COLORS.get(mode, OKABE_ITO["black"])
            for cem, ps in sorted(by_cem.items()):
                k = cems.index(cem)
                sel = [p for p in ps if not _outside([p], xl, yl)]
                ax.plot(
                    [p.s.real for p in sel],
                    [p.s.imag / (2 * np.pi) for p in sel],
                    ls="none",
                    marker=MODE_MARKERS.get(mode, "D"),
                    fillstyle=FILLS[k % len(FILLS)],
                    color=col,
                    markeredgewidth=1.2,
                    markersize=7,
                    label=f"{LABELS.get(mode, mode)}, c_em = {cem:g} N·s/m",
                )
        ax.axvline(0, color="k", lw=0.8)
        ax.set_xlim(*xl)
        ax.set_ylim(*yl)
        ax.xaxis.set_major_locator(MaxNLocator(nbins=5))  # no colliding tick labels
        ax.yaxis.set_major_locator(MaxNLocator(nbins=7))
        out = _outside(everything, xl, yl)
        shown = [p for p in everything if not _outside([p], xl, yl)]
        note = _outside_note(out, shown, width=75 if ax is axes[0] else 50)
        ax.set_xlabel(f"real part [1/s]\n{note}", fontsize=LEGEND - 1)
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel("imaginary part / 2π [Hz]", fontsize=LEGEND)
    axes[0].set_title(f"s-plane up to {fmax_hz:g} Hz", fontsize=TITLE)
    fig.suptitle(
        f"Poles of the HiL loop z_s/z_road (Fig 6): plant {plant or 'nominal'}, c_em = {', '.join(f'{c:g}' for c in cems)} N·s/m; {LINEAR}",
        fontsize=TITLE,
    )
    axes[0].legend(fontsize=LEGEND - 1, loc="upper left", ncol=1 if len(everything) < 60 else 2)
    axes[1].axvspan(0, 5, color=OKABE_ITO["vermillion"], alpha=0.08)
    axes[1].set_ylabel("imaginary part / 2π [Hz]", fontsize=LEGEND)
    axes[1].set_title("zoom: wheel-hop poles (shaded: unstable half-plane)", fontsize=TITLE)
    return _save(fig, path)


def _limit_lines(ax, value: float | None, label: str, style: dict) -> None:
    """Horizontal lines at ±value, with one legend entry, only when there is a value to draw."""
    if value is None or not np.isfinite(value):
        return
    ax.axhline(value, label=label, **style)
    ax.axhline(-value, **style)


def tracking(
    result,
    path: Path,
    window_s: tuple[float, float] | None = None,
    title: str | None = None,
    plant: str | None = None,
    i_sat_A: float | None = None,
    peak_target_A: float | None = None,
) -> Path:
    """Fig 8: lever angle reference and measurement [deg], the tracking error, and the input-motor
    current [A] with the drive limit ±i_sat (and the peak target) drawn when given, over a stated
    window (default: the last 4 s)."""
    sc = result.scenario
    sig = result.signals
    t = np.asarray(result.time_s)
    deg = 180.0 / np.pi
    ref, meas = np.asarray(sig["theta_ref_rad"]) * deg, np.asarray(sig["theta_l_rad"]) * deg
    i_cmd, i_in = np.asarray(sig["i_cmd_A"]), np.asarray(sig["i_in_A"])
    end = float(t[-1]) if len(t) else 0.0
    if window_s is None:
        window_s = (max(0.0, end - 4.0), end)
    sel = (t >= window_s[0]) & (t <= window_s[1])
    # a run that diverged ends with enormous values: show what can be drawn, flag the rest
    with np.errstate(invalid="ignore"):
        sane = (np.abs(meas) < 1e4) & (np.abs(i_cmd) < 1e7) & (np.abs(ref) < 1e4)
    diverged = not bool(sane[sel].all())
    sel &= sane
    m = result.metrics
    head = title or f"{LABELS.get(sc.compensation, sc.compensation)}: g = {m['fit_ratio_pct']:.1f} %"
    caption = f"{scenario_caption(sc, plant)}; shown: {window_s[0]:.2f}–{window_s[1]:.2f} s of a {sc.duration_s:g} s run"
    _three_panels(
        t[sel],
        ref[sel],
        meas[sel],
        i_cmd[sel],
        i_in[sel],
        path,
        head,
        caption,
        i_sat_A,
        peak_target_A,
        note="the run diverged: values beyond plotting range omitted" if diverged or not sel.any() else None,
    )
    return Path(path)


def _three_panels(t, ref, meas, i_cmd, i_in, path, head, caption, i_sat_A, peak_target_A, note=None, whole=None) -> Path:
    """Lever angle (demand solid black, measured dashed vermillion), tracking error, and current
    (applied wide sky blue, commanded thin black dashed on top, with ±i_sat and ±peak target lines) [A]; ``whole``:
    (t, i_cmd) of the whole run, drawn as its min/max envelope in a fourth panel."""
    import textwrap

    n = 4 if whole is not None else 3
    fig = _figure(figsize=(8, 8.4 if whole is not None else 7.4))
    axes = fig.subplots(n, 1, gridspec_kw={"height_ratios": [2, 1, 1.3] + ([1.3] if whole is not None else [])})
    ax1, ax2, ax3 = axes[:3]
    ax2.sharex(ax1)
    ax3.sharex(ax1)
    ax1.plot(t, ref, color=OKABE_ITO["black"], lw=1.4, ls="-", label="demand θ_l,ref (quarter car)")
    ax1.plot(t, meas, color=OKABE_ITO["vermillion"], lw=1.1, ls="--", label="measured θ_l")
    ax1.set_ylabel("lever angle [deg]", fontsize=LEGEND)
    fig.suptitle(head + "\n" + textwrap.fill(caption, 110), fontsize=TITLE)
    if note:
        ax1.text(0.5, 0.5, note, transform=ax1.transAxes, ha="center", color=OKABE_ITO["vermillion"])
    ax1.legend(loc="best", fontsize=LEGEND)
    ax1.grid(True, alpha=0.3)
    ax2.plot(t, ref - meas, color=OKABE_ITO["purple"], lw=0.9)
    ax2.axhline(0, color="0.4", lw=0.5)
    ax2.set_ylabel("error θ_l,ref − θ_l\n[deg]", fontsize=LEGEND)
    ax2.grid(True, alpha=0.3)
    ax3.plot(t, i_in, color=OKABE_ITO["sky"], lw=1.6, ls="-", label="applied (after the drive limit)")
    ax3.plot(t, i_cmd, color=OKABE_ITO["black"], lw=0.6, ls=(0, (2, 1)), label="commanded (PID + compensation)")
    _limit_lines(ax3, i_sat_A, f"±i_sat = {i_sat_A:.0f} A" if i_sat_A else "", LIMIT)
    _limit_lines(ax3, peak_target_A, f"±peak target {peak_target_A:.0f} A" if peak_target_A else "", BUDGET)
    if i_sat_A:  # headroom above the limit lines for the legend
        top = max(1.5 * i_sat_A, 1.1 * float(np.nanmax(np.abs(i_cmd))) if len(i_cmd) else 0.0)
        ax3.set_ylim(-1.15 * i_sat_A if top == 1.5 * i_sat_A else -top, top)
    ax3.set_ylabel("input-motor\ncurrent [A]", fontsize=LEGEND)
    ax3.set_xlabel("time [s]", fontsize=LEGEND)
    ax3.legend(loc="upper right", fontsize=LEGEND - 1, ncol=2)
    ax3.grid(True, alpha=0.3)
    if whole is not None:
        ax4 = axes[3]
        tw, lo, hi = envelope(*whole)
        ax4.fill_between(tw, lo, hi, color=OKABE_ITO["sky"], lw=0, label="commanded, min/max per bin (whole run)")
        ax4.plot(tw, hi, color=OKABE_ITO["blue"], lw=0.5)  # the edges: a single-bin peak stays visible
        ax4.plot(tw, lo, color=OKABE_ITO["blue"], lw=0.5)
        _limit_lines(ax4, i_sat_A, f"±i_sat = {i_sat_A:.0f} A" if i_sat_A else "", LIMIT)
        _limit_lines(ax4, peak_target_A, f"±peak target {peak_target_A:.0f} A" if peak_target_A else "", BUDGET)
        if i_sat_A:
            ax4.set_ylim(*ax3.get_ylim())
        ax4.set_ylabel("current [A]", fontsize=LEGEND)
        ax4.set_xlabel("time [s] (whole run)", fontsize=LEGEND)
        ax4.legend(loc="upper right", fontsize=LEGEND - 1, ncol=3)
        ax4.grid(True, alpha=0.3)
    return _save(fig, path)


def run_record(csv_path, path: Path, i_sat_A: float, peak_target_A: float | None = None, title: str = "", window_s: float = 2.0) -> Path:
    """A recorded rig run (the loop's signal table: time_s, theta_ref_deg, theta_meas_deg, i_cmd_A,
    i_in_A): demand and measured lever angle, error and current over its last ``window_s``, and the
    commanded current's envelope over the whole run, with ±i_sat and the peak target drawn."""
    import pandas as pd

    df = pd.read_csv(csv_path, usecols=["time_s", "theta_ref_deg", "theta_meas_deg", "i_cmd_A", "i_in_A"])
    t = df["time_s"].to_numpy()
    end = float(t[-1]) if len(t) else 0.0
    sel = t >= end - window_s
    i_cmd = df["i_cmd_A"].to_numpy()
    peak = float(np.max(np.abs(i_cmd))) if len(i_cmd) else float("nan")
    sat = float(np.mean(np.abs(i_cmd) > i_sat_A) * 100.0) if len(i_cmd) else float("nan")
    caption = (
        f"recorded {end:.2f} s; shown: the last {window_s:g} s, and the commanded current over the whole run; "
        f"commanded peak {peak:.1f} A, time at the drive limit {sat:.3f} %"
    )
    return _three_panels(
        t[sel],
        df["theta_ref_deg"].to_numpy()[sel],
        df["theta_meas_deg"].to_numpy()[sel],
        i_cmd[sel],
        df["i_in_A"].to_numpy()[sel],
        path,
        title,
        caption,
        i_sat_A,
        peak_target_A,
        whole=(t, i_cmd),
    )


def sweep_frf(
    measured: dict,
    models: dict,
    path: Path,
    title: str = "Closed-loop sweep (Fig 9)",
    plant: str | None = None,
    c_em: float = 0.0,
    noise: str = "as recorded",
) -> Path:
    """measured: key -> (f, H, coherence); models: label -> {key: H(f of that key)}.

    Left column theta/theta_ref, right column theta/i_in; magnitude, unwrapped phase, coherence.
    Where the coherence is below 0.5 the measured FRF is drawn grey (not to be trusted).
    """
    keys = (("theta_over_ref", "θ_l/θ_l,ref", "[dB]"), ("theta_over_current", "θ_l/i_in", "[dB rad/A]"))
    fig = _figure(figsize=(11, 8.4))
    axes = fig.subplots(3, 2, sharex=True, gridspec_kw={"height_ratios": [3, 2, 1]})
    # the first model (e.g. the truth) wide, light and solid; each next one narrower, dashed, with
    # markers: an identified curve on top of the truth stays visible
    styles = [
        {"color": OKABE_ITO["sky"], "ls": "-", "lw": 3.2, "alpha": 0.8},
        {"color": OKABE_ITO["vermillion"], "ls": "--", "lw": 1.4, "marker": "o", "markevery": 0.08, "ms": 4, "mfc": "none"},
        {"color": OKABE_ITO["green"], "ls": "-.", "lw": 1.4, "marker": "s", "markevery": (0.04, 0.08), "ms": 4, "mfc": "none"},
        {"color": OKABE_ITO["purple"], "ls": ":", "lw": 1.6, "marker": "^", "markevery": (0.02, 0.08), "ms": 4, "mfc": "none"},
    ]
    for col, (key, label, unit) in enumerate(keys):
        f, H, coh = measured[key]
        f, H, coh = np.asarray(f), np.asarray(H), np.asarray(coh)
        mag, ph = 20 * np.log10(np.abs(H)), unwrapped_phase_deg(H)
        good = coh >= 0.5
        axes[0, col].semilogx(f, mag, color="0.75", lw=1.0, label="measured, coherence < 0.5")
        axes[0, col].semilogx(f, np.where(good, mag, np.nan), color="k", lw=1.2, label="measured (H1)")
        axes[1, col].semilogx(f, ph, color="0.75", lw=1.0)
        axes[1, col].semilogx(f, np.where(good, ph, np.nan), color="k", lw=1.2)
        axes[2, col].semilogx(f, coh, color="k", lw=1.0)
        axes[2, col].axhline(0.5, color="0.6", lw=0.6, ls="--")
        others = iter(styles[2:] * 4)
        for mlabel, Hm in models.items():
            # the truth under everything, wide and light; the identified model on top, dashed with markers
            st = styles[0] if "truth" in mlabel else styles[1] if "identified" in mlabel else next(others)
            st = {**st, "zorder": 1.5 if "truth" in mlabel else 3 if "identified" in mlabel else 2.5}
            axes[0, col].semilogx(f, 20 * np.log10(np.abs(Hm[key])), label=mlabel, **st)
            axes[1, col].semilogx(f, unwrapped_phase_deg(Hm[key]), **st)
        axes[0, col].set_title(f"{label}", fontsize=TITLE)
        axes[0, col].set_ylabel(f"magnitude {unit}", fontsize=LEGEND)
        axes[1, col].set_ylabel("phase [deg] (unwrapped)", fontsize=LEGEND)
        axes[2, col].set_ylabel("coherence", fontsize=LEGEND)
        axes[2, col].set_ylim(0, 1.05)
        axes[2, col].set_xlabel("frequency [Hz]", fontsize=LEGEND)
        axes[0, col].legend(fontsize=LEGEND)
        for ax in axes[:, col]:
            ax.grid(True, which="both", alpha=0.3)
    fig.suptitle(
        f"{title}\nmeasured bench vs model ({plant or 'starting and identified parameters'}), c_em = "
        f"{c_em:g} N·s/m, no road (a sweep), sensor noise {noise}; grey: coherence < 0.5",
        fontsize=TITLE,
    )
    return _save(fig, path)
