"""Tests of training (train.py), closed-loop evaluation (evaluate.py) and the multi-stage jobs
(pipeline.py): learning, checkpoints, exact resume, NaN stop, LoRA init, DDP, the policy, rollouts,
bench and demo. On synthetic episodes in the real file format (synthetic.py) and a tiny line env, so
that only the tests marked slow need the simulator or spawn processes.

Run: python -m pytest -q tests/test_pipeline.py   (add -m "not slow" for the fast loop)
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import socket
import subprocess
import sys
from collections import deque
from pathlib import Path

import numpy as np
import pytest
import torch

import collect
import common
import data
import evaluate
import foretac
import kinematics
import pipeline
import sim
import synthetic
import train
from common import UserError
from config import Config, EvalConfig, TrainConfig, load_config

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.yaml"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return synthetic.make_dataset(tmp_path_factory.mktemp("data") / "demos", episodes_per_task=3, steps=30)


def smoke_cfg(*overrides: str) -> Config:
    return load_config(SMOKE, ["train.val_fraction=0.34", *overrides])


def weights(path: Path) -> dict:
    return foretac.read_checkpoint(path)["model"]


def test_lr_schedule_warmup_then_cosine():
    tc = TrainConfig(steps=100, warmup_steps=10, lr=1.0, min_lr_ratio=0.1)
    lrs = [train.lr_at(s, tc) for s in range(100)]
    assert lrs[0] == pytest.approx(0.1) and lrs[9] == pytest.approx(1.0)
    assert all(a >= b for a, b in zip(lrs[10:], lrs[11:]))
    assert train.lr_at(100, tc) == pytest.approx(0.1)
    short = TrainConfig(steps=30, warmup_steps=200, lr=1.0)
    assert train.lr_at(2, short) == pytest.approx(1.0)  # warmup capped at a tenth of the run


def test_train_writes_checkpoints_logs_and_learns(dataset, tmp_path):
    out = tmp_path / "run"
    s = train.train(dataset, out, smoke_cfg("train.steps=60", "train.lr=3e-3", "train.val_every=30"), progress=False)
    assert s["step"] == 60 and (out / "last.pt").is_file() and (out / "best.pt").is_file()
    log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    train_rows = [r for r in log if "loss" in r]
    assert train_rows[-1]["loss"] < 0.7 * train_rows[0]["loss"]
    assert any("val_forecast_mae" in r for r in log)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["step"] == 60 and summary["variant"] == "foretac" and summary["val_episodes"] == 4
    ck = foretac.read_checkpoint(out / "last.pt")
    assert ck["step"] == 60 and ck["config"]["model"]["variant"] == "foretac"
    norm = data.Normalizer.from_state_dict(ck["normalizer"])
    assert norm.state_dim == 7
    # the validation split travels with the checkpoint and does not overlap training
    assert not set(ck["extra"]["train_files"]) & set(ck["extra"]["val_files"]) and ck["extra"]["val_files"]
    # a second run into the same folder without --resume is refused and changes nothing
    before = (out / "last.pt").read_bytes()
    with pytest.raises(UserError, match="already holds a run"):
        train.train(dataset, out, smoke_cfg("train.steps=60"), progress=False)
    assert (out / "last.pt").read_bytes() == before


def test_resume_gives_the_same_weights(dataset, tmp_path):
    cfg = smoke_cfg("train.steps=16", "train.ckpt_every=4", "train.val_every=8")
    train.train(dataset, tmp_path / "a", cfg, progress=False)
    train.train(dataset, tmp_path / "b", cfg, stop_at=8, progress=False)
    assert foretac.read_checkpoint(tmp_path / "b" / "last.pt")["step"] == 8
    train.train(dataset, tmp_path / "b", cfg, resume=True, progress=False)
    wa, wb = weights(tmp_path / "a" / "last.pt"), weights(tmp_path / "b" / "last.pt")
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    # and a run that differs changes them (the comparison can fail)
    train.train(dataset, tmp_path / "c", smoke_cfg("train.steps=16", "train.seed=1"), progress=False)
    wc = weights(tmp_path / "c" / "last.pt")
    assert not all(torch.equal(wa[k], wc[k]) for k in wa)


def test_weight_average_matches_a_naive_loop():
    torch.manual_seed(0)
    net = torch.nn.Linear(3, 2)
    avg = train.WeightAverage(net, decay=0.9)
    naive = [p.detach().clone() for p in net.parameters()]
    for n in range(1, 30):
        with torch.no_grad():
            for p in net.parameters():
                p.add_(torch.randn_like(p))
        avg.update(net, n)
        d = min(0.9, (1 + n) / (10 + n))
        naive = [d * a + (1 - d) * p.detach() for a, p in zip(naive, net.parameters())]
    assert avg.rate(1) == pytest.approx(2 / 11) and avg.rate(1000) == 0.9
    for a, p, q in zip(naive, avg.model.parameters(), net.parameters()):
        assert torch.allclose(a, p, atol=1e-6) and not torch.allclose(p, q, atol=1e-3)
        assert not p.requires_grad


def test_weight_average_is_what_rollouts_load_and_resumes_exactly(dataset, tmp_path):
    cfg = smoke_cfg("train.steps=16", "train.ckpt_every=4", "train.val_every=8", "train.ema_decay=0.9")
    train.train(dataset, tmp_path / "a", cfg, progress=False)
    train.train(dataset, tmp_path / "b", cfg, stop_at=8, progress=False)
    train.train(dataset, tmp_path / "b", cfg, resume=True, progress=False)
    a, b = foretac.read_checkpoint(tmp_path / "a" / "last.pt"), foretac.read_checkpoint(tmp_path / "b" / "last.pt")
    for key in ("model", "train_model"):
        assert all(torch.equal(a[key][k], b[key][k]) for k in a[key])
    # the rollout weights are the average, not the raw ones, and the same config without it has no raw copy
    assert not all(torch.equal(a["model"][k], a["train_model"][k]) for k in a["model"])
    model, _, _ = foretac.load_checkpoint(tmp_path / "a" / "last.pt")
    assert all(torch.equal(v, a["model"][k]) for k, v in model.state_dict().items())
    foretac.export_checkpoint(tmp_path / "a" / "last.pt", tmp_path / "raw.pt", raw=True)  # the raw weights, to compare
    raw = foretac.read_checkpoint(tmp_path / "raw.pt")
    assert all(torch.equal(raw["model"][k], a["train_model"][k]) for k in a["model"]) and "train_model" not in raw
    train.train(dataset, tmp_path / "c", smoke_cfg("train.steps=4"), progress=False)
    assert "train_model" not in foretac.read_checkpoint(tmp_path / "c" / "last.pt")
    with pytest.raises(ValueError, match="ema_decay"):
        TrainConfig(ema_decay=1.0)


def test_act_trains_and_rolls_out_through_the_same_doors(dataset, tmp_path):
    """`--variant act` goes through train, the checkpoint and the Policy like every other variant,
    and its checkpoint brings ACT's rollout (a query every step, temporal ensembling 0.01) with it."""
    train.train(dataset, tmp_path / "act", smoke_cfg("model.variant=act", "train.steps=4"), progress=False)
    model, cfg, _ = foretac.load_checkpoint(tmp_path / "act" / "last.pt")
    assert type(model).__name__ == "ACT" and cfg.model.variant == "act"
    policy = evaluate.Policy.from_checkpoint(tmp_path / "act" / "last.pt", torch.device("cpu"))
    assert (policy.replan, policy.ensemble) == (1, 0.01)
    obs = _obs() | {"images": np.zeros((2, 3, 32, 32), np.uint8), "instruction": "insert the peg into the hole"}
    actions = [policy.act(obs) for _ in range(3)]
    assert all(a.shape == (7,) and np.isfinite(a).all() for a in actions) and len(policy.chunks) == 3


def test_resume_refuses_a_different_config(dataset, tmp_path):
    train.train(dataset, tmp_path / "r", smoke_cfg("train.steps=4"), progress=False)
    with pytest.raises(UserError, match="model.variant"):
        train.train(dataset, tmp_path / "r", smoke_cfg("train.steps=4", "model.variant=vla"), resume=True, progress=False)
    with pytest.raises(UserError, match="does not exist"):
        train.train(dataset, tmp_path / "none", smoke_cfg(), resume=True, progress=False)
    # the same config on other episodes: a copy of the data without its last episode
    fewer = tmp_path / "fewer"
    shutil.copytree(dataset, fewer)
    meta = data.read_metadata(fewer)
    data.write_metadata(fewer, meta | {"episodes": meta["episodes"][:-1]})
    with pytest.raises(UserError, match="other episodes"):
        train.train(fewer, tmp_path / "r", smoke_cfg("train.steps=4"), resume=True, progress=False)
    train.train(dataset, tmp_path / "r", smoke_cfg("train.steps=4"), resume=True, progress=False)  # its own data


