"""The ``firmware-sim`` command (the virtual rig)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

__all__ = ["main"]


def build_parser() -> argparse.ArgumentParser:
    """Build the ``firmware-sim`` argument parser."""
    parser = argparse.ArgumentParser(
        prog="firmware-sim",
        description="Virtual rig: the 1968 web guiding test machine, served over "
        "socketcand, slcan, serial or the in-process virtual bus (loopback only).",
    )
    parser.add_argument(
        "--link", choices=["socketcand", "slcan", "serial", "virtual"], default="socketcand"
    )
    parser.add_argument("--rig", help="rig profile (shipped name or TOML path)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``firmware-sim``."""
    build_parser().parse_args(argv)
    print("firmware-sim: not yet available in this release (see issue 3)", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
