"""Tests of the command line (cli.py), run in-process through `cli.main`: train on synthetic episodes
(synthetic.py), eval in the simulator (slow), and user mistakes: one sentence on stderr, exit status
2, nothing written. One case runs in a fresh interpreter to see what a user sees.

Run: python -m pytest -q tests/test_cli.py   (add -m "not slow" for the fast loop)
"""
from __future__ import annotations

import contextlib
import hashlib
import io
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import cli
import foretac
import synthetic
from common import TASKS

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.yaml"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return synthetic.make_dataset(tmp_path_factory.mktemp("data") / "demos", episodes_per_task=2, steps=30)


@pytest.fixture(scope="module")
def trained(dataset, tmp_path_factory) -> tuple[Path, str]:
    """`cli.py train` for 6 steps of the smoke model -> (run folder, its stdout)."""
    run = tmp_path_factory.mktemp("train") / "run"
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        rc = cli.main(["train", "--data", str(dataset), "--out", str(run), "--config", str(SMOKE), "--steps", "6",
                       "--no-progress"])
    assert rc == 0
    return run, stdout.getvalue()


def test_train_writes_checkpoint_log_and_summary(trained):
    run, stdout = trained
    assert stdout.splitlines()[-1].startswith("trained foretac to step 6/6 ")
    assert (run / "last.pt").is_file()
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert log[-1]["step"] == 6 and {"loss", "action_loss", "forecast_loss", "samples_per_s"} <= set(log[-1]) | set(log[-2])
    summary = json.loads((run / "summary.json").read_text())
    assert summary["step"] == 6 and summary["variant"] == "foretac" and summary["last"] == str(run / "last.pt")


@pytest.mark.slow
def test_eval_trace_holds_the_executed_episode(trained, tmp_path):
    """`eval --trace`: one .npz per episode whose executed actions, replayed open loop from the same seed in a
    fresh cell, give back the recorded states and pad readings step for step, with the episode's outcome."""
    import sim

    run, _ = trained
    out, traces = tmp_path / "eval", tmp_path / "traces"
    assert cli.main(["eval", "--ckpt", str(run / "last.pt"), "--tasks", "peg", "--trials", "1", "--out", str(out),
                     "--trace", str(traces), "--sim-set", "max_steps={peg: 25}", "--workers", "1",
                     "--no-progress"]) == 0
    rec = json.loads((out / "episodes.jsonl").read_text())
    tr = np.load(traces / f"peg_{rec['seed']}.npz")
    T = rec["steps"]
    assert tr["actions"].shape == (T, 7) and tr["state"].shape[0] == T + 1 and tr["tactile"].shape == (T + 1, 2, 7, 4)
    assert bool(tr["success"]) == rec["success"] and str(tr["failure"]) == (rec["info"].get("failure") or "")
    assert json.loads(str(tr["hidden"])) == rec["hidden"]
    m = foretac.load_checkpoint(run / "last.pt")[1].model
    env = sim.Env("peg", image_size=m.image_size, config=sim.config_from({"max_steps": {"peg": 25}}))
    try:
        obs, _ = env.reset(seed=rec["seed"])
        states, pads = [obs["state"]], [obs["tactile"]]
        for a in tr["actions"]:
            obs, *_ = env.step(a)
            states.append(obs["state"])
            pads.append(obs["tactile"])
    finally:
        env.close()
    assert np.allclose(np.stack(states), tr["state"], atol=1e-5) and np.allclose(np.stack(pads), tr["tactile"], atol=1e-5)


