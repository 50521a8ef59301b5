"""The loop's clocks and real-time options: SCHED_FIFO for the loop thread (asked for,
refused, restored, never holding its core), the loop's thread receiving a link's frames
itself, and the sample-triggered clock on such a link -- in-process, on python-can's
virtual bus, with an independent python-can peer sending the rig's frames."""

from __future__ import annotations

import gc
import math
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator

import can
import pytest
from fakes import FakeRig

from guidectl.design import design_for_profile
from guidectl.errors import ConfigError, LinkError
from guidectl.link.can_link import VirtualLink
from guidectl.link.port import LinkPort, Plausibility
from guidectl.loop.clock import SampleTriggeredClock
from guidectl.loop.engine import GuideLoop, LoopConfig
from guidectl.loop.timing import (
    LatencyHistogram,
    RealtimeClock,
    SchedulingError,
    ThreadScheduling,
)
from guidectl.protocol.codec import get_codec
from guidectl.rig import load_profile

PROFILE = load_profile()
RESET = getattr(os, "SCHED_RESET_ON_FORK", 0)


def _policy() -> int:
    return os.sched_getscheduler(0) & ~RESET


def _fifo_allowed() -> bool:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except (OSError, AttributeError):
        return False
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return True


needs_fifo = pytest.mark.skipif(not _fifo_allowed(), reason="SCHED_FIFO not permitted here")


@pytest.fixture(autouse=True)
def _unfreeze_gc() -> Iterator[None]:
    """A real-time clock ``gc.freeze()``s at start; give the test process its collector
    back (frozen objects are invisible to ``gc.get_referrers``, which plugins use)."""
    yield
    gc.unfreeze()


# -- histogram ----------------------------------------------------------------------------
def test_histogram_percentiles_match_a_sorted_list():
    h = LatencyHistogram(max_us=1000)
    values = [(i * 7919) % 900_000 for i in range(1, 5001)]  # ns, scrambled
    for v in values:
        h.add(v)
    h.add(-5)  # counts as 0
    ordered = sorted([*values, 0])
    for q in (50, 90, 99):
        exact_us = ordered[math.ceil(q / 100 * len(ordered)) - 1] / 1000
        assert abs(h.percentile_us(q) - exact_us) <= 1.0
    h.add(5_000_000)  # beyond the top bin: the exact max
    assert h.percentile_us(100) == 5000.0
    h.reset()
    assert h.count == 0 and h.percentile_us(99) == 0.0


# -- SCHED_FIFO ---------------------------------------------------------------------------
@needs_fifo
def test_fifo_is_set_for_the_calling_thread_only_and_restored():
    seen: list[int] = []
    rt = ThreadScheduling(10)
    rt.enter()
    try:
        assert _policy() == os.SCHED_FIFO and os.sched_getparam(0).sched_priority == 10
        # a thread started now does not inherit it (SCHED_RESET_ON_FORK)
        t = threading.Thread(target=lambda: seen.append(_policy()))
        t.start()
        t.join()
    finally:
        rt.leave()
    assert seen == [os.SCHED_OTHER]
    assert _policy() == os.SCHED_OTHER and not rt.active


def test_bad_priorities_are_refused_by_name():
    for bad in (0, 100, 5.0, True, "80"):
        with pytest.raises(ConfigError, match="priority"):
            ThreadScheduling(bad)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="rt_priority"):
        LoopConfig(rt_priority=0)


@pytest.mark.integration
def test_the_os_refusing_fifo_is_a_clear_error():
    # an unprivileged process (uid nobody: no CAP_SYS_NICE, RLIMIT_RTPRIO 0) is refused
    code = (
        "import os, resource\n"
        "from guidectl.loop.timing import ThreadScheduling, SchedulingError\n"
        "resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))\n"
        "if os.getuid() == 0: os.setuid(65534)\n"
        "try:\n"
        "    ThreadScheduling(50).enter()\n"
        "except SchedulingError as e:\n"
        "    assert isinstance(e, PermissionError), e\n"
        "    print('refused:', e)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True
    )
    assert "refused: the OS refused SCHED_FIFO priority 50" in out.stdout
    assert issubclass(SchedulingError, PermissionError)


