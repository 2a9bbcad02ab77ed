"""The project's shared vocabulary and small helpers; imports nothing but the standard library.

- The names every module agrees on: `TASKS`, `CONDITIONS`, `Variant` / `VARIANTS`, `INSTRUCTIONS`.
  They live here, torch- and pybullet-free, so `cli.py --help`, the simulator and the robot read the
  same lists without importing the model.

- `UserError` is what a *user* mistake raises (bad path, bad key, missing optional library,
  unreachable robot). `cli.py` catches it, prints its one-sentence message and exits with status 2.
  A bug still raises an ordinary exception with its traceback.
- `from_dict(cls, d)` builds a (possibly nested) dataclass from a plain dict read with
  `yaml.safe_load`; an unknown key or a wrong type is a `UserError` naming the key and the
  allowed ones. No `eval`, no `_target_`.
- `atomic_write_bytes` / `atomic_path` write to a temporary name in the same folder and rename,
  so an interrupted run never leaves a half-written file under the final name.
- `make_pool(workers, runner_cls, *args)`: jobs in, records out, in this process (1) or in spawned
  worker processes, each holding its own `runner_cls(*args)`; what `collect` and `eval` run episodes with.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import multiprocessing as mp
import os
import queue
import tempfile
import traceback
import types
import typing
from collections import deque
from pathlib import Path
from typing import Any, Iterator, Literal, Sequence

TASKS = ("peg", "chip", "cap", "wipe")  # fixed order: collect's seed blocks and eval's seeds are indexed by it
JOINTS = 6  # action layout of sim.py and robot.py: 6 joint targets, then the gripper command
CONDITIONS = ("normal", "low_light", "clutter")  # paper Sec. IV-D: normal, low illumination, visual clutter
Variant = Literal["foretac", "vla", "film", "gate", "concat", "cross", "cross_forecast", "act"]  # config.ModelConfig.variant
VARIANTS: tuple[str, ...] = typing.get_args(Variant)
INSTRUCTIONS = {  # one sentence per task, the same in the simulator and on the real cell
    "peg": "insert the peg into the hole",
    "chip": "pick up the chip and place it in the tray",
    "cap": "unscrew the bottle cap and lift it off",
    "wipe": "wipe the marks off the board",
}


class UserError(Exception):
    """A mistake the user can fix; the message is one sentence saying what is wrong and what to do."""


def _check_type(value: Any, tp: Any, where: str) -> Any:
    """Return `value` converted to the annotated type `tp`, or raise UserError naming `where`."""
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if origin is typing.Union or origin is types.UnionType:
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return _check_type(value, a, where)
            except UserError:
                pass
        raise UserError(f"config key '{where}' has value {value!r}, which is not of type {tp}; fix it in the YAML or --set.")
    if origin is typing.Literal:
        allowed = typing.get_args(tp)
        if value not in allowed:
            raise UserError(f"config key '{where}' is {value!r}; allowed values are {', '.join(map(repr, allowed))}.")
        return value
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise UserError(f"config key '{where}' must be a list, got {value!r}.")
        args = typing.get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise UserError(f"config key '{where}' must have {len(args)} entries, got {len(value)}.")
            items = [_check_type(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args))]
        else:
            a = args[0] if args else Any
            items = [_check_type(v, a, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise UserError(f"config key '{where}' must be a mapping, got {value!r}.")
        return dict(value)
    if dataclasses.is_dataclass(tp):
        if dataclasses.is_dataclass(value) and isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise UserError(f"config section '{where}' must be a mapping, got {value!r}.")
        return from_dict(tp, value, prefix=where)
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise UserError(f"config key '{where}' must be true or false, got {value!r}.")
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):  # YAML 1.1 reads "3e-4" (no dot) as a string
            try:
                return float(value)
            except ValueError:
                pass
        raise UserError(f"config key '{where}' must be a number, got {value!r}.")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise UserError(f"config key '{where}' must be an integer, got {value!r}.")
    if tp is str:
        if isinstance(value, str):
            return value
        raise UserError(f"config key '{where}' must be a string, got {value!r}.")
    return value


def from_dict(cls: type, d: dict | None, prefix: str = "") -> Any:
    """Build dataclass `cls` from dict `d`; unknown keys and wrong types are UserErrors naming the key."""
    d = d or {}
    if not isinstance(d, dict):
        raise UserError(f"config section '{prefix or cls.__name__}' must be a mapping, got {d!r}.")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - set(fields))
    if unknown:
        where = f"{prefix}.{unknown[0]}" if prefix else unknown[0]
        raise UserError(f"unknown config key '{where}'; allowed keys{' in ' + prefix if prefix else ''} are: {', '.join(fields)}.")
    kwargs = {k: _check_type(v, hints[k], f"{prefix}.{k}" if prefix else k) for k, v in d.items()}
    try:
        return cls(**kwargs)
    except ValueError as e:  # __post_init__ validation of values
        raise UserError(f"invalid config{' section ' + prefix if prefix else ''}: {e}") from None


def to_dict(obj: Any) -> Any:
    """Dataclass (nested) -> plain dict of builtins, the inverse of `from_dict` (tuples become lists)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    return obj


