"""Demonstrations on disk, the dataset `train` reads, and the normalization statistics.

Shape comments use the axis letters of the glossary at the top of foretac.py; here T is the time
steps of one episode and N the rows of a dataset (all steps of all its episodes, back to back).

Design choices:
- One compressed `.npz` per episode, written to a temporary name and renamed, so an interrupted
  recording leaves only whole files. `meta.json` beside them records how they were made; `train`
  checks it. A file that fails to load is named in a one-sentence `UserError`, and so is a folder
  or a file of another format version: there is no conversion, the demonstrations are collected again.
- Training reads a cache made once per set of episode files: images decompressed into one flat
  uint8 file read with `os.preadv` (no memory map, so the pages stay in the page cache and not in
  the resident set of the trainer), the small arrays held in memory already normalized. A batch is
  one vectorized index per array (`EpisodeDataset.get_batch`).
- Normalization follows pi0.5: quantiles q01/q99 per dimension map to [-1, 1]; see `Normalizer`.
- Delta actions (openpi): the first `JOINTS` action dims of a chunk may be taken relative to the
  joints at t (`to_delta` / `from_delta`), or replaced by the TCP pose relative to the TCP at t
  (`to_tcp_delta` / `from_tcp_delta`, `ModelConfig.action_frame`); `chunk_to_model` /
  `chunk_from_model` are the one place that chooses.
- torch is imported only by the functions that build tensors, so processes that only record
  demonstrations (collect.py's workers) stay small.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import tempfile
import time
import zipfile
import zlib
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

import kinematics
from common import JOINTS, UserError, atomic_path, atomic_write_text

FORMAT_VERSION = 4  # of the episode files and meta.json; files of any other version are refused
FPS = 60  # control rate of the sim and of the paper's demonstrations
META_NAME = "meta.json"
CACHE_NAME = ".cache"  # folder beside the episodes holding the decompressed training cache
ARRAY_KEYS = ("images", "state", "actions", "tactile")
SCALAR_KEYS = ("task", "instruction", "seed", "success", "env", "expert", "interrupted", "format_version")
HUMAN = "human"  # the `expert` of demonstrations a person recorded on the real cell


# ---------------------------------------------------------------------------------------------
# episode files
# ---------------------------------------------------------------------------------------------
def episode_name(task: str, seed: int) -> str:
    """File name of the episode of `task` recorded from sim seed `seed`."""
    return f"{task}_{seed:06d}.npz"


def _corrupt(path: Path, why: str) -> str:
    return f"episode file '{path}' is corrupted or truncated ({why}); delete it and rerun collect to regenerate it."


def check_format_version(version: Any, where: str | os.PathLike) -> None:
    """Raise a UserError unless `version`, read from the meta.json or episode file `where`, is FORMAT_VERSION."""
    if version != FORMAT_VERSION:
        raise UserError(f"'{where}' has format version {version!r} but this code reads only version "
                        f"{FORMAT_VERSION}; collect the demonstrations again into a new folder.")


def episode_problem(ep: dict, keys: Sequence[str] = ARRAY_KEYS) -> str | None:
    """Describe the first thing wrong with an episode dict (arrays in `keys` + all scalars), or None."""
    missing = [k for k in (*keys, *SCALAR_KEYS) if k not in ep]
    if missing:
        return f"missing {', '.join(missing)}"
    want_ndim = {"images": 5, "state": 2, "actions": 2, "tactile": 4}  # [T,V,C,Hi,Wi] [T,S] [T,A] [T,F,7,4]
    lengths = set()
    for k in keys:
        a = ep[k]
        if not isinstance(a, np.ndarray) or a.ndim != want_ndim[k]:
            return f"'{k}' should be a {want_ndim[k]}-d array, got shape {getattr(a, 'shape', None)}"
        if a.dtype != (np.uint8 if k == "images" else np.float32):
            return f"'{k}' has dtype {a.dtype}"
        if k != "images" and not np.isfinite(a).all():
            return f"'{k}' holds NaN or inf"
        lengths.add(a.shape[0])
    if "images" in keys and ep["images"].shape[2] != 3:
        return f"'images' should be [T, cameras, 3, height, width], got {ep['images'].shape}"
    if len(lengths) > 1 or 0 in lengths:
        return f"arrays have lengths {sorted(lengths)}; they must share one length >= 1"
    for k, kind in (("task", str), ("instruction", str), ("env", str), ("expert", str), ("seed", int), ("format_version", int),
                    ("success", bool), ("interrupted", bool)):
        if not isinstance(ep[k], kind) or (kind is int and isinstance(ep[k], bool)):
            return f"'{k}' should be a {kind.__name__}, got {ep[k]!r}"
    if ep["env"] not in ("sim", "real"):
        return f"'env' is {ep['env']!r}, not 'sim' or 'real'"
    if ep["format_version"] != FORMAT_VERSION:
        return f"format version {ep['format_version']}, not this code's {FORMAT_VERSION}"
    return None


def make_episode(frames: dict[str, Sequence[np.ndarray]], *, task: str, instruction: str, seed: int, success: bool,
                 env: str, expert: str, interrupted: bool = False) -> dict:
    """The episode dict of the file format from per-step frames, for every recorder (sim and real).
    `expert` names the teacher: a scripted controller of tasks.MODES, or HUMAN.

    frames: {"images": T x [V, C, Hi, Wi] uint8, "state": T x [S], "actions": T x [A], "tactile": T x [F, 7, 4]},
    where action t is the one recorded for observation t. Stacked to [T, ...]; a malformed episode is a
    ValueError naming what is wrong (see `episode_problem`).
    """
    ep: dict[str, Any] = {"images": np.stack(frames["images"]).astype(np.uint8, copy=False)}  # [T, V, C, Hi, Wi]
    for k in ("state", "actions", "tactile"):
        ep[k] = np.stack(frames[k]).astype(np.float32, copy=False)  # [T, S] / [T, A] / [T, F, 7, 4]
    ep.update(task=str(task), instruction=str(instruction), seed=int(seed), success=bool(success), env=str(env),
              expert=str(expert), interrupted=bool(interrupted), format_version=FORMAT_VERSION)
    problem = episode_problem(ep)
    if problem:
        raise ValueError(f"episode of {task}, seed {seed}, is malformed: {problem}")
    return ep


def save_episode(path: str | os.PathLike, episode: dict) -> Path:
    """Write one episode atomically as a compressed .npz (the name must end in .npz)."""
    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"episode path {path} must end in .npz")
    ep = dict(episode)
    ep.setdefault("format_version", FORMAT_VERSION)
    for k in SCALAR_KEYS:  # numpy scalars (np.bool_, np.int64) -> Python ones
        if isinstance(ep.get(k), np.generic):
            ep[k] = ep[k].item()
    for k in ("state", "actions", "tactile"):
        ep[k] = np.ascontiguousarray(ep[k], dtype=np.float32)
    problem = episode_problem(ep)
    if problem:
        raise ValueError(f"episode for {path} is malformed: {problem}")
    arrays = {k: ep[k] for k in ARRAY_KEYS}
    arrays.update({k: np.asarray(ep[k]) for k in SCALAR_KEYS})  # 0-d arrays: str -> <U, int -> int64
    with atomic_path(path) as tmp:
        # A file object, not a name: np.savez would append ".npz" to the temporary name.
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; episode files are data to share
    return path


def load_episode(path: str | os.PathLike, keys: Sequence[str] = ARRAY_KEYS) -> dict:
    """Read and check one episode file: the arrays named in `keys` (all by default) and every scalar."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"episode file '{path}' does not exist; rerun collect to regenerate it.")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in (*keys, *SCALAR_KEYS) if k not in z.files]
            if missing:
                raise UserError(_corrupt(path, f"missing {', '.join(missing)}"))
            ep = {k: z[k] for k in keys}
            ep.update({k: z[k].item() for k in SCALAR_KEYS})
    except UserError:
        raise
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as e:
        raise UserError(_corrupt(path, f"{type(e).__name__}: {e}")) from None
    check_format_version(ep["format_version"], path)
    problem = episode_problem(ep, keys)
    if problem:
        raise UserError(_corrupt(path, problem))
    return ep


