"""Figures like the paper's: Bode (Fig 5), HiL poles (Fig 6), tracking (Fig 8), sweep FRF (Fig 9).

Every figure is drawn on a :class:`matplotlib.figure.Figure` with the Agg canvas, so importing
this module selects no backend and touches no global pyplot state; the file is written to a
temporary name and renamed (``reports.output.atomic_path``). Every title says which plant
(nominal, identified, truth), which c_em, which road and which sensor noise the figure shows.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

LABELS = {
    "none": "no compensation",
    "inverse": "inverse compensation",
    "mf": "model following",
    "preview": "model following with road preview",
}
COLORS = {"none": "#e6a700", "inverse": "#1f77b4", "mf": "#d62728", "preview": "#2ca02c"}
LINEAR = "linear model: no road, no sensor noise"


def plant_label(params) -> str:
    """'nominal' for the built-in parameters, else the parameter file's name (identified.toml, truth_hot.toml)."""
    from ..params import nominal_path

    src = str(getattr(params, "source", "") or "")
    if src in ("", "<built-in>") or Path(src.split(" + ")[0]) == nominal_path():
        return "nominal" + (" + overrides" if " + " in src else "")
    return Path(src.split(" + ")[0]).name + (" + overrides" if " + " in src else "")


def scenario_caption(sc, plant: str | None = None) -> str:
    """'plant nominal, c_em = 0 N·s/m, ISO-B 70 km/h (paper road), sensor noise 0 deg / 0 N'."""
    return (
        f"plant {plant or 'nominal'}, c_em = {sc.c_em_N_s_m:g} N·s/m, ISO-{sc.road_class.upper()} "
        f"{sc.speed_kmh:g} km/h ({sc.road_convention} road), sensor noise {sc.sensor_noise_deg:g} deg / "
        f"{sc.sensor_noise_N:g} N"
    )


def _figure(**kw):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(**kw)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: Path) -> Path:
    from .output import atomic_path

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120)
    return path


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
    fig = _figure(figsize=(7, 6.4))
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    for label, (f, H) in frfs.items():
        mode = label.split(" ")[0]
        kw = {"color": COLORS.get(mode)} if mode in COLORS else {}
        ax1.semilogx(f, 20 * np.log10(np.abs(H)), label=LABELS.get(label, label), **kw)
        ax2.semilogx(f, unwrapped_phase_deg(H), **kw)
    ax1.set_ylabel("magnitude [dB]")
    ax1.axhline(0, color="k", lw=0.5)
    ax1.set_ylim(-40, 20)
    ax1.legend(fontsize=8)
    ax1.grid(True, which="both", alpha=0.3)
    cem = f"c_em = {c_em:g} N·s/m" if c_em is not None else "c_em as in the legend"
    ax1.set_title(f"{title}\nplant {plant or 'nominal'}, {cem}; {LINEAR}", fontsize=9)
    ax2.set_ylabel("phase [deg] (unwrapped)")
    ax2.set_xlabel("frequency [Hz]")
    ax2.grid(True, which="both", alpha=0.3)
    ax2.set_xlim(f[0], f[-1])
    return _save(fig, path)


def _outside(ps, xlim, ylim_hz) -> list:
    return [p for p in ps if not (xlim[0] <= p.s.real <= xlim[1] and ylim_hz[0] <= p.s.imag / (2 * np.pi) <= ylim_hz[1])]


def _outside_note(ps) -> str:
    """'not shown: 19 poles (pairs once), Re -17798 to -230 1/s, 0-2000 Hz' for the poles outside the axes."""
    up = {(round(p.s.real, 1), round(abs(p.s.imag) / (2 * np.pi), 1)) for p in ps}
    if not up:
        return "every pole is inside these axes"
    re_, f = [u[0] for u in up], [u[1] for u in up]
    return f"not shown: {len(up)} pole(s) (pairs once), Re {min(re_):g} to {max(re_):g} 1/s, {min(f):g}-{max(f):g} Hz"


