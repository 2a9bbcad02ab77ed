"""The paper's evaluation in simulation as one command: `cli.py bench --preset quick|paper`.

What it runs, in order (every stage resumes if rerun; a finished one is reused, never redone):
1. one dataset for every variant: `collect` with the default (`tactile`) teacher, the preset's
   number of demonstrations per task (`out/data`; or `--data` to reuse a folder, used as it is);
   with the preset's `onpolicy_share` > 0 an on-policy round follows (DAgger, `collect.PolicyBursts`):
   a `foretac` driver trained from scratch on that data (`out/runs/driver`) takes the arm for that share
   of the steps while the teacher labels (`out/data_onpolicy`, half the episodes a task), and every
   variant trains on the first half of each task's demonstrations plus these (`out/data_mixed`);
2. the scripted experts on the evaluation seeds, the ceiling (`tactile`) and the vision-only floor
   (`nominal`, which ignores touch) of the learned rows;
3. training, by protocol:
   - `paper` (Sec. III-D): one shared `vla` trained on all tasks (`out/runs/paper/base_vla`, our
     stand-in for π0.5's pretraining), then every VLA-family variant starts from it with LoRA on the
     backbone and action expert while its new tactile modules train fully; `act` trains from scratch;
   - `scratch`: every variant from scratch for the preset's steps;
   each variant with `--train-seeds` seeds, and the headline pair (`foretac`, `vla`) with at least the
   preset's `headline_seeds`;
4. closed-loop evaluation on the same unseen seeds (`evaluate.eval_seed`), `normal` for every run and
   `low_light` / `clutter` for the first seed of `vla`, `gate` and `foretac` (Fig. 6's three models);
5. the report, into `--report` (default `out/report_<protocol>`, so that both protocols' reports can
   share one `out`, its data and its driver): `table1.md`, `table2.md` (Tables I and II, the paper's
   real-robot numbers beside ours), `robustness.md` + `robustness.png` (Fig. 6), `forecast.png`
   (Fig. 4: predicted against measured pad changes at +5..+20 over a contact transition),
   `forecast_mae.json`, `failures.md` and `bench.json` (every number, the configs, the commit and each
   stage's wall time).

A rate over several training seeds is the mean of the seeds' rates with their spread (min-max); its
95 % Wilson interval pools every seed's episodes, so it shows the trials' uncertainty, not the seeds'.
"""
from __future__ import annotations

import dataclasses
import json
import subprocess
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

import collect
import data
import evaluate
import foretac
import sim
import train
from common import (CONDITIONS, TASKS, VARIANTS, UserError, atomic_path, atomic_write_text, output_dir,
                    read_json_or_none, to_dict)
from config import Config, load_config

CONFIGS = Path(__file__).resolve().with_name("configs")
PROTOCOLS = ("paper", "scratch")
HEADLINE = ("foretac", "vla")  # the pair whose difference is the paper's claim: the most seeds
ROBUST = ("vla", "gate", "foretac")  # Fig. 6's three models, also under low_light and clutter
TABLE1 = ("act", "vla", "film", "gate", "foretac")  # Table I's rows, in its order
TABLE2 = ("vla", "concat", "cross", "cross_forecast", "foretac")  # Table II's rows
NAMES = {"act": "ACT", "vla": "Fine-tuned VLA (no touch)", "film": "FiLM-fusion TacVLA", "gate": "Concat-and-gating TacVLA",
         "foretac": "ForeTac-VLA", "concat": "w/ tactile concatenation", "cross": "w/ single-direction cross-attention",
         "cross_forecast": "w/ single cross + forecasting"}
# The paper's real-robot results (successes of 20 per task: peg, chip, cap, wipe), Tables I and II.
PAPER_TABLE1 = {"act": (2, 5, 0, 4), "vla": (13, 11, 12, 11), "film": (14, 14, 16, 13), "gate": (16, 13, 15, 14),
                "foretac": (20, 19, 19, 18)}
PAPER_TABLE2 = {"vla": (11, 13, 12, 11), "concat": (12, 14, 14, 15), "cross": (15, 17, 16, 16),
                "cross_forecast": (14, 18, 17, 16), "foretac": (20, 19, 19, 18)}
