"""guidectl: a hardware-in-the-loop controller for servo-positioned web guides.

The physics is J. J. Shelton, *Lateral Dynamics of a Moving Web*, PhD thesis,
Oklahoma State University, 1968 (see :mod:`guidectl.physics`).
"""

from guidectl import _threads  # noqa: F401  (first: before numpy loads OpenBLAS)
from guidectl.errors import (
    ConfigError,
    GuidectlError,
    LinkError,
    LinkTimeoutError,
    ProtocolError,
    RigProfileError,
    SchedulingError,
    StrokeRangeError,
)

__all__ = [
    "ConfigError",
    "GuidectlError",
    "LinkError",
    "LinkTimeoutError",
    "ProtocolError",
    "RigProfileError",
    "SchedulingError",
    "StrokeRangeError",
]

__version__ = "0.1.0"
