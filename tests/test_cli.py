"""End-to-end smoke test through the command line: collect (1 oracle episode per task, 32×32 images)
-> train (a few steps of the smoke model) -> eval (1 trial per task), checking the files and JSON.

Run: python -m pytest -q tests/test_cli.py
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.yaml"
sys.path.insert(0, str(ROOT))


def run(*args: str, timeout: int = 400) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "cli.py"), *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def pipeline_run(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("e2e")
    r = run("collect", "--tasks", "all", "--episodes", "1", "--out", str(tmp / "data"), "--workers", "2",
            "--image-size", "32", "--no-progress")
    assert r.returncode == 0, r.stderr[-3000:]
    r = run("train", "--data", str(tmp / "data"), "--out", str(tmp / "run"), "--config", str(SMOKE),
            "--steps", "6", "--no-progress")
    assert r.returncode == 0, r.stderr[-3000:]
    r = run("eval", "--ckpt", str(tmp / "run" / "last.pt"), "--tasks", "all", "--trials", "1", "--out",
            str(tmp / "eval"), "--record", str(tmp / "gifs"), "--no-progress")
    assert r.returncode == 0, r.stderr[-3000:]
    (tmp / "eval_stdout.txt").write_text(r.stdout)
    return tmp


def test_collect_writes_whole_episodes_and_metadata(pipeline_run):
    meta = json.loads((pipeline_run / "data" / "meta.json").read_text())
    assert meta["finished"] and meta["fps"] == 60 and meta["image_size"] == 32
    assert sorted(e["task"] for e in meta["episodes"]) == ["cap", "chip", "peg", "wipe"]
    files = sorted(p.name for p in (pipeline_run / "data").glob("*.npz"))
    assert files == sorted(e["file"] for e in meta["episodes"])
    assert not list((pipeline_run / "data").glob("*.tmp"))


def test_collect_rerun_resumes_without_redoing(pipeline_run):
    before = {p.name: p.stat().st_mtime_ns for p in (pipeline_run / "data").glob("*.npz")}
    r = run("collect", "--tasks", "all", "--episodes", "1", "--out", str(pipeline_run / "data"), "--workers", "2",
            "--image-size", "32", "--no-progress")
    assert r.returncode == 0, r.stderr[-2000:]
    assert {p.name: p.stat().st_mtime_ns for p in (pipeline_run / "data").glob("*.npz")} == before


def test_train_writes_checkpoint_log_and_summary(pipeline_run):
    run_dir = pipeline_run / "run"
    assert (run_dir / "last.pt").is_file()
    log = [json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines()]
    assert log[-1]["step"] == 6 and {"loss", "action_loss", "forecast_loss", "samples_per_s"} <= set(log[-1]) | set(log[-2])
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["step"] == 6 and summary["variant"] == "foretac"


def test_eval_writes_table_json_jsonl_and_gifs(pipeline_run):
    res = json.loads((pipeline_run / "eval" / "results.json").read_text())
    assert set(res["tasks"]) == {"peg", "chip", "cap", "wipe"}
    assert res["average"]["trials"] == 4 and 0 <= res["average"]["rate"] <= 1
    lo, hi = res["average"]["ci95"]
    assert 0 <= lo <= res["average"]["rate"] <= hi <= 1
    lines = (pipeline_run / "eval" / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == 4 and all(json.loads(x)["seed"] >= 1_000_000 for x in lines)
    assert len(list((pipeline_run / "gifs").glob("*.gif"))) == 4
    out = (pipeline_run / "eval_stdout.txt").read_text()
    assert "average" in out and "forecast MAE" in out


def test_bad_input_exits_2_with_one_sentence(pipeline_run, tmp_path):
    cases = [
        ("train", "--data", str(tmp_path / "nothing"), "--out", str(tmp_path / "o")),
        ("train", "--data", str(pipeline_run / "data"), "--out", str(tmp_path / "o"), "--set", "train.stepz=3"),
        ("train", "--data", str(pipeline_run / "data"), "--out", str(tmp_path / "o")),  # 64x64 config on 32x32 data
        ("eval", "--ckpt", str(pipeline_run / "run" / "last.pt"), "--tasks", "juggle"),
        ("eval", "--ckpt", str(pipeline_run / "run" / "last.pt"), "--condition", "foggy"),
        ("collect", "--tasks", "juggle", "--episodes", "1", "--out", str(tmp_path / "c")),
        ("train", "--data", str(pipeline_run / "data"), "--out", str(tmp_path / "o"), "--config", str(tmp_path / "no.yaml")),
    ]
    for args in cases:
        r = run(*args, timeout=120)
        assert r.returncode == 2, (args, r.stderr[-1500:])
        lines = [x for x in r.stderr.splitlines() if x.strip()]
        assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in r.stderr, (args, r.stderr)
    assert not (tmp_path / "o").exists()


def test_demo_runs_every_stage_with_its_sim_settings(tmp_path):
    """pipeline.demo on a tiny setting: the demo's sim settings reach collection and evaluation."""
    import pipeline

    settings = {"tasks": ("peg",), "episodes": 1, "steps": 2, "trials": 1,
                "overrides": ["model.width=32", "model.expert_width=32", "model.n_heads=2", "train.batch_size=4",
                              "train.warmup_steps=1", "train.val_every=2", "train.ckpt_every=2"]}
    res = pipeline.demo(tmp_path, device="cpu", settings=settings, progress=False)
    meta = json.loads((tmp_path / "data" / "meta.json").read_text())
    assert meta["sim_config"]["pose_scale"] == pipeline.DEMO["sim"]["pose_scale"]
    assert res["tasks"]["peg"]["trials"] == 1
    ck = torch.load(tmp_path / "foretac" / "last.pt", weights_only=True)
    assert json.loads(ck["extra"]["sim_config"])["pose_scale"] == pipeline.DEMO["sim"]["pose_scale"]
