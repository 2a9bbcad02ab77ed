"""Training and closed-loop evaluation of ForeTac-VLA policies: what `cli.py train`, `eval`, `demo` and
`speed` run. The model is in foretac.py, the data in data.py, the simulator in sim.py.

- `train(...)`: AdamW, linear warmup + cosine decay, gradient clipping, the curriculum switch at
  `model.curriculum_switch` of the steps (the model reads `progress = step / steps`), JSONL log,
  validation loss + forecast MAE, atomic checkpoints (`last.pt`, `best.pt`), exact resume, NaN stop,
  and DistributedDataParallel when launched by torchrun (gloo on CPU, nccl on GPU).
- `Policy`: wraps a checkpoint for rollouts: keeps the K-frame tactile history, normalizes the state,
  queries the model every `replan` steps and executes its chunk in between.
- `evaluate(...)`: closed-loop rollouts in sim.py (or the real cell), a Table-I-like success table with
  95 % Wilson intervals, one JSONL line per episode as it goes (resumable), forecast MAE on the
  rollouts, optional GIFs.
"""
from __future__ import annotations

import json
import math
import os
import signal
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

import data
import foretac
from common import UserError, atomic_write_text
from foretac import Config, ForeTacVLA


# =============================================================================================
# training
# =============================================================================================
JOINTS = 6  # the first 6 action dims are joint targets (the 7th is the gripper), as in sim.py and robot.py


def lr_at(step: int, cfg: foretac.TrainConfig) -> float:
    """Linear warmup over `warmup_steps` (at most a tenth of the run, so that a short run is not all
    warmup), then cosine decay from lr to min_lr_ratio·lr at `steps`."""
    warmup = max(1, min(cfg.warmup_steps, cfg.steps // 10))
    if step < warmup:
        return cfg.lr * (step + 1) / warmup
    frac = (step - warmup) / max(1, cfg.steps - warmup)
    return cfg.lr * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * min(1.0, frac))))


def to_device(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}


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
        if self.enabled and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()


@torch.no_grad()
def validate(model: ForeTacVLA, ds: data.EpisodeDataset, cfg: Config, device: torch.device) -> dict:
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


def _trainable(model: ForeTacVLA) -> list[torch.nn.Parameter]:
    return [p for p in model.parameters() if p.requires_grad]


def _make_optimizer(model: ForeTacVLA, cfg: foretac.TrainConfig) -> torch.optim.Optimizer:
    decay = [p for p in _trainable(model) if p.dim() >= 2]
    no_decay = [p for p in _trainable(model) if p.dim() < 2]  # norms, biases, embeddings' offsets
    # The fused kernel updates all ~230 tensors in one pass: 2.7 ms instead of 13.5 ms per step on 2 CPU
    # cores (7 % of a training step); same update rule, and its state_dict is the standard one.
    fused = all(p.device.type in ("cpu", "cuda") for p in decay + no_decay)
    return torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                              {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr, betas=(0.9, 0.95),
                             fused=fused or None)


def load_optimizer_state(opt: torch.optim.Optimizer, state: dict) -> None:
    """`opt.load_state_dict(state)`, keeping this optimizer's choice of kernel: load_state_dict restores
    the saved groups' flags, so a run saved by the non-fused AdamW would otherwise resume without it."""
    opt.load_state_dict(state)
    for group in opt.param_groups:
        group["fused"] = opt.defaults.get("fused")


