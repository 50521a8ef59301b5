"""Loop timing benchmark: guidectl's loop vs a naive ``sleep(period)`` loop, same run.

Every loop runs at 1 kHz against the virtual rig in another process (firmware-sim,
socketcand on loopback, real time, a fresh rig for each variant):

* ``naive_sleep`` -- the loop as often written: read the latest sample, run the designed
  controller, send the command, ``time.sleep(period)``;
* ``clock`` -- :class:`~guidectl.loop.engine.GuideLoop` on its absolute-deadline clock,
  the link's receive thread decoding frames (the default of ``guidectl run``);
* ``clock_loop_rx`` -- the same, the loop's thread receiving the frames while it waits
  (``LoopConfig.receive_in_loop``);
* ``sensor`` -- the cycle run on the guiding head's frame (``--trigger sensor``), the
  loop's thread receiving;
* with ``--rt-priority N`` each guidectl variant once more with its thread in
  ``SCHED_FIFO`` at N (``*_rt``).

``--busy both`` runs everything twice: on the machine as it is, then with one core kept
busy by a spinning process (started here, killed by its PID). Printed per variant (and
written as JSON): lateness of each cycle start against the ideal schedule (p50 / p99 /
max, µs), overruns (cycles more than one period late) per 10 000 cycles, cycles run,
compute per cycle, sensor-in -> command-out as the loop measures it (reception of the
sample it used -> command handed to the link) and, independently, as the wire shows it
(the rig's own time stamp of that sample -> the command frame written to the socket),
and the faults the loop raised. ``--profile`` adds per-part timers of the cycle
(port.read, monitors, policy, controller, write, recorder) and of the receive side
(per frame), in a separate run (the timers cost time themselves).

Usage::

    python benchmarks/loop_benchmark.py --seconds 10 --out loop_benchmark.json
    python benchmarks/loop_benchmark.py --seconds 10 --rt-priority 80 --busy both
    python benchmarks/loop_benchmark.py --seconds 5 --profile --only clock_loop_rx
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import logging
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from guidectl.design import design_for_profile
from guidectl.errors import LinkTimeoutError
from guidectl.link import open_link
from guidectl.link.base import RigLink
from guidectl.loop.clock import Clock, SampleTriggeredClock
from guidectl.loop.engine import GuideLoop, LoopConfig
from guidectl.loop.timing import LatencyHistogram, RealtimeClock
from guidectl.port import RigCommand, RigInputs
from guidectl.protocol.messages import ActuatorCommand, ActuatorMode, EdgeStatus, SliderStatus
from guidectl.rig import load_profile
from guidectl.rig.virtual import VirtualRig

TRIGGER = "EdgeSensor3"


def _hist_dict(h: LatencyHistogram) -> dict[str, float]:
    return {
        "p50_us": h.percentile_us(50),
        "p99_us": h.percentile_us(99),
        "max_us": h.max_ns / 1000.0,
        "n": h.count,
    }


class WireLatency:
    """Sensor-in -> command-out as the wire shows it, independent of the loop's own
    figure: the rig's time stamp of the guiding head's frame a cycle used (python-can's
    ``Message.timestamp``, the sim's wall clock when the frame left its bus) to the wall
    time the command frame was written to the socket (a transmit frame tap)."""

    def __init__(self, link: RigLink) -> None:
        self.hist = LatencyHistogram()
        self.transport = LatencyHistogram()
        """The rig's stamp -> the frame received here (the rig's and the transport's
        share of the wire figure)."""
        self._trigger_id = link.codec.frame_id(TRIGGER)
        self._command_id = link.codec.frame_id("ActuatorCommand")
        self._stamp = 0.0  # rig stamp of the newest trigger frame handed up
        self.used = 0.0  # ... as of the last cycle's read (set by the caller)
        bus = getattr(link, "bus", None)
        if bus is not None:
            recv = bus.recv

            def stamped_recv(timeout: float | None = None) -> Any:
                msg = recv(timeout)
                if msg is not None and msg.arbitration_id == self._trigger_id:
                    self._stamp = msg.timestamp
                    self.transport.add(int((time.time() - msg.timestamp) * 1e9))
                return msg

            bus.recv = stamped_recv  # type: ignore[method-assign]
        link.add_frame_tap(self._tap)

    def cycle_read(self) -> None:
        """The loop read its inputs: the newest trigger frame is the one it uses."""
        self.used = self._stamp

    def _tap(self, arbitration_id: int, data: bytes, timestamp: float, is_rx: bool) -> None:
        if not is_rx and arbitration_id == self._command_id and self.used:
            self.hist.add(int((timestamp - self.used) * 1e9))


def naive_loop(link: RigLink, seconds: float, rate: float, design: Any) -> dict[str, Any]:
    """The loop as often written: do the work, then ``time.sleep(period)``."""
    profile = load_profile()
    controller = design.controller()
    wire = WireLatency(link)
    period = 1.0 / rate
    lateness, latency = LatencyHistogram(), LatencyHistogram()
    overruns = 0
    t0 = time.perf_counter()
    k = 0
    while True:
        now = time.perf_counter()
        if now - t0 >= seconds:
            break
        late = now - (t0 + k * period)
        lateness.add(int(late * 1e9))
        if late > period:
            overruns += 1
        sample = link.latest(TRIGGER)
        wire.cycle_read()
        if sample is not None:
            y = float(sample.signals["Position"]) * 1e-6
            u = controller.update(-y, profile.machine_speed, period)
            link.send(
                "ActuatorCommand", ActuatorCommand(u, enable=True, mode=ActuatorMode.POSITION)
            )
            latency.add(int((time.monotonic() - sample.t_rx) * 1e9))
        k += 1
        time.sleep(period)
    return {
        "cycles": k,
        "expected_cycles": round(seconds * rate),
        "overruns": overruns,
        "lateness": _hist_dict(lateness),
        "sensor_to_command": _hist_dict(latency),
        "wire_sensor_to_command": _hist_dict(wire.hist),
        "rig_to_receive": _hist_dict(wire.transport),
    }


def _timed(obj: Any, name: str, hist: LatencyHistogram) -> None:
    """Benchmark instrumentation: time every call of ``obj.name`` into ``hist``."""
    fn = getattr(obj, name)
    clock = time.perf_counter_ns

    def timed(*args: Any, **kwargs: Any) -> Any:
        t0 = clock()
        try:
            return fn(*args, **kwargs)
        finally:
            hist.add(clock() - t0)

    setattr(obj, name, timed)


def _profile_parts(loop: GuideLoop, link: RigLink) -> dict[str, LatencyHistogram]:
    parts = {
        name: LatencyHistogram()
        for name in (
            "cycle",
            "port.read",
            "link monitor",
            "fault monitors",
            "policy (with controller)",
            "controller.update",
            "port.write",
            "recorder",
            "rx per frame",
            "rx decode per frame",
        )
    }
    _timed(loop, "cycle", parts["cycle"])
    _timed(loop.port, "read", parts["port.read"])
    _timed(loop, "_watch_link", parts["link monitor"])
    _timed(loop, "_watch_faults", parts["fault monitors"])
    _timed(loop.policy, "step", parts["policy (with controller)"])
    _timed(loop.controller, "update", parts["controller.update"])
    _timed(loop.port, "write", parts["port.write"])
    _timed(loop, "_log_row", parts["recorder"])
    _timed(link, "_on_frame", parts["rx per frame"])
    _timed(link.codec, "decode", parts["rx decode per frame"])
    return parts


def guidectl_loop(
    link: RigLink,
    seconds: float,
    rate: float,
    design: Any,
    variant: dict[str, Any],
    profile_parts: bool = False,
) -> dict[str, Any]:
    """The guide loop engine, timed by its own clock, with ``variant``'s trigger
    (``clock`` / ``sensor``), receive side and real-time priority."""
    profile = load_profile()
    rt = variant["rt"]
    clock: Clock = (
        RealtimeClock(rate, rt_priority=rt)
        if variant["trigger"] == "clock"
        else SampleTriggeredClock(link, TRIGGER, rate, rt_priority=rt)
    )
    config = LoopConfig(rate_hz=rate, receive_in_loop=variant["loop_rx"])
    loop = GuideLoop(link, profile, design.controller(), config, clock=clock)
    wire = WireLatency(link)
    read = loop.port.read

    def read_and_mark() -> Any:
        inputs = read()
        wire.cycle_read()
        return inputs

    loop.port.read = read_and_mark  # type: ignore[method-assign]
    parts = _profile_parts(loop, link) if profile_parts else {}
    loop.run(seconds)
    s = loop.summary()
    lp = s["loop"]
    out = {
        "cycles": lp["cycles"],
        "expected_cycles": round(seconds * rate),
        "overruns": lp["overruns"],
        "lateness": {"p50_us": lp["p50_us"], "p99_us": lp["p99_us"], "max_us": lp["max_us"]},
        "compute": {"p50_us": lp["compute_p50_us"], "p99_us": lp["compute_p99_us"]},
        "sensor_to_command": {
            "p50_us": lp["sensor_to_command_p50_us"],
            "p99_us": lp["sensor_to_command_p99_us"],
        },
        "wire_sensor_to_command": _hist_dict(wire.hist),
        "rig_to_receive": _hist_dict(wire.transport),
        "receive": lp.get("receive"),
        "rt_priority": lp.get("rt_priority"),
        "error_mm": s["error_mm"],
        "faults": [f["name"] for f in s["faults"]],
        "rejected_samples": s["rejected_samples"],
    }
    if parts:
        out["parts"] = {name: _hist_dict(h) for name, h in parts.items()}
    return out


class NullPort:
    """A rig port with no I/O: every read is the same fresh, valid snapshot; writes are
    dropped. The cycle against it is the loop's own cost, the reference for what the
    I/O, the receive side and the scheduler add (and for how fast the machine is now)."""

    def __init__(self) -> None:
        self.inputs = RigInputs()
        for h in self.inputs.heads:
            h.position, h.status, h.fresh, h.age = 1e-4, EdgeStatus.VALID, True, 0
        s = self.inputs.slider
        s.stroke, s.status, s.fresh, s.age = 0.0, SliderStatus.OK, True, 0
        self.inputs.link_fresh = True

    def read(self) -> RigInputs:
        self._k = getattr(self, "_k", 0) + 1
        wiggle = 1e-4 + (self._k % 7) * 1e-6  # a live reading (not "stuck")
        for h in self.inputs.heads:
            h.position = wiggle
        return self.inputs

    def write(self, t: float, command: RigCommand) -> None:
        self.inputs.slider.stroke = command.stroke  # a slider that follows

    def reconnect(self) -> bool:
        return False

    def describe(self) -> str:
        return "null port"

    def close(self, command: RigCommand | None = None) -> None:
        pass


def null_port_cycle(design: Any, cycles: int = 5000) -> dict[str, float]:
    """The cycle's own cost: :meth:`GuideLoop.cycle` against :class:`NullPort`."""
    loop = GuideLoop(NullPort(), load_profile(), design.controller(), LoopConfig())
    h = LatencyHistogram()
    clock = time.perf_counter_ns
    for k in range(cycles):
        t0 = clock()
        loop.cycle(k * 1e-3)
        h.add(clock() - t0)
    return _hist_dict(h)


