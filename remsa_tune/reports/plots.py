"""Figures like the paper's: Bode (Fig 5), HiL poles (Fig 6), tracking (Fig 8)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

LABELS = {"none": "no compensation", "inverse": "inverse compensation", "mf": "model following"}
COLORS = {"none": "#e6a700", "inverse": "#1f77b4", "mf": "#d62728"}


def _save(fig, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def bode(frfs: dict, path: Path, title: str = "Closed-loop bench theta_l/theta_l,ref (Fig 5)") -> Path:
    """frfs: label -> (freqs_hz, complex H). Magnitude [dB] and phase [deg] against frequency."""
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    for label, (f, H) in frfs.items():
        mode = label.split(" ")[0]
        kw = {"color": COLORS.get(mode)} if mode in COLORS else {}
        ax1.semilogx(f, 20 * np.log10(np.abs(H)), label=LABELS.get(label, label), **kw)
        ax2.semilogx(f, np.degrees(np.unwrap(np.angle(H))), **kw)
    ax1.set_ylabel("magnitude [dB]")
    ax1.axhline(0, color="k", lw=0.5)
    ax1.set_ylim(-40, 20)
    ax1.legend()
    ax1.grid(True, which="both", alpha=0.3)
    ax1.set_title(title)
    ax2.set_ylabel("phase [deg]")
    ax2.set_xlabel("frequency [Hz]")
    ax2.grid(True, which="both", alpha=0.3)
    ax2.set_xlim(f[0], f[-1])
    return _save(fig, path)


def poles(poles_by_mode: dict, path: Path, fmax_hz: float = 40.0) -> Path:
    """poles_by_mode: mode -> {c_em: [Pole]}. s-plane near the origin (left) and a zoom on the
    imaginary axis around wheel hop (right), one marker per c_em."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 5), gridspec_kw={"width_ratios": [3, 2]})
    markers = "os^Dv<>"
    for ax in axes:
        for mode, by_cem in poles_by_mode.items():
            for k, (cem, ps) in enumerate(sorted(by_cem.items())):
                sel = [p for p in ps if abs(p.s) < 2 * np.pi * fmax_hz]
                ax.scatter([p.s.real for p in sel], [p.s.imag / (2 * np.pi) for p in sel],
                           marker=markers[k % len(markers)], color=COLORS.get(mode),
                           facecolors="none" if k else COLORS.get(mode),
                           label=f"{LABELS.get(mode, mode)}, c_em={cem:g} N·s/m")
        ax.axvline(0, color="k", lw=0.8)
        ax.set_xlabel("real part [1/s]")
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel("imaginary part / 2π [Hz]")
    axes[0].set_title("Poles of the HiL loop z_s/z_road (Fig 6)")
    axes[0].legend(fontsize=7, loc="best")
    axes[1].set_xlim(-15, 5)
    axes[1].set_ylim(9, 15)
    axes[1].axvspan(0, 5, color="#d62728", alpha=0.08)
    axes[1].set_ylabel("imaginary part / 2π [Hz]")
    axes[1].set_title("zoom: wheel-hop poles (shaded: unstable)")
    return _save(fig, path)


