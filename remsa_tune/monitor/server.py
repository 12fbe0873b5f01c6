"""The monitor page: a Bokeh server (its BokehJS served by itself, no network) on 127.0.0.1.

Live: one reader on the server's event loop drains the :class:`~.link.MonitorLink` every 25 ms
into a :class:`~.bins.History` (each 25 ms bin's min/max envelope, the figures so far); every
browser tab is its own Bokeh session that streams the new bins into its plots 12.5 times a
second. The Stop button sets the link's stop flag, which the rig loop checks between ticks (the
same safe stop as Ctrl-C).

Replay: the History is the whole logged run, filled before the page is served; each tab has its
own cursor (play, pause, seek, speed), a whole-run overview whose range selects the detail
plots, hover cursors with values, and an export of the shown window as CSV (each plot's toolbar
saves it as PNG). Playing starts when the tab connects.
"""

from __future__ import annotations

import html
import math
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any

from .bins import BIN_COLUMNS, History, banner, stop_kind

WINDOW_S = 10.0  # the time window the plots follow
ROLLOVER_BINS = 480  # bins a live tab keeps (12 s at 40 bins/s; the window shows 10 s)
PAGE_PERIOD_MS = 66  # a tab gets at most 15 updates a second (>= 10 Hz with the event loop's jitter)
POLL_MS = 20  # how often a tab's session looks for news when its browser has drawn the last update
DRAIN_PERIOD_MS = 25  # the loop publishes at 40 Hz
PLOT_HEIGHT = 230
SPEEDS: list = ["0.1", "0.25", "0.5", "1", "2", "5", "10", "100"]  # the replay's speed menu, x real time
#: Okabe-Ito colours (colour-blind safe); every pair that shares a plot also differs in dash
C = {
    "blue": "#0072B2",
    "red": "#D55E00",
    "green": "#009E73",
    "orange": "#E69F00",
    "sky": "#56B4E9",
    "purple": "#CC79A7",
    "grey": "#555555",
}
BADGE = {"running": "#c8f0c8", "stopping": "#ffe08a", "completed": "#c8f0c8", "operator": "#ffd27f", "fault": "#e03131"}
PLOT_WAIT_MAX_S = 1.0  # the plots redraw at least once a second (the page's first drawing is slow: it is not the measure)
ACK_TIMEOUT_S = 2.0  # an update the browser has not acknowledged by then is taken as lost
_ACK_JS = "requestAnimationFrame(() => setTimeout(() => { ack.tags = [performance.now()]; }, 0));"
#: a readout's text into its box's element, bypassing BokehJS's re-render: a Div's new text makes
#: BokehJS lay the whole document out again (every plot's axes measured), which was most of the
#: browser's time per update; the box keeps its fixed size, so nothing else moves
#: Until the box's view exists (the page is still being built) it tries again every 50 ms, for 10 s
#: at most; the page's DocumentReady runs it once for every readout, since a text the server set
#: before the browser took the document raises no change there (a steady watchdog state was never shown)
_SHOW_JS = """
const show = (tries) => {
  let v = box.__remsa_view;
  if (v == null || !v.el.isConnected) v = box.__remsa_view = Bokeh.index.find_one(box);
  if (v != null && v.markup_el != null) { v.markup_el.style.display = 'block'; v.markup_el.innerHTML = text.visible ? text.text : ''; }
  else if (tries > 0) setTimeout(() => show(tries - 1), 50);
};
show(200);
"""
_HIDE_NOTICES = """
const hide = () => { for (const el of document.body.children) {
  if (el.shadowRoot && el.shadowRoot.querySelector('.entries')) el.style.display = 'none'; } };
hide(); if (!window.__remsa_hide) window.__remsa_hide = setInterval(hide, 250);
"""
_EXPORT_JS = """
const d = src.data, t0 = xr.start, t1 = xr.end, cols = Object.keys(d).filter(c => !c.startsWith('_'));
const lines = [cols.join(',')]; let n = 0;
for (let i = 0; i < d.t.length; i++) { if (d.t[i] < t0 || d.t[i] > t1) continue; n++;
  lines.push(cols.map(c => { const v = d[c][i]; return (v === null || Number.isNaN(v)) ? '' : v; }).join(',')); }
const text = lines.join('\\n') + '\\n', name = `remsa-window-${t0.toFixed(3)}-${t1.toFixed(3)}s.csv`;
window.remsa_export = {name: name, rows: n, text: text, t0: t0, t1: t1};
const a = document.createElement('a'); a.href = URL.createObjectURL(new Blob([text], {type: 'text/csv'}));
a.download = name; document.body.appendChild(a); a.click(); a.remove();
"""
_CSS = """
.rt {font-family: system-ui, sans-serif; font-variant-numeric: tabular-nums;}
.chips {display:flex; flex-wrap:wrap; gap:4px 14px; font-size:10.5pt; align-items:center}
.chips b {font-weight:600} .chip {white-space:nowrap}
.bar {display:inline-block; width:90px; height:9px; border:1px solid #888; vertical-align:middle; margin-left:4px}
.bar > i {display:block; height:100%; background:#0072B2}
.ro {display:flex; flex-wrap:wrap; gap:2px 22px; font-size:9.5pt; color:#333}
.ro div {white-space:nowrap; min-width:118px} .ro .v {font-size:12.5pt; font-weight:600; color:#000}
.sum table {border-collapse:collapse; font-size:11pt} .sum td {padding:2px 10px 2px 0; vertical-align:top}
"""


