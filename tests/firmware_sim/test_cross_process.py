"""firmware-sim in another process, reached through python-can's own clients."""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import time
from collections.abc import Callable

import can
import numpy as np
import pytest
import serial

from guidectl.link import open_link
from guidectl.link.base import RigLink
from guidectl.loop.clock import LockstepClock
from guidectl.physics import dynamics, static
from guidectl.protocol import get_codec
from guidectl.protocol.counters import CounterGen
from guidectl.protocol.messages import (
    ActuatorCommand,
    ActuatorMode,
    ExciterCommand,
    ExciterTarget,
    Heartbeat,
    NodeState,
    SimControl,
)
from guidectl.rig import load_profile
from guidectl.rig.virtual import VirtualRig
from guidectl.units import INCH

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

PROFILE = load_profile()
GUIDE = PROFILE.guide()


def _um(link: RigLink, name: str, signal: str) -> float:
    latest = link.latest(name)
    assert latest is not None, name
    return float(latest.signals[signal]) * 1e-6


class ContractController:
    """The controller's side of the rig contract (docs/protocol.md, "Firmware rules"):
    each ActuatorCommand's counter steps by one, a CtrlHeartbeat every 100 ms sim time."""

    def __init__(self, link: RigLink) -> None:
        self.link = link
        self.cmd = CounterGen()
        self.hb = CounterGen()
        self.sim_us = 0
        self._next_hb_us = 0

    def command(self, stroke: float) -> None:
        if self.sim_us >= self._next_hb_us:
            self.link.send(
                "CtrlHeartbeat",
                Heartbeat(NodeState.RUNNING, self.sim_us * 1e-6, counter=next(self.hb)),
            )
            self._next_hb_us = self.sim_us + 100_000
        self.link.send(
            "ActuatorCommand",
            ActuatorCommand(
                stroke, enable=True, mode=ActuatorMode.POSITION, counter=next(self.cmd)
            ),
        )

    def step(self, clock: LockstepClock, step_us: int) -> int:
        self.sim_us += step_us
        return clock.step(step_us)


def test_steady_state_web_shift_matches_static_theory(lockstep_rig) -> None:
    """Command a stroke over the link; the web at the guide roller settles at
    K_c L theta_r(d) -- the static steering factor times the roller shift."""
    _rig, link = lockstep_rig
    clock = LockstepClock(link)
    ctrl = ContractController(link)
    d = 0.5 * INCH
    for _ in range(60):  # 6 s in 100 ms steps, re-sending the command (watchdog)
        ctrl.command(d)
        ctrl.step(clock, 100_000)
    stroke = _um(link, "SliderFeedback", "Stroke")
    assert stroke == pytest.approx(d, abs=1.5e-6)
    span = PROFILE.entering_span()
    expected = static.curvature_factor(span.KL) * span.length * GUIDE.roller_angle(d)
    assert _um(link, "EdgeSensor2", "Position") == pytest.approx(expected, abs=1.5e-6)
    assert clock.sim_time == pytest.approx(6.0)


def test_open_loop_plant_matches_second_order_theory(lockstep_rig) -> None:
    """Oscillate the test guide (ExciterCommand, omega T1 locked to speed), record the
    slider and the web at the roller over the link, compare Y_L/Z with Eq. 4.4.4: 1 %."""
    _rig, link = lockstep_rig
    clock = LockstepClock(link)
    ctrl = ContractController(link)
    wT1, amp = 1.0, 0.05 * INCH
    ctrl.command(0.0)
    link.send(
        "ExciterCommand",
        ExciterCommand(amp, omega_t1=wT1, enable=True, target=ExciterTarget.STEERING_GUIDE),
    )
    span = PROFILE.entering_span()
    w = wT1 / span.T1
    step_us = 2000
    for _ in range(1500):  # settle 3 s
        ctrl.command(0.0)
        ctrl.step(clock, step_us)
    n = round(2 * (2 * math.pi / w) / (step_us * 1e-6))
    t, z, y = [], [], []
    for _ in range(n):
        ctrl.command(0.0)
        t.append(ctrl.step(clock, step_us) * 1e-6)
        z.append(GUIDE.lateral_displacement(_um(link, "SliderFeedback", "Stroke")))
        y.append(_um(link, "EdgeSensor2", "Position"))
    t_arr = np.array(t)
    basis = np.exp(-1j * w * t_arr)
    ratio = np.sum(np.array(y) * basis) / np.sum(np.array(z) * basis)
    ref = complex(dynamics.steering_guide(span.KL, span.T1, span.length / GUIDE.L1)(1j * w))
    assert abs(ratio) == pytest.approx(abs(ref), rel=0.01)
    assert math.degrees(np.angle(ratio / ref)) == pytest.approx(0.0, abs=1.5)