def null_port_paced(design: Any, seconds: float = 3.0) -> dict[str, float]:
    """The same cycle against :class:`NullPort`, but paced by the loop's real clock at
    1 kHz (it sleeps between cycles, as every variant does): the difference from
    :func:`null_port_cycle` is what waking from a sleep costs on this machine (cold
    caches, an idle virtual CPU), before any I/O."""
    loop = GuideLoop(NullPort(), load_profile(), design.controller(), LoopConfig())
    loop.run(seconds)
    c = loop.clock.compute  # type: ignore[attr-defined]
    return {"p50_us": c.percentile_us(50), "p99_us": c.percentile_us(99), "n": c.count}


@contextlib.contextmanager
def one_core_busy(on: bool) -> Iterator[int | None]:
    """A process spinning on one core (started here, killed by its PID)."""
    if not on:
        yield None
        return
    proc = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        yield proc.pid
    finally:
        os.kill(proc.pid, 9)
        proc.wait(5)


def variants(rt: int | None) -> dict[str, dict[str, Any]]:
    """The guidectl variants: trigger, receive in the loop's thread, priority."""
    base = {
        "clock": {"trigger": "clock", "loop_rx": False, "rt": None},
        "clock_loop_rx": {"trigger": "clock", "loop_rx": True, "rt": None},
        "sensor": {"trigger": "sensor", "loop_rx": True, "rt": None},
    }
    if rt is not None:
        base.update({f"{k}_rt": {**v, "rt": rt} for k, v in list(base.items())})
    return base