def test_bf16_training_runs_its_products_in_bf16_and_keeps_the_weights_fp32(dataset, tmp_path):
    """train.precision=bf16: on the same weights, batch and draws the loss is within 5 % of fp32's but not
    equal to it (the products did run in bf16); the attention runs in fp32 on the CPU; the run's
    weights are fp32 and a resume in fp32 is refused."""
    cfg = smoke_cfg("train.steps=2", "train.precision=bf16")
    model = foretac.build_model(cfg).train()
    batch = synthetic.synthetic_batch(cfg.model, 4)
    seen = []
    real = foretac.F.scaled_dot_product_attention

    def spy(q, k, v, **kw):
        y = real(q, k, v, **kw)  # through autocast, which would run it in bf16
        seen.append(y.dtype)
        return y

    losses = {}
    for precision in ("fp32", "bf16"):
        with train.autocast(torch.device("cpu"), precision):
            with pytest.MonkeyPatch.context() as mp:
                mp.setattr(foretac.F, "scaled_dot_product_attention", spy)
                losses[precision] = float(model.loss(batch, 0.9, torch.Generator().manual_seed(0))[0].detach())
    assert losses["bf16"] != losses["fp32"] and losses["bf16"] == pytest.approx(losses["fp32"], rel=0.05)
    assert seen and set(seen) == {torch.float32}
    train.train(dataset, tmp_path / "b", cfg, progress=False)
    ck = foretac.read_checkpoint(tmp_path / "b" / "last.pt")
    assert ck["config"]["train"]["precision"] == "bf16"
    assert {v.dtype for v in ck["model"].values() if v.is_floating_point()} == {torch.float32}
    with pytest.raises(UserError, match="trained in bf16 and train.precision=fp32"):
        train.train(dataset, tmp_path / "b", smoke_cfg("train.steps=2"), resume=True, progress=False)


def test_auto_precision_is_bf16_only_where_the_cpu_multiplies_it_natively(dataset, tmp_path, monkeypatch, capsys):
    """train.precision=auto: bf16 on a CPU with AVX512-BF16 or AMX, fp32 on one without (where bf16 products
    are emulated, several times slower); the run records what it ran in, and a resume on a machine that
    resolves auto otherwise is refused rather than mixing precisions within one run."""
    cpu = torch.device("cpu")
    for bf16_isa, amx, want in ((False, False, "fp32"), (True, False, "bf16"), (False, True, "bf16")):
        monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda v=bf16_isa: v)
        monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda v=amx: v)
        assert train.resolve_precision("auto", cpu) == want
        assert train.resolve_precision("fp32", cpu) == "fp32" and train.resolve_precision("bf16", cpu) == "bf16"
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: True)
    cfg = smoke_cfg("train.steps=4", "train.precision=auto")
    summary = train.train(dataset, tmp_path / "a", cfg, stop_at=2, progress=False)
    assert summary["precision"] == "bf16" and "auto: bf16" in capsys.readouterr().out
    assert foretac.read_checkpoint(tmp_path / "a" / "last.pt")["extra"]["precision"] == "bf16"
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)  # another machine
    with pytest.raises(UserError, match="trained in bf16 .* runs in fp32"):
        train.train(dataset, tmp_path / "a", cfg, resume=True, progress=False)
    # the literal may change where the resolved precision does not: bf16 named explicitly continues it
    explicit = smoke_cfg("train.steps=4", "train.precision=bf16")
    assert train.train(dataset, tmp_path / "a", explicit, resume=True, stop_at=3, progress=False)["step"] == 3
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: True)
    assert train.train(dataset, tmp_path / "a", cfg, resume=True, progress=False)["step"] == 4
    # a checkpoint from before the record: its config's precision is what it ran in
    ck = foretac.read_checkpoint(tmp_path / "a" / "last.pt")
    old = {**ck, "extra": {k: v for k, v in ck["extra"].items() if k != "precision"},
           "config": {**ck["config"], "train": {**ck["config"]["train"], "precision": "bf16"}}}
    assert train.recorded_precision(old) == "bf16"
    with pytest.raises(UserError, match="trained in bf16"):
        train.check_same_precision(old, smoke_cfg("train.precision=fp32"), cpu, "old")
    with pytest.raises(UserError, match="'fp32', 'bf16', 'auto'"):
        smoke_cfg("train.precision=fp16")


def test_bench_reuses_a_finished_run_only_in_the_precision_it_ran_in(dataset, tmp_path, monkeypatch):
    """bench.train_or_reuse: a finished run is reused as it is only where train.precision resolves to what it
    ran in (the literal may differ); on a machine where auto resolves otherwise it is refused, not mixed."""
    import bench

    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: True)
    run, cfg = tmp_path / "run", smoke_cfg("train.steps=2", "train.precision=auto")
    summary, reused = bench.train_or_reuse(dataset, run, cfg, progress=False)
    assert not reused and summary["precision"] == "bf16" and summary["step"] == 2
    assert bench.train_or_reuse(dataset, run, cfg, progress=False) == (summary, True)
    explicit = smoke_cfg("train.steps=2", "train.precision=bf16")
    assert bench.train_or_reuse(dataset, run, explicit, progress=False) == (summary, True)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)  # another machine
    before = (run / "last.pt").read_bytes()
    with pytest.raises(UserError, match="trained in bf16 and train.precision=auto runs in fp32"):
        bench.train_or_reuse(dataset, run, cfg, progress=False)
    assert (run / "last.pt").read_bytes() == before  # refused before anything was written


def test_speed_measures_both_precisions_in_one_run():
    res = pipeline.speed(SMOKE, steps=2, latency_calls=2, sim_steps=20)
    assert res["train_precision"] == "fp32" and res["train_samples_per_s_model_only_bf16"] > 0
    assert res["bf16_speedup"] > 0 and res["train_samples_per_s_model_only"] > 0
    # the speed-up is the bf16 rate over the fp32 one (each rounded to 0.1 samples/s)
    assert res["bf16_speedup"] == pytest.approx(res["train_samples_per_s_model_only_bf16"]
                                                / res["train_samples_per_s_model_only"], rel=0.02)


def test_train_tasks_trains_on_those_tasks_with_their_usual_split(dataset, tmp_path):
    """train.tasks: only those tasks' episodes, each task split as it is among all tasks; a resume with
    other tasks is refused."""
    train.train(dataset, tmp_path / "t", smoke_cfg("train.steps=2", "train.tasks=[cap, wipe]"), progress=False)
    extra = foretac.read_checkpoint(tmp_path / "t" / "last.pt")["extra"]
    tr_all, val_all = data.split_episodes(data.read_metadata(dataset), 0.34, 0)
    for got, everything in ((extra["train_files"], tr_all), (extra["val_files"], val_all)):
        assert got and got == [str(f) for f in everything if f.name.split("_")[0] in ("cap", "wipe")]
    with pytest.raises(UserError, match="train.tasks"):
        train.train(dataset, tmp_path / "t", smoke_cfg("train.steps=4", "train.tasks=[cap]"), resume=True, progress=False)


def poison_loss(monkeypatch, at_call: int, poison) -> None:
    """Make the `at_call`-th call of ForeTacVLA.loss return `poison(model, loss)` instead of the loss."""
    real = foretac.ForeTacVLA.loss
    calls = {"n": 0}

    def poisoned(self, batch, progress, generator=None):
        calls["n"] += 1
        loss, m = real(self, batch, progress, generator)
        return (poison(self, loss) if calls["n"] == at_call else loss), m

    monkeypatch.setattr(foretac.ForeTacVLA, "loss", poisoned)


def assert_good_checkpoint_at(path: Path, step: int) -> None:
    ck = foretac.read_checkpoint(path)
    assert ck["step"] == step and all(torch.isfinite(v).all() for v in ck["model"].values() if v.is_floating_point())


def test_nan_loss_stops_and_keeps_last_good_checkpoint(dataset, tmp_path, monkeypatch):
    poison_loss(monkeypatch, 7, lambda model, loss: loss * float("nan"))
    with pytest.raises(UserError, match="nan at step 6"):
        train.train(dataset, tmp_path / "n", smoke_cfg("train.steps=12", "train.ckpt_every=4"), progress=False)
    assert_good_checkpoint_at(tmp_path / "n" / "last.pt", 4)


def test_nonfinite_gradients_stop_before_the_weights_change(dataset, tmp_path, monkeypatch):
    def infinite_gradient(model, loss):  # value unchanged, gradient d sqrt(u)/du at u=0: inf
        x = sum(p.sum() for p in model.parameters() if p.requires_grad)
        return loss + torch.sqrt(x - x.detach())

    poison_loss(monkeypatch, 4, infinite_gradient)
    with pytest.raises(UserError, match="gradients became"):
        train.train(dataset, tmp_path / "g", smoke_cfg("train.steps=8", "train.ckpt_every=2"), progress=False)
    assert_good_checkpoint_at(tmp_path / "g" / "last.pt", 2)