@pytest.mark.slow
def test_eval_prints_the_table_and_writes_json_jsonl_and_gifs(trained, tmp_path, capsys):
    run, _ = trained
    out = tmp_path / "eval"
    assert cli.main(["eval", "--ckpt", str(run / "last.pt"), "--tasks", "peg", "--trials", "1", "--out", str(out),
                     "--record", str(tmp_path / "gifs"), "--no-progress"]) == 0
    res = json.loads((out / "results.json").read_text())
    assert set(res["tasks"]) == {"peg"} and res["average"]["trials"] == 1
    lo, hi = res["average"]["ci95"]
    assert 0 <= lo <= res["average"]["rate"] <= hi <= 1
    lines = (out / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == 1 and json.loads(lines[0])["seed"] >= 1_000_000
    assert len(list((tmp_path / "gifs").glob("*.gif"))) == 1
    printed = capsys.readouterr().out
    assert printed.splitlines()[0].split() == ["variant", "condition", "peg", "average"]
    assert "forecast MAE on rollouts" in printed and f"results: {out}/results.json" in printed


@pytest.mark.slow
def test_eval_sim_set_is_recorded_and_a_resume_with_another_cell_is_refused(trained, tmp_path, capsys):
    run, _ = trained
    out = tmp_path / "eval"
    args = ["eval", "--ckpt", str(run / "last.pt"), "--tasks", "peg", "--trials", "1", "--out", str(out), "--no-progress"]
    assert cli.main(args + ["--sim-set", "peg_depth=0.01"]) == 0
    assert json.loads((out / "episodes.jsonl").read_text().splitlines()[0])["sim"] == {"peg_depth": 0.01}
    capsys.readouterr()
    assert cli.main(args + ["--sim-set", "peg_depth=0.012"]) == 2
    assert "sim={'peg_depth': 0.01}" in capsys.readouterr().err
    assert len((out / "episodes.jsonl").read_text().splitlines()) == 1


@pytest.mark.slow
def test_collect_with_a_policy_records_its_steps_and_resumes_only_with_the_same(trained, tmp_path, capsys):
    """`collect --policy` through the CLI, on the simulator, with a checkpoint of 6 training steps: its bursts
    lead the teacher to fail every peg attempt, and the refusal says so; each attempt records how many steps
    the policy drove, meta.json the checkpoint's sha256 and the share, and a resume with another share is
    refused."""
    run, _ = trained
    ckpt, out = run / "last.pt", tmp_path / "onpolicy"
    args = ["collect", "--tasks", "peg", "--episodes", "1", "--image-size", "32", "--workers", "1", "--no-progress",
            "--policy", str(ckpt), "--out", str(out)]
    assert cli.main(args + ["--policy-share", "0.2"]) == 2
    assert "with the policy driving 20% of the steps succeeded in only 0 of 3" in capsys.readouterr().err
    meta = json.loads((out / "meta.json").read_text())
    assert meta["settings"]["policy"] == {"sha256": hashlib.sha256(ckpt.read_bytes()).hexdigest(), "share": 0.2}
    attempts = [json.loads(line) for line in (out / "attempts.jsonl").read_text().splitlines()]
    assert len(attempts) == 3 and all(0 < a["policy_steps"] < a["steps"] for a in attempts)
    import tasks  # each failed attempt says why, in the task's own words
    assert all(a["failure"] in tasks.PegTask.FAILURES for a in attempts) and sum(meta["tasks"]["peg"]["failures"].values()) == 3
    assert cli.main(args + ["--policy-share", "0.3"]) == 2
    assert "policy=" in capsys.readouterr().err


def test_user_errors_exit_2_with_one_sentence(dataset, trained, tmp_path, capsys):
    run, _ = trained
    ckpt = str(run / "last.pt")
    cases = [  # (arguments, a word the sentence must contain)
        (["train", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "o"), "--config", str(SMOKE)], "does not exist"),
        (["train", "--data", str(dataset), "--out", str(tmp_path / "o"), "--config", str(SMOKE), "--set", "train.stepz=3"],
         "train.stepz"),
        (["train", "--data", str(dataset), "--out", str(tmp_path / "o"), "--config", str(SMOKE), "--set", "model.widht=3"],
         "model.widht"),
        (["train", "--data", str(dataset), "--out", str(tmp_path / "o")], "image_size=32"),  # 64x64 config, 32x32 data
        (["train", "--data", str(dataset), "--out", str(tmp_path / "o"), "--config", str(tmp_path / "no.yaml")], "no.yaml"),
        (["train", "--data", str(dataset), "--out", str(run), "--config", str(SMOKE), "--steps", "6"], "already holds a run"),
        (["eval", "--ckpt", str(tmp_path / "none.pt")], "none.pt"),
        (["eval", "--ckpt", str(tmp_path / "none.pt"), "--tasks", "juggle"], "juggle"),
        (["eval", "--ckpt", ckpt, "--tasks", "juggle"], "juggle"),
        (["eval", "--ckpt", ckpt, "--condition", "foggy"], "foggy"),
        (["eval", "--ckpt", ckpt, "--seed", "1000", "--tasks", "peg", "--out", str(tmp_path / "o")], "--seed"),
        (["collect", "--tasks", "juggle", "--episodes", "1", "--out", str(tmp_path / "o")], "juggle"),
        (["bench", "--preset", "quick", "--variants", "foretac,gpt", "--out", str(tmp_path / "o")], "gpt"),
        (["bench", "--preset", "quick", "--train-seeds", "0", "--out", str(tmp_path / "o")], "--train-seeds"),
        (["experts", "--modes", "oracle,psychic"], "psychic"),
        (["demo", "--steps", "6000", "--out", str(tmp_path / "o")], "--from-scratch"),
        (["demo", "--from-scratch", "--steps", "0", "--out", str(tmp_path / "o")], "--steps must be a positive"),
        (["experts", "--sim-set", "pose_sclae=0"], "pose_sclae"),
        (["collect", "--tasks", "peg", "--episodes", "1", "--expert", "psychic", "--out", str(tmp_path / "o")], "psychic"),
        (["eval", "--ckpt", ckpt, "--tasks", "peg", "--trials", "0", "--out", str(tmp_path / "o")], "--trials"),
        (["eval", "--ckpt", ckpt, "--tasks", "peg", "--replan", "0", "--out", str(tmp_path / "o")], "replan 0"),
        (["eval", "--ckpt", ckpt, "--tasks", "peg", "--ensemble", "20", "--out", str(tmp_path / "o")], "ensemble"),
        (["eval", "--ckpt", ckpt, "--tasks", "peg", "--workers", "0", "--out", str(tmp_path / "o")], "--workers"),
        (["train", "--data", str(dataset), "--out", str(tmp_path / "o"), "--config", str(SMOKE), "--set", "model.n_cams=3"],
         "n_cams=2"),
        (["train", "--data", str(dataset), "--out", str(tmp_path / "o"), "--config", str(SMOKE), "--set", "model.state_dim=8"],
         "state_dim=7"),
        (["train", "--data", str(dataset), "--out", str(tmp_path / "o"), "--config", str(SMOKE), "--set", "train.lr=-1"],
         "lr -1.0"),
        (["train", "--data", str(dataset), "--out", str(tmp_path / "o"), "--config", str(SMOKE), "--set", "train.lr=.nan"],
         "lr nan"),
        (["train", "--data", str(dataset), "--out", "/proc/foretac_run", "--config", str(SMOKE), "--steps", "2"],
         "/proc/foretac_run"),
        (["collect", "--tasks", "peg", "--episodes", "1", "--out", "/proc/foretac_demos"], "/proc/foretac_demos"),
        (["eval", "--ckpt", ckpt, "--tasks", "peg", "--trials", "1", "--out", "/proc/foretac_eval"], "/proc/foretac_eval"),
        (["collect", "--tasks", "peg", "--episodes", "1", "--image-size", "100000", "--out", str(tmp_path / "o")],
         "--image-size"),
        (["collect", "--tasks", "peg", "--episodes", "1", "--sim-set", "peg_clearance=-1", "--out", str(tmp_path / "o")],
         "peg_clearance"),
        (["experts", "--sim-set", "chip_break_ratio=[0.5,2]"], "chip_break_ratio"),
        (["eval", "--ckpt", ckpt, "--tasks", "peg", "--sim-set", "peg_dept=0.01", "--out", str(tmp_path / "o")],
         "peg_dept"),
        (["eval", "--ckpt", ckpt, "--tasks", "peg", "--sim-set", "peg_depth=-1", "--out", str(tmp_path / "o")],
         "peg_depth"),
        (["eval", "--ckpt", ckpt, "--env", "real", "--sim-set", "pose_scale=0", "--out", str(tmp_path / "o")],
         "--sim-set"),
        # numbers out of range: zero, negative, NaN, huge; each refused before anything is written
        (["train", "--data", str(dataset), "--out", str(tmp_path / "o"), "--config", str(SMOKE), "--stop-at", "0"],
         "--stop-at"),
        (["train", "--data", str(dataset), "--out", str(tmp_path / "o"), "--config", str(SMOKE), "--tasks", "cap,door"],
         "'door'"),
        (["train", "--data", str(dataset), "--out", str(tmp_path / "o"), "--config", str(SMOKE), "--tasks", " , "],
         "names no task"),
        (["train", "--data", str(dataset), "--out", str(tmp_path / "o"), "--config", str(SMOKE), "--tasks", "cap,cap"],
         "each task once"),
        (["train", "--data", str(dataset), "--out", str(tmp_path / "o"), "--config", str(SMOKE), "--tasks", "no"],
         "'no'"),  # a YAML word like no/on stays a task name, not a boolean
        *[(["train", "--data", str(dataset), "--out", str(tmp_path / "o"), "--config", str(SMOKE), "--set", kv], word)
          for kv, word in [("model.width=0", "width 0"), ("model.n_heads=0", "n_heads 0"),
                           ("model.patch_size=0", "patch_size 0"), ("model.expert_layers=0", "expert_layers 0"),
                           ("model.width=1000000000", "width 1000000000"), ("model.flow_steps=1000000000", "flow_steps"),
                           ("model.forecast_loss_weight=.nan", "forecast_loss_weight nan"),
                           ("model.lora_alpha=.nan", "lora_alpha nan"), ("train.seed=-1", "seed -1"),
                           ("train.batch_size=1000000000", "batch_size"), ("train.weight_decay=1e9", "weight_decay"),
                           ("eval.trials=0", "trials 0"), ("eval.seed=-1", "seed -1")]],
        (["eval", "--ckpt", ckpt, "--tasks", "peg", "--trials", "1000000000", "--out", str(tmp_path / "o")], "--trials"),
        (["eval", "--ckpt", ckpt, "--tasks", "peg", "--trials", "1", "--seed", "-1", "--out", str(tmp_path / "o")],
         "--seed"),
        (["eval", "--ckpt", ckpt, "--tasks", "peg", "--trials", "1", "--record", "/proc/foretac_gifs",
          "--out", str(tmp_path / "o")], "--record"),
        (["eval", "--ckpt", ckpt, "--tasks", "peg", "--trials", "1", "--trace", str(SMOKE),
          "--out", str(tmp_path / "o")], "--trace"),
        (["collect", "--tasks", "peg", "--episodes", "1", "--workers", "1000000000", "--out", str(tmp_path / "o")],
         "--workers"),
        (["collect", "--tasks", "peg", "--episodes", "1", "--seed", "1000", "--out", str(tmp_path / "o")], "--seed"),
        (["collect", "--tasks", "peg", "--episodes", "1000000000", "--out", str(tmp_path / "o")], "too many"),
        (["collect", "--tasks", "peg", "--episodes", "1", "--policy", str(tmp_path / "none.pt"), "--out", str(tmp_path / "o")],
         "none.pt"),
        (["collect", "--tasks", "peg", "--episodes", "1", "--policy", ckpt, "--out", str(tmp_path / "o")], "32-px"),
        (["collect", "--tasks", "peg", "--episodes", "1", "--policy", ckpt, "--policy-share", "2", "--out",
          str(tmp_path / "o")], "--policy-share"),
        (["merge", "--data", f"{dataset},{tmp_path / 'missing'}", "--out", str(tmp_path / "o")], "missing"),
        (["merge", "--data", f"{dataset},{dataset}", "--out", str(tmp_path / "o")], "twice"),
        (["merge", "--data", f"{dataset},{dataset}", "--episodes", "3,x", "--out", str(tmp_path / "o")],
         "comma-separated whole numbers"),
        (["collect", "--tasks", "peg", "--episodes", "1", "--policy-share", "0.1", "--out", str(tmp_path / "o")],
         "--policy CKPT"),
        (["bench", "--preset", "quick", "--data", str(dataset), "--set", "train.steps=0", "--out", str(tmp_path / "o")],
         "steps 0"),
        (["bench", "--preset", "quick", "--data", str(dataset), "--set", "model.width=0", "--out", str(tmp_path / "o")],
         "width 0"),
        (["bench", "--preset", "quick", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "o")], "--data"),
        (["bench", "--preset", "paper", "--data", str(dataset), "--out", str(tmp_path / "o")], "image_size=32"),  # 64 vs 32
        (["experts", "--trials", "1", "--seed", "-1"], "--seed"),
        (["experts", "--trials", "1", "--out", "/proc/foretac_experts.json"], "/proc/foretac_experts.json"),
        (["speed", "--config", str(SMOKE), "--out", "/proc/foretac_speed.json"], "/proc/foretac_speed.json"),
        (["speed", "--config", str(SMOKE), "--out", str(tmp_path)], "is a folder"),
        (["select", "--run", str(tmp_path / "missing")], "is not a folder"),
        (["select", "--run", str(run)], "train.keep_every"),  # trained without snapshots
        (["select", "--run", str(run), "--steps", "10k"], "--steps"),
        (["select", "--run", str(run), "--trials", "0"], "--trials"),
        (["select", "--run", str(run), "--seed", "-1"], "--seed"),
        (["select", "--run", str(run), "--tasks", "juggle"], "juggle"),
    ]
    for args, word in cases:
        assert cli.main(args) == 2, args
        err = capsys.readouterr().err
        assert err.startswith("error: ") and err.count("\n") == 1 and word in err, (args, err)
    assert not (tmp_path / "o").exists()
    with pytest.raises(SystemExit) as exit_:  # argparse's own usage errors end with status 2 as well
        cli.main(["train", "--data", str(dataset)])
    assert exit_.value.code == 2 and "--out" in capsys.readouterr().err


