"""A CiA 402 servo drive for the virtual rig, built on the ``canopen`` library's ``LocalNode``.

``firmware-sim --drive cia402 --node-id N`` puts this drive on the rig's bus next to the
rig's own (DBC) firmware: it positions the same simulated slider
(:meth:`firmware_sim.plant.Plant.command_actuator`, :attr:`~firmware_sim.plant.Plant.stroke`).
Its object dictionary is the EDS that guidectl ships
(``guidectl/canopen/eds/guidectl-cia402-drive.eds``: device type 0x00020192 = CiA 402
servo drive, identity 0x1018, the 402 objects, heartbeat producer 0x1017 and consumer
0x1016).

What ``canopen.LocalNode`` does here: the SDO server, the NMT slave (boot-up,
heartbeat producer from 0x1017), the EMCY producer, PDO maps read from the node's own
communication / mapping parameters (which the master writes by SDO). What this module
adds, as a drive's firmware would:

* the CiA 402 state machine, driven by the controlword 0x6040, shown in the statusword
  0x6041 (switch on disabled → ready to switch on → switched on → operation enabled,
  quick stop, fault → fault reset on a rising edge of bit 7);
* modes of operation 0x6060 / 0x6061: cyclic synchronous position (8): the target
  position 0x607A of the synchronous RPDO is applied at every SYNC; profile position
  (1): a new set point (controlword bit 4, rising edge) is moved to at the profile
  velocity 0x6081 (set-point acknowledge = statusword bit 12, target reached = bit 10);
* synchronous TPDOs (transmission type 1-240) sent after every n-th SYNC, event TPDOs
  (254/255) on a change of their data;
* faults, each with an EMCY (error register 0x1001, error code 0x603F): SYNC lost in
  cyclic synchronous mode (no SYNC for 0x2000 × 0x1006 µs while operation is enabled;
  EMCY 0x8700), the consumed heartbeat lost (0x1016 sub 1; EMCY 0x8130; monitoring
  starts with the first heartbeat of that node, CiA 301). The slider is then held
  (``command_actuator("off")``).

Threading: all of the drive runs on the thread that reads the bus (the rig node's),
so the plant is only ever touched by one thread. :class:`DriveTapBus` wraps the rig's
server bus: frames with a standard 11-bit ID go to the drive (the rig's DBC firmware
only takes its 29-bit IDs, like a hardware acceptance filter). Only the heartbeat
producer has a timer thread of its own (python-can's cyclic send task; the server
buses' ``send`` is thread-safe).
"""

from __future__ import annotations

import argparse
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import can
import canopen
from canopen.pdo.base import PdoMap

from firmware_sim.plant import Plant
from guidectl.canopen.config import DEFAULT_EDS

__all__ = ["DEFAULT_EDS", "Cia402Drive", "DriveState", "DriveTapBus"]

log = logging.getLogger(__name__)


SYNC_COB_ID = 0x080
EMCY_SYNC_LOST = 0x8700
"""CiA 402 "sync controller" error: SYNC lost in cyclic synchronous position mode."""
EMCY_HEARTBEAT = 0x8130
"""CiA 301 "life guard error or heartbeat error": a consumed heartbeat timed out."""
EMCY_NONE = 0x0000
MODE_PP = 1
MODE_CSP = 8
TARGET_WINDOW_COUNTS = 20
"""Position window for "target reached" (statusword bit 10), counts."""


class DriveState(Enum):
    """CiA 402 power state machine, with the statusword bits of each state."""

    NOT_READY_TO_SWITCH_ON = 0x0000
    SWITCH_ON_DISABLED = 0x0040
    READY_TO_SWITCH_ON = 0x0021
    SWITCHED_ON = 0x0023
    OPERATION_ENABLED = 0x0027
    QUICK_STOP_ACTIVE = 0x0007
    FAULT_REACTION_ACTIVE = 0x000F
    FAULT = 0x0008


_VOLTAGE = {DriveState.READY_TO_SWITCH_ON, DriveState.SWITCHED_ON, DriveState.OPERATION_ENABLED,
            DriveState.QUICK_STOP_ACTIVE}  # fmt: skip
_ENABLE_FROM = {DriveState.SWITCHED_ON, DriveState.READY_TO_SWITCH_ON,
                DriveState.QUICK_STOP_ACTIVE}  # fmt: skip


