"""What the console lets an operator change, and the one check of every request's value.

Used in both of the console's processes: the web server checks a request with
:meth:`ConsoleRules.validate` before it forwards it (a bad value gets its 422 at once),
and the loop's process checks the forwarded value again with the same method before it
applies it (nothing from the pipe reaches the loop unchecked). Imports no loop code but
the mode names, so the server's process stays small.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Iterable, Mapping
from typing import TYPE_CHECKING, Any

from guidectl.errors import ConfigError
from guidectl.loop.config import Mode

if TYPE_CHECKING:
    from guidectl.rig.profile import RigProfile

__all__ = ["MODES", "BadValueError", "Command", "ConsoleRules"]

MODES = tuple(m.value for m in Mode)
"""Mode names the console accepts (off, manual, servo-centre, auto)."""


class BadValueError(ConfigError):
    """A console request with a value the loop cannot take (the HTTP API's 422)."""


class Command(enum.StrEnum):
    """What a console request asks the loop to do."""

    MODE = "mode"
    GUIDE_POINT = "guide_point"
    JOG = "jog"
    DEADBAND = "deadband"
    CONTROLLER = "controller"
    RECORD = "record"


def _finite(value: Any, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise BadValueError(f"{what} must be a number (got {value!r})")
    try:
        v = float(value)
    except OverflowError:  # an integer of hundreds of digits
        raise BadValueError(
            f"{what} must be finite (got an integer of {len(str(value))} digits)"
        ) from None
    if not math.isfinite(v):
        raise BadValueError(f"{what} must be finite (got {value!r})")
    return v


def _within(value: Any, what: str, unit: str, bound: float, why: str) -> float:
    """``value`` (in ``unit``, milli-SI) checked to lie within ``±bound``; in SI units."""
    v = _finite(value, f"{what} ({unit})")
    if abs(v) > bound:
        raise BadValueError(f"{what} must lie within ±{bound:.4g} {unit}, {why} (got {v:g} {unit})")
    return v * 1e-3


@dataclasses.dataclass(frozen=True)
class ConsoleRules:
    """The ranges and choices of the operator's settings (JSON-able, for the server's
    process).

    Parameters
    ----------
    ranges : mapping of str to float
        ``guide_point_mm`` (±), ``jog_mm_s`` (±) and ``deadband_mm`` (0 to it).
    controllers : tuple of str
        The controllers the operator may choose from.
    cycle_log : bool
        Whether the console has a cycle log to start and stop.
    """

    ranges: Mapping[str, float]
    controllers: tuple[str, ...]
    cycle_log: bool

    @classmethod
    def for_rig(
        cls, profile: RigProfile, controllers: Iterable[str], cycle_log: bool
    ) -> ConsoleRules:
        """The rules on this rig: the guide point within the sensors' half proportional
        band, the jog within the servo's rate, the dead band up to a quarter band."""
        band = profile.sensors_proportional_band
        return cls(
            ranges={
                "guide_point_mm": band / 2 * 1e3,
                "jog_mm_s": profile.servo_max_rate * 1e3,
                "deadband_mm": band / 4 * 1e3,
            },
            controllers=tuple(controllers),
            cycle_log=cycle_log,
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form (:meth:`from_dict` reads it back)."""
        return {
            "ranges": dict(self.ranges),
            "controllers": list(self.controllers),
            "cycle_log": self.cycle_log,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ConsoleRules:
        """The rules of :meth:`to_dict`."""
        return cls(
            ranges={k: float(v) for k, v in d["ranges"].items()},
            controllers=tuple(d["controllers"]),
            cycle_log=bool(d["cycle_log"]),
        )

    def validate(self, command: Command | str, value: Any) -> Any:
        """Check a request's value; return it in SI units (a :class:`Mode` for a mode)
        or raise :class:`BadValueError` naming what is wrong."""
        try:
            command = Command(command)
        except ValueError:
            raise BadValueError(f"unknown command {command!r}") from None
        r = self.ranges
        if command == Command.MODE:
            if value not in MODES:
                raise BadValueError(f"mode must be one of {', '.join(MODES)} (got {value!r})")
            return Mode(value)
        if command == Command.GUIDE_POINT:
            band = "the sensors' half proportional band"
            return _within(value, "guide point", "mm", r["guide_point_mm"], band)
        if command == Command.JOG:
            return _within(value, "jog speed", "mm/s", r["jog_mm_s"], "the servo's rate")
        if command == Command.DEADBAND:
            v = _finite(value, "dead band (mm)")
            if not 0 <= v <= r["deadband_mm"]:
                raise BadValueError(
                    f"dead band must lie in [0, {r['deadband_mm']:.4g}] mm (got {v:g} mm)"
                )
            return v * 1e-3
        if command == Command.CONTROLLER:
            if value not in self.controllers:
                raise BadValueError(
                    f"controller must be one of {', '.join(self.controllers)} (got {value!r})"
                )
            return value
        # Command.RECORD
        if not isinstance(value, bool):
            raise BadValueError(f"record must be true or false (got {value!r})")
        if not self.cycle_log:
            raise BadValueError("this console runs without a cycle log")
        return value