PAPER_ROBUST = {"low_light": {"vla": 40.0, "gate": 55.0, "foretac": 80.0},  # average success (%), Sec. IV-D
                "clutter": {"vla": 27.5, "gate": 53.75, "foretac": 81.25}}
PAPER_FORECAST_MAE = 6.48e-3
EXPERTS = ("tactile", "nominal")


@dataclasses.dataclass(frozen=True)
class Preset:
    """One size of the whole evaluation."""

    config: str  # model / training YAML in configs/
    episodes: int  # demonstrations per task, one dataset for every variant
    steps: int  # optimizer steps from scratch, and of the shared base `vla`
    finetune_steps: int  # optimizer steps of a LoRA fine-tune from the base (protocol `paper`)
    lora_rank: int  # rank of the adapters on the base's backbone and action expert
    trials: int  # evaluation episodes per task and condition
    headline_seeds: int  # training seeds at least, for `foretac` and `vla`
    sim: tuple[tuple[str, Any], ...] = (("pose_scale", 0.0),)  # SimConfig of collection and evaluation
    eval_sim: tuple[tuple[str, Any], ...] = ()  # SimConfig on top, for evaluation only
    overrides: tuple[str, ...] = ()  # config overrides of every run, under --set
    eval_workers: int | None = None  # evaluation episodes at a time (None: evaluate.auto_workers)
    onpolicy_share: float = 0.0  # steps the driver drives in the on-policy round (0: no round; module docstring)
    driver_seed: int = 0  # training seed of the on-policy round's driver


PRESETS = {
    # Minutes on a laptop CPU; what the tests run. Its numbers measure nothing: a tiny model, a few
    # steps, one trial, episodes cut at 60 steps.
    "quick": Preset(config="smoke.yaml", episodes=2, steps=4, finetune_steps=2, lora_rank=4, trials=1, headline_seeds=2,
                    eval_sim=(("max_steps", {t: 60 for t in TASKS}),), overrides=("train.val_fraction=0.5",),
                    eval_workers=1,  # episodes of 60 steps: a worker process would take longer to start
                    onpolicy_share=0.05),  # a 4-step driver: the teacher mends only short, rare bursts of it
    # The paper's protocol at the project's CPU size: 70 demonstrations a task, 20 trials a task, on the
    # recipe of the best three-seed result in results/ (2026-12-22: 75.8 %, trained from scratch): the
    # exponential gripper spring with its command in the state, bf16 where the CPU multiplies it natively
    # (fp32 elsewhere: `train.resolve_precision`), and the on-policy round at 25 % with a seed-2 driver.
    "paper": Preset(config="default.yaml", episodes=70, steps=12000, finetune_steps=4000, lora_rank=8, trials=20,
                    headline_seeds=3,
                    sim=(("pose_scale", 0.0), ("grip_spring_scale", 0.004), ("grip_command_state", True)),
                    overrides=("model.state_dim=8", "train.precision=auto"), onpolicy_share=0.25, driver_seed=2),
}


def _commit() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True,
                              text=True, timeout=10).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def seeds_for(variant: str, train_seeds: int, preset: Preset) -> list[int]:
    """Training seeds of a variant: `train_seeds` of them, at least `headline_seeds` for the headline pair."""
    return list(range(max(train_seeds, preset.headline_seeds) if variant in HEADLINE else train_seeds))


def run_config(preset: Preset, variant: str, protocol: str, seed: int, base: Path | None, device: str,
               overrides: Sequence[str] = ()) -> Config:
    """The training config of one run: the preset's YAML, the protocol's init / LoRA / steps, the seed."""
    ov = [f"model.variant={variant}", f"train.seed={seed}", f"device={device}"]
    if protocol == "paper" and variant != "act":
        ov += [f"train.init={base}", f"model.lora_rank={preset.lora_rank}", f"train.steps={preset.finetune_steps}"]
    else:
        ov += [f"train.steps={preset.steps}"]
    return load_config(CONFIGS / preset.config, [*ov, *preset.overrides, *overrides])


def train_or_reuse(data_dir: Path, run: Path, cfg: Config, progress: bool) -> tuple[dict, bool]:
    """`train.train_or_reuse` with the bench's advice on a refused folder."""
    return train.train_or_reuse(data_dir, run, cfg, progress,
                                hint="pass another --out, or the same preset, protocol and --set values to resume.")


