"""Console benchmark: the guide loop's lateness with and without the console page open.

Runs ``guidectl console`` (virtual rig, real time, 1 kHz) several times and measures
``--seconds`` of each run, alternating three kinds of run:

* ``none``   -- nobody looks (the web server's process idles);
* ``stream`` -- four clients read the live stream and one polls ``/api/state`` at 5 Hz
  (from this process: the console's own cost of serving, without a browser's CPU);
* ``page``   -- Debian's headless Chromium shows the page (live Bokeh traces) for the
  whole run, at normal priority (``--browser idle``: SCHED_IDLE / nice 19, as a lab PC's
  browser on another core would be).

Fairness on a noisy shared machine: the kinds are interleaved in ABBA order (round 1
``none, stream, page``, round 2 ``page, stream, none``, ...), so a drift of the machine's
load hits every kind alike; every run is the same command but for who looks. With
``--sched-fifo N`` the console's loop thread runs at SCHED_FIFO priority N (``guidectl
run``'s option; the web server's process stays at normal priority), which takes the
other jobs of the machine out of the loop's way -- the question left is the console's own
cost.

The web server runs in a process of its own (``guidectl.console.process``); each run also
prints the CPU used over the window by the loop's process, the server's process, the
virtual rig and the browser (all of Chromium's processes), in % of one core, and how many
samples the loop dropped because the server's pipe was full.

Each run's cycle log gives the loop's lateness (cycle start against the ideal schedule)
over a window of ``--seconds`` that starts after ``--warmup`` seconds of loop time (the
rig's and the loop's start-up) and, for ``page``, after the page has drawn its first
samples (Chromium's own start-up is not "the page open"); printed per run, then the median
p99 of each kind, the ratio of the medians to ``none`` and the median of the per-round
ratios (target: within 1.2x), with the load average.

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


def _ticks(pid: int) -> tuple[int, int] | None:
    """(parent pid, CPU ticks user+system) of a process, or ``None`` when it has gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return int(fields[1]), int(fields[11]) + int(fields[12])


def _cpu_snapshot(roots: dict[str, int]) -> dict[str, int]:
    """CPU ticks per group: each root pid with all its descendants (from /proc)."""
    procs = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit() and (t := _ticks(int(entry))) is not None:
            procs[int(entry)] = t
    out = {}
    for name, root in roots.items():
        members, frontier = {root}, {root}
        while frontier:
            frontier = {p for p, (pp, _) in procs.items() if pp in frontier} - members
            members |= frontier
        out[name] = sum(procs[p][1] for p in members if p in procs)
    return out


def _cpu_groups(console_pid: int, server_pid: int, driver: Any) -> dict[str, int]:
    """CPU ticks of the loop's process (itself only), its web server's process, the
    virtual rig (the loop process's other children) and the browser."""
    snap = _cpu_snapshot({"console": console_pid, "server": server_pid})
    own = _ticks(console_pid)
    loop_ticks = 0 if own is None else own[1]
    out = {
        "loop_process": loop_ticks,
        "server": snap["server"],
        "rig": snap["console"] - snap["server"] - loop_ticks,
    }
    if driver is not None:
        out["browser"] = _cpu_snapshot({"b": driver.service.process.pid})["b"]
    return out


def _window(log: Path, start_s: float, end_s: float) -> dict[str, Any]:
    """Lateness of the cycles at loop time in ``[start_s, end_s]`` (from the cycle log)."""
    import numpy as np

    from guidectl.loop.recorder import read_cycle_log

    _, cols, rows = read_cycle_log(log)
    it, il = cols.index("t_s"), cols.index("lateness_us")
    late = np.array([float(r[il]) for r in rows if start_s <= float(r[it]) <= end_s])
    if late.size == 0:
        raise RuntimeError(f"no cycle after {start_s:g} s in {log}")
    return {
        "p50_us": float(np.percentile(late, 50)),
        "p99_us": float(np.percentile(late, 99)),
        "max_us": float(late.max()),
        "cycles": int(late.size),
    }