def parse_override(s: str) -> tuple[list[str], Any]:
    """'section.key=value' -> (['section', 'key'], value parsed as YAML scalar)."""
    import yaml

    if "=" not in s:
        raise UserError(f"override '{s}' is not of the form section.key=value.")
    key, raw = s.split("=", 1)
    try:
        value = yaml.safe_load(raw)
    except yaml.YAMLError:
        value = raw
    return key.strip().split("."), value


def load_yaml(path: str | os.PathLike) -> dict:
    """Read a YAML mapping, with user-facing errors for a missing file or bad syntax."""
    import yaml

    p = Path(path)
    if not p.is_file():
        raise UserError(f"config file '{p}' does not exist; pass an existing YAML file.")
    try:
        d = yaml.safe_load(p.read_text())
    except yaml.YAMLError as e:
        raise UserError(f"config file '{p}' is not valid YAML ({str(e).splitlines()[0]}); fix its syntax.") from None
    if d is None:
        return {}
    if not isinstance(d, dict):
        raise UserError(f"config file '{p}' must contain a mapping of sections, not {type(d).__name__}.")
    return d


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside `path`; on success it is renamed onto `path`, on error removed."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as e:
        raise UserError(f"cannot write '{path}' ({e.strerror or e}); choose a folder you can write to.") from None
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _probe_writable(folder: Path) -> None:
    """Make `folder` (and its parents) and write a temporary file in it; OSError if either fails."""
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryFile(dir=folder):
        pass


def output_dir(path: str | os.PathLike, what: str = "output") -> Path:
    """Create folder `path` (and its parents) and check that files can be written in it.

    A folder that cannot be made or written is a UserError before any work starts, not an OSError
    traceback after it.
    """
    path = Path(path)
    try:
        _probe_writable(path)
    except OSError as e:
        raise UserError(f"cannot write the {what} folder '{path}' ({e.strerror or e}); "
                        f"choose a folder you can write to with --out.") from None
    return path


def check_writable(path: str | os.PathLike, flag: str, folder: bool) -> None:
    """Refuse a `flag` path (a folder, or a file when not `folder`) that cannot be written, before the
    work whose results it would hold; unlike `output_dir`, the folders made to find out are removed again."""
    p = Path(path)
    if folder and p.exists() and not p.is_dir():
        raise UserError(f"{flag} '{p}' is a file; pass a folder.")
    if not folder and p.is_dir():
        raise UserError(f"{flag} '{p}' is a folder; pass a file name.")
    where = p if folder else p.parent
    made = [q for q in (where, *where.parents) if not q.exists()]  # innermost first
    try:
        _probe_writable(where)
    except OSError as e:
        raise UserError(f"cannot write {flag} '{p}' ({e.strerror or e}); choose a path you can write to.") from None
    finally:
        for q in made:
            with contextlib.suppress(OSError):
                q.rmdir()


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write `data` to `path` atomically (temporary file + rename)."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write `text` to `path` atomically (temporary file + rename)."""
    atomic_write_bytes(path, text.encode())


def require(module: str, package: str, purpose: str) -> Any:
    """Import an optional library or raise a UserError naming the pip package to install."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise UserError(f"{purpose} needs the optional package '{package}'; install it with `pip install {package}` "
                        f"(or `pip install -r requirements-robot.txt`).") from None


def read_json_or_none(path: str | os.PathLike) -> Any:
    """A JSON file this project wrote, or None when it is missing or was cut short (the caller then makes it
    again)."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError):
        return None


def append_jsonl(path: str | os.PathLike, record: dict) -> None:
    """Append `record` as one JSON line and fsync, so a crash loses at most the line being written."""
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")
        f.flush()
        os.fsync(f.fileno())


def tally(items: Sequence[str]) -> dict[str, int]:
    """{item: count}, most frequent first (ties by name): how tables count failure reasons."""
    counts: dict[str, int] = {}
    for x in items:
        counts[x] = counts.get(x, 0) + 1
    return dict(sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])))