# ---------------------------------------------------------------------------------------------
# metadata
# ---------------------------------------------------------------------------------------------
def write_metadata(folder: str | os.PathLike, meta: dict) -> None:
    """Write meta.json atomically (the in-memory key 'folder' is not stored)."""
    meta = {k: v for k, v in meta.items() if k != "folder"}
    atomic_write_text(Path(folder) / META_NAME, json.dumps(meta, indent=1) + "\n")


def read_metadata(folder: str | os.PathLike, require_finished: bool = True) -> dict:
    """Read and check meta.json of a data folder; adds 'folder'. Every problem is a UserError saying what to do."""
    folder = Path(folder)
    hint = f"run `python cli.py collect --out {folder}` first"
    if not folder.is_dir():
        raise UserError(f"data folder '{folder}' does not exist; {hint}.")
    path = folder / META_NAME
    if not path.is_file():
        if any(folder.glob("*.npz")):
            raise UserError(f"data folder '{folder}' has episode files but no {META_NAME}; "
                            f"rerun the collect command that made it to finish it.")
        raise UserError(f"data folder '{folder}' holds no demonstrations; {hint}.")
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise UserError(f"'{path}' is corrupted ({e}); delete it and rerun the collect command to rewrite it.") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("episodes"), list):
        raise UserError(f"'{path}' is not a foretac metadata file; point --data at a folder made by collect.")
    check_format_version(meta.get("format_version"), path)
    if require_finished and not meta.get("finished", False):
        raise UserError(f"collection into '{folder}' did not finish; rerun the same collect command to finish it.")
    if not meta["episodes"]:
        raise UserError(f"data folder '{folder}' holds no demonstrations; {hint}.")
    experts = sorted({str(e.get("expert")) for e in meta["episodes"]})
    if len(experts) > 1:
        raise UserError(f"data folder '{folder}' mixes demonstrations of the teachers {', '.join(experts)}; "
                        f"collect each teacher into its own folder and train on one.")
    meta["expert"] = experts[0]
    for e in meta["episodes"]:
        if not (folder / e["file"]).is_file():
            raise UserError(f"episode file '{folder / e['file']}' listed in {META_NAME} is missing; "
                            f"rerun the collect command to regenerate it.")
    meta["folder"] = str(folder)
    return meta


# Model sizes that a dataset decides (what its episodes hold); a mismatch names the --set that fixes it.
MODEL_KEYS_FROM_DATA = ("image_size", "n_cams", "state_dim", "action_dim")


def check_metadata(meta: dict, **expected: Any) -> None:
    """Raise a UserError if a metadata field differs from what the config expects, e.g. image_size=64."""
    for key, want in expected.items():
        if want is None:
            continue
        have = meta.get(key)
        if isinstance(have, list):
            have = tuple(have)
        if isinstance(want, list):
            want = tuple(want)
        if have != want:
            fix = f"--set model.{key}={have}" if key in MODEL_KEYS_FROM_DATA and have is not None else "change the config"
            raise UserError(f"dataset '{meta.get('folder', '?')}' has {key}={have!r} but the config asks for "
                            f"{want!r}; pass {fix} or collect a dataset that matches the config.")


def index_folder(folder: str | os.PathLike, env: str, fps: float, settings: dict | None = None) -> dict:
    """Write meta.json for episode files recorded elsewhere (the real cell): lists the successful,
    uninterrupted episodes; failed or interrupted ones stay on disk but out of training."""
    folder = Path(folder)
    eps, first = [], None
    for f in sorted(folder.glob("*.npz")):
        ep = load_episode(f, keys=("state", "actions", "tactile"))
        if ep["success"] and not ep["interrupted"]:
            eps.append({"file": f.name, "task": ep["task"], "seed": ep["seed"], "steps": int(ep["state"].shape[0]),
                        "expert": ep["expert"]})
            first = first or f
    if first is None:
        raise UserError(f"'{folder}' holds no successful demonstrations; record some first.")
    probe = load_episode(first)
    h, w = probe["images"].shape[-2:]
    meta = {"format_version": FORMAT_VERSION, "fps": fps, "env": env, "settings": settings or {"env": env},
            "finished": True, "image_size": int(h) if h == w else [int(h), int(w)], "condition": None,
            "n_cams": int(probe["images"].shape[1]), "state_dim": int(probe["state"].shape[1]),
            "action_dim": int(probe["actions"].shape[1]), "tactile_shape": list(probe["tactile"].shape[1:]),
            "sim_config": None, "tasks": {}, "episodes": eps}
    write_metadata(folder, meta)
    return meta


def cell_difference(a: dict, b: dict, defaults: dict | None = None) -> str | None:
    """The first field in which two cells (`sim.SimConfig` dicts as meta.json or a checkpoint holds them)
    differ, or None. With `defaults` (the fields of `sim.SimConfig()`), a field that one of them lacks,
    recorded by older code, has its default value, and only the fields the code knows are compared."""
    if defaults:
        defaults = json.loads(json.dumps(defaults))  # tuples -> lists, as JSON reads them
        a, b, fields = {**defaults, **a}, {**defaults, **b}, set(defaults)
    else:
        fields = set(a) | set(b)
    return next((f for f in sorted(fields) if a.get(f) != b.get(f)), None)