def _run_on_rig(fn: Callable[[RigLink], dict[str, Any]]) -> dict[str, Any]:
    for attempt in range(2):  # a loaded machine may start the sim too slowly once
        try:
            return _run_on_rig_once(fn)
        except LinkTimeoutError as exc:
            if attempt:
                return {"error": str(exc)}
    raise AssertionError("unreachable")


def _run_on_rig_once(fn: Callable[[RigLink], dict[str, Any]]) -> dict[str, Any]:
    with VirtualRig("socketcand", clock="realtime", ready_timeout=60.0) as rig:
        cfg = rig.link_config()
        link = open_link(cfg.pop("kind"), **cfg)
        try:
            link.wait_for(TRIGGER, 5.0)
            return fn(link)
        finally:
            link.shutdown()


def _guidectl_on(link: RigLink, **kwargs: Any) -> dict[str, Any]:
    return guidectl_loop(link, **kwargs)


def run_condition(args: argparse.Namespace, design: Any, busy: bool) -> dict[str, Any]:
    """Every variant once, with or without one core busy."""
    out: dict[str, Any] = {"uptime_before": _uptime()}
    todo: dict[str, Callable[[RigLink], dict[str, Any]]] = {
        "naive_sleep": lambda link: naive_loop(link, args.seconds, args.rate, design)
    }
    for name, v in variants(args.rt_priority).items():
        todo[name] = functools.partial(
            _guidectl_on,
            seconds=args.seconds,
            rate=args.rate,
            design=design,
            variant=v,
            profile_parts=args.profile,
        )
    with one_core_busy(busy) as pid:
        out["busy_pid"] = pid
        out["null_port_cycle"] = null_port_cycle(design)
        out["null_port_paced"] = null_port_paced(design)
        for name, fn in todo.items():
            if args.only and name not in args.only:
                continue
            out[name] = _run_on_rig(fn)
    out["uptime_after"] = _uptime()
    return out


