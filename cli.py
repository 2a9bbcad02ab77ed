"""Command line of foretac: `python cli.py <command> --help` for each command.

Commands
  demo               the main job: evaluate the shipped checkpoint and record GIFs
                     (--from-scratch: collect -> train -> eval on a small built-in setting)
  collect            record demonstrations (a scripted expert in sim, or a person on the real cell)
  merge              one data folder from several (demonstrations plus `collect --policy` episodes)
  train              train a variant on collected demonstrations
  eval               closed-loop success rates in sim (or on the real cell)
  select             a run's checkpoint by closed-loop success on validation seeds (train.keep_every)
  experts            success table of the scripted controllers (oracle / nominal / tactile)
  bench              the paper's experiments: every variant, Tables I / II, Fig. 4 and 6 (--preset quick|paper)
  export             a checkpoint to ship (rollout weights, config, statistics; no optimizer state)
  speed              throughput / latency / memory benchmark
  robot-check        connect to every part of the real cell, read one frame, move nothing
  calibrate-tactile  record the no-contact baseline of the real tactile pads

Every user mistake ends in one sentence on stderr and exit status 2 (see common.UserError).
This is the only file that parses command-line arguments.
"""
from __future__ import annotations

import argparse
import functools
import json
import os
import sys
from pathlib import Path

from common import CONDITIONS, TASKS, VARIANTS, UserError, check_writable, format_table, parse_names, parse_override
from config import ENSEMBLE_DIMS


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cli.py", description="ForeTac-VLA: tactile-vision-language-action policies.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="command")
    add_pipeline_commands(sub)
    add_sim_commands(sub)
    add_robot_commands(sub)
    return parser


def _check_range(flag: str, value: int, lo: int, hi: int, why: str = "") -> None:
    """An option outside lo..hi is a UserError naming it, raised before any work starts."""
    if not lo <= value <= hi:
        raise UserError(f"{flag} must lie in {lo}..{hi}, got {value}" + (f": {why}." if why else "."))


