"""The multi-stage jobs built from collect.py, train.py and evaluate.py: what `cli.py demo` and
`speed` run (the paper's evaluation, `cli.py bench`, is bench.py).

- `demo_checkpoint(...)`: evaluate the shipped checkpoint and record GIFs (`cli.py demo`).
- `demo(...)`: collect -> train -> collect with that policy driving -> train -> eval on the small
  built-in setting `DEMO`; every stage resumes
  (`cli.py demo --from-scratch`, and `demo` when no checkpoint is shipped).
- `speed(...)`: training throughput with and without the data pipeline, `sample_actions` latency,
  simulator steps/s and peak memory.
"""
from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path
from typing import Callable, Sequence

import torch

import collect
import data
import evaluate
import foretac
import sim
import synthetic
import train
from common import JOINTS, TASKS, output_dir, to_dict
from config import Config, load_config


# =============================================================================================
# the one-command demo
# =============================================================================================
DEMO = {  # a setting small enough for a few CPU minutes that still runs every stage; README, `demo`
    "tasks": TASKS,
    "episodes": 10,  # demonstrations per task, as recorded
    # ... and as many again in which the teacher's own actions are displaced in bursts over a quarter of the
    # steps (`collect --perturb`; the episodes record the teacher's answers): recoveries in contact, with no
    # policy to train first. Same 80 episodes and 3,000 steps: 35.0 % against 17.5 % over 160 evaluation
    # episodes on training seeds 0-1 (results/README.md, 2026-12-23 (evening))
    "perturbed": 10,
    "perturb": 0.25,
    "expert": "tactile",  # the teacher: decides only from what the policy observes (collect.py)
    # 6,000 optimizer steps at batch 16: the samples of 3,000 at the default 32 in twice the updates, for 1.24x
    # the training time (bf16): 47.9 % against 36.7 % over 240 evaluation episodes on training seeds 0-2,
    # as much as 6,000 steps at batch 32 (45.8 %) in 0.65x their time (results/README.md, 2026-12-24 (later))
    "steps": 6000,
    # DAgger's round (Ross et al. 2011): the policy trained on the above drives bursts over a quarter of the
    # steps of this many more episodes a task while the teacher labels every step (`collect --policy`); a
    # second policy is then trained from scratch on all 30 a task and evaluated (0: no round). Its own
    # mistakes mended: 56.2 % against 47.9 % over 240 evaluation episodes on training seeds 0-2, pegs 18/60
    # against 6/60, chips 36/60 against 15/60, for a second training (results/README.md, 2026-12-24 (night))
    "onpolicy": 10,
    "onpolicy_share": 0.25,
    "trials": 10,  # evaluation rollouts per task
    "variant": "foretac",
    # Objects and start poses at their nominal places (the hidden variables still change every episode):
    # finding objects offset by the full task's 2-4 cm from 64-pixel images takes more demonstrations.
    # The gripper's exponential spring and its command in the state are the paper-size recipe's cell
    # (results/README.md, 2026-12-21 (afternoon)): a light chip's hold-to-break window is wider in command.
    "sim": {"pose_scale": 0.0, "grip_spring_scale": 0.004, "grip_command_state": True},
    # the 8-dim state that the command adds; bf16 autocast where the CPU multiplies bf16 natively (1.29x
    # faster on a 2-core AMD EPYC with AVX512-BF16), fp32 elsewhere (bf16 was 9x slower on an AVX2-only one)
    "overrides": ("model.state_dim=8", "train.precision=auto", "train.batch_size=16"),
    "workers": None,  # evaluation episodes at a time (None: evaluate.auto_workers, 2 on a 2-core CPU)
}


ONPOLICY_ATTEMPTS = 10  # attempts per on-policy episode (collect's max_attempts_factor): a burst the teacher
#   cannot mend costs the attempt, not the demo (as bench.onpolicy_round)


SHIPPED = Path(__file__).resolve().with_name("checkpoints") / "foretac.pt"  # `cli.py demo` starts from it
SHIPPED_TRIALS = 3  # rollouts per task of the shipped checkpoint in `demo`


def demo_checkpoint(out_dir: str | Path, ckpt: str | Path = SHIPPED, trials: int = SHIPPED_TRIALS,
                    device: str = "auto", progress: bool = True) -> dict:
    """Evaluate a trained checkpoint (by default the shipped one) on every task and record each episode
    as a GIF: what `cli.py demo` does when `checkpoints/foretac.pt` is there. -> the evaluation results."""
    out = output_dir(out_dir, "demo")
    t0 = time.perf_counter()
    print(f"evaluating {ckpt} on {trials} closed-loop trials per task, recording GIFs -> {out / 'gifs'}")
    res = evaluate.evaluate(ckpt, TASKS, trials, out / "eval", record_dir=out / "gifs", device=device, progress=progress)
    print(evaluate.results_table([res]))
    print(f"done in {time.perf_counter() - t0:.0f} s. GIFs: {out / 'gifs'}  results: {out / 'eval' / 'results.json'}\n"
          f"`python cli.py demo --from-scratch` collects, trains and evaluates a model of your own.")
    return res


