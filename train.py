"""Training of ForeTac-VLA policies: what `cli.py train` runs. The model is in foretac.py, the data in data.py.

- `make_dataset(files, model_cfg)`: the one place that builds a dataset for a model (its chunk
  horizon, tactile history, forecast offsets, delta actions and their statistics); training,
  validation, the held-out forecast MAE and the speed benchmark all read through it.
- `train(...)`: AdamW, linear warmup + cosine decay (`lr_at`), gradient clipping, the curriculum
  switch at `model.curriculum_switch` of the steps (the model reads `progress = step / steps`),
  optional weight averaging (`WeightAverage`, `train.ema_decay`: the average is what validation, the
  checkpoints' "model" and rollouts use), JSONL log, validation loss + forecast MAE (`validate`),
  atomic checkpoints (`last.pt`, `best.pt`, and with `train.keep_every` the rollout weights of every
  keep_every-th step, `snapshot_path`, for `cli.py select`),
  exact resume, NaN stop, and DistributedDataParallel when launched by torchrun (gloo on CPU, nccl
  on GPU).
- Every optimizer step reseeds its flow-time and noise draws from (seed, rank, step) (`step_seed`),
  so a resumed run draws exactly what an uninterrupted one would.

Shape comments use the axis letters of the glossary at the top of foretac.py.
"""
from __future__ import annotations

import json
import math
import os
import re
import signal
import threading
import time
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

import data
import foretac
from common import UserError, append_jsonl, atomic_write_text, output_dir, read_json_or_none
from config import Config, ModelConfig, TrainConfig, config_diff
from foretac import PolicyModule


def make_dataset(files: Sequence[str | os.PathLike], model_cfg: ModelConfig, normalizer: data.Normalizer | None = None,
                 cache_dir: str | os.PathLike | None = None) -> data.EpisodeDataset:
    """The dataset of `files` as `model_cfg` reads it: its horizon, tactile history and forecast offsets;
    with `delta_actions` the first `model_cfg.delta_dims` action dims of every chunk relative to the state
    (in `model_cfg.action_frame`). Without `normalizer`, the statistics of `files` themselves (of such
    chunks with delta actions)."""
    delta_dims, frame = model_cfg.delta_dims, model_cfg.action_frame
    if normalizer is None:
        normalizer = (data.delta_chunk_stats(files, model_cfg.horizon, delta_dims, model_cfg.action_norm == "step",
                                             frame=frame, gripper_ref=model_cfg.gripper_ref)
                      if delta_dims else data.Normalizer.from_episodes(files))
    return data.EpisodeDataset(files, normalizer, model_cfg.horizon, model_cfg.tactile_history,
                               model_cfg.forecast_offsets, cache_dir=cache_dir, delta_dims=delta_dims,
                               action_frame=frame, gripper_ref=model_cfg.gripper_ref)


def only_tasks(meta: dict, tasks: Sequence[str]) -> dict:
    """The metadata `meta` with only the episodes of `tasks` (all of them when empty). The split is
    stratified per task with one generator each, so a task's train/validation episodes are the same
    with or without the others."""
    if not tasks:
        return meta
    have = sorted({e["task"] for e in meta["episodes"]})
    missing = [t for t in tasks if t not in have]
    if missing:
        raise UserError(f"train.tasks names '{missing[0]}', but '{meta['folder']}' holds episodes of "
                        f"{', '.join(have)} only; choose among those or collect it.")
    return {**meta, "episodes": [e for e in meta["episodes"] if e["task"] in tasks]}


def lr_at(step: int, cfg: TrainConfig) -> float:
    """Linear warmup over `warmup_steps` (at most a tenth of the run, so that a short run is not all
    warmup), then cosine decay from lr to min_lr_ratio·lr at `steps`."""
    warmup = max(1, min(cfg.warmup_steps, cfg.steps // 10))
    if step < warmup:
        return cfg.lr * (step + 1) / warmup
    frac = (step - warmup) / max(1, cfg.steps - warmup)
    return cfg.lr * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * min(1.0, frac))))


def to_device(batch: dict, device: torch.device) -> dict:
    """Move the tensors of a batch to `device`; other entries (the instructions) stay as they are."""
    return {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}