@pytest.mark.parametrize("action_norm, delta_gripper", [("dim", False), ("step", False), ("dim", True)])
def test_delta_actions_round_trip_through_dataset_and_policy(dataset, tmp_path, monkeypatch, action_norm,
                                                            delta_gripper):
    files = data.metadata_files(data.read_metadata(dataset))
    sets = ("model.delta_actions=true", f"model.action_norm={action_norm}", f"model.delta_gripper={delta_gripper}")
    cfg = smoke_cfg(*sets)
    H, D = cfg.model.horizon, data.JOINTS + int(delta_gripper)
    ds = train.make_dataset(files, cfg.model, cache_dir=tmp_path / "c")
    assert ds.delta_dims == D == cfg.model.delta_dims
    rows = np.array([0, 5, 29, 31, 60])
    b = ds.get_batch(rows)
    raw = ds.normalizer.unnormalize_actions(b["actions"].numpy())  # [B, H, A], the first D relative to the state at t
    ep, t = ds.locate(rows)
    for i, (e, tt) in enumerate(zip(ep, t)):
        epd = data.load_episode(files[e])
        T = len(epd["state"])
        want = epd["actions"][np.minimum(np.arange(tt, tt + H), T - 1)].copy()
        want[:, :D] -= epd["state"][tt, :D]
        assert np.allclose(raw[i], want, atol=1e-4)
    item = ds[int(rows[2])]
    assert torch.allclose(item["actions"], b["actions"][2])
    ds.close()
    # the policy adds the current joints (and closure) back
    train.train(dataset, tmp_path / "d", smoke_cfg("train.steps=2", *sets), progress=False)
    policy = evaluate.Policy.from_checkpoint(tmp_path / "d" / "last.pt", torch.device("cpu"), replan=2)
    assert policy.normalizer.per_step == (action_norm == "step")
    zero = torch.from_numpy(policy.normalizer.normalize_actions(np.zeros((1, H, 7), np.float32)))
    monkeypatch.setattr(policy.model, "sample_with_forecast", lambda batch, generator=None: (zero, None))
    q = np.arange(7, dtype=np.float32) / 10
    obs = {"images": np.zeros((2, 3, 32, 32), np.uint8), "state": q, "tactile": np.zeros((2, 7, 4), np.float32),
           "instruction": "x"}
    a = policy.act(obs)
    assert np.allclose(a[:D], q[:D], atol=1e-4)
    assert delta_gripper or np.isclose(a[6], 0.0, atol=1e-4)  # an absolute gripper command stays absolute


@pytest.mark.parametrize("ensemble", [0.0, 0.01])
def test_tcp_frame_round_trip_through_dataset_and_policy(dataset, tmp_path, monkeypatch, ensemble):
    """action_frame=tcp: the dataset's chunks are `to_tcp_delta` of the episode's, and the policy turns
    a predicted TCP chunk into the joint targets `from_tcp_delta` gives (only the executed steps
    without ensembling, all H with it)."""
    files = data.metadata_files(data.read_metadata(dataset))
    sets = ("model.delta_actions=true", "model.action_frame=tcp", f"eval.ensemble={ensemble}")
    cfg = smoke_cfg(*sets)
    H = cfg.model.horizon
    ds = train.make_dataset(files, cfg.model, cache_dir=tmp_path / "c")
    assert ds.action_frame == "tcp" and ds.delta_dims == data.JOINTS
    rows = np.array([0, 5, 29, 31, 60])
    raw = ds.normalizer.unnormalize_actions(ds.get_batch(rows)["actions"].numpy())  # [B, H, A]
    ep, t = ds.locate(rows)
    for i, (e, tt) in enumerate(zip(ep, t)):
        epd = data.load_episode(files[e])
        want = data.to_tcp_delta(epd["actions"][np.minimum(np.arange(tt, tt + H), len(epd["state"]) - 1)],
                                 epd["state"][tt])
        assert np.allclose(raw[i], want, atol=1e-4)
    ds.close()
    train.train(dataset, tmp_path / "d", smoke_cfg("train.steps=2", *sets), progress=False)
    policy = evaluate.Policy.from_checkpoint(tmp_path / "d" / "last.pt", torch.device("cpu"), replan=2)
    q = np.array([3.0, -1.6, 1.7, -1.6, -1.5, 0.4, 0.3], np.float32)
    pred = np.zeros((H, 7), np.float32)
    pred[:, 2] = 0.002 * np.arange(1, H + 1)  # straight up, 2 mm a step
    pred[:, 5] = -0.01 * np.arange(1, H + 1)  # turning about the tool axis
    pred[:, 6] = 0.6
    norm = torch.from_numpy(policy.normalizer.normalize_actions(pred)[None])
    monkeypatch.setattr(policy.model, "sample_with_forecast", lambda batch, generator=None: (norm, None))
    obs = {"images": np.zeros((2, 3, 32, 32), np.uint8), "state": q, "tactile": np.zeros((2, 7, 4), np.float32),
           "instruction": "x"}
    a0, a1 = policy.act(obs), policy.act(obs)
    sent = policy.normalizer.unnormalize_actions(norm[0].numpy())  # what the model's output means, clipped
    want = data.from_tcp_delta(sent, q.astype(np.float64))
    np.testing.assert_allclose(a0, want[0], atol=1e-6)
    np.testing.assert_allclose(a1, want[1], atol=1e-6)
    assert len(policy.chunks[-1][1]) == (H if ensemble else 2)
    policy.act(obs)  # step 2: a new query; without ensembling the short chunk of step 0 is gone
    assert [t0 for t0, _ in policy.chunks] == ([0, 2] if ensemble else [2])
    p0, _ = kinematics.tcp_pose(q[:6].astype(np.float64))
    p1, _ = kinematics.tcp_pose(a1[:6])
    np.testing.assert_allclose(p1 - p0, sent[1, :3], atol=1e-6)  # the TCP goes where the chunk says


def test_gripper_relative_to_the_command_round_trips_and_needs_the_command_in_the_data(dataset, tmp_path, monkeypatch):
    """delta_gripper_ref=command: the gripper dim of every chunk is the command minus the command in force
    (state dim 7), the policy adds that back, and data or a config without the command is refused."""
    d8 = synthetic.make_dataset(tmp_path / "d8", episodes_per_task=3, steps=30, grip_command=True)
    files = data.metadata_files(data.read_metadata(d8))
    sets = ("model.delta_actions=true", "model.delta_gripper=true", "model.delta_gripper_ref=command",
            "model.state_dim=8", "model.action_norm=step")
    cfg = smoke_cfg(*sets)
    assert cfg.model.gripper_ref == 7 and smoke_cfg("model.delta_gripper=true").model.gripper_ref == 6
    H = cfg.model.horizon
    ds = train.make_dataset(files, cfg.model, cache_dir=tmp_path / "c")
    rows = np.array([0, 14, 16, 29, 47])
    raw = ds.normalizer.unnormalize_actions(ds.get_batch(rows)["actions"].numpy())  # [B, H, A]
    ep, t = ds.locate(rows)
    for i, (e, tt) in enumerate(zip(ep, t)):
        epd = data.load_episode(files[e])
        want = epd["actions"][np.minimum(np.arange(tt, tt + H), len(epd["state"]) - 1)].copy()
        want[:, :6] -= epd["state"][tt, :6]
        want[:, 6] -= epd["state"][tt, 7]  # the command in force, not the closure (state dim 6)
        assert np.allclose(raw[i], want, atol=1e-4)
    held = ds.normalizer.unnormalize_actions(ds.get_batch(np.array([20]))["actions"].numpy())[0, :, 6]
    assert np.allclose(held, 0.0, atol=1e-4)  # a held grip (the closed half of the episode) is a change of 0
    ds.close()
    closure = train.make_dataset(files, smoke_cfg(*sets, "model.delta_gripper_ref=closure").model, cache_dir=tmp_path / "c")
    held = closure.normalizer.unnormalize_actions(closure.get_batch(np.array([20]))["actions"].numpy())[0, :, 6]
    assert np.allclose(held, 0.4, atol=1e-3)  # relative to the closure the same grip is its squeeze, 1 - 0.6
    closure.close()
    train.train(d8, tmp_path / "r", smoke_cfg("train.steps=2", *sets), progress=False)
    policy = evaluate.Policy.from_checkpoint(tmp_path / "r" / "last.pt", torch.device("cpu"), replan=2)
    zero = torch.from_numpy(policy.normalizer.normalize_actions(np.zeros((1, H, 7), np.float32)))
    monkeypatch.setattr(policy.model, "sample_with_forecast", lambda batch, generator=None: (zero, None))
    q = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.2, 0.83], np.float32)  # closure 0.2, command 0.83
    a = policy.act({"images": np.zeros((2, 3, 32, 32), np.uint8), "state": q,
                    "tactile": np.zeros((2, 7, 4), np.float32), "instruction": "x"})
    assert np.allclose(a[:6], q[:6], atol=1e-4) and np.isclose(a[6], 0.83, atol=1e-4)
    # refused: S = 8 data that does not say its eighth dim is the command, and S = 7 data
    meta = data.read_metadata(d8)
    data.write_metadata(d8, {**meta, "sim_config": None})
    with pytest.raises(UserError, match="grip_command_state=true"):
        train.train(d8, tmp_path / "n", smoke_cfg("train.steps=2", *sets), progress=False)
    with pytest.raises(UserError, match="has state_dim=7 but the config asks for 8; pass --set model.state_dim=7"):
        train.train(dataset, tmp_path / "m", smoke_cfg("train.steps=2", *sets), progress=False)


@pytest.mark.parametrize("sets, why", [
    (("model.delta_actions=false", "model.delta_gripper=true"), "delta_gripper needs delta_actions"),
    (("model.delta_actions=false", "model.action_frame=tcp"), "action_frame 'tcp' .* needs delta_actions"),
    (("model.action_frame=base",), "'model.action_frame' is 'base'; allowed values are 'joint', 'tcp'"),
    (("model.delta_gripper=true", "model.delta_gripper_ref=command"), "state_dim >= 8"),
    (("model.state_dim=8", "model.delta_gripper_ref=command"), "needs delta_gripper"),
    (("model.delta_gripper_ref=force",), "'closure', 'command'"),
])
def test_action_options_refuse_combinations_that_cannot_work(sets, why):
    with pytest.raises(UserError, match=why):
        smoke_cfg(*sets)