@pytest.mark.slow
def test_bench_quick_preset_end_to_end_writes_every_report_file_and_resumes(tmp_path, capsys):
    """`bench --preset quick` through the CLI: collect, experts, the base vla, every variant (the headline
    pair with two seeds), evaluation, the report; a second call reuses everything; other settings are refused."""
    out = tmp_path / "bench"
    rpt = out / "report_paper"  # the report of the default protocol
    assert cli.main(["bench", "--preset", "quick", "--out", str(out), "--no-progress"]) == 0
    capsys.readouterr()
    rep = json.loads((rpt / "bench.json").read_text())
    from common import VARIANTS
    assert set(rep["runs"]) == {f"{v}/seed{k}" for v in VARIANTS for k in ((0, 1) if v in ("foretac", "vla") else (0,))}
    assert rep["protocol"] == "paper" and rep["base_vla"]["train"]["step"] == 4
    lora = rep["runs"]["foretac/seed0"]["config"]
    assert lora["model"]["lora_rank"] == 4 and lora["train"]["init"].endswith("base_vla/last.pt")
    assert rep["runs"]["act/seed0"]["config"]["train"]["init"] is None  # ACT trains from scratch
    # the on-policy round: a driver trained on the demonstrations drove some attempts of the second half,
    # and every run trained on the first demonstration a task plus the first on-policy one
    import collect
    import data
    driver, onpolicy = out / "runs" / "driver" / "last.pt", out / "data_onpolicy"
    assert rep["data"]["folder"] == str(out / "data_mixed") and rep["data"]["onpolicy"]["share"] == 0.05
    assert data.read_metadata(onpolicy)["settings"]["policy"]["sha256"] == hashlib.sha256(driver.read_bytes()).hexdigest()
    assert sum(json.loads(x).get("policy_steps", 0) for x in (onpolicy / "attempts.jsonl").read_text().splitlines()) > 0
    mixed = data.read_metadata(out / "data_mixed")["episodes"]
    assert sorted((e["task"], e["seed"] // (10 * collect.ATTEMPTS_PER_TASK)) for e in mixed) == \
        sorted((t, block) for t in TASKS for block in (0, 1))  # --seed 0: demonstrations, --seed 1: on-policy
    import foretac
    trained_on = {p.parent.name: foretac.read_checkpoint(p)["extra"]["data"] for p in (out / "runs").rglob("last.pt")}
    assert trained_on.pop("driver") == str(out / "data") and "base_vla" in trained_on
    assert set(trained_on.values()) == {str(out / "data_mixed")}
    assert rep["data"]["onpolicy"]["driver"]["train"]["step"] == 4 and not rep["data"]["onpolicy"]["reused"]
    assert set(rep["runs"]["gate/seed0"]["eval"]) == {"normal", "low_light", "clutter"}
    assert set(rep["runs"]["foretac/seed1"]["eval"]) == {"normal"}
    for name in ("table1.md", "table2.md", "robustness.md", "failures.md"):
        text = (rpt / name).read_text()
        assert text.startswith("# ") and "| peg | chip | cap | wipe |" in text, name
    thirds = (rpt / "failures.md").read_text().split("Successes in the low, middle and high third")[1]
    row = next(line for line in thirds.splitlines() if line.startswith("| `foretac` |"))
    cells = [c.split(" · ") for c in row.strip("| ").split(" | ")[1:]]
    assert len(cells) == 4 and all(len(c) == 3 for c in cells)
    assert sum(int(x.split("/")[1]) for c in cells for x in c if x != "–") == 2 * 4  # 2 seeds x 4 tasks x 1 trial
    t1 = (rpt / "table1.md").read_text()
    assert "(20/20)" in t1 and "`act`" in t1 and "scripted `tactile` teacher" in t1  # paper beside ours, experts
    assert "collected with a `foretac` driver (seed 0) taking 5% of the steps" in t1
    assert "`concat`" in (rpt / "table2.md").read_text() and "`act`" not in (rpt / "table2.md").read_text()
    fm = json.loads((rpt / "forecast_mae.json").read_text())
    assert fm["paper_heldout_mae"] == 6.48e-3 and "foretac/seed0" in fm["runs"] and fm["figure"]["episode"]
    for png in ("robustness.png", "forecast.png"):
        assert (rpt / png).read_bytes()[:4] == b"\x89PNG"
    stamps = {p: p.stat().st_mtime_ns for p in out.rglob("*.pt")}
    episodes = {p: p.read_text() for p in out.rglob("*.jsonl")}  # evaluations' episodes, collections' attempts
    merged = (out / "data_mixed" / "meta.json").read_text()
    assert cli.main(["bench", "--preset", "quick", "--out", str(out), "--no-progress"]) == 0  # resume: nothing redone
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*.pt")} == stamps
    assert {p: p.read_text() for p in out.rglob("*.jsonl")} == episodes
    assert (out / "data_mixed" / "meta.json").read_text() == merged
    again = json.loads((rpt / "bench.json").read_text())
    assert again["data"]["onpolicy"]["reused"] and again["wall_s"] == rep["wall_s"]  # the times of the call that ran
    capsys.readouterr()
    assert cli.main(["bench", "--preset", "quick", "--out", str(out), "--set", "train.lr=1e-3", "--no-progress"]) == 2
    assert "other settings" in capsys.readouterr().err
    # the other protocol into the same folder: the same data and driver, its own runs and report
    report, state = (rpt / "bench.json").read_text(), (out / "runs" / "paper" / "bench.json").read_text()
    assert cli.main(["bench", "--preset", "quick", "--protocol", "scratch", "--variants", "film", "--out", str(out),
                     "--no-progress"]) == 0
    scratch = json.loads((out / "report_scratch" / "bench.json").read_text())
    assert scratch["protocol"] == "scratch" and set(scratch["runs"]) == {"film/seed0"}
    assert scratch["runs"]["film/seed0"]["config"]["train"]["init"] is None
    assert scratch["data"]["folder"] == str(out / "data_mixed") and scratch["data"]["onpolicy"]["reused"]
    assert all(scratch["wall_s"][k] == rep["wall_s"][k] > 0 for k in ("collect", "onpolicy", "experts"))  # shared stages
    assert (rpt / "bench.json").read_text() == report and (out / "runs" / "paper" / "bench.json").read_text() == state
    assert json.loads((out / "runs" / "scratch" / "bench.json").read_text()) == scratch
    # a merged folder whose sources are not those the round has now is refused, not trained on
    meta = json.loads((out / "data_mixed" / "meta.json").read_text())
    meta["settings"]["merged"][1]["settings"]["policy"]["sha256"] = "0" * 64
    (out / "data_mixed" / "meta.json").write_text(json.dumps(meta))
    assert cli.main(["bench", "--preset", "quick", "--out", str(out), "--no-progress"]) == 2
    assert "was merged from other data" in capsys.readouterr().err


def test_export_keeps_what_a_rollout_needs_and_drops_the_rest(trained, tmp_path, capsys):
    import foretac
    import torch

    run, _ = trained
    out = tmp_path / "ship" / "foretac.pt"
    out.parent.mkdir()
    assert cli.main(["export", "--ckpt", str(run / "last.pt"), "--out", str(out)]) == 0
    assert "exported foretac (step 6)" in capsys.readouterr().out
    src, ck = foretac.read_checkpoint(run / "last.pt"), foretac.read_checkpoint(out)
    assert ck["optimizer"] is None and "train_model" not in ck and "train_files" not in ck["extra"]
    assert ck["extra"]["data_seeds"] == src["extra"]["data_seeds"] and ck["config"] == src["config"]
    assert all(torch.equal(ck["model"][k], v) for k, v in src["model"].items())
    assert out.stat().st_size < (run / "last.pt").stat().st_size
    model, cfg, _ = foretac.load_checkpoint(out)
    assert cfg.model.variant == "foretac"
    assert cli.main(["export", "--ckpt", str(run / "last.pt"), "--out", str(tmp_path / "raw.pt"), "--raw"]) == 2
    assert "without train.ema_decay" in capsys.readouterr().err and not (tmp_path / "raw.pt").exists()


def test_corrupted_episode_is_named(dataset, tmp_path, capsys):
    broken = tmp_path / "broken"
    shutil.copytree(dataset, broken, ignore=shutil.ignore_patterns(".cache"))
    victim = sorted(broken.glob("*.npz"))[1]
    victim.write_bytes(victim.read_bytes()[: 200])
    assert cli.main(["train", "--data", str(broken), "--out", str(tmp_path / "o"), "--config", str(SMOKE)]) == 2
    assert victim.name in capsys.readouterr().err
    assert not (tmp_path / "o" / "last.pt").exists()


def test_a_user_error_in_a_fresh_interpreter_is_one_line_without_banner(tmp_path):
    """What a user sees: no traceback, no pybullet build banner, one sentence, status 2."""
    r = subprocess.run([sys.executable, str(ROOT / "cli.py"), "eval", "--ckpt", str(tmp_path / "none.pt"),
                        "--tasks", ",".join(TASKS)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr[-2000:]
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "none.pt" in lines[0], r.stderr
    assert "pybullet" not in r.stdout + r.stderr and not r.stdout