class DriveTapBus(can.BusABC):
    """The rig's server bus as the rig node sees it, with the drive on it.

    ``recv`` hands every 11-bit frame to the drive (and never up to the rig node) and
    returns the other frames; ``send`` goes to the inner bus. Every ``recv`` call also
    lets the drive run its timers (:meth:`Cia402Drive.poll`) once the frames received
    so far are handled.
    """

    def __init__(self, inner: can.BusABC, drive: Cia402Drive) -> None:
        self.inner = inner
        self.drive = drive
        self.channel_info: str = str(getattr(inner, "channel_info", "drive tap"))
        channel: Any = getattr(inner, "channel", None)
        super().__init__(channel=channel)

    def __getattr__(self, name: str) -> Any:  # rejected, dropped_clients, send_corrupted ...
        return getattr(self.inner, name)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.inner.send(msg, timeout)

    def send_periodic(  # type: ignore[override]
        self, msgs: can.Message, period: float, *args: Any, **kwargs: Any
    ) -> Any:
        """Periodic frames (canopen's heartbeat producer) from python-can's cyclic task
        on the inner bus: a timer of their own, as a drive's heartbeat is, so a rig loop
        that falls behind under load does not also look dead."""
        return self.inner.send_periodic(msgs, period, *args, **kwargs)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            msg = self.inner.recv(0.0)
            if msg is None:
                # every frame that arrived so far is handled: now the watchdogs may judge
                self.drive.poll()
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return None, False
                # the drive's timers run at least every 1 ms
                msg = self.inner.recv(0.001 if left is None else min(left, 0.001))
                if msg is None:
                    continue
            if msg.is_extended_id or msg.is_error_frame:
                return msg, False
            self.drive.on_frame(msg)

    def shutdown(self) -> None:
        try:
            self.inner.shutdown()
        finally:
            super().shutdown()


@dataclass
class DriveStats:
    """What the drive saw (for the final statistics of ``firmware-sim``)."""

    syncs: int = 0
    rpdos: int = 0
    tpdos: int = 0
    faults: list[str] = field(default_factory=list)
    state: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {
            "syncs": self.syncs,
            "rpdos": self.rpdos,
            "tpdos": self.tpdos,
            "faults": list(self.faults),
            "state": self.state,
        }


