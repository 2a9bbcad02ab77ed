"""Tests of the simulated cell (sim.py) and its tasks (tasks.py): kinematics, tactile pads, determinism,
tasks and their scripted controllers, bad input.

Run: `.venv/bin/python -m pytest tests/test_sim.py -q` (about 15 s on 2 cores; images only where checked);
`-m "not slow"` skips the whole-episode sweeps over every task.
"""
from __future__ import annotations

import dataclasses
import math
import pickle
from pathlib import Path

import numpy as np
import pybullet as pb
import pytest

import kinematics
import sim
import tasks
from common import TASKS, UserError


def hold_action(env: sim.Env) -> np.ndarray:
    """The action that keeps the current targets: the 'do nothing' policy."""
    return np.append(env.q_target, env.grip_cmd)


def run(env: sim.Env, policy, seed: int) -> dict:
    return sim.run_episode(env, policy, seed)


# -- kinematics -------------------------------------------------------------------------------
def test_tool0_matches_ur_dh_kinematics():
    """tool0 of the built arm sits where the UR DH chain puts it, at q = 0 and at random joint angles."""
    env = sim.Env("peg", render=False)
    env.reset(seed=0)
    cid, robot = env.cid, env.robot
    # UR5e/UR7e at q = 0: tool0 at (a2 + a3, -(d4 + d6), d1 - d5), tool z along -y of the base
    expected0 = np.array([-0.425 - 0.3922, -(0.1333 + 0.0996), 0.1625 - 0.0997])
    rng = np.random.default_rng(0)
    for q in [np.zeros(6)] + [rng.uniform(-math.pi, math.pi, 6) for _ in range(5)]:
        for j, qi in zip(env.arm_joints, q):
            pb.resetJointState(robot, j, qi, physicsClientId=cid)
        st = pb.getLinkState(robot, env.tool0, computeForwardKinematics=True, physicsClientId=cid)
        T = kinematics.dh_frames(q)[-1]
        np.testing.assert_allclose(st[4], T[:3, 3], atol=1e-6)
        np.testing.assert_allclose(np.array(pb.getMatrixFromQuaternion(st[5])).reshape(3, 3), T[:3, :3], atol=1e-6)
        if not q.any():
            np.testing.assert_allclose(T[:3, 3], expected0, atol=1e-9)
    env.close()


def test_batched_tcp_pose_matches_dh_frames_and_rotvec_inverts_rotmat():
    rng = np.random.default_rng(5)
    q = rng.uniform(-math.pi, math.pi, (3, 4, 6))  # any leading axes
    p, R = kinematics.tcp_pose(q)
    assert p.shape == (3, 4, 3) and R.shape == (3, 4, 3, 3)
    for i, j in np.ndindex(3, 4):
        T = kinematics.dh_frames(q[i, j])[-1]
        np.testing.assert_allclose(R[i, j], T[:3, :3], atol=1e-12)
        np.testing.assert_allclose(p[i, j], T[:3, 3] + kinematics.TCP_OFFSET * T[:3, 2], atol=1e-12)
    v = rng.normal(size=(500, 3))
    v *= (rng.uniform(0, math.pi, 500) / np.linalg.norm(v, axis=1))[:, None]  # angles in [0, π)
    np.testing.assert_allclose(kinematics.rotvec(kinematics.rotmat(v)), v, atol=1e-8)
    # about an axis by θ: the vector is axis · θ, also just below π where the axis comes from R's
    # symmetric part (with w's sign); at π itself ±axis · π are the same rotation
    for axis in [(0, 0, 1), (0, 1, -1), (1, -2, 3), (-1, 2, -3), (-3, 0.5, 0)]:
        k = np.array(axis, float) / np.linalg.norm(axis)
        for theta in (0.0, 1e-9, 0.7, math.pi - 1e-3, math.pi - 2e-6, math.pi - 1e-7):
            np.testing.assert_allclose(kinematics.rotvec(kinematics.rotmat(k * theta)), k * theta, atol=1e-8)
        R1 = kinematics.rotmat(k * math.pi)
        np.testing.assert_allclose(kinematics.rotmat(kinematics.rotvec(R1)), R1, atol=1e-9)
        np.testing.assert_allclose(np.abs(kinematics.rotvec(R1)), np.abs(k) * math.pi, atol=1e-8)


def test_ik_reaches_target_pose():
    q = kinematics.ur_ik(np.array([0.5, 0.05, 0.1]), kinematics.down_rotation(0.3), sim.HOME_Q, iters=100)
    T = kinematics.dh_frames(q)[-1]
    tcp = T[:3, 3] + T[:3, 2] * kinematics.TCP_OFFSET
    np.testing.assert_allclose(tcp, [0.5, 0.05, 0.1], atol=1e-5)
    np.testing.assert_allclose(T[:3, :3], kinematics.down_rotation(0.3), atol=1e-5)


# -- observations -----------------------------------------------------------------------------
def test_observation_layout_and_render_flag():
    env = sim.Env("chip", image_size=32, render=True)
    obs, info = env.reset(seed=3)
    assert obs["images"].shape == (2, 3, 32, 32) and obs["images"].dtype == np.uint8
    assert obs["images"].std() > 5  # a real picture, not a blank buffer
    assert obs["state"].shape == (7,) and obs["state"].dtype == np.float32
    assert obs["tactile"].shape == (2, 7, 4) and obs["tactile"].dtype == np.float32
    assert obs["instruction"] == env.instruction and isinstance(env.instruction, str)
    assert env.fps == 60 and env.max_steps <= 600 and info["success"] is False
    assert 0.0 <= obs["state"][6] <= 1.0
    env.close()
    env = sim.Env("chip", render=False)
    obs, _ = env.reset(seed=3)
    assert "images" not in obs
    env.close()


