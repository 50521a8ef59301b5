"""The ``hil`` command: experiments against a real or virtual rig."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

__all__ = ["main"]


def build_parser() -> argparse.ArgumentParser:
    """Build the ``hil`` argument parser."""
    parser = argparse.ArgumentParser(
        prog="hil",
        description="Automated frequency-response sweeps (thesis §4.7) and bench-test "
        "scenarios against a real rig or the virtual rig (firmware-sim).",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("sweep", help="stepped-sine sweep (fixed-roller, steering-guide, closed-loop)")
    sub.add_parser("fit", help="fit KL, T1, L/L1 to a measured sweep")
    sub.add_parser("bench", help="run bench-test scenarios")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``hil``."""
    args = build_parser().parse_args(argv)
    print(
        f"hil {args.command}: not yet available in this release (see issues 5 and 6)",
        file=sys.stderr,
    )
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