def _fmt(v, spec: str, unit: str = "") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return format(v, spec) + (f" {unit}" if unit else "")


def rt_warning(context: dict, loop_pid: int | None) -> str:
    """The warning when a browser shares the machine with a wall-clock loop without real-time priority."""
    if context.get("clock") != "wall" or loop_pid is None:
        return ""
    try:
        policy = os.sched_getscheduler(loop_pid)
    except (OSError, AttributeError):
        return ""
    if policy in (getattr(os, "SCHED_FIFO", -1), getattr(os, "SCHED_RR", -1)):
        return ""
    return (
        "⚠ This browser shares the machine with the 4 kHz rig loop, which runs WITHOUT real-time priority: "
        "loading and redrawing this page can delay ticks until the overrun watchdog stops the run. "
        "Give the loop real-time priority (its rt-priority option) or close this tab while it runs."
    )


def _phase_state(snap: dict, context: dict) -> tuple[str, str, str, str]:
    """(STATUS, ESTOP, REmSA, kind) as the rig loop sends them at this snapshot."""
    phase, reason = snap.get("phase", "running"), snap.get("reason") or ""
    estop = "RECEIVED" if reason == "estop" else "clear"
    if phase == "running":
        return "running", estop, "on", "running"
    kind = stop_kind(reason)
    if phase == "stopping":
        ramp = context.get("ramp_ticks", 200)
        in_ramp = snap.get("stop_tick") is None or snap["tick"] - snap["stop_tick"] <= ramp
        return ("stopping", estop, "on") + ("stopping",) if in_ramp else ("safe" if kind == "completed" else "fault", estop, "off", kind)
    return ("safe" if kind == "completed" else "fault"), estop, "off", kind


def context_html(snap: dict, context: dict, live: bool, dropped: int) -> str:
    sc = context.get("scenario") or {}
    status, estop, remsa, _ = _phase_state(snap, context)
    total = context.get("ticks_total") or 0
    Ts = context.get("Ts_s", 2.5e-4)
    done = min(1.0, (snap.get("tick", 0) + 1) / total) if total and snap.get("phase") == "running" else (1.0 if total else 0)
    if snap.get("phase") != "running" and total:
        done = min(1.0, (snap.get("stop_tick") or snap.get("tick", 0)) / total)
    over = snap.get("phase") == "done"
    if live:
        rec = "■ saved" if over else "<span style='color:#D55E00'>● REC</span>"
        rec += f" {html.escape(Path(context.get('log', '')).name)}"
    else:
        rec = f"▶ REPLAY of {html.escape(Path(context.get('log', '')).name)}"
    chips = [
        f"scenario <b>road {sc.get('road_class', '?')}, {_fmt(sc.get('speed_kmh'), 'g')} km/h, {sc.get('road_convention', '?')}, "
        f"{_fmt(sc.get('duration_s'), 'g')} s, seed {sc.get('seed', '?')}</b>",
        f"tuning <b>{html.escape(str(context.get('tuning_digest', '–')))}</b> ({context.get('compensation', '?')})",
        f"c_em <b>{_fmt(sc.get('c_em_N_s_m'), 'g')} N·s/m</b>",
        f"progress <b>{_fmt(math.floor(2 * snap.get('time_s', 0.0)) / 2, '.1f')} / {_fmt(total * Ts, '.1f')} s</b>"
        f"<span class='bar'><i style='width:{100 * done:.0f}%'></i></span> {100 * done:.0f} %",
        f"STATUS <b>{status}</b>",
        f"ESTOP <b style='color:{'#c00' if estop != 'clear' else 'inherit'}'>{estop}</b>",
        f"REmSA <b>{remsa}</b>",
        f"<b>{rec}</b>",
        f"missed ticks <b>{_fmt(snap.get('missed_pct'), '.2f')} %</b> ({snap.get('missed', 0)})"
        + ("" if context.get("clock") == "wall" else " (lockstep: no deadlines)"),
        f"clock <b>{context.get('clock', '?')}</b>" + (f" · monitor drops {dropped}" if dropped else ""),
    ]
    return "<div class='rt chips'>" + "".join(f"<span class='chip'>{c}</span>" for c in chips) + "</div>"


