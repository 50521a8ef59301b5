"""Shared plumbing of the command-line tools: logging, --debug, error exits."""

from __future__ import annotations

import argparse
import errno
import json
import logging
import math
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any

from guidectl.errors import GuidectlError, OutputPathError

__all__ = [
    "SEED_MAX",
    "add_common_options",
    "emit_json",
    "finite_float",
    "int_range",
    "nonneg_int",
    "port_number",
    "positive_int",
    "run_main",
    "seed_value",
]

SEED_MAX = 2**32 - 1
"""Largest noise seed (numpy's ``SeedSequence`` takes any non-negative int; 32 bits
keep seeds printable and portable)."""


# -- argparse types: a type, a range and the reason, in one place ---------------------------


def finite_float(
    lo: float = -math.inf,
    hi: float = math.inf,
    *,
    lo_open: bool = False,
    why: str = "",
) -> Callable[[str], float]:
    """An argparse ``type=`` for a finite float in ``[lo, hi]`` (``(lo, hi]`` if ``lo_open``).

    Parameters
    ----------
    lo, hi : float
        Bounds (inclusive unless ``lo_open``).
    lo_open : bool
        Exclude ``lo`` itself (e.g. ``finite_float(0, lo_open=True)`` for "> 0").
    why : str
        The reason for the bound, appended to the refusal ("... : <why>").
    """

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
        if v < lo or v > hi or (lo_open and v == lo):
            left = "(" if lo_open else "["
            raise argparse.ArgumentTypeError(
                f"{text} is outside {left}{lo:g}, {hi:g}]" + (f": {why}" if why else "")
            )
        return v

    parse.__name__ = "number"
    return parse


def int_range(lo: int, hi: int, *, why: str = "") -> Callable[[str], int]:
    """An argparse ``type=`` for an integer in ``[lo, hi]`` (the reason in ``why``)."""

    def parse(text: str) -> int:
        try:
            v = int(text, 10)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(
                f"{v} is outside [{lo}, {hi}]" + (f": {why}" if why else "")
            )
        return v

    parse.__name__ = "integer"
    return parse


def nonneg_int(text: str) -> int:
    """An argparse ``type=``: an integer >= 0."""
    return int_range(0, sys.maxsize)(text)


def positive_int(text: str) -> int:
    """An argparse ``type=``: an integer >= 1."""
    return int_range(1, sys.maxsize)(text)


port_number = int_range(0, 65535, why="a TCP port is 0 (any free port) to 65535")
"""An argparse ``type=`` for a TCP port (0 = any free port)."""

seed_value = int_range(0, SEED_MAX, why=f"a seed is a non-negative integer up to {SEED_MAX}")
"""An argparse ``type=`` for a random seed."""


def add_common_options(parser: argparse.ArgumentParser) -> None:
    """Add ``--debug`` and ``--log-level`` to a parser."""
    parser.add_argument(
        "--debug", action="store_true", help="show full tracebacks and debug logging"
    )
    parser.add_argument(
        "--log-level",
        default="WARNING",
        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        help="logging level on stderr (default WARNING)",
    )


def emit_json(obj: Any) -> None:
    """Print one JSON line on stdout and flush."""
    print(json.dumps(obj, sort_keys=False, allow_nan=False), flush=True)


_DISK_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EIO, errno.EROFS}


def run_main(
    parser: argparse.ArgumentParser,
    argv: Sequence[str] | None,
    dispatch: Callable[[argparse.Namespace], int | None],
) -> int:
    """Parse, configure logging, dispatch; turn user mistakes into one clear line.

    A :class:`GuidectlError` (bad input, bad profile, link failure) prints
    ``error: <message>`` and exits 2 (1 for other guidectl failures); so does an
    ``OSError`` on a file the user named (exit 2). A closed stdout (``| head``) ends the
    command quietly. ``--debug`` re-raises so the traceback is visible.
    """
    args = parser.parse_args(argv)
    level = "DEBUG" if getattr(args, "debug", False) else getattr(args, "log_level", "WARNING")
    logging.basicConfig(
        level=getattr(logging, level), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    try:
        rc = dispatch(args)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # the reader went away (``| head``): stop quietly, as Unix tools do
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    except GuidectlError as exc:
        if getattr(args, "debug", False):
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 2 if isinstance(exc, ValueError | OutputPathError) else 1
    except OSError as exc:
        # a file the user named cannot be written or read (missing folder, a file where
        # a folder should be, no permission, disk full): the user's to fix, no traceback
        if getattr(args, "debug", False):
            raise
        if exc.filename is not None:
            print(f"error: {exc.strerror or exc}: {exc.filename}", file=sys.stderr)
            return 2
        if exc.errno in _DISK_ERRNOS:
            print(
                f"error: {exc.strerror or exc} while writing results; files already on disk "
                "are complete (each is written atomically); free space and run again "
                "(a sweep continues with --resume)",
                file=sys.stderr,
            )
            return 2
        raise
    return int(rc or 0)