# ---------------------------------------------------------------------------------------------
# pipeline: collect / train / eval / demo / speed
# ---------------------------------------------------------------------------------------------
def add_pipeline_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("collect", help="record demonstrations (a scripted expert in sim, or a person on the real cell)",
                       description="Record demonstrations into --out: one .npz per episode plus meta.json. "
                                   "Rerun the same command to resume; whole episodes are never redone.")
    p.add_argument("--tasks", default=None, help="comma-separated tasks, or 'all' (default: all)")
    p.add_argument("--task", default=None, help="a single task (same as --tasks T)")
    p.add_argument("--episodes", type=int, default=70, help="successful demonstrations per task (paper: 70)")
    p.add_argument("--out", default="data/demos", help="folder of the episode files")
    p.add_argument("--workers", type=int, default=2, help="simulator processes; the data does not depend on it")
    p.add_argument("--seed", type=int, default=0, help="base seed of the attempts")
    p.add_argument("--condition", default="normal", help="sim condition: " + ", ".join(CONDITIONS))
    p.add_argument("--image-size", type=int, default=64, help="camera image height = width in sim")
    p.add_argument("--sim-set", action="append", default=[], metavar="KEY=VALUE",
                   help="simulator setting (a sim.SimConfig field), e.g. pose_scale=0; eval reuses it")
    p.add_argument("--expert", default="tactile",
                   help="sim teacher: tactile (decides from what the policy observes), oracle (reads the hidden "
                        "variable) or nominal (assumes its nominal value) (default: %(default)s)")
    p.add_argument("--tail", type=int, default=0,
                   help="sim: record this many more steps of the teacher past each success, so that the last "
                        "frames' action chunks are whole (a chip demonstration otherwise ends one step into its "
                        "release) (default: %(default)s)")
    p.add_argument("--policy", default=None, metavar="CKPT",
                   help="sim: a trained checkpoint that drives the arm in short bursts while the teacher labels every "
                        "step (DAgger-style on-policy detours); the recorded actions stay the teacher's")
    p.add_argument("--policy-share", type=float, default=None,
                   help="with --policy: the expected fraction of steps the policy drives (default: 0.25)")
    p.add_argument("--perturb", type=float, default=None, metavar="SHARE",
                   help="sim: instead of a policy, the teacher's own action displaced in bursts of 10-30 steps over "
                        "this expected fraction of the steps (0.5-2 mm of the grasp point, 0.25-1.5 mm of finger "
                        "travel, held for the burst; in contact too); the recorded actions stay the teacher's")
    p.add_argument("--perturb-mm", default=None, metavar="LO,HI",
                   help="with --perturb: the range of the grasp point's offset in mm (default: 0.5,2)")
    p.add_argument("--perturb-free-mm", default=None, metavar="LO,HI",
                   help="with --perturb: another range (mm) while the teacher is in a free-space move (default: as "
                        "--perturb-mm)")
    p.add_argument("--env", choices=("sim", "real"), default="sim", help="a simulator expert, or a person on the real cell")
    p.add_argument("--robot", default="configs/robot.yaml", help="robot config for --env real")
    p.add_argument("--mode", choices=("freedrive", "external"), default="freedrive",
                   help="--env real: the person moves the arm in freedrive, or an external rig (e.g. GELLO) drives it")
    p.add_argument("--dry-run", action="store_true", help="--env real: read every sensor, command no motion")
    p.add_argument("--yes", action="store_true", help="--env real: skip the confirmation before the first motion")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_collect)

    p = sub.add_parser("merge", help="one data folder from several (demonstrations plus collect --policy episodes)",
                       description="Hard-link (or copy) the episodes of several data folders of one cell and teacher "
                                   "into a new folder that `train` reads, e.g. for DAgger's aggregation.")
    p.add_argument("--data", required=True, help="comma-separated data folders written by `collect`")
    p.add_argument("--out", required=True, help="the new folder (must not exist, or be empty)")
    p.add_argument("--episodes", default=None,
                   help="per task from each folder, its first by seed: one count for all, or one per folder as "
                        "35,12,12 (default: all)")
    p.set_defaults(func=cmd_merge)

    p = sub.add_parser("train", help="train a variant on collected demonstrations",
                       description="Train --variant on the episodes in --data; last.pt / best.pt / log.jsonl go to --out. "
                                   "Works under `torchrun --nproc_per_node K cli.py train ...` (DDP).")
    p.add_argument("--data", default="data/demos", help="folder written by `collect`")
    p.add_argument("--variant", default=None, help="one of " + ", ".join(VARIANTS) + " (overrides model.variant)")
    p.add_argument("--out", required=True, help="run folder for checkpoints and logs")
    p.add_argument("--config", default="configs/default.yaml", help="YAML config")
    p.add_argument("--steps", type=int, default=None, help="total optimizer steps (overrides train.steps)")
    p.add_argument("--init", default=None, help="checkpoint to initialize from (overrides train.init); LoRA via model.lora_rank")
    p.add_argument("--tasks", default=None, help="comma-separated tasks of --data to train on (overrides train.tasks; "
                                                 "default: all)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override, e.g. train.lr=1e-4")
    p.add_argument("--resume", action="store_true", help="continue from --out/last.pt")
    p.add_argument("--stop-at", type=int, default=None, help="stop (with a checkpoint) at this step, as an interruption would")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default=None)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("eval", help="closed-loop success rates in sim (or on the real cell)",
                       description="Roll out a checkpoint; prints a Table-I-like table, writes results.json and one "
                                   "JSONL line per episode as it goes (a rerun resumes).")
    p.add_argument("--ckpt", required=True, help="checkpoint written by `train`")
    p.add_argument("--tasks", default="all", help="comma-separated tasks, or 'all'")
    p.add_argument("--trials", type=int, default=20, help="trials per task (paper: 20)")
    p.add_argument("--condition", default="normal", help=" | ".join(CONDITIONS))
    p.add_argument("--seed", type=int, default=None, help="first evaluation seed (default: eval.seed of the checkpoint)")
    p.add_argument("--replan", type=int, default=None, help="query the policy every N steps (default: eval.replan)")
    p.add_argument("--ensemble", type=float, default=None,
                   help="temporal ensembling weight m, as ACT's exp(-m i) over chunks oldest first (0: off; ACT: "
                        "0.01; m < 0 favours newer chunks; default: eval.ensemble)")
    p.add_argument("--ensemble-dims", choices=ENSEMBLE_DIMS, default=None,
                   help="ensemble every action dim, or the arm only with the gripper from the newest chunk "
                        "(default: eval.ensemble_dims)")
    p.add_argument("--arm-window", type=int, default=None, metavar="W",
                   help="ensemble the arm's dims over the newest W chunks only, the gripper over all (0: every "
                        "chunk that predicts the step; default: eval.arm_window)")
    p.add_argument("--noise", choices=("fresh", "fixed"), default=None,
                   help="a new flow-noise draw per query, or the same draw all episode (default: eval.noise)")
    p.add_argument("--record", default=None, metavar="DIR", help="write one GIF per episode here")
    p.add_argument("--trace", default=None, metavar="DIR",
                   help="write one .npz per episode here: the states, executed actions and pad readings of every step")
    p.add_argument("--workers", type=int, default=None,
                   help="simulator processes rolling out episodes in parallel on the CPU, the torch threads shared "
                        "among them (default: 2 on a CPU with 2 cores or more, else 1; recorded with the run, as "
                        "the thread count changes the rollouts)")
    p.add_argument("--out", default=None, help="results folder (default: beside the checkpoint, eval_<condition>)")
    p.add_argument("--sim-set", action="append", default=[], metavar="KEY=VALUE",
                   help="simulator setting (a sim.SimConfig field) over those the training data was collected "
                        "with, e.g. peg_chamfer=0.008; recorded with the run")
    p.add_argument("--env", choices=("sim", "real"), default="sim")
    p.add_argument("--robot", default="configs/robot.yaml", help="robot config for --env real")
    p.add_argument("--dry-run", action="store_true", help="--env real: read every sensor, command no motion")
    p.add_argument("--yes", action="store_true", help="--env real: skip the confirmation before the first motion")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("select", help="choose a run's checkpoint by closed-loop success on validation seeds",
                       description="Rolls each snapshot kept by train.keep_every out on validation seeds (never the "
                                   "evaluation seeds), writes the best to RUN/selected.pt and every score to RUN/select.json.")
    p.add_argument("--run", required=True, help="run folder of `train` with step_NNNNNN.pt snapshots")
    p.add_argument("--steps", default=None, help="comma-separated snapshot steps to compare (default: all kept)")
    p.add_argument("--trials", type=int, default=5, help="validation trials per task (default: %(default)s)")
    p.add_argument("--tasks", default="all", help="comma-separated tasks, or 'all'")
    p.add_argument("--seed", type=int, default=None, help="first validation seed (default: 2·10⁹)")
    p.add_argument("--workers", type=int, default=None, help="simulator processes, as for eval")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_select)

    p = sub.add_parser("demo", help="the main job: evaluate the shipped checkpoint, or collect -> train -> eval",
                       description="Evaluates checkpoints/foretac.pt on every task and records GIFs; with --from-scratch "
                                   "(or without a shipped checkpoint) the whole pipeline on a small setting. Prints the "
                                   "success table and where files went.")
    p.add_argument("--out", default="runs/demo", help="folder for data, checkpoints and results")
    p.add_argument("--from-scratch", action="store_true",
                   help="collect, train, collect again with that policy driving, train again and evaluate (13.5 minutes measured on a 2-core CPU with native bf16; about 33 estimated without) instead of evaluating the shipped checkpoint")
    p.add_argument("--steps", type=int, default=None,
                   help="with --from-scratch: steps of each of the demo's two trainings, at batch 16 (default: 6000)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("export", help="a checkpoint to ship: rollout weights, config and statistics, no optimizer state")
    p.add_argument("--ckpt", required=True, help="a checkpoint written by `train`")
    p.add_argument("--out", required=True, help="the .pt file to write, e.g. checkpoints/foretac.pt")
    p.add_argument("--raw", action="store_true", help="a weight-averaged run's raw weights instead of the average")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("bench", help="the paper's evaluation in simulation: Tables I / II, Fig. 4 and 6 (bench.py)",
                       description="collect -> experts -> train every variant (--protocol) with --train-seeds seeds -> "
                                   "evaluate -> table1.md, table2.md, robustness.md/png, forecast.png, forecast_mae.json, "
                                   "failures.md, bench.json. Rerun the same command to resume.")
    p.add_argument("--preset", required=True, choices=("quick", "paper"),
                   help="quick: minutes, a smoke-size model (what the tests run; its numbers measure nothing); "
                        "paper: 70 demonstrations a task, 20 trials a task, hours on a CPU")
    p.add_argument("--protocol", default="paper", choices=("paper", "scratch"),
                   help="paper: a shared base vla, then LoRA fine-tunes with fully trained tactile modules (Sec. III-D); "
                        "scratch: every variant from scratch")
    p.add_argument("--train-seeds", type=int, default=1,
                   help="training seeds per variant (foretac and vla get at least the preset's: 3 for paper)")
    p.add_argument("--variants", default="all", help="comma-separated, from " + ", ".join(VARIANTS) + ", or all")
    p.add_argument("--data", default=None, help="a folder written by `collect` to use instead of collecting one")
    p.add_argument("--out", default=None, help="folder for data, runs and the report (default runs/bench_<preset>)")
    p.add_argument("--report", default=None, help="folder for the report files (default: <--out>/report_<protocol>)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config overrides for every run")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("speed", help="throughput / latency / memory benchmark (prints JSON)")
    p.add_argument("--config", default="configs/default.yaml")
    p.add_argument("--variant", default=None, help="one of " + ", ".join(VARIANTS) + " (overrides model.variant)")
    p.add_argument("--out", default=None, help="also write the JSON here")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.set_defaults(func=cmd_speed)


def _mm_range(value: str | None, flag: str) -> tuple[float, float] | None:
    """'LO,HI' of a --perturb size flag -> (lo, hi); collect.collect checks the range."""
    if value is None:
        return None
    try:
        lo, hi = (float(x) for x in value.split(","))
    except ValueError:
        raise UserError(f"{flag} must be two numbers LO,HI in millimetres, e.g. 2,6; got {value!r}.") from None
    return lo, hi


def cmd_collect(args: argparse.Namespace) -> int:
    import collect
    import data

    if args.task and args.tasks and args.tasks.split(",") != [args.task]:
        raise UserError("pass either --tasks or --task, not both.")
    tasks = parse_names(args.task or args.tasks or "all", TASKS, "task")
    sim_config = _sim_overrides(args.sim_set, args.env)
    if args.env == "real" and args.tail:
        raise UserError("--tail only applies to the simulator's teacher; drop it with --env real.")
    if args.env == "real" and args.policy:
        raise UserError("--policy only applies to the simulator's teacher; drop it with --env real.")
    if args.env == "real" and (args.perturb, args.perturb_mm, args.perturb_free_mm) != (None, None, None):
        raise UserError("--perturb and its sizes only apply to the simulator's teacher; drop them with --env real.")
    perturb_mm, perturb_free_mm = (_mm_range(v, flag) for v, flag in ((args.perturb_mm, "--perturb-mm"),
                                                                       (args.perturb_free_mm, "--perturb-free-mm")))
    if args.policy_share is not None and not args.policy:
        raise UserError("--policy-share is the share of steps a --policy drives; pass --policy CKPT with it, or drop it.")
    if args.env == "real":
        try:
            import robot
            import robot_tools
        except ImportError as e:
            raise UserError(f"--env real needs robot.py and its dependencies ({e}); "
                            f"install them with `pip install -r requirements-robot.txt`.") from None
        cfg = robot.load_robot_config(args.robot)
        for task in tasks:
            robot_tools.record_demos(cfg, task, args.episodes, args.out, mode=args.mode, dry_run=args.dry_run, yes=args.yes)
        meta = data.index_folder(args.out, env="real", fps=cfg.control_hz)
        print(f"{len(meta['episodes'])} successful demonstrations indexed in {args.out}/{data.META_NAME}")
        return 0
    summary = collect.collect(tasks, args.episodes, args.out, workers=args.workers, seed=args.seed,
                              condition=args.condition, image_size=args.image_size, progress=not args.no_progress,
                              sim_config=sim_config or None, expert=args.expert, tail=args.tail,
                              policy=args.policy, policy_share=0.25 if args.policy_share is None else args.policy_share,
                              perturb=args.perturb, perturb_mm=perturb_mm, perturb_free_mm=perturb_free_mm)
    print(format_table(["task", "episodes", "attempts", "expert", "failed attempts"],
                       [[task, r["episodes"], r["attempts"], f"{r['success_rate']:.0%}",
                         ", ".join(f"{n} {why}" for why, n in r["failures"].items()) or "-"]
                        for task, r in summary["tasks"].items()]))
    print(f"{summary['successes_run']} new episodes in {summary['seconds']:.0f} s "
          f"({summary['episodes_per_s']:.2f} episodes/s) -> {summary['out']}")
    return 0


def cmd_merge(args: argparse.Namespace) -> int:
    import data
    import sim
    from common import to_dict

    counts = None
    if args.episodes is not None:
        try:
            counts = [int(n) for n in args.episodes.split(",")]
        except ValueError:
            raise UserError(f"--episodes must be a whole number or comma-separated whole numbers such as 35,12,12, "
                            f"got '{args.episodes}'.") from None
    meta = data.merge_folders([f for f in args.data.split(",") if f], args.out,
                              counts[0] if counts and len(counts) == 1 else counts,
                              sim_defaults=to_dict(sim.SimConfig()))
    tasks = sorted({e["task"] for e in meta["episodes"]})
    print(format_table(["task"] + [f"from {m['folder']}" for m in meta["settings"]["merged"]],
                       [[t] + [sum(e["task"] == t and e["source"] == i for e in meta["episodes"])
                               for i in range(len(meta["settings"]["merged"]))] for t in tasks]))
    print(f"{len(meta['episodes'])} episodes -> {args.out}")
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    import config
    import train

    overrides = list(args.set)
    if args.variant:
        overrides.append(f"model.variant={args.variant}")
    if args.steps is not None:
        overrides.append(f"train.steps={args.steps}")
    if args.init:
        overrides.append(f"train.init={args.init}")
    if args.tasks is not None and args.tasks.strip() != "all":
        names = [t.strip() for t in args.tasks.split(",") if t.strip()]
        if not names:
            raise UserError(f"--tasks '{args.tasks}' names no task; give comma-separated tasks of --data, e.g. cap,chip.")
        overrides.append(f"train.tasks={json.dumps(names)}")  # JSON is YAML: every name stays a string
    if args.device:
        overrides.append(f"device={args.device}")
    if args.stop_at is not None and args.stop_at < 1:
        raise UserError(f"--stop-at must be at least 1, got {args.stop_at}: it is the step at which training stops "
                        f"with a checkpoint.")
    cfg = config.load_config(args.config, overrides)
    s = train.train(args.data, args.out, cfg, resume=args.resume, stop_at=args.stop_at, progress=not args.no_progress)
    if int(os.environ.get("RANK", "0")) == 0:  # under torchrun only rank 0 reports
        print(f"trained {s['variant']} to step {s['step']}/{s['steps']} in {s['wall_s']} s "
              f"({s['samples_per_s']} samples/s); checkpoint {s['last']}")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    import evaluate
    from config import MAX_TRIALS, SEED_LIMIT

    tasks = parse_names(args.tasks, TASKS, "task")
    _check_range("--trials", args.trials, 1, MAX_TRIALS, f"each task has a block of {MAX_TRIALS} evaluation seeds")
    if args.seed is not None:
        _check_range("--seed", args.seed, 0, SEED_LIMIT - 1)
    if args.record:
        check_writable(args.record, "--record", folder=True)
    if args.trace:
        check_writable(args.trace, "--trace", folder=True)
    if args.env == "sim" and args.condition not in CONDITIONS:
        raise UserError(f"unknown condition '{args.condition}'; choose from {', '.join(CONDITIONS)}.")

    sim_config = _sim_overrides(args.sim_set, args.env)
    out = args.out or str(Path(args.ckpt).parent / f"eval_{args.condition}")
    make_env = None
    if args.env == "real":
        import dataclasses

        import foretac
        import robot

        ck = foretac.read_checkpoint(args.ckpt)
        size = foretac.checkpoint_config(ck).model.image_size
        rcfg = dataclasses.replace(robot.load_robot_config(args.robot), image_size=(size, size))  # the model's size
        grip_state = bool(evaluate.trained_sim_settings(ck).get("grip_command_state", False))  # as in training
        make_env = functools.partial(robot.RealEnv, rcfg, dry_run=args.dry_run, yes=args.yes,
                                     grip_command_state=grip_state)  # make_env(task)
    res = evaluate.evaluate(args.ckpt, tasks, args.trials, out, condition=args.condition,
                            seed=args.seed, record_dir=args.record, trace_dir=args.trace, device=args.device,
                            replan=args.replan, ensemble=args.ensemble, noise=args.noise, ensemble_dims=args.ensemble_dims,
                            arm_window=args.arm_window, make_env=make_env, progress=not args.no_progress,
                            workers=args.workers, sim_overrides=sim_config or None)
    print(evaluate.results_table([res]))
    print(f"results: {out}/results.json, episodes: {out}/episodes.jsonl")
    return 0


def cmd_select(args: argparse.Namespace) -> int:
    import evaluate
    from config import MAX_TRIALS, SEED_LIMIT

    tasks = parse_names(args.tasks, TASKS, "task")
    _check_range("--trials", args.trials, 1, MAX_TRIALS, f"each task has a block of {MAX_TRIALS} seeds")
    seed = evaluate.VALIDATION_SEED if args.seed is None else args.seed
    _check_range("--seed", seed, 0, SEED_LIMIT - evaluate.SEED_BLOCK, "every task's block of seeds must fit")
    if not Path(args.run).is_dir():
        raise UserError(f"--run '{args.run}' is not a folder; pass the --out folder of a `train` run.")
    steps = None
    if args.steps is not None:
        try:
            steps = [int(x) for x in args.steps.split(",") if x.strip()]
        except ValueError:
            raise UserError(f"--steps '{args.steps}' must be comma-separated step numbers, e.g. 10000,11000,12000.") from None
        if not steps:
            raise UserError("--steps names no step; give comma-separated step numbers or leave it out for all.")
    rec = evaluate.select_checkpoint(args.run, args.trials, steps, tasks, seed, args.workers, args.device,
                                     progress=not args.no_progress)
    rows = [[s, f"{c['successes']}/{c['trials']}", *(c["tasks"][t] for t in tasks)]
            for s, c in rec["candidates"].items()]
    print(format_table(["step", "validation", *tasks], rows))
    print(f"selected step {rec['selected_step']} -> {rec['selected']}; record: {Path(args.run) / 'select.json'}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    import pipeline

    if args.steps is not None and not args.from_scratch:
        raise UserError("--steps sets the training of `demo --from-scratch`; add --from-scratch, or drop --steps.")
    if args.steps is not None and args.steps < 1:
        raise UserError(f"--steps must be a positive number of training steps, got {args.steps}.")
    if args.from_scratch or not pipeline.SHIPPED.is_file():
        pipeline.demo(args.out, device=args.device, settings=None if args.steps is None else {"steps": args.steps})
    else:
        pipeline.demo_checkpoint(args.out, device=args.device)
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    import foretac

    check_writable(args.out, "--out", folder=False)
    ck = foretac.export_checkpoint(args.ckpt, args.out, raw=args.raw)
    size = Path(args.out).stat().st_size / 2 ** 20
    print(f"exported {ck['extra']['variant']} (step {ck['step']}) -> {args.out} ({size:.1f} MiB)")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    import bench

    variants = parse_names(args.variants, VARIANTS, "variant")
    if args.data is not None and not Path(args.data).is_dir():
        raise UserError(f"--data '{args.data}' is not a folder; pass a folder written by `collect`, or leave --data out "
                        f"to collect one.")
    bench.bench(args.preset, args.out or f"runs/bench_{args.preset}", args.protocol, args.train_seeds, variants,
                args.data, args.report, args.device, list(args.set), progress=not args.no_progress)
    return 0


def cmd_speed(args: argparse.Namespace) -> int:
    import json

    import pipeline
    from common import atomic_write_text

    if args.out:
        check_writable(args.out, "--out", folder=False)
    res = pipeline.speed(args.config, device=args.device,
                         overrides=[f"model.variant={args.variant}"] if args.variant else ())
    text = json.dumps(res, indent=2)
    print(text)
    if args.out:
        atomic_write_text(args.out, text)
    return 0


# ---------------------------------------------------------------------------------------------
# simulator: experts
# ---------------------------------------------------------------------------------------------
def add_sim_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("experts", help="success table of the scripted controllers (oracle / nominal / tactile)")
    p.add_argument("--trials", type=int, default=20, help="episodes per task, controller and condition (default: %(default)s)")
    p.add_argument("--tasks", default=",".join(TASKS), help="comma-separated tasks (default: %(default)s)")
    p.add_argument("--modes", default="oracle,nominal,tactile", help="comma-separated controllers (default: %(default)s)")
    p.add_argument("--conditions", default=",".join(CONDITIONS), help="comma-separated conditions (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="episode i uses seed SEED + i (default: %(default)s)")
    p.add_argument("--sim-set", action="append", default=[], metavar="KEY=VALUE",
                   help="simulator setting (a sim.SimConfig field), e.g. pose_scale=0")
    p.add_argument("--out", default=None, help="also write the table as JSON to this file")
    p.set_defaults(func=cmd_experts)


def _sim_overrides(items: list[str], env: str = "sim") -> dict:
    """--sim-set KEY=VALUE items -> {field: value} of sim.SimConfig (checked by sim.config_from); none with --env real."""
    if env == "real" and items:
        raise UserError("--sim-set only applies to the simulator; drop it with --env real.")
    sim_config = {}
    for item in items:
        if "=" not in item:
            raise UserError(f"--sim-set '{item}' must be KEY=VALUE, e.g. pose_scale=0.")
        key, value = parse_override(item)
        if len(key) != 1:
            raise UserError(f"--sim-set '{item}' must name one sim.SimConfig field, e.g. pose_scale=0.")
        sim_config[key[0]] = value
    return sim_config


def cmd_experts(args: argparse.Namespace) -> int:
    import json

    import sim
    from common import atomic_write_text
    from config import SEED_LIMIT
    from tasks import MODES

    tasks = parse_names(args.tasks, TASKS, "task", all_word=None)
    modes = parse_names(args.modes, MODES, "controller", all_word=None)
    conditions = parse_names(args.conditions, CONDITIONS, "condition", all_word=None)
    if args.trials < 1:
        raise UserError(f"--trials must be at least 1, got {args.trials}.")
    _check_range("--seed", args.seed, 0, SEED_LIMIT - 1)
    if args.out:
        check_writable(args.out, "--out", folder=False)
    sim_config = _sim_overrides(args.sim_set)
    table = sim.run_experts(tasks, modes, conditions, args.trials, seed=args.seed, progress=True,
                            config=sim.config_from(sim_config))
    rows = [[task, mode, *(f"{x['successes']}/{x['trials']} ({100 * x['success_rate']:.0f}%)"
                           for x in (table[task][mode][c] for c in conditions))]
            for task in tasks for mode in modes]
    print(format_table(["task", "controller", *conditions], rows, left=2))
    for task in tasks:
        for mode in modes:
            for c in conditions:
                if table[task][mode][c]["failures"]:
                    print(f"{task} {mode} ({c}) failures: "
                          + ", ".join(f"{n} {w}" for w, n in table[task][mode][c]["failures"].items()))
    if args.out:
        doc = {"trials": args.trials, "seed": args.seed, "sim": sim_config,
               "targets": {"oracle": ">= 0.95", "tactile": ">= 0.9", "nominal": "<= 0.5"}, "table": table}
        atomic_write_text(args.out, json.dumps(doc, indent=2) + "\n")
        print(f"wrote {args.out}")
    return 0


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
    import robot_tools

    robot_tools.robot_check(robot.load_robot_config(args.robot))
    print("all parts answered; nothing was moved.")
    return 0


def cmd_calibrate_tactile(args: argparse.Namespace) -> int:
    import robot
    import robot_tools

    robot_tools.calibrate_tactile(robot.load_robot_config(args.robot), args.out)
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
    code = main()
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        # Under torchrun, a rank's interpreter teardown can abort in torch's C++ runtime after the work is done
        # and written ("terminate called without an active exception", no Python frame left): 4 of 15 two-rank
        # smoke trainings on a 2-core host, 1 of 20 with a barrier before leaving the process group, 0 of 40
        # with this exit. Every file is closed by now, so leave without the static destructors.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code or 0)
    sys.exit(code)
