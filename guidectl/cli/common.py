"""Shared plumbing of the command-line tools: logging, --debug, error exits."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any

from guidectl.errors import GuidectlError

__all__ = ["add_common_options", "emit_json", "run_main"]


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
        return 2 if isinstance(exc, ValueError) else 1
    except OSError as exc:
        # a file the user named cannot be written or read (missing folder, a file where
        # a folder should be, no permission, disk full): the user's to fix, no traceback
        if getattr(args, "debug", False) or exc.filename is None:
            raise
        print(f"error: {exc.strerror or exc}: {exc.filename}", file=sys.stderr)
        return 2
    return int(rc or 0)
