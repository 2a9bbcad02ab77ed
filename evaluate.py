"""Closed-loop evaluation of trained ForeTac-VLA checkpoints: what `cli.py eval` runs.

- `Policy`: wraps a checkpoint for rollouts: keeps the K-frame tactile history, normalizes the
  state, queries the model every `replan` steps and executes its chunk in between.
- `evaluate(...)`: closed-loop rollouts in sim.py (or the real cell, through `make_env`), one JSONL
  line per episode as it goes (resumable), success rates with 95 % Wilson intervals (`summarize`),
  success by third of each task's hidden-variable range (`hidden_thirds`),
  forecast MAE on the rollouts (`forecast_errors`) and on the held-out episodes
  (`heldout_forecast_mae`, paper Sec. IV-C), the held-out action error per task and action dim
  (`heldout_action_errors`: where the policy loses precision), optional GIFs (`write_gif`).
- `select_checkpoint(...)`: a run's snapshot (`train.keep_every`) chosen by closed-loop success on
  validation seeds (`VALIDATION_SEED`), never the evaluation seeds (`pick_best` is the rule).
- `results_table(results)`: the Table-I-like text table every command prints.

Shape comments use the axis letters of the glossary at the top of foretac.py.
"""
from __future__ import annotations

import json
import math
import os
import time
from collections import deque
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from tqdm import tqdm

import data
import foretac
import sim
from common import (JOINTS, TASKS, UserError, append_jsonl, atomic_path, atomic_write_text, format_table, make_pool,
                    output_dir, tally, usable_cores)
from config import MAX_TRIALS, Config, EvalConfig
from foretac import PolicyModule
from train import make_dataset, snapshot_path, snapshot_steps, to_device


class Policy:
    """A trained checkpoint as a controller: `reset()` between episodes, `act(obs) -> action [A]`.

    Keeps the last K tactile frames (the first frame repeated before there are K, as in training),
    normalizes the state with the checkpoint's statistics, queries the model every `replan` steps
    and executes the first `replan` actions of each chunk. With a forecaster it also keeps the
    forecasts it made, for the forecast MAE.

    Two ways to make successive chunks agree (`EvalConfig`):
    - `ensemble` m != 0: temporal ensembling (ACT, Zhao et al. 2023): the action at step t is the mean
      of every stored chunk's prediction for t, the i-th oldest weighted exp(−m·i) (m > 0, ACT's 0.01,
      favours older predictions, m < 0 newer ones). `ensemble_dims="arm"` averages the six arm dims
      only and takes the gripper from the newest chunk, so that a decision to open or squeeze acts at
      once instead of fading in over the chunks that predate it. `arm_window` W > 0 averages the arm
      dims over the newest W chunks only, so that a new plan of the arm (a lift after a grasp) wins
      within W queries, while the gripper stays averaged over every chunk.
    - `noise: fixed`: every query starts the flow from the same noise draw (the episode's), so that
      chunks differ only where the observation does; `fresh` draws new noise per query (π0).
    """

    def __init__(self, model: PolicyModule, normalizer: data.Normalizer, replan: int, device: torch.device, seed: int = 0,
                 ensemble: float = 0.0, noise: str = "fresh", ensemble_dims: str = "all", arm_window: int = 0):
        if not 1 <= replan <= model.cfg.horizon:
            raise UserError(f"replan {replan} must lie between 1 and the model's chunk horizon {model.cfg.horizon}.")
        try:  # the one check of these settings, shared with the config file's eval section
            EvalConfig(replan=replan, ensemble=ensemble, noise=noise, ensemble_dims=ensemble_dims,
                       arm_window=arm_window)
        except ValueError as e:
            raise UserError(f"bad rollout setting: {e}.") from None
        self.model, self.normalizer, self.replan, self.device = model.eval(), normalizer, replan, device
        self.ensemble, self.noise, self.ensemble_dims = float(ensemble), noise, ensemble_dims
        self.arm_window = arm_window
        self.gen = torch.Generator(device=device)
        self.seed = seed
        self.reset()

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: torch.device, replan: int | None = None) -> "Policy":
        return cls.from_loaded(*foretac.load_checkpoint(path, device), device, replan)

    @classmethod
    def from_loaded(cls, model: PolicyModule, cfg: Config, ck: dict, device: torch.device, replan: int | None = None,
                    ensemble: float | None = None, noise: str | None = None, ensemble_dims: str | None = None,
                    arm_window: int | None = None) -> "Policy":
        """From the outputs of `foretac.load_checkpoint` (model, config, raw checkpoint); None keeps cfg.eval's."""
        e = cfg.eval
        return cls(model, data.Normalizer.from_state_dict(ck["normalizer"]), e.replan if replan is None else replan, device,
                   ensemble=e.ensemble if ensemble is None else ensemble, noise=e.noise if noise is None else noise,
                   ensemble_dims=e.ensemble_dims if ensemble_dims is None else ensemble_dims,
                   arm_window=e.arm_window if arm_window is None else arm_window)

    def reset(self, seed: int | None = None) -> None:
        self.history: deque = deque(maxlen=self.model.cfg.tactile_history)
        self.chunks: deque = deque()  # (step of the query, joint-target chunk [H or replan, A]), oldest first
        self.forecasts: list[tuple[int, np.ndarray]] = []  # (step, T̂ [O, F, 7, 4])
        self.t = 0
        self.episode_seed = self.seed if seed is None else seed
        self.gen.manual_seed(self.episode_seed)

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
        b = {"images": torch.from_numpy(np.ascontiguousarray(obs["images"]))[None],  # [1, V, C, Hi, Wi]
             "instruction": [obs["instruction"]],
             "state": torch.from_numpy(np.asarray(state, np.float32))[None],  # [1, S]
             "tactile": torch.from_numpy(np.stack(self.history))[None]}  # [1, K, F, 7, 4]
        return to_device(b, self.device)

    def observe(self, obs: dict) -> None:
        """Take in this step's observation while another controller acts (the teacher of
        `collect --policy`): the tactile history advances as in `act`, and the stored chunks, planned for
        states the arm did not take, are dropped, so that the next `act` queries the model afresh."""
        self._remember(obs)
        self.chunks.clear()
        self.t += 1

    def act(self, obs: dict) -> np.ndarray:
        self._remember(obs)  # every step, so that the history has no gaps between queries
        if not self.chunks or self.t - self.chunks[-1][0] >= self.replan:  # every `replan` steps from the first
            if self.noise == "fixed":
                self.gen.manual_seed(self.episode_seed)
            with torch.inference_mode():
                a, future = self.model.sample_with_forecast(self._batch(obs), generator=self.gen)  # [1, H, A], [1, O, F, 7, 4]
            if future is not None:
                self.forecasts.append((self.t, future[0].cpu().numpy()))
            chunk = self.normalizer.unnormalize_actions(a[0].cpu().numpy())  # [H, A] as the model predicts
            c = self.model.cfg  # relative to the state (joints or TCP) -> joint targets; IK only for executed steps
            chunk = data.chunk_from_model(chunk, np.asarray(obs["state"], np.float64), c.delta_dims, c.action_frame,
                                          steps=None if self.ensemble else self.replan, gripper_ref=c.gripper_ref)
            self.chunks.append((self.t, chunk))
        while self.t - self.chunks[0][0] >= len(self.chunks[0][1]):  # chunks that end before t
            self.chunks.popleft()
        if self.ensemble:
            preds = np.stack([c[self.t - t0] for t0, c in self.chunks])  # [n, A], oldest first
            w = np.exp(-self.ensemble * np.arange(len(preds)))  # [n]
            action = (w[:, None] * preds).sum(0) / w.sum()
            if self.arm_window:  # the arm from the newest W chunks, weighted as if they were all there were
                arm, wa = preds[-self.arm_window:, :JOINTS], w[:min(self.arm_window, len(preds))]
                action[:JOINTS] = (wa[:, None] * arm).sum(0) / wa.sum()
            if self.ensemble_dims == "arm":
                action[JOINTS:] = preds[-1, JOINTS:]
        else:
            t0, chunk = self.chunks[-1]
            action = chunk[self.t - t0]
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