class Cia402Drive:
    """The simulated CiA 402 slider drive.

    Parameters
    ----------
    plant : Plant
        The rig's plant; the drive commands its slider.
    node_id : int
        CANopen node ID, 1-127.
    eds : str, optional
        Object dictionary; :data:`DEFAULT_EDS` if omitted.
    clock : callable
        Monotonic time in s (tests may pass their own).
    """

    def __init__(
        self,
        plant: Plant,
        node_id: int,
        eds: str | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not 1 <= int(node_id) <= 127:
            raise ValueError(f"CANopen node ID must be 1-127, got {node_id!r}")
        self.plant = plant
        self.node_id = int(node_id)
        self.clock = clock
        self.node = canopen.LocalNode(self.node_id, eds or DEFAULT_EDS)
        self.network = canopen.Network()
        self.stats = DriveStats()
        self.state = DriveState.NOT_READY_TO_SWITCH_ON
        self._cw = 0
        self._sync_count = 0
        self._last_sync: float | None = None
        self._hb_seen: float | None = None
        self._pp_target: int | None = None
        self._pp_setpoint = 0.0
        self._pp_last = clock()
        self._event_data: dict[int, bytes] = {}
        self._rpdo_pending: dict[int, bytes] = {}
        self._pdos_ready = False
        self.node.add_write_callback(self._on_write)
        self.node.add_read_callback(self._on_read)

    # -- wiring ---------------------------------------------------------------------------
    def attach(self, bus: can.BusABC) -> DriveTapBus:
        """Put the drive on ``bus``; returns the bus the rig node must use instead."""
        tap = DriveTapBus(bus, self)
        self.network.bus = tap
        self.network.add_node(self.node)
        self.network.subscribe(SYNC_COB_ID, self._on_sync)
        self.node.nmt.send_command(0x81)  # reset node: boot-up message
        self.node.nmt.send_command(0x80)  # → pre-operational, heartbeat producer on
        self.state = DriveState.SWITCH_ON_DISABLED  # transition 1 (automatic)
        self.stats.state = self.state.name
        return tap

    def on_frame(self, msg: can.Message) -> None:
        """One 11-bit frame from the bus (drive thread)."""
        if msg.is_remote_frame:
            return
        try:
            self.network.notify(msg.arbitration_id, msg.data, msg.timestamp)
        except Exception:  # a bad request must not stop the rig (canopen's listener does the same)
            log.exception("drive: frame 0x%03X", msg.arbitration_id)
        self._nmt_follow()

    # -- object dictionary ------------------------------------------------------------------
    def _raw(self, index: int, subindex: int = 0) -> int:
        od = self.node.object_dictionary[index]
        var = od if isinstance(od, canopen.objectdictionary.ODVariable) else od[subindex]
        return int(var.decode_raw(self.node.get_data(index, subindex)))

    def _store(self, index: int, subindex: int, value: int) -> None:
        od = self.node.object_dictionary[index]
        var = od if isinstance(od, canopen.objectdictionary.ODVariable) else od[subindex]
        self.node.data_store.setdefault(index, {})[subindex] = var.encode_raw(value)

    @property
    def counts_per_m(self) -> float:
        return 1e9 / self._raw(0x2001)

    @property
    def position_actual(self) -> int:
        return round(self.plant.stroke * self.counts_per_m)

    @property
    def statusword(self) -> int:
        sw = self.state.value | 0x0200  # bit 9: remote
        if self.state in _VOLTAGE:
            sw |= 0x0010  # bit 4: voltage enabled
        if self.state == DriveState.OPERATION_ENABLED:
            mode = self._raw(0x6061)
            target = self._raw(0x607A) if mode == MODE_CSP else self._pp_target
            if target is not None and abs(self.position_actual - target) <= TARGET_WINDOW_COUNTS:
                sw |= 0x0400  # bit 10: target reached
            if mode == MODE_CSP or (mode == MODE_PP and self._cw & 0x0010):
                sw |= 0x1000  # bit 12: CSP: following the target; PP: set-point acknowledge
        return sw

    def _on_read(self, index: int, subindex: int, od: Any) -> int | None:
        if index == 0x6041:
            return self.statusword
        if index == 0x6064:
            return self.position_actual
        return None

    def _on_write(self, index: int, subindex: int, od: Any, data: bytes) -> None:
        value = od.decode_raw(data)
        if index == 0x6040:
            self._controlword(int(value))
        elif index == 0x6060:
            if int(value) not in (MODE_PP, MODE_CSP):
                raise canopen.sdo.SdoAbortedError(0x06090030)  # value range exceeded
            self._store(0x6061, 0, int(value))
            self._pp_target = None
            self._pp_setpoint = self.plant.stroke

    # -- NMT and PDOs ------------------------------------------------------------------------
    def _nmt_follow(self) -> None:
        operational = self.node.nmt.state == "OPERATIONAL"
        if operational and not self._pdos_ready:
            self._setup_pdos()
        elif not operational and self._pdos_ready:
            for pdo_map in self.node.rpdo.values():
                if pdo_map.enabled:
                    self.network.unsubscribe(pdo_map.cob_id)
            self._pdos_ready = False
            if self.state == DriveState.OPERATION_ENABLED:  # PDOs stop: treat as quick stop
                self._hold()

    def _setup_pdos(self) -> None:
        """Read the PDO configuration the master wrote (CiA 301: on entering operational)."""
        self.node.rpdo.read(from_od=False)
        self.node.tpdo.read(from_od=False)
        for pdo_map in self.node.rpdo.values():
            if pdo_map.enabled:
                pdo_map.add_callback(self._on_rpdo)
        self._pdos_ready = True
        self._event_data.clear()

    def _on_rpdo(self, pdo_map: PdoMap) -> None:
        self.stats.rpdos += 1
        data = bytes(pdo_map.data)
        if len(data) * 8 < pdo_map.length:
            self.node.emcy.send(0x8210, 0x11)  # PDO not processed due to length error
            return
        cob_id, tt = pdo_map.cob_id, pdo_map.trans_type
        if cob_id is not None and tt is not None and tt <= 240:
            self._rpdo_pending[cob_id] = data  # applied at the next SYNC
        else:
            self._apply_rpdo(pdo_map, data)

    def _apply_rpdo(self, pdo_map: PdoMap, data: bytes) -> None:
        pdo_map.data = bytearray(data)
        # the controlword last, so that it acts on the target of the same PDO
        for var in sorted(pdo_map.map, key=lambda v: v.index == 0x6040):
            try:
                self.node.set_data(var.index, var.subindex, var.get_data())
            except canopen.sdo.SdoAbortedError as exc:
                log.debug("drive: RPDO write 0x%04X refused: %s", var.index, exc)

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self.stats.syncs += 1
        self._last_sync = self.clock()
        if not self._pdos_ready:
            return
        self._sync_count += 1
        for pdo_map in self.node.rpdo.values():
            pending = self._rpdo_pending.pop(pdo_map.cob_id, None) if pdo_map.enabled else None
            if pending is not None:
                self._apply_rpdo(pdo_map, pending)
        if self.state == DriveState.OPERATION_ENABLED and self._raw(0x6061) == MODE_CSP:
            self._command_counts(self._raw(0x607A))
        for pdo_map in self.node.tpdo.values():
            tt = pdo_map.trans_type
            if pdo_map.enabled and tt is not None and 1 <= tt <= 240 and self._sync_count % tt == 0:
                self._transmit(pdo_map)

    def _transmit(self, pdo_map: PdoMap) -> None:
        for var in pdo_map.map:
            var.set_data(self.node.get_data(var.index, var.subindex))
        pdo_map.transmit()
        self.stats.tpdos += 1

    # -- the 402 state machine --------------------------------------------------------------
    def _controlword(self, cw: int) -> None:
        old, self._cw = self._cw, cw
        s = self.state
        if s == DriveState.FAULT:
            if cw & 0x80 and not old & 0x80:  # transition 15: fault reset (rising edge)
                self._clear_fault()
                self._set(DriveState.SWITCH_ON_DISABLED)
            return
        if s in (DriveState.FAULT_REACTION_ACTIVE, DriveState.NOT_READY_TO_SWITCH_ON):
            return
        if cw & 0x02 == 0:  # disable voltage: 7, 9, 10, 12
            self._set(DriveState.SWITCH_ON_DISABLED)
        elif cw & 0x06 == 0x02:  # quick stop
            if s == DriveState.OPERATION_ENABLED:
                self._set(DriveState.QUICK_STOP_ACTIVE)  # 11
            elif s in (DriveState.READY_TO_SWITCH_ON, DriveState.SWITCHED_ON):
                self._set(DriveState.SWITCH_ON_DISABLED)  # 7, 10
        elif cw & 0x0F == 0x06:  # shutdown: 2, 6, 8
            if s in (DriveState.SWITCH_ON_DISABLED, DriveState.SWITCHED_ON,
                     DriveState.OPERATION_ENABLED):  # fmt: skip
                self._set(DriveState.READY_TO_SWITCH_ON)
        elif cw & 0x0F == 0x07:  # switch on: 3, 5
            if s in (DriveState.READY_TO_SWITCH_ON, DriveState.OPERATION_ENABLED):
                self._set(DriveState.SWITCHED_ON)
        elif cw & 0x0F == 0x0F and s in _ENABLE_FROM:  # enable operation: 4, 16 (3 + 4)
            self._set(DriveState.OPERATION_ENABLED)
        new_setpoint = cw & 0x10 and not old & 0x10  # rising edge of bit 4
        enabled = self.state == DriveState.OPERATION_ENABLED
        if new_setpoint and enabled and self._raw(0x6061) == MODE_PP:
            self._pp_target = self._raw(0x607A)

    def _set(self, state: DriveState) -> None:
        if state == self.state:
            return
        log.info("drive %d: %s -> %s", self.node_id, self.state.name, state.name)
        entering_oe = state == DriveState.OPERATION_ENABLED
        self.state = state
        self.stats.state = state.name
        if entering_oe:
            self._last_sync = self.clock()  # the SYNC watchdog starts now
            self._pp_setpoint = self.plant.stroke
            self._pp_last = self.clock()
            self._pp_target = None
            if self._raw(0x6061) == MODE_CSP:
                self._store(0x607A, 0, self.position_actual)  # no jump before the first RPDO
        else:
            self._hold()
        self._send_event_tpdos()

    def _hold(self) -> None:
        self.plant.command_actuator("off", self.plant.stroke, 0.0, False)

    def _command_counts(self, counts: int) -> None:
        low, high = self._raw(0x607D, 1), self._raw(0x607D, 2)
        counts = min(max(counts, low), high)
        self.plant.command_actuator("position", counts / self.counts_per_m, 0.0, True)

    def fault(self, code: int, reason: str) -> None:
        """Enter FAULT (via fault reaction) and send the EMCY."""
        if self.state in (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE):
            return
        log.warning("drive %d: fault 0x%04X (%s)", self.node_id, code, reason)
        self.stats.faults.append(reason)
        self._store(0x603F, 0, code)
        register = 0x11 if code & 0xF000 == 0x8000 else 0x01  # generic + communication
        self._store(0x1001, 0, register)
        self._set(DriveState.FAULT_REACTION_ACTIVE)
        self._set(DriveState.FAULT)  # reaction: slider held at once
        try:
            self.node.emcy.send(code, register)
        except can.CanError as exc:
            log.debug("EMCY send failed: %s", exc)

    def _clear_fault(self) -> None:
        self._store(0x603F, 0, EMCY_NONE)
        self._store(0x1001, 0, 0)
        self._hb_seen = None
        try:
            self.node.emcy.reset()
        except can.CanError as exc:
            log.debug("EMCY reset failed: %s", exc)

    # -- timers ---------------------------------------------------------------------------
    def poll(self) -> None:
        """Watchdogs and profile-position motion (called at least every 1 ms)."""
        now = self.clock()
        self._check_heartbeat(now)
        if self.state != DriveState.OPERATION_ENABLED:
            return
        mode = self._raw(0x6061)
        if mode == MODE_CSP and self._pdos_ready:
            period_us = self._raw(0x1006)
            tolerance = self._raw(0x2000)
            last = self._last_sync if self._last_sync is not None else now
            if period_us and tolerance and now - last > tolerance * period_us * 1e-6:
                self.fault(EMCY_SYNC_LOST, "sync_lost")
                return
        elif mode == MODE_PP:
            dt, self._pp_last = now - self._pp_last, now
            if self._pp_target is not None:
                target = self._pp_target / self.counts_per_m
                step = self._raw(0x6081) / self.counts_per_m * dt
                delta = target - self._pp_setpoint
                self._pp_setpoint += math.copysign(min(abs(delta), step), delta)
                self.plant.command_actuator("position", self._pp_setpoint, 0.0, True)
        self._send_event_tpdos()

    def _check_heartbeat(self, now: float) -> None:
        entry = self._raw(0x1016, 1)
        producer, time_ms = (entry >> 16) & 0x7F, entry & 0xFFFF
        if not producer or not time_ms:
            return
        cob = 0x700 + producer
        if cob not in self.network.subscribers:
            self.network.subscribe(cob, self._on_heartbeat)
        if self._hb_seen is not None and now - self._hb_seen > time_ms * 1e-3:
            self._hb_seen = None  # re-armed by the next heartbeat
            if self.state in _VOLTAGE:
                self.fault(EMCY_HEARTBEAT, "heartbeat_lost")

    def _on_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        entry = self._raw(0x1016, 1)
        if can_id == 0x700 + ((entry >> 16) & 0x7F):
            self._hb_seen = self.clock()

    def _send_event_tpdos(self) -> None:
        if not self._pdos_ready:
            return
        for pdo_map in self.node.tpdo.values():
            if not pdo_map.enabled or pdo_map.trans_type not in (254, 255):
                continue
            data = b"".join(self.node.get_data(v.index, v.subindex) for v in pdo_map.map)
            if self._event_data.get(pdo_map.cob_id) != data:
                self._event_data[pdo_map.cob_id] = data
                self._transmit(pdo_map)


def parse_node_id(text: str) -> int:
    """``--node-id``: 1-127, decimal or 0x hex."""
    try:
        value = int(text, 0)
    except ValueError:
        value = 0
    if not 1 <= value <= 127:
        raise argparse.ArgumentTypeError(f"a CANopen node ID is 1-127, got {text!r}")
    return value