@needs_fifo
def test_a_late_fifo_loop_still_sleeps_every_cycle():
    """A SCHED_FIFO thread that never blocked would starve its core: even when every
    cycle overruns, each wait sleeps at least ``min_sleep_us`` (thread CPU time stops)."""
    clock = RealtimeClock(1000.0, rt_priority=10, min_sleep_us=200, freeze_gc=False)
    clock.start()
    blocked = []
    try:
        for _ in range(20):
            end = time.perf_counter() + 0.0015  # the cycle's work takes 1.5 periods
            while time.perf_counter() < end:
                pass
            wall0, cpu0 = time.perf_counter_ns(), time.thread_time_ns()
            clock.wait()
            blocked.append((time.perf_counter_ns() - wall0) - (time.thread_time_ns() - cpu0))
    finally:
        clock.finish()
    assert _policy() == os.SCHED_OTHER
    assert clock.overruns >= 15
    assert min(blocked) >= 150_000, blocked  # ns asleep in each wait (200 µs asked)


@needs_fifo
def test_the_loop_runs_in_fifo_and_gives_it_back():
    seen: list[int] = []
    fake = FakeRig()
    design = design_for_profile(PROFILE)
    loop = GuideLoop(fake, PROFILE, design.controller(), LoopConfig(rt_priority=20, rate_hz=1000.0))
    loop.run(0.05, on_cycle=lambda _loop, _t: seen.append(_policy()))
    assert seen and set(seen) == {os.SCHED_FIFO}
    assert _policy() == os.SCHED_OTHER
    assert loop.summary()["loop"]["rt_priority"] == 20


def test_default_scheduling_is_unchanged():
    fake = FakeRig()
    loop = GuideLoop(fake, PROFILE, design_for_profile(PROFILE).controller(), LoopConfig())
    seen: list[int] = []
    loop.run(0.02, on_cycle=lambda _loop, _t: seen.append(_policy()))
    assert set(seen) == {os.SCHED_OTHER}
    assert loop.summary()["loop"]["rt_priority"] is None


# -- receiving in the loop's thread -------------------------------------------------------
CODEC = get_codec()


def _frame(counter: int, position_um: float = 100.0, name: str = "EdgeSensor3") -> can.Message:
    fid, data = CODEC.encode(name, {"Position": position_um, "Status": "valid", "Counter": counter})
    return can.Message(arbitration_id=fid, data=data, is_extended_id=True)


@pytest.fixture
def virtual_pair(request) -> Iterator[tuple[VirtualLink, can.BusABC]]:
    channel = f"timing-{request.node.name}"
    link = VirtualLink(channel)
    peer = can.Bus(interface="virtual", channel=channel)
    try:
        yield link, peer
    finally:
        link.shutdown()
        peer.shutdown()


def test_receive_in_caller_stops_the_thread_and_pump_hands_frames_up(virtual_pair):
    link, peer = virtual_pair
    port = LinkPort(link, Plausibility.for_profile(PROFILE, 1e-3))
    with pytest.raises(LinkError, match="receive_in_caller"):
        link.pump(0.01)
    assert link.receive_in_caller(True) and link.caller_driven
    peer.send(_frame(1))
    time.sleep(0.05)
    assert link.latest("EdgeSensor3") is None  # nobody received it yet
    got = link.pump(0.5, until="EdgeSensor3")
    assert got is not None and got.signals["Counter"] == 1
    peer.send(_frame(1))  # the same counter again: refused by the port's per-frame check
    peer.send(_frame(2, 101.0))
    link.pump(0.1)
    assert port.rejected["EdgeSensor3:counter"] == 1
    assert port.read().heads[2].position == pytest.approx(101e-6)
    # wait_for pumps by itself when nobody else does
    threading.Timer(0.05, lambda: peer.send(_frame(3, 102.0))).start()
    latest = link.wait_for("EdgeSensor3", 2.0, lambda s: s["Counter"] == 3)
    assert latest.signals["Position"] == 102.0
    # and back to a receive thread
    assert not link.receive_in_caller(False)
    sent = time.monotonic()  # the receive thread may take it before wait_for runs
    peer.send(_frame(4))
    link.wait_for("EdgeSensor3", 5.0, lambda s: s["Counter"] == 4, since=sent)


def _thread_policy(thread: threading.Thread) -> tuple[int, int]:
    tid = thread.native_id
    assert tid is not None
    return os.sched_getscheduler(tid) & ~RESET, os.sched_getparam(tid).sched_priority


def _notifier_thread() -> threading.Thread:
    (thread,) = [t for t in threading.enumerate() if t.name.startswith("Notifier for bus")]
    return thread


