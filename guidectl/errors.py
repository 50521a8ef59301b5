"""The one exception root of guidectl.

Every error raised on purpose by guidectl, firmware_sim or hil derives from
:class:`GuidectlError`, and also from the builtin it resembles, so callers may
catch either::

    GuidectlError
    ├── PhysicsInputError   (ValueError)   non-physical argument to guidectl.physics
    ├── StrokeRangeError    (ValueError)   stroke / angle beyond the mechanism's reach
    ├── ConfigError         (ValueError)   bad configuration value or type
    │   └── RigProfileError                bad rig profile (names the key)
    ├── ProtocolError       (ValueError)   undecodable frame (names the reason)
    ├── LinkError           (OSError)      the rig link failed
    │   └── LinkTimeoutError (TimeoutError) nothing arrived in time
    ├── ExperimentError     (RuntimeError) a sweep / bench plan could not run
    │   └── StoredSweepError (ValueError)  a stored sweep that is not what a sweep writes
    ├── SchedulingError     (PermissionError) the OS refused the real-time scheduling
    └── OutputPathError     (OSError)      an output path that is no regular file (a device
                                           node, a FIFO, a symlink, a directory)
"""

from __future__ import annotations


class GuidectlError(Exception):
    """Root of every guidectl error."""


class PhysicsInputError(GuidectlError, ValueError):
    """A non-physical argument was given to a physics function (names the field)."""


class StrokeRangeError(GuidectlError, ValueError):
    """A stroke or roller angle lies beyond the mechanism's reach."""


class ConfigError(GuidectlError, ValueError):
    """A configuration value is missing, of the wrong type or non-physical."""


class RigProfileError(ConfigError):
    """A rig profile is invalid; the message names the offending key."""


class ProtocolError(GuidectlError, ValueError):
    """A frame could not be decoded; ``reason`` is a short machine-readable tag."""

    def __init__(self, message: str, reason: str = "invalid") -> None:
        super().__init__(message)
        self.reason = reason


class LinkError(GuidectlError, OSError):
    """The link to the rig failed (closed, refused, lost)."""


class LinkTimeoutError(LinkError, TimeoutError):
    """Nothing arrived from the rig within the timeout."""


class ExperimentError(GuidectlError, RuntimeError):
    """An experiment plan could not be executed."""


class StoredSweepError(ExperimentError, ValueError):
    """A stored sweep (``sweep.json``) whose header or points are not what a sweep writes;
    names the file, the point and the key."""


class SchedulingError(GuidectlError, PermissionError):
    """The OS refused the real-time scheduling asked for (names the policy, priority
    and the OS's reason)."""


class OutputPathError(GuidectlError, OSError):
    """An output path names something a result must not replace: a device node, a FIFO,
    a socket, a directory, or (unless asked for) a symbolic link. Names the path."""
