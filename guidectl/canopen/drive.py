"""The slider through a CiA 402 servo drive: :class:`Cia402Actuator`.

It implements :class:`guidectl.link.contracts.Actuator` on top of the ``canopen``
library (``canopen.Network`` + ``canopen.BaseNode402``). Bring-up (:meth:`start`,
blocking, about a second):

1. NMT *enter pre-operational*; wait for the drive's heartbeat or boot-up.
2. SDO: check the device type (0x1000, profile 402) and read the identity (0x1018) and
   the supported modes (0x6502); choose cyclic synchronous position (CSP, 0x6060 = 8),
   or profile position (PP, 1) when the drive has no CSP or the config asks for it.
3. SDO configuration: communication cycle period 0x1006 = the SYNC period, the drive's
   heartbeat 0x1017, its consumer heartbeat 0x1016 sub 1 = guidectl's node ID and
   timeout, mode 0x6060, profile velocity 0x6081 (PP).
4. PDO mapping (written by SDO through ``canopen``'s ``PdoMap.save``): RPDO1 =
   controlword 0x6040 + target position 0x607A (transmission type 1, applied at the next
   SYNC, in CSP; 255, at once, in PP); TPDO1 = statusword 0x6041 + position actual 0x6064
   (every SYNC); TPDO2 = mode display 0x6061 + error code 0x603F (on change).
5. guidectl's heartbeat (COB-ID 0x700 + host node ID) and the SYNC producer start; NMT
   *start*; ``BaseNode402.state = "OPERATION ENABLED"`` walks the 402 state machine.

Then every loop cycle :meth:`command` writes the RPDO (counts from the stroke through
the config's scaling) and :meth:`feedback` returns the stroke of the last TPDO. SYNC is
produced by a thread of this object at the loop rate (absolute deadlines), so the drive
samples and answers on a fixed grid; a loop may wait for the TPDO of each SYNC with
:meth:`wait_feedback` (a SYNC-driven loop), and :meth:`timing` gives the TPDO-in to
RPDO-out latency.

Faults: an EMCY from the drive, or a statusword with the fault bit, is an
``actuator_fault`` event (:meth:`events`) and ``feedback().status == FAULT``;
:meth:`reset_fault` runs ``BaseNode402.reset_from_fault``. No drive heartbeat for
``heartbeat_timeout`` is ``link_lost`` (and ``link_restored`` when it comes back);
:meth:`link_ok` says which.
"""

from __future__ import annotations

import logging
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import can
import canopen
from canopen.emcy import EmcyError
from canopen.profiles.p402 import BaseNode402, State402

from guidectl.canopen.config import Cia402Config, DriveMode
from guidectl.errors import ConfigError, LinkError
from guidectl.link.contracts import Timed
from guidectl.protocol.messages import ActuatorMode, SliderFeedback, SliderStatus

__all__ = ["Cia402Actuator", "DriveFault", "DriveTiming", "open_cia402_actuator"]

log = logging.getLogger(__name__)

SW_FAULT = 0x0008
CW_FAULT_RESET = 0x0080
CW_NEW_SETPOINT = 0x0010
CW_CHANGE_IMMEDIATELY = 0x0020
RPDO1_LAYOUT = struct.Struct("<Hi")
"""RPDO1 as mapped: controlword 0x6040 (UNSIGNED16), target position 0x607A (INTEGER32)."""
INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1
RESET_PHASE = 10
"""Commands per phase of the non-blocking fault reset (0, then bit 7)."""
MODE_CODES = {DriveMode.CSP: 8, DriveMode.PP: 1}
SUPPORTED_BITS = {DriveMode.CSP: 0x0080, DriveMode.PP: 0x0001}


@dataclass(frozen=True)
class DriveFault:
    """A drive fault: the EMCY code (0 if only the statusword showed it) and its text."""

    code: int
    description: str
    t: float


@dataclass(frozen=True)
class DriveTiming:
    """TPDO received → RPDO sent, in a loop that answers each TPDO (µs): until the send
    returned (``p50_us`` ...; includes taking the interpreter back after the socket write),
    and until the send was called (``issue_p50_us`` ...)."""

    samples: int
    p50_us: float
    p99_us: float
    max_us: float
    issue_p50_us: float = float("nan")
    issue_p99_us: float = float("nan")


