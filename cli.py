"""Command line of foretac: `python cli.py <command> --help` for each command.

Commands
  demo               collect -> train -> eval on a small built-in setting (the main job)
  collect            record demonstrations (scripted oracle in sim, or a person on the real cell)
  train              train a variant on collected demonstrations
  eval               closed-loop success rates in sim (or on the real cell)
  experts            success table of the scripted controllers (oracle / nominal / tactile)
  speed              throughput / latency / memory benchmark
  robot-check        connect to every part of the real cell, read one frame, move nothing
  calibrate-tactile  record the no-contact baseline of the real tactile pads

Every user mistake ends in one sentence on stderr and exit status 2 (see common.UserError).
This is the only file that parses command-line arguments.
"""
from __future__ import annotations

import argparse
import sys

from common import UserError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cli.py", description="ForeTac-VLA: tactile-vision-language-action policies.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="command")
    add_pipeline_commands(sub)
    add_sim_commands(sub)
    add_robot_commands(sub)
    return parser


# ---------------------------------------------------------------------------------------------
# pipeline: collect / train / eval / demo / speed
# ---------------------------------------------------------------------------------------------
def add_pipeline_commands(sub: argparse._SubParsersAction) -> None:
    pass


# ---------------------------------------------------------------------------------------------
# simulator: experts
# ---------------------------------------------------------------------------------------------
def add_sim_commands(sub: argparse._SubParsersAction) -> None:
    pass


# ---------------------------------------------------------------------------------------------
# real robot: robot-check / calibrate-tactile
# ---------------------------------------------------------------------------------------------
def add_robot_commands(sub: argparse._SubParsersAction) -> None:
    pass


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted; whole files written so far are kept, rerun the same command to resume.", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