@needs_fifo
def test_a_fifo_loop_runs_the_links_threads_one_priority_below_and_gives_it_back(virtual_pair):
    """The command goes out on the link's transmit thread, the samples come in on its
    receive thread: in a SCHED_FIFO run both run just below the loop thread, as a lab
    controller's I/O threads do, and go back to normal scheduling after the run."""
    link, peer = virtual_pair
    port = LinkPort(link, Plausibility.for_profile(PROFILE, 1e-3))
    design = design_for_profile(PROFILE)
    loop = GuideLoop(port, PROFILE, design.controller(), LoopConfig(rt_priority=20))
    seen: dict[str, list[tuple[int, int]]] = {"tx": [], "rx": []}
    k = [0]

    def each_cycle(_loop: GuideLoop, _t: float) -> None:
        k[0] += 1
        peer.send(_frame(k[0] % 16))  # the receive thread handles a frame every cycle
        if k[0] > 20:  # both threads have handled frames since the run began
            assert link._tx_thread is not None
            seen["tx"].append(_thread_policy(link._tx_thread))
            seen["rx"].append(_thread_policy(_notifier_thread()))

    loop.run(0.3, on_cycle=each_cycle)
    fifo = (os.SCHED_FIFO, 19)
    for name, policies in seen.items():
        # each switches when it next handles a frame (a loaded machine may run it a few
        # cycles late), and from then on stays one below the loop for the whole run
        first = policies.index(fifo) if fifo in policies else len(policies)
        assert first < len(policies) / 2, (name, policies)
        assert set(policies[first:]) == {fifo}, (name, policies)
    assert loop.summary()["loop"]["link_rt_priority"] == 19
    # after the run the threads go back as soon as they next handle a frame
    peer.send(_frame(1))
    link.send("CtrlHeartbeat", {"State": "running", "UptimeMs": 0})
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        if _thread_policy(link._tx_thread)[0] == _thread_policy(_notifier_thread())[0] == (
            os.SCHED_OTHER
        ):
            break
        time.sleep(0.01)
    assert _thread_policy(link._tx_thread)[0] == os.SCHED_OTHER
    assert _thread_policy(_notifier_thread())[0] == os.SCHED_OTHER
    assert link.worker_priority is None


def test_link_worker_priority_is_validated(virtual_pair):
    link, _peer = virtual_pair
    with pytest.raises(ConfigError, match="priority"):
        link.set_worker_priority(0)
    assert link.worker_priority is None


def test_pump_blocks_for_its_timeout_when_nothing_arrives_even_on_a_dead_link(virtual_pair):
    link, _peer = virtual_pair
    link.receive_in_caller(True)
    for _ in range(2):
        t0, cpu0 = time.perf_counter(), time.thread_time()
        assert link.pump(0.05) is None
        assert time.perf_counter() - t0 >= 0.045  # lower bound: it waited
        assert time.thread_time() - cpu0 < 0.02  # blocked, not spinning
        link._fail(OSError("gone"))  # the second round: a failed link sleeps it out


def _peer_sends(peer: can.BusABC, period: float, n: int, burst: int = 1) -> threading.Thread:
    def run() -> None:
        k = 0
        for _ in range(n):
            for _ in range(burst):
                k += 1
                peer.send(_frame(k % 16))
            time.sleep(period)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


def test_sample_triggered_clock_on_a_caller_driven_link(virtual_pair):
    link, peer = virtual_pair
    link.receive_in_caller(True)
    clock = SampleTriggeredClock(link, "EdgeSensor3", rate_hz=200.0)
    clock.timeout = 2.0  # a sample is never missed here: only a stalled sender could be late
    sender = _peer_sends(peer, 0.005, 60)
    clock.start()
    for _ in range(40):
        clock.wait()
    sender.join()
    s = clock.summary()
    assert s["receive"] == "loop thread"
    assert s["cycles"] == 40 and clock.missed == 0
    assert clock.lateness.count == 40


def test_a_flood_of_trigger_frames_cannot_make_the_loop_race(virtual_pair):
    link, peer = virtual_pair
    link.receive_in_caller(True)
    clock = SampleTriggeredClock(link, "EdgeSensor3", rate_hz=100.0)  # 5 ms apart at least
    sender = _peer_sends(peer, 0.001, 100, burst=5)
    clock.start()
    t0 = time.perf_counter()
    for _ in range(10):
        clock.wait()
    assert time.perf_counter() - t0 >= 10 * clock.min_interval * 0.9  # lower bound
    sender.join()
