"""Tests of data.py and collect.py: episode files, metadata, format versions, collect (against a small fake
env, and a few slow ones through the real simulator), windowing, normalization, delta actions, split, the
cached dataset and its batches.

Run: .venv/bin/python -m pytest tests/test_data.py -q   (add -m "not slow" to skip the spawning ones)
"""
from __future__ import annotations

import json
import math
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

import collect
import data
import sim
import synthetic
from common import UserError

IMG = 8  # image size of the fake env


# ---------------------------------------------------------------------------------------------
# a fake env with the interface of sim.Env: a seeded random walk whose outcome depends on the seed
# ---------------------------------------------------------------------------------------------
class FakeEnv:
    max_steps = 40

    def __init__(self, task: str, condition: str = "normal", image_size: int = IMG, fail_every: int = 4,
                 reason: str | None = "fake slip"):
        self.task, self.image_size, self.fail_every, self.reason = task, image_size, fail_every, reason
        self.resets = 0

    def _obs(self) -> dict:
        return {"images": self.rng.integers(0, 256, (2, 3, self.image_size, self.image_size), dtype=np.uint8),
                "state": self.q.astype(np.float32),
                "tactile": self.rng.random((2, 7, 4), dtype=np.float32),
                "instruction": f"do {self.task}"}

    def reset(self, seed: int):
        self.resets += 1
        self.rng = np.random.default_rng(seed)
        self.seed, self.t = seed, 0
        self.length = 5 + seed % 7  # episodes of different lengths
        self.q = self.rng.normal(size=7)
        return self._obs(), {}

    def step(self, action):
        self.q = self.q + 0.1 * (np.asarray(action) - self.q) + 0.01 * self.rng.normal(size=7)
        self.t += 1
        done = self.t >= self.length
        success = done and self.seed % self.fail_every != 1 % self.fail_every
        return self._obs(), 0.0, done, False, {"success": success,
                                               "failure": self.reason if done and not success else None}

    def close(self) -> None:
        pass


class FakeExpert:
    def __init__(self, env: FakeEnv):
        self.env = env

    def reset(self) -> None:
        pass

    def act(self, obs: dict) -> np.ndarray:
        a = -obs["state"].copy()
        a[6] = float(obs["tactile"].mean() > 0.5)  # gripper in [0, 1]
        return a


def fake_factory(task: str, condition: str, image_size: int):
    env = FakeEnv(task, condition, image_size)
    return env, FakeExpert(env)


def failing_factory(task: str, condition: str, image_size: int):
    env = FakeEnv(task, condition, image_size, fail_every=1, reason=None)  # every seed fails, saying nothing
    return env, FakeExpert(env)


def make_episode(T: int = 6, seed: int = 0, task: str = "peg", size: int = IMG) -> dict:
    rng = np.random.default_rng(seed)
    return {"images": rng.integers(0, 256, (T, 2, 3, size, size), dtype=np.uint8),
            "state": rng.normal(size=(T, 7)).astype(np.float32),
            "actions": rng.normal(size=(T, 7)).astype(np.float32),
            "tactile": rng.random((T, 2, 7, 4), dtype=np.float32),
            "task": task, "instruction": f"do {task}", "seed": seed, "success": True, "env": "sim",
            "expert": "tactile", "interrupted": False}


def episodes_equal(a: Path, b: Path) -> bool:
    ea, eb = data.load_episode(a), data.load_episode(b)
    return all(np.array_equal(ea[k], eb[k]) if isinstance(ea[k], np.ndarray) else ea[k] == eb[k] for k in ea)


# ---------------------------------------------------------------------------------------------
# episode files
# ---------------------------------------------------------------------------------------------
def test_save_load_round_trip(tmp_path):
    ep = make_episode(T=7)
    ep["success"], ep["seed"] = np.bool_(True), np.int64(0)  # numpy scalars are accepted
    path = data.save_episode(tmp_path / "peg_000000.npz", ep)
    assert sorted(os.listdir(tmp_path)) == ["peg_000000.npz"]  # no stray temporary, no doubled .npz suffix
    back = data.load_episode(path)
    for k in data.ARRAY_KEYS:
        assert back[k].dtype == ep[k].dtype and np.array_equal(back[k], ep[k])
    assert (back["task"], back["instruction"], back["seed"], back["success"], back["env"]) == \
        ("peg", "do peg", 0, True, "sim")
    assert back["format_version"] == data.FORMAT_VERSION
    part = data.load_episode(path, keys=("state",))
    assert "images" not in part and part["state"].shape == (7, 7)


def test_save_rejects_malformed_episode(tmp_path):
    ep = make_episode()
    ep["actions"] = ep["actions"][:-1]  # one step short
    with pytest.raises(ValueError, match="lengths"):
        data.save_episode(tmp_path / "x.npz", ep)
    ep = make_episode()
    ep["images"] = ep["images"].astype(np.float32)
    with pytest.raises(ValueError, match="dtype"):
        data.save_episode(tmp_path / "x.npz", ep)
    assert not list(tmp_path.iterdir())


