"""CAN links: bus-level rejects, buffer overflow, can.rc, errors, construction."""

from __future__ import annotations

import gc
import resource
import socket
import threading
import time

import can
import pytest
from link_rigs import open_pair

from guidectl.errors import ConfigError, LinkError
from guidectl.link import open_link
from guidectl.link.can_link import CanLink, VirtualLink

pytestmark = pytest.mark.timeout(30)

EDGE = {"Position": 10, "Status": "valid", "Counter": 0}


@pytest.fixture
def virtual_pair():
    link, rig = open_pair("virtual")
    yield link, rig
    link.shutdown()
    rig.close()


def test_bus_level_rejects(virtual_pair):
    link, rig = virtual_pair
    can_id, data = rig.codec.encode("EdgeSensor1", EDGE)
    rig.send_raw(can_id, data, is_remote_frame=True, dlc=4)
    rig.send_raw(0x100, bytes(8), is_error_frame=True)  # error class in the ID: "restarted"
    rig.send_raw(can_id & 0x7FF, data, is_extended_id=False)  # its number as an 11-bit frame
    rig.send_raw(can_id, data, is_fd=True)
    rig.send_raw(can_id, data)
    assert link.recv(2.0).signals == EDGE
    assert link.stats.rx_rejected == {
        "remote_frame": 1,
        "error_frame": 1,
        "unknown_id": 1,
        "fd_frame": 1,
    }
    assert link.stats.bus_errors == {"restarted": 1}  # its ID 0x100 is CAN_ERR_RESTARTED


def test_error_frames_are_counted_by_class(virtual_pair):
    link, rig = virtual_pair
    sent = time.monotonic()  # before the sends: the link may receive them before wait_for
    rig.send_raw(0x040, bytes(8), is_error_frame=True)  # CAN_ERR_BUSOFF
    rig.send_raw(0x024, bytes(8), is_error_frame=True)  # CAN_ERR_ACK | CAN_ERR_CRTL
    rig.send("EdgeSensor1", EDGE)
    assert link.wait_for("EdgeSensor1", 5.0, since=sent).signals == EDGE
    stats = link.stats
    assert stats.bus_errors == {"bus_off": 1, "no_ack": 1, "controller": 1}
    assert stats.rx_rejected == {"error_frame": 2}
    assert stats.tx_failing is False


def test_recv_buffer_overflow_keeps_the_newest():
    link, rig = open_pair("virtual", rx_buffer_size=4)
    try:
        for counter in range(10):
            rig.send("EdgeSensor1", {**EDGE, "Counter": counter})
        link.wait_for("EdgeSensor1", 2.0, lambda s: s["Counter"] == 9, since=0.0)
        got = [link.recv(0.5).signals["Counter"] for _ in range(4)]
        assert got == [6, 7, 8, 9]
        assert link.recv(0.01) is None
        assert link.stats.rx_overflow == 6
        assert link.latest("EdgeSensor1").signals["Counter"] == 9
    finally:
        link.shutdown()
        rig.close()


def test_send_to_a_full_receiver_counts_tx_errors_without_blocking():
    bus = can.Bus(interface="virtual", channel="full-rx", ignore_config=True, rx_queue_size=1)
    link = open_link("virtual", channel="full-rx", tx_timeout=0.01)
    try:
        for counter in range(3):
            assert link.send("CtrlHeartbeat", {"State": "ready", "Counter": counter, "UptimeMs": 0})
        assert link.flush(2.0)
        stats = link.stats
        assert stats.tx_messages == 1 and stats.tx_errors == 2
    finally:
        link.shutdown()
        bus.shutdown()


def test_can_kind_honours_can_rc(monkeypatch):
    # can.rc is python-can's documented run-time configuration dict
    monkeypatch.setitem(can.rc, "interface", "virtual")
    monkeypatch.setitem(can.rc, "channel", "from-can-rc")
    rig = can.Bus(interface="virtual", channel="from-can-rc", ignore_config=True)
    link = open_link("can")
    try:
        assert isinstance(link, CanLink) and link.kind == "can"
        can_id, data = link.codec.encode("EdgeSensor1", EDGE)
        rig.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=True))
        assert link.recv(2.0).signals == EDGE
        assert "from-can-rc" in link.describe()
    finally:
        link.shutdown()
        rig.shutdown()


def test_unknown_interface_is_a_config_error():
    with pytest.raises(ConfigError):
        open_link("can", interface="no-such-interface", channel="x")


def test_virtual_kind_refuses_another_interface():
    with pytest.raises(ConfigError):
        VirtualLink(interface="socketcan")


def test_bad_link_options_are_config_errors():
    with pytest.raises(ConfigError):
        open_link("virtual", rx_buffer_size=0)
    with pytest.raises(ConfigError):
        open_link("virtual", receive_poll=-1)


def test_unopenable_slcan_port_is_a_link_error(tmp_path):
    with pytest.raises(LinkError):
        open_link("can", interface="slcan", channel=str(tmp_path / "no-tty"), sleep_after_open=0)


