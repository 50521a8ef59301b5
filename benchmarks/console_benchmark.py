"""Console benchmark: the guide loop's lateness with and without the console page open.

Runs ``guidectl console`` (virtual rig, real time, 1 kHz) for ``--seconds`` several
times, alternating three kinds of run:

* ``none``   -- nobody looks (the web server idles in its thread);
* ``stream`` -- four clients read the live stream and one polls ``/api/state`` at 5 Hz
  (from this process: the console's own cost of serving, without a browser's CPU);
* ``page``   -- Debian's headless Chromium shows the page (live Bokeh traces) for the
  whole run, at normal priority (``--browser idle``: SCHED_IDLE / nice 19, as a lab PC's
  browser on another core would be).

Fairness on a noisy shared machine: the kinds are interleaved in ABBA order (round 1
``none, stream, page``, round 2 ``page, stream, none``, ...), so a drift of the machine's
load hits every kind alike; every run is the same command but for who looks. With
``--sched-fifo N`` the console's loop thread runs at SCHED_FIFO priority N (``guidectl
run``'s option; the web server's thread stays at normal priority), which takes the
other jobs of the machine out of the loop's way -- the question left is the console's own
cost.

Each run's ``--json`` summary gives the loop's lateness (cycle start against the ideal
schedule); printed per run, then the median p99 of each kind, the ratio of the medians
to ``none`` and the median of the per-round ratios (target: within 1.2x), with the load
average.

Usage::

    python benchmarks/console_benchmark.py --seconds 15 --rounds 4 --sched-fifo 50
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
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


def _browser(url: str, idle: bool) -> tuple[Any, str]:
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    profile = tempfile.mkdtemp(prefix="guidectl-bench-chromium-")
    driver_exe = CHROMEDRIVER
    if idle:
        niced = Path(profile) / "chromedriver-nice"
        niced.write_text(f'#!/bin/sh\nexec chrt --idle 0 nice -n 19 {CHROMEDRIVER} "$@"\n')
        niced.chmod(0o755)
        driver_exe = str(niced)
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in (
        "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
        "--disable-background-networking", "--disable-component-update", "--disable-sync",
        "--no-first-run", f"--user-data-dir={profile}", "--window-size=1400,1000",
    ):  # fmt: skip
        opts.add_argument(flag)
    driver = webdriver.Chrome(service=Service(driver_exe), options=opts)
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


def run_once(
    seconds: float, kind: str, log_dir: Path, sched_fifo: int | None, idle_browser: bool
) -> dict[str, Any]:
    """One ``guidectl console`` run; its summary plus how many samples were shown."""
    args = [
        sys.executable, "-m", "guidectl.cli.main", "console", "--duration", str(seconds),
        "--json", "--can-log", "none", "--log-dir", str(log_dir), "--port", "0",
    ]  # fmt: skip
    if sched_fifo is not None:
        args += ["--sched-fifo", str(sched_fifo)]
    load = os.getloadavg()[0]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    driver = profile = None
    drawn = None
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        if not line:
            raise RuntimeError(f"guidectl console ended before its ready line ({proc.wait(30)})")
        ready = json.loads(line)
        stop = threading.Event()
        counts = [0]
        if kind == "page":
            driver, profile = _browser(ready["url"], idle_browser)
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
        "load": load,
    }


def _order(rounds: int, kinds: tuple[str, ...]) -> list[str]:
    """ABBA: every other round in reverse, so a drifting load falls on every kind alike."""
    return [k for i in range(rounds) for k in (kinds if i % 2 == 0 else kinds[::-1])]


def _report(runs: list[dict[str, Any]], kinds: tuple[str, ...]) -> dict[str, Any]:
    p99 = {k: statistics.median(r["p99_us"] for r in runs if r["kind"] == k) for k in kinds}
    base = p99["none"]
    ratios = {k: (v / base if base > 0 else float("nan")) for k, v in p99.items()}
    # per round: each kind against the none run of the same round
    paired: dict[str, list[float]] = {k: [] for k in kinds if k != "none"}
    per_round = len(kinds)
    for i in range(0, len(runs), per_round):
        block = {r["kind"]: r["p99_us"] for r in runs[i : i + per_round]}
        for k in paired:
            if block.get("none"):
                paired[k].append(block[k] / block["none"])
    paired_median = {k: statistics.median(v) for k, v in paired.items() if v}
    print("median lateness p99: " + ", ".join(f"{k} {v:.0f} us" for k, v in p99.items()))
    print(
        "ratio of medians to none: "
        + ", ".join(f"{k} {v:.2f}" for k, v in ratios.items() if k != "none")
        + "; median of per-round ratios: "
        + ", ".join(f"{k} {v:.2f}" for k, v in paired_median.items())
        + " (target <= 1.2)"
    )
    loads = [r["load"] for r in runs]
    print(f"load average (1 min) at the runs' starts: {min(loads):.1f} .. {max(loads):.1f}")
    return {"p99_us": p99, "ratio": ratios, "paired_ratio_median": paired_median}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--rounds", type=int, default=4, help="rounds of the kinds (ABBA order)")
    ap.add_argument("--kinds", default=",".join(KINDS), help="of none, stream, page")
    ap.add_argument("--sched-fifo", type=int, help="the loop thread at SCHED_FIFO (1-99)")
    ap.add_argument("--browser", choices=["normal", "idle"], default="normal")
    ap.add_argument("--out", type=Path, help="also write the results as JSON")
    a = ap.parse_args()
    kinds = tuple(k for k in a.kinds.split(",") if k)
    if "none" not in kinds or not set(kinds) <= set(KINDS):
        sys.exit(f"--kinds: some of {', '.join(KINDS)}, with none (the baseline)")
    if "page" in kinds and not (Path(CHROMIUM).exists() and Path(CHROMEDRIVER).exists()):
        sys.exit("needs Debian's chromium and chromium-driver (apt-get install -y ...)")
    runs = []
    with tempfile.TemporaryDirectory(prefix="guidectl-console-bench-") as tmp:
        for kind in _order(a.rounds, kinds):
            try:
                r = run_once(a.seconds, kind, Path(tmp), a.sched_fifo, a.browser == "idle")
            except RuntimeError as exc:  # a start-up that failed on a loaded machine: again
                print(f"{kind:<6}: {exc}; once more", flush=True)
                r = run_once(a.seconds, kind, Path(tmp), a.sched_fifo, a.browser == "idle")
            runs.append(r)
            print(
                f"{kind:<6}: lateness p50 {r['p50_us']:7.0f} "
                f"us  p99 {r['p99_us']:7.0f} us  max {r['max_us']:8.0f} us  overruns "
                f"{r['overruns']:5d}/{r['cycles']} cycles  load {r['load']:.1f}"
                + ("" if r["samples_drawn"] is None else f"  drawn {r['samples_drawn']}"),
                flush=True,
            )
    report = _report(runs, kinds)
    if a.out:
        a.out.write_text(
            json.dumps(
                {
                    "seconds": a.seconds,
                    "sched_fifo": a.sched_fifo,
                    "browser": a.browser,
                    "runs": runs,
                    **report,
                },
                indent=2,
            )
        )


if __name__ == "__main__":
    main()