def _uptime() -> str:
    with contextlib.suppress(OSError):
        load = Path("/proc/loadavg").read_text().split()[:3]
        return "load average " + ", ".join(load)
    return "unknown"


def print_condition(title: str, res: dict[str, Any]) -> None:
    print(f"== {title} ({res['uptime_before']} -> {res['uptime_after']})")
    n = res["null_port_cycle"]
    print(f"the cycle alone (no I/O): p50 {n['p50_us']:.0f} us p99 {n['p99_us']:.0f} us")
    q = res.get("null_port_paced")
    if q:
        print(
            f"the cycle alone, paced at 1 kHz (sleeping between cycles, no I/O): "
            f"p50 {q['p50_us']:.0f} us p99 {q['p99_us']:.0f} us"
        )
    head = (
        f"{'variant':16s} {'cycles':>11s} {'late p50':>8s} {'p99':>6s} {'max':>7s} "
        f"{'ovr/10k':>7s} {'cmp p50':>7s} {'p99':>5s} {'s->c p50':>8s} {'p99':>6s} "
        f"{'wire p50':>8s} {'p99':>6s} {'rig->rx p99':>11s}  faults"
    )
    print(head)
    for name, r in res.items():
        if isinstance(r, dict) and "error" in r:
            print(f"{name:16s} not run: {r['error']}")
        if not isinstance(r, dict) or "cycles" not in r:
            continue
        c = r.get("compute", {})
        w = r["wire_sensor_to_command"]
        print(
            f"{name:16s} {r['cycles']:>5d}/{r['expected_cycles']:<5d} "
            f"{r['lateness']['p50_us']:8.0f} {r['lateness']['p99_us']:6.0f} "
            f"{r['lateness']['max_us']:7.0f} {1e4 * r['overruns'] / max(1, r['cycles']):7.1f} "
            f"{c.get('p50_us', float('nan')):7.0f} {c.get('p99_us', float('nan')):5.0f} "
            f"{r['sensor_to_command']['p50_us']:8.0f} {r['sensor_to_command']['p99_us']:6.0f} "
            f"{w['p50_us']:8.0f} {w['p99_us']:6.0f} {r['rig_to_receive']['p99_us']:11.0f}  "
            f"{_faults(r.get('faults', []))}"
        )
        for part, h in r.get("parts", {}).items():
            print(f"    {part:26s} p50 {h['p50_us']:5.0f} us p99 {h['p99_us']:5.0f} us n {h['n']}")


def _faults(names: list[str]) -> str:
    counts: dict[str, int] = {}
    for n in names:
        counts[n] = counts.get(n, 0) + 1
    return " ".join(f"{n}x{c}" for n, c in counts.items()) or "-"


def main() -> None:
    """Run the loops and print the comparison."""
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--busy", choices=["no", "yes", "both"], default="no")
    ap.add_argument("--rt-priority", type=int, help="also run each variant in SCHED_FIFO")
    ap.add_argument("--profile", action="store_true", help="per-part timers of the cycle")
    ap.add_argument("--only", nargs="*", help="run only these variants")
    ap.add_argument("--out", default="loop_benchmark.json")
    args = ap.parse_args()
    logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.ERROR)
    logging.getLogger("guidectl").setLevel(logging.ERROR)
    design = design_for_profile(load_profile())
    results: dict[str, Any] = {"seconds": args.seconds, "rate_hz": args.rate}
    conditions = {"no": [False], "yes": [True], "both": [False, True]}[args.busy]
    for busy in conditions:
        key = "one_core_busy" if busy else "as_is"
        results[key] = run_condition(args, design, busy)
        print_condition(key.replace("_", " "), results[key])
    Path(args.out).write_text(json.dumps(results, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
