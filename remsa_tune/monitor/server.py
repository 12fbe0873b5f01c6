"""The monitor page: a Bokeh server (its BokehJS served by itself, no network) on 127.0.0.1.

One reader on the server's event loop drains the :class:`~.link.MonitorLink` every 25 ms into
a 5 s history; every browser tab is its own Bokeh session that streams the new rows into its
plots 12.5 times a second. The Stop button sets the link's stop flag, which the rig loop checks
between ticks (the same safe stop as Ctrl-C).
"""

from __future__ import annotations

import collections
import math
import os
import signal
from typing import Any

WINDOW_S = 5.0
WIDTH_PX = 1200  # fixed sizes: a text update does not re-lay out the page
PAGE_PERIOD_MS = 80  # each tab updates at 12.5 Hz: >= 10 Hz with the event loop's jitter
DRAIN_PERIOD_MS = 25  # the loop publishes at 40 Hz
HISTORY = 240  # rows kept and plotted: 6 s at 40 Hz (the page shows the last 5 s)
_COLS = (
    "time_s",
    "theta_ref_deg",
    "theta_meas_deg",
    "i_cmd_A",
    "i_in_A",
    "i_lim_pos_A",
    "i_lim_neg_A",
    "p_a_bar",
    "p_b_bar",
    "p_min_bar",
    "p_max_bar",
)


class History:
    """The rows drained so far (last HISTORY), numbered, shared by every session."""

    def __init__(self, link) -> None:
        self.link = link
        self.rows: collections.deque = collections.deque(maxlen=HISTORY)
        self.seq = 0
        self.latest: dict | None = None

    def drain(self) -> None:
        for snap in self.link.drain():
            self.seq += 1
            snap["seq"] = self.seq
            self.rows.append(snap)
            self.latest = snap

    def since(self, seq: int) -> list[dict]:
        return [r for r in self.rows if r["seq"] > seq]


