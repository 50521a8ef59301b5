"""A text progress bar on stderr for sweeps (the runner's progress callback)."""

from __future__ import annotations

import sys
import time
from typing import TextIO

__all__ = ["ProgressBar"]


class ProgressBar:
    """``[#######.........]  3.4/12  wT1=2  12 s`` redrawn in place.

    Parameters
    ----------
    stream : TextIO, optional
        Where to draw (default ``sys.stderr``).
    width : int
        Bar width in characters.
    min_interval : float
        Least wall time between redraws, s.
    """

    def __init__(self, stream: TextIO | None = None, width: int = 30, min_interval: float = 0.1):
        self.stream = stream if stream is not None else sys.stderr
        self.width = int(width)
        self.min_interval = float(min_interval)
        self._t0 = time.monotonic()
        self._last = -1e9
        self._drawn = False
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._printed: tuple[int, str] | None = None

    def __call__(self, done: float, total: float, label: str) -> None:
        now = time.monotonic()
        final = total > 0 and done >= total
        whole = float(done).is_integer()
        if not self._tty:
            key = (int(done), label)
            if not (whole or final) or key == self._printed:
                return  # a log file gets one line per unit
            self._printed = key
        if self._tty and not (final or whole) and now - self._last < self.min_interval:
            return
        self._last = now
        frac = 0.0 if total <= 0 else min(1.0, max(0.0, done / total))
        n = int(round(frac * self.width))
        bar = "#" * n + "." * (self.width - n)
        text = f"[{bar}] {done:5.1f}/{total:g}  {label:<14} {now - self._t0:6.1f} s"
        if self._tty:
            self.stream.write("\r" + text)
        else:
            self.stream.write(text + "\n")
        self.stream.flush()
        self._drawn = True

    def close(self) -> None:
        """End the bar's line."""
        if self._drawn and self._tty:
            self.stream.write("\n")
            self.stream.flush()
        self._drawn = False
