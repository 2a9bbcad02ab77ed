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
    p = sub.add_parser("collect", help="record demonstrations (scripted oracle in sim, or a person on the real cell)",
                       description="Record demonstrations into --out: one .npz per episode plus meta.json. "
                                   "Rerun the same command to resume; whole episodes are never redone.")
    p.add_argument("--tasks", default=None, help="comma-separated tasks, or 'all' (default: all)")
    p.add_argument("--task", default=None, help="a single task (same as --tasks T)")
    p.add_argument("--episodes", type=int, default=70, help="successful demonstrations per task (paper: 70)")
    p.add_argument("--out", default="data/demos", help="folder of the episode files")
    p.add_argument("--workers", type=int, default=2, help="simulator processes; the data does not depend on it")
    p.add_argument("--seed", type=int, default=0, help="base seed of the attempts")
    p.add_argument("--condition", default="normal", help="sim condition (see sim.CONDITIONS)")
    p.add_argument("--image-size", type=int, default=64, help="camera image height = width in sim")
    p.add_argument("--env", choices=("sim", "real"), default="sim", help="simulator oracle, or a person on the real cell")
    p.add_argument("--robot", default="configs/robot.yaml", help="robot config for --env real")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_collect)


def cmd_collect(args: argparse.Namespace) -> int:
    import data

    if args.task and args.tasks and args.tasks.split(",") != [args.task]:
        raise UserError("pass either --tasks or --task, not both.")
    spec = args.task or args.tasks or "all"
    tasks = list(data.SEED_TASKS) if spec == "all" else [t.strip() for t in spec.split(",") if t.strip()]
    if args.env == "real":
        try:
            import robot
        except ImportError as e:
            raise UserError(f"--env real needs robot.py and its dependencies ({e}); "
                            f"install them with `pip install -r requirements-robot.txt`.") from None
        cfg = robot.load_robot_config(args.robot)
        for task in tasks:
            robot.record_demos(cfg, task, args.episodes, args.out)
        meta = data.index_folder(args.out, env="real", fps=cfg.control_hz)
        print(f"{len(meta['episodes'])} successful demonstrations indexed in {args.out}/{data.META_NAME}")
        return 0
    summary = data.collect(tasks, args.episodes, args.out, workers=args.workers, seed=args.seed,
                           condition=args.condition, image_size=args.image_size, progress=not args.no_progress)
    print(f"{'task':<8}{'episodes':>10}{'attempts':>10}{'expert':>9}")
    for task, r in summary["tasks"].items():
        print(f"{task:<8}{r['episodes']:>10}{r['attempts']:>10}{r['success_rate']:>9.0%}")
    print(f"{summary['successes_run']} new episodes in {summary['seconds']:.0f} s "
          f"({summary['episodes_per_s']:.2f} episodes/s) -> {summary['out']}")
    return 0


# ---------------------------------------------------------------------------------------------
# simulator: experts
# ---------------------------------------------------------------------------------------------
def add_sim_commands(sub: argparse._SubParsersAction) -> None:
    pass


# ---------------------------------------------------------------------------------------------
# real robot: robot-check / calibrate-tactile
# ---------------------------------------------------------------------------------------------
def add_robot_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("robot-check", help="connect to every part of the real cell, read one frame, move nothing")
    p.add_argument("--robot", default="configs/robot.yaml", help="robot config YAML (default: %(default)s)")
    p.set_defaults(func=cmd_robot_check)
    p = sub.add_parser("calibrate-tactile", help="record the no-contact baseline of the real tactile pads")
    p.add_argument("--robot", default="configs/robot.yaml", help="robot config YAML (default: %(default)s)")
    p.add_argument("--out", default=None, help="calibration file (default: tactile.calibration_file of the config)")
    p.set_defaults(func=cmd_calibrate_tactile)


def cmd_robot_check(args: argparse.Namespace) -> int:
    import robot

    robot.robot_check(robot.load_robot_config(args.robot))
    print("all parts answered; nothing was moved.")
    return 0


def cmd_calibrate_tactile(args: argparse.Namespace) -> int:
    import robot

    robot.calibrate_tactile(robot.load_robot_config(args.robot), args.out)
    return 0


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