def evaluate_or_reuse(last: Path, trials: int, out: Path, condition: str, device: str, preset: Preset,
                      progress: bool) -> tuple[dict, bool]:
    """`evaluate.evaluate` (which resumes per episode), skipped when its results.json is complete for this
    checkpoint. -> (the results, whether they were reused)."""
    res_path = out / "results.json"
    step = int(foretac.read_checkpoint(last)["step"])
    res = read_json_or_none(res_path)
    if res is not None and res.get("ckpt") == str(last) and res.get("ckpt_step") == step and \
            res["average"]["trials"] == trials * len(TASKS):
        return res, True
    return evaluate.evaluate(last, TASKS, trials, out, condition=condition, device=device, progress=progress,
                             sim_overrides=dict(preset.eval_sim) or None, workers=preset.eval_workers), False


def run_experts(preset: Preset, conditions: Sequence[str], progress: bool) -> dict:
    """The scripted `tactile` and `nominal` experts on the policies' evaluation seeds, per condition."""
    cfg = sim.config_from({**dict(preset.sim), **dict(preset.eval_sim)})
    out: dict = {}
    for ti, task in enumerate(TASKS):
        table = sim.run_experts([task], EXPERTS, conditions, preset.trials, seed=evaluate.eval_seed(10 ** 9, ti, 0),
                                progress=progress, config=cfg)
        for mode in EXPERTS:
            for cond in conditions:
                cell = table[task][mode][cond]
                out.setdefault(mode, {}).setdefault(cond, {})[task] = {
                    "successes": cell["successes"], "trials": cell["trials"], "failures": cell["failures"]}
    return out


def onpolicy_round(preset: Preset, out: Path, base: Path, cfg: Config, image_size: int,
                   progress: bool) -> tuple[Path, dict]:
    """The on-policy round of step 1 (module docstring) on the demonstrations in `base`: train the driver,
    collect half the episodes a task with it driving `preset.onpolicy_share` of the steps, merge them with
    the first half of `base`'s. `cfg`: the driver's training config. Each part resumes or is reused like
    the others; a merged folder made from other sources is refused. -> (the merged folder, the round's
    record for bench.json, with "reused": whether nothing had to run)."""
    half = preset.episodes // 2
    driver = out / "runs" / "driver"
    print(f"bench: the on-policy round's driver, foretac seed {preset.driver_seed} ({cfg.train.steps} steps) -> {driver}")
    summary, reused = train_or_reuse(base, driver, cfg, progress)
    onpolicy = out / "data_onpolicy"
    print(f"bench: {half} episodes a task with the driver taking {preset.onpolicy_share:.0%} of the steps -> {onpolicy}")
    # Up to 10 attempts an episode: a burst the teacher cannot mend costs the attempt, not the round.
    got = collect.collect(TASKS, half, onpolicy, workers=2, seed=1, progress=progress, sim_config=dict(preset.sim),
                          image_size=image_size, policy=driver / "last.pt", policy_share=preset.onpolicy_share,
                          max_attempts_factor=10)
    mixed = out / "data_mixed"
    merge_ran = data.merge_once([base, onpolicy], mixed, [half, half], sim_defaults=to_dict(sim.SimConfig()))
    record = {"share": preset.onpolicy_share, "driver_seed": preset.driver_seed, "episodes_per_task": half,
              "driver": {"checkpoint": str(driver / "last.pt"), "config": dataclasses.asdict(cfg), "train": summary},
              "collect": {t: {k: r[k] for k in ("episodes", "attempts", "failures")} for t, r in got["tasks"].items()},
              "reused": reused and got["attempts_run"] == 0 and not merge_ran}
    return mixed, record