def figures_html(snap: dict, t_cursor: float | None = None) -> str:
    """The numeric readouts (the 'figures' Div; the tests read its tick)."""
    t = snap.get("time_s") if t_cursor is None else t_cursor
    err = snap.get("theta_meas_deg", math.nan) - snap.get("theta_ref_deg", math.nan)
    cells = [
        ("time", f"{_fmt(t, '.2f', 's')} · tick <b>{int(snap.get('tick', 0))}</b>"),
        ("θ measured / θ_ref", f"{_fmt(snap.get('theta_meas_deg'), '+.3f')} / {_fmt(snap.get('theta_ref_deg'), '+.3f')} deg"),
        ("tracking error now / RMS", f"{_fmt(err, '+.3f')} / {_fmt(snap.get('rms_error_deg'), '.3f')} deg"),
        ("running fit g (eq 17)", f"{_fmt(snap.get('fit_ratio_pct'), '.2f', '%')}"),
        ("i_in now / PID i_cmd", f"{_fmt(snap.get('i_in_A'), '+.1f')} / {_fmt(snap.get('i_cmd_A'), '+.1f')} A"),
        ("i_in RMS / peak |i_in|", f"{_fmt(snap.get('rms_current_A'), '.2f')} / {_fmt(snap.get('peak_current_A'), '.2f')} A"),
        ("PID beyond ±i_sat", f"{_fmt(snap.get('saturated_pct'), '.2f', '%')}"),
        (
            "force now / peak |F|",
            f"{_fmt(snap.get('force_N') if 'force_N' in snap else math.nan, '+.0f')} / {_fmt(snap.get('peak_force_N'), '.0f')} N",
        ),
        ("p_A / p_B", f"{_fmt(snap.get('p_a_bar'), '.2f')} / {_fmt(snap.get('p_b_bar'), '.2f')} bar"),
    ]
    return "<div class='rt ro'>" + "".join(f"<div>{k}<br><span class='v'>{v}</span></div>" for k, v in cells) + "</div>"


def summary_html(snap: dict, context: dict, dropped: int, live: bool = True) -> str:
    """The end-of-run summary (replaces Bokeh's lost-connection notice: the monitor ends with the run)."""
    kind, text = banner(snap, context.get("Ts_s", 2.5e-4))
    ss = snap.get("safe_stop") or {}
    rest = ss.get("at_rest") or {}
    if rest:
        at_rest = (
            f"plant at rest {_fmt(rest.get('after_s'), '.2f', 's')} after the ramp began, "
            f"lever at {_fmt(rest.get('lever_angle_deg'), '+.2f', 'deg')}"
            if rest.get("reached")
            else f"NOT at rest when the log closed ({rest.get('why')}), lever {_fmt(rest.get('lever_speed_deg_s'), '.1f', 'deg/s')}"
        ) + f" — {html.escape(rest.get('criterion', ''))}"
    else:
        at_rest = "–"
    ramp = (
        f"current ramped from {_fmt(ss.get('ramp_from_A'), '+.2f', 'A')} to 0 over {ss.get('ramp_ticks', '–')} ticks, REmSA off"
        if ss.get("ok", True)
        else f"SAFE STOP INCOMPLETE: {ss.get('failed_sends')} frames not sent"
    )
    log = Path(context.get("log", "run.blf"))
    rows = [
        ("outcome", text),
        (
            "run",
            f"{_fmt((snap.get('stop_tick') or snap.get('tick', 0)) * context.get('Ts_s', 2.5e-4), '.2f', 's')} "
            f"({int(snap.get('stop_tick') or snap.get('tick') or 0)} ticks); g = {_fmt(snap.get('fit_ratio_pct'), '.2f', '%')}",
        ),
        (
            "current",
            f"RMS {_fmt(snap.get('rms_current_A'), '.2f', 'A')}, peak |i_in| {_fmt(snap.get('peak_current_A'), '.2f', 'A')} at "
            f"t = {_fmt(snap.get('peak_current_t_s'), '.3f', 's')}; PID beyond ±{_fmt(context.get('i_sat_A'), 'g', 'A')} "
            f"{_fmt(snap.get('saturated_pct'), '.2f', '%')} of the ticks",
        ),
        ("tracking", f"RMS error {_fmt(snap.get('rms_error_deg'), '.3f', 'deg')}, peak {_fmt(snap.get('peak_error_deg'), '.3f', 'deg')}"),
        ("timing", f"missed ticks {snap.get('missed', 0)} ({_fmt(snap.get('missed_pct'), '.2f', '%')}); monitor drops {dropped}"),
        ("safe stop", f"{ramp}; {at_rest}"),
        ("files", html.escape(f"{log}, {log.with_suffix('.csv').name}, {log.with_suffix('.events.json').name}")),
    ]
    body = "".join(f"<tr><td><b>{k}</b></td><td>{v}</td></tr>" for k, v in rows)
    colour = {"completed": "#2b8a3e", "operator": "#e67700", "fault": "#c92a2a"}[kind]
    return (
        f"<div class='rt sum' style='border:3px solid {colour};border-radius:6px;padding:6px 12px;background:#fff'>"
        "<div style='font-size:13pt;font-weight:700;margin-bottom:4px'>"
        + ("End of run — the monitor closes with the run; this page keeps its last view" if live else "End of the logged run (replay)")
        + f"</div><table>{body}</table></div>"
    )


_BADGE_BOX = {"padding": "3px 10px", "border-radius": "6px", "height": "44px", "box-sizing": "border-box"}


def _css(styles: dict) -> str:
    return ";".join(f"{k}:{v}" for k, v in styles.items())


