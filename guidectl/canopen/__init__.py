"""CANopen devices on the guide's bus: a CiA 402 slider drive and a CANopen edge sensor.

Built on the ``canopen`` library. The project's own messages use 29-bit identifiers
(docs/protocol.md, "ID plan"), so they share a bus with a CANopen network.

* :class:`~guidectl.canopen.drive.Cia402Actuator` /
  :func:`~guidectl.canopen.drive.open_cia402_actuator`: the slider through a CiA 402
  drive (implements :class:`guidectl.link.contracts.Actuator`).
* :class:`~guidectl.canopen.sensor.CanopenEdgeSensor`: an edge position from a TPDO
  (implements :class:`guidectl.link.contracts.EdgeSensor`).
* :mod:`~guidectl.canopen.config`: their settings (``[cia402]``, ``[canopen_sensor]``).
* :mod:`~guidectl.canopen.cia301`: the CiA 301 predefined connection set.
"""

from guidectl.canopen.config import (
    DEFAULT_EDS,
    CanopenSensorConfig,
    Cia402Config,
    DriveMode,
    load_canopen_config,
)
from guidectl.canopen.drive import Cia402Actuator, DriveFault, DriveTiming, open_cia402_actuator
from guidectl.canopen.sensor import CanopenEdgeSensor

__all__ = [
    "DEFAULT_EDS",
    "CanopenEdgeSensor",
    "CanopenSensorConfig",
    "Cia402Actuator",
    "Cia402Config",
    "DriveFault",
    "DriveMode",
    "DriveTiming",
    "load_canopen_config",
    "open_cia402_actuator",
]