def test_make_dataset_statistics_follow_the_model(dataset, tmp_path):
    """Absolute actions: statistics of the action rows; delta actions: of the delta chunks; a given
    normalizer is used as it is."""
    files = data.metadata_files(data.read_metadata(dataset))
    plain = train.make_dataset(files, smoke_cfg("model.delta_actions=false").model, cache_dir=tmp_path / "c")
    delta = train.make_dataset(files, smoke_cfg("model.delta_actions=true").model, cache_dir=tmp_path / "c")
    assert plain.delta_dims == 0 and delta.delta_dims == data.JOINTS
    ref = data.Normalizer.from_episodes(files)
    assert np.array_equal(plain.normalizer.action_q01, ref.action_q01)
    assert not np.allclose(delta.normalizer.action_q01, ref.action_q01)
    given = train.make_dataset(files[:2], smoke_cfg().model, normalizer=ref, cache_dir=tmp_path / "c")
    assert given.normalizer is ref and given.n_episodes == 2
    for d in (plain, delta, given):
        d.close()


def test_synthetic_batch_is_seeded_and_trains():
    cfg = smoke_cfg()
    a, b, c = (synthetic.synthetic_batch(cfg.model, 3, seed=s) for s in (0, 0, 1))
    assert all(torch.equal(a[k], b[k]) for k in a if torch.is_tensor(a[k]))
    assert not torch.equal(a["tactile"], c["tactile"])
    assert a["images"].shape == (3, cfg.model.n_cams, 3, 32, 32) and a["actions"].shape == (3, cfg.model.horizon, 7)
    torch.manual_seed(0)
    model = foretac.ForeTacVLA(cfg)
    loss, _ = model.loss(a, 0.9, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(loss)


def test_lora_needs_an_init_checkpoint(dataset, tmp_path):
    with pytest.raises(UserError, match="train.init"):
        train.train(dataset, tmp_path / "l", smoke_cfg("model.lora_rank=2"), progress=False)


def test_lora_init_from_checkpoint(dataset, tmp_path):
    train.train(dataset, tmp_path / "base", smoke_cfg("train.steps=4", "model.variant=vla"), progress=False)
    cfg = smoke_cfg("train.steps=4", f"train.init={tmp_path / 'base' / 'last.pt'}", "model.lora_rank=2")
    train.train(dataset, tmp_path / "lora", cfg, progress=False)
    base, tuned = weights(tmp_path / "base" / "last.pt"), weights(tmp_path / "lora" / "last.pt")
    frozen = [k for k in base if k.startswith("backbone.")]
    assert frozen and all(torch.equal(base[k], tuned[k]) for k in frozen)
    assert any(k.endswith("lora_B") and tuned[k].abs().sum() > 0 for k in tuned)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_ddp_two_cpu_processes(tmp_path):
    dataset = synthetic.make_dataset(tmp_path / "demos", episodes_per_task=3, steps=30)  # no cache yet: ranks must not race
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MASTER_ADDR": "127.0.0.1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(_free_port()), str(ROOT / "cli.py"), "train", "--data", str(dataset), "--out", str(out),
           "--config", str(SMOKE), "--steps", "6", "--device", "cpu", "--no-progress"]
    r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[:4000]
    assert r.stdout.count("trained foretac to step 6/6") == 1  # rank 0 reports, rank 1 stays quiet
    ck = foretac.read_checkpoint(out / "last.pt")
    assert ck["step"] == 6
    summary = json.loads((out / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["global_batch"] == 8  # two ranks of batch 4
    # train() ends by checking that both ranks hold identical weights (it raises otherwise), so a
    # run without gradient all-reduce would have failed above; the weights also moved from init:
    torch.manual_seed(load_config(SMOKE).train.seed)  # as train() does before building the model
    init = foretac.ForeTacVLA(load_config(SMOKE)).state_dict()
    assert any(not torch.equal(init[k], v) for k, v in ck["model"].items())
    model, _, _ = foretac.load_checkpoint(out / "last.pt")
    assert model.cfg.variant == "foretac"


# ---------------------------------------------------------------------------------------------
# rollout helpers
# ---------------------------------------------------------------------------------------------
def test_bench_aggregates_seeds_by_mean_spread_and_pooled_interval():
    import bench

    def result(k: list[int]) -> dict:
        tasks = {t: {"successes": n, "trials": 20} for t, n in zip(("peg", "chip", "cap", "wipe"), k)}
        return {"tasks": tasks, "average": {"successes": sum(k), "trials": 80}}

    a = bench.aggregate([result([20, 10, 0, 10]), result([10, 10, 10, 10])])
    assert a["seeds"] == 2 and a["tasks"]["peg"]["successes"] == [20, 10]
    assert a["tasks"]["peg"]["mean"] == pytest.approx(0.75) and a["tasks"]["peg"]["spread"] == [0.5, 1.0]
    assert a["average"]["mean"] == pytest.approx((40 / 80 + 40 / 80) / 2)
    assert a["tasks"]["cap"]["ci95_pooled"] == [round(x, 4) for x in evaluate.wilson(10, 40)]
    preset = bench.PRESETS["paper"]
    assert bench.seeds_for("foretac", 1, preset) == [0, 1, 2] and bench.seeds_for("film", 1, preset) == [0]
    assert bench.seeds_for("vla", 5, preset) == [0, 1, 2, 3, 4]


def test_every_preset_builds_its_configs_and_cell():
    """The presets are code, not input: each one's configs (every variant, both protocols, the driver) and
    its cell must build, with a state as wide as its cell gives and an on-policy round that halves evenly."""
    import bench
    import sim
    for name, preset in bench.PRESETS.items():
        cell = sim.config_from(dict(preset.sim))
        for protocol in bench.PROTOCOLS:
            for v in bench.VARIANTS:
                cfg = bench.run_config(preset, v, protocol, preset.driver_seed, Path("base.pt"), "cpu")
                assert cfg.model.state_dim == 7 + int(cell.grip_command_state), (name, v)
        if preset.onpolicy_share:
            assert 0 < preset.onpolicy_share <= 0.75 and preset.episodes % 2 == 0, name
    paper = bench.PRESETS["paper"]
    assert sim.config_from(dict(paper.sim)).grip_spring_scale == 0.004 and paper.onpolicy_share == 0.25


def test_wilson_interval_known_values():
    lo, hi = evaluate.wilson(19, 20)
    assert lo == pytest.approx(0.7639, abs=1e-3) and hi == pytest.approx(0.9911, abs=1e-3)
    assert evaluate.wilson(0, 20)[0] == 0.0 and evaluate.wilson(20, 20)[1] == 1.0


def test_forecast_errors_compare_against_the_right_future_frames():
    T = 40
    tactile = np.zeros((T, 2, 7, 4), np.float32)
    tactile += np.arange(T, dtype=np.float32)[:, None, None, None] / 100  # frame t holds t/100
    offsets = (5, 10, 15, 20)
    exact = np.stack([tactile[3 + o] for o in offsets])
    off_by = exact + 0.01
    errs = evaluate.forecast_errors([(3, exact), (4, off_by), (25, exact)], tactile, offsets)
    assert errs.shape == (2, 4)  # t=25 has targets past the end
    assert np.allclose(errs[0], 0) and np.allclose(errs[1], 0.0, atol=1e-6)  # t=4 truth is t=3 truth + 0.01
    errs = evaluate.forecast_errors([(3, off_by)], tactile, offsets)
    assert np.allclose(errs, 0.01, atol=1e-6)


class _LineEnv:
    """A tiny env with sim.Env's interface: 30 steps, success when the first joint target passes 50 (never, here)."""

    def __init__(self, image_size: int = 32):
        self.size, self.max_steps = image_size, 30

    def _obs(self):
        return {"images": np.zeros((2, 3, self.size, self.size), np.uint8), "state": self.q.astype(np.float32),
                "tactile": np.full((2, 7, 4), 0.1 * self.t / 30, np.float32), "instruction": "do the peg task"}

    def reset(self, seed=None):
        self.q, self.t = np.zeros(7), 0
        return self._obs(), {}

    def step(self, action):
        self.q, self.t = np.asarray(action, float), self.t + 1
        success = bool(self.q[0] > 50.0)
        return self._obs(), float(success), success, self.t >= self.max_steps, {"success": success}

    def close(self):
        pass


def test_policy_and_evaluate_resume(dataset, tmp_path):
    train.train(dataset, tmp_path / "p", smoke_cfg("train.steps=4"), progress=False)
    ck = tmp_path / "p" / "last.pt"
    policy = evaluate.Policy.from_checkpoint(ck, torch.device("cpu"), replan=3)
    env = _LineEnv()
    obs, _ = env.reset()
    acts = [policy.act(obs) for _ in range(7)]
    assert len(policy.forecasts) == 3 and all(a.shape == (7,) for a in acts)  # queried at steps 0, 3, 6
    assert len(policy.history) == 10 and all(np.array_equal(h, obs["tactile"]) for h in policy.history)
    out, gifs = tmp_path / "ev", tmp_path / "gifs"
    res = evaluate.evaluate(ck, ["peg", "chip"], 2, out, make_env=lambda task: _LineEnv(), progress=False, replan=5,
                            record_dir=gifs)
    lines = (out / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == 4 and res["average"]["trials"] == 4
    assert all(json.loads(x)["seed"] >= EvalConfig().seed for x in lines)
    assert json.loads((out / "results.json").read_text()) == res
    lo, hi = res["average"]["ci95"]
    assert 0 <= lo <= res["average"]["rate"] <= hi <= 1
    from PIL import Image

    assert sorted(p.name for p in gifs.iterdir()) == sorted(f"{t}_{json.loads(x)['seed']}_fail.gif"
                                                            for t, x in zip(["peg"] * 2 + ["chip"] * 2, lines))
    with Image.open(next(gifs.iterdir())) as gif:
        assert gif.n_frames == len(range(0, 30 + 1, 3))  # reset + 30 steps, every third frame
    assert len(res["forecast_mae_rollout"]["per_horizon"]) == 4
    held = res["forecast_mae_heldout"]  # on the checkpoint's validation episodes
    assert held["episodes"] == 4 and held["windows"] == 4 * (30 - 20) and 0 < held["mean"] < 1
    # a rerun resumes: nothing is rolled out again
    res2 = evaluate.evaluate(ck, ["peg", "chip"], 2, out, make_env=lambda task: 1 / 0, progress=False, replan=5)
    assert res2 == res and len((out / "episodes.jsonl").read_text().splitlines()) == 4
    # other settings into the same folder would mix two runs in one table: refused, naming the setting
    for kw, key in (({"replan": 4}, "replan=5"), ({"replan": 5, "ensemble": 0.01}, "ensemble=0.0"),
                    ({"replan": 5, "noise": "fixed"}, "noise='fresh'"),
                    ({"replan": 5, "ensemble_dims": "arm"}, "ensemble_dims='all'"),
                    ({"replan": 5, "arm_window": 3}, "arm_window=0")):
        with pytest.raises(UserError, match=key):
            evaluate.evaluate(ck, ["peg", "chip"], 2, out, make_env=lambda task: 1 / 0, progress=False, **kw)
    assert len((out / "episodes.jsonl").read_text().splitlines()) == 4
    # lines written before `ensemble_dims`, `arm_window`, `workers` and `threads` existed resume as run
    # with their defaults
    lines = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    assert all(r["workers"] == 1 and r["threads"] == torch.get_num_threads() for r in lines)
    (out / "episodes.jsonl").write_text("".join(json.dumps({k: v for k, v in r.items()
                                                            if k not in ("ensemble_dims", "arm_window",
                                                                         "workers", "threads")})
                                                + "\n" for r in lines))
    res3 = evaluate.evaluate(ck, ["peg", "chip"], 2, out, make_env=lambda task: 1 / 0, progress=False, replan=5)
    assert res3["tasks"] == res["tasks"]
    table = evaluate.results_table([res]).splitlines()
    assert table[0].split() == ["variant", "condition", "peg", "chip", "average"]
    assert table[2].split() == ["foretac", "normal", "0/2", "0/2", "0.0%"]  # the line env never succeeds
    assert table[3].split()[-2:] == ["[0,", "49]"]  # Wilson interval of 0/4
    assert len(table) == 8 and all("forecast MAE on" in line for line in table[4:6])
    assert set(res["action_error_heldout"]) == {"peg", "chip", "cap", "wipe"}  # the validation episodes' tasks
    assert table[6].startswith("foretac: held-out action error") and "peg " in table[6]
    # the line env gives no info["failure"]: its failed episodes count as "unknown"
    assert res["failures"] == {"peg": {"unknown": 2}, "chip": {"unknown": 2}}
    assert table[7] == "foretac (normal): failures: peg 2 unknown; chip 2 unknown"


def test_pick_best_takes_most_successes_and_ties_to_the_later_step():
    assert evaluate.pick_best({10000: 12, 11000: 15, 12000: 14}) == 11000
    assert evaluate.pick_best({10000: 15, 11000: 9, 12000: 15}) == 12000
    assert evaluate.pick_best({12000: 3, 10000: 3}) == 12000  # the order of the dict changes nothing
    with pytest.raises(ValueError):
        evaluate.pick_best({})


def test_keep_every_snapshots_and_select_on_validation_seeds(dataset, tmp_path, monkeypatch):
    run = tmp_path / "r"
    train.train(dataset, run, smoke_cfg("train.steps=5", "train.keep_every=2", "train.ema_decay=0.9"), progress=False)
    assert train.snapshot_steps(run) == [2, 4, 5]  # every keep_every-th step and the last
    snap, last = foretac.read_checkpoint(run / "step_000005.pt"), foretac.read_checkpoint(run / "last.pt")
    assert snap["optimizer"] is None and "train_model" not in snap and snap["step"] == 5
    assert all(torch.equal(v, last["model"][k]) for k, v in snap["model"].items())  # the averaged weights
    assert not all(torch.equal(v, last["train_model"][k]) for k, v in snap["model"].items())
    assert not all(torch.equal(v, last["model"][k]) for k, v in weights(run / "step_000002.pt").items())
    # closed loop on the line env: no snapshot succeeds, so the tie goes to the later step
    rec = evaluate.select_checkpoint(run, 2, tasks=["peg", "chip"], make_env=lambda task: _LineEnv(), progress=False)
    assert rec["selected_step"] == 5 and set(rec["candidates"]) == {"2", "4", "5"}
    chosen = foretac.read_checkpoint(run / "selected.pt")
    assert all(torch.equal(v, snap["model"][k]) for k, v in chosen["model"].items()) and chosen["step"] == 5
    assert chosen["extra"]["selection_seeds"] == [evaluate.VALIDATION_SEED]
    assert json.loads((run / "select.json").read_text()) == rec
    for step in ("000002", "000004", "000005"):
        eps = [json.loads(x) for x in (run / "select" / f"step_{step}" / "episodes.jsonl").read_text().splitlines()]
        assert len(eps) == 4 and all(r["seed"] >= evaluate.VALIDATION_SEED for r in eps)
    # a rerun resumes from the episodes already there, from another working folder too: nothing runs again
    monkeypatch.chdir(tmp_path)
    again = evaluate.select_checkpoint("r", 2, tasks=["peg", "chip"], make_env=lambda task: 1 / 0, progress=False)
    assert again == rec
    # the selected checkpoint refuses an evaluation on the seeds that chose it, and takes the usual ones
    with pytest.raises(UserError, match="chose this checkpoint"):
        evaluate.evaluate(run / "selected.pt", ["peg"], 1, tmp_path / "e", seed=evaluate.VALIDATION_SEED + 3,
                          make_env=lambda task: _LineEnv(), progress=False)
    assert not (tmp_path / "e").exists()
    res = evaluate.evaluate(run / "selected.pt", ["peg"], 1, tmp_path / "e", make_env=lambda task: _LineEnv(),
                            progress=False)
    assert res["average"]["trials"] == 1
    # the rule on scores that differ: the earlier snapshot wins when it succeeds more often
    real = evaluate.evaluate

    def scored(ckpt, tasks, trials, out_dir, **kw):
        k = {2: 1, 4: 3, 5: 2}[foretac.read_checkpoint(ckpt)["step"]]
        return {"average": {"successes": k, "trials": 4}, "tasks": {"peg": {"successes": k}}}

    monkeypatch.setattr(evaluate, "evaluate", scored)
    rec = evaluate.select_checkpoint(run, 2, tasks=["peg"], progress=False)
    assert rec["selected_step"] == 4 and foretac.read_checkpoint(run / "selected.pt")["step"] == 4
    monkeypatch.setattr(evaluate, "evaluate", real)
    # validation seeds that overlap the evaluation seeds, a step never kept, a run without snapshots
    e = EvalConfig().seed
    assert evaluate.seed_blocks_overlap(e - 39_999, e) and not evaluate.seed_blocks_overlap(e + 40_000, e)
    assert evaluate.seed_blocks_overlap(e + 39_999, e) and not evaluate.seed_blocks_overlap(e - 40_000, e)
    with pytest.raises(UserError, match="overlap the evaluation seeds"):
        evaluate.select_checkpoint(run, 2, seed=e - 5, make_env=lambda task: 1 / 0, progress=False)
    with pytest.raises(UserError, match="no snapshot of step 3"):
        evaluate.select_checkpoint(run, 2, steps=[3, 4], make_env=lambda task: 1 / 0, progress=False)
    train.train(dataset, tmp_path / "plain", smoke_cfg("train.steps=4"), stop_at=2, progress=False)
    with pytest.raises(UserError, match="train.keep_every"):
        evaluate.select_checkpoint(tmp_path / "plain", 2, progress=False)
    # snapshots can be turned on at a resume (they change no weight); a folder of snapshots is a run
    train.train(dataset, tmp_path / "plain", smoke_cfg("train.steps=4", "train.keep_every=4"), resume=True,
                progress=False)
    assert train.snapshot_steps(tmp_path / "plain") == [4]
    (tmp_path / "plain" / "last.pt").unlink()
    with pytest.raises(UserError, match="already holds a run"):
        train.train(dataset, tmp_path / "plain", smoke_cfg("train.steps=4"), progress=False)
    (run / "step_12.pt").write_bytes(b"")  # not a name train writes
    assert train.snapshot_steps(run) == [2, 4, 5]
    with pytest.raises(ValueError, match="keep_every"):
        TrainConfig(keep_every=-1)


@pytest.mark.slow
def test_parallel_workers_give_the_episodes_of_one_process(dataset, tmp_path, monkeypatch):
    """eval --workers 2: two spawned simulator processes, one torch thread each, write the records (and GIFs)
    that one process with one thread writes, in any order; a resume with other workers is refused."""
    train.train(dataset, tmp_path / "p", smoke_cfg("train.steps=4"), progress=False)
    ck = tmp_path / "p" / "last.pt"
    short = {"max_steps": {"peg": 24, "chip": 24}}  # forecasts of the first steps end inside
    pools = []

    class CountedPool(common.ProcessPool):
        def __init__(self, n, *args, **kw):
            pools.append(n)
            super().__init__(n, *args, **kw)

    monkeypatch.setattr(common, "ProcessPool", CountedPool)
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:  # two workers of one thread each, against one process set to one thread
        two = evaluate.evaluate(ck, ["peg", "chip"], 2, tmp_path / "two", progress=False, replan=1, ensemble=0.01,
                                sim_overrides=short, record_dir=tmp_path / "gifs2", workers=2)
        torch.set_num_threads(1)
        one = evaluate.evaluate(ck, ["peg", "chip"], 2, tmp_path / "one", progress=False, replan=1, ensemble=0.01,
                                sim_overrides=short, record_dir=tmp_path / "gifs1", workers=1)
    finally:
        torch.set_num_threads(threads)
    assert pools == [2]  # the parallel run did start two processes, the other none

    def records(folder: Path) -> dict:
        rows = [json.loads(x) for x in (folder / "episodes.jsonl").read_text().splitlines()]
        return {(r["task"], r["seed"]): {k: v for k, v in r.items() if k not in ("wall_s", "workers")} for r in rows}

    assert {r["threads"] for r in records(tmp_path / "two").values()} == {1}

    assert len(records(tmp_path / "one")) == 4 and records(tmp_path / "one") == records(tmp_path / "two")
    assert one["tasks"] == two["tasks"] and one["forecast_mae_rollout"] == two["forecast_mae_rollout"]
    assert sorted(p.name for p in (tmp_path / "gifs1").iterdir()) == sorted(p.name for p in (tmp_path / "gifs2").iterdir())
    with pytest.raises(UserError, match="workers=2"):
        evaluate.evaluate(ck, ["peg", "chip"], 2, tmp_path / "two", progress=False, replan=1, ensemble=0.01,
                          sim_overrides=short, workers=1)
    # without --workers a rerun resumes as the folder's episodes were run: nothing is refused or rolled out again
    again = evaluate.evaluate(ck, ["peg", "chip"], 2, tmp_path / "two", progress=False, replan=1, ensemble=0.01,
                              sim_overrides=short)
    assert again["tasks"] == two["tasks"] and len((tmp_path / "two" / "episodes.jsonl").read_text().splitlines()) == 4
    assert pools == [2]
    # one worker with the machine's threads is another run than one thread each (if the machine has more)
    if torch.get_num_threads() > 1:
        with pytest.raises(UserError, match="threads=1"):
            evaluate.evaluate(ck, ["peg", "chip"], 2, tmp_path / "one", progress=False, replan=1, ensemble=0.01,
                              sim_overrides=short, workers=1)
    with pytest.raises(UserError, match="--workers 1 with the real cell"):
        evaluate.evaluate(ck, ["peg"], 1, tmp_path / "x", make_env=lambda task: _LineEnv(), progress=False, workers=2)
    with pytest.raises(UserError, match="--workers must lie in"):
        evaluate.evaluate(ck, ["peg"], 1, tmp_path / "x", progress=False, workers=0)
    assert not (tmp_path / "x").exists()


class _FailsOnTwo:
    """A pool runner (common.make_pool) for the test below: job 2 fails, job 3 is a user mistake."""

    def run(self, job: int) -> dict:
        if job == 2:
            raise ValueError("a bug in the runner")
        if job == 3:
            raise UserError("a user mistake")
        return {"job": job}

    def close(self) -> None:
        pass


@pytest.mark.slow
def test_worker_pool_passes_records_errors_and_user_errors_back_and_stops():
    """common.ProcessPool: records come back from spawned workers; a bug in a worker is a RuntimeError with its
    traceback, a UserError stays one; close() stops every process."""
    pool = common.make_pool(2, _FailsOnTwo, what="a test")
    try:
        for job in (0, 1):
            pool.submit(job)
        assert sorted(pool.get()["job"] for _ in range(2)) == [0, 1]
        pool.submit(2)
        with pytest.raises(RuntimeError, match="a worker of a test failed:(.|\n)*a bug in the runner"):
            pool.get()
        pool.submit(3)
        with pytest.raises(UserError, match="a user mistake"):
            pool.get()
    finally:
        pool.close()
    assert all(not p.is_alive() for p in pool.procs)


def test_hidden_thirds_bin_episodes_by_their_hidden_variable():
    def row(feature, value, success, why=None):
        return {"task": "chip", "success": success, "info": {"failure": why},
                "hidden": {"name": "mass", "unit": "g", "feature": feature, "value": value}}

    rows = [row(-1.0, 20, False, "chip broken"), row(-0.4, 40, False, "chip broken"), row(-0.34, 41, True),
            row(0.2, 90, False, "chip dropped"), row(1.0, 320, True)]  # both ends of [-1, 1] belong to a third
    h = evaluate.hidden_thirds(rows)
    assert h["name"] == "mass" and h["unit"] == "g"
    assert [(c["values"], c["successes"], c["trials"], c["failures"]) for c in h["thirds"]] == [
        ([20, 41], 1, 3, {"chip broken": 2}), ([90, 90], 0, 1, {"chip dropped": 1}), ([320, 320], 1, 1, {})]
    assert evaluate.hidden_thirds(rows[3:4])["thirds"][0]["feature"] == [round(-1 / 3, 4), round(1 / 3, 4)]  # empty thirds left out
    assert evaluate.hidden_thirds(rows + [{"task": "chip", "success": True}]) is None  # one episode without it
    res = evaluate.summarize(rows, ["chip"], "foretac", "normal", "x.pt")
    assert res["by_hidden"]["chip"] == h
    line = evaluate.results_table([res]).splitlines()[-1]
    assert line == ("foretac (normal): chip by mass (g), low to high third: 20..41 1/3 (2 chip broken); "
                    "90..90 0/1 (1 chip dropped); 320..320 1/1")


def test_rollout_reports_the_hidden_variable_of_a_simulated_episode():
    class Still:  # holds the state it is given: the arm's joints and the gripper's closure
        def reset(self, seed):
            pass

        def act(self, obs):
            return np.asarray(obs["state"][:7], np.float64)

    env = sim.Env("chip", render=False, config=sim.config_from({"max_steps": {"chip": 3}}))
    try:
        r = evaluate.rollout(env, Still(), 5)
        assert r["steps"] == 3 and r["hidden"] == env.task.hidden_summary()
        assert r["hidden"]["value"] == pytest.approx(1e3 * env.task.hidden["mass"])
    finally:
        env.close()
    assert evaluate.rollout(_LineEnv(), Still(), 5)["hidden"] is None  # a cell that does not know it


def test_eval_seeds_never_overlap_collection_seeds(dataset, tmp_path):
    top_collect = collect.attempt_seed(999, "wipe", collect.ATTEMPTS_PER_TASK - 1)
    assert evaluate.eval_seed(EvalConfig().seed, 0, 0) > top_collect
    # and a --seed that hits the training data's seeds is refused
    train.train(dataset, tmp_path / "s", smoke_cfg("train.steps=2"), progress=False)
    with pytest.raises(UserError, match="used to collect the training data"):
        evaluate.evaluate(tmp_path / "s" / "last.pt", ["peg"], 2, tmp_path / "ev", seed=1000,
                          make_env=lambda task: _LineEnv(), progress=False)


def test_policy_keeps_tactile_history_and_executes_the_chunk_in_order(dataset, tmp_path, monkeypatch):
    train.train(dataset, tmp_path / "p", smoke_cfg("train.steps=2"), progress=False)
    policy = evaluate.Policy.from_checkpoint(tmp_path / "p" / "last.pt", torch.device("cpu"), replan=3)
    K, H = policy.model.cfg.tactile_history, policy.model.cfg.horizon
    seen = []

    def fake_sample(batch, generator=None):  # chunk row i holds i + 10·query in every dim (normalized)
        seen.append(batch["tactile"][0].clone())
        q = len(seen) - 1
        return (torch.arange(H, dtype=torch.float32)[None, :, None].expand(1, H, 7) * 0.01 + 0.1 * q,
                torch.zeros(1, 4, 2, 7, 4))

    monkeypatch.setattr(policy.model, "sample_with_forecast", fake_sample)
    frames = [np.full((2, 7, 4), k / 10, np.float32) for k in range(7)]
    obs = {"images": np.zeros((2, 3, 32, 32), np.uint8), "state": np.zeros(7, np.float32), "instruction": "x"}
    acts = [policy.act({**obs, "tactile": f}) for f in frames]
    expect = [policy.normalizer.unnormalize_actions(np.full(7, 0.01 * (k % 3) + 0.1 * (k // 3), np.float32)) for k in range(7)]
    assert np.allclose(acts, expect, atol=1e-6)
    assert len(seen) == 3  # queried at steps 0, 3, 6
    hist = seen[2].numpy()  # at step 6: frames 0 (repeated) .. 6
    want = np.stack([frames[0]] * (K - 7) + frames)
    assert np.array_equal(hist, want)
    assert [t for t, _ in policy.forecasts] == [0, 3, 6]
    with pytest.raises(UserError, match="replan"):
        evaluate.Policy(policy.model, policy.normalizer, H + 1, torch.device("cpu"))


@pytest.mark.slow
def test_demo_runs_every_stage_with_its_sim_settings(tmp_path, monkeypatch):
    """pipeline.demo on a tiny setting: the demo's sim settings reach collection and evaluation, and its
    overrides the training config beside the caller's; the first training folder merges the plain and the
    perturbed demonstrations, the on-policy episodes are driven by the first policy, and the evaluated policy
    is trained on all three; a rerun keeps a merged folder only when it was merged from the same sources and
    counts (with other counts it is refused before anything is collected)."""
    settings = {"tasks": ("peg",), "episodes": 1, "perturbed": 1, "onpolicy": 1,
                "steps": 2, "trials": 1, "workers": 1,
                "overrides": ["model.width=32", "model.expert_width=32", "model.n_heads=2", "train.batch_size=4",
                              "train.warmup_steps=1", "train.val_every=2", "train.ckpt_every=2"]}
    # a CPU that multiplies bf16 natively, whatever runs the test: the demo trains in what `auto` resolves to
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: True)
    res = pipeline.demo(tmp_path, device="cpu", settings=settings, progress=False)
    meta = json.loads((tmp_path / "data" / "meta.json").read_text())
    assert res["tasks"]["peg"]["trials"] == 1
    ck = foretac.read_checkpoint(tmp_path / "foretac" / "last.pt")
    for key, value in pipeline.DEMO["sim"].items():
        assert meta["sim_config"][key] == value
        assert json.loads(ck["extra"]["sim_config"])[key] == value
    assert ck["config"]["model"]["state_dim"] == 8 and ck["config"]["train"]["precision"] == "auto"
    assert ck["extra"]["precision"] == "bf16"
    assert ck["config"]["model"]["width"] == 32
    assert ck["config"]["train"]["batch_size"] == 4  # the caller's override wins over the demo's batch of 16
    assert [(Path(m["folder"]).name, m["episodes"]) for m in meta["settings"]["merged"]] == [("demos", 1), ("perturbed", 1)]
    assert json.loads((tmp_path / "perturbed" / "meta.json").read_text())["settings"]["perturb"]["share"] == 0.25
    assert "perturb" not in json.loads((tmp_path / "demos" / "meta.json").read_text())["settings"]
    # the on-policy round: driven by the first policy, merged with both, what the evaluated policy learnt from
    driver = foretac.read_checkpoint(tmp_path / "driver" / "last.pt")
    assert driver["config"] == ck["config"] and driver["step"] == ck["step"] == 2
    onpolicy = json.loads((tmp_path / "onpolicy" / "meta.json").read_text())["settings"]
    assert onpolicy["policy"] == {"sha256": hashlib.sha256((tmp_path / "driver" / "last.pt").read_bytes()).hexdigest(),
                                  "share": pipeline.DEMO["onpolicy_share"]}
    kept = [json.loads(line) for line in (tmp_path / "onpolicy" / "attempts.jsonl").read_text().splitlines()]
    assert [a["success"] for a in kept][-1] and kept[-1]["policy_steps"] > 0  # the first policy did drive
    mixed = json.loads((tmp_path / "data_onpolicy" / "meta.json").read_text())
    assert [(Path(m["folder"]).name, m["episodes"]) for m in mixed["settings"]["merged"]] == [
        ("demos", 1), ("perturbed", 1), ("onpolicy", 1)]
    assert Path(ck["extra"]["data"]).name == "data_onpolicy" and Path(driver["extra"]["data"]).name == "data"
    assert ck["extra"]["data_seeds"] == sorted(e["seed"] for e in mixed["episodes"])
    assert driver["extra"]["data_seeds"] == sorted(e["seed"] for e in meta["episodes"])
    assert len(ck["extra"]["data_seeds"]) == 3 and len(driver["extra"]["data_seeds"]) == 2
    assert not data.merge_once([tmp_path / "demos", tmp_path / "perturbed"], tmp_path / "data", [1, 1])  # kept
    with pytest.raises(UserError, match="was merged from other data"):
        data.merge_once([tmp_path / "demos", tmp_path / "perturbed"], tmp_path / "data", [1, 2])
    # a rerun with other training steps neither resumes the run nor evaluates it as if it were of these steps
    with pytest.raises(UserError, match=r"another demo setting \(.*steps"):
        pipeline.demo(tmp_path, device="cpu", settings={**settings, "steps": 3}, progress=False)
    assert foretac.read_checkpoint(tmp_path / "foretac" / "last.pt")["step"] == 2
    with pytest.raises(UserError, match=r"another demo setting \(.*steps"):  # fewer steps: not reused as if of 1
        pipeline.demo(tmp_path, device="cpu", settings={**settings, "steps": 1}, progress=False)
    # a rerun with other counts is refused before it collects anything into the sources
    monkeypatch.setattr(pipeline.collect, "collect", lambda *a, **k: pytest.fail("collected before the refusal"))
    with pytest.raises(UserError, match="was merged from other data"):
        pipeline.demo(tmp_path, device="cpu", settings={**settings, "perturbed": 2}, progress=False)
    with pytest.raises(UserError, match="was merged from other data"):
        pipeline.demo(tmp_path, device="cpu", settings={**settings, "onpolicy": 2}, progress=False)


@pytest.mark.slow
def test_shipped_checkpoint_loads_with_its_config_and_drives_the_cell(tmp_path):
    """checkpoints/foretac.pt, which `cli.py demo` evaluates: self-contained (config, statistics, the data's
    seeds and simulator settings), and a short rollout in the simulator gives finite in-range actions."""
    import sim

    assert pipeline.SHIPPED.is_file(), "checkpoints/foretac.pt is part of the repository"
    assert pipeline.SHIPPED.stat().st_size < 20 * 2 ** 20
    model, cfg, ck = foretac.load_checkpoint(pipeline.SHIPPED)
    assert cfg.model.variant == "foretac" and cfg.model.image_size == 64 and ck["optimizer"] is None
    assert json.loads(ck["extra"]["sim_config"])["pose_scale"] == 0.0 and ck["extra"]["expert"] == "tactile"
    assert evaluate.trained_sim_settings(ck) == json.loads(ck["extra"]["sim_config"])
    policy = evaluate.Policy.from_loaded(model, cfg, ck, torch.device("cpu"))
    env = sim.Env("peg", image_size=64, config=sim.config_from(json.loads(ck["extra"]["sim_config"])))
    try:
        obs, _ = env.reset(seed=evaluate.eval_seed(cfg.eval.seed, 0, 0))
        policy.reset(0)
        for _ in range(25):
            a = policy.act(obs)
            assert a.shape == (7,) and np.isfinite(a).all() and -0.1 <= a[6] <= 1.1
            obs, *_ = env.step(a)
    finally:
        env.close()
    assert len(policy.forecasts) == len(range(0, 25, policy.replan))  # one forecast per query, every replan steps


def test_trained_sim_settings_reads_what_the_checkpoint_stored():
    """What `eval` builds the cell from (and `eval --env real` takes grip_command_state from)."""
    stored = {"pose_scale": 0.0, "grip_command_state": True}
    assert evaluate.trained_sim_settings({"extra": {"sim_config": json.dumps(stored)}}) == stored
    for ck in ({}, {"extra": {}}, {"extra": {"sim_config": "null"}}, {"extra": {"sim_config": None}}):
        assert evaluate.trained_sim_settings(ck) == {}


class ChunkModel(torch.nn.Module):
    """Stands in for ForeTacVLA in Policy: query q returns the chunk a[h, :] = 100 q + h (no forecaster)."""

    def __init__(self, horizon: int = 6, history: int = 2):
        super().__init__()
        self.cfg = type("Cfg", (), {"horizon": horizon, "tactile_history": history, "delta_actions": False,
                                    "delta_dims": 0, "action_frame": "joint", "gripper_ref": 6})()
        self.queries = 0

    def sample_with_forecast(self, batch, generator=None):
        H = self.cfg.horizon
        a = 100.0 * self.queries + torch.arange(H, dtype=torch.float32)[:, None].expand(H, 7)  # [H, A]
        self.queries += 1
        return a[None], None


def _identity_normalizer() -> data.Normalizer:
    return data.Normalizer(-np.ones(7), np.ones(7), -np.ones(7), np.ones(7), clip=1e9)


def _obs() -> dict:
    return {"images": np.zeros((2, 3, 8, 8), np.uint8), "instruction": "x", "state": np.zeros(7, np.float32),
            "tactile": np.zeros((2, 7, 4), np.float32)}


@pytest.mark.parametrize("replan, m", [(1, 0.01), (1, 0.5), (2, 0.1), (6, 0.3), (1, -0.2), (3, -1.0)])
def test_temporal_ensembling_matches_a_naive_weighted_mean(replan, m):
    """ACT's rule by hand: at step t, every chunk queried at t0 <= t < t0 + H predicts a[t - t0];
    the i-th oldest gets weight exp(-m i) (m < 0: the newest the most)."""
    H, steps = 6, 15
    policy = evaluate.Policy(ChunkModel(H), _identity_normalizer(), replan, torch.device("cpu"), ensemble=m)
    got = [policy.act(_obs())[0] for _ in range(steps)]
    for t in range(steps):
        starts = [t0 for t0 in range(0, t + 1, replan) if t - t0 < H]  # oldest first
        preds = np.array([100.0 * (t0 // replan) + (t - t0) for t0 in starts])
        w = np.exp(-m * np.arange(len(preds)))
        assert got[t] == pytest.approx((w * preds).sum() / w.sum(), abs=1e-4)


def test_temporal_ensembling_by_hand_with_acts_weights():
    """Three chunks alive at t = 2 (replan 1), predicting 2, 101 and 200 for it: weights 1, e^-0.01, e^-0.02."""
    policy = evaluate.Policy(ChunkModel(6), _identity_normalizer(), 1, torch.device("cpu"), ensemble=0.01)
    got = [policy.act(_obs())[0] for _ in range(3)]
    w = [1.0, 0.990049834, 0.980198673]
    assert got[2] == pytest.approx((2 * w[0] + 101 * w[1] + 200 * w[2]) / sum(w), abs=1e-6)


def test_an_arm_window_averages_the_arm_over_the_newest_chunks_and_the_gripper_over_all():
    """At t = 4 (replan 1, horizon 6) five chunks predict 4, 103, 202, 301 and 400 for it in every dim: a
    window of 2 gives the arm the mean of 301 and 400 with weights 1, e^-0.01 (oldest first) and the
    gripper the mean of all five; a window of 1 gives the arm the newest chunk's 400; a window wider than
    the chunks alive, or 0, averages all five everywhere."""
    every = np.array([4.0, 103, 202, 301, 400])

    def mean(p: np.ndarray) -> float:
        w = np.exp(-0.01 * np.arange(len(p)))
        return float((w * p).sum() / w.sum())

    for window, arm in ((2, mean(every[-2:])), (1, 400.0), (9, mean(every)), (0, mean(every))):
        policy = evaluate.Policy(ChunkModel(6), _identity_normalizer(), 1, torch.device("cpu"), ensemble=0.01,
                                 arm_window=window)
        a = [policy.act(_obs()) for _ in range(5)][4]
        assert a[:6] == pytest.approx([arm] * 6, abs=1e-6) and a[6] == pytest.approx(mean(every), abs=1e-6), window


def test_ensembling_the_arm_only_takes_the_gripper_from_the_newest_chunk():
    """At t = 2 (replan 1) three chunks predict 2, 101 and 200 in every dim: the arm gets their ACT
    mean, the gripper the newest chunk's 200; with every dim ensembled the gripper is that mean too."""
    w = np.exp(-0.01 * np.arange(3))
    mean = (2 * w[0] + 101 * w[1] + 200 * w[2]) / w.sum()
    for dims, grip in (("arm", 200.0), ("all", mean)):
        policy = evaluate.Policy(ChunkModel(6), _identity_normalizer(), 1, torch.device("cpu"), ensemble=0.01,
                                 ensemble_dims=dims)
        a = [policy.act(_obs()) for _ in range(3)][2]
        assert a[:6] == pytest.approx([mean] * 6, abs=1e-6) and a[6] == pytest.approx(grip, abs=1e-6)


def test_gif_shows_large_views_pads_forecasts_and_the_outcome_at_the_end(tmp_path):
    from PIL import Image

    T = 120
    frames = [(np.full((2, 3, 32, 32), 40 * (t % 5), np.uint8), np.full((2, 7, 4), t / T, np.float32)) for t in range(T)]
    tactile = np.stack([f[1] for f in frames])  # [T, F, 7, 4]
    forecasts = [(t0, np.ones((4, 2, 7, 4), np.float32)) for t0 in range(0, T, 10)]
    path = tmp_path / "ep.gif"
    evaluate.write_gif(path, frames, title="peg · foretac", outcome="failed: peg jammed in the hole",
                       forecasts=forecasts, tactile=tactile, offsets=(5, 10, 15, 20))
    gif = Image.open(path)
    assert gif.n_frames == 41  # every 3rd step, and the last one
    assert gif.width >= 2 * evaluate.GIF_VIEW and gif.height >= evaluate.GIF_VIEW

    def red_caption(i: int) -> int:  # the failure is written in red in the caption's right half
        gif.seek(i)
        cap = np.asarray(gif.convert("RGB"))[:26, gif.width // 2:].astype(int)
        return int(((cap[..., 0] > 200) & (cap[..., 1] < 120)).sum())

    assert red_caption(0) == 0 and red_caption(gif.n_frames - 1) > 20  # shown over the last second
    # the measured pads use the fixed colour scale: an empty pad is dark, a full one bright
    gif.seek(0)
    first = np.asarray(gif.convert("RGB")).astype(int)
    gif.seek(gif.n_frames - 1)
    last = np.asarray(gif.convert("RGB")).astype(int)
    x0, y0 = 2 * (evaluate.GIF_VIEW + 8) + 5, 26 + 16 + 5
    assert last[y0, x0].sum() > first[y0, x0].sum() + 150


def test_without_ensembling_the_newest_chunk_runs_open_loop():
    policy = evaluate.Policy(ChunkModel(6), _identity_normalizer(), 4, torch.device("cpu"))
    got = [policy.act(_obs())[0] for _ in range(10)]
    assert got == [0, 1, 2, 3, 100, 101, 102, 103, 200, 201]


def test_observing_keeps_the_history_and_the_next_act_queries_afresh():
    """Steps another controller drove (`observe`) still enter the tactile history, exactly as `act` would
    have taken them, and drop the chunks planned before them: the first `act` after them queries the
    model, and from there queries come every `replan` steps again (replan 4: at steps 3 and 7)."""
    def obs(t: int) -> dict:
        return _obs() | {"tactile": np.full((2, 7, 4), t, np.float32)}

    driven = evaluate.Policy(ChunkModel(6, history=3), _identity_normalizer(), 4, torch.device("cpu"))
    acting = evaluate.Policy(ChunkModel(6, history=3), _identity_normalizer(), 4, torch.device("cpu"))
    for t in range(3):
        driven.observe(obs(t)) if t else driven.act(obs(t))
        acting.act(obs(t))
        assert [h[0, 0, 0] for h in driven.history] == [h[0, 0, 0] for h in acting.history]
    assert driven.chunks == deque() and driven.model.queries == 1
    got = [driven.act(obs(t))[0] for t in range(3, 9)]
    assert driven.model.queries == 3 and got == [100, 101, 102, 103, 200, 201]
    assert [h[0, 0, 0] for h in driven.history] == [6, 7, 8]


def test_fixed_noise_repeats_the_draw_and_fresh_noise_does_not(dataset, tmp_path):
    ck = tmp_path / "run"
    train.train(dataset, ck, smoke_cfg("train.steps=2"), progress=False)
    chunks = {}
    for noise in ("fixed", "fresh"):
        policy = evaluate.Policy.from_checkpoint(ck / "last.pt", torch.device("cpu"), replan=1)
        policy.noise = noise
        policy.reset(seed=5)
        obs = _obs() | {"images": np.zeros((2, 3, 32, 32), np.uint8), "instruction": "do the peg task"}
        policy.act(obs)
        policy.act(obs)  # replan 1: a second query on the same observation
        chunks[noise] = [c for _, c in policy.chunks]  # both chunks, [H, A] each
    a, b = chunks["fixed"]
    assert np.array_equal(a, b)  # same observation, same noise: the same chunk
    a, b = chunks["fresh"]
    assert not np.allclose(a, b)


def test_policy_refuses_bad_settings():
    model = ChunkModel(6)
    for kw, match in (({"replan": 0}, "replan 0"), ({"replan": 7}, "replan 7"), ({"ensemble": -11.0}, "ensemble"),
                      ({"ensemble": float("nan")}, "ensemble"), ({"noise": "sometimes"}, "noise"),
                      ({"ensemble_dims": "grip"}, "ensemble_dims"), ({"arm_window": -1}, "arm_window"),
                      ({"arm_window": 2.5}, "arm_window")):
        args = {"replan": 1} | kw
        with pytest.raises(UserError, match=match):
            evaluate.Policy(model, _identity_normalizer(), args.pop("replan"), torch.device("cpu"), **args)


@pytest.mark.parametrize("action_norm", ["dim", "step"])
def test_heldout_action_errors_are_raw_units_of_the_executed_steps(dataset, tmp_path, monkeypatch, action_norm):
    """A model that returns the demonstration's chunk has no error; one whose executed steps are
    off by a known raw amount on one dim reports exactly that amount on that dim, per task."""
    cfg = smoke_cfg("train.steps=2", "model.delta_actions=true", f"model.action_norm={action_norm}")
    train.train(dataset, tmp_path / "r", cfg, progress=False)
    model, cfg, ck = foretac.load_checkpoint(tmp_path / "r" / "last.pt")
    norm = data.Normalizer.from_state_dict(ck["normalizer"])
    files = ck["extra"]["val_files"]
    shift = np.zeros(7, np.float32)
    shift[6] = 0.01  # gripper command units

    def fake(batch, generator=None):
        raw = norm.unnormalize_actions(batch["actions"].numpy())  # [B, H, A]
        raw[:, :3] += shift  # the first 3 steps are off, the rest exact
        return torch.from_numpy(norm.normalize_actions(raw).astype(np.float32))

    monkeypatch.setattr(model, "sample_actions", lambda batch, generator=None: batch["actions"].float())
    ds = evaluate.heldout_dataset(model, norm, files)
    exact = evaluate.heldout_action_errors(model, ds, torch.device("cpu"), steps=3)
    assert set(exact) == {ep.split("_")[0] for ep in map(lambda f: Path(f).name, files)}
    assert all(np.allclose(e["rmse"], 0, atol=1e-5) and e["actions"] > 0 for e in exact.values())
    monkeypatch.setattr(model, "sample_actions", fake)
    off = evaluate.heldout_action_errors(model, ds, torch.device("cpu"), steps=3)
    for e in off.values():  # the clip at 1.5 can only shorten the shift of an outlier
        assert np.allclose(e["median_abs"][:6], 0, atol=1e-5) and abs(e["median_abs"][6] - 0.01) < 1e-4
    six = evaluate.heldout_action_errors(model, ds, torch.device("cpu"), steps=6)
    ds.close()
    for t, e in six.items():  # half of the executed steps are off: the RMS is 1/sqrt(2) of the one above
        assert abs(e["rmse"][6] - off[t]["rmse"][6] / np.sqrt(2)) < 1e-3
