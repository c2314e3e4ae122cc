"""The ``cbr`` command: exact kinestatics, robot descriptions, loads and calibration at the command line.

One module per group of commands (:mod:`cbr.cli.solve`, :mod:`cbr.cli.robots`,
:mod:`cbr.cli.loads`, :mod:`cbr.cli.calibrate`); what they share is in
:mod:`cbr.cli.common`.  Millimetres, degrees and GPa at this edge only; SI
inside.  Bad input or a library error: one line on stderr, exit status 2.
"""

from __future__ import annotations

import argparse

import cbr
from cbr.cli.calibrate import add_calibrate_command
from cbr.cli.common import EXIT_USAGE, Parser, attempt
from cbr.cli.loads import add_load_commands
from cbr.cli.robots import add_robot_commands
from cbr.cli.solve import add_solve_command

__all__ = ["EXIT_USAGE", "attempt", "build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    """The ``cbr`` argument parser with every subcommand."""
    parser = Parser(prog="cbr", description="Kinestatics of multi-backbone continuum robots (Xu & Simaan 2010)")
    parser.add_argument("--version", action="version", version=f"cbr {cbr.__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    add_solve_command(sub)
    add_robot_commands(sub)
    add_load_commands(sub)  # deflect, restore (paper Sec. 5)
    add_calibrate_command(sub)  # Eq. 38 from recorded trials
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``cbr`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    args = build_parser().parse_args(argv)
    return args.func(args)