# What every folder of a merge must share: the shapes, the rate, the cell and the teacher.
MERGE_KEYS = ("env", "fps", "image_size", "n_cams", "state_dim", "action_dim", "tactile_shape", "condition",
              "sim_config", "expert")


def merge_folders(sources: Sequence[str | os.PathLike], out: str | os.PathLike,
                  episodes: int | Sequence[int] | None = None, sim_defaults: dict | None = None) -> dict:
    """One data folder `out` from the episodes of several (DAgger's aggregation: demonstrations plus
    `collect --policy` episodes); `episodes` per task from each source (its first ones by seed), one count
    for every source or one per source (e.g. 35 demonstrations and 12 from each of three drivers), or all.
    A source that holds none of a task gives none of it: a task collected on its own with other settings
    (`collect --perturb-mm`) merges with folders of the other tasks.

    The episode files are hard-linked where the file system allows, else copied, into a temporary folder
    renamed onto `out` when whole; its meta.json lists for each episode the source it came from, and its `settings` name every source's. Sources
    that differ in a `MERGE_KEYS` field, that share an episode file name, or that hold fewer than
    `episodes` of a task, and an `out` that already holds anything, are UserErrors before a file is made.
    `sim_defaults` (the fields of `sim.SimConfig()`) fills the cell fields that a folder collected by older
    code lacks, so that the cells compare field by field and the merged folder records the whole cell.
    """
    _check_distinct(sources)
    return _merge([read_metadata(f) for f in sources], out, episodes, sim_defaults)


def _check_distinct(sources: Sequence[str | os.PathLike]) -> None:
    if len({os.path.realpath(f) for f in sources}) < len(sources):
        raise UserError("merge was given one data folder twice; pass each folder once.")


def _merge(metas: list[dict], out: str | os.PathLike, episodes: int | Sequence[int | None] | None,
           sim_defaults: dict | None) -> dict:
    """`merge_folders` on the sources' metadata, read once by the caller."""
    if len(metas) < 2:
        raise UserError("merge needs at least two data folders; pass them as --data A,B.")
    for m in metas:
        if isinstance(m.get("sim_config"), dict) and sim_defaults:
            m["sim_config"] = json.loads(json.dumps({**sim_defaults, **m["sim_config"]}))
    counts = [episodes] * len(metas) if episodes is None or isinstance(episodes, int) else list(episodes)
    if len(counts) != len(metas):
        raise UserError(f"--episodes gives {len(counts)} counts for {len(metas)} data folders; give one count, "
                        f"or one per folder in the order of --data.")
    if any(n is not None and n < 1 for n in counts):
        raise UserError(f"--episodes must be >= 1, got {','.join(str(n) for n in counts)}.")
    first = metas[0]
    for m in metas[1:]:
        for k in MERGE_KEYS:
            a, b = first.get(k), m.get(k)
            if isinstance(a, dict) and isinstance(b, dict):  # the cell, field by field
                field = cell_difference(a, b)  # both already filled from sim_defaults
                where, a, b = (f"{k}.{field}", a.get(field), b.get(field)) if field else (None, None, None)
            else:
                where = k if a != b else None
            if where:
                raise UserError(f"'{m['folder']}' has {where}={b!r} but '{first['folder']}' has {a!r}; "
                                f"merge only folders collected on the same cell with the same teacher.")
    chosen = merge_selection(metas, counts)
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise UserError(f"--out '{out}' already exists and is not an empty folder; pass a new folder.")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.", suffix=".merging"))  # renamed when whole
    umask = os.umask(0)
    os.umask(umask)
    tmp.chmod(0o777 & ~umask)  # as a folder made by mkdir, not mkdtemp's owner-only one
    try:
        for i, e in chosen:
            src, dst = Path(metas[i]["folder"]) / e["file"], tmp / e["file"]
            try:
                os.link(src, dst)
            except OSError:  # another file system, or links not allowed: a copy
                try:
                    shutil.copyfile(src, dst)
                except OSError as e:
                    raise UserError(f"cannot copy '{src}' into '{out.parent}' ({e.strerror or e}); free some space "
                                    f"or choose another --out.") from None
        meta = {k: first.get(k) for k in ("format_version", *MERGE_KEYS) if k != "expert"}
        meta.update(finished=True, tasks={},
                    settings={"env": first.get("env"), "merged": [{"folder": m["folder"], "settings": m.get("settings"),
                                                                    "episodes": n} for m, n in zip(metas, counts)]},
                    episodes=sorted(({**e, "source": i} for i, e in chosen), key=lambda e: (e["task"], e["seed"])))
        write_metadata(tmp, meta)
        os.replace(tmp, out)  # onto a missing or empty folder
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return read_metadata(out)


def check_merged(into: str | os.PathLike, sources: Sequence[str | os.PathLike], counts: Sequence[int | None],
                 settings: Sequence[dict] | None = None) -> bool:
    """Whether `into` already holds the merge (`merge_folders`) of `counts[i]` episodes a task of each
    `sources[i]`: False while it holds nothing; a UserError naming the first difference when it was merged
    from other data. Given `settings` (each source's recorded settings now), the sources are compared by
    them, so a moved or renamed output folder still resumes; without, by their paths, which can be checked
    before the sources exist, so that a rerun with another setting is refused before it collects anything."""
    into = Path(into)
    if not into.exists() or (into.is_dir() and not any(into.iterdir())):
        return False
    fix = f"delete '{into}' or pass another --out, and rerun"
    if not (into / META_NAME).is_file():
        raise UserError(f"'{into}' is not a merged data folder (no {META_NAME}); {fix}.")
    merged = (read_metadata(into).get("settings") or {}).get("merged", [])  # corrupted -> UserError
    def difference(m: dict, f: str | os.PathLike, n: int | None, s: dict | None) -> str | None:
        if m.get("episodes") != n:
            return f"{m.get('episodes')} episodes a task of '{m.get('folder')}', not {n}"
        if settings is not None:
            return None if m.get("settings") == s else f"'{f}' now holds data of other settings"
        return None if Path(m.get("folder", "")).resolve() == Path(f).resolve() else f"'{m.get('folder')}', not '{f}'"

    now = settings if settings is not None else [None] * len(sources)
    why = (f"{len(merged)} folders, not {len(sources)}" if len(merged) != len(sources)
           else next((d for d in map(difference, merged, sources, counts, now) if d), None))
    if why:
        raise UserError(f"'{into}' was merged from other data ({why}); {fix}.")
    return True