def test_low_light_darkens_images():
    imgs = {}
    for cond in ("normal", "low_light"):
        env = sim.Env("cap", condition=cond, image_size=32)
        imgs[cond] = env.reset(seed=1)[0]["images"].astype(float)
        env.close()
    assert imgs["low_light"].mean() < 0.5 * imgs["normal"].mean()


def test_clutter_adds_objects():
    counts = {}
    for cond in ("normal", "clutter"):
        env = sim.Env("wipe", condition=cond, render=False)
        env.reset(seed=2)
        counts[cond] = pb.getNumBodies(physicsClientId=env.cid)
        env.close()
    assert 4 <= counts["clutter"] - counts["normal"] <= 7


@pytest.mark.parametrize("task", TASKS)
def test_clutter_is_in_the_workspace_but_never_touches_a_task_object(task):
    """Over 40 seeds: every distractor is at least 1 cm from every task object and the robot, yet the
    nearest lies within 15 cm of a task object (in the workspace, not at the table's edge)."""
    env = sim.Env(task, condition="clutter", render=False)
    nearest = []
    try:
        for seed in range(40):
            env.reset(seed=seed)
            others = [b for b in range(pb.getNumBodies(physicsClientId=env.cid))
                      if pb.getBodyUniqueId(b, physicsClientId=env.cid) not in env.clutter]
            task_bodies = [b for b in others if b not in (env.robot, 0)]  # body 0 is the table
            assert 4 <= len(env.clutter) <= 7
            gaps = []
            for c in env.clutter:
                for b in others:
                    if b == 0:
                        continue
                    close = pb.getClosestPoints(c, b, 0.01, physicsClientId=env.cid)
                    assert not close, f"seed {seed}: distractor {c} within 1 cm of body {b}"
                gaps.append(min(np.linalg.norm(np.array(pb.getBasePositionAndOrientation(c, physicsClientId=env.cid)[0][:2])
                                               - np.array(pb.getBasePositionAndOrientation(b, physicsClientId=env.cid)[0][:2]))
                                for b in task_bodies))
            nearest.append(min(gaps))
    finally:
        env.close()
    assert np.median(nearest) < 0.15


@pytest.mark.slow
@pytest.mark.parametrize("task", TASKS)
def test_clutter_leaves_the_task_itself_unchanged(task):
    """The scripted experts ignore images, so clutter may change their episodes only by getting in the
    way: on fixed poses, each of two seeds gives the same outcome, failure and length with and without it.
    (Clutter draws from the env's generator, which only tactile noise shares; its default is 0.)"""
    runs = {}
    for cond in ("normal", "clutter"):
        env = sim.Env(task, condition=cond, render=False, config=sim.config_from({"pose_scale": 0.0}))
        for mode in ("tactile", "nominal"):
            expert = tasks.Expert(env, mode)
            for seed in (1_000_000_000, 1_000_000_001):
                expert.reset()
                runs[cond, mode, seed] = sim.run_episode(env, expert.act, seed)
        env.close()
    for (cond, mode, seed), r in runs.items():
        if cond == "clutter":
            assert r == runs["normal", mode, seed], f"{task} {mode} seed {seed}: {runs['normal', mode, seed]} -> {r}"
    assert any(r["success"] for r in runs.values())  # the comparison is not of two failures only


# -- tactile pads -----------------------------------------------------------------------------
def test_taxels_zero_before_contact():
    env = sim.Env("chip", render=False)
    obs, _ = env.reset(seed=0)
    expert = tasks.Expert(env, "oracle")
    for _ in range(60):  # approaching in free space, gripper open
        assert np.all(obs["tactile"] == 0.0)
        obs, *_ = env.step(expert.act(obs))
    env.close()


def test_grasp_lights_both_pads_and_grows_with_squeeze():
    """The held peg: a target just past contact squeezes gently, far past it squeezes hard."""
    totals = []
    for grip in (0.80, 0.95):
        env = sim.Env("peg", render=False)
        env.reset(seed=0)
        a = hold_action(env)
        a[6] = grip
        for _ in range(30):
            obs, *_ = env.step(a)
        tac = obs["tactile"]
        assert tac[0].sum() > 0.1 and tac[1].sum() > 0.1
        assert abs(tac[0].sum() - tac[1].sum()) < 0.1 * tac.sum()
        totals.append(float(tac.sum()))
        env.close()
    assert totals[1] > 2.5 * totals[0]
    # readings times full scale add up to the motor's squeeze (k per mm past contact), within 30 %
    k, fs = sim.SimConfig().grip_stiffness, sim.SimConfig().taxel_full_scale
    expected = k * (0.95 * 0.0425 - (0.0425 - 0.01))
    assert abs(totals[1] / 2 * fs - expected) < 0.3 * expected


