"""A headless Chromium on the monitor page (selenium + the OS's chromedriver), for the tests
and the benchmark: open the page, read a model's value as the browser has it, press Stop."""

from __future__ import annotations

import shutil

_READY = "return !!(window.Bokeh && Bokeh.documents.length && Bokeh.documents[0].get_model_by_name('figures'))"


def chromium(window: str = "1280,1000"):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", f"--window-size={window}"):
        opts.add_argument(a)
    return webdriver.Chrome(service=Service(shutil.which("chromedriver") or "/usr/bin/chromedriver"), options=opts)


def open_page(drv, url: str, timeout_s: float = 30.0) -> None:
    """Load the page and wait until BokehJS has built the document from the server."""
    from selenium.webdriver.support.ui import WebDriverWait

    drv.get(url)
    WebDriverWait(drv, timeout_s).until(lambda d: d.execute_script(_READY))


def model_value(drv, name: str, attr: str = "text"):
    """A named model's attribute in the browser's copy of the document (None when absent)."""
    return drv.execute_script("const m = Bokeh.documents[0].get_model_by_name(arguments[0]);return m ? m[arguments[1]] : null;", name, attr)


def rows_plotted(drv) -> int:
    """Rows in the browser's copy of the plots' data source."""
    return drv.execute_script(
        "const d = Bokeh.documents[0]; for (const m of d.all_models) {if (m.data && m.data.time_s) return m.data.time_s.length; } return 0;"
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
    drv.execute_script(
        "const v = Bokeh.index && Object.values(Bokeh.index)[0];"
        "const find = (root) => { for (const el of root.querySelectorAll('*')) {"
        "  if (el.tagName === 'BUTTON' && el.textContent.includes('STOP')) return el;"
        "  if (el.shadowRoot) { const f = find(el.shadowRoot); if (f) return f; } } return null; };"
        "const b = find(document); if (!b) throw new Error('no Stop button'); b.click();"
    )