def demo(out_dir: str | Path, device: str = "auto", settings: dict | None = None, progress: bool = True) -> dict:
    """collect -> train -> (on-policy round: collect with that policy driving, train again) -> eval on a
    small built-in setting (`DEMO`, updated by `settings`); every stage resumes if rerun. -> the
    evaluation results of the last training."""
    s = {**DEMO, **(settings or {})}
    s["overrides"] = (*DEMO["overrides"], *(settings or {}).get("overrides", ()))  # later ones win
    out = output_dir(out_dir, "demo")
    t0 = time.perf_counter()
    sim_config = s.get("sim") or None
    n_stages = 5 if s["onpolicy"] else 3  # collect, (train, collect driven by it,) train, evaluate
    print(f"[1/{n_stages}] collecting {s['episodes']} {s['expert']} demonstrations per task for {', '.join(s['tasks'])} "
          f"-> {out / 'demos'}" + (f", and {s['perturbed']} more with the teacher perturbed in {s['perturb']:.0%} of "
                                   f"the steps -> {out / 'perturbed'}" if s["perturbed"] else ""))
    sources, counts = [out / "demos"], [s["episodes"]]
    if s["perturbed"]:  # before collecting anything: a folder merged for another setting is refused
        sources, counts = [*sources, out / "perturbed"], [*counts, s["perturbed"]]
        data.check_merged(out / "data", sources, counts)
    if s["onpolicy"]:
        data.check_merged(out / "data_onpolicy", [*sources, out / "onpolicy"], [*counts, s["onpolicy"]])
    collect.collect(s["tasks"], s["episodes"], out / "demos", workers=2, seed=0, progress=progress,
                    sim_config=sim_config, expert=s["expert"])
    data_dir = out / "demos"
    if s["perturbed"]:
        collect.collect(s["tasks"], s["perturbed"], out / "perturbed", workers=2, seed=1, progress=progress,
                        sim_config=sim_config, expert=s["expert"], perturb=s["perturb"])
        data_dir = out / "data"
        data.merge_once(sources, data_dir, counts, sim_defaults=to_dict(sim.SimConfig()))
    cfg = load_config(Path(__file__).with_name("configs") / "default.yaml",
                      [f"model.variant={s['variant']}", f"train.steps={s['steps']}", f"device={device}",
                       *s["overrides"]])
    run = out / s["variant"]
    if s["onpolicy"]:  # DAgger's round: the first policy drives bursts, the teacher labels every step
        driver = out / "driver"
        print(f"[2/{n_stages}] training the first {s['variant']} policy for {s['steps']} steps -> {driver}")
        _train_once(data_dir, driver, cfg, progress)
        print(f"[3/{n_stages}] collecting {s['onpolicy']} episodes per task with it driving {s['onpolicy_share']:.0%} "
              f"of the steps in bursts, labelled by the teacher -> {out / 'onpolicy'}")
        collect.collect(s["tasks"], s["onpolicy"], out / "onpolicy", workers=2, seed=2, progress=progress,
                        sim_config=sim_config, expert=s["expert"], policy=driver / "last.pt",
                        policy_share=s["onpolicy_share"], max_attempts_factor=ONPOLICY_ATTEMPTS)
        sources, counts = [*sources, out / "onpolicy"], [*counts, s["onpolicy"]]
        data_dir = out / "data_onpolicy"
        data.merge_once(sources, data_dir, counts, sim_defaults=to_dict(sim.SimConfig()))
    print(f"[{n_stages - 1}/{n_stages}] training {s['variant']} for {s['steps']} steps"
          + (" from scratch on all of it" if s["onpolicy"] else "") + f" -> {run}")
    _train_once(data_dir, run, cfg, progress)
    last = run / "last.pt"
    print(f"[{n_stages}/{n_stages}] evaluating {s['trials']} closed-loop trials per task -> {run / 'eval_normal'}")
    res = evaluate.evaluate(last, s["tasks"], s["trials"], run / "eval_normal", device=device, progress=progress,
                            workers=s["workers"])
    print(evaluate.results_table([res]))
    print(f"done in {time.perf_counter() - t0:.0f} s. data: {data_dir}  checkpoint: {last}  "
          f"results: {run / 'eval_normal' / 'results.json'}")
    return res


def _train_once(data_dir: Path, run: Path, cfg: Config, progress: bool) -> None:
    """`train.train_or_reuse`: a run folder of other training settings (e.g. another --steps) is refused."""
    train.train_or_reuse(data_dir, run, cfg, progress, kind="of another demo setting",
                         hint=f"pass another --out, or delete '{run}'.")