def test_grip_spring_curve_and_its_inverse():
    """The linear spring is k d; the bent one meets it at d_ref, is softer below and stiffer above, and
    `grip_overshoot` inverts both; a pre-grasped object is squeezed as hard on either."""
    lin, bent = sim.SimConfig(), sim.SimConfig(grip_spring_scale=0.004)
    assert lin.grip_force(0.003) == pytest.approx(3.0) and lin.grip_overshoot(5.0) == pytest.approx(0.005)
    assert bent.grip_force(bent.grip_spring_ref) == pytest.approx(lin.grip_force(lin.grip_spring_ref))
    assert bent.grip_force(0.002) < 0.4 * lin.grip_force(0.002) and bent.grip_force(0.012) > 1.3 * lin.grip_force(0.012)
    assert sim.SimConfig(grip_spring_scale=10.0).grip_force(0.004) == pytest.approx(4.0, rel=1e-3)  # lambda >> d
    for cfg in (lin, bent):
        for f in (0.0, 0.3, 1.2, 7.0, 25.0):
            assert cfg.grip_force(cfg.grip_overshoot(f)) == pytest.approx(f, abs=1e-9)
    # a light chip (hold 0.43 N, breaks at 2x) has a window of command about three times as wide when bent
    hold = 1.5 * 0.0289 * 9.81 / (2 * 0.5)
    width = lambda c: c.grip_command(0.01, 2 * hold) - c.grip_command(0.01, hold)
    assert width(bent) > 2.5 * width(lin)
    forces = []
    for cfg in (lin, bent):
        env = sim.Env("peg", render=False, config=cfg)
        try:
            env.reset(seed=0)
            forces.append(cfg.grip_force((env.task.start_grip * cfg.stroke / 2) - (cfg.stroke / 2 - 0.01)))
        finally:
            env.close()
    assert env.task.start_grip > 0.95 and forces[1] == pytest.approx(forces[0]) and forces[0] == pytest.approx(7.875)


def test_spring_drawn_per_episode_from_its_seed_moves_nothing_else():
    """`grip_spring_scales` gives each episode one of its springs, the same one for the same seed, while
    the objects and the hidden variable stay those of the fixed cell; the drawn spring is the one used."""
    var = sim.Env("chip", render=False, config=sim.SimConfig(grip_spring_scales=(0.0, 0.004)))
    fixed = sim.Env("chip", render=False, config=sim.SimConfig())
    try:
        drawn = {}
        for seed in range(12):
            var.reset(seed=seed)
            fixed.reset(seed=seed)
            assert var.task.hidden == fixed.task.hidden and var.task.visible.keys() == fixed.task.visible.keys()
            assert all(np.allclose(var.task.visible[k], fixed.task.visible[k]) for k in var.task.visible)
            drawn[seed] = var.cfg.grip_spring_scale
        assert set(drawn.values()) == {0.0, 0.004} and var.base_cfg.grip_spring_scale == 0.0
        var.reset(seed=5)
        assert var.cfg.grip_spring_scale == drawn[5]
        assert fixed.cfg is fixed.base_cfg  # no list: the cell asked for, untouched
    finally:
        var.close()
        fixed.close()
    peg = sim.Env("peg", render=False, config=sim.SimConfig(grip_spring_scales=(0.004,)))
    try:
        peg.reset(seed=0)  # the held peg's start grip follows the drawn (bent) spring: 7.875 N needs more command
        assert peg.cfg.grip_spring_scale == 0.004 and peg.task.start_grip > 0.95
    finally:
        peg.close()
    with pytest.raises(UserError, match="grip_spring_scales"):
        sim.config_from({"grip_spring_scales": [0.004, -0.001]})


def test_bent_spring_squeezes_the_force_it_promises():
    """With the exponential spring the pads read what `grip_force` says, within 30 %, at two commands."""
    cfg = sim.SimConfig(grip_spring_scale=0.004)
    for grip in (0.85, 0.95):
        env = sim.Env("peg", render=False, config=cfg)
        try:
            env.reset(seed=0)
            a = hold_action(env)
            a[6] = grip
            for _ in range(40):
                obs, *_ = env.step(a)
            measured = obs["tactile"].sum() / 2 * cfg.taxel_full_scale
            expected = cfg.grip_force(grip * cfg.stroke / 2 - (cfg.stroke / 2 - 0.01))
            assert abs(measured - expected) < 0.3 * expected, (grip, measured, expected)
        finally:
            env.close()


def test_tactile_chip_squeeze_closes_on_the_pads_whatever_the_spring():
    """Only the oracle knows an episode's drawn spring: the others command by the cell's nominal (linear)
    law. On a bent spring that open-loop command squeezes a fraction of its force (nominal), while the
    tactile expert's force loop (`Expert._squeeze_to`) reaches its force on the pads before it holds."""
    cfg = sim.SimConfig(pose_scale=0, grip_spring_scales=(0.004,))  # nominal law linear, every episode bent
    hold_nom = cfg.chip_creep_factor * cfg.chip_mass_nominal * 9.81 / (2 * cfg.chip_friction)
    targets = {"tactile": 0.7 * cfg.chip_break_ratio[0] * hold_nom * cfg.chip_mass_range[0] / cfg.chip_mass_nominal,
               "nominal": 1.5 * hold_nom}  # each script's first squeeze (tasks.Expert._script_chip)
    reached = {}
    for mode in ("tactile", "nominal"):
        env = sim.Env("chip", render=False, config=cfg)
        try:
            obs, _ = env.reset(seed=3)
            expert = tasks.Expert(env, mode, detours=False)
            # what follows the first squeeze: the slip test's wait (tactile), the end of the 6-step hold (nominal)
            name = "_wait_grasp" if mode == "tactile" else "_hold"
            inner = getattr(expert, name)

            def spy(*args, expert=expert, mode=mode, inner=inner):
                if mode == "tactile":
                    reached.setdefault(mode, expert._squeeze())
                yield from inner(*args)
                if mode == "nominal":
                    reached.setdefault(mode, expert._squeeze())

            setattr(expert, name, spy)
            for _ in range(300):
                obs, *_ = env.step(expert.act(obs))
                if mode in reached:
                    break
        finally:
            env.close()
    assert env.cfg.grip_spring_scale == 0.004 and env.base_cfg.grip_spring_scale == 0.0
    assert reached["tactile"] == pytest.approx(targets["tactile"], rel=0.15), reached
    assert reached["nominal"] < 0.5 * targets["nominal"], reached


