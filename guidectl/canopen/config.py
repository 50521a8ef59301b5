"""CANopen device settings from a TOML section, with units (SI inside).

A CiA 402 slider drive (``[cia402]``) and a CANopen edge sensor (``[canopen_sensor]``)::

    [cia402]
    node_id = 5                  # the drive, 1-127
    mode = "csp"                 # "csp" (0x6060 = 8), "pp" (1), or "auto": CSP if 0x6502 says so
    position_resolution = "1 um" # slider stroke per drive count
    position_offset = "0 mm"     # stroke at count 0
    polarity = 1                 # -1: the drive counts the other way
    heartbeat = "100 ms"         # the drive's heartbeat (written to its 0x1017)
    heartbeat_timeout = "300 ms" # no drive heartbeat for this long: link lost
    host_node_id = 127           # guidectl's own node ID (its heartbeat COB-ID 0x700 + id)
    host_heartbeat = "100 ms"    # guidectl's heartbeat period
    host_heartbeat_timeout = "500 ms"  # the drive's consumer time (its 0x1016 sub 1)
    profile_velocity = "4 in/s"  # profile position mode (0x6081)
    eds = ""                     # the drive's EDS; empty: guidectl's reference drive

    [canopen_sensor]
    node_id = 6
    cob_id = 0                   # 0: the sensor's TPDO1, 0x180 + node_id
    position_offset_bits = 0
    position_length_bits = 32
    position_signed = true
    resolution = "1 um"          # edge position per count
    position_offset = "0 mm"
    status_offset_bits = 32      # status byte; status_length_bits = 0: no status
    status_length_bits = 8
    fault_mask = 0x80            # status bits (any set): fault > no_web > saturated
    no_web_mask = 0x01
    saturated_mask = 0x02
    timeout = "20 ms"

The rig profile does not take these sections (it describes the machine, not the
devices on its bus); :func:`load_canopen_config` reads them from their own file, or
:meth:`Cia402Config.from_section` from any mapping.
"""

from __future__ import annotations

import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from typing import Any

from guidectl.errors import ConfigError
from guidectl.inputs import load_toml
from guidectl.units import parse_quantity

__all__ = [
    "DEFAULT_EDS",
    "CanopenSensorConfig",
    "Cia402Config",
    "DriveMode",
    "load_canopen_config",
]

DEFAULT_EDS = str(resources.files("guidectl.canopen").joinpath("eds/guidectl-cia402-drive.eds"))
"""The EDS of guidectl's reference drive (the simulated one of ``firmware-sim --drive``)."""


class DriveMode:
    """``mode`` of a :class:`Cia402Config`."""

    CSP = "csp"
    PP = "pp"
    AUTO = "auto"
    ALL = (CSP, PP, AUTO)