def bench(preset_name: str, out_dir: str | Path, protocol: str = "paper", train_seeds: int = 1,
          variants: Sequence[str] = VARIANTS, data_dir: str | Path | None = None, report_dir: str | Path | None = None,
          device: str = "auto", overrides: Sequence[str] = (), progress: bool = True) -> dict:
    """Run the whole evaluation (module docstring) and write its report. -> the bench.json dict."""
    if preset_name not in PRESETS:
        raise UserError(f"unknown preset '{preset_name}'; choose from {', '.join(PRESETS)}.")
    if protocol not in PROTOCOLS:
        raise UserError(f"unknown protocol '{protocol}'; choose from {', '.join(PROTOCOLS)}.")
    if not 1 <= train_seeds <= 100:
        raise UserError(f"--train-seeds must lie in 1..100, got {train_seeds}.")
    bad = [v for v in variants if v not in VARIANTS]
    if bad:
        raise UserError(f"unknown variant '{bad[0]}'; choose from {', '.join(VARIANTS)}.")
    preset = PRESETS[preset_name]
    out = Path(out_dir)
    base_dir = out / "runs" / protocol / "base_vla"
    needs_base = protocol == "paper" and any(v != "act" for v in variants)
    # Every config is built (and so checked) before anything is collected or trained.
    base_cfg = run_config(preset, "vla", "scratch", 0, None, device, overrides) if needs_base else None
    if base_cfg is not None and base_cfg.model.lora_rank > 0:
        raise UserError("--set model.lora_rank applies to the fine-tunes, not to the base vla; the presets set the "
                        "fine-tunes' rank themselves.")
    plan = {(v, k): run_config(preset, v, protocol, k, base_dir / "last.pt", device, overrides)
            for v in variants for k in seeds_for(v, train_seeds, preset)}
    driver_cfg = (run_config(preset, "foretac", "scratch", preset.driver_seed, None, device, overrides)
                  if preset.onpolicy_share > 0 else None)
    image_size = next(iter(plan.values())).model.image_size

    def check_data(folder: Path) -> dict:
        meta = data.read_metadata(folder)
        for cfg in [*plan.values(), *(c for c in (base_cfg, driver_cfg) if c is not None)]:
            data.check_metadata(meta, image_size=cfg.model.image_size, n_cams=cfg.model.n_cams,
                                state_dim=cfg.model.state_dim, action_dim=cfg.model.action_dim)
        return meta

    meta = check_data(Path(data_dir)) if data_dir is not None else None  # a given folder is checked before any write
    output_dir(out, "bench")
    report: dict[str, Any] = {"preset": preset_name, "preset_settings": dataclasses.asdict(preset), "protocol": protocol,
                              "train_seeds": train_seeds, "commit": _commit(), "wall_s": {}, "runs": {}}
    state = out / "runs" / protocol / "bench.json"  # this protocol's report so far, rewritten after every run
    old = read_json_or_none(state)  # an earlier call's report: its stage times survive a resume
    # The data stages are shared by both protocols' calls: a reused one keeps the time of whichever ran it.
    earlier = [r for r in (old, *(read_json_or_none(out / "runs" / p / "bench.json") for p in PROTOCOLS if p != protocol))
               if r]

    def stage_time(stage: str, t0: float, reused: bool) -> float:
        """The stage's wall time: measured now, or, for a stage this call reused, as its earlier call measured it."""
        then = next((r["wall_s"][stage] for r in earlier if r.get("wall_s", {}).get(stage)), None)
        return then if reused and then else round(time.perf_counter() - t0, 1)

    t0 = time.perf_counter()
    round_on = data_dir is None and driver_cfg is not None  # a folder given with --data is used as it is
    collected = None  # attempts this call made; None: a folder given with --data, nothing collected or reused
    if data_dir is None:
        data_dir = out / "data"
        collected = collect.collect(TASKS, preset.episodes, data_dir, workers=2, seed=0, progress=progress,
                                    sim_config=dict(preset.sim), image_size=image_size)["attempts_run"]
        meta = check_data(data_dir)
    report["wall_s"]["collect"] = stage_time("collect", t0, collected == 0)
    onpolicy = None
    if round_on:
        t0 = time.perf_counter()
        data_dir, onpolicy = onpolicy_round(preset, out, Path(data_dir), driver_cfg, image_size, progress)
        meta = check_data(data_dir)
        report["wall_s"]["onpolicy"] = stage_time("onpolicy", t0, onpolicy["reused"])
    data_dir = Path(data_dir)
    report["data"] = {"folder": str(data_dir), "episodes": len(meta["episodes"]), "expert": meta.get("expert"),
                      "sim": meta.get("sim_config"), "onpolicy": onpolicy}

    conditions_used = [c for c in CONDITIONS if c == "normal" or any(v in ROBUST for v in variants)]
    t0 = time.perf_counter()
    experts_path = out / "experts.json"
    experts = read_json_or_none(experts_path)
    experts_reused = experts is not None and all(c in experts.get("tactile", {}) for c in conditions_used)
    if not experts_reused:
        experts = run_experts(preset, conditions_used, progress)
        atomic_write_text(experts_path, json.dumps(experts, indent=2))
    report["experts"] = experts
    report["wall_s"]["experts"] = stage_time("experts", t0, experts_reused)

    if base_cfg is not None:
        print(f"bench: the shared base vla ({base_cfg.train.steps} steps) -> {base_dir}")
        t0 = time.perf_counter()
        s, reused = train_or_reuse(data_dir, base_dir, base_cfg, progress)
        report["base_vla"] = {"config": dataclasses.asdict(base_cfg), "train": s}
        report["wall_s"]["base_vla"] = stage_time("base_vla", t0, reused)

    def save_report() -> None:
        state.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(state, json.dumps(report, indent=2))

    for (v, k), cfg in plan.items():
        run = out / "runs" / protocol / v / f"seed{k}"
        print(f"bench: {v}, training seed {k} ({cfg.train.steps} steps"
              + (", LoRA from the base vla)" if cfg.train.init else ", from scratch)") + f" -> {run}")
        t0 = time.perf_counter()
        summary, reused = train_or_reuse(data_dir, run, cfg, progress)
        t_train = time.perf_counter() - t0
        entry = {"variant": v, "seed": k, "config": dataclasses.asdict(cfg), "train": summary, "eval": {}}
        conds = CONDITIONS if (v in ROBUST and k == 0) else ("normal",)
        t0 = time.perf_counter()
        for cond in conds:
            entry["eval"][cond], done = evaluate_or_reuse(run / "last.pt", preset.trials, run / f"eval_{cond}", cond,
                                                          device, preset, progress)
            reused = reused and done
        entry["wall_s"] = {"train": round(t_train, 1), "eval": round(time.perf_counter() - t0, 1)}
        earlier = old.get("runs", {}).get(f"{v}/seed{k}", {}).get("wall_s") if old else None
        if reused and earlier:  # nothing ran now: keep the times of the call that did the work
            entry["wall_s"] = earlier
        report["runs"][f"{v}/seed{k}"] = entry
        save_report()
    report["wall_s"]["total_runs"] = round(sum(e["wall_s"]["train"] + e["wall_s"]["eval"] for e in report["runs"].values()), 1)
    save_report()
    write_report(report, Path(report_dir) if report_dir else out / f"report_{protocol}")
    return report