def test_grasp_near_the_tip_lights_tip_rows_only():
    """The chip is grasped with the fingertips 1.5 mm above the table: only the tip rows touch it."""
    env = sim.Env("chip", render=False)
    obs, _ = env.reset(seed=1)
    expert = tasks.Expert(env, "oracle")
    for _ in range(200):
        obs, *_ = env.step(expert.act(obs))
        if min(obs["tactile"][0].sum(), obs["tactile"][1].sum()) * 2.0 > 0.5:
            break
    for _ in range(3):
        obs, *_ = env.step(expert.act(obs))
    tac = obs["tactile"]  # [2, 7, 4], row 6 = fingertip
    assert tac[:, 5:].sum() > 0.1
    assert tac[:, :3].sum() == 0.0
    env.close()


def test_readings_change_in_small_steps_as_object_slides():
    """Slide the held peg 1 mm at a time toward the fingertip: the pressure's row centroid moves steadily."""
    env = sim.Env("peg", render=False)
    centroids = []
    for mm in range(0, 9):
        env.reset(seed=0)
        peg = env.task.peg
        pos, orn = pb.getBasePositionAndOrientation(peg, physicsClientId=env.cid)
        pb.resetBasePositionAndOrientation(peg, (pos[0], pos[1], pos[2] - mm * 1e-3), orn, physicsClientId=env.cid)
        obs, *_ = env.step(hold_action(env))
        rows = obs["tactile"].sum((0, 2))  # [7]
        centroids.append(float((rows * np.arange(7)).sum() / rows.sum()))
    env.close()
    steps = np.diff(centroids)
    assert np.all(steps >= -0.02), centroids  # monotone toward the tip (row 6)
    assert steps.max() < 0.35 and centroids[-1] - centroids[0] > 0.5, centroids


def test_push_along_closing_axis_unbalances_pads():
    env = sim.Env("peg", render=False)
    env.reset(seed=0)
    a = hold_action(env)
    for _ in range(10):
        obs, *_ = env.step(a)
    fs = env.cfg.taxel_full_scale
    base = (obs["tactile"][0].sum() - obs["tactile"][1].sum()) * fs
    peg = env.task.peg
    for _ in range(40):  # 4 N on the peg toward +y, the left finger's side
        pos = pb.getBasePositionAndOrientation(peg, physicsClientId=env.cid)[0]
        pb.applyExternalForce(peg, -1, (0, 4.0, 0), pos, pb.WORLD_FRAME, physicsClientId=env.cid)
        pb.stepSimulation(physicsClientId=env.cid)
    tac = env.pads.read(None)
    left, right = tac[0].sum() * fs, tac[1].sum() * fs
    assert abs(base) < 0.5
    assert 3.0 < left - right < 5.0


def test_wiping_pushes_eraser_into_right_pad():
    """Pressing the board along the closing axis: the pad imbalance equals the press force."""
    env = sim.Env("wipe", render=False)
    obs, _ = env.reset(seed=0)
    expert = tasks.Expert(env, "oracle")
    for _ in range(300):
        obs, _, term, _, _ = env.step(expert.act(obs))
        if getattr(env.task, "press_force", 0.0) > 2.0 or term:
            break
    fs = env.cfg.taxel_full_scale
    imb = (obs["tactile"][1].sum() - obs["tactile"][0].sum()) * fs
    assert env.task.press_force > 2.0
    assert abs(imb - env.task.press_force) < 0.3 * env.task.press_force
    env.close()


# -- determinism ------------------------------------------------------------------------------
def test_same_seed_bit_identical_for_100_steps():
    def rollout(seed):
        env = sim.Env("chip", condition="clutter", image_size=32, tactile_noise=0.01)
        obs, _ = env.reset(seed=seed)
        expert = tasks.Expert(env, "oracle")
        out = []
        for _ in range(100):
            obs, *_ = env.step(expert.act(obs))
            out.append((obs["images"].copy(), obs["state"].copy(), obs["tactile"].copy()))
        env.close()
        return out

    a, b, c = rollout(5), rollout(5), rollout(6)
    for (ia, sa, ta), (ib, sb, tb) in zip(a, b):
        assert np.array_equal(ia, ib) and np.array_equal(sa, sb) and np.array_equal(ta, tb)
    assert not all(np.array_equal(x[1], y[1]) for x, y in zip(a, c))


def test_reset_reuses_env_deterministically():
    env = sim.Env("cap", render=False)
    first = env.reset(seed=4)[0]["state"]
    other = env.reset(seed=9)[0]["state"]
    again = env.reset(seed=4)[0]["state"]
    assert np.array_equal(first, again) and not np.array_equal(first, other)
    env.close()


# -- tasks ------------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("task", TASKS)
def test_oracle_succeeds_and_doing_nothing_fails(task):
    env = sim.Env(task, render=False)
    expert = tasks.Expert(env, "oracle")
    for seed in (0, 1):
        expert.reset()
        res = run(env, expert.act, seed)
        assert res["success"], (task, seed, res)
        assert res["steps"] <= env.max_steps
    res = run(env, lambda obs: hold_action(env), 0)
    assert not res["success"] and res["steps"] == env.max_steps
    env.close()