def banner_style(kind: str) -> dict:
    if kind == "fault":
        return {"background": "#c92a2a", "color": "white", "font-size": "15pt", "padding": "8px 14px", "border-radius": "6px"}
    if kind == "operator":
        return {
            "background": "#ffd8a8",
            "color": "#5c2b00",
            "font-size": "14pt",
            "padding": "8px 14px",
            "border-radius": "6px",
            "border": "2px solid #e67700",
        }
    return {
        "background": "#d3f9d8",
        "color": "#1b4332",
        "font-size": "14pt",
        "padding": "8px 14px",
        "border-radius": "6px",
        "border": "2px solid #2b8a3e",
    }


def make_document(
    doc, history: History, title: str, live: bool, link=None, player: dict | None = None, loop_pid: int | None = None
) -> None:
    from bokeh.events import DocumentReady
    from bokeh.layouts import column, gridplot, row
    from bokeh.models import ColumnDataSource, CrosshairTool, CustomJS, DataRange1d, HoverTool, InlineStyleSheet, Range1d, RangeTool
    from bokeh.models.annotations import Span, Title  # bokeh.models re-exports them, but not to the type checker
    from bokeh.models.widgets import Button, Div, Select, Slider  # (same)
    from bokeh.plotting import figure

    ctx = history.context
    src = ColumnDataSource({c: [] for c in BIN_COLUMNS})
    xr = DataRange1d(follow="end", follow_interval=WINDOW_S, range_padding=0) if live else DataRange1d(range_padding=0)
    cross = Span(dimension="height", line_dash="dotted", line_color="#444")
    cursor_spans: list[Span] = []

    def fig(title_text: str, y_label: str, tips: list[tuple[str, str]], y_range=None):
        f = figure(
            title=title_text,
            height=PLOT_HEIGHT,
            sizing_mode="stretch_width",
            x_range=xr,
            y_range=y_range or DataRange1d(range_padding=0.08),
            x_axis_label="time [s]",
            y_axis_label=y_label,
            tools="xpan,xwheel_zoom,box_zoom,reset,save",
            toolbar_location="right",
        )
        assert isinstance(f.title, Title)  # figure(title=text) makes a Title
        f.title.text_font_size = "11pt"
        f.min_border_left = 56
        f.toolbar.logo = None
        if not live:  # cursors with values (each costs a redraw per mouse move: the replay only)
            f.add_tools(CrosshairTool(overlay=cross))
            probe = f.line("t", tips[0][1].split("{")[0].strip("@"), source=src, alpha=0)
            f.add_tools(HoverTool(renderers=[probe], mode="vline", tooltips=[("t", "@t{0.000} s"), *tips]))
            sp = Span(location=0, dimension="height", line_color="black", line_width=1.5)
            f.add_layout(sp)
            cursor_spans.append(sp)
        return f

    def band(f, p: str, colour: str, label: str, outline: str | None = None):
        """The bin's min..max as a filled band; ``outline``: a dash for the band's edges instead of a fill."""
        if outline is None:
            f.varea("t", f"{p}_lo", f"{p}_hi", source=src, fill_color=colour, fill_alpha=0.45, legend_label=label)
        for e in ("lo", "hi"):  # the edges: a thin band still shows
            f.line("t", f"{p}_{e}", source=src, color=colour, line_width=1.3, line_dash=outline or "solid", legend_label=label)

    spans: dict[str, list] = {}

    def limit(f, name: str, colour: str, dash: str = "dotted", width: float = 2.0) -> None:
        """A limit line, placed (and shown) by ``apply_limits`` once the run's context is known."""
        sp = Span(location=0.0, dimension="width", line_color=colour, line_dash=dash, line_width=width, visible=False)
        f.add_layout(sp)
        spans.setdefault(name, []).append(sp)

    def key(f, colour: str, dash: str, label: str) -> None:
        """A legend entry for limit lines (Spans have none): an empty line glyph of their style."""
        f.line([], [], color=colour, line_dash=dash, line_width=2, legend_label=label)

    def minmax(p: str, unit: str) -> str:
        return f"@{p}_lo{{0.000}} .. @{p}_hi{{0.000}} {unit}"

    f_ang = fig(
        "Lever angle (25 ms min..max)",
        "angle [deg]",
        [("θ", minmax("th", "deg")), ("θ_ref", minmax("ref", "deg"))],
        Range1d(start=-9, end=9),
    )
    band(f_ang, "th", C["red"], "θ measured")
    band(f_ang, "ref", C["blue"], "θ_ref (reference)", outline="dashed")
    limit(f_ang, "ang+", "black")
    limit(f_ang, "ang-", "black")
    key(f_ang, "black", "dotted", "watchdog angle limit")
    f_err = fig("Tracking error θ − θ_ref", "error [deg]", [("θ − θ_ref", minmax("err", "deg"))])
    band(f_err, "err", C["purple"], "θ − θ_ref")
    f_err.add_layout(Span(location=0.0, dimension="width", line_color=C["grey"], line_width=1))
    f_cur = fig(
        "Input-motor current (25 ms min..max)",
        "current [A]",
        [("i_in", minmax("iin", "A")), ("PID i_cmd", minmax("icmd", "A"))],
        Range1d(start=-80, end=80),
    )
    band(f_cur, "iin", C["green"], "applied i_in")
    band(f_cur, "icmd", C["orange"], "PID command i_cmd", outline="dashed")
    for n in ("isat+", "isat-"):
        limit(f_cur, n, C["red"], "dashed")
    for n in ("ipk+", "ipk-"):
        limit(f_cur, n, C["grey"], "dotdash")
    key(f_cur, C["red"], "dashed", "±i_sat")
    key(f_cur, C["grey"], "dotdash", "peak budget")
    f_frc = fig("Load-cell force F", "force [N]", [("F", minmax("f", "N"))])
    band(f_frc, "f", C["sky"], "load-cell force F")
    f_frc.add_layout(Span(location=0.0, dimension="width", line_color=C["grey"], line_width=1))
    f_prs = fig("Line pressures", "pressure [bar]", [("p_A", minmax("pa", "bar")), ("p_B", minmax("pb", "bar"))])
    band(f_prs, "pa", C["blue"], "p_A")
    band(f_prs, "pb", C["orange"], "p_B", outline="dashed")
    limit(f_prs, "pmax", C["red"])
    limit(f_prs, "pmin", C["sky"])
    applied: dict[str, Any] = {"ctx": None}

    def apply_limits(c: dict) -> None:
        """The run's limits into the titles, lines and ranges (the page may open before the run describes itself)."""
        if applied["ctx"] is c or not c:
            return
        applied["ctx"] = c
        ang = float(c.get("angle_limit_deg", 8.0))
        i_sat, i_pk = float(c.get("i_sat_A", math.nan)), float(c.get("peak_budget_A", math.nan))
        p_lo, p_hi = float(c.get("pressure_min_bar", math.nan)), float(c.get("pressure_max_bar", math.nan))
        for name, v in (
            ("ang+", ang),
            ("ang-", -ang),
            ("isat+", i_sat),
            ("isat-", -i_sat),
            ("ipk+", i_pk),
            ("ipk-", -i_pk),
            ("pmax", p_hi),
            ("pmin", p_lo),
        ):
            for sp in spans.get(name, []):
                sp.location, sp.visible = (v, True) if math.isfinite(v) else (0.0, False)
        f_ang.title.text = f"Lever angle (25 ms min..max); watchdog limit ±{ang:g}°"
        if isinstance(f_ang.y_range, Range1d):
            f_ang.y_range.start, f_ang.y_range.end = -1.12 * ang, 1.12 * ang
        top = 1.15 * max(v for v in (i_sat, i_pk, 1.0) if math.isfinite(v))
        f_cur.y_range.start, f_cur.y_range.end = -top, top
        f_cur.title.text = f"Current (25 ms min..max); ±i_sat {i_sat:g} A, peak budget ±{i_pk:.0f} A"
        f_prs.title.text = f"Line pressures; limits {p_lo:g} / {p_hi:g} bar (lines when in view)"

    apply_limits(ctx)
    plots = (f_ang, f_cur, f_err, f_frc, f_prs)
    for f in plots:
        f.legend.location = "top_left"
        f.legend.orientation = "horizontal"
        f.legend.background_fill_alpha = 0.75
        f.legend.label_text_font_size = "8.5pt"
        f.legend.click_policy = "hide"
        f.legend.spacing = 4
        f.legend.padding = 2
        f.legend.margin = 4
        f.legend.glyph_width = 26

    sheet: list = [InlineStyleSheet(css=_CSS)]  # each Div renders in its own shadow root
    topstyle = {
        "position": "sticky",
        "top": "0",
        "z-index": "50",
        "background": "white",
        "border-bottom": "1px solid #ccc",
        "padding": "2px 0",
    }
    head = Div(
        text=f"<div class='rt' style='font-size:13pt;font-weight:700'>remsa-tune {'live monitor' if live else 'replay'}</div>"
        "<div class='rt' style='font-size:9pt;color:#555;max-width:260px;overflow:hidden;text-overflow:ellipsis'>"
        f"{html.escape(title)}</div>"
        "",
        width=240,
        name="title",
        stylesheets=sheet,
    )
    state_box_styles = {"font-size": "11.5pt", "line-height": "1.15", "overflow": "hidden"}
    stop = Button(
        label="■ STOP (safe stop)" if live else "■ STOP (end the replay)", button_type="danger", name="stop", width=190, height=44
    )

    def readout(name: str, height: int | None, styles: dict | None = None, ack_js: str = "", initial: str = "", **kw) -> tuple[Any, Any]:
        """(text, box): ``text`` a Div outside the layout that the server sets (its text and
        visible; the tests read it by ``name``), ``box`` the Div on the page that shows it (see
        _SHOW_JS). ``height`` None: the box takes its content's height (a banner)."""
        box = Div(text=initial, name=f"{name}_box", sizing_mode="stretch_width", height=height, styles=styles or {}, stylesheets=sheet)
        box.update(**kw)
        text = Div(text=initial, name=name, visible=height is not None)
        show = CustomJS(args={"box": box, "text": text, "ack": ack}, code=_SHOW_JS + ack_js)
        text.js_on_change("text", show)
        text.js_on_change("visible", show)
        doc.js_on_event(DocumentReady, CustomJS(args={"box": box, "text": text}, code=_SHOW_JS))
        box.tags = [text]  # (in the document through the box)
        return text, box

    ack = Div(text="", name="ack")  # outside the layout too: any change to a Div on the page re-lays it out
    waiting = f"<div style='{_css({'background': '#ddd', **_BADGE_BOX})}'>waiting for the rig loop…</div>"
    state, state_box = readout("watchdog_state", 44, state_box_styles, initial=waiting, min_width=200)
    ban, ban_box = readout("banner", None)
    context_div, context_box = readout("context", 62)
    # flow control: the browser acknowledges each update once it has drawn it (the next animation
    # frame); the server sends the next only then, so a slow browser gets fewer, current updates
    # instead of a growing backlog (the stalls of seconds a push at a fixed rate gives)
    figures, figures_box = readout("figures", 88, {"padding": "2px 4px"}, _ACK_JS)
    warn = Div(
        text="",
        name="rt_warning",
        visible=False,
        sizing_mode="stretch_width",
        styles={"background": "#fff3bf", "border": "2px solid #f08c00", "padding": "6px", "font-size": "11pt"},
    )
    summary = Div(text="", name="summary", visible=False, sizing_mode="stretch_width", stylesheets=sheet)
    summary.js_on_change("visible", CustomJS(code=_HIDE_NOTICES))
    seen: dict[str, Any] = {"seq": 0, "bins": 0, "text": {}, "acked": True, "sent": 0.0, "connected": False, "next_stream": 0.0}

    def on_ack(_attr, _old, _new) -> None:
        now = time.monotonic()
        seen["acked"] = True
        if seen.get("streamed"):  # the plots take the browser this long: at most a third of its time on them
            seen["next_stream"] = now + min(2 * (now - seen["sent"]), PLOT_WAIT_MAX_S)
        # the next update as soon as the period allows (not at the poll's next turn: that quantised
        # the rate to 12.5, 8.3, 6.2 Hz... whenever the browser took a little longer than a period)
        doc.add_timeout_callback(lambda: seen["update"](), max(0.0, seen["sent"] + PAGE_PERIOD_MS / 1e3 - now) * 1e3)

    ack.on_change("tags", on_ack)

    def on_stop() -> None:
        if link is not None:
            link.stop_event.set()
        stop.label = "Stop requested…"
        stop.disabled = True

    stop.on_click(on_stop)

    def set_text(div, text: str) -> None:
        if seen["text"].get(div.name) != text:  # (the summary is a Div on the page: each change costs the browser a re-layout)
            seen["text"][div.name] = text
            div.text = text

    def show_figures() -> None:
        """The readouts, numbered: every update changes them, so the browser acknowledges every update."""
        seen["sends"] = seen.get("sends", 0) + 1
        figures.text = f"{seen.get('figures', '')}<!-- update {seen['sends']} -->"

    def render(snap: dict, t_cursor: float | None = None) -> None:
        ctx = history.context
        apply_limits(ctx)
        if snap.get("phase", "running") != "running":  # the banner first: it goes out ahead of the rest
            bkind, text = banner(snap, ctx.get("Ts_s", 2.5e-4))
            ss = (snap.get("safe_stop") or {}).get("at_rest")
            if snap.get("phase") == "stopping":
                text += " &nbsp;·&nbsp; safe stop under way, recording until the plant is at rest"
            elif ss:
                rest = "at rest after " + _fmt(ss.get("after_s"), ".2f", "s") if ss.get("reached") else f"not at rest: {ss.get('why')}"
                text += f" &nbsp;·&nbsp; plant {rest}"
            set_text(ban, f"<div style='{_css(banner_style(bkind))}'>{text}</div>")
            ban.visible = True
        elif not live:
            ban.visible = False
        st = snap.get("watchdog_state", "")
        status, _, _, kind = _phase_state(snap, ctx)
        warned = kind == "running" and ":" in st  # the watchdog counts something on its way to a stop
        colour = "#ffe08a" if warned else BADGE.get(kind, "#ddd")
        badge = {"background": colour, "color": "white" if kind == "fault" else "black", **_BADGE_BOX}
        set_text(state, f"<div style='{_css(badge)}'>watchdog: <b>{html.escape(st)}</b></div>")
        set_text(context_div, context_html(snap, ctx, live, link.dropped if link is not None else 0))
        seen["figures"] = figures_html(snap, t_cursor)
        show_figures()
        if snap.get("phase", "running") != "running" and live and not seen.get("freed"):
            seen["freed"] = True  # after the stop the lever may travel beyond the limit: show where it goes
            f_ang.y_range = DataRange1d(range_padding=0.08)
        if snap.get("phase") == "done":
            set_text(summary, summary_html(snap, ctx, link.dropped if link is not None else 0, live))
            summary.visible = True
            stop.disabled = live or stop.disabled
        elif not live:
            summary.visible = False

    if live:

        def check_rt() -> None:
            """The real-time warning, once the run has described itself (the page may open first)."""
            if seen.get("rt_ctx") is history.context:
                return
            seen["rt_ctx"] = history.context
            w = rt_warning(history.context, loop_pid)
            if w and not warn.visible:
                warn.text, warn.visible = w, True
                print(f"remsa-tune: warning: {w[2:]}", file=sys.stderr, flush=True)

        check_rt()

        def update() -> None:
            now = time.monotonic()
            check_rt()
            n = history.n_bins
            snap = history.latest
            urgent = snap is not None and snap.get("phase", "running") != seen.get("phase", "running")
            if not seen["acked"] and now - seen["sent"] < ACK_TIMEOUT_S and not urgent:
                return  # the browser has not drawn the last update: no backlog, it gets the newest next
            if now - seen["sent"] < PAGE_PERIOD_MS / 1e3 - 1e-3 and not urgent:
                return
            if urgent:  # a stop: the banner goes out at once, ahead of any plot
                seen["phase"] = snap["phase"] if snap is not None else None
                seen["next_stream"] = max(seen["next_stream"], now + 0.3)
            stream = n > seen["bins"] and now >= seen["next_stream"]
            new = snap is not None and snap["seq"] != seen["seq"]
            if not (stream or new):
                return  # (an update must change the readouts, or no acknowledgement comes)
            seen["acked"], seen["sent"], seen["streamed"] = False, now, False
            if stream:
                a = max(seen["bins"], n - ROLLOVER_BINS)
                src.stream(history.bins_slice(a, n), rollover=ROLLOVER_BINS)
                seen["bins"], seen["streamed"] = n, True
            if new:
                assert snap is not None
                seen["seq"] = snap["seq"]
                render(snap)
            else:
                show_figures()

        seen["update"] = update
        doc.add_periodic_callback(update, POLL_MS)
        controls: list = []
        overview = None
    else:
        src.data = history.bins_slice(0, history.n_bins)
        t_end = max(history.bins["t"][-1] if history.n_bins else 0.0, history.latest["t_view"] if history.latest else 0.0)
        t_start = history.bins["t0"][0] if history.n_bins else 0.0
        cur = {"t": t_start, "playing": True, "last": time.monotonic(), "speed": float((player or {}).get("speed", 1.0))}
        play = Button(label="❚❚ Pause", name="play", width=90, height=44)
        speed = Select(value=f"{cur['speed']:g}", options=SPEEDS, name="speed", width=70, title="speed ×")
        seek = Slider(
            start=t_start,
            end=max(t_end, t_start + 1e-3),
            value=t_start,
            step=0.025,
            title="seek [s]",
            name="seek",
            sizing_mode="stretch_width",
            min_width=160,
        )
        export = Button(label="⤓ CSV of window", name="export", width=130, height=44)
        export.js_on_click(CustomJS(args={"src": src, "xr": xr}, code=_EXPORT_JS))
        controls = [play, speed, seek, export]
        overview = figure(
            title="Whole run (drag the box to choose the window; its range is what the plots show)",
            height=130,
            sizing_mode="stretch_width",
            x_axis_label="time [s]",
            y_axis_label="i_in [A]",
            tools="",
            toolbar_location=None,
        )
        overview.varea("t", "iin_lo", "iin_hi", source=src, fill_color=C["green"], fill_alpha=0.6)
        limit(overview, "isat+", C["red"], "dashed", 1.0)
        limit(overview, "isat-", C["red"], "dashed", 1.0)
        apply_limits(dict(ctx))
        ov_cursor = Span(location=t_start, dimension="height", line_color="black", line_width=1.5)
        overview.add_layout(ov_cursor)
        cursor_spans.append(ov_cursor)
        rt = RangeTool(x_range=xr)
        overview.add_tools(rt)
        assert isinstance(overview.title, Title)
        overview.title.text_font_size = "10pt"
        xr.start, xr.end = t_start, min(t_end, t_start + WINDOW_S)
        if player is not None:
            player["sessions"] = player.get("sessions", 0) + 1
        seen["acked"] = False

        def toggle() -> None:
            if cur["t"] >= t_end:  # at the end, Play starts again
                cur["t"] = t_start
            cur["playing"] = not cur["playing"]
            cur["last"] = time.monotonic()
            play.label = "❚❚ Pause" if cur["playing"] else "▶ Play"

        play.on_click(toggle)
        speed.on_change("value", lambda _a, _o, new: cur.update(speed=float(new)))

        def on_seek(_attr, _old, new) -> None:
            cur["t"] = min(max(float(new), t_start), t_end)
            cur["last"] = time.monotonic()
            xr.start, xr.end = cur["t"] - WINDOW_S / 2, cur["t"] + WINDOW_S / 2
            show(moved=True)

        seek.on_change("value_throttled", on_seek)

        def show(moved: bool = False) -> None:
            t = cur["t"]
            now = time.monotonic()
            if moved or now >= seen["next_stream"]:  # the cursors redraw every plot: at most a third of the browser's time
                for sp in cursor_spans:
                    sp.location = t
                seek.value = t
                seen["streamed"] = True
            snap = history.at_time(t)
            if snap is not None:
                render(snap, t)
            if player is not None:
                player["played"] = max(player.get("played", 0), snap["seq"] if snap else 0)
                if t >= t_end:
                    player["ended"] = True

        def update() -> None:
            now = time.monotonic()
            if not seen["connected"]:  # the cursor starts when the browser has drawn the page
                cur["last"] = now
                if seen["acked"]:
                    seen["connected"] = True
                else:
                    if now - seen.get("polled", 0.0) >= PAGE_PERIOD_MS / 1e3:  # a change each time: the browser acks the first it gets
                        seen["polls"], seen["polled"] = seen.get("polls", 0) + 1, now
                        first = figures_html(history.snaps[0], t_start) if history.snaps else ""
                        figures.text = f"{first}<!-- waiting for the browser {seen['polls']} -->"
                    return
            if not seen["acked"] and now - seen["sent"] < ACK_TIMEOUT_S or now - seen["sent"] < PAGE_PERIOD_MS / 1e3 - 1e-3:
                return  # flow control, as live (the cursor's time still advances)
            seen["acked"], seen["sent"], seen["streamed"] = False, now, False
            if cur["playing"]:
                cur["t"] = min(t_end, cur["t"] + (now - cur["last"]) * cur["speed"])
                if cur["t"] - WINDOW_S > xr.start or cur["t"] > xr.end:  # type: ignore[operator]
                    xr.start, xr.end = max(t_start, cur["t"] - WINDOW_S * 0.8), max(t_start, cur["t"] - WINDOW_S * 0.8) + WINDOW_S
                if cur["t"] >= t_end:
                    cur["playing"] = False
                    play.label = "▶ Play"
            cur["last"] = now
            show()

        seen["update"] = update
        doc.add_periodic_callback(update, POLL_MS)

    top = row(head, state_box, stop, sizing_mode="stretch_width", styles=topstyle)
    grid = gridplot([[f_ang, f_cur], [f_err, f_frc], [f_prs, None]], sizing_mode="stretch_width", toolbar_location=None, merge_tools=False)
    body = [top, ban_box, context_box, warn, summary, figures_box]
    if controls:  # the replay's transport: below the bar, so Stop keeps its place at 1024 px
        body.insert(1, row(*controls, sizing_mode="stretch_width"))
    if overview is not None:
        body.append(overview)
    doc.title = f"remsa-tune {'monitor' if live else 'replay'} — {title}"
    doc.add_root(column(*body, grid, sizing_mode="stretch_width", styles={"padding": "0 6px"}))