def parse_names(spec: str, valid: Sequence[str], what: str, all_word: str | None = "all") -> list[str]:
    """Comma-separated names from `valid` (or `all_word` for all of them); a UserError names the bad one."""
    if all_word is not None and spec.strip() == all_word:
        return list(valid)
    got = [s.strip() for s in spec.split(",") if s.strip()]
    bad = [g for g in got if g not in valid]
    if bad or not got:
        also = f" or '{all_word}'" if all_word is not None else ""
        raise UserError(f"unknown {what} '{bad[0] if bad else spec}'; choose from {', '.join(valid)}{also}.")
    return got


def format_table(header: Sequence[str], rows: Sequence[Sequence[Any]], left: int = 1) -> str:
    """An aligned text table: a header, a rule, one line per row; the first `left` columns are
    left-aligned (names), the others right-aligned (numbers). Every table the commands print uses it."""
    cells = [[str(c) for c in header]] + [[str(c) for c in r] for r in rows]
    if any(len(r) != len(header) for r in cells):
        raise ValueError(f"every row needs {len(header)} cells")
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    fmt = lambda r: "  ".join(c.ljust(w) if i < left else c.rjust(w)  # noqa: E731
                              for i, (c, w) in enumerate(zip(r, widths))).rstrip()
    return "\n".join([fmt(cells[0]), "  ".join("-" * w for w in widths)] + [fmt(r) for r in cells[1:]])


# =============================================================================================
# Worker pools: episodes of collect and eval, one simulator per process
# =============================================================================================
def usable_cores() -> int:
    """CPU cores this process may run on (its affinity where the platform tells it)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


class InlinePool:
    """workers=1: jobs run in this process, in the order submitted, on one `runner_cls(*args)`."""

    def __init__(self, runner_cls: type, *args: Any):
        self.runner, self.done = runner_cls(*args), deque()

    def submit(self, job: Any) -> None:
        self.done.append(self.runner.run(job))

    def get(self) -> dict:
        return self.done.popleft()

    def close(self) -> None:
        self.runner.close()


def _pool_worker(jobs: Any, results: Any, runner_cls: type, args: tuple) -> None:
    """Entry point of a worker process: jobs in, ("ok" | "user" | "error", payload) out, until a None job."""
    runner = None
    try:
        runner = runner_cls(*args)
        while (job := jobs.get()) is not None:
            try:
                results.put(("ok", runner.run(job)))
            except UserError as e:
                results.put(("user", str(e)))
            except Exception:
                results.put(("error", traceback.format_exc()))
    except KeyboardInterrupt:
        pass
    except UserError as e:  # the runner could not start (a bad checkpoint, a missing library)
        results.put(("user", str(e)))
    except Exception:
        results.put(("error", traceback.format_exc()))
    finally:
        if runner is not None:
            runner.close()


class ProcessPool:
    """`n` spawned worker processes, each with its own `runner_cls(*args)` (and so its own simulator), fed
    one job at a time; `runner_cls` and `args` must pickle. Spawned, never forked: a forked pybullet or
    torch parent is not safe to copy. `what` names the command in the message of a worker that died."""

    def __init__(self, n: int, runner_cls: type, *args: Any, what: str = "worker"):
        ctx = mp.get_context("spawn")
        self.what = what
        self.jobs, self.results = ctx.Queue(), ctx.Queue()
        self.procs = [ctx.Process(target=_pool_worker, args=(self.jobs, self.results, runner_cls, args), daemon=True)
                      for _ in range(n)]
        for p in self.procs:
            p.start()

    def submit(self, job: Any) -> None:
        self.jobs.put(job)

    def get(self) -> dict:
        while True:
            try:
                kind, payload = self.results.get(timeout=1.0)
                break
            except queue.Empty:
                dead = [p.exitcode for p in self.procs if p.exitcode is not None]
                if dead:
                    raise UserError(f"a worker of {self.what} died (exit code {dead[0]}; -9 is usually out of "
                                    f"memory); whole episodes are kept: rerun the same command to resume, or with "
                                    f"fewer workers into another --out.") from None
        if kind == "user":
            raise UserError(payload)
        if kind == "error":
            raise RuntimeError(f"a worker of {self.what} failed:\n{payload}")
        return payload

    def close(self) -> None:
        for _ in self.procs:
            self.jobs.put(None)
        for p in self.procs:
            p.join(timeout=10)
            if p.is_alive():
                p.terminate()
                p.join()


def make_pool(workers: int, runner_cls: type, *args: Any, what: str = "worker") -> InlinePool | ProcessPool:
    """An `InlinePool` for workers=1, else a `ProcessPool` of that many processes."""
    return InlinePool(runner_cls, *args) if workers == 1 else ProcessPool(workers, runner_cls, *args, what=what)