def merge_once(sources: Sequence[str | os.PathLike], into: str | os.PathLike, counts: Sequence[int | None],
               sim_defaults: dict | None = None) -> bool:
    """`merge_folders(sources, into, counts)` unless `into` already holds that very merge (`check_merged`,
    with the sources' recorded settings, and the very episode files the sources would give now), so that a
    resumed job reuses it and one with other data, or with sources grown or shrunk since, is refused.
    -> whether the merge ran."""
    _check_distinct(sources)
    metas = [read_metadata(f) for f in sources]
    if check_merged(into, sources, counts, [m.get("settings") for m in metas]):
        # The same sources and counts, but a source may have grown since (a task collected into it later):
        # the merge is reused only if it holds exactly the episodes the sources would give now.
        try:
            want = sorted(e["file"] for _, e in merge_selection(metas, list(counts)))
        except UserError as e:  # a source that shrank since
            raise UserError(f"'{into}' was merged from sources that changed since ({e}); delete '{into}' or pass "
                            f"another --out, and rerun.") from None
        have = sorted(e["file"] for e in read_metadata(into)["episodes"])
        if want != have:
            odd = sorted(set(want) ^ set(have))[0]
            raise UserError(f"'{into}' was merged before its sources changed: they now give {len(want)} episodes, it "
                            f"holds {len(have)} ('{odd}' is in one and not the other); delete '{into}' or pass another "
                            f"--out, and rerun.")
        return False
    _merge(metas, into, list(counts), sim_defaults)
    return True


def merge_selection(metas: Sequence[dict], counts: Sequence[int | None]) -> list[tuple[int, dict]]:
    """The episodes a merge takes: of every task any source holds, the first `counts[i]` by seed of
    source i (all for None); a source with none of a task but others gives none of it. Too few episodes
    of a task, or one file name from two sources, is a UserError.

    | argument / return | length | meaning                                                          |
    |-------------------|--------|------------------------------------------------------------------|
    | metas             | S      | each source's `read_metadata` dict                               |
    | counts            | S      | episodes a task from each source, None = all                     |
    | return            | N      | (source index, episode entry), by source, then task, then seed   |
    """
    tasks = sorted({e["task"] for m in metas for e in m["episodes"]})
    chosen: list[tuple[int, dict]] = []  # (source index, episode entry)
    for i, (m, n) in enumerate(zip(metas, counts)):
        for task in tasks:
            eps = sorted((e for e in m["episodes"] if e["task"] == task), key=lambda e: e["seed"])
            if not eps and any(e["task"] != task for e in m["episodes"]):
                continue  # a folder of other tasks (one task collected with its own settings) gives none of this one
            if n is not None and len(eps) < n:
                raise UserError(f"'{m['folder']}' holds {len(eps)} episodes of {task}, fewer than the {n} asked "
                                f"of it (--episodes); ask for fewer or collect more.")
            chosen += [(i, e) for e in eps[:n]]
    names = [e["file"] for _, e in chosen]
    clash = sorted({n for n in names if names.count(n) > 1})
    if clash:
        raise UserError(f"the folders share the episode file '{clash[0]}'; collect them with different --seed values.")
    return chosen


def metadata_files(meta: dict) -> list[Path]:
    """Paths of every episode listed in a metadata dict from `read_metadata`."""
    return [Path(meta["folder"]) / e["file"] for e in meta["episodes"]]


