"""The ``guidectl`` command."""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from guidectl import __version__
from guidectl.cli import console, design, physics, run
from guidectl.cli.common import add_common_options, run_main

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    """Build the ``guidectl`` argument parser."""
    parser = argparse.ArgumentParser(
        prog="guidectl",
        description="Controller for servo-positioned web guides (Shelton 1968 physics).",
    )
    parser.add_argument("--version", action="version", version=f"guidectl {__version__}")
    add_common_options(parser)
    sub = parser.add_subparsers(dest="command", required=True)
    physics.add_parser(sub)
    design.add_parser(sub)
    run.add_parser(sub)
    console.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``guidectl``."""
    parser = build_parser()
    return run_main(parser, argv, lambda args: args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