def native_bf16(device: torch.device) -> bool:
    """Whether `device` multiplies bfloat16 natively: a CUDA GPU that supports it, or a CPU with AVX512-BF16
    or AMX instructions. Elsewhere (an AVX2-only CPU) bf16 products are emulated, several times slower than fp32."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported(including_emulation=False)
    if device.type == "cpu":
        probes = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")  # torch.cpu's instruction probes
        return any(getattr(torch.cpu, name, lambda: False)() for name in probes)
    return False


def resolve_precision(precision: str, device: torch.device) -> str:
    """`TrainConfig.precision` -> the precision the step runs in: 'auto' is bf16 where `native_bf16`, else fp32."""
    if precision == "auto":
        return "bf16" if native_bf16(device) else "fp32"
    return precision


def recorded_precision(ck: dict) -> str:
    """The precision a checkpoint's run ran in: recorded since `auto` exists, else its config's fp32 or bf16."""
    return ck["extra"].get("precision") or foretac.checkpoint_config(ck).train.precision


def check_same_precision(ck: dict, cfg: Config, device: torch.device, path: str | Path) -> None:
    """A run continues (or is reused) only in the precision it ran in, whatever `train.precision` literally
    says: `auto` on another machine may resolve otherwise, and one run must not mix fp32 and bf16 steps."""
    was, now = recorded_precision(ck), resolve_precision(cfg.train.precision, device)
    if was != now:
        raise UserError(f"cannot continue '{path}': it was trained in {was} and train.precision="
                        f"{cfg.train.precision} runs in {now} on this {device.type}; set train.precision={was} "
                        f"where that is native, or start a new --out folder.")


def autocast(device: torch.device, precision: str) -> torch.autocast:
    """The training step's precision (`TrainConfig.precision`): bf16 runs the matrix products of the forward
    pass, and so of its backward, in bfloat16; the weights and their gradients stay fp32."""
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16")


def trainable_parameters(model: PolicyModule) -> list[torch.nn.Parameter]:
    """The parameters the optimizer updates (a LoRA run freezes the backbone)."""
    return [p for p in model.parameters() if p.requires_grad]


def make_optimizer(model: PolicyModule, cfg: TrainConfig) -> torch.optim.Optimizer:
    """AdamW with weight decay on matrices only, betas (0.9, 0.95)."""
    params = trainable_parameters(model)
    decay = [p for p in params if p.dim() >= 2]
    no_decay = [p for p in params if p.dim() < 2]  # norms, biases, embeddings' offsets
    # The fused kernel updates all ~230 tensors in one pass: 2.7 ms instead of 13.5 ms per step on 2 CPU
    # cores (7 % of a training step); same update rule, and its state_dict is the standard one.
    fused = all(p.device.type in ("cpu", "cuda") for p in decay + no_decay)
    return torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                              {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr, betas=(0.9, 0.95),
                             fused=fused or None)


class WeightAverage:
    """Exponential moving average of a model's weights (Polyak averaging; diffusion_policy's EMAModel and
    openpi's `ema_decay` do the same): after optimizer step n, w̄ ← d·w̄ + (1 − d)·w with
    d = min(decay, (1 + n)/(10 + n)), so the average forgets its random start within the first steps.
    Buffers are copied as they are. `model` is what validation, best.pt and rollouts use."""

    def __init__(self, model: torch.nn.Module, decay: float):
        import copy
        self.decay = decay
        self.model = copy.deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self._avg = list(self.model.parameters())  # listed once: update() runs every training step
        self._avg_buffers = list(self.model.buffers())

    def rate(self, n: int) -> float:
        """The decay d applied after optimizer step n (1-based)."""
        return min(self.decay, (1 + n) / (10 + n))

    @torch.no_grad()
    def update(self, model: torch.nn.Module, n: int) -> None:
        torch._foreach_lerp_(self._avg, [p.detach() for p in model.parameters()], 1.0 - self.rate(n))
        for b_avg, b in zip(self._avg_buffers, model.buffers()):
            b_avg.copy_(b)


# settings a --resume may change: keep_every changes no weight, and train.precision's literal may change
# (bf16 <-> auto) where what it resolves to does not (`check_same_precision`)
RESUME_MAY_CHANGE = ("train.keep_every", "train.precision")


def settings_changed(ck: dict, cfg: Config) -> list[str]:
    """The model and training settings in which `cfg` differs from checkpoint `ck`'s run, less those a
    resume may change (`RESUME_MAY_CHANGE`); empty when the run may go on under `cfg`."""
    diff = config_diff(foretac.checkpoint_config(ck), cfg, ("model", "train"))
    return [k for k in diff if k not in RESUME_MAY_CHANGE]


def snapshot_path(out: str | Path, step: int) -> Path:
    """Where `train.keep_every` keeps the rollout weights of `step`: out/step_NNNNNN.pt."""
    return Path(out) / f"step_{step:06d}.pt"


def snapshot_steps(out: str | Path) -> list[int]:
    """The steps whose snapshots `out` holds (files named exactly as `snapshot_path` names them), ascending."""
    found = (re.fullmatch(r"step_([0-9]+)\.pt", p.name) for p in Path(out).glob("step_*.pt"))
    return sorted(int(m[1]) for m in found if m and m[0] == snapshot_path(out, int(m[1])).name)


def step_seed(seed: int, rank: int, step: int) -> int:
    """Seed of the flow-time and noise draws of one optimizer step on one rank.

    Reseeding every step from (seed, rank, step) makes a resumed run draw exactly what an
    uninterrupted one would, on any device and for every DDP rank, without saving generator state.
    """
    return int(np.random.SeedSequence([seed, rank, step]).generate_state(1, dtype=np.uint64)[0] >> 1)


class _Dist:
    """torchrun's environment -> rank / world size; a single process otherwise."""

    def __init__(self, device: torch.device):
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.enabled = self.world > 1
        if self.enabled and not torch.distributed.is_initialized():
            backend = "nccl" if device.type == "cuda" else "gloo"
            torch.distributed.init_process_group(backend)
        self.main = self.rank == 0

    def mean(self, x: float) -> float:
        if not self.enabled:
            return x
        t = torch.tensor([x], dtype=torch.float64)
        torch.distributed.all_reduce(t)
        return float(t) / self.world

    def barrier(self) -> None:
        if self.enabled:
            torch.distributed.barrier()

    def all_finite(self, x: torch.Tensor) -> bool:
        """True when `x` is finite on every rank (so that all ranks stop together, none hangs)."""
        ok = torch.isfinite(x.detach()).all().to(torch.float64).reshape(1).cpu()
        if self.enabled:
            torch.distributed.all_reduce(ok, op=torch.distributed.ReduceOp.MIN)
        return bool(ok.item())

    def check_in_sync(self, model: torch.nn.Module) -> None:
        """After training, every rank must hold the same weights; a difference is a bug, not a user error."""
        if not self.enabled:
            return
        with torch.no_grad():
            s = torch.stack([p.double().sum() for p in model.parameters()]).sum().reshape(1).cpu()
        lo, hi = s.clone(), s.clone()
        torch.distributed.all_reduce(lo, op=torch.distributed.ReduceOp.MIN)
        torch.distributed.all_reduce(hi, op=torch.distributed.ReduceOp.MAX)
        if not torch.equal(lo, hi):
            raise RuntimeError(f"DDP ranks hold different weights after training ({lo.item()} vs {hi.item()})")

    def close(self) -> None:
        """Leave the process group together, so that no rank tears gloo down while its peer still uses it
        (see also cli.py's exit under torchrun)."""
        if self.enabled and torch.distributed.is_initialized():
            torch.distributed.barrier()
            torch.distributed.destroy_process_group()


