"""The rig firmware's drive guard: the rules a strict rig enforces on the controller.

docs/protocol.md ("Firmware rules") states them; in short, on the rig's own clock (sim
time; in lockstep it advances only with the lockstep clock):

* **Power-on**: the drive is disabled until ``CtrlHeartbeat`` frames are arriving *and*
  an ``ActuatorCommand`` with ``Enable = 1`` is received.
* **Heartbeat watchdog**: once heartbeats have been seen, a silence of more than
  :data:`HEARTBEAT_TIMEOUT_US` is a fault: the drive is disabled (the slider brakes to a
  stop), ``RigHeartbeat.State = fault`` and ``SliderFeedback.Status = fault``.
* **Stuck controller**: an ``ActuatorCommand`` whose rolling counter repeats the previous
  one is not applied (the drive keeps the last fresh set point); repeats without a
  fresh command for more than :data:`STUCK_TIMEOUT_US` are a fault, as above.
* **Re-enable** after a fault only when heartbeats are back (the last one less than the
  timeout ago) *and* an ``Enable`` 0 -> 1 edge arrives in fresh commands.
"""

from __future__ import annotations

from enum import StrEnum

from guidectl.protocol.messages import ActuatorCommand

__all__ = ["HEARTBEAT_TIMEOUT_US", "STUCK_TIMEOUT_US", "DriveFault", "DriveGuard"]

HEARTBEAT_TIMEOUT_US = 300_000
"""No CtrlHeartbeat for longer than this disables the drive (3 missed 100 ms beats)."""
STUCK_TIMEOUT_US = 300_000
"""Repeated ActuatorCommand counters for longer than this disable the drive."""


class DriveFault(StrEnum):
    HEARTBEAT_LOST = "heartbeat_lost"
    STUCK_CONTROLLER = "stuck_controller"


class DriveGuard:
    """Decides whether the controller may drive the slider (see module notes).

    Parameters
    ----------
    heartbeat_timeout_us, stuck_timeout_us : int
        The two watchdog times, µs of rig time.
    """

    def __init__(
        self,
        heartbeat_timeout_us: int = HEARTBEAT_TIMEOUT_US,
        stuck_timeout_us: int = STUCK_TIMEOUT_US,
    ) -> None:
        self.heartbeat_timeout_us = int(heartbeat_timeout_us)
        self.stuck_timeout_us = int(stuck_timeout_us)
        self.fault: DriveFault | None = None
        self.armed = False
        """The firmware lets the command's Enable through."""
        self.faults_raised = 0
        self._last_hb_us: int | None = None
        self._repeat_since_us: int | None = None
        self._last_enable = False

    def heartbeat(self, now_us: int) -> None:
        """A CtrlHeartbeat arrived."""
        self._last_hb_us = now_us

    def heartbeat_ok(self, now_us: int) -> bool:
        """Heartbeats are arriving (the last one within the timeout)."""
        return (
            self._last_hb_us is not None and now_us - self._last_hb_us <= self.heartbeat_timeout_us
        )

    def command(self, cmd: ActuatorCommand, fresh: bool, now_us: int) -> ActuatorCommand | None:
        """Filter one received ActuatorCommand.

        Parameters
        ----------
        cmd : ActuatorCommand
            As decoded.
        fresh : bool
            False when its counter repeats the previous one.
        now_us : int
            Rig time.

        Returns
        -------
        ActuatorCommand or None
            What the drive should latch (``Enable`` forced to 0 while not armed), or None
            for a repeated command (ignored).
        """
        if not fresh:
            if self._repeat_since_us is None:
                self._repeat_since_us = now_us
            return None
        self._repeat_since_us = None
        edge = cmd.enable and not self._last_enable
        self._last_enable = cmd.enable
        if cmd.enable and self.heartbeat_ok(now_us):
            if self.fault is None and not self.armed:
                self.armed = True  # power-on: heartbeats present and the first Enable = 1
            elif self.fault is not None and edge:
                self.fault, self.armed = None, True
        if self.armed and self.fault is None:
            return cmd
        return ActuatorCommand(
            cmd.stroke_setpoint_m, cmd.velocity_m_s, False, cmd.mode, cmd.counter
        )

    def tick(self, now_us: int) -> DriveFault | None:
        """Run the watchdogs; return the fault raised now (None if none)."""
        if self.fault is not None:
            return None
        fault = None
        if self._last_hb_us is not None and not self.heartbeat_ok(now_us):
            fault = DriveFault.HEARTBEAT_LOST
        elif (
            self._repeat_since_us is not None
            and now_us - self._repeat_since_us > self.stuck_timeout_us
        ):
            fault = DriveFault.STUCK_CONTROLLER
        if fault is not None:
            self.fault, self.armed = fault, False
            self.faults_raised += 1
        return fault