# ---------------------------------------------------------------------------------------------
# normalization
# ---------------------------------------------------------------------------------------------
@dataclasses.dataclass
class Normalizer:
    """Quantile normalization of state and actions, as pi0.5: x -> 2 (x - q01) / (q99 - q01) - 1.

    Fields are per-dimension 1st and 99th percentiles over all time steps of the training episodes.
    A dimension whose range is below `min_range` (a gripper that never moves) is only shifted, so its
    constant value maps to 0 instead of dividing by zero. Normalized values are clipped to
    [-clip, clip]: 1.5 lets the policy reach 25 % of the range beyond the 1-99 % band and stops a rare
    outlier (or an out-of-range state at rollout) from producing a huge input. `unnormalize_actions`
    does not clip. Tactile is not normalized: the pads already report [0, 1].
    """

    state_q01: np.ndarray  # [S]
    state_q99: np.ndarray  # [S]
    action_q01: np.ndarray  # [A]
    action_q99: np.ndarray  # [A], or [H, A] for statistics per chunk step (`delta_chunk_stats(per_step=True)`)
    clip: float = 1.5
    min_range: float = 1e-6

    def __post_init__(self) -> None:
        for f in ("state_q01", "state_q99"):
            setattr(self, f, np.asarray(getattr(self, f), dtype=np.float32).reshape(-1))
        for f in ("action_q01", "action_q99"):
            a = np.asarray(getattr(self, f), dtype=np.float32)
            setattr(self, f, a.reshape(-1) if a.ndim < 2 else a)
        if self.action_q01.ndim > 2:
            raise ValueError(f"action statistics must be [A] or [H, A], got shape {list(self.action_q01.shape)}")
        if self.state_q01.shape != self.state_q99.shape or self.action_q01.shape != self.action_q99.shape:
            raise ValueError("q01 and q99 must have the same shape")
        if (self.state_q99 < self.state_q01).any() or (self.action_q99 < self.action_q01).any():
            raise ValueError("q99 must be >= q01 in every dimension")

    @classmethod
    def fit(cls, state: np.ndarray, actions: np.ndarray, **kw: Any) -> "Normalizer":
        """Statistics of state [N, S] and actions [N, A] rows (or chunks [N, H, A]: per-step statistics)."""
        sq = np.quantile(np.asarray(state, np.float64), [0.01, 0.99], axis=0)  # [2, S]
        aq = np.quantile(np.asarray(actions, np.float64), [0.01, 0.99], axis=0)  # [2, A] or [2, H, A]
        return cls(sq[0], sq[1], aq[0], aq[1], **kw)

    @classmethod
    def from_episodes(cls, files: Sequence[str | os.PathLike], **kw: Any) -> "Normalizer":
        """Statistics of the state and action rows of every step of `files` (reads only those arrays)."""
        eps = [load_episode(f, keys=("state", "actions")) for f in files]
        if not eps:
            raise UserError("no training episodes to compute normalization statistics from; collect some first.")
        return cls.fit(np.concatenate([e["state"] for e in eps]), np.concatenate([e["actions"] for e in eps]), **kw)

    @property
    def state_dim(self) -> int:
        return len(self.state_q01)

    @property
    def action_dim(self) -> int:
        return self.action_q01.shape[-1]

    @property
    def per_step(self) -> bool:
        """Statistics per chunk step: they normalize whole chunks [..., H, A] only."""
        return self.action_q01.ndim == 2

    def _bounds(self, q01: np.ndarray, q99: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        flat = (q99 - q01) < self.min_range
        return np.where(flat, q01 - 1, q01), np.where(flat, q01 + 1, q99)

    def _apply(self, x: Any, q01: np.ndarray, q99: np.ndarray, inverse: bool) -> Any:
        lo, hi = self._bounds(q01, q99)
        if isinstance(x, np.ndarray):
            dtype = x.dtype if x.dtype.kind == "f" else np.float32
            lo, hi = lo.astype(dtype), hi.astype(dtype)
        else:  # torch tensor
            import torch

            lo = torch.as_tensor(lo, dtype=x.dtype, device=x.device)
            hi = torch.as_tensor(hi, dtype=x.dtype, device=x.device)
        if inverse:
            return (x + 1) / 2 * (hi - lo) + lo
        y = 2 * (x - lo) / (hi - lo) - 1
        return y.clip(-self.clip, self.clip)

    def normalize_state(self, x: Any) -> Any:
        """[..., S] raw -> normalized (numpy or torch)."""
        return self._apply(x, self.state_q01, self.state_q99, inverse=False)

    def normalize_actions(self, x: Any) -> Any:
        """[..., A] raw -> normalized (numpy or torch); [..., H, A] chunks with per-step statistics."""
        return self._apply(x, self.action_q01, self.action_q99, inverse=False)

    def unnormalize_actions(self, x: Any) -> Any:
        """[..., A] normalized -> raw joint targets and gripper (numpy or torch); no clipping."""
        return self._apply(x, self.action_q01, self.action_q99, inverse=True)

    def state_dict(self) -> dict:
        """Plain tensors and floats, loadable with torch.load(weights_only=True)."""
        import torch

        d = {k: torch.from_numpy(getattr(self, k).copy()) for k in ("state_q01", "state_q99", "action_q01", "action_q99")}
        return {**d, "clip": float(self.clip), "min_range": float(self.min_range)}

    @classmethod
    def from_state_dict(cls, d: dict) -> "Normalizer":
        """Inverse of `state_dict` (tensors, arrays or lists)."""
        keys = ("state_q01", "state_q99", "action_q01", "action_q99")
        missing = [k for k in keys if k not in d]
        if missing:
            raise UserError(f"the checkpoint's normalization statistics lack {', '.join(missing)}; "
                            f"it was not written by this code's train, retrain it.")
        vals = {k: np.asarray(d[k].cpu().numpy() if hasattr(d[k], "cpu") else d[k], np.float32) for k in keys}
        return cls(**vals, clip=float(d.get("clip", 1.5)), min_range=float(d.get("min_range", 1e-6)))


def delta_reference(dims: int, gripper_ref: int = JOINTS) -> list[int]:
    """State indices that the first `dims` action dims are taken relative to: action dim i < JOINTS to
    state dim i (the joints), the gripper dim (JOINTS) to state dim `gripper_ref`: the measured closure
    (JOINTS, the default) or the command in force (JOINTS + 1, `sim.SimConfig.grip_command_state`)."""
    return list(range(min(dims, JOINTS))) + ([gripper_ref] if dims > JOINTS else [])


def to_delta(chunk: Any, state: Any, dims: int, gripper_ref: int = JOINTS) -> Any:
    """Action chunks [..., H, A] with the first `dims` dims taken relative to the state at t [..., S]
    (the gripper dim to state dim `gripper_ref`, `delta_reference`).

    numpy arrays or torch tensors (both of one kind); returns a new array, the inputs are not modified.
    """
    out = chunk.clone() if hasattr(chunk, "clone") else chunk.copy()
    out[..., :dims] -= state[..., None, delta_reference(dims, gripper_ref)]
    return out


def from_delta(chunk: Any, state: Any, dims: int, gripper_ref: int = JOINTS) -> Any:
    """Inverse of `to_delta`: the state at t [..., S] added back to the first `dims` dims of [..., H, A]."""
    out = chunk.clone() if hasattr(chunk, "clone") else chunk.copy()
    out[..., :dims] += state[..., None, delta_reference(dims, gripper_ref)]
    return out


def to_tcp_delta(chunk: np.ndarray, state: np.ndarray, gripper: bool = False, gripper_ref: int = JOINTS) -> np.ndarray:
    """Joint-target chunks [..., H, A] -> the same chunks in the TCP frame of the state at t [..., S]:

        dims 0-2   p(a_{t+k}) − p(s_t)             TCP translation, m, base frame
        dims 3-5   log(R(s_t)ᵀ · R(a_{t+k}))        tool rotation as a rotation vector, rad, tool frame
        dim  6     the gripper command (minus state dim `gripper_ref` at t with `gripper`)

    A pure turn of the tool about its axis (the cap) is then one dim, (0, 0, 0, 0, 0, ±θ), and a
    straight pull-up another, where in joint space both are coordinated moves of several joints.
    numpy only (the forward kinematics is `kinematics.tcp_pose`, the nominal DH chain: on a real arm
    the poses are relative, so its calibration's sub-millimetre offsets mostly cancel); the dtype of
    `chunk` is kept.
    """
    chunk = np.asarray(chunk)
    p_a, R_a = kinematics.tcp_pose(chunk[..., :JOINTS])  # [..., H, 3], [..., H, 3, 3]
    p_s, R_s = kinematics.tcp_pose(np.asarray(state)[..., :JOINTS])  # [..., 3], [..., 3, 3]
    out = chunk.astype(np.float64)  # a copy: [..., H, A]
    out[..., :3] = p_a - p_s[..., None, :]
    out[..., 3:JOINTS] = kinematics.rotvec(np.swapaxes(R_s, -1, -2)[..., None, :, :] @ R_a)
    if gripper:
        out[..., JOINTS] -= np.asarray(state)[..., None, gripper_ref]
    return out.astype(chunk.dtype)


def from_tcp_delta(chunk: np.ndarray, state: np.ndarray, gripper: bool = False, steps: int | None = None,
                   gripper_ref: int = JOINTS) -> np.ndarray:
    """Inverse of `to_tcp_delta` for one chunk [H, A] and the state at t [S]: joint targets [steps, A].

    Each step's TCP pose goes through `kinematics.ur_ik`, seeded by the previous step's solution (the
    first by the measured joints), so the joints follow the nearest branch, as the scripted teacher's
    do. `steps` (default H) converts only the first steps, those a rollout will execute.
    """
    chunk, state = np.asarray(chunk, np.float64), np.asarray(state, np.float64)
    n = len(chunk) if steps is None else min(int(steps), len(chunk))
    p_s, R_s = kinematics.tcp_pose(state[:JOINTS])  # [3], [3, 3]
    R = R_s @ kinematics.rotmat(chunk[:n, 3:JOINTS])  # [n, 3, 3]
    out = chunk[:n].copy()  # [n, A]
    q = state[:JOINTS]
    for k in range(n):
        q = kinematics.ur_ik(p_s + chunk[k, :3], R[k], q)
        out[k, :JOINTS] = q
    if gripper:
        out[:, JOINTS] += state[gripper_ref]
    return out


def chunk_to_model(chunk: np.ndarray, state: np.ndarray, delta_dims: int, frame: str = "joint",
                   gripper_ref: int = JOINTS) -> np.ndarray:
    """Raw chunks [..., H, A] (joint targets, gripper) -> what the model predicts, before normalization:
    unchanged, `to_delta` (frame "joint", delta_dims > 0) or `to_tcp_delta` (frame "tcp"); a relative
    gripper (delta_dims > JOINTS) is taken relative to state dim `gripper_ref`."""
    if frame == "tcp":
        return to_tcp_delta(chunk, state, gripper=delta_dims > JOINTS, gripper_ref=gripper_ref)
    return to_delta(chunk, state, delta_dims, gripper_ref) if delta_dims else chunk


def chunk_from_model(chunk: np.ndarray, state: np.ndarray, delta_dims: int, frame: str = "joint",
                     steps: int | None = None, gripper_ref: int = JOINTS) -> np.ndarray:
    """Inverse of `chunk_to_model` for one chunk [H, A] and the state at t [S] -> joint targets
    [steps or H, A]. The joint frame converts every step whatever `steps` is (it costs nothing)."""
    if frame == "tcp":
        return from_tcp_delta(chunk, state, gripper=delta_dims > JOINTS, steps=steps, gripper_ref=gripper_ref)
    return from_delta(chunk, state, delta_dims, gripper_ref) if delta_dims else chunk


def delta_chunk_stats(files: Sequence[str | os.PathLike], horizon: int, delta_dims: int, per_step: bool = False,
                      frame: str = "joint", gripper_ref: int = JOINTS, **kw: Any) -> Normalizer:
    """Normalizer for delta actions: state statistics as usual, action statistics over every chunk
    a_{t..t+H-1} as the model predicts it (`chunk_to_model`: relative to the state at t):
    per action dim over all H steps [A], or with `per_step` per chunk step and dim [H, A]."""
    eps = [load_episode(f, keys=("state", "actions")) for f in files]
    if not eps:
        raise UserError("no training episodes to compute normalization statistics from; collect some first.")
    chunks = []
    for e in eps:
        T = len(e["state"])
        _, _, act, _ = window_indices(T, np.arange(T), 1, (0,), horizon)  # act [T, H]
        a = chunk_to_model(e["actions"][act], e["state"], delta_dims, frame, gripper_ref)  # [T, H, A]
        chunks.append(a if per_step else a.reshape(-1, a.shape[-1]))  # [T, H, A] or [T * H, A]
    return Normalizer.fit(np.concatenate([e["state"] for e in eps]), np.concatenate(chunks), **kw)


# ---------------------------------------------------------------------------------------------
# train / validation split
# ---------------------------------------------------------------------------------------------
def split_episodes(data: str | os.PathLike | dict, val_fraction: float = 0.1, seed: int = 0
                   ) -> tuple[list[Path], list[Path]]:
    """Split the episodes of a data folder (or its `read_metadata` dict) into train and validation files.

    By episode, stratified per task, fixed by `seed` (each task draws from its own Generator, so adding
    a task does not move the others). Each task keeps at least one training episode, so a task with one
    episode has none in validation, and the validation list may be empty.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise UserError(f"the validation fraction must be in [0, 1), got {val_fraction}.")
    meta = data if isinstance(data, dict) else read_metadata(data)
    folder = Path(meta["folder"])
    by_task: dict[str, list[dict]] = {}
    for e in meta["episodes"]:
        by_task.setdefault(e["task"], []).append(e)
    train, val = [], []
    for task in sorted(by_task):
        eps = sorted(by_task[task], key=lambda e: e["file"])
        n = len(eps)
        n_val = min(n - 1, int(round(val_fraction * n)))
        rng = np.random.default_rng([seed, zlib.crc32(task.encode())])
        order = rng.permutation(n)
        val_set = set(order[:n_val].tolist())
        for i, e in enumerate(eps):
            (val if i in val_set else train).append(folder / e["file"])
    return train, val


# ---------------------------------------------------------------------------------------------
# windowing: which rows of an episode make the sample at step t
# ---------------------------------------------------------------------------------------------
def window_indices(T: Any, t: Any, history: int = 10, offsets: Sequence[int] = (5, 10, 15, 20),
                   horizon: int = 20) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Row indices inside an episode of length T for the sample at step t; vectorized over t (and T).

    For t of shape [B] (or a scalar, then the leading axis is dropped):
      hist   [B, K]  t-K+1 ... t; steps before the episode start repeat frame 0
      future [B, O]  t + offsets, clamped to the last frame T-1
      act    [B, H]  t ... t+H-1, past the end repeating the last action T-1
      mask   [B, H]  True where t+i < T (a real action, not padding)
    """
    t = np.asarray(t, dtype=np.int64)[..., None]  # [B, 1]
    T = np.asarray(T, dtype=np.int64)[..., None]  # [B, 1]
    hist = np.maximum(t + np.arange(-history + 1, 1), 0)  # [B, K]
    future = np.minimum(t + np.asarray(offsets, dtype=np.int64), T - 1)  # [B, O]
    steps = t + np.arange(horizon)  # [B, H]
    mask = steps < T  # [B, H]
    act = np.minimum(steps, T - 1)  # [B, H]
    return hist, future, act, mask


# ---------------------------------------------------------------------------------------------
# dataset
# ---------------------------------------------------------------------------------------------
CACHE_VERSION = 1


def _cache_key(files: Sequence[Path]) -> str:
    """Hash of the absolute paths, sizes and modification times of `files`, in order."""
    h = hashlib.sha256(f"foretac-cache-{CACHE_VERSION}\n".encode())
    for f in files:
        try:
            st = f.stat()
        except FileNotFoundError:
            raise UserError(f"episode file '{f}' does not exist; rerun collect to regenerate it.") from None
        h.update(f"{f.resolve()}|{st.st_size}|{st.st_mtime_ns}\n".encode())
    return h.hexdigest()[:20]


def build_cache(files: Sequence[Path], cache_dir: Path) -> Path:
    """Decompress `files` once into `cache_dir/<key>/` (atomic: built in a temporary folder, then renamed).

    Layout: images.u8 (raw uint8 rows [N, V, C, Hi, Wi]), state.npy [N, S], actions.npy [N, A],
    tactile.npy [N, F, 7, 4] (raw, not normalized) and manifest.json (files, episode lengths, tasks,
    instructions, image shape). Caches of file sets that changed since are deleted.
    """
    files = [Path(f) for f in files]
    key = _cache_key(files)
    final = cache_dir / key
    if (final / "manifest.json").is_file():
        return final
    try:
        cache_dir.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(dir=cache_dir, prefix=".build-"))
    except OSError as e:
        raise UserError(f"cannot write the dataset cache in '{cache_dir}' ({e}); pass a writable cache folder.") from None
    try:
        small: dict[str, list[np.ndarray]] = {"state": [], "actions": [], "tactile": []}
        manifest: dict[str, Any] = {"files": [str(f.resolve()) for f in files], "lengths": [], "tasks": [],
                                    "instructions": [], "image_shape": None}
        with open(tmp / "images.u8", "wb") as fimg:
            for f in files:
                ep = load_episode(f)
                shape = list(ep["images"].shape[1:])  # [V, C, Hi, Wi]
                if manifest["image_shape"] is None:
                    manifest["image_shape"] = shape
                    dims = [ep[k].shape[1:] for k in small]
                elif shape != manifest["image_shape"] or [ep[k].shape[1:] for k in small] != dims:
                    raise UserError(f"episode file '{f}' has images {shape} (or state/action/tactile sizes) unlike "
                                    f"the first episode's {manifest['image_shape']}; use episodes of one collect run.")
                fimg.write(np.ascontiguousarray(ep["images"]).data)
                for k in small:
                    small[k].append(ep[k])
                manifest["lengths"].append(int(ep["state"].shape[0]))
                manifest["tasks"].append(ep["task"])
                manifest["instructions"].append(ep["instruction"])
        for k, v in small.items():
            np.save(tmp / f"{k}.npy", np.concatenate(v))
        (tmp / "manifest.json").write_text(json.dumps(manifest))
        try:
            os.replace(tmp, final)
        except OSError:  # another process (a DDP rank) finished the same cache first
            if not (final / "manifest.json").is_file():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    _prune_stale(cache_dir)
    return final


