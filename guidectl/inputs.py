"""Input files read safely: a regular file, below a size cap, UTF-8, nested no deeper than
a cap.

Every file a user names (a rig profile, a scenario, a campaign spec, a CANopen
configuration, a stored sweep) is read through here, so that ``--rig /dev/zero`` is refused
instead of filling the memory, a FIFO is refused instead of hanging for ever, and a file of
ten thousand nested brackets is refused with one line instead of a ``RecursionError``.
"""

from __future__ import annotations

import json
import os
import stat
import tomllib
from pathlib import Path
from typing import Any

from guidectl.atomicio import file_kind
from guidectl.errors import ConfigError

__all__ = [
    "MAX_DEPTH",
    "MAX_INPUT_BYTES",
    "InputFileError",
    "check_depth",
    "load_json",
    "load_toml",
    "parse_json",
    "parse_toml",
    "read_input_text",
]

MAX_INPUT_BYTES = 16 * 1024 * 1024
"""Largest input file read, bytes (the shipped ones are a few kB; a sweep.json ~1 MB)."""

MAX_DEPTH = 32
"""Deepest nesting of tables, arrays or objects accepted (the shipped formats use 4)."""


class InputFileError(ConfigError):
    """An input file that cannot be read as one: not a regular file, too large, not
    UTF-8, or nested too deeply. Names the file."""


def read_input_text(path: str | os.PathLike[str], what: str = "input file") -> str:
    """The text of a regular UTF-8 file of at most :data:`MAX_INPUT_BYTES`.

    Parameters
    ----------
    path : str or Path
        The file (a symbolic link to a regular file is fine).
    what : str
        What the file is, for the message ("rig profile", "scenario", ...).

    Returns
    -------
    str

    Raises
    ------
    InputFileError
        If it is a FIFO, a device node, a socket or a directory, larger than the cap, or
        not UTF-8.
    OSError
        If it cannot be opened (missing, no permission), with the file name.
    """
    p = Path(path)
    st0 = os.stat(p)  # before opening: opening some device nodes has side effects
    if not stat.S_ISREG(st0.st_mode):
        raise InputFileError(
            f"{p}: the {what} must be a regular file, not {file_kind(st0.st_mode)}"
        )
    # O_NONBLOCK: a FIFO put there since the stat must not wait for a writer for ever
    flags = os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NOCTTY", 0)
    fd = os.open(p, flags)
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise InputFileError(
                f"{p}: the {what} must be a regular file, not {file_kind(st.st_mode)}"
            )
        if st.st_size > MAX_INPUT_BYTES:
            raise InputFileError(
                f"{p}: the {what} is {st.st_size} bytes; at most {MAX_INPUT_BYTES} are read"
            )
        chunks: list[bytes] = []
        size = 0
        while size <= MAX_INPUT_BYTES:  # a file that grows while read is capped too
            try:
                chunk = os.read(fd, 1 << 20)
            except BlockingIOError:  # pragma: no cover - regular files do not block
                continue
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
        if size > MAX_INPUT_BYTES:
            raise InputFileError(f"{p}: the {what} is over {MAX_INPUT_BYTES} bytes")
    finally:
        os.close(fd)
    try:
        return b"".join(chunks).decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputFileError(
            f"{p}: not UTF-8 text (byte 0x{exc.object[exc.start]:02x} at offset "
            f"{exc.start}); save the {what} as UTF-8"
        ) from None


def check_depth(value: Any, what: str, limit: int = MAX_DEPTH) -> None:
    """Raise :class:`InputFileError` if ``value`` nests dicts/lists deeper than ``limit``.

    Iterative, so a deep value cannot exhaust the stack here either.
    """
    stack: list[tuple[Any, int]] = [(value, 1)]
    while stack:
        v, depth = stack.pop()
        if isinstance(v, dict):
            children = list(v.values())
        elif isinstance(v, list):
            children = v
        else:
            continue
        if depth > limit:
            raise InputFileError(f"{what}: nested deeper than {limit} levels")
        stack.extend((c, depth + 1) for c in children)


def parse_toml(text: str, what: str) -> dict[str, Any]:
    """Parse TOML text, refusing nesting deeper than :data:`MAX_DEPTH` with one line.

    Raises
    ------
    InputFileError
        If nested too deeply.
    tomllib.TOMLDecodeError
        If it is not TOML (callers word it for their format).
    """
    try:
        data = tomllib.loads(text)
    except RecursionError:
        raise InputFileError(f"{what}: nested too deeply to read") from None
    check_depth(data, what)
    return data


def parse_json(text: str | bytes, what: str) -> Any:
    """Parse JSON text, refusing nesting deeper than :data:`MAX_DEPTH` and integers of
    more than 4300 digits (Python's own limit) with one line.

    Raises
    ------
    InputFileError
        If nested too deeply, or an integer is too long.
    json.JSONDecodeError
        If it is not JSON.
    """
    try:
        data = json.loads(text)
    except RecursionError:
        raise InputFileError(f"{what}: nested too deeply to read") from None
    except ValueError as exc:
        if isinstance(exc, json.JSONDecodeError):
            raise
        raise InputFileError(f"{what}: {exc}") from None  # an integer of too many digits
    check_depth(data, what)
    return data


def load_toml(path: str | os.PathLike[str], what: str) -> dict[str, Any]:
    """:func:`read_input_text` then :func:`parse_toml` (the file named in errors)."""
    return parse_toml(read_input_text(path, what), f"{path}")


def load_json(path: str | os.PathLike[str], what: str) -> Any:
    """:func:`read_input_text` then :func:`parse_json` (the file named in errors)."""
    return parse_json(read_input_text(path, what), f"{path}")
