"""Loop logging: the per-cycle CSV and the CAN traffic, flushed in blocks.

* :class:`CycleLog` -- one CSV row per cycle. The file starts with ``# key: value``
  header lines describing the run (rig, web, speed, tension, controller, …), which
  :func:`read_cycle_log` parses back. Rows are buffered and written + flushed every
  ``block`` rows, so a killed controller leaves a readable file up to the last block.
* :class:`FrameRecorder` -- every frame sent and received, in a python-can log
  (``.asc`` or ``.blf`` by extension, through :class:`can.Logger`), replayable with
  ``python -m can.player``. ASC is flushed every block; BLF buffers internally and is
  complete only after a clean stop (use ASC when a kill -9 must leave a usable log).
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import threading
from collections import deque
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import can

from guidectl.protocol.codec import get_codec

__all__ = ["CycleLog", "FrameRecorder", "RowSink", "read_cycle_log"]

log = logging.getLogger(__name__)


def _fmt(v: Any) -> str:
    if type(v) is float:
        return f"{v:.9g}"
    return str(v)


class CycleLog:
    """Block-flushed CSV of loop cycles with a self-describing header.

    The loop's thread only keeps each row (a tuple, no formatting); every ``block`` rows
    are handed to a writer thread that formats, writes and flushes them, so neither
    formatting nor the disk ever delays a cycle. When the disk fails (full, I/O error)
    or stalls more than ``max_pending`` blocks behind, rows are dropped and counted
    (:attr:`rows_lost`, :meth:`report`) and the loop keeps guiding.

    Parameters
    ----------
    path : str or Path
        File to create (parent directories are made).
    columns : sequence of str
        Column names, in order.
    header : mapping
        Run description; values are written as JSON.
    block : int
        Rows per write + flush.
    max_pending : int
        Blocks that may wait for the writer before new ones are dropped.
    """

    def __init__(
        self,
        path: str | Path,
        columns: Sequence[str],
        header: Mapping[str, Any],
        block: int = 250,
        max_pending: int = 64,
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.columns = tuple(columns)
        self.block = int(block)
        self.max_pending = int(max_pending)
        self._rows: list[Sequence[Any]] = []
        self._pending: deque[list[Sequence[Any]]] = deque()
        self._cond = threading.Condition(threading.Lock())
        self._busy = False
        self._closing = False
        self.rows_written = 0
        self.rows_lost = 0
        """Rows dropped because the file could not be written (disk full, I/O error)."""
        self.write_error: OSError | None = None
        self._f: io.TextIOWrapper | None = self.path.open("w", encoding="utf-8", newline="")
        for key, value in header.items():
            self._f.write(f"# {key}: {json.dumps(value, default=str)}\n")
        self._f.write(",".join(self.columns) + "\n")
        self._f.flush()
        self._writer = threading.Thread(target=self._write_loop, name="cycle-log", daemon=True)
        self._writer.start()

    def append(self, values: Sequence[Any]) -> None:
        """Add one row (same order as :attr:`columns`)."""
        if len(values) != len(self.columns):
            raise ValueError(f"row has {len(values)} values, log has {len(self.columns)} columns")
        rows = self._rows
        rows.append(values)
        if len(rows) >= self.block:
            self._rows = []
            self._hand_over(rows)

    def _hand_over(self, rows: list[Sequence[Any]]) -> None:
        with self._cond:
            if len(self._pending) >= self.max_pending or self.write_error is not None:
                self.rows_lost += len(rows)
                return
            self._pending.append(rows)
            self._cond.notify_all()

    def _write_loop(self) -> None:
        while True:
            with self._cond:
                while not self._pending and not self._closing:
                    self._cond.wait()
                if not self._pending:
                    return
                rows = self._pending.popleft()
                self._busy = True
            self._write(rows)
            with self._cond:
                self._busy = False
                self._cond.notify_all()

    def _write(self, rows: list[Sequence[Any]]) -> None:
        f = self._f
        if f is None:
            return
        text = "".join(",".join(_fmt(v) for v in row) + "\n" for row in rows)
        try:
            f.write(text)
            f.flush()
        except OSError as exc:
            # a full disk must not stop the guide: say so once, count what is lost
            with self._cond:
                self.write_error = exc
                self.rows_lost += len(rows)
            log.error("cycle log %s can no longer be written (%s): rows dropped", self.path, exc)
            return
        with self._cond:
            self.rows_written += len(rows)

    def flush(self, timeout: float = 5.0) -> None:
        """Hand buffered rows over and wait until the writer has written them."""
        rows, self._rows = self._rows, []
        if rows:
            self._hand_over(rows)
        with self._cond:
            self._cond.wait_for(lambda: not self._pending and not self._busy, timeout)

    def close(self) -> None:
        """Write what is buffered and close (idempotent)."""
        if self._f is None:
            return
        self.flush()
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        self._writer.join(5.0)
        f, self._f = self._f, None
        try:
            f.close()
        except OSError as exc:  # the last buffered bytes did not fit
            if self.write_error is None:
                self.write_error = exc
                log.error("cycle log %s: closing failed: %s", self.path, exc)

    def report(self) -> dict[str, Any]:
        """``log_rows`` of the run summary: path, rows written and lost, the error."""
        with self._cond:
            return {
                "path": str(self.path),
                "rows_written": self.rows_written,
                "rows_lost": self.rows_lost,
                "error": None if self.write_error is None else str(self.write_error),
            }


@runtime_checkable
class RowSink(Protocol):
    """Where the loop puts its cycle rows: a :class:`CycleLog`, or an in-memory record."""

    def append(self, values: Sequence[Any]) -> None:
        """One row, in the order of :data:`guidectl.loop.engine.LOG_COLUMNS`."""
        ...

    def close(self) -> None:
        """No more rows."""
        ...


def read_cycle_log(path: str | Path) -> tuple[dict[str, Any], list[str], list[list[str]]]:
    """Parse a :class:`CycleLog` file: ``(header, columns, rows)``.

    A last line cut short by a crash is dropped.
    """
    header: dict[str, Any] = {}
    columns: list[str] = []
    rows: list[list[str]] = []
    with Path(path).open(encoding="utf-8") as f:
        for line in f:
            if line.startswith("# "):
                key, _, value = line[2:].partition(": ")
                header[key] = json.loads(value)
                continue
            if not line.endswith("\n"):
                break  # torn final line
            fields = line.rstrip("\n").split(",")
            if not columns:
                columns = fields
            elif len(fields) == len(columns):
                rows.append(fields)
    return header, columns, rows


class FrameRecorder:
    """Record CAN frames to a python-can log file (thread-safe, flushed in blocks).

    Parameters
    ----------
    path : str or Path
        ``.asc`` (recommended) or ``.blf``.
    block : int
        Frames per flush (ASC).

    A write that fails (a full disk) never reaches the guide: the recorder logs one warning,
    stops writing and counts the frames it could not log (:meth:`report`), as the cycle log
    does with its rows.
    """

    def __init__(self, path: str | Path, block: int = 500) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._writer: can.Listener | None = can.Logger(str(self.path))
        self._lock = threading.Lock()
        self.block = block
        self._pending = 0
        self.frames = 0
        self.frames_lost = 0
        self.write_error: OSError | None = None

    def record(self, arbitration_id: int, data: bytes, timestamp: float, is_rx: bool) -> None:
        """Log one frame (``is_rx`` False for the frames the controller sent)."""
        msg = can.Message(
            timestamp=timestamp,
            arbitration_id=arbitration_id,
            data=data,
            is_extended_id=get_codec().is_extended_id(arbitration_id),
            is_rx=is_rx,
            channel=1,
        )
        with self._lock:
            if self._writer is None:
                if self.write_error is not None:
                    self.frames_lost += 1
                return
            try:
                self._writer.on_message_received(msg)
            except (OSError, ValueError) as exc:  # ValueError: a file closed under it
                self._fail(exc, this_frame=True)
                return
            self.frames += 1
            self._pending += 1
            if self._pending >= self.block:
                try:
                    self._flush_locked()
                except (OSError, ValueError) as exc:
                    self._fail(exc)

    def _fail(self, exc: Exception, this_frame: bool = False) -> None:
        """Stop writing after the first failed write: one warning, then frames counted."""
        err = exc if isinstance(exc, OSError) else OSError(str(exc))
        self.write_error = err
        self.frames_lost += int(this_frame) + self._pending  # it and the unflushed ones
        self.frames -= self._pending
        self._pending = 0
        log.warning("CAN log %s: %s; the frames from here on are not logged", self.path, err)
        writer, self._writer = self._writer, None
        with contextlib.suppress(Exception):
            if writer is not None:
                writer.stop()

    def _flush_locked(self) -> None:
        self._pending = 0
        f = getattr(self._writer, "file", None)
        if f is not None and not f.closed and isinstance(self._writer, can.ASCWriter):
            f.flush()

    def close(self) -> None:
        """Finish the file (idempotent; a failing disk is reported, not raised)."""
        with self._lock:
            if self._writer is not None:
                try:
                    self._writer.stop()
                except (OSError, ValueError) as exc:
                    self._writer = None
                    self._fail(exc)  # the unflushed frames are lost, no more
                self._writer = None

    def report(self) -> dict[str, Any]:
        """``can_log`` of the run summary: path, frames written and lost, the error."""
        with self._lock:
            return {
                "path": str(self.path),
                "frames_written": self.frames,
                "frames_lost": self.frames_lost,
                "error": None if self.write_error is None else str(self.write_error),
            }