def test_two_socketcand_clients_both_receive_every_frame(realtime_socketcand) -> None:
    cfg = realtime_socketcand.link_config()
    kind = cfg.pop("kind")
    with open_link(kind, **cfg) as a, open_link(kind, **cfg) as b:
        time.sleep(0.3)
        seen_a: list[tuple[str, int]] = []
        seen_b: list[tuple[str, int]] = []
        end = time.monotonic() + 0.5
        while time.monotonic() < end:
            for link, seen in ((a, seen_a), (b, seen_b)):
                while (m := link.recv(timeout=0)) is not None:
                    if m.name == "EdgeSensor1":
                        seen.append((m.name, int(m.signals["Counter"])))
            time.sleep(0.005)
        assert len(seen_a) > 300
        # same sequence of rolling counters, no frame missing on either client
        k = min(len(seen_a), len(seen_b)) - 20
        sa, sb = [c for _, c in seen_a], [c for _, c in seen_b]
        offset = next(
            i for i in range(20) if sa[i : i + 30] == sb[:30] or sb[i : i + 30] == sa[:30]
        )
        assert offset >= 0
        diffs_a = [(y - x) % 16 for x, y in zip(sa, sa[1:], strict=False)]
        diffs_b = [(y - x) % 16 for x, y in zip(sb, sb[1:], strict=False)]
        assert set(diffs_a[:k]) == {1} and set(diffs_b[:k]) == {1}
        # and a client's command reaches the other client (bus semantics)
        sent = time.monotonic()  # before the send: b may receive it before wait_for runs
        a.send("ActuatorCommand", ActuatorCommand(1e-4, enable=False))
        assert b.wait_for("ActuatorCommand", 5.0, since=sent) is not None


def _final_stats(rig: VirtualRig) -> dict:
    rig.stop()
    lines = [ln for ln in rig.stderr_text().splitlines() if ln.startswith("{")]
    return json.loads(lines[-1])


def test_malformed_socketcand_input_is_counted_and_refused() -> None:
    rig = VirtualRig("socketcand", clock="realtime", extra_args=["--no-noise"])
    rig.start()
    try:
        host, port = rig.info["host"], rig.info["port"]
        with socket.create_connection((host, port), timeout=2) as s:
            assert s.recv(64) == b"< hi >"
            s.sendall(b"< open nosuchbus >")
            assert b"error" in s.recv(64)
            assert s.recv(64) == b""  # socketcand closes after a wrong bus name
        with socket.create_connection((host, port), timeout=2) as s:
            assert s.recv(64) == b"< hi >"
            s.sendall(b"< send 100 1 01 >")  # before open
            assert b"error" in s.recv(64)
            s.sendall(b"< open rig >")
            assert s.recv(64) == b"< ok >"
            s.sendall(b"< send 100 2 01 >")  # BCM mode: a bad frame is answered
            assert b"error" in s.recv(64)
            s.sendall(b"< rawmode >")
            time.sleep(0.1)
            for bad in (
                b"< send 12G 1 00 >",
                b"< send 100 3 01 02 >",
                b"< bogus >",
                b"garbage-without-brackets",
                b"< send 7EE 1 00 >",
                b"< send 080 1 00 >",  # an 11-bit frame (CANopen SYNC's ID): unknown
                b"< send 03FC06A0 1 00 >",  # ActuatorCommand with 1 byte
            ):
                s.sendall(bad)
                time.sleep(0.02)
        cfg = rig.link_config()
        with open_link(cfg.pop("kind"), **cfg) as link:  # the sim is still serving
            assert link.wait_for("EdgeSensor3", 2.0)
        stats = _final_stats(rig)
    finally:
        rig.stop()
    transport = stats["transport_rejected"]
    for reason in (
        "bad_channel",
        "before_open",
        "bad_hex",
        "bad_length",
        "unknown_command",
        "garbage",
    ):
        assert transport.get(reason, 0) >= 1, (reason, transport)
    node = stats["stats"]["rejected"]
    assert node.get("unknown_id", 0) >= 2  # 0x7EE, 0x080 (11-bit) are not in rig.dbc
    assert node.get("bad_dlc", 0) >= 1  # ActuatorCommand with 1 byte