def _fmt(v: float, spec: str) -> str:
    return "–" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def make_document(doc, history: History, title: str, live: bool) -> None:
    from bokeh.layouts import column, row
    from bokeh.models import ColumnDataSource, DataRange1d
    from bokeh.models.annotations import Title  # bokeh.models re-exports it, but not to the type checker
    from bokeh.models.widgets import Button, Div  # (same)
    from bokeh.plotting import figure

    src = ColumnDataSource({c: [] for c in _COLS})
    xr = DataRange1d(follow="end", follow_interval=WINDOW_S, range_padding=0)

    def fig(title_text: str, y_label: str):
        f = figure(
            title=title_text,
            height=230,
            width=WIDTH_PX,
            x_range=xr,
            x_axis_label="time [s]",
            y_axis_label=y_label,
            tools="xpan,xwheel_zoom,reset,save",
            toolbar_location="right",
        )
        assert isinstance(f.title, Title)  # figure(title=text) makes a Title
        f.title.text_font_size = "13pt"
        return f

    f1 = fig("Lever angle: reference θ_ref and measured θ", "angle [deg]")
    f1.line("time_s", "theta_ref_deg", source=src, color="#1f77b4", line_width=2, legend_label="θ_ref (reference)")
    f1.line("time_s", "theta_meas_deg", source=src, color="#d62728", line_width=2, line_dash="dashed", legend_label="θ (measured)")
    f2 = fig("Input-motor current with the watchdog limit", "current [A]")
    f2.line("time_s", "i_cmd_A", source=src, color="#7f7f7f", line_width=1.5, legend_label="PID command")
    f2.line("time_s", "i_in_A", source=src, color="#2ca02c", line_width=2, legend_label="applied i_in")
    for col in ("i_lim_pos_A", "i_lim_neg_A"):
        f2.line("time_s", col, source=src, color="black", line_width=2, line_dash="dotted", legend_label="limit ±i_limit")
    f3 = fig("Line pressures with the cavitation and over-pressure limits", "pressure [bar]")
    f3.line("time_s", "p_a_bar", source=src, color="#9467bd", line_width=2, legend_label="p_A")
    f3.line("time_s", "p_b_bar", source=src, color="#ff7f0e", line_width=2, legend_label="p_B")
    f3.line("time_s", "p_max_bar", source=src, color="red", line_width=2, line_dash="dotted", legend_label="over-pressure limit")
    f3.line("time_s", "p_min_bar", source=src, color="blue", line_width=2, line_dash="dotted", legend_label="cavitation limit")
    for f in (f1, f2, f3):
        f.legend.location = "top_left"
        f.legend.orientation = "horizontal"
        f.legend.background_fill_alpha = 0.6

    head = Div(text=f"<h2 style='margin:4px 0'>remsa-tune live monitor — {title}</h2>", width=WIDTH_PX, height=40)
    state = Div(
        text="waiting for the rig loop…",
        name="watchdog_state",
        width=WIDTH_PX - 280,
        height=44,
        styles={"font-size": "16pt", "padding": "6px 12px", "border-radius": "6px", "background": "#ddd"},
    )
    figures = Div(text="", name="figures", width=WIDTH_PX, height=36, styles={"font-size": "14pt", "padding": "6px 12px"})
    stop = Button(
        label="STOP (safe stop, as Ctrl-C)" if live else "STOP (end the replay)", button_type="danger", name="stop", width=260, height=48
    )
    seen: dict[str, Any] = {"seq": 0}

    def on_stop() -> None:
        history.link.stop_event.set()
        stop.label = "Stop requested…"
        stop.disabled = True

    stop.on_click(on_stop)

    def update() -> None:
        rows = history.since(seen["seq"])
        if not rows:
            return
        seen["seq"] = rows[-1]["seq"]
        src.stream(
            {
                "time_s": [r["time_s"] for r in rows],
                "theta_ref_deg": [r["theta_ref_deg"] for r in rows],
                "theta_meas_deg": [r["theta_meas_deg"] for r in rows],
                "i_cmd_A": [r["i_cmd_A"] for r in rows],
                "i_in_A": [r["i_in_A"] for r in rows],
                "i_lim_pos_A": [r["i_limit_A"] for r in rows],
                "i_lim_neg_A": [-r["i_limit_A"] for r in rows],
                "p_a_bar": [r["p_a_bar"] for r in rows],
                "p_b_bar": [r["p_b_bar"] for r in rows],
                "p_min_bar": [r["p_min_bar"] for r in rows],
                "p_max_bar": [r["p_max_bar"] for r in rows],
            },
            rollover=HISTORY,
        )
        last = rows[-1]
        lim = {k: last[k] for k in ("i_limit_A", "p_min_bar", "p_max_bar")}
        if lim != seen.get("lim"):  # the limits in the titles (once: they do not change during a run)
            seen["lim"] = lim
            f2.title.text = f"Input-motor current; watchdog limit ±{lim['i_limit_A']:g} A"
            f3.title.text = f"Line pressures; cavitation limit {lim['p_min_bar']:g} bar, over-pressure limit {lim['p_max_bar']:g} bar"
        st = last["watchdog_state"]
        colour = (
            "#c8f0c8"
            if st.startswith("safe") or st == "running"
            else "#ffe08a"
            if st.startswith("running")
            else "#bcd7f5"
            if "safe stop done" in st
            else "#f5b5b5"
        )
        text = f"watchdog: <b>{st}</b>"
        if text != state.text:  # restyle only on a change: each change costs the browser a re-layout
            state.text = text
            assert isinstance(state.styles, dict)  # given as a dict above
            state.styles = {**state.styles, "background": colour}
        figures.text = (
            f"t = <b>{_fmt(last['time_s'], '.2f')} s</b> &nbsp; tick <b>{int(last['tick'])}</b> &nbsp; "
            f"running g = <b>{_fmt(last['fit_ratio_pct'], '.2f')} %</b> &nbsp; "
            f"missed ticks <b>{int(last['missed_ticks']) if not math.isnan(last['missed_ticks']) else 0}</b>"
            f" &nbsp; monitor drops {history.link.dropped}"
        )
        if live and not st.startswith("running"):
            stop.disabled = True  # the run is over

    doc.add_periodic_callback(update, PAGE_PERIOD_MS)
    doc.title = f"remsa-tune monitor — {title}"
    doc.add_root(column(head, row(state, stop), figures, f1, f2, f3))


def serve(link, port: int, title: str, live: bool, conn) -> None:
    """The monitor process's main: serve until terminated; report ("ok", url) or ("error", text) on conn."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C belongs to the rig loop, which stops us
    os.environ["BOKEH_RESOURCES"] = "server"  # BokehJS from this server's /static, never a CDN
    import logging

    logging.getLogger("bokeh").setLevel(logging.ERROR)  # a tab closing mid-send is not news
    logging.getLogger("tornado.access").setLevel(logging.WARNING)
    from bokeh.application import Application
    from bokeh.application.handlers.function import FunctionHandler
    from bokeh.server.server import Server
    from tornado.ioloop import IOLoop, PeriodicCallback

    history = History(link)
    app = Application(FunctionHandler(lambda doc: make_document(doc, history, title, live)))
    loop = IOLoop()
    origins = [f"127.0.0.1:{port}", f"localhost:{port}"]
    try:
        server = Server({"/": app}, io_loop=loop, address="127.0.0.1", port=port, allow_websocket_origin=origins)
        server.start()
    except Exception as exc:  # noqa: BLE001 - reported to the parent as one line
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    parent = os.getppid()

    def tick() -> None:
        history.drain()
        if os.getppid() != parent:  # the run died without closing us
            loop.stop()

    PeriodicCallback(tick, DRAIN_PERIOD_MS).start()
    conn.send(("ok", f"http://127.0.0.1:{port}/"))
    conn.close()
    loop.start()