HARD = {  # hidden variable pinned far from its nominal value: nominal must fail, touch must still succeed
    "peg": {"peg_offset_range": (0.0035, 0.004)},
    "chip": {"chip_mass_range": (0.2, 0.25)},
    "cap": {"cap_turns_range": (1.1, 1.2)},
    "wipe": {"wipe_stiffness_range": (3500.0, 4000.0)},
}


@pytest.mark.slow
@pytest.mark.parametrize("task", TASKS)
def test_hidden_variable_decides_and_touch_reveals_it(task):
    cfg = dataclasses.replace(sim.SimConfig(), **HARD[task])
    env = sim.Env(task, render=False, config=cfg)
    outcome = {}
    for mode in ("nominal", "tactile"):
        outcome[mode] = run(env, tasks.Expert(env, mode).act, 3)["success"]
    assert outcome == {"nominal": False, "tactile": True}
    env.close()


def test_hidden_variables_vary_with_seed_and_stay_in_range():
    cfg = sim.SimConfig()
    env = sim.Env("peg", render=False)
    offsets = []
    for s in range(6):
        env.reset(seed=s)
        offsets.append(env.task.hidden["hole_offset_y"])
    env.close()
    assert len(set(offsets)) == 6
    assert all(cfg.peg_offset_range[0] <= abs(o) <= cfg.peg_offset_range[1] for o in offsets)


# -- bad input --------------------------------------------------------------------------------
def test_unknown_names_raise_naming_valid_ones():
    with pytest.raises(ValueError, match="peg, chip, cap, wipe"):
        sim.Env("stack")
    with pytest.raises(ValueError, match="normal, low_light, clutter"):
        sim.Env("peg", condition="foggy")
    env = sim.Env("peg", render=False)
    with pytest.raises(ValueError, match="oracle, nominal, tactile"):
        tasks.Expert(env, "human")
    env.close()
    with pytest.raises(ValueError, match="must be a multiple"):
        sim.SimConfig(control_hz=70)


def test_bad_actions_raise_and_leave_state_untouched():
    env = sim.Env("peg", render=False)
    env.reset(seed=0)
    before = (env.joint_state().copy(), env.steps, pb.getBasePositionAndOrientation(env.task.peg, physicsClientId=env.cid))
    good = hold_action(env)
    for bad in (good[:6], np.append(good, 0.0), np.where(np.arange(7) == 2, np.nan, good),
                np.where(np.arange(7) == 6, np.inf, good), good.reshape(1, 7)):
        with pytest.raises(ValueError):
            env.step(bad)
    after = (env.joint_state(), env.steps, pb.getBasePositionAndOrientation(env.task.peg, physicsClientId=env.cid))
    assert np.array_equal(before[0], after[0]) and before[1] == after[1] and before[2] == after[2]
    far = good.copy()
    far[0], far[6] = 10.0, 1.5
    _, _, _, _, info = env.step(far)
    assert info["clipped"] == 2 and info["clipped_total"] == 2
    env.close()


def test_config_yaml_holds_the_defaults_and_rejects_unknown_keys(tmp_path):
    assert sim.load_config(Path(__file__).parent.parent / "configs" / "sim.yaml") == sim.SimConfig()
    bad = tmp_path / "bad.yaml"
    bad.write_text("grip_stifness: 3.0\n")
    with pytest.raises(UserError, match="grip_stifness"):
        sim.load_config(bad)
    bad.write_text("max_steps: {peg: 100, stack: 5}\n")
    with pytest.raises(UserError, match="valid tasks"):
        sim.load_config(bad)


def test_config_from_applies_overrides_and_names_bad_keys():
    assert sim.config_from(None) == sim.SimConfig()
    assert sim.config_from({"pose_scale": 0.0}) == sim.SimConfig(pose_scale=0.0)
    with pytest.raises(UserError, match="sim.pose_sclae"):
        sim.config_from({"pose_sclae": 0.0})
    with pytest.raises(UserError, match="pose_scale"):
        sim.config_from({"pose_scale": -1.0})


def test_every_physical_number_must_be_finite_and_in_range():
    numbers = [f.name for f in dataclasses.fields(sim.SimConfig)
               if f.type in ("int", "float") or f.type.startswith("tuple")]
    assert len(numbers) > 25
    for name in numbers:  # NaN (-1 for an int) in a field or a tuple element names its key
        value = getattr(sim.SimConfig(), name)
        nan = -1 if isinstance(value, int) and not isinstance(value, bool) else math.nan  # ints: the type check
        bad = (math.nan,) + tuple(value[1:]) if isinstance(value, tuple) else nan
        with pytest.raises(UserError, match=f"sim: {name}="):
            sim.config_from({name: bad})
    cases = {"grip_stiffness": -1.0, "peg_clearance": 0.002, "peg_chamfer": 0.003, "chip_break_ratio": (1.0, 3.0),
             "camera_fov": 180.0, "wipe_fraction": 1.5,
             "joint_torques": (150.0, 150.0), "max_steps": {"peg": 0}}
    for name, bad in cases.items():
        with pytest.raises(UserError, match=name):
            sim.config_from({name: bad})
    sim.config_from({"pose_scale": 0.0, "tactile_noise": 0.0, "external_eye": (-0.5, -0.5, 0.4),  # zeros, signs
                     "chip_mass_range": (0.2, 0.25)})  # a hidden variable pinned away from its nominal value