def tracking(result, path: Path, window_s: tuple[float, float] | None = None, title: str | None = None) -> Path:
    """Fig 8: lever angle reference and measurement [deg], and the input-motor current [A]."""
    df = result.frame()
    sc = result.scenario
    t = df["time_s"].to_numpy()
    if window_s is None:
        end = t[-1] if len(t) else 1.0
        window_s = (max(0.0, end - 4.0), end)
    sel = (t >= window_s[0]) & (t <= window_s[1])
    # a run that diverged ends with enormous values: show what can be drawn, flag the rest
    sane = (np.abs(df["theta_l_deg"]) < 1e4) & (np.abs(df["i_cmd_A"]) < 1e7) & (np.abs(df["theta_ref_deg"]) < 1e4)
    diverged = not bool(sane[sel].all())
    sel &= sane.to_numpy()
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True, gridspec_kw={"height_ratios": [2, 1]})
    ax1.plot(t[sel], df["theta_ref_deg"][sel], "k", lw=1.2, label="reference θ_l,ref (quarter car)")
    ax1.plot(t[sel], df["theta_l_deg"][sel], color="#d62728", lw=0.9, label="measured θ_l")
    ax1.set_ylabel("lever angle [deg]")
    m = result.metrics
    ax1.set_title(title or (f"{LABELS.get(sc.compensation, sc.compensation)}, c_em = {sc.c_em_N_s_m:g} N·s/m, "
                            f"ISO-{sc.road_class} {sc.speed_kmh:g} km/h ({sc.road_convention}): "
                            f"g = {m['fit_ratio_pct']:.1f} %"))
    if diverged or not sel.any():
        ax1.text(0.5, 0.5, "the run diverged: values beyond plotting range omitted", transform=ax1.transAxes,
                 ha="center", color="#d62728")
    ax1.legend(loc="upper right", fontsize=8)
    ax1.grid(True, alpha=0.3)
    ax2.plot(t[sel], df["i_cmd_A"][sel], color="0.6", lw=0.7, label="commanded")
    ax2.plot(t[sel], df["i_in_A"][sel], color="#1f77b4", lw=0.9, label="applied (±i_sat)")
    ax2.set_ylabel("input-motor current [A]")
    ax2.set_xlabel("time [s]")
    ax2.legend(loc="upper right", fontsize=8)
    ax2.grid(True, alpha=0.3)
    return _save(fig, path)


def _runs(f, mask):
    """(start, end) frequencies of the runs where mask is true."""
    out, start = [], None
    for k, m in enumerate(mask):
        if m and start is None:
            start = k
        if start is not None and (not m or k == len(mask) - 1):
            out.append((f[start], f[k]))
            start = None
    return out


def sweep_frf(measured: dict, models: dict, path: Path, title: str = "Closed-loop sweep (Fig 9)") -> Path:
    """measured: key -> (f, H, coherence); models: label -> {key: H(f of that key)}.

    Left column theta/theta_ref, right column theta/i_in; magnitude, phase, coherence.
    """
    keys = (("theta_over_ref", "θ_l/θ_l,ref", "[dB]"), ("theta_over_current", "θ_l/i_in", "[dB rad/A]"))
    fig, axes = plt.subplots(3, 2, figsize=(11, 8), sharex=True, gridspec_kw={"height_ratios": [3, 2, 1]})
    styles = ["--", ":", "-."]
    for col, (key, label, unit) in enumerate(keys):
        f, H, coh = measured[key]
        mag, ph = 20 * np.log10(np.abs(H)), np.degrees(np.unwrap(np.angle(H)))
        low = coh < 0.5  # the measured FRF is not trusted there: greyed, the band shaded
        for row, y in ((0, mag), (1, ph)):
            axes[row, col].semilogx(f, np.where(low, np.nan, y), color="k", lw=1.2,
                                    label="measured (H1)" if row == 0 else None)
            axes[row, col].semilogx(f, np.where(low, y, np.nan), color="0.7", lw=1.0,
                                    label="measured, coherence < 0.5" if row == 0 and low.any() else None)
        axes[2, col].semilogx(f, coh, color="k", lw=1.0)
        axes[2, col].axhline(0.5, color="0.6", lw=0.8, ls=":")
        for ax in axes[:, col]:
            for a, b in _runs(f, low):
                ax.axvspan(a, b, color="0.9", zorder=0)
        for k, (mlabel, Hm) in enumerate(models.items()):
            axes[0, col].semilogx(f, 20 * np.log10(np.abs(Hm[key])), styles[k % 3], lw=1.4, label=mlabel)
            axes[1, col].semilogx(f, np.degrees(np.unwrap(np.angle(Hm[key]))), styles[k % 3], lw=1.4)
        axes[0, col].set_title(f"{label}")
        axes[0, col].set_ylabel(f"magnitude {unit}")
        axes[1, col].set_ylabel("phase [deg]")
        axes[2, col].set_ylabel("coherence")
        axes[2, col].set_ylim(0, 1.05)
        axes[2, col].set_xlabel("frequency [Hz]")
        axes[0, col].legend(fontsize=8)
        for ax in axes[:, col]:
            ax.grid(True, which="both", alpha=0.3)
    fig.suptitle(title)
    return _save(fig, path)
