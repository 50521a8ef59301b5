"""The console page in a real browser: Debian's headless Chromium driven by selenium.

The sweep test saves a screenshot of the page (live traces with a guide-point step, and the
sweep's Bode plot) to docs/figures/console.png.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from guidectl.loop.recorder import read_cycle_log

from .conftest import Console

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]

CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")

if not (CHROMIUM.exists() and CHROMEDRIVER.exists()):
    pytest.skip(
        "Debian's chromium and chromium-driver are not installed "
        "(apt-get install -y chromium chromium-driver; .ci/run does it)",
        allow_module_level=True,
    )

webdriver = pytest.importorskip("selenium.webdriver")
from selenium.webdriver.chrome.service import Service  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402
from selenium.webdriver.support.ui import WebDriverWait  # noqa: E402


def chromium(width: int = 1400, height: int = 1400) -> tuple[Any, str]:
    """A headless Chromium (selenium driver) and its temporary profile directory."""
    profile = tempfile.mkdtemp(prefix="guidectl-chromium-")
    opts = webdriver.ChromeOptions()
    opts.binary_location = str(CHROMIUM)
    for flag in (
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-dev-shm-usage",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--no-first-run",
        f"--user-data-dir={profile}",
        f"--window-size={width},{height}",
    ):
        opts.add_argument(flag)
    try:
        driver = webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=opts)
    except BaseException:
        shutil.rmtree(profile, ignore_errors=True)
        raise
    driver.set_script_timeout(20)
    return driver, profile


@pytest.fixture(scope="module")
def browser(console: Console) -> Iterator[Any]:
    """Chromium with the console page open (token link), its traces moving."""
    driver, profile = chromium()
    try:
        driver.get(console.ready["url"])
        WebDriverWait(driver, 60).until(
            lambda d: (
                d.execute_script("return window.consoleLive && window.consoleLive.samples") > 0
            )
        )
        yield driver
    finally:
        driver.quit()
        shutil.rmtree(profile, ignore_errors=True)


def _live(driver: Any) -> dict[str, Any]:
    return dict(
        driver.execute_script(
            "const l = window.consoleLive;"
            "return {samples: l.samples, lastT: l.lastT, points: l.source.data.t.length,"
            " lastError: l.source.data.error[l.source.data.error.length - 1]};"
        )
    )


def test_page_loads_with_bokeh_figures(browser: Any) -> None:
    assert browser.title == "guidectl console"
    assert browser.execute_script("return typeof Bokeh") == "object"
    # Bokeh 3 draws into canvases inside shadow roots
    canvases = browser.execute_script(
        "function count(root) { let n = root.querySelectorAll('canvas').length;"
        " for (const el of root.querySelectorAll('*'))"
        "  if (el.shadowRoot) n += count(el.shadowRoot);"
        " return n; }"
        "return count(document.getElementById('plots'));"
    )
    assert canvases >= 4, "no Bokeh canvas on the page"
    figures = browser.execute_script(
        "for (const d of Bokeh.documents) { const r = d.get_model_by_name('live_layout');"
        " if (r) return r.children.length; } return -1;"
    )
    assert figures == 4
    bode = browser.execute_script(
        "return window.consoleExperiment.bode && window.consoleExperiment.bode.name"
    )
    assert bode == "bode"
    assert browser.find_element(By.ID, "conn").text == "live"
    logs = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
    assert not logs, logs


def test_traces_move(browser: Any) -> None:
    a = _live(browser)
    # over a second and a half of the loop's time (a loaded machine runs the browser late,
    # so wait for the loop time, not for the wall clock)
    WebDriverWait(browser, 15, poll_frequency=0.1).until(
        lambda d: _live(d)["lastT"] > a["lastT"] + 1.5
    )
    b = _live(browser)
    span = b["lastT"] - a["lastT"]
    assert b["samples"] - a["samples"] >= 10 * span, (a, b)  # >= 10 Hz of the loop's time
    assert b["points"] >= a["points"]
    assert isinstance(b["lastError"], float | int)
    t = float(browser.find_element(By.ID, "v-t").text)
    assert t >= a["lastT"]


def test_manual_key_changes_the_loop_mode(browser: Any, console: Console) -> None:
    try:
        browser.find_element(By.ID, "mode-manual").click()
        st = console.wait_state(lambda s: s["mode"] == "manual", timeout=5)
        t_manual = [e["t"] for e in st["events"] if e["detail"] == "auto -> manual"][0]
        WebDriverWait(browser, 5).until(lambda d: d.find_element(By.ID, "mode").text == "manual")
        assert "active" in browser.find_element(By.ID, "mode-manual").get_attribute("class")
        # the cycle log records the loop in manual mode (its rows are written in blocks)
        deadline = time.monotonic() + 10
        while True:
            _, cols, rows = read_cycle_log(console.cycle_log)
            manual = [r for r in rows if r[cols.index("mode")] == "manual"]
            if manual:
                break
            assert time.monotonic() < deadline, "no manual row in the cycle log"  # liveness
            time.sleep(0.3)
        # the first manual row is the first cycle after the mode event (a loaded machine
        # may skip cycles there, so compare with the rows, not with a fixed time)
        # (events carry t rounded to 1 µs, the cycle log 9 significant digits: the mode's
        # own cycle may read up to 0.5 µs before its event, as CI once saw)
        times = [float(r[cols.index("t_s")]) for r in rows]
        first_after = min(t for t in times if t >= t_manual - 1e-6)
        ti, mi = cols.index("t_s"), cols.index("mode")
        k = [r[mi] for r in rows].index("manual")
        around = [(r[ti], r[mi]) for r in rows[max(0, k - 3) : k + 3]]
        events = [(e["t"], e["name"], e["detail"]) for e in st["events"]]
        assert float(manual[0][cols.index("t_s")]) == pytest.approx(first_after, abs=1.5e-3), (
            f"first manual row {around} against the events {events}"
        )
    finally:
        browser.find_element(By.ID, "mode-auto").click()
        console.wait_state(lambda s: s["mode"] == "auto", timeout=5)


def test_jog_moves_the_slider(browser: Any, console: Console) -> None:
    try:
        browser.find_element(By.ID, "mode-manual").click()
        console.wait_state(lambda s: s["mode"] == "manual", timeout=5)
        speed = browser.find_element(By.ID, "jog-speed")
        speed.clear()
        speed.send_keys("5")
        s0 = console.state()["stroke_mm"]
        browser.find_element(By.ID, "jog-plus").click()
        st = console.wait_state(lambda s: s["stroke_mm"] > s0 + 2.0, timeout=5)
        assert st["jog_mm_s"] == pytest.approx(5.0)
        browser.find_element(By.ID, "jog-stop").click()
        console.wait_state(lambda s: s["jog_mm_s"] == 0, timeout=5)
        s1 = console.state()["stroke_mm"]
        browser.find_element(By.ID, "jog-minus").click()
        console.wait_state(lambda s: s["stroke_mm"] < s1 - 2.0, timeout=5)
    finally:
        browser.find_element(By.ID, "jog-stop").click()
        browser.find_element(By.ID, "mode-auto").click()
        console.wait_state(lambda s: s["mode"] == "auto" and s["jog_mm_s"] == 0, timeout=5)


def test_page_without_the_token_is_refused(console: Console) -> None:
    driver, profile = chromium(900, 700)
    try:
        driver.get(console.base + "/")
        WebDriverWait(driver, 60).until(
            lambda d: (
                d.execute_script("return window.consoleLive && window.consoleLive.samples") > 0
            )
        )
        assert "read-only" in driver.find_element(By.ID, "message").text
        driver.find_element(By.ID, "mode-off").click()
        WebDriverWait(driver, 5).until(
            lambda d: d.find_element(By.ID, "message").text.startswith("401")
        )
        status = driver.execute_async_script(
            "const done = arguments[0];"
            "fetch('/api/mode', {method: 'POST', body: JSON.stringify({mode: 'off'})})"
            ".then(r => done(r.status));"
        )
        assert status == 401
        time.sleep(0.2)
        assert console.state()["mode"] == "auto"
    finally:
        driver.quit()
        shutil.rmtree(profile, ignore_errors=True)


def _set(driver: Any, element_id: str, value: str) -> None:
    el = driver.find_element(By.ID, element_id)
    el.clear()
    el.send_keys(value)


def test_a_sweep_started_from_the_page_grows_its_bode_plot(
    browser: Any, console: Console, tmp_path: Path
) -> None:
    from selenium.webdriver.support.ui import Select

    Select(browser.find_element(By.ID, "exp-kind")).select_by_value("sweep")
    Select(browser.find_element(By.ID, "exp-experiment")).select_by_value("fixed-roller")
    _set(browser, "exp-points", "0.5,1,2")
    _set(browser, "exp-cycles", "1")
    _set(browser, "exp-min-time", "0.2")
    _set(browser, "exp-settle-t1", "1")
    t0 = console.state()["t"]
    browser.find_element(By.ID, "exp-start").click()
    WebDriverWait(browser, 10).until(
        lambda d: d.find_element(By.ID, "exp-status").text in ("running", "complete")
    )
    exp_id = browser.execute_script("return window.consoleExperiment.id")
    assert console.get(f"/api/experiments/{exp_id}").json()["request"]["points"] == [0.5, 1, 2]
    # a guide-point step in the live traces meanwhile (for the picture)
    time.sleep(2.0)
    console.post("/api/guide-point", {"mm": 1.0})
    time.sleep(3.0)
    console.post("/api/guide-point", {"mm": 0.0})
    seen: list[int] = []

    def grown(d: Any) -> bool:
        n = d.execute_script("return window.consoleExperiment.bode.data.wT1.length")
        if not seen or seen[-1] != n:
            seen.append(n)
        return bool(d.find_element(By.ID, "exp-status").text == "complete")

    WebDriverWait(browser, 240, poll_frequency=0.2).until(grown)
    assert seen == sorted(seen) and seen[-1] == 3, seen
    data = browser.execute_script(
        "const d = window.consoleExperiment.bode.data;"
        "return {w: Array.from(d.wT1), m: Array.from(d.mag_db), t: Array.from(d.theory_mag_db)};"
    )
    api = console.get(f"/api/experiments/{exp_id}").json()
    assert data["w"] == pytest.approx([p["wT1"] for p in api["points"]])
    # the fixed roller's |Y_L/Y_0| falls with frequency, as its theory does, within 0.5 dB
    assert data["m"][0] > data["m"][-1]
    assert all(abs(m - t) < 0.5 for m, t in zip(data["m"], data["t"], strict=True))
    assert "3 / 3 points" in browser.find_element(By.ID, "exp-progress").text
    assert api["out"] in browser.find_element(By.ID, "exp-out").text
    # the live traces went on while it ran
    assert console.state()["t"] > t0 + 5.0
    assert _live(browser)["lastT"] > t0 + 5.0
    time.sleep(2.0)  # the guide point settles back in the picture
    shot = tmp_path / "console.png"  # never into the checkout
    assert browser.save_screenshot(str(shot))
    assert shot.stat().st_size > 20_000