def run_once(
    seconds: float,
    kind: str,
    log_dir: Path,
    sched_fifo: int | None,
    idle_browser: bool,
    warmup: float,
) -> dict[str, Any]:
    """One ``guidectl console`` run: the lateness over ``seconds`` of loop time that start
    after the warm-up and, for ``page``, after the page draws; how many samples were shown."""
    import httpx

    args = [
        sys.executable, "-m", "guidectl.cli.main", "console", "--json", "--can-log", "none",
        "--log-dir", str(log_dir), "--port", "0",
    ]  # fmt: skip
    if sched_fifo is not None:
        args += ["--sched-fifo", str(sched_fifo)]
    load = os.getloadavg()[0]
    errpath = log_dir / f"stderr-{time.time_ns()}.txt"
    errlog = errpath.open("w")
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=errlog, text=True)
    driver = profile = None
    drawn = None
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        if not line:
            rc = proc.wait(30)
            errlog.flush()
            tail = errpath.read_text(errors="replace").strip().splitlines()[-3:]
            raise RuntimeError(
                f"guidectl console ended before its ready line ({rc}): " + " | ".join(tail)
            )
        ready = json.loads(line)
        base = f"http://127.0.0.1:{ready['port']}"

        def loop_t() -> float:
            # no "t" yet before the loop's first cycle
            return float(httpx.get(base + "/api/state", timeout=30).json().get("t", 0.0))

        stop = threading.Event()
        counts = [0]
        if kind == "page":
            driver, profile = _browser(ready["url"], idle_browser)
            for _ in range(1200):  # until the page draws (its start-up is not "open")
                if driver.execute_script("return window.consoleLive && window.consoleLive.samples"):
                    break
                time.sleep(0.1)
        elif kind == "stream":
            _clients(base, stop, counts)
        while (t_start := loop_t()) < warmup:
            time.sleep(0.2)
        cpu0, wall0 = _cpu_groups(proc.pid, ready["server_pid"], driver), time.monotonic()
        time.sleep(seconds)
        t_end = loop_t()
        cpu1, wall1 = _cpu_groups(proc.pid, ready["server_pid"], driver), time.monotonic()
        hz = os.sysconf("SC_CLK_TCK")
        cpu = {k: 100.0 * (cpu1[k] - cpu0[k]) / hz / (wall1 - wall0) for k in cpu1}
        stop.set()
        if driver is not None:
            drawn = driver.execute_script("return window.consoleLive && window.consoleLive.samples")
        elif kind == "stream":
            drawn = counts[0]
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=60)
        summary = json.loads(out.strip().splitlines()[-1])  # it ended cleanly
    finally:
        errlog.close()
        if driver is not None:
            driver.quit()
        if profile is not None:
            shutil.rmtree(profile, ignore_errors=True)
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
    w = _window(Path(ready["log_dir"]) / "cycles.csv", t_start, t_end)
    return {
        "kind": kind,
        **w,
        "window_s": [t_start, t_end],
        "missed_cycles": max(0, round((t_end - t_start) * 1000.0) - w["cycles"]),
        "samples_drawn": drawn,
        "load": load,
        "cpu_pct": cpu,
        "samples_dropped": summary.get("console", {}).get("samples_dropped"),
    }


def _order(rounds: int, kinds: tuple[str, ...]) -> list[str]:
    """ABBA: every other round in reverse, so a drifting load falls on every kind alike."""
    return [k for i in range(rounds) for k in (kinds if i % 2 == 0 else kinds[::-1])]


def _report(every: list[dict[str, Any]], kinds: tuple[str, ...]) -> dict[str, Any]:
    runs = [r for r in every if "failed" not in r]
    if not all(any(r["kind"] == k for r in runs) for k in kinds):
        print("not every kind has a run: no comparison")
        return {"failed_runs": len(every) - len(runs)}
    p99 = {k: statistics.median(r["p99_us"] for r in runs if r["kind"] == k) for k in kinds}
    base = p99["none"]
    ratios = {k: (v / base if base > 0 else float("nan")) for k, v in p99.items()}
    # per round: each kind against the none run of the same round
    paired: dict[str, list[float]] = {k: [] for k in kinds if k != "none"}
    per_round = len(kinds)
    for i in range(0, len(every), per_round):
        block = {r["kind"]: r["p99_us"] for r in every[i : i + per_round] if "failed" not in r}
        for k in paired:
            if block.get("none") and k in block:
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
    return {
        "p99_us": p99,
        "ratio": ratios,
        "paired_ratio_median": paired_median,
        "failed_runs": len(every) - len(runs),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--rounds", type=int, default=4, help="rounds of the kinds (ABBA order)")
    ap.add_argument("--kinds", default=",".join(KINDS), help="of none, stream, page")
    ap.add_argument(
        "--warmup", type=float, default=5.0, help="seconds of each run not measured (start-up)"
    )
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
            run_args = (a.seconds, kind, Path(tmp), a.sched_fifo, a.browser == "idle", a.warmup)
            try:
                r = run_once(*run_args)
            except Exception as exc:  # noqa: BLE001 - a loaded machine: once more, then skip
                print(f"{kind:<6}: {type(exc).__name__}: {exc}; once more", flush=True)
                try:
                    r = run_once(*run_args)
                except Exception as exc2:  # noqa: BLE001
                    print(f"{kind:<6}: failed again ({type(exc2).__name__}); skipped", flush=True)
                    runs.append({"kind": kind, "failed": f"{type(exc2).__name__}: {exc2}"})
                    continue
            runs.append(r)
            print(
                f"{kind:<6}: lateness p50 {r['p50_us']:7.0f} "
                f"us  p99 {r['p99_us']:7.0f} us  max {r['max_us']:8.0f} us  "
                f"{r['cycles']} cycles ({r['missed_cycles']} missed) in "
                f"{r['window_s'][0]:.1f}..{r['window_s'][1]:.1f} s  load {r['load']:.1f}"
                + ("" if r["samples_drawn"] is None else f"  drawn {r['samples_drawn']}"),
                flush=True,
            )
            print(
                "        cpu % of a core: "
                + ", ".join(f"{k} {v:.0f}" for k, v in r["cpu_pct"].items())
                + f"; samples dropped {r['samples_dropped']}",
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