def test_malformed_slcan_and_serial_input_is_counted_and_refused() -> None:
    for link_kind, payloads in [
        (
            "slcan",
            [
                b"O\r",
                b"t12\r",
                b"tXYZ1AA\r",
                b"t1009" + b"00" * 9 + b"\r",
                b"Q\r",
                b"t7EE100\r",
                b"t0801AA\r",
                b"T03FC00801AA\r",
            ],
        ),
        ("serial", [b"\x05\x01\x02\x03\x00", b"\xff" * 40 + b"\x00", os.urandom(200) + b"\x00"]),
    ]:
        rig = VirtualRig(link_kind, clock="realtime", extra_args=["--no-noise"])
        rig.start()
        try:
            with serial.serial_for_url(rig.info["tty"], timeout=0.1) as port:
                for p in payloads:
                    port.write(p)
                    time.sleep(0.02)
                port.read(4096)
            cfg = rig.link_config()
            with open_link(cfg.pop("kind"), **cfg) as link:
                assert link.wait_for("EdgeSensor1", 2.0)
            stats = _final_stats(rig)
        finally:
            rig.stop()
        total = sum(stats["transport_rejected"].values()) + sum(stats["stats"]["rejected"].values())
        assert total >= len(payloads) - 1, (link_kind, stats)


def test_non_loopback_bind_is_refused() -> None:
    rig = VirtualRig("socketcand", extra_args=["--host", "0.0.0.0"])
    with pytest.raises(Exception, match="loopback"):
        rig.start()
    rig.stop()


def test_simweb_scripts_speed_tension_and_upstream_error(lockstep_rig) -> None:
    from guidectl.protocol.messages import SimWeb

    _rig, link = lockstep_rig
    clock = LockstepClock(link)
    link.send("SimWeb", SimWeb(5.0, 150.0, 2e-3))
    for _ in range(40):
        clock.step(50_000)
    web = link.latest("WebState").signals
    assert float(web["Speed"]) == pytest.approx(5000)
    assert float(web["Tension"]) == pytest.approx(150.0)
    assert _um(link, "EdgeSensor1", "Position") == pytest.approx(2e-3, abs=2e-6)