# =============================================================================================
# the report
# =============================================================================================
def _runs_of(report: dict, variant: str, condition: str = "normal") -> list[dict]:
    return [e["eval"][condition] for e in report["runs"].values() if e["variant"] == variant and condition in e["eval"]]


def aggregate(results: Sequence[dict]) -> dict:
    """Several training seeds' results of one variant -> per-task and average: successes per seed, the
    mean rate, its min-max spread over the seeds, and the Wilson interval of all episodes pooled."""
    def cell(cells: list[dict]) -> dict:
        k, n = [c["successes"] for c in cells], [c["trials"] for c in cells]
        rates = [a / b for a, b in zip(k, n)]
        lo, hi = evaluate.wilson(sum(k), sum(n))
        return {"successes": k, "trials": n, "mean": float(np.mean(rates)), "spread": [min(rates), max(rates)],
                "ci95_pooled": [round(lo, 4), round(hi, 4)]}

    return {"seeds": len(results), "tasks": {t: cell([r["tasks"][t] for r in results]) for t in TASKS},
            "average": cell([r["average"] for r in results])}


def _fmt_cell(c: dict, paper: int | None = None) -> str:
    ours = ", ".join(str(x) for x in c["successes"]) + f"/{c['trials'][0]}"
    return ours + (f" ({paper}/20)" if paper is not None else "")


def _fmt_avg(c: dict) -> str:
    s = f"{100 * c['mean']:.1f} %"
    if len(c["successes"]) > 1:
        s += f" ({100 * c['spread'][0]:.0f}–{100 * c['spread'][1]:.0f})"
    return s + f" [{100 * c['ci95_pooled'][0]:.1f}, {100 * c['ci95_pooled'][1]:.1f}]"