VALIDATION_SEED = 2_000_000_000  # first seed of `select`'s rollouts: clear of collection seeds (< 10⁹) and
#   of the evaluation seeds (eval.seed = 10⁹ + 10,000·task + trial), so a selected checkpoint is then
#   evaluated on episodes that chose nothing
SEED_BLOCK = MAX_TRIALS * len(TASKS)  # every seed `eval_seed` derives from one base lies in [base, base + SEED_BLOCK)


def seed_blocks_overlap(a: int, b: int) -> bool:
    """Whether the seed blocks of two bases share a seed (`eval_seed`: [base, base + SEED_BLOCK) each)."""
    return abs(a - b) < SEED_BLOCK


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


def heldout_dataset(model: PolicyModule, normalizer: data.Normalizer, files: Sequence[str | Path]):
    """The held-out episodes that still exist, as the model reads them (the caller closes it); None without any."""
    files = [Path(f) for f in files if Path(f).is_file()]
    return make_dataset(files, model.cfg, normalizer) if files else None


@torch.no_grad()
def heldout_forecast_mae(model: PolicyModule, ds: data.EpisodeDataset, device: torch.device, batch_size: int = 64,
                         max_windows: int = 4096, seed: int = 0) -> dict | None:
    """Forecast MAE on held-out episodes (paper Sec. IV-C): |T̂_{t+o} − T_{t+o}| in normalized tactile
    units, averaged over taxels of both pads, per horizon and overall, over windows whose targets all
    lie inside the episode (no clamped targets). At most `max_windows` windows, drawn with `seed`.
    `ds`: the episodes as the model reads them (`heldout_dataset`).
    -> {"mean", "per_horizon", "windows", "episodes"} or None when there are no such windows."""
    c = model.cfg
    if not c.uses_forecast:
        return None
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
    per_h = total / len(rows)
    return {"mean": float(per_h.mean()), "per_horizon": per_h.tolist(), "windows": int(len(rows)),
            "episodes": len(ds.lengths)}