class Cia402Actuator:
    """:class:`~guidectl.link.contracts.Actuator` on a CiA 402 drive.

    Parameters
    ----------
    network : canopen.Network
        A connected network (``network.bus`` set and a notifier running); the actuator
        does not own it unless ``owns_network``.
    config : Cia402Config
        Node ID, scaling, heartbeats, mode.
    sync_period_s : float
        SYNC period = the loop period, s.
    travel_m : float, optional
        Slider travel either side of centre; feedback within 0.1 mm of it reports a
        limit, commands are clamped to it.
    owns_network : bool
        Disconnect the network on :meth:`shutdown`.
    sdo_timeout_s : float
        Wait this long for an SDO answer (canopen's default, 0.3 s, is tight on a
        loaded host).
    state_timeout_s : float
        Wait this long for the drive to confirm each 402 state change (canopen's
        default 0.4 s) and for a TPDO (0.2 s).
    clock : callable
        Monotonic time in s.
    """

    def __init__(
        self,
        network: canopen.Network,
        config: Cia402Config,
        *,
        sync_period_s: float = 1e-3,
        travel_m: float | None = None,
        owns_network: bool = False,
        sdo_timeout_s: float = 1.0,
        state_timeout_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not sync_period_s > 0:
            raise ConfigError(f"sync_period_s must be > 0, got {sync_period_s!r}")
        self.network = network
        self.config = config
        self.sync_period_s = float(sync_period_s)
        self.travel_m = travel_m
        self._owns_network = owns_network
        self._clock = clock
        self.node = BaseNode402(config.node_id, config.eds)
        self.node.sdo.RESPONSE_TIMEOUT = sdo_timeout_s
        self.node.TIMEOUT_CHECK_TPDO = state_timeout_s
        self.node.TIMEOUT_SWITCH_STATE_SINGLE = state_timeout_s
        self.node.TIMEOUT_SWITCH_STATE_FINAL = 4 * state_timeout_s
        self.node.TIMEOUT_RESET_FAULT = state_timeout_s
        network.add_node(self.node)
        self.mode: str | None = None
        self.identity: dict[str, int] = {}
        self._lock = threading.Condition()
        self._feedback: Timed[SliderFeedback] | None = None
        self._statusword = 0
        self._counter = 0
        self._fb_seq = 0
        self._events: deque[tuple[str, str]] = deque(maxlen=256)
        self._fault: DriveFault | None = None
        self._last_hb: float | None = None
        self._link_ok = False
        self._started = False
        self._stop = threading.Event()
        self._sync_thread: threading.Thread | None = None
        self._hb_task: Any = None
        self._last_target: int | None = None
        self._pp_toggle = False
        self._reset_pending = False
        self._reset_count = 0
        self._sync_taken = False
        self._velocity_target: float | None = None
        self._t_tpdo: int | None = None
        self._answered_seq = -1
        self._latency: deque[float] = deque(maxlen=100_000)
        self._latency_issue: deque[float] = deque(maxlen=100_000)
        self.syncs_sent = 0
        self._pumping = False
        self._last_rpdo: tuple[int, int] | None = None
        self._rpdo_cob_id = 0x200 + config.node_id
        self._fb_callbacks: list[Callable[[Timed[SliderFeedback]], None]] = []

    # -- bring-up ---------------------------------------------------------------------------
    def start(self, timeout: float = 5.0) -> None:
        """Configure the drive and enable it (blocking). Raises :class:`LinkError` if the
        drive does not answer, :class:`ConfigError` if it is not a usable 402 drive."""
        node, cfg = self.node, self.config
        node.nmt.add_heartbeat_callback(self._on_heartbeat)
        node.emcy.add_callback(self._on_emcy)
        # a drive that has just (re)booted or a busy bus may miss the first request:
        # canopen's SDO client retries each request (its MAX_RETRIES, default 1)
        node.sdo.MAX_RETRIES = 3
        try:
            node.nmt.state = "PRE-OPERATIONAL"
            node.nmt.wait_for_heartbeat(timeout)
            self._configure()
            self._map_pdos()
        except canopen.nmt.NmtError as exc:
            raise LinkError(f"CiA 402 drive {cfg.node_id}: no heartbeat: {exc}") from exc
        except canopen.SdoCommunicationError as exc:
            raise LinkError(f"CiA 402 drive {cfg.node_id}: SDO failed: {exc}") from exc
        except canopen.SdoAbortedError as exc:
            raise ConfigError(f"CiA 402 drive {cfg.node_id}: SDO refused: {exc}") from exc
        self._hb_task = self.network.send_periodic(
            0x700 + cfg.host_node_id, bytes([0x05]), cfg.host_heartbeat_s
        )
        self._stop.clear()
        self._sync_thread = threading.Thread(
            target=self._sync_loop, name="canopen-sync", daemon=True
        )
        self._sync_thread.start()
        node.nmt.state = "OPERATIONAL"
        node.setup_402_state_machine(read_pdos=False)
        self._started = True
        # BaseNode402 only sets the RPDO's data when the RPDO is synchronous: send it
        # every cycle while it walks the state machine; command() takes over after.
        node.rpdo[1].start(self.sync_period_s)
        try:
            node.check_statusword(timeout=max(node.TIMEOUT_CHECK_TPDO, 50 * self.sync_period_s))
            if node.is_faulted():
                node.reset_from_fault()
            node.state = "OPERATION ENABLED"
        except RuntimeError as exc:
            raise LinkError(f"CiA 402 drive {cfg.node_id}: cannot enable: {exc}") from exc
        finally:
            node.rpdo[1].stop()
        log.info("CiA 402 drive %d enabled in %s mode", cfg.node_id, self.mode)

    def _configure(self) -> None:
        sdo, cfg = self.node.sdo, self.config
        device_type = sdo[0x1000].raw
        if device_type & 0xFFFF != 402:
            raise ConfigError(
                f"node {cfg.node_id} is not a CiA 402 drive (device type 0x{device_type:08X})"
            )
        self.identity = {
            name: sdo[0x1018][sub].raw
            for sub, name in ((1, "vendor_id"), (2, "product_code"), (3, "revision"))
        }
        supported = sdo[0x6502].raw
        wanted = [cfg.mode] if cfg.mode != DriveMode.AUTO else [DriveMode.CSP, DriveMode.PP]
        usable = [m for m in wanted if supported & SUPPORTED_BITS[m]]
        if not usable:
            raise ConfigError(
                f"drive {cfg.node_id} supports modes 0x{supported:04X}, none of {wanted}"
            )
        self.mode = usable[0]
        sdo[0x1006].raw = round(self.sync_period_s * 1e6)
        sdo[0x1017].raw = round(cfg.heartbeat_s * 1e3)
        sdo[0x1016][1].raw = (cfg.host_node_id << 16) | round(cfg.host_heartbeat_timeout_s * 1e3)
        sdo[0x6060].raw = MODE_CODES[self.mode]
        if self.mode == DriveMode.PP:
            sdo[0x6081].raw = round(cfg.profile_velocity_m_s / cfg.position_resolution_m)

    def _map_pdos(self) -> None:
        node = self.node
        node.tpdo.read()
        node.rpdo.read()
        rpdo = node.rpdo[1]
        rpdo.clear()
        rpdo.add_variable(0x6040)
        rpdo.add_variable(0x607A)
        rpdo.trans_type = 1 if self.mode == DriveMode.CSP else 255
        rpdo.enabled = True
        tpdo = node.tpdo[1]
        tpdo.clear()
        tpdo.add_variable(0x6041)
        tpdo.add_variable(0x6064)
        tpdo.trans_type = 1
        tpdo.enabled = True
        tpdo2 = node.tpdo[2]
        tpdo2.clear()
        tpdo2.add_variable(0x6061)
        tpdo2.add_variable(0x603F)
        tpdo2.trans_type = 255
        tpdo2.enabled = True
        for n in (2, 3, 4):
            if n in node.rpdo:
                node.rpdo[n].enabled = False
        for n in (3, 4):
            if n in node.tpdo:
                node.tpdo[n].enabled = False
        node.rpdo.save()
        node.tpdo.save()
        self._rpdo_cob_id = int(rpdo.cob_id or 0x200 + self.config.node_id)
        tpdo.add_callback(self._on_tpdo)
        # start from where the slider is: no jump when the RPDO first goes out
        rpdo[0x607A].raw = node.sdo[0x6064].raw
        rpdo[0x6040].raw = 0

    # -- SYNC --------------------------------------------------------------------------------
    def take_sync(self) -> None:
        """The caller produces SYNC from now on (:meth:`send_sync`, a SYNC-driven loop's
        clock): the SYNC thread stops."""
        self._sync_taken = True
        self._stop.set()
        if self._sync_thread is not None:
            self._sync_thread.join(1.0)
            self._sync_thread = None

    def send_sync(self) -> None:
        """Send one SYNC now (after :meth:`take_sync`) and check the drive's heartbeat."""
        try:
            self.network.sync.transmit()
            self.syncs_sent += 1
        except can.CanError as exc:
            log.debug("SYNC send failed: %s", exc)
        self._check_heartbeat()

    def take_receive(self) -> None:
        """The caller reads the drive's bus from now on (:meth:`pump`): canopen's
        notifier thread stops, so a TPDO reaches the loop without a thread hand-off.
        Blocking SDO transfers then need the caller to pump (or
        :meth:`release_receive` first)."""
        notifier = self.network.notifier
        if notifier is not None and not self._pumping:
            notifier.stop(self.network.NOTIFIER_SHUTDOWN_TIMEOUT)
            self._pumping = True

    def release_receive(self) -> None:
        """Give the bus back to a notifier thread of canopen's (undo :meth:`take_receive`)."""
        if self._pumping and self.network.bus is not None:
            self.network.notifier = can.Notifier(
                self.network.bus, self.network.listeners, self.network.NOTIFIER_CYCLE
            )
        self._pumping = False

    def pump(self, timeout: float, after: int | None = None) -> Timed[SliderFeedback] | None:
        """In the calling thread: read the bus (handing every frame to canopen: TPDOs,
        EMCY, heartbeats, SDO) until the next TPDO1 (with ``after``: one after that
        :attr:`feedback_seq`) or ``timeout``; its feedback or ``None``. Needs
        :meth:`take_receive`."""
        bus, notify = self.network.bus, self.network.notify
        seq = self._fb_seq if after is None else after
        deadline = time.monotonic() + timeout
        while self._fb_seq == seq:
            left = deadline - time.monotonic()
            if left <= 0 or bus is None:
                return None
            try:
                msg = bus.recv(left)
            except can.CanError as exc:
                log.debug("drive bus: %s", exc)
                return None
            if msg is not None and not msg.is_error_frame and not msg.is_remote_frame:
                notify(msg.arbitration_id, msg.data, msg.timestamp)
        return self._feedback

    def _sync_loop(self) -> None:
        period = self.sync_period_s
        next_t = time.monotonic()
        while not self._stop.is_set():
            next_t += period
            left = next_t - time.monotonic()
            if left > 0:
                time.sleep(left)
            elif left < -50 * period:  # fell far behind (suspended): resynchronise
                next_t = time.monotonic()
            try:
                self.network.sync.transmit()
                self.syncs_sent += 1
            except can.CanError as exc:
                log.debug("SYNC send failed: %s", exc)
            self._check_heartbeat()

    # -- callbacks (network thread) -----------------------------------------------------------
    def _on_tpdo(self, pdo_map: Any) -> None:
        t_in = time.perf_counter_ns()  # TPDO in: before it is decoded
        t = self._clock()
        sw = int(pdo_map[0x6041].raw)
        counts = int(pdo_map[0x6064].raw)
        stroke = self.config.stroke(counts)
        status = SliderStatus.OK
        if sw & SW_FAULT:
            status = SliderStatus.FAULT
        elif self.travel_m is not None and stroke <= -self.travel_m + 1e-4:
            status = SliderStatus.LEFT_LIMIT
        elif self.travel_m is not None and stroke >= self.travel_m - 1e-4:
            status = SliderStatus.RIGHT_LIMIT
        with self._lock:
            if sw & SW_FAULT and not self._statusword & SW_FAULT:
                if self._fault is None:
                    self._fault = DriveFault(0, "statusword fault bit", t)
                self._events.append(("actuator_fault", "statusword fault bit"))
            elif self._statusword & SW_FAULT and not sw & SW_FAULT:
                self._fault = None
                self._reset_pending = False
                self._events.append(("fault_cleared", ""))
            self._statusword = sw
            self._counter = (self._counter + 1) % 16
            self._feedback = Timed(SliderFeedback(stroke, status, self._counter), t)
            self._fb_seq += 1
            self._t_tpdo = t_in
            self._lock.notify_all()
            feedback = self._feedback
        for callback in self._fb_callbacks:  # a SYNC-driven loop without a thread hop
            try:
                callback(feedback)
            except Exception:
                log.exception("feedback callback failed")

    def _on_emcy(self, err: EmcyError) -> None:
        with self._lock:
            if err.code == 0:
                return  # error reset
            self._fault = DriveFault(err.code, err.get_desc(), self._clock())
            self._events.append(("actuator_fault", f"EMCY 0x{err.code:04X} {err.get_desc()}"))
            log.warning("CiA 402 drive %d: EMCY %s", self.config.node_id, err)

    def _on_heartbeat(self, state: int) -> None:
        with self._lock:
            self._last_hb = self._clock()
            if not self._link_ok:
                self._link_ok = True
                if self._started:
                    self._events.append(("link_restored", ""))

    def _check_heartbeat(self) -> None:
        with self._lock:
            if not self._link_ok or self._last_hb is None:
                return
            if self._clock() - self._last_hb > self.config.heartbeat_timeout_s:
                self._link_ok = False
                self._events.append(("link_lost", "drive heartbeat timed out"))
                log.warning("CiA 402 drive %d: heartbeat lost", self.config.node_id)

    # -- the Actuator contract --------------------------------------------------------------
    def command(
        self,
        stroke_m: float,
        velocity_m_s: float = 0.0,
        *,
        mode: ActuatorMode = ActuatorMode.POSITION,
        enable: bool = True,
    ) -> bool:
        """Write the RPDO for this cycle; ``False`` if the drive is not usable (not
        started, link lost)."""
        if not self._started or not self.link_ok():
            return False
        mode = ActuatorMode(mode)
        with self._lock:
            sw = self._statusword
            fb = self._feedback
        if mode == ActuatorMode.OFF:
            enable = False
        if mode == ActuatorMode.CENTRE:
            stroke_m = 0.0
        if mode == ActuatorMode.VELOCITY:  # the drive positions only: integrate here
            base = self._velocity_target
            if base is None:
                base = fb.value.stroke_m if fb is not None else 0.0
            stroke_m = base + velocity_m_s * self.sync_period_s
            self._velocity_target = stroke_m
        else:
            self._velocity_target = None
        if self.travel_m is not None:
            stroke_m = min(max(stroke_m, -self.travel_m), self.travel_m)
        target = self.config.counts(stroke_m)
        cw = self._controlword(sw, "OPERATION ENABLED" if enable else "READY TO SWITCH ON")
        if self.mode == DriveMode.PP and cw == State402.CW_OPERATION_ENABLED:
            if target != self._last_target:
                self._pp_toggle = not self._pp_toggle
                if self._pp_toggle:  # rising edge of "new set point"
                    self._last_target = target
                cw |= CW_CHANGE_IMMEDIATELY | (CW_NEW_SETPOINT if self._pp_toggle else 0)
            else:
                self._pp_toggle = False
        # the RPDO as _map_pdos mapped it, packed here (canopen's per-variable encoding
        # took ~8 us more per cycle)
        target = min(max(target, INT32_MIN), INT32_MAX)
        self._last_rpdo = (cw, target)
        data = RPDO1_LAYOUT.pack(cw, target)
        t_issue = time.perf_counter_ns()
        try:
            self.network.send_message(self._rpdo_cob_id, data)
        except can.CanError as exc:
            log.debug("RPDO send failed: %s", exc)
            return False
        t_sent = time.perf_counter_ns()
        with self._lock:
            if self._t_tpdo is not None and self._answered_seq != self._fb_seq:
                self._latency.append((t_sent - self._t_tpdo) * 1e-9)
                self._latency_issue.append((t_issue - self._t_tpdo) * 1e-9)
                self._answered_seq = self._fb_seq
        return True

    def _rpdo_map(self) -> Any:
        """canopen's RPDO1 with the last command's values (for its own transmissions)."""
        rpdo = self.node.rpdo[1]
        if self._last_rpdo is not None:
            rpdo[0x6040].raw, rpdo[0x607A].raw = self._last_rpdo
        return rpdo

    def _controlword(self, sw: int, target: str) -> int:
        """The controlword that takes the drive one step toward ``target`` (non-blocking,
        from canopen's CiA 402 transition table); a fault is only reset on request."""
        state = next(
            (name for name, (mask, bits) in State402.SW_MASK.items() if sw & mask == bits),
            "NOT READY TO SWITCH ON",
        )
        if state in ("FAULT", "FAULT REACTION ACTIVE"):
            if not self._reset_pending:
                return 0
            # 0 then 0x80, each held for RESET_PHASE commands until the drive leaves
            # FAULT: a rising edge of bit 7 that several SYNCs see (the drive applies
            # only the last RPDO before each SYNC, so a one-command pulse may be lost)
            self._reset_count += 1
            return CW_FAULT_RESET if (self._reset_count // RESET_PHASE) % 2 else 0
        if state == target:
            return State402.CW_COMMANDS_CODE[target]  # hold it: 0x0F or 0x06
        if (state, target) in State402.TRANSITIONTABLE:
            nxt = target
        else:
            nxt = State402.next_state_indirect(state)
        return State402.TRANSITIONTABLE.get((state, nxt), State402.CW_SHUTDOWN)

    def feedback(self) -> Timed[SliderFeedback] | None:
        """The stroke of the drive's last TPDO (``status`` FAULT while it is faulted)."""
        with self._lock:
            return self._feedback

    # -- status ---------------------------------------------------------------------------
    @property
    def feedback_seq(self) -> int:
        """How many TPDO1s have come in."""
        with self._lock:
            return self._fb_seq

    def wait_feedback(
        self, timeout: float, after: int | None = None
    ) -> Timed[SliderFeedback] | None:
        """Block until the next TPDO (after the next SYNC), or with ``after`` (a
        :attr:`feedback_seq`) until one after that; ``None`` on timeout."""
        with self._lock:
            seq = self._fb_seq if after is None else after
            self._lock.wait_for(lambda: self._fb_seq != seq, timeout)
            return self._feedback if self._fb_seq != seq else None

    def add_feedback_callback(self, callback: Callable[[Timed[SliderFeedback]], None]) -> None:
        """Call ``callback(feedback)`` on the receive thread for every TPDO1; it may call
        :meth:`command` at once (the lowest TPDO → RPDO latency: no thread wake-up)."""
        self._fb_callbacks.append(callback)

    @property
    def tpdo_perf_ns(self) -> int:
        """:func:`time.perf_counter_ns` when the last TPDO1 came in (0: none yet)."""
        with self._lock:
            return self._t_tpdo or 0

    def link_ok(self) -> bool:
        """The drive's heartbeat arrives (within ``heartbeat_timeout``). A heartbeat found
        stale here is the ``link_lost`` event at once (not only at the SYNC thread's next
        check), so the answer and :meth:`events` agree."""
        self._check_heartbeat()
        with self._lock:
            return self._last_hb is not None and self._link_ok

    def fault(self) -> DriveFault | None:
        """The drive's fault, or ``None``."""
        with self._lock:
            return self._fault

    @property
    def statusword(self) -> int:
        with self._lock:
            return self._statusword

    @property
    def state(self) -> str:
        """The CiA 402 state of the last statusword (canopen's names)."""
        return self.node.state

    def events(self) -> list[tuple[str, str]]:
        """Events since the last call, oldest first: ``("actuator_fault", detail)``,
        ``("fault_cleared", "")``, ``("link_lost", detail)``, ``("link_restored", "")``."""
        with self._lock:
            out = list(self._events)
            self._events.clear()
            return out

    def request_fault_reset(self) -> None:
        """Reset a fault from :meth:`command` (non-blocking: controlword 0, then bit 7,
        until the statusword leaves FAULT)."""
        self._reset_pending = True
        self._reset_count = 0

    def reset_fault(self) -> bool:
        """Reset a fault and enable again with ``BaseNode402.reset_from_fault``
        (blocking, up to about a second); ``True`` if the drive is enabled."""
        rpdo = self._rpdo_map()
        rpdo.start(self.sync_period_s)  # as in start(): BaseNode402 only sets the data
        try:
            wait = max(self.node.TIMEOUT_CHECK_TPDO, 50 * self.sync_period_s)
            self.node.check_statusword(timeout=wait)
            self.node.reset_from_fault()
        except RuntimeError as exc:
            log.warning("fault reset failed: %s", exc)
        finally:
            rpdo.stop()
        return self.node.state == "OPERATION ENABLED"

    def timing(self) -> DriveTiming:
        """TPDO-in → RPDO-out latencies measured so far (only commands sent after a new
        TPDO count)."""
        with self._lock:
            data = sorted(self._latency)
            issue = sorted(self._latency_issue)
        if not data:
            return DriveTiming(0, float("nan"), float("nan"), float("nan"))

        def pct(d: list[float], q: float) -> float:
            return d[min(len(d) - 1, int(q * len(d)))] * 1e6

        return DriveTiming(
            len(data), pct(data, 0.5), pct(data, 0.99), data[-1] * 1e6,
            pct(issue, 0.5), pct(issue, 0.99),
        )  # fmt: skip

    # -- shutdown ---------------------------------------------------------------------------
    def shutdown(self) -> None:
        """Disable the drive (``READY TO SWITCH ON``), stop SYNC and heartbeat; safe twice."""
        if self._started and self.link_ok():
            try:
                rpdo = self._rpdo_map()
                rpdo[0x6040].raw = State402.CW_SHUTDOWN
                rpdo.transmit()
                for _ in range(3):
                    time.sleep(self.sync_period_s)
                    if self._sync_taken:  # CSP applies it at a SYNC: the loop sent them
                        self.send_sync()
            except can.CanError as exc:
                log.debug("disable failed: %s", exc)
        self._started = False
        self._stop.set()
        if self._sync_thread is not None:
            self._sync_thread.join(1.0)
            self._sync_thread = None
        if self._hb_task is not None:
            self._hb_task.stop()
            self._hb_task = None
        self.release_receive()
        if self._owns_network:
            self.network.disconnect()
            self._owns_network = False

    def __enter__(self) -> Cia402Actuator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()


def open_cia402_actuator(
    config: Cia402Config,
    bus_config: dict[str, Any],
    *,
    loop_rate_hz: float,
    travel_m: float | None = None,
    start: bool = True,
) -> Cia402Actuator:
    """Open a canopen network on its own bus and bring the drive up.

    Parameters
    ----------
    config : Cia402Config
        The ``[cia402]`` settings (:func:`guidectl.canopen.config.load_canopen_config`).
    bus_config : dict
        python-can keywords for the bus the drive is on, as for the ``can`` link kind
        (``interface``, ``channel``, ``host``, ``port`` ...); a link configuration with
        ``kind`` = ``"can"`` or ``"virtual"`` is taken as well (e.g.
        ``VirtualRig.link_config()``). With socketcand and SocketCAN this is a second
        connection next to the guidectl link's; a pty (slcan) cannot be shared.
    loop_rate_hz : float
        The loop rate: the SYNC rate and the drive's communication cycle period.
    travel_m : float, optional
        Slider travel (the rig profile's ``guide_max_stroke``).
    start : bool
        Run :meth:`Cia402Actuator.start` (NMT, SDO, PDO, 402 state machine).
    """
    from guidectl.link.can_link import CanLink

    if not loop_rate_hz > 0:
        raise ConfigError(f"loop_rate_hz must be > 0, got {loop_rate_hz!r}")
    bus_config = dict(bus_config)
    kind = bus_config.pop("kind", "can")
    if kind == "virtual":
        bus_config.update(interface="virtual", ignore_config=True)
    elif kind != "can":
        raise ConfigError(f"a CiA 402 drive needs a CAN bus, not a {kind!r} link")
    bus = CanLink._open_bus(bus_config)
    network = canopen.Network(bus)
    network.connect()  # a notifier on the bus we opened
    actuator = Cia402Actuator(
        network, config, sync_period_s=1.0 / loop_rate_hz, travel_m=travel_m, owns_network=True
    )
    if start:
        try:
            actuator.start()
        except BaseException:
            actuator.shutdown()
            raise
    return actuator
