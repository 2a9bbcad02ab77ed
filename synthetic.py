"""Synthetic inputs for the tests and the speed benchmark, so neither needs the simulator.

- `make_dataset(folder)`: episodes in the real file format (data.py) whose actions follow the
  state and whose tactile input steps up halfway, so a model has something to learn.
- `synthetic_batch(cfg, B)`: one training batch of random tensors in the shapes the model reads.

Shape comments use the axis letters of the glossary at the top of foretac.py.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
import torch

import data
from common import INSTRUCTIONS, TASKS
from config import ModelConfig


def make_dataset(folder: str | Path, episodes_per_task: int = 2, steps: int = 40, image_size: int = 32, seed: int = 0,
                 tasks: Sequence[str] = TASKS, grip_command: bool = False) -> Path:
    """Write `episodes_per_task` episodes of `steps` steps per task into `folder` and index it -> folder.

    Episode e of task i has seed 1000·i + e; its state is a sine per joint plus a gripper that closes
    halfway, its action at t is the state at t+1, and its pads read noise until halfway, then +0.5.
    `grip_command`: the state also ends with the gripper command in force (the action at t-1, 0 at
    t = 0; S = 8), the closure stops at 0.6x it, and meta.json says so, as `collect --sim-set
    grip_command_state=true` writes.
    """
    rng = np.random.default_rng(seed)
    folder = Path(folder)
    for ti, task in enumerate(tasks):
        for e in range(episodes_per_task):
            s = 1000 * ti + e
            t = np.arange(steps, dtype=np.float32)[:, None]  # [T, 1]
            state = np.concatenate([np.sin(0.05 * t + np.arange(6) + e), (t > steps / 2).astype(np.float32)], 1)  # [T, S]
            actions = np.roll(state, -1, axis=0)  # [T, A]
            actions[-1] = state[-1]
            if grip_command:  # the fingers stop at the object short of the command: closure 0.6 x command
                state = np.concatenate([state, np.concatenate([[0.0], actions[:-1, 6]])[:, None]], 1)  # [T, 8]
                state[:, 6] *= 0.6
            tactile = np.clip(rng.random((steps, 2, 7, 4), dtype=np.float32) * 0.1
                              + (t[:, :, None, None] > steps / 2) * 0.5, 0, 1)  # [T, F, 7, 4]
            images = rng.integers(0, 256, (steps, 2, 3, image_size, image_size), dtype=np.uint8)  # [T, V, C, Hi, Wi]
            data.save_episode(folder / data.episode_name(task, s), {
                "images": images, "state": state, "actions": actions, "tactile": tactile, "task": task,
                "instruction": f"do the {task} task", "seed": s, "success": True, "env": "sim", "expert": "tactile",
                "interrupted": False})
    meta = data.index_folder(folder, env="sim", fps=60)
    if grip_command:
        data.write_metadata(folder, {**meta, "sim_config": {"grip_command_state": True}})
    return folder


def synthetic_batch(cfg: ModelConfig, B: int, seed: int = 0) -> dict:
    """A training batch of B random rows in the shapes of `cfg`, drawn from a generator seeded with `seed`."""
    g = torch.Generator().manual_seed(seed)
    s = cfg.image_size
    return {"images": torch.randint(0, 256, (B, cfg.n_cams, 3, s, s), dtype=torch.uint8, generator=g),  # [B, V, C, Hi, Wi]
            "instruction": [INSTRUCTIONS["peg"]] * B,
            "state": torch.rand(B, cfg.state_dim, generator=g) * 2 - 1,  # [B, S]
            "tactile": torch.rand(B, cfg.tactile_history, 2, 7, 4, generator=g),  # [B, K, F, 7, 4]
            "actions": torch.randn(B, cfg.horizon, cfg.action_dim, generator=g),  # [B, H, A]
            "actions_mask": torch.ones(B, cfg.horizon, dtype=torch.bool),  # [B, H]
            "tactile_future": torch.rand(B, len(cfg.forecast_offsets), 2, 7, 4, generator=g)}  # [B, O, F, 7, 4]
