"""Serial link: loop://, pty, socket://, framing rejects, failures, back-pressure, and a
scripted port that must be fully consumed (pymeasure ``expected_protocol`` style)."""

from __future__ import annotations

import contextlib
import os
import socket
import threading
import time
from collections.abc import Iterator

import pytest
from link_rigs import LOOPBACK, SerialPtyRig

from guidectl.errors import ConfigError, LinkError
from guidectl.link import open_link
from guidectl.link.serial_link import SerialLink
from guidectl.protocol import FrameDecoder, encode_frame, get_codec
from guidectl.protocol.messages import SimControl

pytestmark = pytest.mark.timeout(30)

CODEC = get_codec()
EDGE = {"Position": -1234, "Status": "saturated", "Counter": 5}
HEARTBEAT = {"State": "running", "Counter": 0, "UptimeMs": 100}


@pytest.fixture
def pty_pair() -> Iterator[tuple[SerialLink, SerialPtyRig]]:
    rig = SerialPtyRig()
    link = open_link("serial", url=rig.path)
    yield link, rig
    link.shutdown()
    rig.close()


def test_loop_url_hears_itself():
    with open_link("serial", url="loop://") as link:
        assert link.send("EdgeSensor1", EDGE)
        got = link.recv(2.0)
        # the link stamps its own rolling counter (the first is 0)
        assert (got.name, got.signals) == ("EdgeSensor1", {**EDGE, "Counter": 0})
        assert link.latest("EdgeSensor1").signals == {**EDGE, "Counter": 0}
        assert link.age("EdgeSensor1") >= 0
        for counter in range(1, 4):
            link.send("EdgeSensor1", {**EDGE, "Counter": counter})
        link.wait_for("EdgeSensor1", 2.0, lambda s: s["Counter"] == 3, since=0.0)
        stats = link.stats
        assert stats.tx_messages == 4 and stats.rx_messages == 4
        assert stats.seq_lost == 0 and sum(stats.framing_rejected.values()) == 0
        assert link.describe() == "serial:loop://"
    assert link.closed
    link.shutdown()  # again: no error


def test_the_first_frame_starts_with_a_delimiter_then_plain_frames(pty_pair):
    link, rig = pty_pair
    link.send("CtrlHeartbeat", HEARTBEAT)
    link.send("CtrlHeartbeat", {**HEARTBEAT, "Counter": 1})
    assert link.flush(2.0)
    wire = b""
    while len(wire) < 2 * 12 + 1:
        wire += rig.read_available(2.0)
    can_id, data = CODEC.encode("CtrlHeartbeat", HEARTBEAT)
    expected = b"\x00" + encode_frame(0, can_id, data)
    expected += encode_frame(1, *CODEC.encode("CtrlHeartbeat", {**HEARTBEAT, "Counter": 1}))
    assert wire == expected


def test_framing_rejects_and_seq_gaps_are_counted(pty_pair):
    link, rig = pty_pair
    can_id, data = CODEC.encode("EdgeSensor1", EDGE)
    good = encode_frame(0, can_id, data)
    corrupt = bytearray(encode_frame(1, can_id, data))
    corrupt[7] ^= 0x40  # one bit flipped in the payload
    rig.write(b"noise\x00" + bytes(corrupt) + b"\x11" * 40 + b"\x00" + good)
    rig.write(encode_frame(5, can_id, data))  # seq 1..4 never arrive
    link.wait_for("EdgeSensor1", 2.0, since=0.0)
    assert link.recv(2.0) is not None and link.recv(2.0) is not None
    stats = link.stats
    assert stats.framing_rejected == {
        "bad_cobs": 1,
        "bad_crc": 1,
        "truncated": 0,
        "too_long": 1,
        "bad_dlc": 0,
        "bad_id": 0,
    }
    assert stats.seq_lost == 4
    assert stats.rx_messages == 2 and stats.rx_rejected == {}
    assert stats.counter_repeats == {"EdgeSensor1": 1}
    rig.write(encode_frame(5, can_id, data))  # the same frame again: a duplicate, not 255 lost
    assert link.recv(2.0) is not None
    assert link.stats.seq_lost == 4 and link.stats.seq_repeats == 1


