"""The transmit queue: a stalled transport never leads to a backlog of stale set-points."""

from __future__ import annotations

import threading
import time

import pytest

from guidectl.link.base import RigLink
from guidectl.protocol.messages import ActuatorCommand, SimControl

pytestmark = pytest.mark.timeout(30)


class _StallingLink(RigLink):
    """A link whose transport blocks until released, recording what it was given."""

    kind = "stalling"

    def __init__(self) -> None:
        super().__init__(tx_queue_size=16)
        self.release = threading.Event()
        self.started = threading.Event()
        self.sent: list[tuple[int, bytes]] = []
        self._start()

    def _send_internal(self, arbitration_id: int, data: bytes) -> None:
        self.started.set()
        self.release.wait(10.0)
        self.sent.append((arbitration_id, data))

    def _shutdown_internal(self) -> None:
        self.release.set()


def test_a_stall_sends_the_latest_set_point_not_a_backlog() -> None:
    link = _StallingLink()
    try:
        assert link.send("ActuatorCommand", ActuatorCommand(0.0, enable=True))
        assert link.started.wait(5.0)  # the first frame is stuck in the transport
        for i in range(1, 201):  # 200 ms of 1 kHz commands during the stall
            assert link.send("ActuatorCommand", ActuatorCommand(i * 1e-6, enable=True))
            time.sleep(0.001)
        for n in range(3):  # event messages keep their order and number
            assert link.send("SimControl", SimControl.clear_faults(n))
        link.release.set()
        assert link.flush(5.0)
        cmd_id = link.codec.info("ActuatorCommand").frame_id
        strokes = [
            ActuatorCommand.from_signals(link.codec.decode(i, d)[1]).stroke_setpoint_m
            for i, d in link.sent
            if i == cmd_id
        ]
        # the one in flight, then the latest (and none of the stale ones in between)
        assert strokes[0] == 0.0 and strokes[-1] == pytest.approx(200e-6)
        assert len(strokes) <= 3
        sim = [link.codec.decode(i, d)[1]["Counter"] for i, d in link.sent if i != cmd_id]
        assert sim == [0, 1, 2]
        stats = link.stats
        assert stats.tx_superseded >= 197 and stats.tx_dropped == 0

    finally:
        link.shutdown()


def test_frames_faster_than_the_cycle_all_go_out() -> None:
    """A burst inside one cycle time is not a stall: nothing is replaced."""
    link = _StallingLink()
    link.release.set()
    try:
        for n in range(5):
            assert link.send("CtrlHeartbeat", {"State": "ready", "Counter": n, "UptimeMs": 0})
        assert link.flush(5.0)
        assert [link.codec.decode(i, d)[1]["Counter"] for i, d in link.sent] == list(range(5))
        assert link.stats.tx_superseded == 0
    finally:
        link.shutdown()