def _prune_stale(cache_dir: Path) -> None:
    """Delete caches whose episode files changed or disappeared (their key no longer matches), and
    half-built ones older than a day (a build killed with SIGKILL)."""
    for d in cache_dir.iterdir():
        if d.name.startswith(".build-"):
            if time.time() - d.stat().st_mtime > 86400:
                shutil.rmtree(d, ignore_errors=True)
            continue
        if not (d / "manifest.json").is_file():
            continue
        try:
            files = [Path(f) for f in json.loads((d / "manifest.json").read_text())["files"]]
            stale = any(not f.is_file() for f in files) or _cache_key(files) != d.name
        except (OSError, ValueError, KeyError, UserError):
            stale = True
        if stale:
            shutil.rmtree(d, ignore_errors=True)


class EpisodeDataset:
    """Map-style dataset (works with torch's DataLoader) over every time step of a list of episode files.

    Item i is step t of one episode (rows are episodes back to back, in the order of `files`):

        images t        state t (norm.)     tactile t-K+1 .. t     future tactile t+5 .. t+20
                                            (before 0: frame 0)    (past the end: last frame)
        actions t .. t+H-1 (normalized; past the end: last action repeated, actions_mask False)

    `get_batch(indices)` gathers a whole batch with one index per array and is what training should
    call; `__getitem__` + `collate` give the same batch one item at a time.
    """

    def __init__(self, files: Sequence[str | os.PathLike], normalizer: Normalizer, horizon: int = 20,
                 history: int = 10, offsets: Sequence[int] = (5, 10, 15, 20), cache_dir: str | os.PathLike | None = None,
                 delta_dims: int = 0, action_frame: str = "joint", gripper_ref: int = JOINTS):
        """`delta_dims` > 0: the first `delta_dims` action dims of every chunk are made relative to the
        state at t (openpi's delta actions for joints, `to_delta`) before normalization; with
        `action_frame` "tcp" the joints become the TCP pose relative to the TCP at t (`to_tcp_delta`); a
        relative gripper (`delta_dims` > JOINTS) is taken relative to state dim `gripper_ref`.
        `normalizer` must then hold statistics of such chunks (`delta_chunk_stats`)."""
        self._fd, self._fd_pid = None, None  # image cache file, opened lazily by each process
        if action_frame not in ("joint", "tcp"):
            raise ValueError(f"action_frame {action_frame!r} must be 'joint' or 'tcp'")
        if action_frame == "tcp" and not delta_dims:
            raise ValueError("action_frame 'tcp' predicts poses relative to the TCP at t: it needs delta_dims > 0")
        self.delta_dims, self.action_frame, self.gripper_ref = int(delta_dims), action_frame, int(gripper_ref)
        files = [Path(f) for f in files]
        if not files:
            raise UserError("the dataset has no episode files; collect demonstrations first.")
        self.normalizer, self.horizon, self.history, self.offsets = normalizer, horizon, history, tuple(offsets)
        cache_root = Path(cache_dir) if cache_dir is not None else files[0].parent / CACHE_NAME
        self.cache = build_cache(files, cache_root)
        m = json.loads((self.cache / "manifest.json").read_text())
        self.files = files
        self.lengths = np.asarray(m["lengths"], dtype=np.int64)  # one per episode file
        self.starts = np.concatenate([[0], np.cumsum(self.lengths)[:-1]]).astype(np.int64)  # first row of each
        self.tasks, self.instructions = m["tasks"], m["instructions"]
        self.image_shape = tuple(m["image_shape"])  # (V, C, Hi, Wi)
        self._row_bytes = int(np.prod(self.image_shape))
        state = np.load(self.cache / "state.npy")  # [N, S]
        actions = np.load(self.cache / "actions.npy")  # [N, A]
        if state.shape[1] != normalizer.state_dim or actions.shape[1] != normalizer.action_dim:
            raise UserError(f"the episodes have state/action sizes {state.shape[1]}/{actions.shape[1]} but the "
                            f"normalization statistics {normalizer.state_dim}/{normalizer.action_dim}; "
                            f"use statistics of the same dataset.")
        if self.delta_dims > JOINTS and not 0 <= self.gripper_ref < state.shape[1]:
            raise UserError(f"the gripper action is to be relative to state dim {self.gripper_ref}, but the episodes' "
                            f"state has {state.shape[1]} dims; collect with the gripper command in the state "
                            f"(--sim-set grip_command_state=true) or set model.delta_gripper_ref=closure.")
        if normalizer.per_step and (not self.delta_dims or normalizer.action_q01.shape[0] != horizon):
            raise UserError(f"per-step action statistics (shape {list(normalizer.action_q01.shape)}) need delta "
                            f"actions and a horizon of {normalizer.action_q01.shape[0]}; use statistics made for "
                            f"this model config.")
        self.state = normalizer.normalize_state(state).astype(np.float32)  # [N, S]
        if self.delta_dims:
            self._raw_state, self._raw_actions = state.astype(np.float32), actions.astype(np.float32)
            self.actions = None  # normalized per chunk in _chunk
        else:
            self.actions = normalizer.normalize_actions(actions).astype(np.float32)  # [N, A]
        self.tactile = np.load(self.cache / "tactile.npy")  # [N, F, 7, 4]

    def __len__(self) -> int:
        return int(self.lengths.sum())

    @property
    def n_episodes(self) -> int:
        return len(self.lengths)

    def locate(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Global rows [B] -> (episode index [B], step t within it [B])."""
        ep = np.searchsorted(self.starts, rows, side="right") - 1  # [B]
        return ep, rows - self.starts[ep]

    def _images(self, rows: np.ndarray) -> np.ndarray:
        """Image rows [B] -> uint8 [B, V, C, Hi, Wi], read with preadv (positioned, safe after fork)."""
        if self._fd is None or self._fd_pid != os.getpid():
            self._fd, self._fd_pid = os.open(self.cache / "images.u8", os.O_RDONLY), os.getpid()
        out = np.empty((len(rows), *self.image_shape), dtype=np.uint8)  # [B, V, C, Hi, Wi]
        flat = out.reshape(len(rows), self._row_bytes)
        for i, r in enumerate(rows.tolist()):
            n = os.preadv(self._fd, [flat[i]], r * self._row_bytes)
            if n != self._row_bytes:
                raise UserError(f"the dataset cache '{self.cache}' is truncated; delete it and rerun.")
        return out

    def get_batch(self, indices: Sequence[int] | np.ndarray) -> dict:
        """Batch of items `indices` [B]: one fancy index per array (see the class docstring for the keys)."""
        import torch

        rows = np.asarray(indices, dtype=np.int64).reshape(-1)  # [B]
        if rows.size and (rows.min() < 0 or rows.max() >= len(self)):
            raise IndexError(f"dataset index out of range [0, {len(self)})")
        ep, t = self.locate(rows)
        start = self.starts[ep][:, None]  # [B, 1]
        hist, future, act, mask = window_indices(self.lengths[ep], t, self.history, self.offsets, self.horizon)
        return {
            "images": torch.from_numpy(self._images(rows)),  # [B, V, C, Hi, Wi] uint8
            "instruction": [self.instructions[e] for e in ep.tolist()],
            "task": [self.tasks[e] for e in ep.tolist()],
            "state": torch.from_numpy(self.state[rows]),  # [B, S]
            "tactile": torch.from_numpy(self.tactile[start + hist]),  # [B, K, F, 7, 4]
            "tactile_future": torch.from_numpy(self.tactile[start + future]),  # [B, O, F, 7, 4]
            "actions": torch.from_numpy(self._chunk(start + act, rows)),  # [B, H, A]
            "actions_mask": torch.from_numpy(mask),  # [B, H] bool
        }

    def __getitem__(self, i: int) -> dict:
        """One item, the same keys as a batch without the batch axis."""
        import torch

        if not 0 <= i < len(self):
            raise IndexError(f"dataset index {i} out of range [0, {len(self)})")
        e, t = (int(v[0]) for v in self.locate(np.array([i])))
        s = int(self.starts[e])
        hist, future, act, mask = window_indices(int(self.lengths[e]), t, self.history, self.offsets, self.horizon)
        return {
            "images": torch.from_numpy(self._images(np.array([i]))[0]),  # [V, C, Hi, Wi]
            "instruction": self.instructions[e],
            "task": self.tasks[e],
            "state": torch.from_numpy(self.state[i].copy()),  # [S]
            "tactile": torch.from_numpy(self.tactile[s + hist]),  # [K, F, 7, 4]
            "tactile_future": torch.from_numpy(self.tactile[s + future]),  # [O, F, 7, 4]
            "actions": torch.from_numpy(self._chunk((s + act)[None], np.array([i]))[0]),  # [H, A]
            "actions_mask": torch.from_numpy(mask),  # [H]
        }

    def _chunk(self, act_rows: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Normalized action chunks [B, H, A] for global action rows [B, H] of samples at rows [B]."""
        if not self.delta_dims:
            return self.actions[act_rows]
        a = chunk_to_model(self._raw_actions[act_rows], self._raw_state[rows], self.delta_dims,
                           self.action_frame, self.gripper_ref)  # [B, H, A]
        return self.normalizer.normalize_actions(a).astype(np.float32)

    def close(self) -> None:
        if self._fd is not None and self._fd_pid == os.getpid():
            os.close(self._fd)
        self._fd = self._fd_pid = None

    def __del__(self) -> None:
        self.close()

    def __getstate__(self) -> dict:  # a DataLoader worker opens its own file descriptor
        return {**self.__dict__, "_fd": None, "_fd_pid": None}


def collate(samples: Sequence[dict]) -> dict:
    """Stack items from `EpisodeDataset.__getitem__` into a batch (strings become lists)."""
    import torch

    return {k: [s[k] for s in samples] if isinstance(samples[0][k], str) else torch.stack([s[k] for s in samples])
            for k in samples[0]}


class BatchSampler:
    """Batches of dataset indices, epoch after epoch, for `EpisodeDataset.get_batch`.

    The order of epoch e is a permutation drawn from `np.random.default_rng([seed, e])`, so step n's batch
    depends only on (seed, n): `iter_from(n)` resumes a run exactly. With `world_size` > 1 each rank
    takes every world_size-th index of the permutation (DDP). A rank with fewer indices than
    `batch_size` gets all of them each step.
    """

    def __init__(self, n: int, batch_size: int, seed: int, rank: int = 0, world_size: int = 1):
        if n < world_size or batch_size < 1 or not 0 <= rank < world_size:
            raise ValueError(f"bad sampler: n={n}, batch_size={batch_size}, rank={rank}, world_size={world_size}")
        self.n, self.batch_size, self.seed, self.rank, self.world_size = n, batch_size, seed, rank, world_size
        self.per_rank = n // world_size
        self.steps_per_epoch = max(1, self.per_rank // batch_size)

    def __len__(self) -> int:
        return self.steps_per_epoch

    def epoch_order(self, epoch: int) -> np.ndarray:
        """This rank's indices for `epoch`, in order [per_rank]."""
        perm = np.random.default_rng([self.seed, epoch]).permutation(self.n)
        return perm[: self.per_rank * self.world_size][self.rank::self.world_size]

    def iter_from(self, step: int = 0) -> Iterator[np.ndarray]:
        """Endless batches [B] starting at global step `step`."""
        epoch, pos = divmod(step, self.steps_per_epoch)
        while True:
            order = self.epoch_order(epoch)
            b = min(self.batch_size, len(order))
            for k in range(pos, self.steps_per_epoch):
                yield order[k * b:(k + 1) * b]
            epoch, pos = epoch + 1, 0

    def __iter__(self) -> Iterator[np.ndarray]:
        return self.iter_from(0)
