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

import io
import json
import logging
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import can

from guidectl.protocol.codec import get_codec

__all__ = ["CycleLog", "FrameRecorder", "read_cycle_log"]

log = logging.getLogger(__name__)


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.9g}"
    return str(v)


class CycleLog:
    """Block-flushed CSV of loop cycles with a self-describing header.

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
    """

    def __init__(
        self,
        path: str | Path,
        columns: Sequence[str],
        header: Mapping[str, Any],
        block: int = 250,
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.columns = tuple(columns)
        self.block = int(block)
        self._rows: list[str] = []
        self._lock = threading.Lock()
        self.rows_written = 0
        self._f: io.TextIOWrapper | None = self.path.open("w", encoding="utf-8", newline="")
        for key, value in header.items():
            self._f.write(f"# {key}: {json.dumps(value, default=str)}\n")
        self._f.write(",".join(self.columns) + "\n")
        self._f.flush()

    def append(self, values: Sequence[Any]) -> None:
        """Add one row (same order as :attr:`columns`)."""
        if len(values) != len(self.columns):
            raise ValueError(f"row has {len(values)} values, log has {len(self.columns)} columns")
        row = ",".join(_fmt(v) for v in values)
        with self._lock:
            self._rows.append(row)
            if len(self._rows) >= self.block:
                self._write_locked()

    def _write_locked(self) -> None:
        if self._f is None or not self._rows:
            return
        self._f.write("\n".join(self._rows) + "\n")
        self._f.flush()
        self.rows_written += len(self._rows)
        self._rows.clear()

    def flush(self) -> None:
        """Write buffered rows now."""
        with self._lock:
            self._write_locked()

    def close(self) -> None:
        """Flush and close (idempotent)."""
        with self._lock:
            self._write_locked()
            if self._f is not None:
                self._f.close()
                self._f = None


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
    """

    def __init__(self, path: str | Path, block: int = 500) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._writer: can.Listener | None = can.Logger(str(self.path))
        self._lock = threading.Lock()
        self.block = block
        self._pending = 0
        self.frames = 0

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
                return
            self._writer.on_message_received(msg)
            self.frames += 1
            self._pending += 1
            if self._pending >= self.block:
                self._flush_locked()

    def _flush_locked(self) -> None:
        self._pending = 0
        f = getattr(self._writer, "file", None)
        if f is not None and not f.closed and isinstance(self._writer, can.ASCWriter):
            f.flush()

    def close(self) -> None:
        """Finish the file (idempotent)."""
        with self._lock:
            if self._writer is not None:
                self._writer.stop()
                self._writer = None