def test_rig_going_away_fails_the_link(pty_pair):
    link, rig = pty_pair
    rig.send("EdgeSensor1", EDGE)
    assert link.recv(2.0) is not None
    rig.close()  # both pty ends of the rig gone: reads now fail with EIO
    with pytest.raises(LinkError):
        link.recv(5.0)
    assert link.stats.link_error is not None
    assert link.latest("EdgeSensor1").signals == EDGE  # the last values stay readable
    with pytest.raises(LinkError):
        link.send("CtrlHeartbeat", HEARTBEAT)


def test_send_never_blocks_on_an_undrained_port():
    rig = SerialPtyRig()  # never reads: the pty fills up (about 16 kB)
    # a send() that waited for the port would take the whole 0.5 s write timeout: bounding
    # the worst send() by half of it tells the two apart without timing a busy machine's
    # scheduler (a single 20 ms preemption among ~1000 sends is no block)
    link = open_link("serial", url=rig.path, tx_queue_size=8, write_timeout=0.5, drain_timeout=0.2)
    try:
        worst = 0.0
        refused = 0
        deadline = time.monotonic() + 10.0
        counter = 0
        while link.stats.tx_errors == 0 and time.monotonic() < deadline:
            t0 = time.perf_counter()
            # an event message: each one queues (a cyclic one would replace its waiting frame)
            ok = link.send("SimControl", SimControl.clear_faults(counter % 256))
            worst = max(worst, time.perf_counter() - t0)
            counter += 1
            if not ok:
                refused += 1
                time.sleep(0.001)
        stats = link.stats
        assert stats.tx_errors >= 1, "the pty never filled up"  # a write timed out
        assert stats.tx_messages * 12 > 8000  # several kB went out before that
        assert refused > 0 and stats.tx_dropped == refused
        # liveness: a send() takes ~0.1 ms; one that waited on the port takes the write timeout
        assert worst < 0.25, f"send() blocked for {worst * 1e3:.1f} ms"
    finally:
        link.shutdown()
        rig.close()
    # shutdown() returned although the pty was never drained, and took its threads with it
    assert not link._tx_thread.is_alive() and not link._reader.is_alive()


class _TcpRig:
    """The framing over TCP on 127.0.0.1 (for pyserial's socket:// URL)."""

    def __init__(self) -> None:
        self.server = socket.create_server((LOOPBACK, 0))
        self.port = self.server.getsockname()[1]
        self.conn: socket.socket | None = None
        self._thread = threading.Thread(target=self._accept, daemon=True)
        self._thread.start()

    def _accept(self) -> None:
        self.server.settimeout(10)
        self.conn, _ = self.server.accept()

    def ready(self) -> socket.socket:
        self._thread.join(10)
        assert self.conn is not None
        return self.conn

    def close(self) -> None:
        for sock in (self.conn, self.server):
            if sock is not None:
                with contextlib.suppress(OSError):
                    sock.close()


def test_socket_url():
    rig = _TcpRig()
    link = open_link("serial", url=f"socket://{LOOPBACK}:{rig.port}")
    try:
        conn = rig.ready()
        conn.sendall(encode_frame(0, *CODEC.encode("EdgeSensor2", EDGE)))
        assert link.recv(2.0).name == "EdgeSensor2"
        link.send("CtrlHeartbeat", HEARTBEAT)
        decoder = FrameDecoder()
        conn.settimeout(2.0)
        frames = []
        while not frames:
            frames = decoder.feed(conn.recv(100))
        assert CODEC.decode(frames[0].can_id, frames[0].data) == ("CtrlHeartbeat", HEARTBEAT)
        conn.close()  # pyserial: "socket disconnected"
        with pytest.raises(LinkError):
            link.recv(5.0)
    finally:
        link.shutdown()
        rig.close()


@pytest.mark.parametrize(
    ("config", "error"),
    [
        ({}, ConfigError),
        ({"url": ""}, ConfigError),
        ({"url": "loop://", "port": "/dev/ttyS0"}, ConfigError),
        ({"url": "loop://", "read_timeout": -1}, ConfigError),
        ({"url": "loop://", "baudrate": -5}, ConfigError),
        ({"url": "loop://", "tx_queue_size": 0}, ConfigError),
        ({"url": "/dev/guidectl-no-such-tty"}, LinkError),
        ({"url": "nosuchscheme://x"}, ConfigError),
    ],
)
def test_bad_configuration(config, error):
    with pytest.raises(error):
        open_link("serial", **config)


