"""The socketcand server cannot be knocked over: limits, dropped clients, BCM mode.

The clients here are raw TCP sockets speaking socketcand's doc/protocol.md and
python-can's own ``socketcand`` interface (not written here).
"""

from __future__ import annotations

import contextlib
import logging
import socket
import threading
import time
from collections.abc import Iterator

import can
import pytest

from firmware_sim.transports import SocketcandServerBus
from guidectl.rig.virtual import VirtualRig


@pytest.fixture
def server() -> Iterator[SocketcandServerBus]:
    bus = SocketcandServerBus(channel="rig", max_clients=3, handshake_timeout=0.5)
    try:
        yield bus
    finally:
        bus.shutdown()


def _connect(bus: SocketcandServerBus) -> socket.socket:
    s = socket.create_connection((bus.host, bus.port), timeout=3)
    return s


def _read_until(s: socket.socket, text: bytes, timeout: float = 3.0) -> bytes:
    buf = b""
    end = time.monotonic() + timeout
    while text not in buf and time.monotonic() < end:
        try:
            chunk = s.recv(4096)
        except TimeoutError:
            break
        if not chunk:
            break
        buf += chunk
    return buf


def _closed(s: socket.socket, timeout: float = 3.0) -> bool:
    s.settimeout(timeout)
    try:
        while True:
            chunk = s.recv(4096)
            if not chunk:
                return True
    except (TimeoutError, ConnectionResetError):
        return False


def test_connection_limit(server: SocketcandServerBus) -> None:
    held = [_connect(server) for _ in range(3)]
    try:
        for s in held:
            assert _read_until(s, b"< hi >") == b"< hi >"
        extra = _connect(server)
        assert b"< error too many clients >" in _read_until(extra, b">")
        assert _closed(extra)
        extra.close()
        assert server.dropped_clients["limit"] == 1
    finally:
        for s in held:
            s.close()


def test_idle_client_dropped_in_bounded_time(server: SocketcandServerBus) -> None:
    s = _connect(server)
    assert _read_until(s, b"< hi >") == b"< hi >"
    # liveness: handshake_timeout 0.5 s (+ the 0.1 s poll); a server that kept it never closes
    assert _closed(s, timeout=10.0)
    s.close()
    time.sleep(0.1)
    assert server.dropped_clients["idle"] == 1


def test_wrong_bus_name_closes(server: SocketcandServerBus) -> None:
    s = _connect(server)
    _read_until(s, b"< hi >")
    s.sendall(b"< open can7 >")
    assert b"< error could not open bus >" in _read_until(s, b"bus >")
    assert _closed(s)
    s.close()


@pytest.mark.parametrize("mode", ["controlmode", "isotpmode"])
def test_unsupported_modes_are_answered(server: SocketcandServerBus, mode: str) -> None:
    s = _connect(server)
    try:
        _read_until(s, b"< hi >")
        s.sendall(b"< open rig >")
        assert _read_until(s, b"< ok >") == b"< ok >"
        s.sendall(f"< {mode} >".encode())
        reply = _read_until(s, b">")
        assert reply.startswith(b"< error ") and mode.encode() in reply
        s.sendall(b"< rawmode >")  # still usable; and in raw mode the error also comes
        assert _read_until(s, b"< ok >") == b"< ok >"
        s.sendall(f"< {mode} >".encode())
        assert b"< error " in _read_until(s, b"rig")
    finally:
        s.close()


def _bcm_client(bus: SocketcandServerBus) -> socket.socket:
    s = _connect(bus)
    assert _read_until(s, b"< hi >") == b"< hi >"
    s.sendall(b"< open rig >")
    assert _read_until(s, b"< ok >") == b"< ok >"
    return s


def _processed(bcm: socket.socket) -> None:
    """Return once the server has handled every command sent before: it answers one
    client's commands in order, so the error reply to a refused job (faster than 1 ms)
    comes after them."""
    bcm.sendall(b"< add 0 10 125 0 >")
    assert b"< error " in _read_until(bcm, b"< error "), "no reply from the server"


def _frames(bus: SocketcandServerBus, can_id: int, n: int, timeout: float) -> list[can.Message]:
    """The next ``n`` frames with ``can_id`` the server's bus receives (fewer after
    ``timeout`` s)."""
    got: list[can.Message] = []
    deadline = time.monotonic() + timeout
    while len(got) < n and (left := deadline - time.monotonic()) > 0:
        m = bus.recv(left)
        if m is not None and m.arbitration_id == can_id:
            got.append(m)
    return got


