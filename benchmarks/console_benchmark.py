"""Console benchmark: the guide loop's lateness with and without the console page open.

Runs ``guidectl console`` (virtual rig, real time, 1 kHz) for ``--seconds`` several
times, alternating three kinds of run:

* ``none``   -- nobody looks (the web server idles in its thread);
* ``stream`` -- four clients read the live stream and one polls ``/api/state`` at 5 Hz
  (from this process: the console's own cost of serving, without a browser's CPU);
* ``page``   -- Debian's headless Chromium shows the page (live Bokeh traces) for the
  whole run. The browser runs at SCHED_IDLE / nice 19, as a lab PC's browser would on
  another core: on a small shared machine its rendering otherwise takes the CPU from
  everything (the loop included) and the figure measures the machine, not the console.

Each run's ``--json`` summary gives the loop's lateness (cycle start against the ideal
schedule); printed per run, then the median p99 of each kind and its ratio to ``none``
(target: within 1.2x). Alternating the kinds spreads a busy machine's noise over all.

Usage::

    python benchmarks/console_benchmark.py --seconds 20 --rounds 2 --out console_benchmark.json
"""

from __future__ import annotations

import argparse
import contextlib
import json
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
KINDS = ("none", "stream", "page")


def _browser(url: str) -> tuple[Any, str]:
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    profile = tempfile.mkdtemp(prefix="guidectl-bench-chromium-")
    niced = Path(profile) / "chromedriver-nice"
    niced.write_text(f'#!/bin/sh\nexec chrt --idle 0 nice -n 19 {CHROMEDRIVER} "$@"\n')
    niced.chmod(0o755)
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in (
        "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
        "--disable-background-networking", "--disable-component-update", "--disable-sync",
        "--no-first-run", f"--user-data-dir={profile}", "--window-size=1400,1000",
    ):  # fmt: skip
        opts.add_argument(flag)
    driver = webdriver.Chrome(service=Service(str(niced)), options=opts)
    driver.get(url)
    return driver, profile


def _clients(base: str, stop: threading.Event, counts: list[int]) -> list[threading.Thread]:
    import httpx

    def reader() -> None:
        with (
            contextlib.suppress(httpx.HTTPError),
            httpx.stream("GET", base + "/api/stream", timeout=30.0) as r,
        ):
            for line in r.iter_lines():
                if line.startswith("data: "):
                    counts[0] += len(json.loads(line[6:]))
                if stop.is_set():
                    return

    def poller() -> None:
        with contextlib.suppress(httpx.HTTPError):  # the run has ended
            while not stop.is_set():
                httpx.get(base + "/api/state", timeout=30.0)
                time.sleep(0.2)

    threads = [threading.Thread(target=reader, daemon=True) for _ in range(4)]
    threads.append(threading.Thread(target=poller, daemon=True))
    for t in threads:
        t.start()
    return threads


def run_once(seconds: float, kind: str, log_dir: Path) -> dict[str, Any]:
    """One ``guidectl console`` run; its summary plus how many samples were shown."""
    args = [
        sys.executable, "-m", "guidectl.cli.main", "console", "--duration", str(seconds),
        "--json", "--can-log", "none", "--log-dir", str(log_dir), "--port", "0",
    ]  # fmt: skip
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    driver = profile = None
    drawn = None
    try:
        assert proc.stdout is not None
        ready = json.loads(proc.stdout.readline())
        stop = threading.Event()
        counts = [0]
        if kind == "page":
            driver, profile = _browser(ready["url"])
        elif kind == "stream":
            _clients(f"http://127.0.0.1:{ready['port']}", stop, counts)
        out = proc.stdout.read()  # until the run ends
        stop.set()
        if driver is not None:
            drawn = driver.execute_script("return window.consoleLive && window.consoleLive.samples")
        elif kind == "stream":
            drawn = counts[0]
        proc.wait(30)
        summary = json.loads(out.strip().splitlines()[-1])
    finally:
        if driver is not None:
            driver.quit()
        if profile is not None:
            shutil.rmtree(profile, ignore_errors=True)
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            proc.wait(30)
    loop = summary["loop"]
    return {
        "kind": kind,
        "p50_us": loop["p50_us"],
        "p99_us": loop["p99_us"],
        "max_us": loop["max_us"],
        "overruns": loop["overruns"],
        "cycles": loop["cycles"],
        "samples_drawn": drawn,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rounds", type=int, default=2, help="rounds of (none, stream, page)")
    ap.add_argument("--out", type=Path, help="also write the results as JSON")
    a = ap.parse_args()
    if not (Path(CHROMIUM).exists() and Path(CHROMEDRIVER).exists()):
        sys.exit("needs Debian's chromium and chromium-driver (apt-get install -y ...)")
    runs = []
    with tempfile.TemporaryDirectory(prefix="guidectl-console-bench-") as tmp:
        for _ in range(a.rounds):
            for kind in KINDS:
                r = run_once(a.seconds, kind, Path(tmp))
                runs.append(r)
                print(
                    f"{kind:<6}: lateness p50 {r['p50_us']:7.0f} "
                    f"us  p99 {r['p99_us']:7.0f} us  max {r['max_us']:8.0f} us  overruns "
                    f"{r['overruns']:5d}/{r['cycles']} cycles"
                    + ("" if r["samples_drawn"] is None else f"  drawn {r['samples_drawn']}"),
                    flush=True,
                )
    p99 = {k: statistics.median(r["p99_us"] for r in runs if r["kind"] == k) for k in KINDS}
    base = p99["none"]
    print("median lateness p99: " + ", ".join(f"{k} {v:.0f} us" for k, v in p99.items()))
    ratios = {k: (v / base if base > 0 else float("nan")) for k, v in p99.items()}
    print(
        "ratio to none: "
        + ", ".join(f"{k} {v:.2f}" for k, v in ratios.items() if k != "none")
        + " (target <= 1.2)"
    )
    if a.out:
        a.out.write_text(
            json.dumps(
                {"seconds": a.seconds, "runs": runs, "p99_us": p99, "ratio": ratios}, indent=2
            )
        )


if __name__ == "__main__":
    main()