def step_seed(seed: int, rank: int, step: int) -> int:
    """Seed of the flow-time and noise draws of one optimizer step on one rank.

    Reseeding every step from (seed, rank, step) makes a resumed run draw exactly what an
    uninterrupted one would, on any device and for every DDP rank, without saving generator state.
    """
    return int(np.random.SeedSequence([seed, rank, step]).generate_state(1, dtype=np.uint64)[0] >> 1)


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
    out = Path(out_dir)
    last_path = out / "last.pt"
    log_path = out / "log.jsonl"

    meta = data.read_metadata(data_dir)
    data.check_metadata(meta, image_size=m.image_size)
    train_files, val_files = data.split_episodes(meta, tc.val_fraction, tc.seed)

    ck = None
    if resume:
        if not last_path.is_file():
            raise UserError(f"--resume was given but '{last_path}' does not exist; drop --resume to start a new run.")
        ck = foretac.read_checkpoint(last_path)
        old = foretac.checkpoint_config(ck)
        diff = foretac.config_diff(old, cfg, ("model", "train"))
        if diff:
            raise UserError(f"cannot resume '{last_path}': its config differs in {', '.join(diff)}; "
                            f"use the same config and --set values, or a new --out folder.")
        normalizer = data.Normalizer.from_state_dict(ck["normalizer"])
    else:
        if last_path.exists():
            raise UserError(f"'{out}' already holds a run; pass --resume to continue it or choose a new --out folder.")
        if m.lora_rank > 0 and not tc.init:
            raise UserError("model.lora_rank > 0 freezes the backbone, so it needs train.init (--init CKPT) to start "
                            "from trained weights; set --init or use model.lora_rank=0 for full training.")
        normalizer = (data.delta_chunk_stats(train_files, m.horizon, JOINTS) if m.delta_actions
                      else data.Normalizer.from_episodes(train_files))

    dist = _Dist(device)
    if dist.enabled and device.type == "cuda":
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(device)
    dd = JOINTS if m.delta_actions else 0
    if dist.enabled and not dist.main:
        dist.barrier()  # rank 0 builds the dataset caches first; two ranks building one cache would race
    train_ds = data.EpisodeDataset(train_files, normalizer, m.horizon, m.tactile_history, m.forecast_offsets, delta_dims=dd)
    val_ds = (data.EpisodeDataset(val_files, normalizer, m.horizon, m.tactile_history, m.forecast_offsets, delta_dims=dd)
              if val_files else None)
    if dist.enabled and dist.main:
        dist.barrier()

    torch.manual_seed(tc.seed)  # parameter initialization
    model = ForeTacVLA(cfg)
    if tc.init and ck is None:
        loaded, fresh = model.load_init(foretac.read_checkpoint(tc.init)["model"])
        if dist.main:
            print(f"initialized {len(loaded)} tensors from {tc.init}; {len(fresh)} start fresh (new modules, LoRA adapters)")
    model.to(device)
    opt = _make_optimizer(model, tc)
    trainable = _trainable(model)
    gen = torch.Generator(device=device)  # flow time + noise draws, reseeded every step (step_seed)
    step, best = 0, float("inf")
    if ck is not None:
        model.load_state_dict(ck["model"])
        load_optimizer_state(opt, ck["optimizer"])
        step, best = ck["step"], ck["extra"].get("best_val", float("inf"))
    ddp = torch.nn.parallel.DistributedDataParallel(model) if dist.enabled else model
    norm_state = normalizer.state_dict()
    data_seeds = sorted({int(e["seed"]) for e in meta["episodes"]})

    def save(path: Path, at: int) -> None:
        extra = {"best_val": best, "variant": m.variant, "data": str(data_dir), "data_seeds": data_seeds,
                 "sim_config": json.dumps(meta.get("sim_config")), "condition": str(meta.get("condition")),
                 "train_files": [str(f) for f in train_files], "val_files": [str(f) for f in val_files]}
        foretac.save_checkpoint(path, model, cfg, norm_state, at, opt.state_dict(), extra)

    sampler = data.BatchSampler(len(train_ds), tc.batch_size, tc.seed, dist.rank, dist.world)
    batches = sampler.iter_from(step)
    end = min(tc.steps, stop_at) if stop_at is not None else tc.steps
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
            samples += len(batch["instruction"]) * dist.world
            dt = time.perf_counter() - t_start
            last_metrics = {**metrics, "grad_norm": float(gnorm), "lr": lr_at(step - 1, tc), "data_s": t_data}
            if step % tc.log_every == 0 or step == end:
                rec = {"step": step, **{k: round(v, 6) for k, v in last_metrics.items()},
                       "samples_per_s": round(samples / dt, 1), "wall_s": round(dt, 1)}
                if dist.main:
                    _append_jsonl(log_path, rec)
                bar.set_postfix(loss=f"{metrics['loss']:.3f}", act=f"{metrics['action_loss']:.3f}",
                                fc=f"{metrics['forecast_loss']:.4f}", sps=f"{samples / dt:.0f}")
            if val_ds is not None and (step % tc.val_every == 0 or step == end):
                val = {k: dist.mean(v) for k, v in validate(model, val_ds, cfg, device).items()}
                if dist.main:
                    _append_jsonl(log_path, {"step": step, **{k: round(v, 6) for k, v in val.items()}})
                    if val["val_loss"] < best:
                        best = val["val_loss"]
                        save(out / "best.pt", step)
            if dist.main and (step % tc.ckpt_every == 0 or step == end):
                save(last_path, step)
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
               "world_size": dist.world, "global_batch": tc.batch_size * dist.world,
               "samples_per_s": round(samples / max(wall, 1e-9), 1), "train_episodes": len(train_files),
               "val_episodes": len(val_files), **{k: round(v, 6) for k, v in last_metrics.items()},
               **{k: round(v, 6) for k, v in val.items()}, "last": str(last_path),
               "best": str(out / "best.pt") if (out / "best.pt").exists() else None}
    if dist.main:
        atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))
    dist.close()
    return summary