def heldout_action_errors(model: PolicyModule, ds: data.EpisodeDataset, device: torch.device, steps: int,
                          batch_size: int = 64, max_windows: int = 1024, seed: int = 0) -> dict:
    """Where the policy loses precision: per task, the RMS error of each action dim over the first
    `steps` actions of a sampled chunk (what a rollout executes) against the demonstration's, on
    held-out episodes, in the model's raw units (joints rad, or with `action_frame` tcp the TCP's
    translation in m and rotation in rad; the gripper command). A teacher's choice the policy
    cannot tell apart (a DART detour, a multimodal move) counts as error too, so this bounds the
    policy's imprecision from above; the median is the typical error, the RMS weighs the rare large
    ones (a grasp closed a few steps early). `ds` as in `heldout_forecast_mae`; its normalizer
    converts back to raw units. -> {task: {"rmse": [A], "median_abs": [A], "actions": n}}."""
    normalizer = ds.normalizer
    gen = torch.Generator(device=device).manual_seed(seed)
    rows = np.arange(len(ds))
    if len(rows) > max_windows:
        rows = np.sort(np.random.default_rng(seed).choice(rows, max_windows, replace=False))
    errs: dict[str, list[np.ndarray]] = {}
    for i in range(0, len(rows), batch_size):
        batch = to_device(ds.get_batch(rows[i:i + batch_size]), device)
        x = model.sample_actions(batch, gen).cpu().numpy()  # [B, H, A] normalized
        gt = batch["actions"].float().cpu().numpy()  # [B, H, A]
        err = (normalizer.unnormalize_actions(x) - normalizer.unnormalize_actions(gt))[:, :steps]  # raw
        mask = batch["actions_mask"][:, :steps].cpu().numpy()  # [B, steps]
        for b, task in enumerate(batch["task"]):
            errs.setdefault(task, []).append(err[b][mask[b]].astype(np.float64))  # [n, A]
    out = {}
    for t in sorted(errs):
        e = np.concatenate(errs[t])  # [N, A]
        out[t] = {"rmse": np.sqrt((e ** 2).mean(0)).tolist(), "median_abs": np.median(np.abs(e), 0).tolist(),
                  "actions": len(e)}
    return out


def rollout(env: Any, policy: Policy, seed: int, record: bool = False) -> dict:
    """One closed-loop episode -> {success, steps, info, tactile [T+1, F, 7, 4], state [T+1, S], actions [T, A],
    frames (when record), hidden}: T steps, the observations before and after each, the actions executed.

    `hidden`: the episode's hidden variable (`Task.hidden_summary`) where the cell knows it (the simulator),
    else None; it is read after the rollout, for the report, and never reaches the policy."""
    obs, info = env.reset(seed=seed)
    policy.reset(seed)
    tactile, frames = [np.asarray(obs["tactile"], np.float32)], []
    state, actions = [np.asarray(obs["state"], np.float32)], []
    if record:
        frames.append((obs["images"], obs["tactile"]))
    steps, terminated, truncated = 0, False, False
    while not (terminated or truncated):
        action = policy.act(obs)
        actions.append(np.asarray(action, np.float32))
        obs, _, terminated, truncated, info = env.step(action)
        tactile.append(np.asarray(obs["tactile"], np.float32))
        state.append(np.asarray(obs["state"], np.float32))
        if record:
            frames.append((obs["images"], obs["tactile"]))
        steps += 1
    summary = getattr(getattr(env, "task", None), "hidden_summary", None)
    return {"success": bool(info.get("success", False)), "steps": steps, "info": info,
            "tactile": np.stack(tactile), "state": np.stack(state), "actions": np.stack(actions),
            "frames": frames, "hidden": summary() if callable(summary) else None}


def write_trace(path: Path, r: dict) -> None:
    """One rolled-out episode's numbers as an .npz, written atomically: `state` [T+1, S] and `tactile`
    [T+1, F, 7, 4] (the observation before every step and after the last), `actions` [T, A] (executed),
    and 0-d `success`, `failure` ("" on success) and `hidden` (Task.hidden_summary as JSON; "null" if unknown).
    What `eval --trace` writes, for looking at where a policy leaves its teacher's path."""
    arrays = {"state": r["state"], "tactile": r["tactile"], "actions": r["actions"],
              "success": np.asarray(bool(r["success"])),
              "failure": np.asarray("" if r["success"] else str(r["info"].get("failure") or "not done in time")),
              "hidden": np.asarray(json.dumps(r["hidden"]))}
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:  # a file object: np.savez would append ".npz" to the temporary name
            np.savez_compressed(f, **arrays)
        os.chmod(tmp, 0o644)


GIF_VIEW = 256  # px: each camera view is scaled up (nearest) to at least this size
GIF_TAXEL = 16  # px per taxel of the measured pads
GIF_SMALL_TAXEL = 6  # px per taxel of the forecast strip


def _pad_image(p: np.ndarray, px: int) -> Any:  # a PIL image
    """One pad's 7×4 readings -> an RGB image, `px` pixels per taxel, on the one fixed colour scale of
    every GIF: viridis over sqrt(reading) in [0, 1] (1 = the taxel's full scale), so light contacts show."""
    from matplotlib import colormaps
    from PIL import Image

    rgb = colormaps["viridis"](np.sqrt(np.clip(np.asarray(p, np.float64), 0.0, 1.0)))[..., :3]  # [7, 4, 3]
    img = Image.fromarray((rgb * 255).astype(np.uint8))
    return img.resize((img.width * px, img.height * px), Image.NEAREST)