# -- scripted port ------------------------------------------------------------------------
class ScriptedPort:
    """A pyserial-like port that expects exactly the scripted writes, in order, and
    makes each exchange's reply readable once its write has been seen."""

    def __init__(self, exchanges: list[tuple[bytes, bytes]]) -> None:
        self.exchanges = list(exchanges)
        self.name = "scripted"
        self._rx = bytearray()
        self._written = bytearray()
        self._cond = threading.Condition()
        self.errors: list[str] = []
        self.closed = False

    @property
    def in_waiting(self) -> int:
        with self._cond:
            return len(self._rx)

    def read(self, size: int = 1) -> bytes:
        with self._cond:
            if not self._rx:
                self._cond.wait(0.02)
            data, self._rx[:] = bytes(self._rx[:size]), self._rx[size:]
            return data

    def write(self, data: bytes) -> int:
        with self._cond:
            self._written += data
            while self.exchanges and self._written.startswith(self.exchanges[0][0]):
                expected, reply = self.exchanges.pop(0)
                del self._written[: len(expected)]
                self._rx += reply
                self._cond.notify_all()
            if self._written and not any(
                e[0].startswith(bytes(self._written)) for e in self.exchanges[:1]
            ):
                self.errors.append(f"unexpected write {bytes(self._written).hex(' ')}")
                self._written.clear()
        return len(data)

    def cancel_read(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def close(self) -> None:
        self.closed = True


@contextlib.contextmanager
def expected_protocol(exchanges: list[tuple[bytes, bytes]]) -> Iterator[SerialLink]:
    port = ScriptedPort(exchanges)
    link = SerialLink(serial_port=port)
    try:
        yield link
        assert link.flush(2.0)
    finally:
        link.shutdown()
    assert port.closed
    assert not port.errors, port.errors
    assert not port.exchanges, f"exchanges left over: {port.exchanges}"


def frame(seq: int, name: str, signals: dict, lead: bool = False) -> bytes:
    return (b"\x00" if lead else b"") + encode_frame(seq, *CODEC.encode(name, signals))


def test_scripted_heartbeat_exchange():
    rig_hb = {"State": "ready", "Counter": 3, "UptimeMs": 5000}
    script = [
        (frame(0, "CtrlHeartbeat", HEARTBEAT, lead=True), frame(0, "RigHeartbeat", rig_hb)),
        (frame(1, "CtrlHeartbeat", {**HEARTBEAT, "Counter": 1}), b""),
    ]
    with expected_protocol(script) as link:
        t0 = time.monotonic()
        link.send("CtrlHeartbeat", HEARTBEAT)
        assert link.wait_for("RigHeartbeat", 2.0, since=t0).signals == rig_hb
        link.send("CtrlHeartbeat", {**HEARTBEAT, "Counter": 1})


def test_scripted_exchange_detects_a_wrong_write():
    script = [(frame(0, "CtrlHeartbeat", HEARTBEAT, lead=True), b"")]
    with pytest.raises(AssertionError, match="unexpected write"), expected_protocol(script) as link:
        link.send("CtrlHeartbeat", {**HEARTBEAT, "State": "fault"})


def test_scripted_exchange_left_over_fails():
    script = [(frame(0, "CtrlHeartbeat", HEARTBEAT, lead=True), b"")]
    with pytest.raises(AssertionError, match="left over"), expected_protocol(script):
        pass


def test_pty_path_from_os_openpty_directly():
    master, slave = os.openpty()
    try:
        with open_link("serial", url=os.ttyname(slave)) as link:
            os.write(master, frame(9, "WebState", {"Speed": 1500, "Tension": 120.5, "Counter": 2}))
            got = link.recv(2.0)
            assert got.name == "WebState" and got.signals["Speed"] == 1500
    finally:
        os.close(master)
        os.close(slave)