@torch.no_grad()
def validate(model: PolicyModule, ds: data.EpisodeDataset, cfg: Config, device: torch.device) -> dict:
    """Validation loss and forecast MAE on fixed batches (the same rows and noise every time).

    Always as at inference (progress 1.0: future tokens from the forecaster), so that losses before
    and after the curriculum switch compare and `best.pt` is chosen by what a rollout will see.
    """
    model.eval()
    rng = np.random.default_rng(12345)
    g = torch.Generator(device=device).manual_seed(12345)
    sums: dict[str, float] = {}
    n = min(cfg.train.val_batches, max(1, len(ds) // cfg.train.batch_size))
    for _ in range(n):
        idx = rng.choice(len(ds), size=min(cfg.train.batch_size, len(ds)), replace=False)
        _, m = model.loss(to_device(ds.get_batch(idx), device), 1.0, generator=g)
        for k, v in m.items():
            sums[k] = sums.get(k, 0.0) + v / n
    model.train()
    return {f"val_{k}": v for k, v in sums.items() if k in ("loss", "action_loss", "forecast_loss", "forecast_mae")}


def episode_seeds(meta: dict) -> list[int]:
    """The seeds of every episode in a data folder's metadata: a checkpoint's `data_seeds`."""
    return sorted({int(e["seed"]) for e in meta["episodes"]})


def check_same_episodes(ck: dict, meta: dict, run: str | Path, data_dir: str | Path) -> None:
    """A run continues or is reused only on the episodes it was trained on (its checkpoint's `data_seeds`,
    the seeds of every episode of its data); a checkpoint from before they were stored is not checked."""
    had = ck["extra"].get("data_seeds")
    if had is not None and sorted(had) != episode_seeds(meta):
        raise UserError(f"'{run}' was trained on other episodes than those in '{data_dir}'; pass the data folder it "
                        f"was trained on, or a new --out folder.")


def train_or_reuse(data_dir: str | Path, run: Path, cfg: Config, progress: bool, kind: str = "with other settings",
                   hint: str = "pass another --out, or the same settings to resume.") -> tuple[dict, bool]:
    """Train `run` (resuming an interrupted one); a finished run with the same config is reused as it is,
    one with another config is refused rather than mixed ("'run' holds a run `kind` (the keys); `hint`").
    -> (its summary, whether it was reused)."""
    last = run / "last.pt"
    if last.exists():
        ck = foretac.read_checkpoint(last)
        diff = settings_changed(ck, cfg)
        if diff:
            raise UserError(f"'{run}' holds a run {kind} ({', '.join(diff)}); {hint}")
        check_same_episodes(ck, only_tasks(data.read_metadata(data_dir), cfg.train.tasks), run, data_dir)
        summary = read_json_or_none(run / "summary.json")  # None: the run finishes again and rewrites it
        if ck["step"] >= cfg.train.steps and summary is not None:
            check_same_precision(ck, cfg, foretac.resolve_device(cfg.device), run)  # a resume checks it itself
            return summary, True
    return train(data_dir, run, cfg, resume=last.exists(), progress=progress), False


def train(data_dir: str | Path, out_dir: str | Path, cfg: Config, resume: bool = False, stop_at: int | None = None,
          progress: bool = True) -> dict:
    """Train `cfg.model.variant` on the episodes in `data_dir`; checkpoints and logs go to `out_dir`.

    `stop_at` ends the run early at that step (with a checkpoint), as an interruption would; `resume`
    continues from `out_dir/last.pt` and gives the same weights as an uninterrupted run on CPU.
    Ctrl-C finishes the running step, saves `last.pt` and stops. -> summary dict.
    """
    from tqdm import tqdm

    device = foretac.resolve_device(cfg.device)
    tc, m = cfg.train, cfg.model
    precision = resolve_precision(tc.precision, device)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out '{out}' is a file; pass a folder for the run's checkpoints and log.")
    last_path = out / "last.pt"
    log_path = out / "log.jsonl"

    meta = data.read_metadata(data_dir)
    data.check_metadata(meta, image_size=m.image_size, n_cams=m.n_cams, state_dim=m.state_dim, action_dim=m.action_dim)
    if m.delta_gripper and m.delta_gripper_ref == "command" and not (meta.get("sim_config") or {}).get("grip_command_state"):
        raise UserError(f"model.delta_gripper_ref=command takes the gripper relative to the command in the state, but "
                        f"dataset '{data_dir}' was not collected with it; collect with --sim-set grip_command_state=true "
                        f"or set model.delta_gripper_ref=closure.")
    meta = only_tasks(meta, tc.tasks)
    train_files, val_files = data.split_episodes(meta, tc.val_fraction, tc.seed)

    ck, normalizer = None, None  # without a checkpoint, make_dataset computes the statistics of train_files
    if resume:
        if not last_path.is_file():
            raise UserError(f"--resume was given but '{last_path}' does not exist; drop --resume to start a new run.")
        ck = foretac.read_checkpoint(last_path)
        diff = settings_changed(ck, cfg)
        if diff:
            raise UserError(f"cannot resume '{last_path}': its config differs in {', '.join(diff)}; "
                            f"use the same config and --set values, or a new --out folder.")
        check_same_episodes(ck, meta, out, data_dir)
        normalizer = data.Normalizer.from_state_dict(ck["normalizer"])
    else:
        if last_path.exists() or snapshot_steps(out):
            raise UserError(f"'{out}' already holds a run; pass --resume to continue it or choose a new --out folder.")
        if m.lora_rank > 0 and not tc.init:
            raise UserError("model.lora_rank > 0 freezes the backbone, so it needs train.init (--init CKPT) to start "
                            "from trained weights; set --init or use model.lora_rank=0 for full training.")

    dist = _Dist(device)
    if dist.mean(float(precision == "bf16")) not in (0.0, 1.0):  # every rank raises, none waits at a barrier
        raise UserError(f"train.precision={tc.precision} resolves to bf16 on some ranks and fp32 on others; "
                        f"set train.precision=fp32 or bf16 explicitly.")
    if ck is not None:
        check_same_precision(ck, cfg, device, last_path)
    if dist.enabled and device.type == "cuda":
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(device)
    if dist.enabled and not dist.main:
        dist.barrier()  # rank 0 builds the dataset caches first; two ranks building one cache would race
    train_ds = make_dataset(train_files, m, normalizer)
    normalizer = train_ds.normalizer
    val_ds = make_dataset(val_files, m, normalizer) if val_files else None
    if dist.enabled and dist.main:
        dist.barrier()

    if dist.main and tc.precision == "auto":
        print(f"train.precision=auto: {precision} (this {device.type} "
              f"{'multiplies bf16 natively' if precision == 'bf16' else 'has no native bf16 products'})")
    torch.manual_seed(tc.seed)  # parameter initialization
    model = foretac.build_model(cfg)
    if tc.init and ck is None:
        loaded, fresh = model.load_init(foretac.read_checkpoint(tc.init)["model"])
        if dist.main:
            print(f"initialized {len(loaded)} tensors from {tc.init}; {len(fresh)} start fresh (new modules, LoRA adapters)")
    model.to(device)
    opt = make_optimizer(model, tc)
    trainable = trainable_parameters(model)
    gen = torch.Generator(device=device)  # flow time + noise draws, reseeded every step (step_seed)
    step, best = 0, float("inf")
    ema = WeightAverage(model, tc.ema_decay) if tc.ema_decay > 0 else None
    if ck is not None:
        model.load_state_dict(ck.get("train_model", ck["model"]))
        opt.load_state_dict(ck["optimizer"])
        step, best = ck["step"], ck["extra"].get("best_val", float("inf"))
        if ema is not None:
            ema.model.load_state_dict(ck["model"])
    rollout_model = model if ema is None else ema.model  # the weights validation, best.pt and rollouts use
    ddp = torch.nn.parallel.DistributedDataParallel(model) if dist.enabled else model
    norm_state = normalizer.state_dict()
    data_seeds = episode_seeds(meta)

    def saved_extra() -> dict:
        return {"best_val": best, "variant": m.variant, "data": str(data_dir), "data_seeds": data_seeds,
                "sim_config": json.dumps(meta.get("sim_config")), "condition": str(meta.get("condition")),
                "expert": meta["expert"], "precision": precision,
                "train_files": [str(f) for f in train_files], "val_files": [str(f) for f in val_files]}

    def save(path: Path, at: int) -> None:
        foretac.save_checkpoint(path, rollout_model, cfg, norm_state, at, opt.state_dict(), saved_extra(),
                                train_model=None if ema is None else model)

    sampler = data.BatchSampler(len(train_ds), tc.batch_size, tc.seed, dist.rank, dist.world)
    batches = sampler.iter_from(step)
    end = min(tc.steps, stop_at) if stop_at is not None else tc.steps
    if dist.main:
        output_dir(out, "training run")  # the log's first line may come before the first checkpoint
    t_start, samples, last_metrics, val = time.perf_counter(), 0, {}, {}
    bar = tqdm(total=end, initial=step, desc=f"train {m.variant}", unit="step", disable=not (progress and dist.main))
    interrupted = []  # Ctrl-C is honoured at a step boundary, so the saved step is a whole one
    old_handler = None
    if threading.current_thread() is threading.main_thread():
        old_handler = signal.signal(signal.SIGINT, lambda *_: interrupted.append(True))
    model.train()
    try:
        while step < end and not interrupted:
            frac = step / tc.steps
            for group in opt.param_groups:
                group["lr"] = lr_at(step, tc)
            gen.manual_seed(step_seed(tc.seed, dist.rank, step))
            t0 = time.perf_counter()
            batch = to_device(train_ds.get_batch(next(batches)), device)
            t_data = time.perf_counter() - t0
            with autocast(device, precision):
                loss, metrics = ddp(batch, frac, gen)  # == model.loss(...); through DDP when distributed
            if not dist.all_finite(loss):
                raise UserError(f"the loss became {loss.item()} at step {step}; the last good checkpoint "
                                f"'{last_path}' is kept; lower train.lr or check the data.")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            gnorm = torch.nn.utils.clip_grad_norm_(trainable, tc.grad_clip)
            if not torch.isfinite(gnorm):  # gradients are all-reduced, so every rank sees the same norm
                raise UserError(f"the gradients became {float(gnorm)} at step {step}; the last good checkpoint "
                                f"'{last_path}' is kept; lower train.lr or check the data.")
            opt.step()
            step += 1
            if ema is not None:
                ema.update(model, step)
            samples += len(batch["instruction"]) * dist.world
            dt = time.perf_counter() - t_start
            last_metrics = {**metrics, "grad_norm": float(gnorm), "lr": lr_at(step - 1, tc), "data_s": t_data}
            if step % tc.log_every == 0 or step == end:
                rec = {"step": step, **{k: round(v, 6) for k, v in last_metrics.items()},
                       "samples_per_s": round(samples / dt, 1), "wall_s": round(dt, 1)}
                if dist.main:
                    append_jsonl(log_path, rec)
                bar.set_postfix(loss=f"{metrics['loss']:.3f}", act=f"{metrics['action_loss']:.3f}",
                                fc=f"{metrics['forecast_loss']:.4f}", sps=f"{samples / dt:.0f}")
            if val_ds is not None and (step % tc.val_every == 0 or step == end):
                val = {k: dist.mean(v) for k, v in validate(rollout_model, val_ds, cfg, device).items()}
                if dist.main:
                    append_jsonl(log_path, {"step": step, **{k: round(v, 6) for k, v in val.items()}})
                    if val["val_loss"] < best:
                        best = val["val_loss"]
                        save(out / "best.pt", step)
            if dist.main and (step % tc.ckpt_every == 0 or step == end):
                save(last_path, step)
            if dist.main and tc.keep_every and (step % tc.keep_every == 0 or step == tc.steps):
                foretac.save_checkpoint(snapshot_path(out, step), rollout_model, cfg, norm_state, step, None,
                                        {**saved_extra(), "snapshot": True})
            bar.update(1)
        if interrupted:
            if dist.main:
                save(last_path, step)
                print(f"\ninterrupted at step {step}; saved {last_path}; rerun with --resume to continue.")
            raise KeyboardInterrupt
    finally:
        if old_handler is not None:
            signal.signal(signal.SIGINT, old_handler)
        bar.close()
        train_ds.close()
        if val_ds is not None:
            val_ds.close()
    dist.check_in_sync(model)
    wall = time.perf_counter() - t_start
    summary = {"variant": m.variant, "step": step, "steps": tc.steps, "wall_s": round(wall, 1),
               "precision": precision, "world_size": dist.world, "global_batch": tc.batch_size * dist.world,
               "samples_per_s": round(samples / max(wall, 1e-9), 1), "train_episodes": len(train_files),
               "val_episodes": len(val_files), **{k: round(v, 6) for k, v in last_metrics.items()},
               **{k: round(v, 6) for k, v in val.items()}, "last": str(last_path),
               "best": str(out / "best.pt") if (out / "best.pt").exists() else None}
    if dist.main:
        atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))
    dist.close()
    return summary