def test_truncated_and_corrupted_files_name_the_file(tmp_path):
    path = data.save_episode(tmp_path / "peg_000001.npz", make_episode(T=20))
    raw = path.read_bytes()
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(raw[: len(raw) // 2])
    corrupted = tmp_path / "corrupted.npz"
    mid = len(raw) // 2
    corrupted.write_bytes(raw[:mid] + bytes(b ^ 0xFF for b in raw[mid:mid + 64]) + raw[mid + 64:])
    empty = tmp_path / "empty.npz"
    empty.write_bytes(b"")
    for bad in (truncated, corrupted, empty):
        with pytest.raises(UserError, match="corrupted or truncated") as e:
            data.load_episode(bad)
        assert str(bad) in str(e.value) and "rerun collect" in str(e.value)
    np.savez(tmp_path / "nokeys.npz", images=np.zeros(3))
    with pytest.raises(UserError, match="missing"):
        data.load_episode(tmp_path / "nokeys.npz")
    with pytest.raises(UserError, match="does not exist"):
        data.load_episode(tmp_path / "absent.npz")


def test_atomic_write_leaves_nothing_on_error(tmp_path, monkeypatch):
    def boom(f, **arrays):
        f.write(b"PK partial bytes")
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez_compressed", boom)
    with pytest.raises(OSError, match="disk full"):
        data.save_episode(tmp_path / "peg_000002.npz", make_episode())
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------------------------
# windowing
# ---------------------------------------------------------------------------------------------
def test_window_indices_hand_computed():
    T = 12
    hist, fut, act, mask = data.window_indices(T, 0)
    assert hist.tolist() == [0] * 10
    assert fut.tolist() == [5, 10, 11, 11]
    assert act.tolist() == list(range(12)) + [11] * 8
    assert mask.tolist() == [True] * 12 + [False] * 8

    hist, fut, act, mask = data.window_indices(T, 3)
    assert hist.tolist() == [0, 0, 0, 0, 0, 0, 0, 1, 2, 3]  # t-9..t = -6..3, before the start -> frame 0
    assert fut.tolist() == [8, 11, 11, 11]
    assert act.tolist() == list(range(3, 12)) + [11] * 11
    assert mask.tolist() == [True] * 9 + [False] * 11

    hist, fut, act, mask = data.window_indices(T, 11)  # last step
    assert hist.tolist() == list(range(2, 12))
    assert fut.tolist() == [11] * 4
    assert act.tolist() == [11] * 20
    assert mask.tolist() == [True] + [False] * 19

    # vectorized over t with per-row T gives the same rows
    hist, fut, act, mask = data.window_indices(np.array([12, 30]), np.array([3, 25]), history=3, offsets=(2, 4),
                                               horizon=6)
    assert hist.tolist() == [[1, 2, 3], [23, 24, 25]]
    assert fut.tolist() == [[5, 7], [27, 29]]
    assert act.tolist() == [[3, 4, 5, 6, 7, 8], [25, 26, 27, 28, 29, 29]]
    assert mask.tolist() == [[True] * 6, [True] * 5 + [False]]


# ---------------------------------------------------------------------------------------------
# normalization
# ---------------------------------------------------------------------------------------------
def test_normalizer_quantiles_and_round_trip():
    x = np.arange(101, dtype=np.float32)[:, None].repeat(7, 1)  # [101, 7] values 0..100
    x[:, 6] = 1.0  # a gripper that never moves
    norm = data.Normalizer.fit(x, 2 * x)
    np.testing.assert_allclose(norm.state_q01[:6], 1.0)
    np.testing.assert_allclose(norm.state_q99[:6], 99.0)
    np.testing.assert_allclose(norm.action_q99[:6], 198.0)
    y = norm.normalize_state(x)
    np.testing.assert_allclose(y[[1, 50, 99], 0], [-1.0, 0.0, 1.0], atol=1e-6)
    assert np.all(y[:, 6] == 0.0)  # constant dimension -> 0, no division by zero
    assert y.min() >= -1.5 and y.max() <= 1.5
    a = np.random.default_rng(0).uniform(0, 200, size=(5, 7)).astype(np.float32)
    a[:, 6] = 2.0
    np.testing.assert_allclose(norm.unnormalize_actions(norm.normalize_actions(a)), a, rtol=1e-5, atol=1e-4)
    at = torch.from_numpy(a)
    np.testing.assert_allclose(norm.normalize_actions(at).numpy(), norm.normalize_actions(a), atol=1e-6)
    np.testing.assert_allclose(norm.unnormalize_actions(norm.normalize_actions(at)).numpy(), a, rtol=1e-5, atol=1e-4)
    # clipped far outside the training range
    assert norm.normalize_state(np.full((1, 7), 1e6, np.float32))[0, 0] == 1.5


def test_normalizer_state_dict_survives_weights_only_checkpoint(tmp_path):
    rng = np.random.default_rng(1)
    norm = data.Normalizer.fit(rng.normal(size=(50, 7)), rng.normal(size=(50, 7)), clip=2.0)
    torch.save({"normalizer": norm.state_dict()}, tmp_path / "ckpt.pt")
    back = data.Normalizer.from_state_dict(torch.load(tmp_path / "ckpt.pt", weights_only=True)["normalizer"])
    for k in ("state_q01", "state_q99", "action_q01", "action_q99"):
        np.testing.assert_array_equal(getattr(back, k), getattr(norm, k))
    assert back.clip == 2.0
    with pytest.raises(UserError, match="lack"):
        data.Normalizer.from_state_dict({"state_q01": [0.0]})


def test_to_delta_and_from_delta_are_inverse_and_leave_their_inputs_alone():
    rng = np.random.default_rng(3)
    chunk = rng.normal(size=(4, 5, 7)).astype(np.float32)  # [B, H, A]
    state = rng.normal(size=(4, 7)).astype(np.float32)  # [B, S]
    chunk0, state0 = chunk.copy(), state.copy()
    d = data.to_delta(chunk, state, data.JOINTS)  # [B, H, A]
    assert np.array_equal(chunk, chunk0) and np.array_equal(state, state0)
    for b in range(4):
        for h in range(5):
            assert np.array_equal(d[b, h, :6], chunk[b, h, :6] - state[b, :6]) and d[b, h, 6] == chunk[b, h, 6]
    back = data.from_delta(d, state, data.JOINTS)
    assert not np.shares_memory(back, d) and np.array_equal(d, data.to_delta(chunk0, state0, 6))
    np.testing.assert_allclose(back, chunk, atol=1e-6)
    np.testing.assert_array_equal(data.from_delta(d[0], state[0], 6), back[0])  # one chunk [H, A], state [S]
    ct, st = torch.from_numpy(chunk), torch.from_numpy(state)
    dt = data.to_delta(ct, st, 6)
    assert torch.equal(dt, torch.from_numpy(d)) and torch.equal(ct, torch.from_numpy(chunk0))
    bt = data.from_delta(dt, st, 6)
    assert torch.equal(bt, torch.from_numpy(back)) and torch.equal(dt, torch.from_numpy(d))
    same = data.to_delta(chunk, state, 0)
    assert np.array_equal(same, chunk) and not np.shares_memory(same, chunk)
    s8 = np.concatenate([state, state[:, :1] + 5], 1)  # [B, 8]: the gripper command in force last
    d8 = data.to_delta(chunk, s8, 7, gripper_ref=7)
    assert np.array_equal(d8[..., :6], data.to_delta(chunk, state, 6)[..., :6])
    assert np.array_equal(d8[..., 6], chunk[..., 6] - s8[:, None, 7])
    np.testing.assert_allclose(data.from_delta(d8, s8, 7, gripper_ref=7), chunk, atol=1e-6)
    assert torch.equal(data.to_delta(ct, torch.from_numpy(s8), 7, gripper_ref=7), torch.from_numpy(d8))


def _teacher_chunk(q0: np.ndarray, moves: list[tuple[np.ndarray, float]]) -> np.ndarray:
    """Joint targets [H, 7] the way the scripted teacher makes them: TCP moves by (dp, dyaw) per step,
    each step through `ur_ik` seeded by the previous one; the gripper at 0.8."""
    import kinematics

    p, R = kinematics.tcp_pose(q0)
    yaw = math.atan2(-R[1, 0], -R[0, 0])  # down_rotation(yaw) = [[-c, -s, 0], [-s, c, 0], [0, 0, -1]]
    out, q = [], q0
    for dp, dyaw in moves:
        p, yaw = p + dp, yaw + dyaw
        q = kinematics.ur_ik(p, kinematics.down_rotation(yaw), q, iters=100)
        out.append(np.append(q, 0.8))
    return np.array(out)


def test_tcp_delta_of_a_turn_and_a_pull_up_and_back_to_joints():
    """A turn about the tool axis and a straight pull-up, made as joint targets by IK: in the TCP frame
    the turn is one dim (rotation about tool z) and the pull-up another (base z), and `from_tcp_delta`
    gives the joint targets back."""
    import kinematics

    q0 = kinematics.ur_ik(np.array([0.5, 0.0, 0.12]), kinematics.down_rotation(math.pi), np.array(
        [math.pi, -1.75, 1.75, -math.pi / 2, -math.pi / 2, 0.0]), iters=200)
    turn = [(np.zeros(3), 0.05)] * 6  # 0.3 rad about the tool axis
    up = [(np.array([0, 0, 0.001]), 0.0)] * 4  # 4 mm up
    chunk = _teacher_chunk(q0, turn + up)  # [10, 7]
    assert np.abs(chunk[5, :5] - q0[:5]).max() < 1e-6 and np.abs(chunk[9, :5] - chunk[5, :5]).max() > 1e-3  # the pull-up moves several joints
    state = np.append(q0, 0.5).astype(np.float32)
    d = data.to_tcp_delta(chunk, state)  # [10, 7]
    np.testing.assert_allclose(d[:6, :5], 0, atol=1e-6)
    np.testing.assert_allclose(d[:6, 5], -0.05 * np.arange(1, 7), atol=1e-6)  # tool z points down: -yaw
    np.testing.assert_allclose(d[6:, 2], 0.001 * np.arange(1, 5), atol=1e-6)
    np.testing.assert_allclose(d[6:, [0, 1, 3, 4]], 0, atol=1e-6)
    assert np.array_equal(d[:, 6], chunk[:, 6])
    np.testing.assert_allclose(data.to_tcp_delta(chunk, state, gripper=True)[:, 6], chunk[:, 6] - 0.5, atol=1e-7)
    np.testing.assert_allclose(data.from_tcp_delta(d, state), chunk, atol=1e-6)
    np.testing.assert_allclose(data.from_tcp_delta(d, state, steps=3), chunk[:3], atol=1e-6)
    dg = data.to_tcp_delta(chunk, state, gripper=True)
    np.testing.assert_allclose(data.from_tcp_delta(dg, state, gripper=True), chunk, atol=1e-6)
    s8 = np.append(state, 0.9).astype(np.float32)  # S = 8: the gripper command in force last
    d8 = data.chunk_to_model(chunk, s8, 7, "tcp", gripper_ref=7)
    np.testing.assert_allclose(d8[:, 6], chunk[:, 6] - 0.9, atol=1e-7)
    np.testing.assert_allclose(data.chunk_from_model(d8, s8, 7, "tcp", gripper_ref=7), chunk, atol=1e-6)
    # batched: one chunk per state, the same numbers as one at a time
    both = data.to_tcp_delta(np.stack([chunk, chunk[::-1]]), np.stack([state, np.append(chunk[9, :6], 0.1)]))
    np.testing.assert_allclose(both[0], d, atol=1e-9)
    np.testing.assert_allclose(both[1], data.to_tcp_delta(chunk[::-1], np.append(chunk[9, :6], 0.1)), atol=1e-9)
    # chunk_to_model / chunk_from_model pick the frame
    np.testing.assert_array_equal(data.chunk_to_model(chunk, state, 6, "tcp"), d)
    np.testing.assert_array_equal(data.chunk_to_model(chunk, state, 6, "joint"), data.to_delta(chunk, state, 6))
    np.testing.assert_array_equal(data.chunk_to_model(chunk, state, 0, "joint"), chunk)


# ---------------------------------------------------------------------------------------------
# collect with the fake env, metadata, split
# ---------------------------------------------------------------------------------------------
def run_collect(out: Path, workers: int = 1, episodes: int = 3, tasks=("peg", "chip"), factory=fake_factory, **kw):
    return collect.collect(list(tasks), episodes, out, workers=workers, seed=0, image_size=IMG, progress=False,
                        env_factory=factory, **kw)


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    """One fake collection shared by the dataset tests: 2 tasks x 3 episodes."""
    out = tmp_path_factory.mktemp("demos")
    run_collect(out)
    return out


def test_collect_writes_episodes_and_metadata(collected):
    meta = data.read_metadata(collected)
    assert meta["finished"] and meta["fps"] == 60 and meta["image_size"] == IMG and meta["n_cams"] == 2
    assert (meta["state_dim"], meta["action_dim"], meta["tactile_shape"]) == (7, 7, [2, 7, 4])
    files = data.metadata_files(meta)
    assert len(files) == 6 and all(f.is_file() for f in files)
    # the fake expert fails every seed with seed % 4 == 1 (attempt 1 of peg); only successes are kept
    assert meta["tasks"]["peg"]["failed_seeds"] == [1]
    assert [e["seed"] for e in meta["episodes"] if e["task"] == "peg"] == [0, 2, 3]
    for e, f in zip(meta["episodes"], files):
        ep = data.load_episode(f)
        assert ep["success"] and ep["task"] == e["task"] and ep["seed"] == e["seed"]
        assert ep["state"].shape[0] == e["steps"] == 5 + e["seed"] % 7
        # the action at t is the one the expert chose from the observation at t
        assert np.allclose(ep["actions"][:, :6], -ep["state"][:, :6])
    lines = (collected / collect.ATTEMPTS_NAME).read_text().splitlines()
    assert len(lines) == 8  # per task 3 successes + the failed attempt 1 (seeds 1 and 100001)
    # why each failed attempt failed: the env's info["failure"] at its last step, logged and tallied
    failed = [json.loads(x) for x in lines if not json.loads(x)["success"]]
    assert [(r["seed"], r["failure"]) for r in failed] == [(1, "fake slip"), (100001, "fake slip")]
    assert meta["tasks"]["peg"]["failures"] == meta["tasks"]["chip"]["failures"] == {"fake slip": 1}
    data.check_metadata(meta, image_size=IMG, n_cams=2)
    with pytest.raises(UserError, match="image_size=8 but the config asks for 64"):
        data.check_metadata(meta, image_size=64)


def test_collect_resumes_without_redoing_episodes(tmp_path):
    out = tmp_path / "demos"
    run_collect(out)
    stamps = {p.name: p.stat().st_mtime_ns for p in out.glob("*.npz")}
    again = run_collect(out)
    assert again["attempts_run"] == 0  # neither the episodes nor the logged failure are redone
    assert {p.name: p.stat().st_mtime_ns for p in out.glob("*.npz")} == stamps
    victim = sorted(out.glob("chip_*.npz"))[1]
    ref = data.load_episode(victim)
    victim.unlink()  # what a user does with a corrupted file
    third = run_collect(out)
    assert third["attempts_run"] == 1 and victim.is_file()
    assert all(np.array_equal(ref[k], data.load_episode(victim)[k]) for k in data.ARRAY_KEYS)
    more = run_collect(out, episodes=4)  # asking for more continues with the next attempts
    assert more["attempts_run"] == 2 and len(data.read_metadata(out)["episodes"]) == 8
    assert more["tasks"]["peg"]["failures"] == {"fake slip": 1}
    # a log written before reasons were kept: its failures count as "unknown", and are still not redone
    log = out / collect.ATTEMPTS_NAME
    lines = [json.loads(x) for x in log.read_text().splitlines()]
    log.write_text("".join(json.dumps({k: v for k, v in r.items() if k != "failure"}) + "\n" for r in lines))
    old = run_collect(out, episodes=4)
    assert old["attempts_run"] == 0 and old["tasks"]["peg"]["failures"] == {"unknown": 1}


def test_tail_records_the_chip_teachers_whole_release_past_the_success():
    """Without a tail a chip demonstration ends one step into the release (the chip then touches nothing);
    with one, the same episode goes on, identical up to there, and shows the gripper opening further."""
    import sim
    import tasks
    env = sim.Env("chip", image_size=IMG, config=sim.SimConfig(pose_scale=0.0))
    try:
        short = collect.record_attempt(env, tasks.Expert(env, "tactile"), "chip", 3, "tactile")
        long = collect.record_attempt(env, tasks.Expert(env, "tactile"), "chip", 3, "tactile", tail=12)
    finally:
        env.close()
    n = len(short["actions"])
    assert short["success"] and long["success"] and len(long["actions"]) == n + 12
    assert all(np.array_equal(short[k], long[k][:n]) for k in data.ARRAY_KEYS)
    grip = long["actions"][:, -1]  # [T]
    assert grip[n - 1] < grip[n - 2] - 0.1  # the last step without a tail: the first step of the opening
    assert grip[n:].min() < grip[n - 1] - 0.1  # the tail: the rest of it


class FailingTailEnv(FakeEnv):
    def step(self, action):
        obs, r, done, trunc, info = super().step(action)
        return obs, r, done, trunc, {**info, "failed": self.t == self.length + 3}  # the 3rd step past the end


def test_tail_stops_before_the_step_that_fails_the_task():
    env = FailingTailEnv("peg")
    ep = collect.record_attempt(env, FakeExpert(env), "peg", 0, "fake", tail=10)
    assert ep["success"] and len(ep["actions"]) == env.length + 2  # tail steps 1 and 2; the 3rd failed
    assert len(collect.record_attempt(env, FakeExpert(env), "peg", 0, "fake")["actions"]) == env.length


def test_collect_records_the_tail_and_resumes_only_with_the_same(tmp_path):
    out = tmp_path / "demos"
    run_collect(out, episodes=1, tail=4)
    assert data.read_metadata(out)["settings"]["tail"] == 4
    assert run_collect(out, episodes=1, tail=4)["attempts_run"] == 0
    with pytest.raises(UserError, match="tail=4"):
        run_collect(out, episodes=1)
    for bad in (-1, 101, 2.5):
        with pytest.raises(UserError, match="--tail"):
            run_collect(tmp_path / "other", episodes=1, tail=bad)
    assert not (tmp_path / "other").exists()


class CrashingEnv(FakeEnv):
    def reset(self, seed: int):
        if seed == 2:
            raise KeyboardInterrupt  # the user presses Ctrl-C during attempt 2 of peg
        return super().reset(seed)


def crashing_factory(task: str, condition: str, image_size: int):
    env = CrashingEnv(task, condition, image_size)
    return env, FakeExpert(env)


def test_interrupted_collect_resumes_to_the_same_dataset(tmp_path, collected):
    out = tmp_path / "demos"
    with pytest.raises(KeyboardInterrupt):
        run_collect(out, factory=crashing_factory)
    with pytest.raises(UserError, match="did not finish"):
        data.read_metadata(out)
    with pytest.raises(UserError, match="seed=0"):
        collect.collect(["peg"], 3, out, seed=5, image_size=IMG, progress=False, env_factory=fake_factory)
    run_collect(out)
    a, b = data.read_metadata(out), data.read_metadata(collected)
    assert a["episodes"] == b["episodes"]
    assert all(episodes_equal(out / e["file"], collected / e["file"]) for e in a["episodes"])


@pytest.mark.slow
def test_collect_does_not_depend_on_workers(tmp_path, collected):
    out = tmp_path / "two_workers"
    run_collect(out, workers=2)
    a, b = data.read_metadata(out), data.read_metadata(collected)
    assert {k: v for k, v in a.items() if k != "folder"} == {k: v for k, v in b.items() if k != "folder"}
    assert all(episodes_equal(out / e["file"], collected / e["file"]) for e in a["episodes"])


def test_collect_gives_up_with_a_clear_message(tmp_path):
    with pytest.raises(UserError, match="succeeded in only 0 of 6 attempts on task 'peg'"):
        run_collect(tmp_path / "d", episodes=2, tasks=("peg",), factory=failing_factory)
    assert json.loads((tmp_path / "d" / "meta.json").read_text())["tasks"]["peg"]["failures"] == {"unknown": 6}
    with pytest.raises(UserError, match="unknown task 'nope'"):
        run_collect(tmp_path / "e", tasks=("nope",))


def test_read_metadata_missing_or_empty_folder(tmp_path):
    with pytest.raises(UserError, match="does not exist"):
        data.read_metadata(tmp_path / "absent")
    with pytest.raises(UserError, match="holds no demonstrations"):
        data.read_metadata(tmp_path)
    (tmp_path / "meta.json").write_text("{not json")
    with pytest.raises(UserError, match="corrupted"):
        data.read_metadata(tmp_path)


def test_index_folder_lists_only_whole_successful_demonstrations(tmp_path):
    for i, (success, interrupted) in enumerate([(True, False), (False, False), (False, True), (True, False)]):
        ep = make_episode(T=4 + i, seed=i, task="cap")
        ep.update(success=success, interrupted=interrupted, env="real")
        data.save_episode(tmp_path / f"cap_real_{i:04d}.npz", ep)
    meta = data.index_folder(tmp_path, env="real", fps=30.0)
    assert [e["file"] for e in data.read_metadata(tmp_path)["episodes"]] == ["cap_real_0000.npz", "cap_real_0003.npz"]
    assert (meta["fps"], meta["image_size"], meta["n_cams"], meta["env"]) == (30.0, IMG, 2, "real")


def test_split_is_by_episode_stratified_and_seeded(collected):
    meta = data.read_metadata(collected)
    tr, va = data.split_episodes(meta, val_fraction=0.34, seed=0)
    assert (tr, va) == data.split_episodes(collected, val_fraction=0.34, seed=0)
    assert len(va) == 2 and len(tr) == 4 and not set(tr) & set(va)
    assert {f.name.split("_")[0] for f in va} == {"peg", "chip"}  # one per task
    splits = {tuple(data.split_episodes(meta, 0.34, seed=s)[1]) for s in range(10)}
    assert len(splits) > 1  # the seed matters
    tr, va = data.split_episodes(meta, val_fraction=0.9, seed=0)
    assert {f.name.split("_")[0] for f in tr} == {"peg", "chip"}  # at least one train episode a task


# ---------------------------------------------------------------------------------------------
# dataset, batches, sampler
# ---------------------------------------------------------------------------------------------
def identity_normalizer() -> data.Normalizer:
    """Maps every value to itself (q01=-1, q99=1) without clipping, to read raw values out of batches."""
    return data.Normalizer(-np.ones(7), np.ones(7), -np.ones(7), np.ones(7), clip=1e9)


def test_dataset_windows_stay_inside_their_episode(tmp_path):
    files = []
    for e, T in enumerate((12, 4)):
        ep = make_episode(T=T, seed=e)
        t = np.arange(T, dtype=np.float32)
        ep["state"][:] = (100 * e + t)[:, None]
        ep["actions"][:] = (100 * e + t)[:, None]
        ep["tactile"][:] = (100 * e + t)[:, None, None, None]
        files.append(data.save_episode(tmp_path / f"peg_{e:06d}.npz", ep))
    ds = data.EpisodeDataset(files, identity_normalizer(), horizon=20, history=10, offsets=(5, 10, 15, 20))
    assert len(ds) == 16
    b = ds.get_batch([0, 3, 11, 12, 15])  # start, near the start, end of episode 0, start / end of episode 1
    tac = b["tactile"][:, :, 0, 0, 0].numpy()  # [B, K]
    assert tac[0].tolist() == [0] * 10
    assert tac[1].tolist() == [0, 0, 0, 0, 0, 0, 0, 1, 2, 3]
    assert tac[2].tolist() == list(range(2, 12))
    assert tac[3].tolist() == [100] * 10  # episode 1 does not see episode 0's frames
    assert tac[4].tolist() == [100] * 7 + [101, 102, 103]
    fut = b["tactile_future"][:, :, 0, 0, 0].numpy()  # [B, F]
    assert fut.tolist() == [[5, 10, 11, 11], [8, 11, 11, 11], [11] * 4, [103] * 4, [103] * 4]
    act = b["actions"][:, :, 0].numpy()  # [B, L]
    assert act[2].tolist() == [11] * 20 and act[3].tolist() == [100, 101, 102, 103] + [103] * 16
    assert b["actions_mask"].sum(1).tolist() == [12, 9, 1, 4, 1]
    assert b["state"][:, 0].tolist() == [0, 3, 11, 100, 103]


def test_get_batch_matches_items_and_a_naive_reference(collected):
    meta = data.read_metadata(collected)
    files = data.metadata_files(meta)
    norm = data.Normalizer.from_episodes(files)
    ds = data.EpisodeDataset(files, norm, horizon=6, history=3, offsets=(1, 3))
    idx = np.random.default_rng(0).integers(0, len(ds), size=16)
    batch = ds.get_batch(idx)
    items = data.collate([ds[int(i)] for i in idx])
    assert batch.keys() == items.keys()
    for k in batch:
        if isinstance(batch[k], list):
            assert batch[k] == items[k]
        else:
            assert batch[k].dtype == items[k].dtype and torch.equal(batch[k], items[k]), k
    assert batch["images"].shape == (16, 2, 3, IMG, IMG) and batch["images"].dtype == torch.uint8
    assert batch["tactile"].shape == (16, 3, 2, 7, 4) and batch["tactile_future"].shape == (16, 2, 2, 7, 4)
    assert batch["actions"].shape == (16, 6, 7) and batch["actions_mask"].dtype == torch.bool
    # naive reference: plain loops over the episode files
    eps = [data.load_episode(f) for f in files]
    rows = [(e, t) for e, ep in enumerate(eps) for t in range(len(ep["state"]))]
    for b, i in enumerate(idx):
        e, t = rows[i]
        ep, T = eps[e], len(eps[e]["state"])
        assert np.array_equal(batch["images"][b].numpy(), ep["images"][t])
        np.testing.assert_allclose(batch["state"][b].numpy(), norm.normalize_state(ep["state"][t]))
        for k, s in enumerate(range(t - 2, t + 1)):
            assert np.array_equal(batch["tactile"][b, k].numpy(), ep["tactile"][max(s, 0)])
        for k, o in enumerate((1, 3)):
            assert np.array_equal(batch["tactile_future"][b, k].numpy(), ep["tactile"][min(t + o, T - 1)])
        for k in range(6):
            np.testing.assert_allclose(batch["actions"][b, k].numpy(), norm.normalize_actions(ep["actions"][min(t + k, T - 1)]))
            assert bool(batch["actions_mask"][b, k]) == (t + k < T)
        assert batch["instruction"][b] == ep["instruction"] and batch["task"][b] == ep["task"]


def test_delta_actions_in_the_dataset_and_their_statistics(collected):
    """delta_dims=JOINTS: statistics and batches against plain loops over the episode files."""
    files = data.metadata_files(data.read_metadata(collected))
    norm = data.delta_chunk_stats(files, 6, data.JOINTS)
    eps = [data.load_episode(f) for f in files]

    def delta(ep, t, k):  # action t+k of a chunk taken at t, joints relative to the state at t
        a = ep["actions"][min(t + k, len(ep["state"]) - 1)].copy()
        a[:6] -= ep["state"][t, :6]
        return a

    chunks = [delta(ep, t, k) for ep in eps for t in range(len(ep["state"])) for k in range(6)]
    ref = data.Normalizer.fit(np.concatenate([e["state"] for e in eps]), np.stack(chunks))
    for k in ("state_q01", "state_q99", "action_q01", "action_q99"):
        np.testing.assert_array_equal(getattr(norm, k), getattr(ref, k))
    assert not np.allclose(norm.action_q01, data.Normalizer.from_episodes(files).action_q01)
    ds = data.EpisodeDataset(files, norm, horizon=6, history=3, offsets=(1, 3), delta_dims=data.JOINTS)
    idx = np.random.default_rng(1).integers(0, len(ds), size=12)
    batch = ds.get_batch(idx)
    assert torch.equal(batch["actions"], data.collate([ds[int(i)] for i in idx])["actions"])
    rows = [(e, t) for e, ep in enumerate(eps) for t in range(len(ep["state"]))]
    for b, i in enumerate(idx):
        e, t = rows[i]
        for k in range(6):
            np.testing.assert_allclose(batch["actions"][b, k].numpy(), norm.normalize_actions(delta(eps[e], t, k)),
                                       atol=1e-6)


def test_per_step_chunk_statistics_against_one_fit_per_chunk_step(collected):
    """per_step=True: action statistics [H, A], row k those of the k-th delta action of every chunk."""
    files = data.metadata_files(data.read_metadata(collected))
    H = 6
    norm = data.delta_chunk_stats(files, H, data.JOINTS, per_step=True)
    assert norm.per_step and norm.action_q01.shape == (H, 7) and norm.action_dim == 7
    eps = [data.load_episode(f) for f in files]
    state = np.concatenate([e["state"] for e in eps])
    for k in range(H):
        rows = []
        for ep in eps:
            T = len(ep["state"])
            a = ep["actions"][np.minimum(np.arange(T) + k, T - 1)].copy()  # [T, A]
            a[:, :6] -= ep["state"][:, :6]
            rows.append(a)
        ref = data.Normalizer.fit(state, np.concatenate(rows))
        np.testing.assert_array_equal(norm.action_q01[k], ref.action_q01)
        np.testing.assert_array_equal(norm.action_q99[k], ref.action_q99)
    whole = data.delta_chunk_stats(files, H, data.JOINTS)
    back = data.Normalizer.from_state_dict(norm.state_dict())  # the checkpoint keeps the shape
    assert back.per_step and np.array_equal(back.action_q99, norm.action_q99)
    ds = data.EpisodeDataset(files, norm, horizon=H, history=3, offsets=(1, 3), delta_dims=data.JOINTS)
    b = ds.get_batch(np.arange(len(ds)))
    raw = norm.unnormalize_actions(b["actions"].numpy())  # [N, H, A]
    ref_ds = data.EpisodeDataset(files, whole, horizon=H, history=3, offsets=(1, 3), delta_dims=data.JOINTS)
    np.testing.assert_allclose(raw, whole.unnormalize_actions(ref_ds.get_batch(np.arange(len(ds)))["actions"].numpy()),
                               atol=1e-5)  # the same chunks, only scaled differently
    with pytest.raises(UserError, match="horizon of 6"):
        data.EpisodeDataset(files, norm, horizon=4, history=3, offsets=(1, 3), delta_dims=data.JOINTS)


def test_cache_is_reused_and_rebuilt_when_files_change(tmp_path):
    files = [data.save_episode(tmp_path / f"peg_{i:06d}.npz", make_episode(T=5, seed=i)) for i in range(2)]
    norm = identity_normalizer()
    ds = data.EpisodeDataset(files, norm)
    first = ds.cache
    assert data.EpisodeDataset(files, norm).cache == first
    new = make_episode(T=9, seed=7)
    data.save_episode(files[1], new)
    os.utime(files[1], ns=(1, 1))  # a different mtime even on a coarse-clock filesystem
    ds2 = data.EpisodeDataset(files, norm)
    assert ds2.cache != first and not first.exists()  # stale cache pruned
    assert len(ds2) == 14 and np.array_equal(ds2.get_batch([13])["images"][0].numpy(), new["images"][-1])
    assert not [p for p in (tmp_path / data.CACHE_NAME).iterdir() if p.name.startswith(".")]
    with pytest.raises(UserError, match="no episode files"):
        data.EpisodeDataset([], norm)


def test_batch_sampler_is_seeded_and_resumable():
    s = data.BatchSampler(n=10, batch_size=3, seed=4)
    assert len(s) == 3
    it = s.iter_from(0)
    batches = [next(it) for _ in range(7)]
    assert all(len(b) == 3 for b in batches)
    assert sorted(np.concatenate(batches[:3]).tolist()) == sorted(set(np.concatenate(batches[:3]).tolist()))
    resumed = s.iter_from(4)
    for b in batches[4:]:
        assert np.array_equal(next(resumed), b)
    other = data.BatchSampler(n=10, batch_size=3, seed=5).iter_from(0)
    assert not all(np.array_equal(next(other), b) for b in batches[:3])
    r0, r1 = (next(data.BatchSampler(10, 5, seed=4, rank=r, world_size=2).iter_from(0)) for r in (0, 1))
    assert not set(r0.tolist()) & set(r1.tolist())


def test_cli_collect_unknown_task_exits_2(capsys):
    import cli

    assert cli.main(["collect", "--tasks", "peg,bogus", "--episodes", "1", "--out", "unused"]) == 2
    assert "unknown task 'bogus'" in capsys.readouterr().err


@pytest.mark.slow
def test_collect_with_the_real_simulator_is_worker_independent(tmp_path):
    """One oracle demonstration of two tasks through the real sim, with 1 and with 2 workers."""
    a = collect.collect(["peg", "wipe"], 1, tmp_path / "w1", workers=1, image_size=16, progress=False)
    collect.collect(["peg", "wipe"], 1, tmp_path / "w2", workers=2, image_size=16, progress=False)
    assert all(r["episodes"] == 1 for r in a["tasks"].values())
    m1, m2 = data.read_metadata(tmp_path / "w1"), data.read_metadata(tmp_path / "w2")
    assert m1["episodes"] == m2["episodes"] and m1["sim_config"] == m2["sim_config"] is not None
    for e in m1["episodes"]:
        assert episodes_equal(tmp_path / "w1" / e["file"], tmp_path / "w2" / e["file"])
    files = data.metadata_files(m1)
    ds = data.EpisodeDataset(files, data.Normalizer.from_episodes(files))
    b = ds.get_batch(np.arange(0, len(ds), 50))
    assert b["images"].shape[1:] == (2, 3, 16, 16) and torch.isfinite(b["actions"]).all()
    assert (b["tactile"] >= 0).all() and (b["tactile"] <= 1).all()  # sensor units, not normalized


@pytest.mark.slow
def test_collect_sim_settings_reach_the_workers_and_guard_resume(tmp_path):
    """--sim-set pose_scale=0 reaches the spawned workers, is recorded, and a resume must repeat it."""
    out = tmp_path / "p0"
    collect.collect(["peg"], 1, out, workers=2, image_size=16, progress=False, sim_config={"pose_scale": 0.0})
    meta = data.read_metadata(out)
    assert meta["sim_config"]["pose_scale"] == 0.0 and meta["settings"]["sim"] == {"pose_scale": 0.0}
    with pytest.raises(UserError, match="sim="):
        collect.collect(["peg"], 1, out, workers=1, image_size=16, progress=False)
    with pytest.raises(UserError, match="unknown config key 'sim.pose_sclae'"):
        collect.collect(["peg"], 1, tmp_path / "bad", image_size=16, progress=False, sim_config={"pose_sclae": 0.0})
    assert not (tmp_path / "bad").exists()
    with pytest.raises(UserError, match="pose_scale"):
        collect.collect(["peg"], 1, tmp_path / "neg", image_size=16, progress=False, sim_config={"pose_scale": -1.0})


def test_record_attempt_records_the_expert_label_and_executes_the_action():
    """An expert with a `label` (the oracle's DART detours) has the label recorded, its action executed."""
    class LabellingExpert(FakeExpert):
        def act(self, obs):
            a = super().act(obs)
            self.label = a + 1.0
            return a

    env = FakeEnv("peg")
    ep = collect.record_attempt(env, LabellingExpert(env), "peg", seed=3, teacher="tactile")
    env2 = FakeEnv("peg")
    ep2 = collect.record_attempt(env2, FakeExpert(env2), "peg", seed=3, teacher="tactile")
    assert np.allclose(ep["actions"], ep2["actions"] + 1.0)  # recorded: the labels
    assert np.array_equal(ep["state"], ep2["state"])  # executed: the same actions, so the same states


class ConstantPolicy:
    """Stands in for evaluate.Policy in `PolicyBursts`: acts with +5 in every dim, counts its calls."""

    def __init__(self):
        self.acts, self.observed, self.seeds = 0, 0, []

    def reset(self, seed=None):
        self.seeds.append(seed)

    def observe(self, obs):
        self.observed += 1

    def act(self, obs):
        self.acts += 1
        return np.full(7, 5.0)


def test_policy_bursts_execute_the_policy_and_record_the_teacher():
    """With bursts, the recorded action at every step is the teacher's answer to that step's observation
    (FakeExpert: -state, the gripper from the pads), the executed one the policy's during a burst: the
    states differ from a plain rollout's from the first burst on. The policy sees every step once (act
    or observe), its share of the steps is near the asked one, and the timing repeats with the seed."""
    class LongEnv(FakeEnv):
        max_steps = 4000

        def reset(self, seed):
            obs, info = super().reset(seed)
            self.length = 3000
            return obs, info

    share = 0.3
    eps = []
    for _ in range(2):
        env, policy = LongEnv("peg"), ConstantPolicy()
        bursts = collect.PolicyBursts(policy, share)
        eps.append(collect.record_attempt(env, FakeExpert(env), "peg", seed=3, teacher="tactile", bursts=bursts))
        assert policy.acts + policy.observed == 3000 and policy.acts == eps[-1]["policy_steps"]
        assert policy.seeds == [3]
    ep = eps[0]
    teacher = -ep["state"].astype(np.float64)  # [T, 7]
    teacher[:, 6] = (ep["tactile"].reshape(len(teacher), -1).mean(1) > 0.5)
    np.testing.assert_allclose(ep["actions"], teacher, atol=1e-6)
    assert abs(ep["policy_steps"] / 3000 - share) < 0.06
    env = LongEnv("peg")
    plain = collect.record_attempt(env, FakeExpert(env), "peg", seed=3, teacher="tactile")
    assert "policy_steps" not in plain and not np.array_equal(plain["state"], ep["state"])
    assert np.array_equal(eps[1]["state"], ep["state"]) and eps[1]["policy_steps"] == ep["policy_steps"]
    # a tail is the teacher's alone
    env, policy = FakeEnv("peg"), ConstantPolicy()
    tailed = collect.record_attempt(env, FakeExpert(env), "peg", 0, "tactile", tail=6,  # 5 steps, then the tail
                                    bursts=collect.PolicyBursts(policy, 0.75, length=(3, 3)))  # bursts back to back
    assert tailed["policy_steps"] == env.length and policy.observed == 6  # the 2nd burst is cut at the tail


def test_perturbed_bursts_displace_the_teachers_action_and_record_it_unchanged():
    """`PerturbedBursts.drive`: the teacher's joint targets moved so that the grasp point shifts by the
    burst's offset (tcp_mm long, its vertical part shrunk) with the tool's rotation kept, and the gripper
    command shifted by grip_mm of finger travel; one offset for the whole burst, a new one at the next,
    the same draws for the same seed. Through record_attempt the executed actions are the perturbed ones
    and the recorded ones the teacher's."""
    from kinematics import tcp_pose

    b = collect.PerturbedBursts(0.25, grip_per_m=2 / 0.085)
    q = sim.HOME_Q + np.array([0.1, 0.2, -0.3, 0.1, 0.0, 0.4])
    action = np.append(q, 0.4).astype(np.float32)  # [7]
    p0, R0 = tcp_pose(q.astype(np.float32).astype(float))
    b.reset(5)
    draws = []
    for _ in range(40):
        b.begin()
        a1, a2 = b.drive({}, action), b.drive({}, action)
        assert np.array_equal(a1, a2)  # held for the burst
        p1, R1 = tcp_pose(a1[:6].astype(float))
        d = p1 - p0
        assert np.allclose(d, b.offset, atol=2e-5) and np.allclose(R1, R0, atol=1e-4)
        assert b.tcp_mm[0] - 0.02 <= 1e3 * np.linalg.norm(d) <= b.tcp_mm[1] + 0.02
        g = (a1[6] - action[6]) / b.grip_per_m * 1e3  # mm of finger travel
        assert b.grip_mm[0] - 1e-3 <= abs(g) <= b.grip_mm[1] + 1e-3
        draws.append((b.offset.copy(), b.grip_offset))
    offsets = np.array([o for o, _ in draws])
    assert np.abs(offsets[:, 2]).mean() < 0.5 * np.abs(offsets[:, :2]).mean()  # mostly sideways
    assert {np.sign(g) for _, g in draws} == {-1.0, 1.0} and len({g for _, g in draws}) == 40
    b.reset(5)
    b.begin()
    assert np.array_equal(b.offset, draws[0][0]) and b.grip_offset == draws[0][1]
    # free_mm: in the teacher's free-space moves a larger offset along the same direction, drawn after the
    # others (a burst's draws without it are those of folders collected before it)
    f = collect.PerturbedBursts(0.25, grip_per_m=2 / 0.085, free_mm=(4.0, 12.0))
    f.reset(5)
    for i in range(10):
        f.begin()
        o = f.offset
        if i == 0:
            assert np.array_equal(o, draws[0][0]) and f.grip_offset == draws[0][1]
        assert 4.0 - 1e-9 <= 1e3 * np.linalg.norm(f.free_offset) <= 12.0 + 1e-9
        assert np.allclose(f.free_offset / np.linalg.norm(f.free_offset), o / np.linalg.norm(o))
        p_free = tcp_pose(f.drive({}, action, free=True)[:6].astype(float))[0]
        p_contact = tcp_pose(f.drive({}, action, free=False)[:6].astype(float))[0]
        assert np.allclose(p_free - p0, f.free_offset, atol=5e-5) and np.allclose(p_contact - p0, o, atol=2e-5)
    assert np.array_equal(b.drive({}, action, free=True), b.drive({}, action))  # without free_mm: one size

    class HomeEnv(FakeEnv):  # the joints near the UR's home, where the IK is well conditioned
        def reset(self, seed):
            obs, info = super().reset(seed)
            self.q = np.append(sim.HOME_Q, 0.5) + 0.05 * self.rng.normal(size=7)
            self.length = 400
            return self._obs(), info

    class HomeExpert(FakeExpert):
        def act(self, obs):
            return np.append(sim.HOME_Q, 0.5)

    HomeEnv.max_steps = 400
    env = HomeEnv("peg")
    ep = collect.record_attempt(env, HomeExpert(env), "peg", seed=3, teacher="tactile",
                                bursts=collect.PerturbedBursts(0.3))
    np.testing.assert_allclose(ep["actions"], np.tile(np.append(sim.HOME_Q, 0.5), (len(ep["actions"]), 1)), atol=1e-6)
    assert 0.15 < ep["perturbed_steps"] / 400 < 0.45 and "policy_steps" not in ep
    env = HomeEnv("peg")
    plain = collect.record_attempt(env, HomeExpert(env), "peg", seed=3, teacher="tactile")
    assert not np.allclose(plain["state"], ep["state"])  # the perturbed actions were executed


def test_perturbed_bursts_take_the_free_space_size_in_the_teachers_free_space_moves():
    """record_attempt hands the teacher's `free_space` flag of each step to the burst driver; the real peg
    teacher raises it in its long approach (a `_move(perturb=True)`) and lowers it before the last approach."""
    seen = []

    class Spy(collect.PerturbedBursts):
        def drive(self, obs, action, free=False):
            seen.append(free)
            return action

    class FlagExpert(FakeExpert):
        def act(self, obs):
            self.free_space = len(seen) % 2 == 0
            return super().act(obs)

    env = FakeEnv("peg")
    collect.record_attempt(env, FlagExpert(env), "peg", seed=3, teacher="tactile", bursts=Spy(0.5))
    assert len(seen) >= 4 and set(seen) == {True, False} and all(f == (i % 2 == 0) for i, f in enumerate(seen))

    env, expert = sim.env_and_expert("peg", "normal", 16, sim_config={"pose_scale": 0.0})
    try:
        obs, _ = env.reset(seed=0)
        expert.reset()
        flags, z = [], []
        for _ in range(110):
            a = expert.act(obs)
            flags.append(expert.free_space)
            z.append(expert.tcp[2])
            obs, *_ = env.step(a)
    finally:
        env.close()
    end = flags.index(False)  # the approach to 4 cm above the block, then the last approach
    assert end > 30 and all(flags[:end]) and not any(flags[end:])
    assert abs(z[end - 1] - z[0]) > 0.05 and z[-1] < z[end - 1]


def test_collect_refuses_a_bad_perturb_before_making_a_folder(tmp_path, capsys):
    import cli

    out = tmp_path / "demos"
    for share in (0.0, 0.9, -0.1, True):
        with pytest.raises(UserError, match="--perturb must lie in"):
            collect.collect(["peg"], 1, out, image_size=16, progress=False, perturb=share)
    with pytest.raises(UserError, match="pass one of them"):
        collect.collect(["peg"], 1, out, image_size=16, progress=False, perturb=0.25, policy=tmp_path / "none.pt")
    with pytest.raises(UserError, match="custom env_factory"):
        run_collect(out, episodes=1, perturb=0.25)
    assert not out.exists()
    assert cli.main(["collect", "--env", "real", "--perturb", "0.25", "--out", str(out)]) == 2
    assert "--perturb and its sizes only apply to the simulator" in capsys.readouterr().err
    assert cli.main(["collect", "--env", "real", "--perturb-mm", "2,6", "--out", str(out)]) == 2
    assert "only apply to the simulator" in capsys.readouterr().err
    for mm in ((0.0, 2.0), (3.0, 2.0), (1.0, 25.0), (float("nan"), 2.0)):
        with pytest.raises(UserError, match="--perturb-mm must be LO,HI"):
            collect.collect(["peg"], 1, out, image_size=16, progress=False, perturb=0.25, perturb_mm=mm)
    for kw in ({"perturb_mm": (2.0, 6.0)}, {"perturb_free_mm": (4.0, 12.0)}):
        with pytest.raises(UserError, match="pass --perturb SHARE with them"):
            collect.collect(["peg"], 1, out, image_size=16, progress=False, **kw)
    with pytest.raises(UserError, match="--perturb-free-mm must be LO,HI"):
        collect.collect(["peg"], 1, out, image_size=16, progress=False, perturb=0.25, perturb_free_mm=(12.0, 4.0))
    for flag in ("--perturb-mm", "--perturb-free-mm"):
        for bad in ("2", "2,x", "1,2,3"):
            assert cli.main(["collect", "--perturb", "0.25", flag, bad, "--out", str(out)]) == 2
            err = capsys.readouterr().err
            assert f"{flag} must be two numbers" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


@pytest.mark.slow
def test_collect_perturb_is_recorded_and_guards_resume(tmp_path):
    """One perturbed demonstration through the real sim: the settings and each episode's perturbed step
    count are in meta.json, and a resume with another share is refused."""
    out = tmp_path / "pert"
    collect.collect(["peg"], 1, out, workers=1, image_size=16, progress=False, perturb=0.25,
                    sim_config={"pose_scale": 0.0})
    meta = data.read_metadata(out)
    assert meta["settings"]["perturb"] == {"share": 0.25, "length": [10, 30], "tcp_mm": [0.5, 2.0],
                                           "grip_mm": [0.25, 1.5]}
    assert meta["episodes"][0]["perturbed_steps"] > 0
    with pytest.raises(UserError, match="perturb="):
        collect.collect(["peg"], 1, out, workers=1, image_size=16, progress=False, perturb=0.5,
                        sim_config={"pose_scale": 0.0})
    with pytest.raises(UserError, match="perturb="):  # other burst sizes are another setting too
        collect.collect(["peg"], 1, out, workers=1, image_size=16, progress=False, perturb=0.25,
                        perturb_mm=(2.0, 6.0), sim_config={"pose_scale": 0.0})
    big = tmp_path / "big"
    collect.collect(["peg"], 1, big, workers=1, image_size=16, progress=False, perturb=0.25, perturb_mm=(2.0, 6.0),
                    sim_config={"pose_scale": 0.0})
    assert data.read_metadata(big)["settings"]["perturb"]["tcp_mm"] == [2.0, 6.0]
    free = tmp_path / "free"  # the free-space size reaches the workers' bursts: the same seed, another episode
    collect.collect(["peg"], 1, free, workers=1, image_size=16, progress=False, perturb=0.25,
                    perturb_free_mm=(4.0, 12.0), sim_config={"pose_scale": 0.0})
    assert data.read_metadata(free)["settings"]["perturb"]["free_mm"] == [4.0, 12.0]
    assert "free_mm" not in meta["settings"]["perturb"]
    (a,), (b,) = (data.metadata_files(data.read_metadata(f)) for f in (out, free))
    sa, sb = (data.load_episode(f, keys=("state",))["state"] for f in (a, b))
    assert sa.shape != sb.shape or np.abs(sa - sb).max() > 1e-3


def test_collect_refuses_a_bad_policy_before_making_a_folder(tmp_path):
    out = tmp_path / "demos"
    with pytest.raises(UserError, match="does not exist"):
        collect.collect(["peg"], 1, out, image_size=16, progress=False, policy=tmp_path / "none.pt")
    with pytest.raises(UserError, match="--policy-share must lie in"):
        collect.collect(["peg"], 1, out, image_size=16, progress=False, policy=tmp_path / "none.pt", policy_share=0.9)
    with pytest.raises(UserError, match="custom env_factory"):
        run_collect(out, episodes=1, policy=tmp_path / "none.pt")
    assert not out.exists()


def test_merge_takes_the_first_episodes_of_each_folder_and_refuses_what_does_not_fit(tmp_path):
    """merge: the first N episodes by seed per task of each folder, each listed with its source, as a folder
    train reads; folders of another shape, folders that share an episode file, too few episodes and an
    occupied --out are refused before anything is written, and no temporary folder is left behind."""
    a, b = tmp_path / "a", tmp_path / "b"
    for folder, seed in ((a, 0), (b, 1)):
        collect.collect(["peg", "chip"], 3, folder, seed=seed, image_size=IMG, progress=False, env_factory=fake_factory)
    meta = data.merge_folders([a, b], tmp_path / "ab", episodes=2)
    assert len(meta["episodes"]) == 8 and meta["expert"] == "tactile"
    for source, folder in enumerate((a, b)):
        src = data.read_metadata(folder)
        for task in ("peg", "chip"):
            first = sorted((e for e in src["episodes"] if e["task"] == task), key=lambda e: e["seed"])[:2]
            got = [e for e in meta["episodes"] if e["task"] == task and e["source"] == source]
            assert [e["file"] for e in got] == [e["file"] for e in first]
            for e in got:
                assert (tmp_path / "ab" / e["file"]).read_bytes() == (folder / e["file"]).read_bytes()
    assert [(m["folder"], m["episodes"]) for m in meta["settings"]["merged"]] == [(str(a), 2), (str(b), 2)]
    uneven = data.merge_folders([a, b], tmp_path / "a3b1", episodes=[3, 1])  # a count per source
    for task in ("peg", "chip"):
        assert [sum(e["task"] == task and e["source"] == i for e in uneven["episodes"]) for i in (0, 1)] == [3, 1]
    assert [m["episodes"] for m in uneven["settings"]["merged"]] == [3, 1]
    pegs = tmp_path / "pegs"  # one task on its own (e.g. collected with other burst sizes)
    collect.collect(["peg"], 3, pegs, seed=3, image_size=IMG, progress=False, env_factory=fake_factory)
    mixed = data.merge_folders([a, pegs], tmp_path / "apegs", episodes=2)
    assert [(e["task"], e["source"]) for e in mixed["episodes"]] == [("chip", 0)] * 2 + [("peg", 0)] * 2 + [("peg", 1)] * 2
    train_files, val_files = data.split_episodes(meta, 0.25, seed=0)
    assert len(train_files) + len(val_files) == 8
    other = tmp_path / "other"
    collect.collect(["peg", "chip"], 3, other, seed=2, image_size=IMG * 2, progress=False, env_factory=fake_factory)
    twin = tmp_path / "twin"
    shutil.copytree(a, twin)
    for sources, kw, match in (([a], {}, "at least two"), ([a, a], {}, "one data folder twice"),
                               ([a, twin], {}, "share the episode file"),
                               ([a, other], {}, "image_size=16"), ([a, b], {"episodes": 4}, "fewer than the 4 asked"),
                               ([a, b], {"episodes": [1, 4]}, "fewer than the 4 asked"),
                               ([a, b], {"episodes": [2]}, "1 counts for 2 data folders"),
                               ([a, b], {"episodes": 0}, "--episodes must be >= 1"),
                               ([a, b], {"episodes": [2, 0]}, "--episodes must be >= 1, got 2,0")):
        with pytest.raises(UserError, match=match):
            data.merge_folders(sources, tmp_path / "bad", **kw)
    with pytest.raises(UserError, match="not an empty folder"):
        data.merge_folders([a, b], tmp_path / "ab")
    assert not (tmp_path / "bad").exists()


def test_merge_once_reuses_the_same_merge_and_refuses_another(tmp_path):
    """merge_once merges once and then reuses the folder; other counts, other folders, a source whose
    recorded settings changed since or one that gained a task since are refused, and check_merged alone
    needs no source to exist."""
    a, b = tmp_path / "a", tmp_path / "b"
    for folder, seed in ((a, 0), (b, 1)):
        collect.collect(["peg"], 2, folder, seed=seed, image_size=IMG, progress=False, env_factory=fake_factory)
    ab = tmp_path / "ab"
    assert not data.check_merged(ab, [a, tmp_path / "not yet"], [1, 1])  # nothing there yet: nothing to check
    ab.mkdir()  # an empty folder is no merge either
    assert data.merge_once([a, b], ab, [1, 1]) is True
    merged = (ab / "meta.json").read_text()
    assert data.merge_once([a, b], ab, [1, 1]) is False and (ab / "meta.json").read_text() == merged
    assert data.check_merged(ab, [a, b], [1, 1])
    for sources, counts in (([a, b], [1, 2]), ([b, a], [1, 1]), ([a, tmp_path / "c"], [1, 1])):
        with pytest.raises(UserError, match="was merged from other data"):
            data.check_merged(ab, sources, counts)
    moved = tmp_path / "moved"  # the sources moved: the folders differ, their data do not
    shutil.copytree(a, moved / "a")
    shutil.copytree(b, moved / "b")
    assert data.merge_once([moved / "a", moved / "b"], ab, [1, 1]) is False
    with pytest.raises(UserError, match="was merged from other data"):
        data.check_merged(ab, [moved / "a", moved / "b"], [1, 1])  # the paths alone no longer match
    grown = tmp_path / "grown"  # a source that gained a task since the merge (collected into it later)
    shutil.copytree(a, grown / "a")
    shutil.copytree(b, grown / "b")
    collect.collect(["chip"], 2, grown / "a", seed=0, image_size=IMG, progress=False, env_factory=fake_factory)
    with pytest.raises(UserError, match="merged before its sources changed: they now give 3 episodes, it holds 2"):
        data.merge_once([grown / "a", grown / "b"], ab, [1, 1])
    assert (ab / "meta.json").read_text() == merged
    meta = json.loads((b / "meta.json").read_text())
    meta["settings"]["seed"] = 7  # b now holds other data than it did when merged
    (b / "meta.json").write_text(json.dumps(meta))
    assert data.check_merged(ab, [a, b], [1, 1])  # the folders alone still match
    with pytest.raises(UserError, match="was merged from other data"):
        data.merge_once([a, b], ab, [1, 1])
    assert (ab / "meta.json").read_text() == merged
    (tmp_path / "file").write_text("x")
    (tmp_path / "nometa").mkdir()
    (tmp_path / "nometa" / "x.npz").write_text("x")
    for into in (tmp_path / "file", tmp_path / "nometa"):
        with pytest.raises(UserError, match="is not a merged data folder"):
            data.check_merged(into, [a, b], [1, 1])


def test_cell_difference_fills_older_cells_from_the_defaults():
    """A field an older cell lacks has its default; with defaults only the code's fields count; without
    them every field of either cell does."""
    defaults = {"x": 0.0, "y": (2, 3)}
    assert data.cell_difference({"x": 1.0}, {"x": 1.0, "y": [2, 3]}, defaults) is None
    assert data.cell_difference({"x": 1.0}, {"x": 1.0, "y": [4]}, defaults) == "y"
    assert data.cell_difference({"x": 1.0, "gone": 1}, {"x": 1.0}, defaults) is None
    assert data.cell_difference({"x": 1.0, "gone": 1}, {"x": 1.0}) == "gone"
    assert data.cell_difference({"x": 1.0}, {"x": 2.0}, defaults) == "x"


def test_merge_fills_cell_fields_from_the_defaults_and_leaves_nothing_when_a_copy_fails(tmp_path, monkeypatch):
    """A folder of older code lacks a cell field: filled from `sim_defaults`, it merges with one that has
    the default and is refused against another value; a merge whose copy fails leaves neither --out nor its
    temporary folder."""
    a, b = tmp_path / "a", tmp_path / "b"
    for folder, seed, cell in ((a, 0, {"x": 1.0}), (b, 1, {"x": 1.0, "y": [2, 3]})):
        collect.collect(["peg"], 2, folder, seed=seed, image_size=IMG, progress=False, env_factory=fake_factory)
        meta = json.loads((folder / data.META_NAME).read_text())
        (folder / data.META_NAME).write_text(json.dumps({**meta, "sim_config": cell}))
    merged = data.merge_folders([a, b], tmp_path / "ab", sim_defaults={"x": 0.0, "y": [2, 3]})
    assert merged["sim_config"] == {"x": 1.0, "y": [2, 3]}
    with pytest.raises(UserError, match=r"sim_config.y=\[2, 3\] but '.*a' has \[4\]"):
        data.merge_folders([a, b], tmp_path / "no", sim_defaults={"y": [4]})

    def refuse(*args, **kw):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "link", refuse)
    monkeypatch.setattr(shutil, "copyfile", refuse)
    with pytest.raises(UserError, match="No space left on device"):
        data.merge_folders([a, b], tmp_path / "full", sim_defaults={"y": [2, 3]})
    assert not (tmp_path / "full").exists() and not list(tmp_path.glob(".*merging"))


def test_other_format_versions_are_refused(tmp_path):
    """A folder or an episode file of another format version, sim or real, is refused with one sentence:
    it cannot be trained on, indexed or resumed."""
    folder = synthetic.make_dataset(tmp_path / "old", episodes_per_task=1, steps=10, image_size=8)
    meta_path = folder / data.META_NAME
    meta = json.loads(meta_path.read_text())
    data.read_metadata(folder)  # this code's format reads
    for env in ("sim", "real"):
        for version in (data.FORMAT_VERSION - 1, data.FORMAT_VERSION + 1):
            meta["format_version"], meta["env"], meta["settings"]["env"] = version, env, env
            meta_path.write_text(json.dumps(meta))
            with pytest.raises(UserError, match=f"format version {version} but this code reads only version "
                                                f"{data.FORMAT_VERSION}; collect the demonstrations again") as e:
                data.read_metadata(folder)
            assert str(meta_path) in str(e.value) and str(e.value).count(";") == 1
    with pytest.raises(UserError, match=f"format version {data.FORMAT_VERSION + 1} but"):
        collect.collect(["peg"], 1, folder, progress=False, image_size=8, env_factory=fake_factory)
    # an episode file of another version, whatever its folder says
    ep = data.load_episode(next(folder.glob("peg_*.npz")))
    old = tmp_path / "peg_000009.npz"
    np.savez(old, **{k: np.asarray(v) for k, v in {**ep, "format_version": data.FORMAT_VERSION - 1}.items()})
    with pytest.raises(UserError, match=re.escape(f"'{old}' has format version {data.FORMAT_VERSION - 1} but")):
        data.load_episode(old)
    with pytest.raises(UserError, match="collect the demonstrations again"):
        data.index_folder(tmp_path, env="real", fps=30.0)
    with pytest.raises(ValueError, match="format version"):
        data.save_episode(tmp_path / "peg_000010.npz", {**ep, "format_version": data.FORMAT_VERSION - 1})


def test_cli_sim_set_errors_exit_2(tmp_path, capsys):
    import cli

    for args, msg in ((["--sim-set", "pose_scale"], "must be KEY=VALUE"),
                      (["--sim-set", "a.b=1"], "must name one sim.SimConfig field"),
                      (["--sim-set", "pose_scale=-1"], "pose_scale"),
                      (["--sim-set", "pose_scale=.nan"], "finite"),
                      (["--env", "real", "--sim-set", "pose_scale=0"], "only applies to the simulator")):
        assert cli.main(["collect", "--tasks", "peg", "--episodes", "1", "--out", str(tmp_path / "o"), *args]) == 2, args
        err = capsys.readouterr().err
        assert msg in err and err.count("\n") == 1, (args, err)
    assert not (tmp_path / "o").exists()


def test_the_teacher_is_recorded_and_never_mixed(tmp_path):
    """collect --expert: the teacher's name is in meta.json and every episode; a resume with another
    teacher and a folder whose episodes name two teachers are refused."""
    out = tmp_path / "demos"
    run_collect(out, episodes=2, tasks=("peg",), expert="oracle")
    meta = data.read_metadata(out)
    assert meta["settings"]["expert"] == "oracle" and meta["expert"] == "oracle"
    assert {e["expert"] for e in meta["episodes"]} == {"oracle"}
    assert {data.load_episode(f)["expert"] for f in data.metadata_files(meta)} == {"oracle"}
    with pytest.raises(UserError, match="expert='oracle'"):
        run_collect(out, episodes=2, tasks=("peg",), expert="tactile")
    raw = json.loads((out / data.META_NAME).read_text())
    raw["episodes"][0]["expert"] = "tactile"
    (out / data.META_NAME).write_text(json.dumps(raw))
    with pytest.raises(UserError, match="mixes demonstrations of the teachers oracle, tactile"):
        data.read_metadata(out)


def test_the_default_factory_knows_only_the_scripted_teachers(tmp_path):
    with pytest.raises(UserError, match="unknown expert 'psychic'"):
        collect.collect(["peg"], 1, tmp_path / "o", expert="psychic", progress=False)
    assert not (tmp_path / "o").exists()


def test_real_recordings_name_a_human_teacher(tmp_path):
    frames = {"images": [np.zeros((2, 3, 4, 4), np.uint8)] * 3, "state": [np.zeros(7, np.float32)] * 3,
              "actions": [np.zeros(7, np.float32)] * 3, "tactile": [np.zeros((2, 7, 4), np.float32)] * 3}
    ep = data.make_episode(frames, task="peg", instruction="x", seed=0, success=True, env="real", expert=data.HUMAN)
    data.save_episode(tmp_path / "peg_000000.npz", ep)
    assert data.index_folder(tmp_path, env="real", fps=60)["episodes"][0]["expert"] == "human"
