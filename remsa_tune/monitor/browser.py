"""A headless Chromium on the monitor page (selenium + the OS's chromedriver), for the tests
and the benchmark: open the page, read a model's value as the browser has it, press Stop."""

from __future__ import annotations

import shutil

_READY = "return !!(window.Bokeh && Bokeh.documents.length && Bokeh.documents[0].get_model_by_name('figures'))"


def chromium(window: str = "1280,1000"):
    """A headless Chromium with a fresh profile that talks to nobody but the page (no sync, no
    component updates, no background networking); ``quit_browser(drv)`` ends it and removes the profile."""
    import tempfile

    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    profile = tempfile.mkdtemp(prefix="remsa-chromium-")
    opts = webdriver.ChromeOptions()
    for a in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-dev-shm-usage",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--no-first-run",
        f"--user-data-dir={profile}",
        f"--window-size={window}",
    ):
        opts.add_argument(a)
    drv = webdriver.Chrome(service=Service(shutil.which("chromedriver") or "/usr/bin/chromedriver"), options=opts)
    drv.__dict__["remsa_profile"] = profile
    return drv


def quit_browser(drv) -> None:
    """End the browser and remove its profile."""
    try:
        drv.quit()
    finally:
        shutil.rmtree(getattr(drv, "remsa_profile", ""), ignore_errors=True) if getattr(drv, "remsa_profile", "") else None


_FIND = """const find = (root, text) => { for (const el of root.querySelectorAll('*')) {
  if (el.tagName === 'BUTTON' && el.textContent.includes(text)) return el;
  if (el.shadowRoot) { const f = find(el.shadowRoot, text); if (f) return f; } } return null; };"""


def button_box(drv, text: str = "STOP") -> dict | None:
    """Where the button labelled ``text`` is on the screen, and the viewport: {left, top, right,
    bottom, vw, vh, scroll_w} (None when there is no such button)."""
    return drv.execute_script(
        _FIND + "const b = find(document, arguments[0]); if (!b) return null; const r = b.getBoundingClientRect();"
        "return {left: r.left, top: r.top, right: r.right, bottom: r.bottom, vw: window.innerWidth, vh: window.innerHeight,"
        " scroll_w: document.documentElement.scrollWidth};",
        text,
    )


def click(drv, text: str) -> None:
    drv.execute_script(
        _FIND + "const b = find(document, arguments[0]); if (!b) throw new Error('no button ' + arguments[0]); b.click();", text
    )


def source_column(drv, column: str) -> list:
    """A column of the first data source in the browser's document that has it."""
    return drv.execute_script(
        "for (const m of Bokeh.documents[0].all_models) { if (m.data && m.data[arguments[0]]) return Array.from(m.data[arguments[0]]); }"
        " return null;",
        column,
    )


def set_model(drv, name: str, attr: str, value) -> None:
    """Set a named model's attribute as the user's widget would (it syncs to the server)."""
    drv.execute_script("Bokeh.documents[0].get_model_by_name(arguments[0])[arguments[1]] = arguments[2];", name, attr, value)


def watch_banner(drv, word: str = "FAULT") -> None:
    """Record (window.remsa_banner_ms, epoch ms) when the banner first shows ``word`` on the page (its
    model, and the box that shows it: ``server._SHOW_JS``); polled every 20 ms."""
    drv.execute_script(
        "window.remsa_banner_ms = null; const w = arguments[0];"
        "const poll = () => { const d = Bokeh.documents[0], m = d.get_model_by_name('banner'), b = d.get_model_by_name('banner_box');"
        " const v = b ? Bokeh.index.find_one(b) : null, shown = v && v.markup_el ? v.markup_el.textContent : '';"
        " if (m && m.visible && m.text.includes(w) && shown.includes(w)) {"
        " window.remsa_banner_ms = Date.now(); window.remsa_banner_text = m.text; return; }"
        " setTimeout(poll, 20); }; poll();",
        word,
    )


def notices_hidden(drv) -> bool:
    """Bokeh's own notices (its "connection lost" box) are hidden, or there are none."""
    return drv.execute_script(
        "for (const el of document.body.children) { if (el.shadowRoot && el.shadowRoot.querySelector('.entries')"
        " && el.style.display !== 'none' && el.shadowRoot.querySelector('.entries').children.length) return false; } return true;"
    )


def open_page(drv, url: str, timeout_s: float = 30.0) -> None:
    """Load the page and wait until BokehJS has built the document from the server."""
    from selenium.webdriver.support.ui import WebDriverWait

    drv.get(url)
    WebDriverWait(drv, timeout_s).until(lambda d: d.execute_script(_READY))


def model_value(drv, name: str, attr: str = "text"):
    """A named model's attribute in the browser's copy of the document (None when absent)."""
    return drv.execute_script("const m = Bokeh.documents[0].get_model_by_name(arguments[0]);return m ? m[arguments[1]] : null;", name, attr)


def rows_plotted(drv) -> int:
    """Bins (rows) in the browser's copy of the plots' data source."""
    return drv.execute_script(
        "const d = Bokeh.documents[0];"
        " for (const m of d.all_models) {if (m.data && m.data.t && m.data.iin_hi) return m.data.t.length; } return 0;"
    )


def page_rate_hz(drv, seconds: float = 2.0, wait_s: float = 30.0) -> float:
    """How often the browser's copy of the status line changes, per second, counted from its
    first change (so the time before the run starts publishing does not count)."""
    script = """const done = arguments[arguments.length - 1], secs = arguments[0], wait = arguments[1];
      const text = () => { const m = Bokeh.documents[0].get_model_by_name('figures'); return m ? m.text : null; };
      const first = text(), t_start = performance.now(); let t0 = null, last = first, n = 0;
      const poll = () => { const v = text(), now = performance.now();
        if (v !== last) { last = v; if (t0 === null) t0 = now; else n++; }
        if (t0 === null && now - t_start > wait * 1000) return done(0);
        if (t0 === null || now - t0 < secs * 1000) setTimeout(poll, 5); else done(n / secs); };
      poll();"""
    drv.set_script_timeout(seconds + wait_s + 10)
    return drv.execute_async_script(script, seconds, wait_s)


def press_stop(drv) -> None:
    """Click the Stop button as a user would (it lives in a shadow root)."""
    click(drv, "STOP")