def _poll(done: Callable[[], bool], timeout: float) -> bool:
    """True once ``done()`` is, False after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while not done():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


def test_python_can_logger_records_alongside_the_controller(realtime_socketcand, tmp_path) -> None:
    """`python -m can.logger -i socketcand ...` as a recorder next to a controller link."""
    import subprocess
    import sys

    info = realtime_socketcand.info
    out = tmp_path / "rec.asc"
    rec = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "can.logger",
            "-i",
            "socketcand",
            "-c",
            info["channel"],
            "--bus-kwargs",
            f"host={info['host']}",
            f"port={info['port']}",
            "-f",
            str(out),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    command_id = f" {get_codec().frame_id('ActuatorCommand'):X}x "  # as ASC writes it
    try:
        cfg = realtime_socketcand.link_config()
        with open_link(cfg.pop("kind"), **cfg) as link:
            assert link.wait_for("EdgeSensor3", 5.0)
            # the logger is recording once its file grows (its start-up is slow under load)
            assert _poll(lambda: out.exists() and out.stat().st_size > 4096, 30.0), "no log"
            link.send("ActuatorCommand", ActuatorCommand(1e-4, enable=False))
            assert _poll(lambda: command_id in out.read_text(errors="replace"), 30.0)
    finally:
        rec.send_signal(signal.SIGINT)  # can.logger closes its file on Ctrl-C, not SIGTERM
        try:
            rec.wait(10)
        except subprocess.TimeoutExpired:
            rec.kill()
            rec.wait(10)
    frames = list(can.LogReader(str(out)))
    ids = {m.arbitration_id for m in frames}
    assert len(frames) > 500
    codec = get_codec()
    wanted = {codec.frame_id(n) for n in ("EdgeSensor3", "SliderFeedback", "ActuatorCommand")}
    assert wanted <= ids  # the rig's frames and the controller's command
    assert all(m.is_extended_id for m in frames if m.arbitration_id in wanted)


def test_a_client_that_stops_reading_does_not_stall_the_rig(realtime_socketcand) -> None:
    """A stalled peer is dropped; the rig and the other clients carry on without a gap."""
    host, port = realtime_socketcand.info["host"], realtime_socketcand.info["port"]
    stalled = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    stalled.connect((host, port))
    try:
        assert stalled.recv(64) == b"< hi >"
        stalled.sendall(b"< open rig >")
        assert stalled.recv(64) == b"< ok >"
        stalled.sendall(b"< rawmode >")
        assert stalled.recv(64) == b"< ok >"
        # ... and never reads again
        cfg = realtime_socketcand.link_config()
        with open_link(cfg.pop("kind"), **cfg) as link:
            counters: list[int] = []
            end = time.monotonic() + 6.0
            while time.monotonic() < end:
                m = link.recv(timeout=0.1)
                if m is not None and m.name == "SliderFeedback":
                    counters.append(int(m.signals["Counter"]))
            assert len(counters) > 3000  # 1 kHz for 6 s, less start-up
            gaps = sum((b - a) % 16 != 1 for a, b in zip(counters, counters[1:], strict=False))
            assert gaps <= 2, gaps
        # the server has hung up on it: what is left in the buffers ends in EOF
        stalled.settimeout(1.0)
        closed, end = False, time.monotonic() + 5.0
        while not closed and time.monotonic() < end:
            try:
                closed = stalled.recv(1 << 16) == b""
            except OSError:
                closed = True
        assert closed
    finally:
        stalled.close()
    stats = _final_stats(realtime_socketcand)
    assert stats["dropped_clients"].get("too_slow") == 1


def test_python_can_client_survives_frames_the_server_refuses(realtime_socketcand) -> None:
    """A refused send in raw mode gets no ``< error >`` reply (python-can would choke on it)."""
    info = realtime_socketcand.info
    with can.Bus(
        interface="socketcand", host=info["host"], port=info["port"], channel=info["channel"]
    ) as bus:
        bus.send(can.Message(arbitration_id=0x123, is_remote_frame=True, dlc=2, data=b""))
        got = [bus.recv(timeout=1.0) for _ in range(50)]
        assert all(m is not None and not m.is_error_frame for m in got)
    stats = _final_stats(realtime_socketcand)
    assert stats["transport_rejected"].get("bad_length", 0) >= 1


def test_serial_corruption_is_damage_on_the_wire_caught_by_the_framing() -> None:
    """On the serial link, ``corrupt_frames`` also damages bytes on the wire: the link's
    CRC / COBS checks refuse them (counted), and the stream resynchronises."""
    rig = VirtualRig("serial", clock="realtime", extra_args=["--no-noise"])
    rig.start()
    try:
        cfg = rig.link_config()
        with open_link(cfg.pop("kind"), **cfg) as link:
            assert link.wait_for("EdgeSensor3", 2.0)
            link.send("SimControl", SimControl.inject("corrupt_frames", 1, duration_ms=500))
            time.sleep(1.0)
            t0 = time.monotonic()
            assert link.wait_for("EdgeSensor3", 2.0, since=t0)  # still decoding afterwards
            stats = link.stats
    finally:
        rig.stop()
    framing = stats.framing_rejected
    assert framing.get("bad_crc", 0) + framing.get("bad_cobs", 0) >= 20, framing
    assert sum(stats.rx_rejected.values()) >= 20, stats.rx_rejected  # the CAN-level kinds