def write_gif(path: Path, frames: list, fps: int = 20, every: int = 3, title: str = "", outcome: str = "",
              forecasts: Sequence[tuple[int, np.ndarray]] = (), tactile: np.ndarray | None = None,
              offsets: Sequence[int] = ()) -> None:
    """An episode as a GIF a reader can follow, one frame every `every` control steps:

        [caption: title · step t, and on the last frames the outcome]
        [external view] [wrist view] [left pad | right pad, measured now]
                                     [forecast strip: predicted / measured at t0+5 .. t0+20]

    Views are scaled up (nearest) to >= GIF_VIEW px; the pads use one fixed colour scale (`_pad_image`).
    With `forecasts` ((t0, T̂ [O, F, 7, 4]) of each query) and the episode's `tactile` [T, F, 7, 4], the
    strip shows the newest query's forecast beside what the pads then measured (Fig. 4's comparison).
    """
    from PIL import Image, ImageDraw, ImageFont

    font = ImageFont.load_default(size=14)
    small = ImageFont.load_default(size=10)
    V, C, Hi, Wi = np.asarray(frames[0][0]).shape
    scale = max(1, -(-GIF_VIEW // Hi))  # ceil
    view_w, view_h = Wi * scale, Hi * scale
    pad_w, pad_h = 4 * GIF_TAXEL, 7 * GIF_TAXEL
    side_w = max(2 * pad_w + 50, len(offsets) * (8 * GIF_SMALL_TAXEL + 12) + 70) if forecasts else 2 * pad_w + 50
    cap_h = 26
    W, H = V * view_w + side_w + 8 * V, cap_h + view_h
    queries = [t0 for t0, _ in forecasts]
    pics = []
    idx = list(range(0, len(frames), every))
    if idx[-1] != len(frames) - 1:
        idx.append(len(frames) - 1)
    for n, t in enumerate(idx):
        images, tac = frames[t]
        pic = Image.new("RGB", (W, H), (24, 24, 24))
        draw = ImageDraw.Draw(pic)
        for v in range(V):
            view = Image.fromarray(np.transpose(np.asarray(images[v]), (1, 2, 0)))
            pic.paste(view.resize((view_w, view_h), Image.NEAREST), (v * (view_w + 8), cap_h))
        x0 = V * (view_w + 8)
        for k, name in enumerate(("left pad", "right pad")):
            draw.text((x0 + k * (pad_w + 10), cap_h + 2), name, fill=(220, 220, 220), font=small)
            pic.paste(_pad_image(np.asarray(tac[k]), GIF_TAXEL), (x0 + k * (pad_w + 10), cap_h + 16))
        bar_x = x0 + 2 * (pad_w + 10)  # the colour scale: reading 1 at the top, 0 at the bottom
        pic.paste(_pad_image(np.linspace(1.0, 0.0, pad_h)[:, None] ** 2, 1).resize((8, pad_h)), (bar_x, cap_h + 16))
        draw.text((bar_x + 11, cap_h + 12), "1", fill=(200, 200, 200), font=small)
        draw.text((bar_x + 11, cap_h + 6 + pad_h), "0", fill=(200, 200, 200), font=small)
        if forecasts:
            q = max((i for i, t0 in enumerate(queries) if t0 <= t), default=None)
            y0 = cap_h + 16 + pad_h + 8
            sw, sh = 4 * GIF_SMALL_TAXEL, 7 * GIF_SMALL_TAXEL
            draw.text((x0, y0), "forecast made at step " + (f"{queries[q]}" if q is not None else "-"),
                      fill=(220, 220, 220), font=small)
            for r, kind in enumerate(("pred.", "meas.")):
                draw.text((x0, y0 + 26 + r * (sh + 4) + sh // 2 - 5), kind, fill=(200, 200, 200), font=small)
            for j, o in enumerate(offsets):
                cx = x0 + 40 + j * (2 * sw + 12)
                draw.text((cx, y0 + 13), f"+{o}", fill=(200, 200, 200), font=small)
                if q is None:
                    continue
                t0, pred = forecasts[q]
                rows = [pred[j]] + ([tactile[t0 + o]] if tactile is not None and t0 + o < len(tactile) else [])
                for r, pads in enumerate(rows):
                    for k in range(2):
                        pic.paste(_pad_image(pads[k], GIF_SMALL_TAXEL), (cx + k * (sw + 2), y0 + 26 + r * (sh + 4)))
        draw.text((6, 5), f"{title} · step {t}", fill=(240, 240, 240), font=font)
        if outcome and n >= len(idx) - max(1, fps):  # the outcome over the last second of the GIF
            ok = outcome == "success"
            draw.text((W - 8 - draw.textlength(outcome, font=font), 5), outcome, font=font,
                      fill=(90, 220, 90) if ok else (240, 90, 80))
        pics.append(pic.convert("P", palette=Image.ADAPTIVE, colors=128))
    with atomic_path(path) as tmp:
        pics[0].save(tmp, format="GIF", save_all=True, append_images=pics[1:], duration=int(1000 / fps), loop=0)


def trained_sim_settings(ck: dict) -> dict:
    """The `sim.SimConfig` fields the checkpoint's training data was collected with ({} if none were stored)."""
    raw = (ck.get("extra") or {}).get("sim_config")
    return json.loads(raw) if raw not in (None, "null") else {}


# What an episode line written before a run_id key existed was run with; the torch threads per rollout
# were not recorded before, so lines without them resume whatever this run's.
RUN_ID_DEFAULTS = {"ensemble_dims": "all", "arm_window": 0, "workers": 1}
RUN_ID_UNRECORDED = ("threads",)


class _EpisodeRunner:
    """Rolls out evaluation episodes (task, seed) -> their episodes.jsonl record, in this process or in
    a pool worker (common.make_pool): its own Policy of the checkpoint, the env of the current task
    (closed when the task changes and at `close`; a real cell's close() stops the arm), GIFs when
    `record_dir` is set, traces (`write_trace`) when `trace_dir` is. A worker sets its torch threads to `threads` and loads the checkpoint; in this
    process the caller's `policy` is used."""

    def __init__(self, ckpt: str, device: str, settings: dict, run_id: dict, condition: str, sim_settings: dict,
                 record_dir: str | None, threads: int, make_env: Callable | None = None, policy: Policy | None = None,
                 trace_dir: str | None = None):
        if policy is None:
            torch.set_num_threads(threads)
            dev = torch.device(device)
            model, cfg, ck = foretac.load_checkpoint(ckpt, dev)
            policy = Policy.from_loaded(model, cfg, ck, dev, **settings)
        self.policy, self.m = policy, policy.model.cfg
        self.run_id, self.condition, self.record_dir, self.make_env = run_id, condition, record_dir, make_env
        self.trace_dir = trace_dir
        self.sim_cfg = sim.config_from(sim_settings) if sim_settings and make_env is None else None
        self.task, self.env = None, None

    def run(self, job: tuple[str, int]) -> dict:
        task, s = job
        if task != self.task:
            self.close()
            self.env = self.make_env(task) if self.make_env else sim.Env(
                task, condition=self.condition, image_size=self.m.image_size, config=self.sim_cfg)
            self.task = task
        m, policy = self.m, self.policy
        t0 = time.perf_counter()
        r = rollout(self.env, policy, s, record=self.record_dir is not None)
        e = forecast_errors(policy.forecasts, r["tactile"], m.forecast_offsets) if m.uses_forecast else np.zeros((0, 4))
        rec = {**self.run_id, "threads": torch.get_num_threads(),  # as this process rolled it out
               "variant": m.variant, "task": task, "seed": s,
               "success": r["success"], "steps": r["steps"], "wall_s": round(time.perf_counter() - t0, 2),
               "forecast_mae": e.mean(0).tolist() if len(e) else None, "forecast_n": int(len(e)),
               "info": {k: v for k, v in r["info"].items() if isinstance(v, (bool, int, float, str))}}
        if r["hidden"] is not None:
            rec["hidden"] = r["hidden"]
        if self.record_dir is not None:
            outcome = "success" if r["success"] else f"failed: {r['info'].get('failure') or 'not done in time'}"
            write_gif(Path(self.record_dir) / f"{task}_{s}_{'ok' if r['success'] else 'fail'}.gif", r["frames"],
                      title=f"{task} · {m.variant}", outcome=outcome, forecasts=policy.forecasts,
                      tactile=r["tactile"], offsets=m.forecast_offsets if policy.forecasts else ())
        if self.trace_dir is not None:
            write_trace(Path(self.trace_dir) / f"{task}_{s}.npz", r)
        return rec

    def close(self) -> None:
        if self.env is not None:
            env, self.env, self.task = self.env, None, None
            env.close()


def auto_workers(device: torch.device, make_env: Callable | None = None) -> int:
    """Episodes at a time when none is asked for: 2 in the simulator on a CPU with two cores or more (a
    rollout keeps one core busy between its small model calls, so two roll out about twice as fast), else
    1 (the real cell, a GPU)."""
    return 2 if make_env is None and device.type == "cpu" and usable_cores() >= 2 else 1


def evaluate(ckpt: str | Path, tasks: Sequence[str], trials: int, out_dir: str | Path, condition: str = "normal",
             seed: int | None = None, record_dir: str | Path | None = None, device: str = "auto",
             replan: int | None = None, make_env: Callable | None = None, progress: bool = True,
             ensemble: float | None = None, noise: str | None = None, sim_overrides: dict | None = None,
             ensemble_dims: str | None = None, workers: int | None = None, arm_window: int | None = None,
             trace_dir: str | Path | None = None) -> dict:
    """Closed-loop success of a checkpoint on `tasks` × `trials`; results appended as they come.

    The simulator is set up as it was for the training data (the checkpoint's `sim_config`), with
    `sim_overrides` (SimConfig fields) on top, e.g. shorter episodes for a smoke run.

    `workers` > 1 rolls episodes out in that many simulator processes on the CPU, each with its share of
    the torch threads (1 on 2 cores): every episode depends on its seed alone, so the records are those
    of a single process running with that many threads; the run is recorded with its `workers`, as a
    different thread count changes the floating-point sums and so the rollouts. None: as the episodes
    already in `out_dir` were run, else `auto_workers`.

    `trace_dir`: one .npz per episode rolled out by this call (`write_trace`: states, executed actions, pads).

    `out_dir/episodes.jsonl` gets one line per finished episode; a rerun with the same arguments
    skips the episodes already there, so a crash loses at most the running ones. Writes
    `out_dir/results.json` and returns the same dict.
    """
    if trials < 1:
        raise UserError(f"--trials must be at least 1, got {trials}.")
    cores = usable_cores()
    dev = foretac.resolve_device(device)
    out = Path(out_dir)
    log = out / "episodes.jsonl"
    lines = []
    if log.exists():
        for line in log.read_text().splitlines():
            try:
                lines.append(json.loads(line))
            except json.JSONDecodeError:
                continue  # a line cut by a crash: that episode runs again
    adopted = workers is None and bool(lines)
    if workers is None:  # as the episodes already there were run, else what suits this machine
        workers = lines[0].get("workers", RUN_ID_DEFAULTS["workers"]) if lines else auto_workers(dev, make_env)
    src = f" (the episodes in '{log}' were run with {workers})" if adopted else ""
    if not 1 <= workers <= max(2, cores):
        raise UserError(f"--workers must lie in 1..{max(2, cores)} on this machine ({cores} CPU cores), got {workers}"
                        f"{src}; pass --workers with another --out.")
    if workers > 1 and (make_env is not None or dev.type != "cpu"):
        raise UserError(f"--workers {workers}{src} runs simulated episodes in parallel CPU processes; use --workers 1 "
                        + ("with the real cell" if make_env is not None else "or --device cpu on a GPU machine")
                        + (", into another --out." if adopted else "."))
    threads = max(1, torch.get_num_threads() // workers)  # torch threads of each rollout
    model, cfg, ck = foretac.load_checkpoint(ckpt, dev)
    policy = Policy.from_loaded(model, cfg, ck, dev, replan, ensemble, noise, ensemble_dims, arm_window)
    base = cfg.eval.seed if seed is None else seed
    seeds = {task: [eval_seed(base, TASKS.index(task) if task in TASKS else ti, k) for k in range(trials)]
             for ti, task in enumerate(tasks)}
    wanted = {s for v in seeds.values() for s in v}
    used = set(ck["extra"].get("data_seeds", [])) & wanted
    if used:
        raise UserError(f"evaluation seed {min(used)} was used to collect the training data; pass a --seed far from "
                        f"the collection seeds (default {EvalConfig().seed}).")
    chose = [b for b in ck["extra"].get("selection_seeds", []) if seed_blocks_overlap(b, base)]
    if chose:
        raise UserError(f"evaluation seeds from {base} overlap the validation seeds from {chose[0]} that chose this "
                        f"checkpoint (`select`); pass a --seed at least {SEED_BLOCK} away from them "
                        f"(default {EvalConfig().seed}).")
    sim_settings = {} if make_env is not None else {**trained_sim_settings(ck), **(sim_overrides or {})}
    if sim_settings:
        sim.config_from(sim_settings)  # a bad field fails here, before any folder is made
    run_id = {"ckpt": str(ckpt), "ckpt_step": int(ck["step"]), "condition": condition, "replan": policy.replan,
              "ensemble": policy.ensemble, "ensemble_dims": policy.ensemble_dims,
              "arm_window": policy.arm_window, "noise": policy.noise,
              "sim": sim_overrides or None, "workers": workers, "threads": threads}
    done = {}
    for r in lines:
        recorded = {k: r.get(k, RUN_ID_DEFAULTS.get(k)) for k in run_id if k in r or k not in RUN_ID_UNRECORDED}
        differs = [k for k, v in recorded.items() if v != run_id[k]]
        if differs:
            k = differs[0]
            why = " torch threads per rollout, from --workers and this machine's cores," if k == "threads" else ""
            raise UserError(f"'{log}' holds episodes run with {k}={recorded[k]!r} (this run's"
                            f"{why}: {run_id[k]!r}); pass another --out, or the same settings to resume.")
        done[(r["task"], r["seed"])] = r
    output_dir(out, "evaluation results")
    todo = [(task, s) for task in tasks for s in seeds[task] if (task, s) not in done]
    rollout_keys = ("replan", "ensemble", "noise", "ensemble_dims", "arm_window")
    settings = {k: run_id[k] for k in rollout_keys}  # a worker's Policy
    bar = tqdm(total=len(tasks) * trials, initial=len(tasks) * trials - len(todo), desc=f"eval {cfg.model.variant}",
               unit="ep", disable=not progress)
    new, ok = [], sum(done[(t, s)]["success"] for t in tasks for s in seeds[t] if (t, s) in done)
    pool = None  # started at the first episode to run: a finished evaluation starts nothing
    try:
        pending = list(reversed(todo))
        inflight = 0
        while pending or inflight:
            while pending and inflight < workers:
                pool = pool or make_pool(workers, _EpisodeRunner, str(ckpt), str(dev), settings, run_id, condition,
                                         sim_settings, None if record_dir is None else str(record_dir), threads,
                                         make_env, policy if workers == 1 else None,
                                         None if trace_dir is None else str(trace_dir), what="eval")
                pool.submit(pending.pop())
                inflight += 1
            rec = pool.get()
            inflight -= 1
            append_jsonl(log, rec)
            new.append(rec)
            bar.update(1)
            ok += rec["success"]
            bar.set_postfix(success=f"{ok}/{bar.n}")
    finally:
        if pool is not None:  # on every way out (Ctrl-C or an error in the policy too)
            pool.close()
        bar.close()
    got = {**done, **{(r["task"], r["seed"]): r for r in new}}
    rows = [got[(task, s)] for task in tasks for s in seeds[task]]
    results = summarize(rows, tasks, cfg.model.variant, condition, str(ckpt))
    results["ckpt_step"] = int(ck["step"])
    ds = heldout_dataset(policy.model, policy.normalizer, ck["extra"].get("val_files", []))
    if ds is not None:  # opened once for both measurements
        try:
            heldout = heldout_forecast_mae(policy.model, ds, dev)
            errors = heldout_action_errors(policy.model, ds, dev, policy.replan)
        finally:
            ds.close()
        if heldout is not None:
            results["forecast_mae_heldout"] = heldout
        if errors is not None:
            results["action_error_heldout"] = errors
            results["action_frame"] = cfg.model.action_frame  # the units of those errors
    atomic_write_text(out / "results.json", json.dumps(results, indent=2))
    return results


def pick_best(scores: dict[int, int]) -> int:
    """step -> validation successes => the chosen step: the most successes, ties to the later step (the
    longer-trained one, and the one an unselected run would use)."""
    if not scores:
        raise ValueError("no candidates to choose from")
    return max(scores, key=lambda step: (scores[step], step))


def select_checkpoint(run_dir: str | Path, trials: int, steps: Sequence[int] | None = None,
                      tasks: Sequence[str] = TASKS, seed: int = VALIDATION_SEED, workers: int | None = None,
                      device: str = "auto", progress: bool = True, make_env: Callable | None = None) -> dict:
    """Checkpoint selection by closed-loop success on validation seeds, as diffusion_policy keeps its
    best checkpoints by rollout score, but on seeds that the final evaluation never uses.

    Validation loss does not rank checkpoints by what they do in closed loop (results/), so each
    snapshot that `train.keep_every` kept (`steps`: these only; None: all of them) is rolled out for
    `trials` episodes a task from `seed` with the checkpoint's default rollout, into
    `run_dir/select/step_NNNNNN/` (resumable, as `evaluate`). The one with the most successes
    (`pick_best`) is written to `run_dir/selected.pt` with those validation seeds in it, which
    `evaluate` then refuses; `run_dir/select.json` records every score. -> that record."""
    run = Path(run_dir).resolve()  # the episode logs key on the checkpoint's path: the same from any folder
    kept = snapshot_steps(run)
    if not kept:
        raise UserError(f"'{run}' holds no step snapshots (step_NNNNNN.pt); train with --set train.keep_every=1000 "
                        f"to keep them, then select.")
    steps = kept if steps is None else sorted(set(steps))
    missing = [s for s in steps if s not in kept]
    if missing:
        raise UserError(f"'{run}' has no snapshot of step {missing[0]}; it keeps steps {', '.join(map(str, kept))}.")
    cfg = foretac.checkpoint_config(foretac.read_checkpoint(snapshot_path(run, steps[-1])))
    if seed_blocks_overlap(seed, cfg.eval.seed):
        raise UserError(f"validation seeds from {seed} overlap the evaluation seeds from {cfg.eval.seed}; pass a "
                        f"--seed at least {SEED_BLOCK} away (default {VALIDATION_SEED}), so that the final "
                        f"evaluation is on episodes the selection never saw.")
    scores, results = {}, {}
    for step in steps:
        ckpt = snapshot_path(run, step)
        res = evaluate(ckpt, tasks, trials, run / "select" / ckpt.stem, seed=seed, device=device, workers=workers,
                       progress=progress, make_env=make_env)
        scores[step] = res["average"]["successes"]
        results[step] = {"successes": scores[step], "trials": res["average"]["trials"],
                         "tasks": {t: v["successes"] for t, v in res["tasks"].items()}}
    best = pick_best(scores)
    ck = foretac.read_checkpoint(snapshot_path(run, best))
    ck["extra"]["selection_seeds"] = sorted({*ck["extra"].get("selection_seeds", []), seed})  # bases of the blocks
    ck["extra"]["selected_from"] = {"step": best, "trials_per_task": trials, "tasks": list(tasks)}
    with atomic_path(run / "selected.pt") as tmp:
        torch.save(ck, tmp)
    record = {"selected_step": best, "selected": str(run / "selected.pt"), "trials_per_task": trials, "seed": seed,
              "tasks": list(tasks), "rule": "most validation successes; ties to the later step",
              "candidates": {str(s): results[s] for s in steps}}
    atomic_write_text(run / "select.json", json.dumps(record, indent=2))
    return record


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
    failures = {}  # task -> {reason: episodes}, from info["failure"] (older logs without it count as "unknown")
    for task in tasks:
        reasons = [r.get("info", {}).get("failure") or "unknown" for r in rows if r["task"] == task and not r["success"]]
        failures[task] = tally(reasons)
    res["failures"] = failures
    by_hidden = {task: b for task in tasks if (b := hidden_thirds([r for r in rows if r["task"] == task]))}
    if by_hidden:
        res["by_hidden"] = by_hidden
    fm = [(r["forecast_mae"], r["forecast_n"]) for r in rows if r.get("forecast_mae")]
    if fm:
        w = np.array([n for _, n in fm], np.float64)
        per_h = (np.array([m for m, _ in fm]) * w[:, None]).sum(0) / w.sum()
        res["forecast_mae_rollout"] = {"mean": float(per_h.mean()), "per_horizon": per_h.tolist(), "forecasts": int(w.sum())}
    return res


HIDDEN_THIRDS = ((-1.0, -1 / 3), (-1 / 3, 1 / 3), (1 / 3, 1.0))  # of `Task.hidden_feature`'s [-1, 1]


def hidden_thirds(rows: Sequence[dict]) -> dict | None:
    """Successes and failure reasons of one task's episodes in the low, middle and high third of its hidden
    variable's range (`Task.hidden_feature`: log scale for mass and stiffness; peg's signed offset puts the
    holes off to one side in the low third, to the other in the high one): where in the range a policy
    loses. Empty thirds are left out; None when an episode has no hidden variable (the real cell, old logs).

    -> {"name", "unit", "thirds": [{"third": 0 low .. 2 high, "feature": [lo, hi], "values": [min, max] (unit),
        "successes", "trials", "failures": {reason: episodes}}, ...]}"""
    if not rows or any("hidden" not in r for r in rows):
        return None
    thirds = []
    for i, (lo, hi) in enumerate(HIDDEN_THIRDS):
        last = i == len(HIDDEN_THIRDS) - 1
        rs = [r for r in rows if lo <= r["hidden"]["feature"] and (r["hidden"]["feature"] < hi or last)]
        if rs:
            values = [r["hidden"]["value"] for r in rs]
            thirds.append({"third": i, "feature": [round(lo, 4), round(hi, 4)], "values": [min(values), max(values)],
                           "successes": sum(r["success"] for r in rs), "trials": len(rs),
                           "failures": tally([r.get("info", {}).get("failure") or "unknown" for r in rs if not r["success"]])})
    return {"name": rows[0]["hidden"]["name"], "unit": rows[0]["hidden"]["unit"], "thirds": thirds}


def _num(x: float) -> str:
    """3 significant digits, without an exponent up to 6 digits: 0.687, 28.9, 3830."""
    return f"{x:.3g}" if abs(x) < 1000 else f"{x:.0f}"


def results_table(results: Sequence[dict]) -> str:
    """A Table-I-like text table: successes/trials per task and the average, each with its 95 % Wilson
    interval on the row below; then the forecast MAE of each result, one line per kind, the held-out
    action error per task, why its failed episodes failed (`info["failure"]`), and where in each task's
    hidden-variable range they lie (`hidden_thirds`)."""
    tasks = list(results[0]["tasks"])

    def ci(cell: dict) -> str:
        return f"[{round(100 * cell['ci95'][0])}, {round(100 * cell['ci95'][1])}]"

    rows, notes = [], []
    for r in results:
        a = r["average"]
        rows.append([r["variant"], r["condition"], *(f"{r['tasks'][t]['successes']}/{r['tasks'][t]['trials']}" for t in tasks),
                     f"{100 * a['rate']:.1f}%"])
        rows.append(["", "95% Wilson CI (%)", *(ci(r["tasks"][t]) for t in tasks), ci(a)])
        for key, what, unit in (("forecast_mae_heldout", "held-out episodes", "windows"), ("forecast_mae_rollout", "rollouts", "forecasts")):
            if key in r:
                f = r[key]
                n = f.get("windows", f.get("forecasts"))
                notes.append(f"{r['variant']} ({r['condition']}): forecast MAE on {what}: {f['mean']:.2e} (+5/+10/+15/+20: "
                             + ", ".join(f"{x:.2e}" for x in f["per_horizon"]) + f"; {n} {unit})")
        if "action_error_heldout" in r:
            arm = ("TCP x, y, z in mm, rotation x, y, z in mrad" if r.get("action_frame") == "tcp"
                   else "joints 1-6 in mrad")
            notes.append(f"{r['variant']}: held-out action error of the executed steps, median |error| ({arm} "
                         f"| gripper in % of its command range): " + "; ".join(
                             f"{t} " + " ".join(f"{1e3 * x:.2f}" for x in e["median_abs"][:-1])
                             + f" | {100 * e['median_abs'][-1]:.2f}%" for t, e in r["action_error_heldout"].items()))
        fails = "; ".join(f"{t} " + ", ".join(f"{n} {why}" for why, n in r["failures"][t].items())
                          for t in tasks if r.get("failures", {}).get(t))
        if fails:
            notes.append(f"{r['variant']} ({r['condition']}): failures: {fails}")
        for t, h in r.get("by_hidden", {}).items():
            cells = [f"{_num(c['values'][0])}..{_num(c['values'][1])} {c['successes']}/{c['trials']}"
                     + (" (" + ", ".join(f"{n} {why}" for why, n in c["failures"].items()) + ")" if c["failures"] else "")
                     for c in h["thirds"]]
            notes.append(f"{r['variant']} ({r['condition']}): {t} by {h['name']} ({h['unit']}), low to high third: "
                         + "; ".join(cells))
    return "\n".join([format_table(["variant", "condition", *tasks, "average"], rows, left=2), *notes])