def poles(poles_by_mode: dict, path: Path, fmax_hz: float = 40.0, plant: str | None = None) -> Path:
    """poles_by_mode: mode -> {c_em: [Pole]}. s-plane near the origin (left) and a zoom on the
    imaginary axis around wheel hop (right), one marker per c_em. Each panel names the poles
    that lie outside its axes."""
    fig = _figure(figsize=(11, 5.6))
    axes = fig.subplots(1, 2, gridspec_kw={"width_ratios": [3, 2]})
    markers = "os^Dv<>"
    everything = [p for by_cem in poles_by_mode.values() for ps in by_cem.values() for p in ps]
    wide = [p for p in everything if abs(p.s) < 2 * np.pi * fmax_hz]
    re_min = min([p.s.real for p in wide] + [-1.0])
    lims = [((1.1 * re_min, max(5.0, 0.1 * -re_min)), (-fmax_hz, fmax_hz)), ((-15.0, 5.0), (9.0, 15.0))]
    for ax, (xl, yl) in zip(axes, lims):
        for mode, by_cem in poles_by_mode.items():
            for k, (cem, ps) in enumerate(sorted(by_cem.items())):
                sel = [p for p in ps if not _outside([p], xl, yl)]
                ax.scatter(
                    [p.s.real for p in sel],
                    [p.s.imag / (2 * np.pi) for p in sel],
                    marker=markers[k % len(markers)],
                    color=COLORS.get(mode),
                    facecolors="none" if k else COLORS.get(mode),
                    label=f"{LABELS.get(mode, mode)}, c_em={cem:g} N·s/m",
                )
        ax.axvline(0, color="k", lw=0.8)
        ax.set_xlim(*xl)
        ax.set_ylim(*yl)
        ax.set_xlabel(f"real part [1/s]\n{_outside_note(_outside(everything, xl, yl))}", fontsize=8)
        ax.grid(True, alpha=0.3)
    cems = sorted({c for by_cem in poles_by_mode.values() for c in by_cem})
    axes[0].set_ylabel("imaginary part / 2π [Hz]")
    axes[0].set_title("s-plane up to 40 Hz", fontsize=9)
    fig.suptitle(
        f"Poles of the HiL loop z_s/z_road (Fig 6): plant {plant or 'nominal'}, c_em = {', '.join(f'{c:g}' for c in cems)} N·s/m; {LINEAR}",
        fontsize=10,
    )
    axes[0].legend(fontsize=7, loc="upper left")
    axes[1].axvspan(0, 5, color="#d62728", alpha=0.08)
    axes[1].set_ylabel("imaginary part / 2π [Hz]")
    axes[1].set_title("zoom: wheel-hop poles (shaded: unstable)", fontsize=9)
    return _save(fig, path)


def tracking(result, path: Path, window_s: tuple[float, float] | None = None, title: str | None = None, plant: str | None = None) -> Path:
    """Fig 8: lever angle reference and measurement [deg], the tracking error, and the input-motor
    current [A], over a stated window (default: the last 4 s)."""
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
    fig = _figure(figsize=(8, 7.2))
    ax1, ax2, ax3 = fig.subplots(3, 1, sharex=True, gridspec_kw={"height_ratios": [2, 1, 1]})
    ax1.plot(t[sel], ref[sel], "k", lw=1.2, label="reference θ_l,ref (quarter car)")
    ax1.plot(t[sel], meas[sel], color="#d62728", lw=0.9, label="measured θ_l")
    ax1.set_ylabel("lever angle [deg]")
    m = result.metrics
    head = title or f"{LABELS.get(sc.compensation, sc.compensation)}: g = {m['fit_ratio_pct']:.1f} %"
    ax1.set_title(
        f"{head}\n{scenario_caption(sc, plant)}\nshown: {window_s[0]:.2f}–{window_s[1]:.2f} s of a {sc.duration_s:g} s run", fontsize=9
    )
    if diverged or not sel.any():
        ax1.text(0.5, 0.5, "the run diverged: values beyond plotting range omitted", transform=ax1.transAxes, ha="center", color="#d62728")
    ax1.legend(loc="upper right", fontsize=8)
    ax1.grid(True, alpha=0.3)
    ax2.plot(t[sel], (ref - meas)[sel], color="#6a3d9a", lw=0.8)
    ax2.axhline(0, color="k", lw=0.5)
    ax2.set_ylabel("error θ_l,ref − θ_l [deg]", fontsize=8)
    ax2.grid(True, alpha=0.3)
    ax3.plot(t[sel], i_cmd[sel], color="0.6", lw=0.7, label="commanded")
    ax3.plot(t[sel], i_in[sel], color="#1f77b4", lw=0.9, label="applied (±i_sat)")
    ax3.set_ylabel("input-motor current [A]", fontsize=8)
    ax3.set_xlabel("time [s]")
    ax3.legend(loc="upper right", fontsize=8)
    ax3.grid(True, alpha=0.3)
    return _save(fig, path)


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
    fig = _figure(figsize=(11, 8))
    axes = fig.subplots(3, 2, sharex=True, gridspec_kw={"height_ratios": [3, 2, 1]})
    styles = ["--", ":", "-."]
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
        for k, (mlabel, Hm) in enumerate(models.items()):
            axes[0, col].semilogx(f, 20 * np.log10(np.abs(Hm[key])), styles[k % 3], lw=1.4, label=mlabel)
            axes[1, col].semilogx(f, unwrapped_phase_deg(Hm[key]), styles[k % 3], lw=1.4)
        axes[0, col].set_title(f"{label}")
        axes[0, col].set_ylabel(f"magnitude {unit}")
        axes[1, col].set_ylabel("phase [deg] (unwrapped)")
        axes[2, col].set_ylabel("coherence")
        axes[2, col].set_ylim(0, 1.05)
        axes[2, col].set_xlabel("frequency [Hz]")
        axes[0, col].legend(fontsize=8)
        for ax in axes[:, col]:
            ax.grid(True, which="both", alpha=0.3)
    fig.suptitle(
        f"{title}\nmeasured bench vs model ({plant or 'starting and identified parameters'}), c_em = "
        f"{c_em:g} N·s/m, no road (a sweep), sensor noise {noise}; grey: coherence < 0.5",
        fontsize=10,
    )
    return _save(fig, path)