def _node_id(value: Any, key: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 127:
        raise ConfigError(f"{key}: a CANopen node ID is an integer 1-127, got {value!r}")
    return value


def _check_keys(section: Mapping[str, Any], allowed: tuple[str, ...], name: str) -> None:
    unknown = sorted(set(section) - set(allowed))
    if unknown:
        raise ConfigError(f"[{name}]: unknown key(s) {', '.join(unknown)}; expected {allowed}")


def _positive(value: float, key: str) -> float:
    if not value > 0:
        raise ConfigError(f"{key}: must be > 0, got {value!r}")
    return value


@dataclass(frozen=True)
class Cia402Config:
    """How guidectl drives the slider through a CiA 402 drive (SI units)."""

    node_id: int
    mode: str = DriveMode.AUTO
    position_resolution_m: float = 1e-6
    position_offset_m: float = 0.0
    polarity: int = 1
    heartbeat_s: float = 0.1
    heartbeat_timeout_s: float = 0.3
    host_node_id: int = 127
    host_heartbeat_s: float = 0.1
    host_heartbeat_timeout_s: float = 0.5
    profile_velocity_m_s: float = 0.1016
    eds: str = DEFAULT_EDS

    KEYS = (
        "node_id", "mode", "position_resolution", "position_offset", "polarity", "heartbeat",
        "heartbeat_timeout", "host_node_id", "host_heartbeat", "host_heartbeat_timeout",
        "profile_velocity", "eds",
    )  # fmt: skip

    def __post_init__(self) -> None:
        _node_id(self.node_id, "cia402.node_id")
        _node_id(self.host_node_id, "cia402.host_node_id")
        if self.host_node_id == self.node_id:
            raise ConfigError("cia402: host_node_id must differ from the drive's node_id")
        if self.mode not in DriveMode.ALL:
            raise ConfigError(f"cia402.mode: one of {DriveMode.ALL}, got {self.mode!r}")
        if self.polarity not in (1, -1):
            raise ConfigError(f"cia402.polarity: 1 or -1, got {self.polarity!r}")
        _positive(self.position_resolution_m, "cia402.position_resolution")
        for key in ("heartbeat_s", "heartbeat_timeout_s", "host_heartbeat_s",
                    "host_heartbeat_timeout_s", "profile_velocity_m_s"):  # fmt: skip
            _positive(getattr(self, key), f"cia402.{key}")
        if self.heartbeat_timeout_s <= self.heartbeat_s:
            raise ConfigError("cia402.heartbeat_timeout must be longer than cia402.heartbeat")
        if self.host_heartbeat_timeout_s <= self.host_heartbeat_s:
            raise ConfigError(
                "cia402.host_heartbeat_timeout must be longer than cia402.host_heartbeat"
            )
        if not os.path.isfile(self.eds):
            raise ConfigError(f"cia402.eds: no such file {self.eds!r}")

    @classmethod
    def from_section(cls, section: Mapping[str, Any], name: str = "cia402") -> Cia402Config:
        """Parse a ``[cia402]`` table (quantities as ``"<number> <unit>"`` strings)."""
        _check_keys(section, cls.KEYS, name)
        if "node_id" not in section:
            raise ConfigError(f"[{name}]: missing key node_id")
        kw: dict[str, Any] = {"node_id": section["node_id"]}
        for key, field, dim in (
            ("position_resolution", "position_resolution_m", "length"),
            ("position_offset", "position_offset_m", "length"),
            ("heartbeat", "heartbeat_s", "time"),
            ("heartbeat_timeout", "heartbeat_timeout_s", "time"),
            ("host_heartbeat", "host_heartbeat_s", "time"),
            ("host_heartbeat_timeout", "host_heartbeat_timeout_s", "time"),
            ("profile_velocity", "profile_velocity_m_s", "speed"),
        ):
            if key in section:
                kw[field] = parse_quantity(section[key], dim, f"{name}.{key}")
        for key in ("mode", "polarity", "host_node_id"):
            if key in section:
                kw[key] = section[key]
        if section.get("eds"):
            kw["eds"] = str(section["eds"])
        return cls(**kw)

    def counts(self, stroke_m: float) -> int:
        """Drive counts for a slider stroke."""
        offset = stroke_m - self.position_offset_m
        return round(self.polarity * offset / self.position_resolution_m)

    def stroke(self, counts: int) -> float:
        """Slider stroke (m) for drive counts."""
        return self.polarity * counts * self.position_resolution_m + self.position_offset_m


@dataclass(frozen=True)
class CanopenSensorConfig:
    """Where an edge position arrives in a CANopen device's TPDO (SI units)."""

    node_id: int
    cob_id: int = 0
    position_offset_bits: int = 0
    position_length_bits: int = 32
    position_signed: bool = True
    resolution_m: float = 1e-6
    position_offset_m: float = 0.0
    status_offset_bits: int = 32
    status_length_bits: int = 8
    fault_mask: int = 0x80
    no_web_mask: int = 0x01
    saturated_mask: int = 0x02
    timeout_s: float = 0.02

    KEYS = (
        "node_id", "cob_id", "position_offset_bits", "position_length_bits", "position_signed",
        "resolution", "position_offset", "status_offset_bits", "status_length_bits",
        "fault_mask", "no_web_mask", "saturated_mask", "timeout",
    )  # fmt: skip

    def __post_init__(self) -> None:
        _node_id(self.node_id, "canopen_sensor.node_id")
        if self.cob_id == 0:
            object.__setattr__(self, "cob_id", 0x180 + self.node_id)
        if not 0x001 <= self.cob_id <= 0x7FF:
            raise ConfigError(f"canopen_sensor.cob_id: an 11-bit COB-ID, got {self.cob_id!r}")
        if not 1 <= self.position_length_bits <= 32:
            raise ConfigError("canopen_sensor.position_length_bits: 1-32")
        if not 0 <= self.status_length_bits <= 16:
            raise ConfigError("canopen_sensor.status_length_bits: 0-16")
        end = max(
            self.position_offset_bits + self.position_length_bits,
            self.status_offset_bits + self.status_length_bits if self.status_length_bits else 0,
        )
        if min(self.position_offset_bits, self.status_offset_bits) < 0 or end > 64:
            raise ConfigError("canopen_sensor: the fields must lie within the 64-bit PDO")
        _positive(self.resolution_m, "canopen_sensor.resolution")
        _positive(self.timeout_s, "canopen_sensor.timeout")

    @classmethod
    def from_section(
        cls, section: Mapping[str, Any], name: str = "canopen_sensor"
    ) -> CanopenSensorConfig:
        """Parse a ``[canopen_sensor]`` table."""
        _check_keys(section, cls.KEYS, name)
        if "node_id" not in section:
            raise ConfigError(f"[{name}]: missing key node_id")
        kw: dict[str, Any] = {}
        for key in cls.KEYS:
            if key not in section:
                continue
            if key in ("resolution", "position_offset"):
                field = "resolution_m" if key == "resolution" else "position_offset_m"
                kw[field] = parse_quantity(section[key], "length", f"{name}.{key}")
            elif key == "timeout":
                kw["timeout_s"] = parse_quantity(section[key], "time", f"{name}.{key}")
            elif key == "position_signed":
                if not isinstance(section[key], bool):
                    raise ConfigError(f"{name}.position_signed: true or false")
                kw[key] = section[key]
            else:
                value = section[key]
                if isinstance(value, bool) or not isinstance(value, int):
                    raise ConfigError(f"{name}.{key}: an integer, got {value!r}")
                kw[key] = value
        return cls(**kw)


def load_canopen_config(
    path: str | os.PathLike[str],
) -> tuple[Cia402Config | None, CanopenSensorConfig | None]:
    """Read ``[cia402]`` and ``[canopen_sensor]`` (either may be absent) from a TOML file."""
    try:
        data = load_toml(path, "CANopen settings")
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"cannot read CANopen settings {os.fspath(path)!r}: {exc}") from exc
    unknown = sorted(set(data) - {"cia402", "canopen_sensor"})
    if unknown:
        raise ConfigError(f"{os.fspath(path)}: unknown section(s) {unknown}")
    drive = Cia402Config.from_section(data["cia402"]) if "cia402" in data else None
    sensor = (
        CanopenSensorConfig.from_section(data["canopen_sensor"])
        if "canopen_sensor" in data
        else None
    )
    return drive, sensor
