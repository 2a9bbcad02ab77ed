"""collect: a scripted expert of the simulator records demonstrations into a data folder.

The episode files and meta.json it writes are the format of data.py; `train` reads them from there.

Design choices:
- The teacher is `tactile` by default: every decision of that script rests on what the policy
  observes (images, state, the pads), so a policy can learn it. The `oracle` reads the hidden
  variable itself and `nominal` ignores it; both stay available for comparisons. Every teacher
  makes DART detours (tasks.Expert), and the teacher is recorded per episode and in meta.json.
- Attempt j of a task uses the seed `attempt_seed(seed, task, j)`; attempts are handed out in order
  of j and never more than the episodes still missing, so the kept episodes are the first successful
  attempts whatever the number of workers. Failed attempts go to `attempts.jsonl`, each with its
  reason (`info["failure"]`), and are not retried on resume.
- `tail` > 0 records that many more steps of the teacher past a success (it ends the episode in sim), so
  that the chunks of the last frames are whole: without it a chip demonstration holds one step of the
  release, the step after which the chip touches nothing, and every chunk step past the end is masked out
  of the loss. A tail is cut before any step that fails the task.
- meta.json is written first with `finished: false` and the collect settings, so an interrupted run
  is resumed only with the same settings; the episodes already on disk count.
- workers > 1 are spawned processes (no fork: a forked pybullet parent is not safe to copy), each
  with its own env, fed one attempt at a time. They import this module, data.py and sim.py, and
  torch only with `--policy`.
- With `--policy` the learner's rollouts run on one torch thread in every worker, so that the episodes
  do not depend on the number of workers either (CPU float sums change with the thread count).
- `--perturb` makes bursts of the same timing from the teacher's own action, displaced (`PerturbedBursts`):
  recoveries in contact without a trained policy. Its draws come from the attempt seed as well.
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
from tqdm import tqdm

import sim
from kinematics import tcp_pose, ur_ik
from common import CONDITIONS, TASKS, UserError, append_jsonl, make_pool, output_dir, tally, to_dict, usable_cores
from tasks import MODES
from data import (ARRAY_KEYS, FORMAT_VERSION, FPS, META_NAME, cell_difference, check_format_version, episode_name,
                  load_episode, make_episode, save_episode, write_metadata)

ATTEMPTS_NAME = "attempts.jsonl"  # one line per finished collect attempt, appended as it goes
ATTEMPTS_PER_TASK = 100_000  # seed block of one task; also the upper bound on attempts per task
MAX_IMAGE_SIZE = 256  # px: 600 steps x 2 cameras x 256² RGB = 236 MB held per episode and worker
MAX_TAIL = 100  # steps past a success that `collect --tail` may record: five chunks
MAX_PERTURB_MM = 20.0  # largest grasp-point offset of `collect --perturb-mm`: a task's working area is a few cm
MAX_SEED = 1000  # `collect --seed` below it keeps every attempt seed below 10⁹, where evaluation seeds start


def attempt_seed(seed: int, task: str, attempt: int) -> int:
    """Sim seed of attempt `attempt` (0, 1, ...) of `task` in a collect run with base `seed`.

    Seeds of `collect --seed s` lie in [s * 10**6, s * 10**6 + 4 * 10**5): one block per task, so no two
    episodes of a dataset share a seed, and evaluation can keep clear of them (e.g. seeds >= 10**9).
    """
    if task not in TASKS:
        raise UserError(f"unknown task '{task}'; the tasks are {', '.join(TASKS)} (or 'all').")
    if seed < 0:
        raise UserError(f"--seed must be >= 0, got {seed}.")
    if not 0 <= attempt < ATTEMPTS_PER_TASK:
        raise ValueError(f"attempt {attempt} outside [0, {ATTEMPTS_PER_TASK})")
    return seed * 10 * ATTEMPTS_PER_TASK + TASKS.index(task) * ATTEMPTS_PER_TASK + attempt


class _BurstTiming:
    """When bursts start and how long they last, shared by the burst drivers: a burst starts at a step outside
    one with probability share / (mean length x (1 - share)), so that the expected fraction of an episode's
    steps inside bursts is `share` and the gaps between bursts average about mean length x (1 - share) / share
    steps. A driver has reset(seed) before an episode, begin() when a burst starts, drive(obs, action) -> the
    executed action [A] inside one, follow(obs) outside one, and `count_key`, the episode key counting its steps."""

    share: float
    length: tuple[int, int]

    def start_probability(self) -> float:
        mean = sum(self.length) / 2
        return self.share / (mean * (1.0 - self.share))


@dataclasses.dataclass
class PolicyBursts(_BurstTiming):
    """On-policy detours for `collect --policy` (DAgger, Ross et al. 2011, with the teacher as the expert
    that labels): at random moments a trained policy takes the arm for `length` steps while the teacher
    keeps running its script on the same observations; the executed action is the policy's, the recorded
    one the teacher's. After a burst the teacher's own action is executed again and leads the arm back to
    its plan, so an episode shows the states the learner drives into and the teacher's way out of them.

    `policy`: reset(seed), observe(obs), act(obs) -> action [A] (evaluate.Policy). `share`: the expected
    fraction of an episode's steps under the policy (`_BurstTiming`).
    """

    policy: Any
    share: float
    length: tuple[int, int] = (10, 30)  # steps of one burst, drawn uniformly (inclusive): 0.17-0.5 s at 60 Hz
    count_key = "policy_steps"

    def reset(self, seed: int) -> None:
        self.policy.reset(seed)

    def begin(self) -> None:
        pass

    def drive(self, obs: dict, action: np.ndarray, free: bool = False) -> np.ndarray:
        return np.asarray(self.policy.act(obs), dtype=np.float32)  # [A], the learner's

    def follow(self, obs: dict) -> None:
        self.policy.observe(obs)  # its history (tactile window, chunks) stays that of the episode


@dataclasses.dataclass
class PerturbedBursts(_BurstTiming):
    """Scripted detours everywhere, contact included, for `collect --perturb`: for a burst the teacher's own
    action is executed displaced by an offset drawn at the burst's start and held to its end, `tcp_mm` mm of
    the grasp point in a random direction (its vertical part a quarter) and `grip_mm` mm of finger travel either
    way, while the recorded action stays the teacher's (DART, Laskey et al. 2017). Unlike the free-space
    detours of `tasks.Expert`, these also press deeper into a board, squeeze a chip harder or softer, push a
    peg against the hole's rim: the sort of error a learned policy makes in contact, with the teacher's
    answer to it, and without a trained policy to make it. `grip_per_m`: gripper command per metre of finger
    travel (2 / stroke), set from the cell. Its draws come from the episode seed, on a stream of their own.

    `free_mm`: while the teacher is in a free-space move (`tasks.Expert.free_space`, the moves on which it may
    make its own detours), the grasp point is displaced this far instead, along the same direction: a
    learner's errors there can be several millimetres (a long approach that falls short), in contact they
    are a millimetre or two, and DART's noise is meant to match the learner's errors where they happen."""

    share: float
    length: tuple[int, int] = (10, 30)
    tcp_mm: tuple[float, float] = (0.5, 2.0)
    grip_mm: tuple[float, float] = (0.25, 1.5)
    grip_per_m: float = 2 / 0.085
    free_mm: tuple[float, float] | None = None
    count_key = "perturbed_steps"

    def settings(self) -> dict:
        """What meta.json records of these bursts, and what `from_settings` rebuilds them from (`free_mm` only
        when set, so that folders collected without it resume as before; `grip_per_m` comes from the cell)."""
        d = {"share": self.share, "length": list(self.length), "tcp_mm": list(self.tcp_mm), "grip_mm": list(self.grip_mm)}
        return d if self.free_mm is None else {**d, "free_mm": list(self.free_mm)}

    @classmethod
    def from_settings(cls, d: dict) -> "PerturbedBursts":
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})

    def reset(self, seed: int) -> None:
        self.rng = np.random.default_rng([seed, 3])
        self.offset, self.free_offset, self.grip_offset = np.zeros(3), np.zeros(3), 0.0  # [3] m, [3] m, command

    def begin(self) -> None:
        d = self.rng.normal(size=3)
        d[2] *= 0.25  # mostly sideways, so that a burst seldom drives a held object into the surface below it
        self.offset = d * self.rng.uniform(*self.tcp_mm) * 1e-3 / np.linalg.norm(d)  # [3] m
        self.grip_offset = float(self.rng.choice((-1.0, 1.0)) * self.rng.uniform(*self.grip_mm) * 1e-3 * self.grip_per_m)
        # drawn last, so that without free_mm the draws above are those of older folders
        self.free_offset = (self.offset if self.free_mm is None else
                            d * self.rng.uniform(*self.free_mm) * 1e-3 / np.linalg.norm(d))  # [3] m

    def drive(self, obs: dict, action: np.ndarray, free: bool = False) -> np.ndarray:
        q = np.asarray(action[:6], dtype=float)  # [6] the teacher's joint targets
        p, R = tcp_pose(q)  # [3], [3, 3]
        offset = self.free_offset if free else self.offset  # [3] m
        return np.append(ur_ik(p + offset, R, q), action[6] + self.grip_offset).astype(np.float32)  # [A]

    def follow(self, obs: dict) -> None:
        pass


def record_attempt(env: Any, expert: Any, task: str, seed: int, teacher: str, tail: int = 0,
                   bursts: PolicyBursts | PerturbedBursts | None = None) -> dict:
    """Roll the expert out once from `seed`; the episode pairs the observation at t with the expert's action
    at t: the one applied, or its `label` where the expert records another (its DART detours).
    `teacher` names the expert in the episode file; after a success, `tail` more steps are recorded
    (module docstring), up to the first step that fails the task. With `bursts` a policy or a perturbation
    drives some steps (`PolicyBursts`, `PerturbedBursts`; their timing comes from the seed), the recorded
    actions stay the teacher's, and the episode dict also holds the number of steps driven so, under the
    driver's `count_key` (`policy_steps`, `perturbed_steps`). `failure` says why an
    unsuccessful attempt failed (the task's `info["failure"]`; "unknown" from an env that gives none); None
    on success."""
    obs, info = env.reset(seed=seed)
    expert.reset()
    instruction = str(obs["instruction"])
    frames: dict[str, list[np.ndarray]] = {k: [] for k in ARRAY_KEYS}
    if bursts is not None:
        rng = np.random.default_rng([seed, 2])  # burst timing; the env's and the teacher's streams are their own
        bursts.reset(seed)
        p_start, (lo, hi) = bursts.start_probability(), bursts.length
    left, burst_steps = 0, 0  # steps left in the present burst; steps driven in bursts

    def step(obs: dict, may_burst: bool = True) -> tuple:
        nonlocal left, burst_steps
        action = np.asarray(expert.act(obs), dtype=np.float32)  # [A], executed unless a burst is on
        label = np.asarray(getattr(expert, "label", action), dtype=np.float32)  # [A], recorded (DART)
        if bursts is not None:
            if left == 0 and may_burst and rng.random() < p_start:
                left = int(rng.integers(lo, hi + 1))
                bursts.begin()
            if left > 0:
                # [A], executed; the label stays the teacher's
                action = bursts.drive(obs, action, free=bool(getattr(expert, "free_space", False)))
                left, burst_steps = left - 1, burst_steps + 1
            else:
                bursts.follow(obs)
        # Copies: an env may hand out the same buffers every step.
        frames["images"].append(np.array(obs["images"], dtype=np.uint8))  # [V, C, Hi, Wi]
        frames["state"].append(np.array(obs["state"], dtype=np.float32))  # [S]
        frames["tactile"].append(np.array(obs["tactile"], dtype=np.float32))  # [F, 7, 4]
        frames["actions"].append(label.copy())
        return env.step(action)

    for _ in range(env.max_steps):
        obs, _, terminated, truncated, info = step(obs)
        if terminated or truncated:
            break
    success = bool(info.get("success", False))
    left = 0  # a tail is the teacher's alone
    for _ in range(tail if success else 0):
        obs, *_, after = step(obs, may_burst=False)
        if after.get("failed"):  # the tail shows only what keeps the task done
            for k in ARRAY_KEYS:
                frames[k].pop()
            break
    ep = make_episode(frames, task=task, instruction=instruction, seed=seed, success=success, env="sim",
                      expert=teacher)
    ep["failure"] = None if success else str(info.get("failure") or "unknown")  # not saved: attempts.jsonl
    if bursts is not None:
        ep[bursts.count_key] = burst_steps
    return ep


def _policy_settings(path: str | os.PathLike, share: float, image_size: int, sim_changed: dict) -> dict:
    """Check `collect --policy` before any folder is made; the runners' policy settings, with the
    checkpoint's sha256 for meta.json."""
    if not isinstance(share, (int, float)) or not 0.0 < share <= 0.75:
        raise UserError(f"--policy-share must lie in (0, 0.75], got {share!r}: it is the fraction of steps the policy "
                        f"drives, and the teacher needs the rest to lead the arm back.")
    import torch  # only when a policy is asked for

    import foretac
    from evaluate import Policy, trained_sim_settings

    model, cfg, ck = foretac.load_checkpoint(path)  # missing / corrupted / other format / misfit -> UserError
    Policy.from_loaded(model, cfg, ck, torch.device("cpu"))  # its eval settings -> UserError
    m = cfg.model
    if m.image_size != image_size:
        raise UserError(f"checkpoint '{path}' sees {m.image_size}-px images but --image-size is {image_size}; "
                        f"collect with --image-size {m.image_size}.")
    here = json.loads(json.dumps(to_dict(sim.config_from(sim_changed))))
    trained = json.loads(json.dumps(trained_sim_settings(ck)))  # the full sim.SimConfig of its training data
    field = cell_difference(trained, here, to_dict(sim.SimConfig()))
    if field:
        raise UserError(f"checkpoint '{path}' was trained on another cell ({field}={trained.get(field)!r}, here "
                        f"{here.get(field)!r}); pass the --sim-set values its training data was collected with.")
    return {"ckpt": str(path), "sha256": _sha256(path), "share": float(share)}


def _sha256(path: str | os.PathLike) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


class _AttemptRunner:
    """Runs attempts in one process, keeping the env of the current task (closed when the task changes)."""

    def __init__(self, factory: Callable, condition: str, image_size: int, out: Path, teacher: str, tail: int = 0,
                 policy: dict | None = None, perturb: dict | None = None):
        self.factory, self.condition, self.image_size, self.out, self.teacher = factory, condition, image_size, out, teacher
        self.tail = tail
        self.task, self.env, self.expert = None, None, None
        self.bursts = None
        if policy is not None:  # torch only where a policy drives: plain collection never imports it
            import torch

            import evaluate
            torch.set_num_threads(1)  # the same floats for any --workers (module docstring)
            loaded = evaluate.Policy.from_checkpoint(policy["ckpt"], torch.device("cpu"))
            if _sha256(policy["ckpt"]) != policy["sha256"]:
                raise UserError(f"checkpoint '{policy['ckpt']}' changed while collecting; rerun when it is written.")
            self.bursts = PolicyBursts(loaded, policy["share"])
        elif perturb is not None:
            self.bursts = PerturbedBursts.from_settings(perturb)

    def run(self, job: tuple[str, int, int]) -> dict:
        task, attempt, seed = job
        if task != self.task:
            self.close()
            self.env, self.expert = self.factory(task, self.condition, self.image_size)
            self.task = task
            if isinstance(self.bursts, PerturbedBursts):  # finger travel -> command, by this cell's stroke
                self.bursts.grip_per_m = 2.0 / self.env.cfg.stroke
        ep = record_attempt(self.env, self.expert, task, seed, self.teacher, self.tail, self.bursts)
        name = None
        if ep["success"]:
            name = episode_name(task, seed)
            save_episode(self.out / name, ep)
        config = getattr(self.env, "config", None) or getattr(self.env, "cfg", None)
        r = {"task": task, "attempt": attempt, "seed": seed, "success": ep["success"], "file": name,
             "steps": int(ep["state"].shape[0]),
             "env_config": to_dict(config) if dataclasses.is_dataclass(config) else None}
        if self.bursts is not None:
            r[self.bursts.count_key] = ep[self.bursts.count_key]
        if not ep["success"]:
            r["failure"] = ep["failure"]
        return r

    def close(self) -> None:
        if self.env is not None:
            self.env.close()
        self.task, self.env, self.expert = None, None, None


def _read_meta_raw(out: Path) -> dict | None:
    """meta.json of a folder being collected into, finished or not (None if there is none)."""
    path = out / META_NAME
    if not path.is_file():
        return None
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise UserError(f"'{path}' is corrupted ({e}); delete it and rerun the same collect command.") from None
    if not isinstance(meta, dict) or "settings" not in meta:
        raise UserError(f"'{path}' was not written by collect; pass another --out.")
    return meta


def _read_attempt_log(path: Path) -> list[dict]:
    """Records of attempts.jsonl; a last line cut short by a crash is ignored."""
    if not path.is_file():
        return []
    records = []
    for line in path.read_text().splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return records


def collect(tasks: Sequence[str], episodes: int, out: str | os.PathLike, workers: int = 1, seed: int = 0,
            condition: str = "normal", image_size: int = 64, progress: bool = True,
            env_factory: Callable[[str, str, int], tuple[Any, Any]] = sim.env_and_expert,
            max_attempts_factor: int = 3, sim_config: dict | None = None, expert: str = "tactile",
            tail: int = 0, policy: str | os.PathLike | None = None, policy_share: float = 0.25,
            perturb: float | None = None, perturb_mm: tuple[float, float] | None = None,
            perturb_free_mm: tuple[float, float] | None = None) -> dict:
    """Record `episodes` successful demonstrations of `expert` (tasks.MODES) for each task into `out`
    and write meta.json.

    Resumable: episode files already in `out` count, failed attempts logged in attempts.jsonl are not
    retried. At most `max_attempts_factor * episodes` attempts are made per task; a task that stays
    short ends in a UserError after meta.json is written. `env_factory(task, condition, image_size)`
    returns `(env, expert)`; it must be importable by name (it is sent to spawned workers).
    `sim_config` overrides `sim.SimConfig` fields for the default factory (e.g. {"pose_scale": 0.0}).
    `tail` steps of the teacher are recorded past each success (module docstring).
    `policy`: a checkpoint of `cli.py train` that drives `policy_share` of the steps in bursts while the
    teacher labels them (`PolicyBursts`); only episodes that still succeed are kept, as always. `perturb`:
    instead of a policy, the teacher's own action displaced in bursts over that expected share of the steps
    (`PerturbedBursts`); `perturb_mm` (lo, hi) replaces its default grasp-point offsets of 0.5-2 mm, and
    `perturb_free_mm` (lo, hi) sets other ones for the teacher's free-space moves (`PerturbedBursts.free_mm`).
    Returns a summary: per task episodes / attempts / expert success rate, and the timing.
    """
    tasks = list(dict.fromkeys(tasks))
    if not tasks:
        raise UserError("no task given; pass --tasks peg,chip,cap,wipe or --tasks all.")
    for task in tasks:
        attempt_seed(seed, task, 0)  # unknown task / bad seed -> UserError
    if episodes < 1:
        raise UserError(f"--episodes must be >= 1, got {episodes}.")
    if not isinstance(tail, int) or not 0 <= tail <= MAX_TAIL:
        raise UserError(f"--tail must be a whole number of steps in 0..{MAX_TAIL} (a chunk is 20), got {tail!r}.")
    cores = usable_cores()
    if not 1 <= workers <= max(2, cores):
        raise UserError(f"--workers must lie in 1..{max(2, cores)} on this machine ({cores} CPU cores), got {workers}: "
                        f"each worker is a simulator process that keeps one core busy, so more only cost memory.")
    if seed >= MAX_SEED:
        raise UserError(f"--seed must be below {MAX_SEED}, got {seed}: the seeds of a collection (seed·10⁶ + …) must "
                        f"stay below the evaluation seeds, which start at 10⁹.")
    if max_attempts_factor * episodes > ATTEMPTS_PER_TASK:
        raise UserError(f"--episodes {episodes} is too many; at most {ATTEMPTS_PER_TASK // max_attempts_factor} a task.")
    if not 8 <= image_size <= MAX_IMAGE_SIZE:
        raise UserError(f"--image-size must lie in 8..{MAX_IMAGE_SIZE}, got {image_size}: an episode keeps "
                        f"every frame of both cameras in memory until it is written (the model uses 64).")
    sim_changed: dict = {}
    sim_env = env_factory is sim.env_and_expert
    if not isinstance(expert, str) or not expert:
        raise UserError(f"--expert must name a teacher, got {expert!r}.")
    if sim_env:
        if expert not in MODES:
            raise UserError(f"unknown expert '{expert}'; choose from {', '.join(MODES)}.")
        if condition not in CONDITIONS:
            raise UserError(f"unknown condition '{condition}'; the conditions are {', '.join(CONDITIONS)}.")
        if sim_config:  # a bad key fails here, before any folder is made
            sc, default = to_dict(sim.config_from(sim_config)), to_dict(sim.SimConfig())
            # recorded: only the fields that differ from the defaults, as JSON reads them back
            sim_changed = json.loads(json.dumps({k: v for k, v in sorted(sc.items()) if v != default[k]}))
        env_factory = functools.partial(sim.env_and_expert, sim_config=dict(sim_config or {}), expert=expert)
    elif sim_config:
        raise UserError("sim_config only applies to the simulator; pass it without a custom env_factory.")
    if (perturb_mm is not None or perturb_free_mm is not None) and perturb is None:
        raise UserError("--perturb-mm and --perturb-free-mm size the bursts of --perturb; pass --perturb SHARE with "
                        "them, or drop them.")
    if policy is not None and perturb is not None:
        raise UserError("--perturb and --policy both drive the arm in bursts; pass one of them.")
    policy_run = None
    if policy is not None:
        if not sim_env:
            raise UserError("--policy drives the simulator's arm; it does not apply with a custom env_factory.")
        policy_run = _policy_settings(policy, policy_share, image_size, sim_changed)
    perturb_run = None
    if perturb is not None:
        if not sim_env:
            raise UserError("--perturb displaces the simulator teacher's actions; it does not apply with a custom "
                            "env_factory.")
        if isinstance(perturb, bool) or not isinstance(perturb, (int, float)) or not 0.0 < perturb <= 0.75:
            raise UserError(f"--perturb must lie in (0, 0.75], got {perturb!r}: it is the fraction of steps in "
                            f"perturbed bursts, and the teacher needs the rest to lead the arm back.")
        sizes = {}
        for key, flag, mm in (("tcp_mm", "--perturb-mm", perturb_mm), ("free_mm", "--perturb-free-mm", perturb_free_mm)):
            if mm is not None:
                lo, hi = (float(x) for x in mm)
                if not (0.0 < lo <= hi <= MAX_PERTURB_MM):
                    raise UserError(f"{flag} must be LO,HI with 0 < LO <= HI <= {MAX_PERTURB_MM:g} (millimetres of "
                                    f"the grasp point), got {lo:g},{hi:g}.")
                sizes[key] = (lo, hi)
        perturb_run = PerturbedBursts(float(perturb), **sizes).settings()
    # the episode key counting the steps driven in bursts (None: no bursts)
    count_key = (PolicyBursts.count_key if policy_run is not None else
                 PerturbedBursts.count_key if perturb_run is not None else None)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out '{out}' is a file; pass a folder.")
    output_dir(out, "demonstrations")
    cap = max_attempts_factor * episodes
    # meta.json is written first with finished=false, so a resumed run cannot mix settings either.
    settings = {"env": "sim", "seed": seed, "condition": condition, "image_size": image_size, "expert": expert}
    if sim_changed:  # recorded only when some field differs from the defaults
        settings["sim"] = sim_changed
    if tail:  # recorded only when set, so that folders collected without one resume as before
        settings["tail"] = tail
    if policy_run is not None:  # the checkpoint by content: a retrained file at the same path is another policy
        settings["policy"] = {k: policy_run[k] for k in ("sha256", "share")}
    if perturb_run is not None:
        settings["perturb"] = perturb_run
    old = _read_meta_raw(out)
    if old is not None:
        check_format_version(old.get("format_version"), out / META_NAME)
        have = old.get("settings", {})
        for k in sorted(set(settings) | set(have)):
            if have.get(k) != settings.get(k):
                raise UserError(f"'{out}' already holds demonstrations collected with {k}={have.get(k)!r} (you asked "
                                f"for {settings.get(k)!r}); pass another --out, or the same arguments to resume.")
    else:
        write_metadata(out, {"format_version": FORMAT_VERSION, "settings": settings, "finished": False, "episodes": []})

    # Where each task stands: attempts with a whole file, attempts logged as failures.
    log_path = out / ATTEMPTS_NAME
    log = {(r["task"], r["attempt"]): r for r in _read_attempt_log(log_path)
           if r.get("task") in TASKS and r.get("seed") == attempt_seed(seed, r["task"], r["attempt"])}
    present = set(os.listdir(out))
    succeeded = {t: [j for j in range(cap) if episode_name(t, attempt_seed(seed, t, j)) in present] for t in tasks}
    failed = {t: {j for (lt, j), r in log.items() if lt == t and not r["success"] and j < cap} for t in tasks}
    next_j = {t: 0 for t in tasks}
    inflight = {t: 0 for t in tasks}

    def next_job() -> tuple[str, int, int] | None:
        # Hand out attempts in order of j, never more than the episodes still missing (see module docstring).
        for t in tasks:
            while len(succeeded[t]) + inflight[t] < episodes and next_j[t] < cap:
                j = next_j[t]
                next_j[t] += 1
                if j in failed[t] or j in succeeded[t]:
                    continue
                inflight[t] += 1
                return t, j, attempt_seed(seed, t, j)
        return None

    start_have = sum(min(len(v), episodes) for v in succeeded.values())
    bar = tqdm(total=episodes * len(tasks), initial=start_have, unit="ep", desc="collect", disable=not progress,
               dynamic_ncols=True)
    n_run = n_ok = 0
    env_config = old.get("sim_config") if old else None
    t0 = time.perf_counter()
    args = (env_factory, condition, image_size, out, expert, tail, policy_run, perturb_run)
    pool = None  # started at the first attempt: a finished run starts nothing
    try:
        pending = 0
        while True:
            while pending < workers and (job := next_job()) is not None:
                pool = pool or make_pool(workers, _AttemptRunner, *args, what="collect")
                pool.submit(job)
                pending += 1
            if pending == 0:
                break
            r = pool.get()
            pending -= 1
            t = r["task"]
            inflight[t] -= 1
            cfg = r.pop("env_config", None)
            env_config = env_config or cfg
            append_jsonl(log_path, r)
            log[(t, r["attempt"])] = r
            (succeeded[t].append if r["success"] else failed[t].add)(r["attempt"])
            n_run, n_ok = n_run + 1, n_ok + int(r["success"])
            bar.update(int(r["success"]))
            bar.set_postfix(expert=f"{n_ok / n_run:.0%}", attempts=n_run)
    finally:
        if pool is not None:
            pool.close()
        bar.close()
    seconds = time.perf_counter() - t0

    # meta.json: tasks collected before under the same settings but not asked for now are kept.
    kept_old = [e for e in (old or {}).get("episodes", []) if e["task"] not in tasks]
    new = []
    for t in tasks:
        for j in sorted(succeeded[t])[:episodes]:
            s = attempt_seed(seed, t, j)
            steps = log.get((t, j), {}).get("steps")
            if steps is None:  # file from a run whose log was lost
                steps = int(load_episode(out / episode_name(t, s), keys=("state",))["state"].shape[0])
            entry = {"file": episode_name(t, s), "task": t, "seed": s, "attempt": j, "steps": steps, "expert": expert}
            if count_key is not None and count_key in log.get((t, j), {}):
                entry[count_key] = log[(t, j)][count_key]
            new.append(entry)
    per_task = dict((old or {}).get("tasks", {}))
    for t in tasks:
        tried = sorted(set(succeeded[t]) | failed[t])
        per_task[t] = {"target": episodes, "episodes": min(len(succeeded[t]), episodes), "attempts": len(tried),
                       "failed_seeds": sorted(attempt_seed(seed, t, j) for j in failed[t]),
                       # reasons from attempts.jsonl; "unknown" for lines logged before they were kept
                       "failures": tally([log.get((t, j), {}).get("failure") or "unknown" for j in sorted(failed[t])])}
    probe = load_episode(out / new[0]["file"], keys=("images", "state", "actions", "tactile")) if new else None
    meta = {
        "format_version": FORMAT_VERSION, "fps": FPS, "env": "sim", "settings": settings, "finished": True,
        "image_size": image_size, "condition": condition,
        "n_cams": int(probe["images"].shape[1]) if probe else None,
        "state_dim": int(probe["state"].shape[1]) if probe else None,
        "action_dim": int(probe["actions"].shape[1]) if probe else None,
        "tactile_shape": list(probe["tactile"].shape[1:]) if probe else None,
        "sim_config": env_config, "tasks": per_task,
        "episodes": sorted(kept_old + new, key=lambda e: (e["task"], e["seed"])),
    }
    write_metadata(out, meta)
    summary = {"out": str(out), "seconds": seconds, "attempts_run": n_run, "successes_run": n_ok,
               "episodes_per_s": n_ok / seconds if seconds > 0 else 0.0,
               "tasks": {t: {"episodes": per_task[t]["episodes"], "attempts": per_task[t]["attempts"],
                             "success_rate": (len(succeeded[t]) / max(1, len(succeeded[t]) + len(failed[t]))),
                             "failures": per_task[t]["failures"]}
                         for t in tasks}}
    short = [t for t in tasks if per_task[t]["episodes"] < episodes]
    if short:
        t = short[0]
        who = f"the {expert} expert" + (f" with the policy driving {policy_share:.0%} of the steps" if policy_run else
                                        f" perturbed in {perturb:.0%} of the steps" if perturb_run else "")
        fix = ("a lower --policy-share or a better policy" if policy_run else "a lower --perturb" if perturb_run
               else "check the simulator")
        raise UserError(f"{who} succeeded in only {per_task[t]['episodes']} of {per_task[t]['attempts']} "
                        f"attempts on task '{t}' (cap {cap}); the episodes so far are kept in '{out}', "
                        f"try {fix}, or ask for fewer --episodes.")
    return summary