def test_env_and_expert_builds_a_rendering_teacher_and_pickles_by_reference():
    env, expert = sim.env_and_expert("peg", "low_light", 16, {"pose_scale": 0.0})
    try:
        assert env.render and env.condition == "low_light" and env.cfg == sim.SimConfig(pose_scale=0.0)
        assert expert.env is env and expert.mode == "tactile" and expert.detours  # collect's default teacher
        obs, _ = env.reset(seed=0)
        assert obs["images"].shape == (2, 3, 16, 16)
    finally:
        env.close()
    assert pickle.loads(pickle.dumps(sim.env_and_expert)) is sim.env_and_expert  # collect's workers get it
    env, expert = sim.env_and_expert("cap", "normal", 16, None, expert="oracle")
    env.close()
    assert expert.mode == "oracle"


def test_run_experts_table_shape():
    """One cap episode per controller on seed 0, whose thread needs more turns than the nominal 3/4."""
    env = sim.Env("cap", render=False)
    env.reset(seed=0)
    assert env.task.hidden["turns"] > env.cfg.cap_turns_nominal + 0.1
    env.close()
    table = sim.run_experts(tasks=("cap",), modes=("oracle", "nominal"), conditions=("normal",), trials=1,
                            progress=False)
    cell = table["cap"]["oracle"]["normal"]
    assert cell["trials"] == 1 and cell["successes"] == 1 and cell["success_rate"] == 1.0
    assert cell["seeds"] == [0, 0] and cell["mean_steps"] < env.max_steps
    assert cell["failures"] == {}
    assert table["cap"]["nominal"]["normal"] == {"success_rate": 0.0, "successes": 0, "trials": 1, "seeds": [0, 0],
                                                 "mean_steps": float(env.max_steps),
                                                 "failures": {"cap still threaded": 1}}
    with pytest.raises(ValueError, match="valid tasks"):
        sim.run_experts(tasks=("nope",), trials=1, progress=False)


@pytest.mark.parametrize("task", TASKS)
def test_pose_scale_zero_fixes_poses_but_not_hidden_variables(task):
    """pose_scale=0 puts objects and the start at their nominal places; a seed's hidden variable stays."""
    fixed = sim.Env(task, render=False, config=sim.SimConfig(pose_scale=0.0))
    full = sim.Env(task, render=False)
    try:
        starts, hidden = [], []
        for seed in (3, 4):
            fixed.reset(seed=seed)
            full.reset(seed=seed)
            assert fixed.task.hidden == full.task.hidden
            starts.append(np.array(fixed.task.start_tcp))
            hidden.append(fixed.task.hidden)
            assert not np.allclose(full.task.start_tcp, fixed.task.start_tcp)
        assert np.allclose(starts[0], starts[1]) and hidden[0] != hidden[1]
    finally:
        fixed.close()
        full.close()


def test_oracle_detours_are_executed_but_labelled_with_the_path():
    """DART labels: during a detour the executed target is off the path by the detour, the label is on it."""
    env = sim.Env("peg", render=False)
    ex = tasks.Expert(env, "oracle")
    tcp = lambda q: (ur := kinematics.dh_frames(q)[-1])[:3, 3] + ur[:3, 2] * kinematics.TCP_OFFSET  # noqa: E731
    try:
        for seed in range(6):  # a detour happens in about half of the free-space moves
            obs, _ = env.reset(seed=seed)
            ex.reset()
            differ = 0
            for _ in range(env.max_steps):
                a = ex.act(obs)
                if not np.array_equal(a, ex.label):
                    differ += 1
                    assert np.linalg.norm(tcp(ex.label[:6]) - ex.tcp) < 1e-4  # label on the path
                    assert np.linalg.norm(tcp(a[:6]) - (ex.tcp + ex.offset)) < 1e-4  # executed detour
                    assert np.linalg.norm(ex.offset) > 0 and a[6] == ex.label[6]
                obs, _, term, trunc, _ = env.step(a)
                if term or trunc:
                    break
            if differ:
                return
        pytest.fail("no oracle detour in six peg episodes")
    finally:
        env.close()


def test_peg_teachers_last_approach_detours_sideways_by_mm_and_is_back_before_contact():
    """The fine DART detour of the peg's last approach: x-y only, within FINE_SIZE, executed but not
    recorded, over before the peg touches the block; none without detours."""
    env = sim.Env("peg", render=False, config=sim.SimConfig(pose_scale=0.0))
    lo, hi = tasks.Expert.FINE_SIZE
    try:
        found = 0
        for seed in range(8):  # a fine detour in about half of the episodes
            obs, _ = env.reset(seed=seed)
            ex = tasks.Expert(env, "tactile")
            sizes, touched_during = [], False
            for _ in range(env.max_steps):
                a = ex.act(obs)
                if ex.offset.any() and ex.offset[2] == 0:  # free-space detours always rise a little
                    sizes.append(np.linalg.norm(ex.offset))
                    assert not np.array_equal(a, ex.label)
                    touched_during |= tasks._contact_force(env.task.cid, env.task.peg, env.task.block) > 0
                obs, _, term, trunc, _ = env.step(a)
                if term or trunc:
                    break
            if sizes:
                found += 1
                assert max(sizes) <= hi + 1e-9 and max(sizes) >= 0.8 * lo, (seed, max(sizes))
                assert not touched_during
        assert found >= 2, f"only {found} fine detours in 8 peg episodes"
        obs, _ = env.reset(seed=0)
        ex = tasks.Expert(env, "tactile", detours=False)
        for _ in range(200):
            a = ex.act(obs)
            assert not ex.offset.any()
            obs, *_ = env.step(a)
    finally:
        env.close()