def _append_jsonl(path: Path, record: dict) -> None:
    """Append one JSON line and flush it to disk (a crash loses at most the line being written)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")
        f.flush()
        os.fsync(f.fileno())


# =============================================================================================
# rollouts
# =============================================================================================
class Policy:
    """A trained checkpoint as a controller: `reset()` between episodes, `act(obs) -> action [A]`.

    Keeps the last K tactile frames (the first frame repeated before there are K, as in training),
    normalizes the state with the checkpoint's statistics, queries the model every `replan` steps
    and executes the first `replan` actions of each chunk. With a forecaster it also keeps the
    forecasts it made, for the forecast MAE.
    """

    def __init__(self, model: ForeTacVLA, normalizer: data.Normalizer, replan: int, device: torch.device, seed: int = 0):
        if not 1 <= replan <= model.cfg.horizon:
            raise UserError(f"replan {replan} must lie between 1 and the model's chunk horizon {model.cfg.horizon}.")
        self.model, self.normalizer, self.replan, self.device = model.eval(), normalizer, replan, device
        self.gen = torch.Generator(device=device)
        self.seed = seed
        self.reset()

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: torch.device, replan: int | None = None) -> "Policy":
        return cls.from_loaded(*foretac.load_checkpoint(path, device), device, replan)

    @classmethod
    def from_loaded(cls, model: ForeTacVLA, cfg: Config, ck: dict, device: torch.device, replan: int | None = None) -> "Policy":
        """From the outputs of `foretac.load_checkpoint` (model, config, raw checkpoint)."""
        return cls(model, data.Normalizer.from_state_dict(ck["normalizer"]), replan or cfg.eval.replan, device)

    def reset(self, seed: int | None = None) -> None:
        self.history: deque = deque(maxlen=self.model.cfg.tactile_history)
        self.chunk: np.ndarray | None = None
        self.i = 0
        self.forecasts: list[tuple[int, np.ndarray]] = []  # (step, T̂ [O, F, 7, 4])
        self.t = 0
        self.gen.manual_seed(self.seed if seed is None else seed)

    def _remember(self, obs: dict) -> None:
        """Append this step's tactile frame to the K-frame history (the first frame fills it at reset)."""
        tac = np.asarray(obs["tactile"], np.float32)  # [F, 7, 4]
        if not self.history:
            self.history.extend([tac] * self.model.cfg.tactile_history)
        else:
            self.history.append(tac)

    def _batch(self, obs: dict) -> dict:
        """The model's observation batch of one: images, instruction, normalized state, tactile history."""
        state = self.normalizer.normalize_state(np.asarray(obs["state"], np.float32))  # [S]
        b = {"images": torch.from_numpy(np.ascontiguousarray(obs["images"]))[None],  # [1, V, C, H, W]
             "instruction": [obs["instruction"]],
             "state": torch.from_numpy(np.asarray(state, np.float32))[None],  # [1, S]
             "tactile": torch.from_numpy(np.stack(self.history))[None]}  # [1, K, F, 7, 4]
        return to_device(b, self.device)

    def act(self, obs: dict) -> np.ndarray:
        self._remember(obs)  # every step, so that the history has no gaps between queries
        if self.chunk is None or self.i >= self.replan:
            with torch.inference_mode():
                a, future = self.model.sample_with_forecast(self._batch(obs), generator=self.gen)  # [1, H, A], [1, O, F, 7, 4]
            if future is not None:
                self.forecasts.append((self.t, future[0].cpu().numpy()))
            self.chunk = self.normalizer.unnormalize_actions(a[0].cpu().numpy())  # [H, A] raw
            if self.model.cfg.delta_actions:  # joint targets were predicted relative to the joints now
                self.chunk[:, :JOINTS] += np.asarray(obs["state"], np.float32)[:JOINTS]
            self.i = 0
        action = self.chunk[self.i]
        self.i += 1
        self.t += 1
        return np.asarray(action, np.float64)


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate k/n."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, mid - half), min(1.0, mid + half)


