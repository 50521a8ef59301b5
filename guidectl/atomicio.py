"""Atomic result files: every file on disk is either complete or absent.

A writer fills a temporary file next to the target (same directory, so the same
file system), flushes and ``fsync``\\ s it, then ``os.replace``\\ s it over the target
and ``fsync``\\ s the directory. If anything fails on the way (a full disk, a
permission error, an exception in the caller's code) the temporary file is removed
and the old target, if there was one, is left untouched.

The writers take an ``opener`` parameter (default :func:`open`) so that tests can
hand in a file system that fails (e.g. ``ENOSPC``) without patching this module.
"""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, Any

from guidectl.errors import OutputPathError

__all__ = [
    "Opener",
    "atomic_open",
    "atomic_write_bytes",
    "atomic_write_text",
    "check_output_path",
    "file_kind",
    "fsync_dir",
]


def _umask() -> int:
    old = os.umask(0o022)
    os.umask(old)
    return old


_MODE = 0o666 & ~_umask()
"""Permissions of a new result file (as :func:`open` would give it; mkstemp gives 0600)."""

Opener = Callable[..., IO[Any]]
"""Something that opens a file like :func:`open` (``opener(path, mode, **kw)``)."""


def fsync_dir(directory: str | Path) -> None:
    """``fsync`` a directory so a rename in it survives a power cut (best effort)."""
    with contextlib.suppress(OSError):
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def check_output_path(path: str | Path, *, follow_symlinks: bool = False) -> Path:
    """The path a result may be written to: a new path or a regular file.

    A result replaces its target (``os.replace``): on a device node (``/dev/null``), a FIFO,
    a socket or a directory that would destroy or hide it, and on a symbolic link it would
    replace the link, not write where it points. Those are refused before anything is
    written.

    Parameters
    ----------
    path : str or Path
        The target.
    follow_symlinks : bool
        Write to the regular file a symbolic link points to (the link stays).

    Returns
    -------
    Path
        The path to replace (the link's target when following one).

    Raises
    ------
    OutputPathError
        If the path exists and is not a regular file, or is a symbolic link and
        ``follow_symlinks`` is false (a new path is fine; its folder is the caller's).
    """
    target = Path(path)
    try:
        st = os.lstat(target)
    except FileNotFoundError:
        return target
    if stat.S_ISLNK(st.st_mode):
        if not follow_symlinks:
            raise OutputPathError(
                f"{target}: a symbolic link; results are written to regular files only"
            )
        return check_output_path(target.resolve(), follow_symlinks=False)
    if not stat.S_ISREG(st.st_mode):
        raise OutputPathError(
            f"{target}: {file_kind(st.st_mode)}; results are written to regular files only"
        )
    return target


def file_kind(mode: int) -> str:
    """What a file that is not a regular file is, for a message ("a FIFO", ...)."""
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISSOCK(mode):
        return "a socket"
    if stat.S_ISLNK(mode):
        return "a symbolic link"
    return "a device node"


@contextlib.contextmanager
def atomic_open(
    path: str | Path,
    mode: str = "w",
    *,
    encoding: str | None = "utf-8",
    newline: str | None = None,
    fsync: bool = True,
    opener: Opener = open,
) -> Iterator[IO[Any]]:
    """Open a temporary file that replaces ``path`` when the block ends without error.

    Parameters
    ----------
    path : str or Path
        The target file.
    mode : {"w", "wb"}
        Text or binary.
    encoding, newline : str, optional
        As for :func:`open` (text mode only).
    fsync : bool
        Flush the data (and the directory entry) to the disk before the rename.
    opener : callable
        Opens the temporary file (``opener(path, mode, ...)``); default :func:`open`.

    Raises
    ------
    OutputPathError
        If ``path`` is no regular file or new path (:func:`check_output_path`).
    OSError
        From the file system (e.g. ``ENOSPC``), with ``filename`` set to the target when
        the file system did not name one; the target is then unchanged and no temporary
        file is left behind.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open: mode must be 'w' or 'wb' (got {mode!r})")
    target = check_output_path(path)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        try:
            mode_bits = target.stat().st_mode & 0o777
        except OSError:
            mode_bits = _MODE
        os.chmod(tmp, mode_bits)
        kw: dict[str, Any] = {} if mode == "wb" else {"encoding": encoding, "newline": newline}
        with opener(tmp, mode, **kw) as fh:
            yield fh
            fh.flush()
            if fsync:
                os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if isinstance(exc, OSError) and exc.filename is None:
            exc.filename = str(target)
        raise
    if fsync:
        fsync_dir(target.parent)


def atomic_write_text(
    path: str | Path, text: str, *, fsync: bool = True, opener: Opener = open
) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; return the path."""
    with atomic_open(path, "w", fsync=fsync, opener=opener) as fh:
        fh.write(text)
    return Path(path)


def atomic_write_bytes(
    path: str | Path, data: bytes, *, fsync: bool = True, opener: Opener = open
) -> Path:
    """Write ``data`` to ``path`` atomically; return the path."""
    with atomic_open(path, "wb", fsync=fsync, opener=opener) as fh:
        fh.write(data)
    return Path(path)