@pytest.mark.parametrize("mode", ["tactile", "oracle"])
def test_chip_teacher_opens_with_the_chip_above_the_tray_floor(mode):
    """The chip teacher opens over the tray while the chip still hangs clear of its floor (by about
    CHIP_RELEASE_Z less the chip's creep in the grasp), so a demonstration never shows a chip pressed onto
    the floor before the release; the chip then lands in the tray and the episode succeeds."""
    env = sim.Env("chip", render=False, config=sim.SimConfig(pose_scale=0.0))
    try:
        for seed in (0, 1):
            obs, _ = env.reset(seed=seed)
            t = env.task
            ex = tasks.Expert(env, mode, detours=False)
            prev, lifted, gap = None, False, None
            for _ in range(env.max_steps):
                a = ex.act(obs)
                p = tasks._pos(t.cid, t.chip)  # [3]
                bottom = p[2] - t.CHIP_HALF[2] - t.FLOOR  # m, chip's underside above the tray floor
                lifted |= bottom > 0.03
                if gap is None and lifted and t._in_tray(p) and prev is not None and a[-1] < prev - 0.02:
                    gap = bottom  # the first step of the opening
                    assert tasks._contact_force(t.cid, t.chip, t.tray) == 0, (mode, seed)
                prev = a[-1]
                obs, _, term, trunc, info = env.step(a)
                if term or trunc:
                    break
            assert gap is not None, f"{mode} seed {seed}: the teacher never opened over the tray"
            assert 0.004 < gap <= tasks.Expert.CHIP_RELEASE_Z, (mode, seed, gap)
            assert info["success"], (mode, seed, info["failure"])
    finally:
        env.close()


@pytest.mark.parametrize("clearance_x", [0.0005, 0.003])
def test_peg_hole_is_as_wide_as_its_clearances_along_each_axis(clearance_x):
    """Rays cast down beside the true hole's axis reach its floor just inside peg_clearance_x (x) and
    peg_clearance (y) and meet the chamfer just outside them."""
    cfg = sim.SimConfig(pose_scale=0.0, peg_clearance_x=clearance_x)
    env = sim.Env("peg", render=False, config=cfg)
    try:
        env.reset(seed=1)
        t = env.task
        for axis, c in ((0, clearance_x), (1, cfg.peg_clearance)):
            for sign in (1.0, -1.0):
                for extra, deep in ((-0.0002, True), (0.0004, False)):
                    xy = t.true_xy.copy()
                    xy[axis] += sign * (t.PEG_HALF[0] + c + extra)
                    hit = pb.rayTest((*xy, 0.06), (*xy, -0.01), physicsClientId=t.cid)[0]
                    assert hit[0] == t.block, (axis, sign, extra)
                    z = hit[3][2]
                    assert (z < 0.006) if deep else (0.02 < z < t.Z_TOP), (axis, sign, extra, z)
    finally:
        env.close()


# -- failure reasons ---------------------------------------------------------------------------
@pytest.mark.parametrize("task, why", [("peg", "peg missed the hole"), ("chip", "chip not picked up"),
                                       ("cap", "cap still threaded"), ("wipe", "strip not wiped")])
def test_doing_nothing_fails_for_the_reason_it_should(task, why):
    env = sim.Env(task, render=False)
    try:
        r = run(env, lambda obs: hold_action(env), 2)
        assert not r["success"] and r["failure"] == why
        assert why in env.task.FAILURES
    finally:
        env.close()


@pytest.mark.parametrize("task, key, unit, scale", [("peg", "hole_offset_y", "mm", 1e3), ("chip", "mass", "g", 1e3),
                                                  ("cap", "turns", "turns", 1.0), ("wipe", "stiffness", "N/m", 1.0)])
def test_hidden_summary_reports_the_drawn_variable(task, key, unit, scale):
    """What evaluation reports of an episode's hidden variable is the value drawn at reset, in its unit."""
    env = sim.Env(task, render=False)
    try:
        features = []
        for seed in range(6):
            env.reset(seed=seed)
            h = env.task.hidden_summary()
            assert h["name"] == key.replace("_", " ") and h["unit"] == unit
            assert h["value"] == pytest.approx(env.task.hidden[key] * scale)
            assert h["feature"] == env.task.hidden_feature() and -1 <= h["feature"] <= 1
            features.append(h["feature"])
        assert len(set(features)) == 6  # drawn anew for each seed
    finally:
        env.close()


def test_opening_the_gripper_drops_the_peg_and_a_success_has_no_failure():
    env = sim.Env("peg", render=False)
    try:
        r = run(env, lambda obs: np.append(env.q_target, 0.0), 2)
        assert r["failure"] == "peg dropped"
        expert = tasks.Expert(env, "oracle")
        obs, info = env.reset(seed=2)
        assert info["failure"] is None
        expert.reset()
        done = False
        while not done:
            obs, _, term, trunc, info = env.step(expert.act(obs))
            done = term or trunc
        assert info["success"] and info["failure"] is None
    finally:
        env.close()