def eval_seed(base: int, task_index: int, trial: int) -> int:
    """Evaluation seeds: `base` (default 10⁹) + 10,000·task + trial; `evaluate` refuses any that the training data used."""
    return base + 10_000 * task_index + trial


def forecast_errors(forecasts: list[tuple[int, np.ndarray]], tactile: np.ndarray, offsets: Sequence[int]) -> np.ndarray:
    """|T̂_{t+o} − T_{t+o}| averaged over taxels, for each forecast whose targets all lie inside the
    episode -> [n, O] (empty when none does). `tactile` is the episode's [T, F, 7, 4]."""
    T = len(tactile)
    rows = [np.abs(pred - tactile[[t + o for o in offsets]]).mean(axis=(1, 2, 3))
            for t, pred in forecasts if t + max(offsets) < T]
    return np.asarray(rows).reshape(-1, len(offsets))


@torch.no_grad()
def heldout_forecast_mae(model: ForeTacVLA, normalizer: data.Normalizer, files: Sequence[str | Path],
                         device: torch.device, batch_size: int = 64, max_windows: int = 4096, seed: int = 0) -> dict | None:
    """Forecast MAE on held-out episodes (paper Sec. IV-C): |T̂_{t+o} − T_{t+o}| in normalized tactile
    units, averaged over taxels of both pads, per horizon and overall, over windows whose targets all
    lie inside the episode (no clamped targets). At most `max_windows` windows, drawn with `seed`.
    -> {"mean", "per_horizon", "windows", "episodes"} or None when there are no such windows."""
    c = model.cfg
    files = [Path(f) for f in files if Path(f).is_file()]
    if not c.uses_forecast or not files:
        return None
    ds = data.EpisodeDataset(files, normalizer, c.horizon, c.tactile_history, c.forecast_offsets,
                             delta_dims=JOINTS if c.delta_actions else 0)
    try:
        ep, t = ds.locate(np.arange(len(ds)))
        rows = np.flatnonzero(t + max(c.forecast_offsets) < ds.lengths[ep])
        if len(rows) == 0:
            return None
        if len(rows) > max_windows:
            rows = np.sort(np.random.default_rng(seed).choice(rows, max_windows, replace=False))
        total = np.zeros(len(c.forecast_offsets))
        for i in range(0, len(rows), batch_size):
            batch = to_device(ds.get_batch(rows[i:i + batch_size]), device)
            err = (model.forecast(batch) - batch["tactile_future"].float()).abs()  # [B, O, F, 7, 4]
            total += err.mean(dim=(2, 3, 4)).sum(0).double().cpu().numpy()
    finally:
        ds.close()
    per_h = total / len(rows)
    return {"mean": float(per_h.mean()), "per_horizon": per_h.tolist(), "windows": int(len(rows)), "episodes": len(files)}


def rollout(env: Any, policy: Policy, seed: int, record: bool = False) -> dict:
    """One closed-loop episode -> {success, steps, info, tactile [T, F, 7, 4], frames (when record)}."""
    obs, info = env.reset(seed=seed)
    policy.reset(seed)
    tactile, frames = [np.asarray(obs["tactile"], np.float32)], []
    if record:
        frames.append((obs["images"], obs["tactile"]))
    steps, terminated, truncated = 0, False, False
    while not (terminated or truncated):
        obs, _, terminated, truncated, info = env.step(policy.act(obs))
        tactile.append(np.asarray(obs["tactile"], np.float32))
        if record:
            frames.append((obs["images"], obs["tactile"]))
        steps += 1
    return {"success": bool(info.get("success", False)), "steps": steps, "info": info,
            "tactile": np.stack(tactile), "frames": frames}