def _peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux reports KiB


# =============================================================================================
# speed benchmark
# =============================================================================================
def speed(config: str | Path, device: str = "auto", steps: int = 30, latency_calls: int = 100,
          sim_steps: int = 600, data_dir: str | Path | None = None, overrides: Sequence[str] = ()) -> dict:
    """Training samples/s on synthetic batches (model only) and through the data pipeline of `data_dir`
    (default: a synthetic dataset of 8 episodes × 300 steps), `sample_actions` latency, simulator
    steps/s against the raw PyBullet bound, and peak memory -> one JSON-able dict."""
    cfg = load_config(config, overrides)
    dev = foretac.resolve_device(device if device != "auto" else cfg.device)
    m, tc = cfg.model, cfg.train
    B = tc.batch_size
    torch.manual_seed(0)
    model = foretac.build_model(cfg).to(dev).train()
    opt = train.make_optimizer(model, tc)
    params = train.trainable_parameters(model)
    gen = torch.Generator(device=dev).manual_seed(0)

    precision = train.resolve_precision(tc.precision, dev)

    def step(batch: dict, precision: str = precision) -> None:
        with train.autocast(dev, precision):
            loss, _ = model.loss(batch, 0.9, generator=gen)  # past the switch: the full forecast path runs
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, tc.grad_clip)
        opt.step()

    def timed(fn: Callable[[], None], n: int) -> list[float]:
        out = []
        for _ in range(n):
            t0 = time.perf_counter()
            fn()
            if dev.type == "cuda":
                torch.cuda.synchronize()
            out.append(time.perf_counter() - t0)
        return out

    synth = train.to_device(synthetic.synthetic_batch(m, B), dev)
    timed(lambda: step(synth), 3)  # warm-up

    with tempfile.TemporaryDirectory() as tmp:
        if data_dir is None:
            data_dir = synthetic.make_dataset(Path(tmp) / "demos", episodes_per_task=8, steps=300,
                                              image_size=m.image_size, tasks=TASKS[:1],
                                              grip_command=m.state_dim > JOINTS + 1)
        ds = train.make_dataset(data.metadata_files(data.read_metadata(data_dir)), m, cache_dir=Path(tmp) / "cache")
        it = data.BatchSampler(len(ds), B, 0).iter_from(0)
        load = timed(lambda: ds.get_batch(next(it)), steps)
        # Model-only and pipeline steps alternate, so that a slow spell of a shared machine slows both
        # and their ratio stays meaningful.
        model_only, pipe, other = [], [], []
        other_precision = "bf16" if precision == "fp32" else "fp32"  # the alternative, for their ratio
        timed(lambda: step(synth, other_precision), 3)  # its warm-up
        for _ in range(steps):
            model_only += timed(lambda: step(synth), 1)
            pipe += timed(lambda: step(train.to_device(ds.get_batch(next(it)), dev)), 1)
            other += timed(lambda: step(synth, other_precision), 1)
        ds.close()

    model.eval()
    obs = {k: v[:1] for k, v in synth.items() if k in ("images", "state", "tactile")}
    obs["instruction"] = synth["instruction"][:1]
    g1 = torch.Generator(device=dev).manual_seed(0)
    with torch.inference_mode():
        timed(lambda: model.sample_actions(obs, generator=g1), 10)
        lat = sorted(timed(lambda: model.sample_actions(obs, generator=g1), latency_calls))

    med = statistics.median
    res = {
        "device": str(dev), "torch_threads": torch.get_num_threads(), "variant": m.variant, "batch_size": B,
        "params": model.num_params(),
        "train_precision": precision, "native_bf16": train.native_bf16(dev),
        "train_samples_per_s_model_only": round(B / med(model_only), 1),
        f"train_samples_per_s_model_only_{other_precision}": round(B / med(other), 1),
        # the fp32 step's time over the bf16 one's
        "bf16_speedup": round((med(model_only) / med(other)) ** (1 if precision == "fp32" else -1), 3),
        "train_samples_per_s_pipeline": round(B / med(pipe), 1),
        "pipeline_over_model_only": round(med(model_only) / med(pipe), 3),
        "data_loading_ms_per_batch": round(1000 * med(load), 2),
        "data_loading_fraction_of_step": round(med(load) / med(pipe), 3),
        "sample_actions_ms_median": round(1000 * med(lat), 2),
        "sample_actions_ms_p95": round(1000 * lat[int(0.95 * (len(lat) - 1))], 2),
        "sim": sim.benchmark(steps=sim_steps),
        "peak_rss_mb": round(_peak_rss_mb(), 1),
        "targets": {"train_samples_per_s": ">= 200", "pipeline_over_model_only": ">= 0.9",
                    "sample_actions_ms_median": "<= 16", "sim_render_over_raw": ">= 0.85"},
    }
    return res
