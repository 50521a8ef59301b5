"""The rig port with the slider on a CiA 402 drive: sensors from the rig, the slider
through CANopen.

:class:`Cia402Port` composes a :class:`~guidectl.link.port.LinkPort` (the edge sensors,
web state and rig heartbeat, on the project's 29-bit messages) with a
:class:`~guidectl.canopen.drive.Cia402Actuator` (the slider: RPDO set-point, TPDO
feedback, SYNC, heartbeats). The loop sees one :class:`~guidectl.port.RigPort`; it does not
know a drive is there:

* the slider's stroke and status come from the drive's TPDO (``fault`` while the 402
  state machine is in FAULT), so the loop's actuator monitor reacts as it does to the
  native actuator; when the loop asks for the drive again after the fault, the port
  requests the 402 fault reset (controlword bit 7 edge);
* a lost drive heartbeat is a lost link (``link_ok`` is false): the loop stops
  commanding and waits for fresh data;
* the controller heartbeat on the project's bus is still produced (the rig's sensors
  watch it); no ``ActuatorCommand`` goes to the rig.
"""

from __future__ import annotations

import logging
from typing import Any

from guidectl.canopen.drive import Cia402Actuator
from guidectl.link.port import LinkPort
from guidectl.port import NEVER, RigCommand, RigInputs, SliderInput
from guidectl.protocol.messages import SliderStatus

__all__ = ["Cia402Port"]

log = logging.getLogger(__name__)


class Cia402Port:
    """A :class:`~guidectl.port.RigPort`: sensors over ``sensors``, the slider on ``drive``.

    Parameters
    ----------
    sensors : LinkPort
        The rig's sensors (its ``ActuatorCommand`` is not used).
    drive : Cia402Actuator
        A started drive.
    """

    def __init__(self, sensors: LinkPort, drive: Cia402Actuator) -> None:
        self.sensors = sensors
        self.drive = drive
        self.drive_events: list[tuple[str, str]] = []
        self._last_rx = 0.0
        self._age = NEVER
        self._reset_asked = False
        self._sensors_ok = True

    @property
    def link(self) -> Any:
        """The sensors' link (for callers that send rig messages of their own)."""
        return self.sensors.link

    @property
    def rejected(self) -> Any:
        return self.sensors.rejected

    @property
    def implausible_web_state(self) -> int:
        return self.sensors.implausible_web_state

    def read(self) -> RigInputs:
        inputs = self.sensors.read()
        fb = self.drive.feedback()
        slider = SliderInput()
        if fb is not None:
            slider.stroke = fb.value.stroke_m
            slider.status = fb.value.status
            slider.fresh = fb.t_rx != self._last_rx
            self._last_rx = fb.t_rx
            self._age = 0 if slider.fresh else min(NEVER, self._age + 1)
            slider.age = self._age
        if self.drive.fault() is not None:
            slider.status = SliderStatus.FAULT
        inputs.slider = slider
        self._sensors_ok = inputs.link_ok
        inputs.link_ok = inputs.link_ok and self.drive.link_ok()
        for name, detail in self.drive.events():
            self.drive_events.append((name, detail))
            log.warning("drive: %s %s", name, detail)
        return inputs

    def write(self, t: float, command: RigCommand) -> None:
        if self.drive.fault() is None:
            self._reset_asked = False
        elif command.enable and not self._reset_asked:
            self.drive.request_fault_reset()  # the loop asks for the drive again
            self._reset_asked = True
        self.drive.command(command.stroke, mode=command.mode, enable=command.enable)
        self.sensors.heartbeat(t)

    def reconnect(self) -> bool:
        """Re-open the sensors' link unless only the drive is lost: a drive whose
        heartbeat stopped comes back by itself (its next heartbeat), and re-opening a
        healthy sensor link would only make the web look lost too."""
        if self._sensors_ok and not self.drive.link_ok():
            return False
        return self.sensors.reconnect()

    def reset_backoff(self) -> None:
        """The link is healthy again (the sensors' reconnect back-off restarts)."""
        self.sensors.reset_backoff()

    def describe(self) -> str:
        return f"{self.sensors.describe()} + CiA 402 drive node {self.drive.config.node_id}"

    def close(self, command: RigCommand | None = None) -> None:
        try:
            if command is not None:
                self.drive.command(command.stroke, mode=command.mode, enable=False)
        finally:
            self.drive.shutdown()
            self.sensors.close(None)

    def timing(self) -> dict[str, float]:
        """The drive's TPDO-in -> RPDO-out latency (µs) for the run summary: until the
        RPDO's send returned, and (``issue_*``) until it was called."""
        t = self.drive.timing()
        return {
            "samples": t.samples, "p50_us": t.p50_us, "p99_us": t.p99_us, "max_us": t.max_us,
            "issue_p50_us": t.issue_p50_us, "issue_p99_us": t.issue_p99_us,
        }  # fmt: skip