# -- the teacher decides from what the policy observes ------------------------------------------
@pytest.mark.parametrize("task", TASKS)
def test_tactile_teacher_acts_alike_until_the_observations_differ(task):
    """Two episodes that differ only in the hidden variable (objects at fixed places): as long as every
    observation so far is the same, the tactile and nominal teachers give the same action; the oracle,
    which reads the hidden variable, does not (on peg it heads for the true hole from the start)."""
    cfg = sim.SimConfig(pose_scale=0.0)
    envs = [sim.Env(task, render=False, config=cfg) for _ in range(2)]
    try:
        hidden = []
        for mode in ("tactile", "nominal", "oracle"):
            experts = [tasks.Expert(e, mode, detours=False) for e in envs]
            obs = [e.reset(seed=s)[0] for e, s in zip(envs, (11, 12))]
            hidden.append([dict(e.task.hidden) for e in envs])
            same_obs, differed = 0, False
            for _ in range(envs[0].max_steps):
                if not all(np.array_equal(obs[0][k], obs[1][k]) for k in ("state", "tactile")):
                    break
                a = [x.act(o) for x, o in zip(experts, obs)]
                if not np.array_equal(a[0], a[1]):
                    differed = True
                    break
                same_obs += 1
                obs = [e.step(act)[0] for e, act in zip(envs, a)]
            if mode == "oracle":
                assert differed or task != "peg"
            else:
                assert not differed, f"{mode} acted differently on identical observations at step {same_obs}"
                assert same_obs > 10  # the comparison covered the approach, not just the first step
        assert hidden[0][0] != hidden[0][1]  # the two seeds do differ in the hidden variable
    finally:
        for e in envs:
            e.close()


def test_cap_teacher_never_lowers_without_turning():
    """After a pull test the tactile teacher goes back down while making the next quarter turn, so the
    state at the bottom of a descent (joints, grip, cap) never repeats a state from which it did something
    else: every step that lowers the grasped cap also turns the wrist."""
    cfg = dataclasses.replace(sim.SimConfig(pose_scale=0.0), cap_turns_range=(1.1, 1.2))
    env = sim.Env("cap", render=False, config=cfg)
    try:
        expert = tasks.Expert(env, "tactile", detours=False)
        obs, _ = env.reset(seed=5)
        expert.reset()
        trace, done = [], False  # (TCP z, yaw) commanded at each step
        while not done:
            obs, _, term, trunc, info = env.step(expert.act(obs))
            trace.append((float(expert.tcp[2]), float(expert.yaw)))
            done = term or trunc
        assert info["success"], info
        z, yaw = np.array(trace).T
        gripped = np.flatnonzero(np.abs(yaw - yaw[0]) > 1e-9)[0]  # from the first turn on
        dz, dyaw = np.diff(z[gripped:]), np.diff(yaw[gripped:])
        lowering = dz < -1e-6
        assert lowering.sum() > 20  # several descents after pull tests happened
        assert np.all(np.abs(dyaw[lowering]) > 1e-6), "the teacher lowered the cap without turning it"
    finally:
        env.close()


def test_hidden_variables_are_invisible_to_the_cameras():
    """With objects at fixed places, two seeds with different hidden variables render the same images."""
    cfg = sim.SimConfig(pose_scale=0.0)
    for task in TASKS:
        env = sim.Env(task, image_size=32, config=cfg)
        try:
            a = env.reset(seed=11)[0]["images"].copy()
            ha = dict(env.task.hidden)
            b = env.reset(seed=12)[0]["images"]
            assert ha != env.task.hidden and np.array_equal(a, b), task
        finally:
            env.close()


@pytest.mark.parametrize("task", TASKS)
def test_privileged_state_appends_the_scaled_hidden_variable(task):
    """The learner-capacity check's input: S = 8, the last entry in [-1, 1], monotone in the hidden variable."""
    env = sim.Env(task, render=False, config=sim.SimConfig(privileged_state=True, pose_scale=0.0))
    try:
        got = []
        for seed in range(6):
            obs, _ = env.reset(seed=seed)
            assert obs["state"].shape == (8,) and obs["state"].dtype == np.float32
            value = next(iter(env.task.hidden.values()))
            got.append((value, float(obs["state"][7])))
        assert all(-1 <= f <= 1 for _, f in got)
        got.sort()
        assert all(a[1] <= b[1] for a, b in zip(got, got[1:]))  # same order as the hidden variable
    finally:
        env.close()
    plain = sim.Env(task, render=False)
    assert plain.reset(seed=0)[0]["state"].shape == (7,)
    plain.close()


def test_grip_command_state_appends_the_command_in_force_and_changes_nothing_else():
    """S = 8: the last gripper command (clipped to [0, 1]), the start grip after reset; the 7 other entries
    and the physics are those of a cell without it. With privileged_state too, the hidden variable is last."""
    on = sim.Env("peg", render=False, config=sim.SimConfig(grip_command_state=True, pose_scale=0.0))
    off = sim.Env("peg", render=False, config=sim.SimConfig(pose_scale=0.0))
    both = sim.Env("peg", render=False, config=sim.SimConfig(grip_command_state=True, privileged_state=True))
    try:
        a, _ = on.reset(seed=3)
        b, _ = off.reset(seed=3)
        assert a["state"].shape == (8,) and b["state"].shape == (7,)
        assert on.task.start_grip > 0.5 and a["state"][7] == np.float32(on.task.start_grip)  # the peg is held
        q = np.asarray(b["state"][:6], dtype=np.float64)
        for g, want in ((0.6, 0.6), (1.7, 1.0), (-0.2, 0.0), (0.35, 0.35)):
            a = on.step(np.append(q, g))[0]
            b = off.step(np.append(q, g))[0]
            assert a["state"][7] == np.float32(want), (g, a["state"])
            np.testing.assert_array_equal(a["state"][:7], b["state"])
            np.testing.assert_array_equal(a["tactile"], b["tactile"])
        s = both.reset(seed=3)[0]["state"]
        assert s.shape == (9,) and s[7] == np.float32(both.task.start_grip)
        assert s[8] == np.float32(both.task.hidden_feature())
    finally:
        for e in (on, off, both):
            e.close()
