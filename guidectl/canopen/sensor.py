"""An edge sensing head that is a CANopen device: :class:`CanopenEdgeSensor`.

The head sends its edge position in a TPDO (by default its TPDO1, COB-ID 0x180 + node
ID), synchronous to guidectl's SYNC or on its own timer. Where the position and the
status lie in the PDO, the scale and the meaning of the status bits come from the
``[canopen_sensor]`` settings (:class:`~guidectl.canopen.config.CanopenSensorConfig`),
since every vendor maps them differently. The sensor implements
:class:`guidectl.link.contracts.EdgeSensor`.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections import deque
from collections.abc import Callable

import canopen

from guidectl.canopen.config import CanopenSensorConfig
from guidectl.link.contracts import Timed
from guidectl.protocol.messages import EdgeReading, EdgeStatus

__all__ = ["CanopenEdgeSensor"]


def _field(value: int, offset: int, length: int, signed: bool) -> int:
    raw = (value >> offset) & ((1 << length) - 1)
    if signed and raw & (1 << (length - 1)):
        raw -= 1 << length
    return raw


class CanopenEdgeSensor:
    """:class:`~guidectl.link.contracts.EdgeSensor` from a CANopen device's TPDO.

    Parameters
    ----------
    network : canopen.Network
        The network the head is on (connected, notifier running).
    config : CanopenSensorConfig
        COB-ID, field positions, scale, status bits.
    clock : callable
        Monotonic time in s.
    """

    def __init__(
        self,
        network: canopen.Network,
        config: CanopenSensorConfig,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.network = network
        self.config = config
        self._clock = clock
        self._lock = threading.Lock()
        self._latest: Timed[EdgeReading] | None = None
        self._counter = 0
        self.frames = 0
        self.rejected: deque[str] = deque(maxlen=64)
        """Why recent frames were refused (short PDO)."""
        network.subscribe(config.cob_id, self._on_pdo)

    def _on_pdo(self, can_id: int, data: bytes | bytearray, timestamp: float) -> None:
        cfg = self.config
        t = self._clock()
        needed = max(
            cfg.position_offset_bits + cfg.position_length_bits,
            cfg.status_offset_bits + cfg.status_length_bits if cfg.status_length_bits else 0,
        )
        if len(data) * 8 < needed:
            self.rejected.append(f"{len(data)} bytes, the mapping needs {(needed + 7) // 8}")
            return
        value = int.from_bytes(bytes(data), "little")
        counts = _field(
            value, cfg.position_offset_bits, cfg.position_length_bits, cfg.position_signed
        )
        status = EdgeStatus.VALID
        if cfg.status_length_bits:
            bits = _field(value, cfg.status_offset_bits, cfg.status_length_bits, False)
            if bits & cfg.fault_mask:
                status = EdgeStatus.FAULT
            elif bits & cfg.no_web_mask:
                status = EdgeStatus.NO_WEB
            elif bits & cfg.saturated_mask:
                status = EdgeStatus.SATURATED
        position = counts * cfg.resolution_m + cfg.position_offset_m
        with self._lock:
            self._counter = (self._counter + 1) % 16
            self._latest = Timed(EdgeReading(position, status, self._counter), t)
            self.frames += 1

    def read(self) -> Timed[EdgeReading] | None:
        """The latest sample; ``None`` before the first, or when it is older than the
        configured ``timeout`` (the head fell silent)."""
        with self._lock:
            latest = self._latest
        if latest is None or latest.age(self._clock()) > self.config.timeout_s:
            return None
        return latest

    def close(self) -> None:
        """Stop listening (safe twice)."""
        with contextlib.suppress(KeyError, ValueError):
            self.network.unsubscribe(self.config.cob_id, self._on_pdo)