def _expert_rows(report: dict, condition: str) -> list[str]:
    rows = []
    for mode, name in (("tactile", "scripted `tactile` teacher (ceiling)"), ("nominal", "scripted `nominal`, ignores touch (floor)")):
        cells = report["experts"][mode][condition]
        k, n = sum(c["successes"] for c in cells.values()), sum(c["trials"] for c in cells.values())
        lo, hi = evaluate.wilson(k, n)
        rows.append(f"| {name} | " + " | ".join(f"{cells[t]['successes']}/{cells[t]['trials']}" for t in TASKS)
                    + f" | {100 * k / n:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}] | – | – |")
    return rows


def _data_sentence(report: dict) -> str:
    d = report.get("data", {})
    what = f"Every run trained on the same {d.get('episodes')} demonstrations (`{d.get('folder')}`)"
    o = d.get("onpolicy")
    if o:
        what += (f", {o['episodes_per_task']} a task of them collected with a `foretac` driver (seed {o['driver_seed']}) "
                 f"taking {o['share']:.0%} of the steps while the teacher labelled")
    return what + "."


def table_md(report: dict, rows: Sequence[str], paper: dict, title: str) -> str:
    """A paper table as markdown: our successes per task (each seed's, with the paper's in brackets), our
    average with its seed spread and pooled Wilson interval, the seeds, the paper's average."""
    trials = report["preset_settings"]["trials"]
    lines = [f"# {title}", "",
             f"Simulation, preset `{report['preset']}`, protocol `{report['protocol']}`, {trials} trial"
             f"{'s' if trials != 1 else ''} a task on "
             f"unseen seeds, condition `normal`, commit `{report.get('commit')}`. A cell lists each training seed's "
             f"successes, then the paper's real-robot result in brackets; the average is the mean over seeds "
             f"(their min–max) [95 % Wilson interval of all episodes pooled]. {_data_sentence(report)}", "",
             "| method | " + " | ".join(TASKS) + " | average | seeds | paper's average |",
             "|---|" + "---|" * (len(TASKS) + 3)]
    for v in rows:
        res = _runs_of(report, v)
        if not res:
            continue
        a = aggregate(res)
        p = paper.get(v)
        lines.append(f"| {NAMES[v]} (`{v}`) | " + " | ".join(_fmt_cell(a["tasks"][t], p[i] if p else None)
                                                              for i, t in enumerate(TASKS))
                     + f" | {_fmt_avg(a['average'])} | {a['seeds']} | " + (f"{100 * sum(p) / 80:.2f} %" if p else "–") + " |")
    lines += _expert_rows(report, "normal")
    return "\n".join(lines) + "\n"


def robustness_md(report: dict) -> str:
    lines = ["# Robustness (Fig. 6) in simulation", "",
             f"First training seed of each model, {report['preset_settings']['trials']} trial(s) a task, preset "
             f"`{report['preset']}`, protocol `{report['protocol']}`; the paper's real-robot average beside ours.", "",
             "| model | condition | " + " | ".join(TASKS) + " | average [95 % CI] | paper's average |",
             "|---|---|" + "---|" * (len(TASKS) + 2)]
    for v in ROBUST:
        for cond in CONDITIONS:
            res = [e["eval"][cond] for e in report["runs"].values() if e["variant"] == v and e["seed"] == 0 and cond in e["eval"]]
            if not res:
                continue
            r = res[0]
            a = r["average"]
            paper = PAPER_ROBUST.get(cond, {}).get(v) if cond != "normal" else 100 * sum(PAPER_TABLE1[v]) / 80
            lines.append(f"| {NAMES[v]} (`{v}`) | {cond} | " + " | ".join(
                f"{r['tasks'][t]['successes']}/{r['tasks'][t]['trials']}" for t in TASKS)
                + f" | {100 * a['rate']:.1f} % [{100 * a['ci95'][0]:.1f}, {100 * a['ci95'][1]:.1f}] | {paper:.2f} % |")
    lines += [f"| scripted `nominal`, ignores images and touch | {c} | " + " | ".join(
        f"{report['experts']['nominal'][c][t]['successes']}/{report['experts']['nominal'][c][t]['trials']}" for t in TASKS)
        + " | – | – |" for c in CONDITIONS if c in report["experts"]["nominal"]]
    return "\n".join(lines) + "\n"


