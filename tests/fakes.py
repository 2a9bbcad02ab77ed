"""Synthetic episodes in the real file format, for tests that need a data folder but not the simulator."""
from __future__ import annotations

from pathlib import Path

import numpy as np

import data

TASKS = ("peg", "chip", "cap", "wipe")


def make_dataset(folder: Path, episodes_per_task: int = 2, steps: int = 40, image_size: int = 32, seed: int = 0,
                 tasks=TASKS) -> Path:
    """Episodes whose actions follow the state and the tactile input, so a model can learn something."""
    rng = np.random.default_rng(seed)
    folder = Path(folder)
    for ti, task in enumerate(tasks):
        for e in range(episodes_per_task):
            s = 1000 * ti + e
            t = np.arange(steps, dtype=np.float32)[:, None]
            state = np.concatenate([np.sin(0.05 * t + np.arange(6) + e), (t > steps / 2).astype(np.float32)], 1)
            actions = np.roll(state, -1, axis=0)
            actions[-1] = state[-1]
            tactile = np.clip(rng.random((steps, 2, 7, 4), dtype=np.float32) * 0.1 + (t[:, :, None, None] > steps / 2) * 0.5, 0, 1)
            images = rng.integers(0, 256, (steps, 2, 3, image_size, image_size), dtype=np.uint8)
            data.save_episode(folder / data.episode_name(task, s), {
                "images": images, "state": state, "actions": actions, "tactile": tactile, "task": task,
                "instruction": f"do the {task} task", "seed": s, "success": True, "env": "sim", "interrupted": False})
    data.index_folder(folder, env="sim", fps=60)
    return folder