class _FailingBus(can.BusABC):
    """A bus whose receive always fails, as a dead adapter does."""

    def __init__(self, channel=None, **kwargs):
        self.channel_info = "failing"
        super().__init__(channel=channel, **kwargs)

    def _recv_internal(self, timeout):
        raise can.CanOperationError("adapter gone")

    def send(self, msg, timeout=None):
        raise can.CanOperationError("adapter gone")


def test_receive_errors_fail_the_link_after_max_rx_errors():
    link = CanLink(bus=_FailingBus(), receive_poll=0.01, max_rx_errors=3)
    try:
        with pytest.raises(LinkError, match="adapter gone"):
            link.recv(5.0)
        stats = link.stats
        assert stats.rx_errors >= 3 and "adapter gone" in stats.link_error
        with pytest.raises(LinkError):
            link.send("CtrlHeartbeat", {"State": "fault", "Counter": 0, "UptimeMs": 0})
    finally:
        link.shutdown()


def test_bus_and_bus_config_are_exclusive():
    bus = can.Bus(interface="virtual", channel="exclusive", ignore_config=True)
    try:
        with pytest.raises(ConfigError):
            CanLink(bus=bus, interface="virtual")
    finally:
        bus.shutdown()


def _cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def test_socketcand_refused_connection_fails_fast_and_quietly(caplog):
    server = socket.create_server(("127.0.0.1", 0))
    port = server.getsockname()[1]
    server.close()  # nothing listens there now
    t0 = time.monotonic()
    with pytest.raises(LinkError, match="nothing accepts"):
        open_link(
            "can",
            interface="socketcand",
            host="127.0.0.1",
            port=port,
            channel="vcan0",
            connect_timeout=0.3,
        )
    assert time.monotonic() - t0 < 10.0  # liveness: a link that retried for ever would hang
    assert len(caplog.records) < 10  # python-can alone: ~10^5 warnings per second


def test_socketcand_server_closing_fails_the_link_without_spinning():
    link, rig = open_pair("socketcand", receive_poll=0.02, max_rx_errors=3)
    try:
        rig.send("RigHeartbeat", {"State": "ready", "Counter": 0, "UptimeMs": 1})
        assert link.recv(2.0).name == "RigHeartbeat"
        rig.conn.close()
        with pytest.raises(LinkError, match="closed the connection"):
            link.recv(5.0)
        cpu0, wall0 = _cpu_seconds(), time.monotonic()
        time.sleep(0.5)
        busy = (_cpu_seconds() - cpu0) / (time.monotonic() - wall0)
        assert busy < 0.3, f"receive thread spins: {busy:.0%} of a core"  # cpu time: per second
        assert link.latest("RigHeartbeat") is not None
    finally:
        link.shutdown()
        rig.close()


def test_no_interface_with_ignore_config_is_a_config_error():
    with pytest.raises(ConfigError):
        open_link("can", ignore_config=True, channel="x")


def test_socketcand_handshake_refusal_is_a_link_error_and_leaks_no_socket():
    server = socket.create_server(("127.0.0.1", 0))
    port = server.getsockname()[1]

    def refuse() -> None:
        server.settimeout(5)
        while True:
            conn, _ = server.accept()
            with conn:
                try:
                    conn.sendall(b"< hi >")
                    request = conn.recv(256)
                except OSError:  # the link's probe connects and resets at once
                    continue
                if request:  # the real client
                    conn.sendall(b"< error could not open bus >")
                    return

    thread = threading.Thread(target=refuse, daemon=True)
    thread.start()
    try:
        with pytest.raises(LinkError, match="could not open bus"):
            open_link("can", interface="socketcand", host="127.0.0.1", port=port, channel="vcan9")
    finally:
        thread.join(5)
        server.close()
    gc.collect()  # an unclosed socket would raise ResourceWarning (an error here)


def test_slcan_client_reads_blocks_and_hands_out_whole_lines() -> None:
    from guidectl.link.can_link import SlcanBus

    bus = SlcanBus(channel="loop://", sleep_after_open=0)
    try:
        bus.serialPortOrig.reset_input_buffer()  # the open sequence echoed back by loop://
        bus.serialPortOrig.write(b"t1002AABB\rt10B1CC\r\at1100\r")
        a, b = bus.recv(timeout=1.0), bus.recv(timeout=1.0)
        assert a is not None and (a.arbitration_id, bytes(a.data)) == (0x100, b"\xaa\xbb")
        assert b is not None and (b.arbitration_id, bytes(b.data)) == (0x10B, b"\xcc")
        c = bus.recv(timeout=1.0)  # the BEL (an error reply) is skipped, not a frame
        assert c is not None and (c.arbitration_id, c.dlc) == (0x110, 0)
        assert bus.recv(timeout=0.05) is None
    finally:
        bus.shutdown()