def failures_md(report: dict) -> str:
    lines = ["# Why episodes failed", "", "Failure reasons (`info[\"failure\"]`) of every failed `normal` episode, "
             "all training seeds of a variant pooled.", "", "| variant | " + " | ".join(TASKS) + " |",
             "|---|" + "---|" * len(TASKS)]
    for v in VARIANTS:
        res = _runs_of(report, v)
        if not res:
            continue
        cells = []
        for t in TASKS:
            reasons: dict[str, int] = {}
            for r in res:
                for why, n in r.get("failures", {}).get(t, {}).items():
                    reasons[why] = reasons.get(why, 0) + n
            cells.append(", ".join(f"{n} {why}" for why, n in sorted(reasons.items(), key=lambda x: -x[1])) or "–")
        lines.append(f"| `{v}` | " + " | ".join(cells) + " |")
    for mode in EXPERTS:
        cells = report["experts"][mode]["normal"]
        lines.append(f"| scripted `{mode}` | " + " | ".join(
            ", ".join(f"{n} {w}" for w, n in cells[t]["failures"].items()) or "–" for t in TASKS) + " |")
    lines += ["", "Successes in the low, middle and high third of each task's hidden-variable range "
              "(`evaluate.hidden_thirds`: hole offset to one side or the other, chip mass, cap turns, board stiffness; "
              "log scale for mass and stiffness), all training seeds pooled; – where no episode fell in a third.", "",
              "| variant | " + " | ".join(TASKS) + " |", "|---|" + "---|" * len(TASKS)]
    for v in VARIANTS:
        res = [r for r in _runs_of(report, v) if "by_hidden" in r]
        if not res:
            continue
        cells = []
        for t in TASKS:
            pooled = [[0, 0] for _ in evaluate.HIDDEN_THIRDS]
            for r in res:
                for c in r["by_hidden"].get(t, {}).get("thirds", []):
                    pooled[c["third"]][0] += c["successes"]
                    pooled[c["third"]][1] += c["trials"]
            cells.append(" · ".join(f"{k}/{n}" if n else "–" for k, n in pooled))
        lines.append(f"| `{v}` | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def forecast_mae(report: dict) -> dict:
    """Held-out and rollout forecast MAE of every forecasting run, per horizon and overall."""
    out: dict[str, Any] = {"paper_heldout_mae": PAPER_FORECAST_MAE, "runs": {}}
    for name, e in report["runs"].items():
        r = e["eval"].get("normal", {})
        if "forecast_mae_heldout" in r or "forecast_mae_rollout" in r:
            out["runs"][name] = {k: r[k] for k in ("forecast_mae_heldout", "forecast_mae_rollout") if k in r}
    return out


def plot_robustness(report: dict, path: Path) -> None:
    """Fig. 6's layout: one panel per challenging condition, success per task and average, three models."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conds = [c for c in ("low_light", "clutter") if any(c in e["eval"] for e in report["runs"].values())]
    fig, axes = plt.subplots(max(1, len(conds)), 1, figsize=(7, 2.6 * max(1, len(conds))), squeeze=False)
    labels = [*TASKS, "average"]
    for ax, cond in zip(axes[:, 0], conds):
        models = [v for v in ROBUST if any(e["variant"] == v and e["seed"] == 0 and cond in e["eval"]
                                           for e in report["runs"].values())]
        width = 0.8 / max(1, len(models))
        for i, v in enumerate(models):
            r = next(e["eval"][cond] for e in report["runs"].values() if e["variant"] == v and e["seed"] == 0)
            cells = [r["tasks"][t] for t in TASKS] + [r["average"]]
            rates = np.array([c["rate"] for c in cells])
            err = np.array([[c["rate"] - c["ci95"][0], c["ci95"][1] - c["rate"]] for c in cells]).T
            xs = np.arange(len(labels)) + (i - (len(models) - 1) / 2) * width
            ax.bar(xs, 100 * rates, width, yerr=100 * err, capsize=2, label=NAMES[v])
        ax.set_xticks(np.arange(len(labels)), labels)
        ax.set_ylim(0, 105)
        ax.set_ylabel("success (%)")
        ax.set_title({"low_light": "low illumination", "clutter": "visual clutter"}[cond], fontsize=10)
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)


def contact_transition(ds: data.EpisodeDataset, history: int) -> int:
    """The dataset row where the pads' total pressure changes most over the next 20 steps (a contact
    being made or broken), at least `history` steps into its episode."""
    total = ds.tactile.reshape(len(ds.tactile), -1).sum(1)  # [N]
    ep, t = ds.locate(np.arange(len(ds)))
    ahead = np.minimum(t + 20, ds.lengths[ep] - 1) + ds.starts[ep]  # [N]
    change = np.abs(total[ahead] - total)
    change[t < history] = -1
    return int(np.argmax(change))


def plot_forecast(ckpt: Path, path: Path) -> dict | None:
    """Fig. 4's layout: rows left pad (measured, predicted), right pad (measured, predicted); columns
    the forecast offsets; each map the change from the current frame, ΔT = T_{t+o} − T_t, on one fixed
    colour scale. Taken at the largest contact transition of the checkpoint's held-out episodes.
    -> what was plotted (episode, step, MAE), or None when the checkpoint has no held-out episode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    model, cfg, ck = foretac.load_checkpoint(ckpt)
    files = [Path(f) for f in ck["extra"].get("val_files", []) if Path(f).is_file()]
    if not files or not cfg.model.uses_forecast:
        return None
    ds = train.make_dataset(files, cfg.model, data.Normalizer.from_state_dict(ck["normalizer"]))
    try:
        row = contact_transition(ds, cfg.model.tactile_history)
        batch = ds.get_batch([row])
        ep, t = (int(x[0]) for x in ds.locate(np.array([row])))
        with torch.no_grad():
            pred = model.forecast(batch)[0].numpy()  # [O, F, 7, 4]
        current = batch["tactile"][0, -1].numpy()  # [F, 7, 4]
        truth = batch["tactile_future"][0].numpy()  # [O, F, 7, 4]
        name = ds.files[ep].name
    finally:
        ds.close()
    d_true, d_pred = truth - current[None], pred - current[None]
    scale = float(max(np.abs(d_true).max(), np.abs(d_pred).max(), 1e-6))
    offsets = cfg.model.forecast_offsets
    fig, axes = plt.subplots(4, len(offsets), figsize=(1.5 * len(offsets) + 1, 6.2), squeeze=False)
    for r, (pad, kind, arr) in enumerate([(0, "measured", d_true), (0, "predicted", d_pred),
                                          (1, "measured", d_true), (1, "predicted", d_pred)]):
        for c, o in enumerate(offsets):
            ax = axes[r, c]
            im = ax.imshow(arr[c, pad], cmap="coolwarm", vmin=-scale, vmax=scale)
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(f"t+{o} ({1000 * o / 60:.0f} ms)", fontsize=8)
            if c == 0:
                ax.set_ylabel(f"{'left' if pad == 0 else 'right'}\n{kind}", fontsize=8)
    fig.colorbar(im, ax=axes, shrink=0.6, label="ΔT (normalized pressure)")
    fig.suptitle(f"{name}, step {t}: predicted vs measured pad change", fontsize=9)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)
    mae = float(np.abs(pred - truth).mean())
    return {"episode": name, "step": t, "mae": mae, "per_horizon": np.abs(pred - truth).mean(axis=(1, 2, 3)).tolist()}


def write_report(report: dict, folder: Path) -> None:
    """Every file of the report into `folder` (see the module docstring)."""
    folder = output_dir(folder, "bench report")
    atomic_write_text(folder / "table1.md", table_md(report, TABLE1, PAPER_TABLE1, "Table I in simulation: ForeTac-VLA and the baselines"))
    atomic_write_text(folder / "table2.md", table_md(report, TABLE2, PAPER_TABLE2, "Table II in simulation: the ablation"))
    atomic_write_text(folder / "robustness.md", robustness_md(report))
    plot_robustness(report, folder / "robustness.png")
    atomic_write_text(folder / "failures.md", failures_md(report))
    fm = forecast_mae(report)
    first = next((e for e in report["runs"].values() if e["variant"] == "foretac"), None)
    if first is not None:
        fm["figure"] = plot_forecast(Path(first["eval"]["normal"]["ckpt"]), folder / "forecast.png")
    atomic_write_text(folder / "forecast_mae.json", json.dumps(fm, indent=2))
    atomic_write_text(folder / "bench.json", json.dumps(report, indent=2))
    for name in ("table1.md", "table2.md"):
        print((folder / name).read_text())
    print(f"bench report: {folder}")