def test_bcm_mode_send_add_update_delete_subscribe(server: SocketcandServerBus) -> None:
    raw = can.Bus(interface="socketcand", host=server.host, port=server.port, channel="rig")
    bcm = _bcm_client(server)
    try:
        # < send > in BCM mode reaches the bus (the rig) and raw clients
        bcm.sendall(b"< send 123 2 11 22 >")
        m = server.recv(2.0)
        assert m is not None and m.arbitration_id == 0x123 and bytes(m.data) == b"\x11\x22"
        got = raw.recv(2.0)
        assert got is not None and got.arbitration_id == 0x123
        # < add > a 10 ms job; < update > its data; < delete > it
        t_add = time.time()
        bcm.sendall(b"< add 0 10000 124 1 aa >")
        stamps = [m.timestamp for m in _frames(server, 0x124, 20, 5.0) if m.data == b"\xaa"]
        assert len(stamps) == 20
        # on the 10 ms grid from the add, never bunched (the frames' own send times, not
        # this test's sleeps: a stalled test reads a backlog, a stalled server skips)
        # lower bound: n frames on the grid need n - 1 periods since the add
        assert len(stamps) <= (stamps[-1] - t_add) / 0.010 + 1.5, stamps
        bcm.sendall(b"< update 124 1 bb >")
        _processed(bcm)
        got = [bytes(m.data) for m in _frames(server, 0x124, 5, 3.0)]
        assert got[-2:] == [b"\xbb", b"\xbb"], got  # (one frame may already be on its way)
        bcm.sendall(b"< delete 124 >")
        _processed(bcm)
        late = []
        while (m := server.recv(0.3)) is not None:
            late.append(m)
        assert len(late) <= 1, late  # at most the one already on its way, then silence
        # < subscribe > only the named id comes back; < unsubscribe > stops it
        bcm.sendall(b"< subscribe 0 0 321 >")
        _processed(bcm)
        server.send(can.Message(arbitration_id=0x320, data=b"\x01", is_extended_id=False))
        server.send(can.Message(arbitration_id=0x321, data=b"\x02", is_extended_id=False))
        reply = _read_until(bcm, b"02 >")
        assert b"< frame 321 " in reply and b"320" not in reply
        bcm.sendall(b"< unsubscribe 321 >")
        _processed(bcm)
        server.send(can.Message(arbitration_id=0x321, data=b"\x03", is_extended_id=False))
        bcm.settimeout(0.3)
        with contextlib.suppress(TimeoutError):
            assert b"321" not in bcm.recv(4096)
        # bounds: a job faster than 1 ms is refused with an error
        bcm.settimeout(3)
        bcm.sendall(b"< add 0 10 125 0 >")
        assert b"< error " in _read_until(bcm, b">")
    finally:
        bcm.close()
        raw.shutdown()


def _attack(host: str, port: int, n: int) -> list[socket.socket]:
    """``n`` clients that connect, enter raw mode when let in, and never read again."""
    socks = []
    for _ in range(n):
        with contextlib.suppress(OSError):
            s = socket.create_connection((host, port), timeout=1)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            with contextlib.suppress(OSError):
                s.sendall(b"< open rig >< rawmode >")
            socks.append(s)
    return socks


def _rate(bus: can.BusABC, seconds: float) -> float:
    """Frames per second of the rig's own clock (the frames' timestamps), not the
    client's read loop: a backlog being caught up does not count as a higher rate."""
    stamps = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        m = bus.recv(0.05)
        if m is not None:
            stamps.append(m.timestamp)
    if len(stamps) < 2 or stamps[-1] <= stamps[0]:
        return 0.0
    return (len(stamps) - 1) / (stamps[-1] - stamps[0])


@pytest.mark.integration
def test_200_non_reading_clients_do_not_starve_a_good_client() -> None:
    # python-can's socketcand client logs a warning whenever a TCP read ends inside a
    # frame; at 6 000 frames/s, captured by pytest, that logging alone slows the good
    # client below the rig's rate (guidectl's own link silences it the same way)
    logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.ERROR)
    rig = VirtualRig("socketcand", clock="realtime", extra_args=["--no-noise"])
    rig.start()
    socks: list[socket.socket] = []
    try:
        host, port = rig.info["host"], rig.info["port"]
        good = can.Bus(interface="socketcand", host=host, port=port, channel="rig")
        try:
            _rate(good, 1.0)  # warm up
            base = _rate(good, 3.0)
            assert base > 1000, base
            # the attack runs beside the good client, which keeps reading all along (a
            # client that itself stops reading while 200 connects go through is rightly
            # dropped as too slow)
            attacker = threading.Thread(target=lambda: socks.extend(_attack(host, port, 200)))
            attacker.start()
            during = _rate(good, 3.0)
            attacker.join(60)
            after = _rate(good, 2.0)
        finally:
            good.shutdown()
        for s in socks:
            s.close()
        socks = []
        rig.stop()
    finally:
        for s in socks:
            s.close()
        rig.stop()
    print(f"good client: {base:.0f} frames/s alone, {during:.0f} under 200 clients, {after:.0f}")
    assert during >= 0.9 * base, (base, during)
    assert after >= 0.9 * base, (base, after)


@pytest.mark.integration
def test_firmware_sim_exit_with_stdin_stops_cleanly_on_sigterm() -> None:
    """VirtualRig starts the sim with --exit-with-stdin and stops it with SIGTERM: before
    the fix every stop aborted (rc -6, "Fatal Python error: _enter_buffered_busy")."""
    for _ in range(3):
        rig = VirtualRig("socketcand", clock="lockstep", extra_args=["--no-noise"])
        rig.start()
        try:
            time.sleep(0.3)
        finally:
            rc = rig.stop()
        text = rig.stderr_text()
        assert rc == 0, text[-2000:]
        assert "Fatal Python error" not in text