def _start_server(app, port: int, conn):
    from bokeh.server.server import Server
    from tornado.ioloop import IOLoop

    loop = IOLoop()
    origins = [f"127.0.0.1:{port}", f"localhost:{port}"]
    try:
        server = Server({"/": app}, io_loop=loop, address="127.0.0.1", port=port, allow_websocket_origin=origins)
        server.start()
    except Exception as exc:  # noqa: BLE001 - reported to the parent as one line
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return None
    return loop


def _quiet() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C belongs to the rig loop, which stops us
    os.environ["BOKEH_RESOURCES"] = "server"  # BokehJS from this server's /static, never a CDN
    import logging

    logging.getLogger("bokeh").setLevel(logging.ERROR)  # a tab closing mid-send is not news
    logging.getLogger("tornado.access").setLevel(logging.WARNING)


def serve(link, port: int, title: str, live: bool, conn) -> None:
    """The monitor process's main: serve until terminated; report ("ok", url) or ("error", text) on conn."""
    _quiet()
    from bokeh.application import Application
    from bokeh.application.handlers.function import FunctionHandler
    from tornado.ioloop import PeriodicCallback

    history = History()
    parent = os.getppid()
    app = Application(FunctionHandler(lambda doc: make_document(doc, history, title, live, link=link, loop_pid=parent)))
    loop = _start_server(app, port, conn)
    if loop is None:
        return
    seen_ctx = {"seq": 0}

    def tick() -> None:
        seq = link.context_seq  # the loop described its run
        if seq != seen_ctx["seq"]:
            seen_ctx["seq"] = seq
            history.set_context(link.context() or {})
        for snap in link.drain():
            history.add(snap)
        if os.getppid() != parent:  # the run died without closing us
            loop.stop()

    PeriodicCallback(tick, DRAIN_PERIOD_MS).start()
    conn.send(("ok", f"http://127.0.0.1:{port}/"))
    conn.close()
    loop.start()


def serve_replay(history: History, link, port: int, title: str, speed: float, conn) -> None:
    """The replay's server: the whole run is in ``history``; each tab plays it from its start when
    it connects. ``link``: its Stop flag ends the replay; its header counts what was played."""
    _quiet()
    from bokeh.application import Application
    from bokeh.application.handlers.function import FunctionHandler
    from tornado.ioloop import PeriodicCallback

    player: dict = {"speed": speed}
    parent = os.getppid()
    app = Application(FunctionHandler(lambda doc: make_document(doc, history, title, False, link=link, player=player)))
    loop = _start_server(app, port, conn)
    if loop is None:
        return

    def tick() -> None:
        link.report_played(player.get("played", 0), bool(player.get("ended")))
        if os.getppid() != parent:
            loop.stop()

    PeriodicCallback(tick, 50).start()
    conn.send(("ok", f"http://127.0.0.1:{port}/"))
    conn.close()
    loop.start()