def write_gif(path: Path, frames: list, fps: int = 20, every: int = 3) -> None:
    """External and wrist views beside both pads' pressure maps, one frame every `every` steps."""
    from PIL import Image  # matplotlib depends on pillow, so it is always there

    def taxels(p: np.ndarray, h: int) -> np.ndarray:  # [7, 4] in [0, 1] -> [h, h·4/7, 3] heat map
        rgb = np.stack([p, 0.3 * p, 1 - p], -1).clip(0, 1)  # blue (none) -> red (full scale)
        img = (rgb * 255).astype(np.uint8)
        return np.asarray(Image.fromarray(img).resize((max(1, h * 4 // 7), h), Image.NEAREST))

    pics = []
    for images, tac in frames[::every]:
        h = images.shape[-2]
        views = [np.transpose(v, (1, 2, 0)) for v in images]  # V × [H, W, 3]
        pads = [taxels(np.asarray(tac[k]), h) for k in range(len(tac))]
        pics.append(Image.fromarray(np.concatenate(views + pads, axis=1)))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    pics[0].save(tmp, format="GIF", save_all=True, append_images=pics[1:], duration=int(1000 / fps), loop=0)
    os.replace(tmp, path)


def evaluate(ckpt: str | Path, tasks: Sequence[str], trials: int, out_dir: str | Path, condition: str = "normal",
             seed: int | None = None, record_dir: str | Path | None = None, device: str = "auto",
             replan: int | None = None, make_env: Callable | None = None, progress: bool = True) -> dict:
    """Closed-loop success of a checkpoint on `tasks` × `trials`; results appended as they come.

    `out_dir/episodes.jsonl` gets one line per finished episode; a rerun with the same arguments
    skips the episodes already there, so a crash loses at most the running one. Writes
    `out_dir/results.json` and returns the same dict.
    """
    import sim
    from tqdm import tqdm

    dev = foretac.resolve_device(device)
    model, cfg, ck = foretac.load_checkpoint(ckpt, dev)
    policy = Policy.from_loaded(model, cfg, ck, dev, replan)
    base = cfg.eval.seed if seed is None else seed
    seeds = {task: [eval_seed(base, sim.TASKS.index(task) if task in sim.TASKS else ti, k) for k in range(trials)]
             for ti, task in enumerate(tasks)}
    used = set(ck["extra"].get("data_seeds", [])) & {s for v in seeds.values() for s in v}
    if used:
        raise UserError(f"evaluation seed {min(used)} was used to collect the training data; pass a --seed far from "
                        f"the collection seeds (default {foretac.EvalConfig().seed}).")
    sim_cfg = None
    if make_env is None and ck["extra"].get("sim_config") not in (None, "null"):
        sim_cfg = data.sim_config_from(json.loads(ck["extra"]["sim_config"]))
    run_id = {"ckpt": str(ckpt), "ckpt_step": int(ck["step"]), "condition": condition, "replan": policy.replan}
    out = Path(out_dir)
    log = out / "episodes.jsonl"
    done = {}
    if log.exists():
        for line in log.read_text().splitlines():
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut by a crash: that episode runs again
            if all(r.get(k) == v for k, v in run_id.items()):
                done[(r["task"], r["seed"])] = r
    offsets = cfg.model.forecast_offsets
    rows = []
    total = len(tasks) * trials
    bar = tqdm(total=total, desc=f"eval {cfg.model.variant}", unit="ep", disable=not progress)
    for ti, task in enumerate(tasks):
        env = None
        for s in seeds[task]:
            if (task, s) in done:
                rows.append(done[(task, s)])
                bar.update(1)
                continue
            if env is None:
                env = make_env(task) if make_env else sim.Env(task, condition=condition, image_size=cfg.model.image_size,
                                                              config=sim_cfg)
            t0 = time.perf_counter()
            r = rollout(env, policy, s, record=record_dir is not None)
            e = forecast_errors(policy.forecasts, r["tactile"], offsets) if cfg.model.uses_forecast else np.zeros((0, 4))
            rec = {**run_id, "variant": cfg.model.variant, "task": task, "seed": s,
                   "success": r["success"], "steps": r["steps"], "wall_s": round(time.perf_counter() - t0, 2),
                   "forecast_mae": e.mean(0).tolist() if len(e) else None, "forecast_n": int(len(e)),
                   "info": {k: v for k, v in r["info"].items() if isinstance(v, (bool, int, float, str))}}
            _append_jsonl(log, rec)
            rows.append(rec)
            if record_dir is not None:
                write_gif(Path(record_dir) / f"{task}_{s}_{'ok' if r['success'] else 'fail'}.gif", r["frames"])
            bar.update(1)
            bar.set_postfix(success=f"{sum(x['success'] for x in rows)}/{len(rows)}")
        if env is not None:
            env.close()
    bar.close()
    results = summarize(rows, tasks, cfg.model.variant, condition, str(ckpt))
    heldout = heldout_forecast_mae(policy.model, policy.normalizer, ck["extra"].get("val_files", []), dev)
    if heldout is not None:
        results["forecast_mae_heldout"] = heldout
    atomic_write_text(out / "results.json", json.dumps(results, indent=2))
    return results


def summarize(rows: list[dict], tasks: Sequence[str], variant: str, condition: str, ckpt: str) -> dict:
    """Per-task successes, average, Wilson intervals, forecast MAE (per horizon and overall)."""
    per_task = {}
    for task in tasks:
        rs = [r for r in rows if r["task"] == task]
        k = sum(r["success"] for r in rs)
        lo, hi = wilson(k, len(rs))
        per_task[task] = {"successes": k, "trials": len(rs), "rate": k / max(1, len(rs)), "ci95": [round(lo, 4), round(hi, 4)]}
    k = sum(v["successes"] for v in per_task.values())
    n = sum(v["trials"] for v in per_task.values())
    lo, hi = wilson(k, n)
    res = {"variant": variant, "condition": condition, "ckpt": ckpt, "tasks": per_task,
           "average": {"successes": k, "trials": n, "rate": k / max(1, n), "ci95": [round(lo, 4), round(hi, 4)]}}
    fm = [(r["forecast_mae"], r["forecast_n"]) for r in rows if r.get("forecast_mae")]
    if fm:
        w = np.array([n for _, n in fm], np.float64)
        per_h = (np.array([m for m, _ in fm]) * w[:, None]).sum(0) / w.sum()
        res["forecast_mae_rollout"] = {"mean": float(per_h.mean()), "per_horizon": per_h.tolist(), "forecasts": int(w.sum())}
    return res


def format_table(results: Sequence[dict]) -> str:
    """A Table-I-like text table: successes/trials per task and the average with its 95 % interval."""
    tasks = list(results[0]["tasks"])
    head = f"{'variant':<16}{'condition':<11}" + "".join(f"{t:>13}" for t in tasks) + f"{'average':>14}"
    lines = [head, "-" * len(head)]
    for r in results:
        cells = "".join(f"{str(r['tasks'][t]['successes']) + '/' + str(r['tasks'][t]['trials']):>13}" for t in tasks)
        a = r["average"]
        lines.append(f"{r['variant']:<16}{r['condition']:<11}{cells}{100 * a['rate']:>13.1f}%")
        ci = "".join(f"{'[' + str(round(100 * r['tasks'][t]['ci95'][0])) + ', ' + str(round(100 * r['tasks'][t]['ci95'][1])) + ']':>13}"
                     for t in tasks)
        lines.append(f"{'  95% Wilson CI (%)':<27}{ci}{'[' + str(round(100 * a['ci95'][0])) + ', ' + str(round(100 * a['ci95'][1])) + ']':>14}")
        for key, what, unit in (("forecast_mae_heldout", "held-out episodes", "windows"), ("forecast_mae_rollout", "rollouts", "forecasts")):
            if key in r:
                f = r[key]
                n = f.get("windows", f.get("forecasts"))
                lines.append(f"  forecast MAE on {what}: {f['mean']:.2e} (+5/+10/+15/+20: "
                             + ", ".join(f"{x:.2e}" for x in f["per_horizon"]) + f"; {n} {unit})")
    return "\n".join(lines)


# =============================================================================================
# the one-command demo
# =============================================================================================
DEMO = {  # the shortest honest setting that shows the whole pipeline; see README "What the demo shows"
    "tasks": ("peg", "chip", "cap", "wipe"),
    "episodes": 20,  # oracle demonstrations per task
    "steps": 3000,  # optimizer steps at batch 32 with the default model
    "trials": 10,  # evaluation rollouts per task
    "variant": "foretac",
    # Objects and start poses at their nominal places; the hidden variables still change every episode.
    # With the +-2-4 cm pose offsets of the full task, 20 demonstrations and a few CPU minutes do not
    # teach a policy to find the objects from 64-pixel images (README, "What made the policy learn").
    "sim": {"pose_scale": 0.0},
}


def demo(out_dir: str | Path, device: str = "auto", settings: dict | None = None, progress: bool = True) -> dict:
    """collect -> train -> eval on a small built-in setting; every stage resumes if rerun."""
    s = {**DEMO, **(settings or {})}
    out = Path(out_dir)
    t0 = time.perf_counter()
    print(f"[1/3] collecting {s['episodes']} oracle demonstrations per task for {', '.join(s['tasks'])} -> {out / 'data'}")
    data.collect(s["tasks"], s["episodes"], out / "data", workers=2, seed=0, progress=progress,
                 sim_config=s.get("sim") or None)
    run = out / s["variant"]
    cfg = foretac.load_config(Path(__file__).with_name("configs") / "default.yaml",
                              [f"model.variant={s['variant']}", f"train.steps={s['steps']}", f"device={device}",
                               *s.get("overrides", ())])
    print(f"[2/3] training {s['variant']} for {s['steps']} steps -> {run}")
    last = run / "last.pt"
    resume = last.exists()
    if not (resume and foretac.read_checkpoint(last)["step"] >= cfg.train.steps):
        train(out / "data", run, cfg, resume=resume, progress=progress)
    print(f"[3/3] evaluating {s['trials']} closed-loop trials per task -> {run / 'eval_normal'}")
    res = evaluate(last, s["tasks"], s["trials"], run / "eval_normal", device=device, progress=progress)
    print(format_table([res]))
    print(f"done in {time.perf_counter() - t0:.0f} s. data: {out / 'data'}  checkpoint: {last}  "
          f"results: {run / 'eval_normal' / 'results.json'}")
    return res


# =============================================================================================
# speed benchmark
# =============================================================================================
def _synthetic_batch(cfg: foretac.ModelConfig, B: int, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    s = cfg.image_size
    return {"images": torch.randint(0, 256, (B, cfg.n_cams, 3, s, s), dtype=torch.uint8, generator=g),
            "instruction": ["insert the peg into the hole"] * B,
            "state": torch.rand(B, cfg.state_dim, generator=g) * 2 - 1,
            "tactile": torch.rand(B, cfg.tactile_history, 2, 7, 4, generator=g),
            "actions": torch.randn(B, cfg.horizon, cfg.action_dim, generator=g),
            "actions_mask": torch.ones(B, cfg.horizon, dtype=torch.bool),
            "tactile_future": torch.rand(B, len(cfg.forecast_offsets), 2, 7, 4, generator=g)}


def _peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux reports KiB


def speed(config: str | Path, device: str = "auto", steps: int = 30, latency_calls: int = 100,
          sim_steps: int = 600, data_dir: str | Path | None = None) -> dict:
    """Throughput and latency measured in one run: model-only training, training through the data
    pipeline, `sample_actions` latency, sim steps/s against the raw PyBullet bound, peak memory."""
    import statistics
    import tempfile

    cfg = foretac.load_config(config)
    dev = foretac.resolve_device(device if device != "auto" else cfg.device)
    m, tc = cfg.model, cfg.train
    B = tc.batch_size
    torch.manual_seed(0)
    model = ForeTacVLA(cfg).to(dev).train()
    opt = _make_optimizer(model, tc)
    gen = torch.Generator(device=dev).manual_seed(0)

    def step(batch: dict) -> None:
        loss, _ = model.loss(batch, 0.9, generator=gen)  # past the switch: the full forecast path runs
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(_trainable(model), tc.grad_clip)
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

    synth = to_device(_synthetic_batch(m, B), dev)
    timed(lambda: step(synth), 3)  # warm-up

    with tempfile.TemporaryDirectory() as tmp:
        if data_dir is None:  # a small dataset in the real format, 64×64, 8 episodes × 300 steps
            data_dir = Path(tmp) / "demos"
            rng = np.random.default_rng(0)
            for e in range(8):
                T = 300
                st = rng.standard_normal((T, m.state_dim)).astype(np.float32)
                data.save_episode(Path(data_dir) / data.episode_name("peg", e), {
                    "images": rng.integers(0, 256, (T, m.n_cams, 3, m.image_size, m.image_size), dtype=np.uint8),
                    "state": st, "actions": st, "tactile": rng.random((T, 2, 7, 4), dtype=np.float32),
                    "task": "peg", "instruction": "insert the peg into the hole", "seed": e, "success": True,
                    "env": "sim", "interrupted": False})
            data.index_folder(data_dir, env="sim", fps=data.FPS)
        files = data.metadata_files(data.read_metadata(data_dir))
        dd = JOINTS if m.delta_actions else 0  # the same data path as `train`
        norm = data.delta_chunk_stats(files, m.horizon, JOINTS) if dd else data.Normalizer.from_episodes(files)
        ds = data.EpisodeDataset(files, norm, m.horizon, m.tactile_history, m.forecast_offsets,
                                 cache_dir=Path(tmp) / "cache", delta_dims=dd)
        it = data.BatchSampler(len(ds), B, 0).iter_from(0)
        load = timed(lambda: ds.get_batch(next(it)), steps)
        # Model-only and pipeline steps alternate, so that a slow spell of a shared machine slows both
        # and their ratio stays meaningful.
        model_only, pipe = [], []
        for _ in range(steps):
            model_only += timed(lambda: step(synth), 1)
            pipe += timed(lambda: step(to_device(ds.get_batch(next(it)), dev)), 1)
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
        "train_samples_per_s_model_only": round(B / med(model_only), 1),
        "train_samples_per_s_pipeline": round(B / med(pipe), 1),
        "pipeline_over_model_only": round(med(model_only) / med(pipe), 3),
        "data_loading_ms_per_batch": round(1000 * med(load), 2),
        "data_loading_fraction_of_step": round(med(load) / med(pipe), 3),
        "sample_actions_ms_median": round(1000 * med(lat), 2),
        "sample_actions_ms_p95": round(1000 * lat[int(0.95 * (len(lat) - 1))], 2),
    }
    try:
        import sim

        res["sim"] = sim.benchmark(steps=sim_steps)
    except (ImportError, AttributeError) as e:
        res["sim"] = f"unavailable ({e})"
    res["peak_rss_mb"] = round(_peak_rss_mb(), 1)
    res["targets"] = {"train_samples_per_s": ">= 200", "pipeline_over_model_only": ">= 0.9",
                      "sample_actions_ms_median": "<= 16", "sim_render_over_raw": ">= 0.85"}
    return res


# =============================================================================================
# bench: train and evaluate several variants on one dataset (the paper's Tables I / II)
# =============================================================================================
def bench(data_dir: str | Path, out_dir: str | Path, variants: Sequence[str], config: str | Path,
          overrides: Sequence[str] = (), tasks: Sequence[str] = ("peg", "chip", "cap", "wipe"), trials: int = 20,
          conditions: Sequence[str] = ("normal",), device: str = "auto", make_env: Callable | None = None,
          progress: bool = True) -> dict:
    """For each variant: train (or resume, or reuse a finished run), then evaluate under each condition.

    Writes `out_dir/bench.json` (after every evaluation, so partial results survive) and
    `out_dir/bench.png` (success per task with 95 % intervals). -> the bench dict.
    """
    out = Path(out_dir)
    report: dict[str, Any] = {"data": str(data_dir), "tasks": list(tasks), "trials": trials, "runs": {}}
    if (out / "bench.json").exists():  # keep the variants of earlier bench calls into the same folder
        old = json.loads((out / "bench.json").read_text())
        if old.get("tasks") == list(tasks) and old.get("trials") == trials:
            report["runs"] = old.get("runs", {})
    for v in variants:
        cfg = foretac.load_config(config, [f"model.variant={v}", f"device={device}", *overrides])
        run = out / v
        last = run / "last.pt"
        done = last.exists() and foretac.read_checkpoint(last)["step"] >= cfg.train.steps
        if not done:
            train(data_dir, run, cfg, resume=last.exists(), progress=progress)
        summary = json.loads((run / "summary.json").read_text()) if (run / "summary.json").exists() else {}
        entry = {"train": summary, "eval": {}}
        for cond in conditions:
            entry["eval"][cond] = evaluate(last, tasks, trials, run / f"eval_{cond}", condition=cond,
                                           device=device, make_env=make_env, progress=progress)
            report["runs"][v] = entry
            report["peak_rss_mb"] = round(_peak_rss_mb(), 1)
            atomic_write_text(out / "bench.json", json.dumps(report, indent=2))
    results = [e["eval"][c] for e in report["runs"].values() for c in conditions if c in e["eval"]]
    print(format_table(results))
    plot_bench(results, out / "bench.png")
    print(f"bench: {out / 'bench.json'}, {out / 'bench.png'}")
    return report


def plot_bench(results: Sequence[dict], path: Path) -> None:
    """Grouped bars: success rate per task (and the average) for each variant/condition, with 95 % Wilson intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(results[0]["tasks"]) + ["average"]
    fig, ax = plt.subplots(figsize=(1.6 * len(tasks) + 2, 3.2))
    width = 0.8 / len(results)
    for i, r in enumerate(results):
        cells = [r["tasks"][t] for t in tasks[:-1]] + [r["average"]]
        rates = np.array([c["rate"] for c in cells])
        err = np.array([[c["rate"] - c["ci95"][0], c["ci95"][1] - c["rate"]] for c in cells]).T
        xs = np.arange(len(tasks)) + (i - (len(results) - 1) / 2) * width
        ax.bar(xs, 100 * rates, width, yerr=100 * err, capsize=3, label=f"{r['variant']} ({r['condition']})")
    ax.set_xticks(np.arange(len(tasks)), tasks)
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax.set_title(f"closed-loop success, {results[0]['average']['trials'] // max(1, len(tasks) - 1)} trials per task")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    os.replace(tmp, path)
