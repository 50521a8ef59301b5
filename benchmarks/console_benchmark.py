"""Console benchmark: the guide loop's lateness with and without the console page open.

Runs ``guidectl console`` (virtual rig, real time, 1 kHz) for ``--seconds`` several
times, alternating: without a browser, and with Debian's headless Chromium showing the
page (live traces at the console's sample rate) for the whole run. Each run's
``--json`` summary gives the loop's lateness (cycle start against the ideal schedule);
printed per run, then the median of each kind and their ratio (target: with the page
within 1.2x of without). Alternating the kinds spreads a busy machine's noise over both.

Usage::

    python benchmarks/console_benchmark.py --seconds 20 --rounds 2 --out console_benchmark.json
"""

from __future__ import annotations

import argparse
import json
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"


def _browser(url: str) -> tuple[Any, str]:
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    profile = tempfile.mkdtemp(prefix="guidectl-bench-chromium-")
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in (
        "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
        "--disable-background-networking", "--disable-component-update", "--disable-sync",
        "--no-first-run", f"--user-data-dir={profile}", "--window-size=1400,1000",
    ):  # fmt: skip
        opts.add_argument(flag)
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    driver.get(url)
    return driver, profile


def run_once(seconds: float, page: bool, log_dir: Path) -> dict[str, Any]:
    """One ``guidectl console`` run; its summary plus how many samples the page drew."""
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
        if page:
            driver, profile = _browser(ready["url"])
        out = proc.stdout.read()  # until the run ends
        if driver is not None:
            drawn = driver.execute_script("return window.consoleLive && window.consoleLive.samples")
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
        "page": page,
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
    ap.add_argument("--rounds", type=int, default=2, help="pairs of runs (without, with)")
    ap.add_argument("--out", type=Path, help="also write the results as JSON")
    a = ap.parse_args()
    if not (Path(CHROMIUM).exists() and Path(CHROMEDRIVER).exists()):
        sys.exit("needs Debian's chromium and chromium-driver (apt-get install -y ...)")
    runs = []
    with tempfile.TemporaryDirectory(prefix="guidectl-console-bench-") as tmp:
        for _ in range(a.rounds):
            for page in (False, True):
                r = run_once(a.seconds, page, Path(tmp))
                runs.append(r)
                print(
                    f"{'page open' if page else 'no page  '}: lateness p50 {r['p50_us']:7.0f} "
                    f"us  p99 {r['p99_us']:7.0f} us  max {r['max_us']:8.0f} us  overruns "
                    f"{r['overruns']:5d}/{r['cycles']} cycles"
                    + ("" if r["samples_drawn"] is None else f"  samples drawn {r['samples_drawn']}"),
                    flush=True,
                )
    without = statistics.median(r["p99_us"] for r in runs if not r["page"])
    with_page = statistics.median(r["p99_us"] for r in runs if r["page"])
    ratio = with_page / without if without > 0 else float("nan")
    print(
        f"median lateness p99: without the page {without:.0f} us, with the page "
        f"{with_page:.0f} us, ratio {ratio:.2f} (target <= 1.2)"
    )
    if a.out:
        a.out.write_text(
            json.dumps(
                {
                    "seconds": a.seconds,
                    "runs": runs,
                    "p99_without_us": without,
                    "p99_with_page_us": with_page,
                    "ratio": ratio,
                },
                indent=2,
            )
        )


if __name__ == "__main__":
    main()
