"""Tests of the real-cell code (robot.py, robot_drivers.py, robot_tools.py) without hardware:
`pytest tests/test_robot.py -q` (a few seconds; `-m "not slow"` skips the two that import torch).

The parts are protocol peers from tests/robot_peers.py: the gripper client talks to a URCap-protocol
server on loopback, the pads are read through the real `pyrobotiqtactile` package from a fake TSF-85
on a pseudo-terminal, and the arm is an object with `ur_rtde`'s method names.
"""
from __future__ import annotations

import dataclasses
import os
import re
import socket
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pyrobotiqtactile")
pytest.importorskip("serial")

import common  # noqa: E402
import robot  # noqa: E402
import robot_drivers  # noqa: E402
import robot_tools  # noqa: E402
from common import UserError  # noqa: E402
from robot_peers import LEFT, RIGHT, FakeCameras, FakeTSF85, FakeUR, ScriptedKeys, URCapServer, gripper_for, wait_until  # noqa: E402


# ---------------------------------------------------------------------------------------------
# fixtures
# ---------------------------------------------------------------------------------------------


@pytest.fixture
def urcap():
    server = URCapServer()
    yield server
    server.close()


def make_cfg(tmp_path: Path, tactile_port: str = "/dev/null", **safety) -> robot.RobotConfig:
    cfg = robot.RobotConfig(control_hz=200.0, image_size=(32, 40), max_steps=50)
    cfg.tactile = robot_drivers.TactileConfig(left_port=tactile_port, right_port=tactile_port, update_period_ms=5,
                                              calibration_file=str(tmp_path / "tactile.json"), calibration_frames=10)
    cfg.gripper = robot_drivers.GripperConfig(timeout_s=0.5, activation_timeout_s=2.0)
    cfg.safety = robot.SafetyConfig(**{"max_joint_step_rad": 0.05, "action_deadline_s": 0.05, **safety})
    return cfg


# ---------------------------------------------------------------------------------------------
# gripper vs URCap-protocol server
# ---------------------------------------------------------------------------------------------
def test_gripper_activates_moves_and_reports_object(urcap):
    urcap.object_at = 150
    g = gripper_for(urcap)
    g.activate()
    assert g.get("STA") == 3 and "SET ACT 0" in urcap.requests and "SET ACT 1" in urcap.requests
    g.move(1.0)
    g.move(1.0)  # unchanged command: no second request
    assert sum(r.startswith("SET POS 255") for r in urcap.requests) == 1
    wait_until(lambda: g.get("OBJ") != 0)
    assert g.get("OBJ") == 2  # stopped on the object while closing
    assert g.opening() == pytest.approx(150 / 255, abs=0.01)
    g.move(0.0)
    wait_until(lambda: g.get("OBJ") == 3)
    assert g.opening() == 0.0 and g.status()["POS"] == 0
    g.close()


def test_gripper_already_active_is_not_reset():
    server = URCapServer(active=True)
    try:
        g = gripper_for(server)
        g.activate()
        assert not any(r.startswith("SET ACT") for r in server.requests)  # would drop a grasped object
    finally:
        server.close()


def test_gripper_opening_uses_calibrated_range(urcap):
    g = gripper_for(urcap, pos_open=3, pos_closed=230)
    g.activate()
    assert g.move(0.5) == round(3 + 0.5 * 227)
    wait_until(lambda: g.get("OBJ") == 3)
    assert g.opening() == pytest.approx(0.5, abs=0.01)


def test_gripper_answers_without_newline():
    server = URCapServer(newline=False)
    try:
        g = gripper_for(server)
        g.activate()
        assert g.get("STA") == 3
    finally:
        server.close()


def test_gripper_server_closing_mid_command_is_a_clear_error():
    server = URCapServer(close_on="GET OBJ")
    try:
        g = gripper_for(server, timeout_s=2.0)
        assert g.get("STA") == 0
        t0 = time.monotonic()
        with pytest.raises(robot_drivers.HardwareError, match=f"127.0.0.1:{server.port} closed the connection during 'GET OBJ'"):
            g.get("OBJ")
        assert time.monotonic() - t0 < 1.0  # noticed at once, not after the timeout
    finally:
        server.close()


def test_gripper_silent_server_times_out():
    server = URCapServer(silent_on="GET POS")
    try:
        g = gripper_for(server, timeout_s=0.2)
        t0 = time.monotonic()
        with pytest.raises(robot_drivers.HardwareError, match="no answer to 'GET POS'"):
            g.opening()
        assert time.monotonic() - t0 < 1.0
    finally:
        server.close()


def test_gripper_unreachable_names_address():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    with pytest.raises(robot_drivers.HardwareError, match=f"127.0.0.1:{port}"):
        robot_drivers.Gripper(robot_drivers.GripperConfig(port=port, timeout_s=0.2), "127.0.0.1").connect()


# ---------------------------------------------------------------------------------------------
# tactile through pyrobotiqtactile vs a fake TSF-85 on a pseudo-terminal
# ---------------------------------------------------------------------------------------------
def test_tactile_decodes_both_maps(tsf, tmp_path):
    cfg = make_cfg(tmp_path, tsf.port)
    pads = robot_drivers.TactilePads(cfg.tactile).connect()
    try:
        assert tsf.period_ms == 5 and (0x58, bytes([5])) in tsf.commands  # synchronous autosend was requested
        raw = pads.read_raw()
        assert raw.shape == (2, 7, 4) and raw.dtype == np.float32
        np.testing.assert_array_equal(raw[0], LEFT)
        np.testing.assert_array_equal(raw[1], RIGHT)
    finally:
        pads.close()


def test_tactile_finger_ids_select_pads(tsf, tmp_path):
    cfg = make_cfg(tmp_path, tsf.port)
    cfg.tactile.left_finger, cfg.tactile.right_finger = 1, 0
    pads = robot_drivers.TactilePads(cfg.tactile).connect()
    try:
        raw = pads.read_raw()
        np.testing.assert_array_equal(raw[0], RIGHT)
        np.testing.assert_array_equal(raw[1], LEFT)
    finally:
        pads.close()


def test_tactile_calibration_and_normalization(tsf, tmp_path):
    cfg = make_cfg(tmp_path, tsf.port)
    pads = robot_drivers.TactilePads(cfg.tactile).connect()
    try:
        robot_tools.calibrate_tactile(cfg, tactile=pads, log=lambda m: None)
        cal = robot_drivers.TactileCalibration.load(cfg.tactile.calibration_file, cfg.tactile)
        np.testing.assert_allclose(cal.baseline, np.stack([LEFT, RIGHT]))
        pads.calibration = cal
        contact = np.stack([LEFT, RIGHT]).copy()
        contact[0, 3, 2] += 1000  # half of full_scale_counts = 2000
        contact[1, 6, 0] += 5000  # beyond saturation
        tsf.maps = contact.astype(np.uint16)
        time.sleep(0.05)
        obs, norm = pads.read()
        expected = np.zeros((2, 7, 4))
        expected[0, 3, 2], expected[1, 6, 0] = 0.5, 2.5
        np.testing.assert_allclose(norm, expected, atol=1e-6)
        assert obs.max() == 1.0 and obs.min() == 0.0 and obs[0, 3, 2] == pytest.approx(0.5)
        safety = robot.SafetyLayer(cfg.safety, cfg.arm)
        assert "right pad taxel (row 6, col 0)" in safety.overload(norm, np.zeros(6))
    finally:
        pads.close()


def test_tactile_garbled_stream_does_not_crash(tsf, tmp_path):
    cfg = make_cfg(tmp_path, tsf.port)
    pads = robot_drivers.TactilePads(cfg.tactile).connect()
    try:
        tsf.garble = True
        for _ in range(30):  # bounded: ~0.3 s of garbled traffic
            raw = pads.read_raw()
            assert raw.shape == (2, 7, 4) and np.isfinite(raw).all()
            time.sleep(0.01)
        tsf.garble = False
        time.sleep(0.05)
        for _ in range(20):  # the parser resynchronizes on the next clean packets
            raw = pads.read_raw()
            if np.array_equal(raw, np.stack([LEFT, RIGHT])):
                break
            time.sleep(0.01)
        np.testing.assert_array_equal(raw, np.stack([LEFT, RIGHT]))
    finally:
        pads.close()


def test_tactile_silent_pad_is_reported(tsf, tmp_path):
    cfg = make_cfg(tmp_path, tsf.port)
    cfg.tactile.stale_after_s = 0.1
    pads = robot_drivers.TactilePads(cfg.tactile).connect()
    try:
        tsf.streaming = False
        time.sleep(0.05)
        with pytest.raises(robot_drivers.HardwareError, match=f"TSF-85 on {tsf.port} sent nothing"):
            for _ in range(30):
                pads.read_raw()
                time.sleep(0.01)
    finally:
        pads.close()


def test_missing_or_foreign_calibration_refuses_to_run(tsf, tmp_path):
    cfg = make_cfg(tmp_path, tsf.port)
    with pytest.raises(UserError, match="no tactile calibration.*calibrate-tactile"):
        robot.RealEnv(cfg, arm=object(), gripper=object(), cameras=object(), keys=ScriptedKeys([]))
    pads = robot_drivers.TactilePads(cfg.tactile).connect()
    try:
        robot_tools.calibrate_tactile(cfg, tactile=pads, log=lambda m: None)
    finally:
        pads.close()
    cfg.tactile.right_finger = 2
    with pytest.raises(UserError, match="was recorded for pads"):
        robot_drivers.TactileCalibration.load(cfg.tactile.calibration_file, cfg.tactile)


# ---------------------------------------------------------------------------------------------
# safety layer (pure) and the arm through an object with ur_rtde's method names
# ---------------------------------------------------------------------------------------------
def test_safety_tcp_matches_ur_zero_pose():
    a = robot_drivers.ArmConfig()
    # UR e-Series 5/7.5 kg arm at q = 0: stretched along -x, the well-known (a2+a3, -(d4+d6), d1-d5).
    for offset, y in ((0.0, -0.2329), (0.1, -0.3329)):
        p = robot.SafetyLayer(robot.SafetyConfig(), dataclasses.replace(a, tcp_offset_m=offset)).tcp(np.zeros(6))
        np.testing.assert_allclose(p, [-0.8172, y, 0.0628], atol=1e-4)


def test_safety_clips_joint_limits_and_rate():
    cfg = robot.RobotConfig()
    wide = {"tcp_box_min": (-1.5, -1.5, -1.5), "tcp_box_max": (1.5, 1.5, 1.5)}  # only the joint limits act
    s = robot.SafetyLayer(robot.SafetyConfig(max_joint_step_rad=10.0, **wide), cfg.arm)
    home = np.array(cfg.arm.home_q)
    q, notes = s.filter(home, home + np.array([0, 3.0, 0, 0, 0, 0]))  # shoulder beyond joint_max = 0
    assert q[1] == 0.0 and "joint limits" in notes
    s = robot.SafetyLayer(robot.SafetyConfig(max_joint_step_rad=0.01), cfg.arm)
    q, notes = s.filter(home, home + np.array([0.5, -0.003, 0, 0, 0, -0.2]))
    np.testing.assert_allclose(q - home, [0.01, -0.003, 0, 0, 0, -0.01])
    assert notes == ["rate limit"]
    q, notes = s.filter(home, home + 0.001)
    np.testing.assert_allclose(q, home + 0.001)
    assert not notes


def test_safety_keeps_tcp_in_box():
    arm = robot_drivers.ArmConfig()
    home = np.array(arm.home_q)
    z_home = robot.SafetyLayer(robot.SafetyConfig(), arm).tcp(home)[2]
    box = robot.SafetyConfig(tcp_box_min=(-0.8, -0.5, z_home - 0.01), max_joint_step_rad=0.2)
    s = robot.SafetyLayer(box, arm)
    down = home + np.array([0, 0.15, 0, 0, 0, 0])  # shoulder down -> TCP below the box floor
    assert s.box_violation(down) > 0.01
    q, notes = s.filter(home, down)
    assert "tcp box" in notes and s.box_violation(q) <= robot.BOX_TOLERANCE_M
    assert 0 < q[1] - home[1] < 0.15  # moved part of the way, up to the floor
    # Starting outside, a step back towards the box is allowed, a step further out is not.
    q_out = home + np.array([0, 0.05, 0, 0, 0, 0])
    assert s.box_violation(q_out) > 0.01
    q, _ = s.filter(q_out, home)
    np.testing.assert_allclose(q, home)
    q, _ = s.filter(q_out, q_out + np.array([0, 0.05, 0, 0, 0, 0]))
    assert s.box_violation(q) <= s.box_violation(q_out)


def _tight_box(arm: robot_drivers.ArmConfig) -> robot.SafetyLayer:
    """A 10 cm box around the home TCP, default step limit: targets a few joint steps away leave it."""
    home_tcp = robot.SafetyLayer(robot.SafetyConfig(), arm).tcp(np.array(arm.home_q))
    return robot.SafetyLayer(robot.SafetyConfig(tcp_box_min=tuple(home_tcp - 0.05), tcp_box_max=tuple(home_tcp + 0.05)),
                             arm)


def _target_outside(s: robot.SafetyLayer, q0: np.ndarray, direction, beyond: float) -> np.ndarray:
    """The joint target q0 + f * direction whose TCP lies `beyond` m outside the box (f by bisection)."""
    lo, hi = 0.0, 1.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if s.box_violation(q0 + mid * np.asarray(direction)) < beyond else (lo, mid)
    return q0 + hi * np.asarray(direction)


@pytest.mark.parametrize("beyond", [0.003, 0.03])  # a target just outside crept the most under a relative rule
@pytest.mark.parametrize("direction", [(0, 0.3, 0, 0, 0, 0),        # shoulder down: through the floor
                                       (0.4, 0, 0, 0, 0, 0),        # base turn: through a side
                                       (0.3, 0.25, -0.2, 0, 0.3, 0)])  # floor and side at once, wrists too
def test_safety_box_holds_however_long_a_target_is_held(direction, beyond):
    """The arm follows every commanded target exactly; holding a target outside the box for 2400 steps
    (40 s at 60 Hz) must never put the TCP more than BOX_TOLERANCE_M outside."""
    arm = robot_drivers.ArmConfig()
    s = _tight_box(arm)
    q = np.array(arm.home_q)
    target = _target_outside(s, q, direction, beyond)
    assert s.box_violation(target) == pytest.approx(beyond, rel=1e-6)
    worst = 0.0
    for _ in range(2400):
        q, _ = s.filter(q, target)  # the fake arm reaches each target
        worst = max(worst, s.box_violation(q))
    assert worst <= robot.BOX_TOLERANCE_M
    # The rule did not simply freeze the arm: it went up to the box face.
    p = s.tcp(q)
    assert min(np.abs(p - s.box_min).min(), np.abs(p - s.box_max).min()) < 1e-3


def test_safety_box_from_outside_only_comes_back():
    """Started 2 cm outside, a target further out never increases the violation; a target inside is reached."""
    arm = robot_drivers.ArmConfig()
    s = _tight_box(arm)
    home = np.array(arm.home_q)
    q = home + np.array([0, 0.15, 0, 0, 0, 0])
    v0 = s.box_violation(q)
    assert v0 > 0.01
    out = _target_outside(s, q, (0.3, 0.4, 0, 0, 0, 0), v0 + 0.003)  # 3 mm further out
    previous = v0
    for _ in range(2000):
        q, _ = s.filter(q, out)
        v = s.box_violation(q)
        assert v <= previous
        previous = v
    for _ in range(200):
        q, _ = s.filter(q, home)
    np.testing.assert_allclose(q, home)
    assert s.box_violation(q) == 0


def test_safety_measured_state_violations_are_named():
    arm = robot_drivers.ArmConfig()
    s = _tight_box(arm)
    home = np.array(arm.home_q)
    assert s.state_violation(home) is None
    assert "joint 1 at 0.100 rad is beyond safety.joint_max[1]=0" in s.state_violation(home + [0, 1.6708, 0, 0, 0, 0])
    assert "mm outside the workspace box" in s.state_violation(home + [0, 0.15, 0, 0, 0, 0])
    assert "non-finite" in s.state_violation(home * np.nan)
    with pytest.raises(ValueError, match="finite"):
        s.filter(home, home * np.nan)


def test_safety_overload_and_deadline():
    s = robot.SafetyLayer(robot.SafetyConfig(tactile_overload=1.2, tcp_force_limit_n=30.0), robot_drivers.ArmConfig())
    assert s.overload(np.zeros((2, 7, 4)), np.zeros(6)) is None
    assert "TCP force 50.0 N" in s.overload(np.zeros((2, 7, 4)), np.array([30.0, 40.0, 0, 5.0, 5.0, 5.0]))
    t = np.zeros((2, 7, 4))
    t[0, 1, 3] = 1.3
    assert "left pad taxel (row 1, col 3)" in s.overload(t, np.zeros(6))
    assert s.late(0.2) and not s.late(0.05)
    # A NaN reading compares false against any limit: it must stop the motion, not pass.
    assert "not finite" in s.overload(np.full((2, 7, 4), np.nan), np.zeros(6))
    assert "not finite" in s.overload(np.zeros((2, 7, 4)), np.array([np.nan, 0, 0, 0, 0, 0]))


# ---------------------------------------------------------------------------------------------
# RealEnv with all three peers
# ---------------------------------------------------------------------------------------------
@pytest.fixture
def cell(tsf, urcap, tmp_path):
    """(cfg, env factory, FakeUR, URCapServer, FakeTSF85, log lines) with a calibrated pad set."""
    cfg = make_cfg(tmp_path, tsf.port)
    tsf.maps = np.full((2, 7, 4), 500, dtype=np.uint16)
    pads = robot_drivers.TactilePads(cfg.tactile).connect()
    pads.calibration = robot_tools.calibrate_tactile(cfg, tactile=pads, log=lambda m: None)
    ur = FakeUR(np.array(cfg.arm.home_q) + 0.1, cfg)
    logs: list[str] = []
    envs = []

    def make(keys=None, **kw):
        arm = robot_drivers.Arm(cfg.arm, cfg.control_hz, control=ur, receive=ur)
        env = robot.RealEnv(cfg, arm=arm, gripper=gripper_for(urcap), tactile=pads,
                            cameras=FakeCameras(cfg.image_size), keys=keys or ScriptedKeys([]), yes=True,
                            log=logs.append, **kw)
        envs.append(env)
        return env

    make.pads = pads
    yield cfg, make, ur, urcap, tsf, logs
    for env in envs:
        env.close()
    pads.close()


def check_obs(obs: dict, cfg: robot.RobotConfig) -> None:
    """The same shape and unit checks as for sim.Env observations."""
    H, W = cfg.image_size
    assert set(obs) == {"images", "state", "tactile", "instruction"}
    assert obs["images"].shape == (2, 3, H, W) and obs["images"].dtype == np.uint8
    assert obs["state"].shape == (7,) and obs["state"].dtype == np.float32 and np.isfinite(obs["state"]).all()
    assert 0.0 <= obs["state"][6] <= 1.0
    assert (np.abs(obs["state"][:6]) <= 2 * np.pi).all()  # radians
    assert obs["tactile"].shape == (2, 7, 4) and obs["tactile"].dtype == np.float32
    assert obs["tactile"].min() >= 0.0 and obs["tactile"].max() <= 1.0
    assert isinstance(obs["instruction"], str) and obs["instruction"]


def test_realenv_obs_match_sim_interface(cell):
    cfg, make, ur, urcap, tsf, logs = cell
    env = make(keys=ScriptedKeys([""], marks={5: "s"}))
    obs, info = env.reset(seed=3)
    check_obs(obs, cfg)
    assert info == {"success": False, "seed": 3}
    np.testing.assert_allclose(obs["state"][:6], cfg.arm.home_q, atol=1e-6)  # homed through the rate limit
    assert urcap.reg["ACT"] == 1 and urcap.reg["PRE"] == 0  # activated and opened
    home = np.array(cfg.arm.home_q)
    for t in range(10):
        obs, reward, terminated, truncated, info = env.step(np.concatenate([home + 0.01, [1.0]]))
        check_obs(obs, cfg)
        if terminated:
            break
    assert terminated and info["success"] and t == 4 and reward == 1.0  # the operator's 's' ended it
    assert not info["failed"] and info["steps"] == 5 and isinstance(info["clipped_total"], int)
    assert urcap.reg["PRE"] == 255
    servo = [c for c in ur.calls if c[0] == "servoJ"][-1]
    assert servo[2:] == (1.0 / cfg.control_hz, cfg.arm.servo_lookahead_s, cfg.arm.servo_gain)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(7))


def test_realenv_grip_command_state_reports_the_command_as_sent(cell):
    """S = 8 as sim.Env's grip_command_state: the last command on the gripper's POS grid, 0 after homing."""
    cfg, make, ur, urcap, tsf, logs = cell
    env = make(grip_command_state=True)
    obs, _ = env.reset()
    assert obs["state"].shape == (8,) and obs["state"].dtype == np.float32 and obs["state"][7] == 0.0
    home = np.array(cfg.arm.home_q)
    g = env.gripper.cfg
    for command in (0.5, 1.7, 0.25):
        obs = env.step(np.concatenate([home, [command]]))[0]
        sent = (urcap.reg["PRE"] - g.pos_open) / (g.pos_closed - g.pos_open)
        assert obs["state"][7] == pytest.approx(sent) and abs(sent - min(command, 1.0)) < 1 / 255
    assert env.reset()[0]["state"][7] == 0.0  # the next episode starts opened again
    assert make().reset()[0]["state"].shape == (7,)  # off by default


@pytest.mark.parametrize("bad", [5, 6])  # a joint target, the gripper command
@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_realenv_nonfinite_action_stops_the_arm(cell, bad, value):
    cfg, make, ur, urcap, tsf, logs = cell
    env = make()
    obs, _ = env.reset()
    action = np.concatenate([obs["state"][:6], [0.0]])
    action[bad] = value
    n_servo = ur.names().count("servoJ")
    with pytest.raises(UserError, match="non-finite action") as e:
        env.step(action)
    assert "\n" not in str(e.value) and str(e.value).endswith("and rerun.")  # one sentence for the terminal
    assert ur.names().count("servoJ") == n_servo and ur.names()[-2:] == ["servoStop", "stopScript"]
    assert any("stopped the arm (servoStop, stopScript)" in m for m in logs)


def test_realenv_wrong_action_shape_stops_the_arm(cell):
    cfg, make, ur, *_ = cell
    env = make()
    env.reset()
    with pytest.raises(ValueError, match="7 numbers"):
        env.step(np.zeros(6))
    assert ur.names()[-2:] == ["servoStop", "stopScript"]


def test_realenv_rate_limits_and_truncates(cell):
    cfg, make, ur, *_ = cell
    cfg.max_steps = 3
    env = make(keys=ScriptedKeys(["", "y"]))
    obs, _ = env.reset()
    target = np.concatenate([obs["state"][:6] + 1.0, [0.0]])
    for _ in range(3):
        q_before = obs["state"][:6]
        obs, _, terminated, truncated, info = env.step(target)
        np.testing.assert_allclose(obs["state"][:6] - q_before, cfg.safety.max_joint_step_rad, atol=1e-5)
        assert "rate limit" in info["limits"]
    assert truncated and not terminated and info["success"]  # the operator answered 'y'


def test_realenv_holds_on_missed_deadline(cell):
    cfg, make, ur, urcap, tsf, logs = cell
    env = make()
    obs, _ = env.reset()
    time.sleep(cfg.safety.action_deadline_s * 2)
    obs2, _, terminated, _, info = env.step(np.concatenate([obs["state"][:6] + 0.03, [1.0]]))
    assert info["deadline_missed"] and not terminated
    np.testing.assert_allclose(obs2["state"][:6], obs["state"][:6], atol=1e-6)  # held
    assert urcap.reg["PRE"] == 0  # the gripper did not follow the stale action either
    assert any("holding position" in m for m in logs)
    obs3, _, _, _, info = env.step(np.concatenate([obs["state"][:6] + 0.03, [1.0]]))  # in time: executed
    assert not info["deadline_missed"]
    np.testing.assert_allclose(obs3["state"][:6], obs["state"][:6] + 0.03, atol=1e-5)


def test_realenv_force_and_tactile_overload_stop(cell):
    cfg, make, ur, urcap, tsf, logs = cell
    env = make()
    obs, _ = env.reset()
    ur.force[:] = [0, 0, 80.0, 0, 0, 0]
    _, _, terminated, _, info = env.step(np.concatenate([obs["state"][:6], [0.0]]))
    assert terminated and info["failed"] and "TCP force 80.0 N" in info["stop_reason"]
    assert ur.names()[-1] == "servoStop" and "stopScript" not in ur.names()
    ur.force[:] = 0
    obs, _ = env.reset()  # the script still runs: the next episode can start
    maps = np.full((2, 7, 4), 500, dtype=np.uint16)
    maps[1, 2, 2] = 500 + 4000  # 2.0 normalized > tactile_overload 1.5
    tsf.maps = maps
    time.sleep(0.03)
    _, _, terminated, _, info = env.step(np.concatenate([obs["state"][:6], [0.0]]))
    assert terminated and "tactile overload: right pad taxel (row 2, col 2)" in info["stop_reason"]


@pytest.mark.parametrize("error", [RuntimeError("RTDE link lost"), KeyboardInterrupt()])
def test_realenv_stops_on_exception(cell, error):
    cfg, make, ur, urcap, tsf, logs = cell
    env = make()
    obs, _ = env.reset()
    ur.fail = error
    with pytest.raises(type(error)):
        env.step(np.concatenate([obs["state"][:6], [0.0]]))
    assert ur.names()[-2:] == ["servoStop", "stopScript"]
    assert not any(r.startswith("SET ACT 0") for r in urcap.requests[-5:])  # gripper left as it is
    assert any("stopped the arm (servoStop, stopScript)" in m for m in logs)
    with pytest.raises(UserError, match="stopped"):
        env.reset()


def test_realenv_dry_run_sends_no_motion(cell):
    cfg, make, ur, urcap, tsf, logs = cell
    env = make(dry_run=True)
    obs, _ = env.reset()
    obs, *_ = env.step(np.concatenate([obs["state"][:6] + 0.01, [1.0]]))
    assert "servoJ" not in ur.names() and urcap.reg["PRE"] == 0
    assert any(m.startswith("dry run: would servoJ") and "gripper POS 255" in m for m in logs)


def test_realenv_asks_before_first_motion(cell, tmp_path):
    cfg, make, ur, urcap, tsf, logs = cell
    keys = ScriptedKeys(["no"])
    env = make(keys=keys)
    env._confirmed = False  # as without --yes
    with pytest.raises(UserError, match="not confirmed"):
        env.reset()
    assert "servoJ" not in ur.names() and "Type 'yes'" in keys.prompts[0]


def test_realenv_close_stops_the_arm_once(cell):
    cfg, make, ur, urcap, tsf, logs = cell
    env = make()
    env.reset()
    assert "stopScript" not in ur.names()
    env.close()
    assert ur.names()[-2:] == ["servoStop", "stopScript"]  # the arm was passed in, and is stopped all the same
    n = len(ur.calls)
    env.close()
    assert len(ur.calls) == n
    with pytest.raises(RuntimeError, match="after close"):
        env.reset()


def _overload_on_call(ur: FakeUR, tsf: FakeTSF85, load: str, n: int) -> None:
    """From the n-th servoJ on (n = 0: from the start), the cell reports `load`."""
    maps = np.full((2, 7, 4), 500, dtype=np.uint16)
    maps[0, 4, 1] = 500 + 4 * 2000  # 4.0 normalized > tactile_overload 1.5

    def apply() -> None:
        if load == "force":
            ur.force[:] = [0, 0, 200.0, 0, 0, 0]
        elif load == "tactile":
            tsf.maps = maps
        else:
            ur.isProtectiveStopped = lambda: True

    if n == 0:
        apply()
        time.sleep(0.03)  # a few autosend periods: the pads' next frame carries the load
        return
    servo = ur.servoJ

    def servo_then_load(*args):
        ok = servo(*args)
        if ur.names().count("servoJ") == n:
            apply()
        return ok

    ur.servoJ = servo_then_load


@pytest.mark.parametrize("load, reason", [("force", "TCP force 200.0 N"), ("tactile", "left pad taxel (row 4, col 1) at 4.00"),
                                          ("protective", "protective or emergency stop")])
@pytest.mark.parametrize("after", [0, 3])  # servoJ periods before the load appears
def test_homing_runs_the_stop_checks(cell, load, reason, after):
    cfg, make, ur, urcap, tsf, logs = cell
    home = np.array(cfg.arm.home_q)
    ur.q = home + 0.5  # 10 rate-limited periods from home
    env = make()
    _overload_on_call(ur, tsf, load, after)
    with pytest.raises(UserError, match="homing stopped: .*" + re.escape(reason)) as e:
        env.reset()
    assert "\n" not in str(e.value)
    servo = ur.names().count("servoJ")
    assert after <= servo <= after + (2 if load == "tactile" else 0)  # a new pad frame may take a period
    assert np.abs(ur.q - home).max() > 0.3  # stopped far from home
    assert ur.names()[-2:] == ["servoStop", "stopScript"]
    assert any("stopped the arm (servoStop, stopScript) after homing stopped" in m for m in logs)


def test_homing_goes_through_the_safety_filter(cell):
    """Every homing target is rate-limited from the measured joints and inside the joint limits and box."""
    cfg, make, ur, *_ = cell
    home = np.array(cfg.arm.home_q)
    ur.q = home + np.array([0.3, -0.2, 0.25, 0.1, -0.15, 0.2])
    env = make()
    env.reset()
    targets = [np.array(c[1]) for c in ur.calls if c[0] == "servoJ"]
    assert len(targets) >= 0.3 / cfg.safety.max_joint_step_rad  # the largest joint offset, at the rate limit
    assert np.abs(targets[-1] - home).max() <= cfg.arm.home_tolerance_rad
    layer = robot.SafetyLayer(cfg.safety, cfg.arm)
    prev = home + np.array([0.3, -0.2, 0.25, 0.1, -0.15, 0.2])
    for q in targets:  # the fake arm reaches each target, so the next one is counted from it
        assert np.abs(q - prev).max() <= cfg.safety.max_joint_step_rad + 1e-9
        assert (q >= np.array(cfg.safety.joint_min)).all() and (q <= np.array(cfg.safety.joint_max)).all()
        assert layer.box_violation(q) <= robot.BOX_TOLERANCE_M
        prev = q


# ---------------------------------------------------------------------------------------------
# recording and robot-check
# ---------------------------------------------------------------------------------------------
def _record(cell, keys, saved: dict, mode="freedrive", episodes=1) -> list[Path]:
    cfg, make, ur, urcap, tsf, logs = cell
    # external mode opens the arm read-only (robot_tools.record_demos): no control interface
    arm = robot_drivers.Arm(cfg.arm, cfg.control_hz, control=None if mode == "external" else ur, receive=ur)
    return robot_tools.record_demos(cfg, "peg", episodes, Path(cfg.tactile.calibration_file).parent / "demos",
                                    mode=mode, yes=True, arm=arm, gripper=gripper_for(urcap), tactile=make.pads,
                                    cameras=FakeCameras(cfg.image_size), keys=keys, save=saved.__setitem__,
                                    log=logs.append)


def test_record_demos_freedrive_episode_format(cell):
    cfg, make, ur, *_ = cell
    ur.drive = np.full(6, 0.002)
    saved: dict = {}
    paths = _record(cell, ScriptedKeys([""], marks={3: "c", 8: "s"}), saved)
    assert len(paths) == 1 and paths[0].name == "peg_000000.npz"
    ep = saved[paths[0]]
    T = len(ep["actions"])
    H, W = cfg.image_size
    assert T == 7
    assert ep["images"].shape == (T, 2, 3, H, W) and ep["images"].dtype == np.uint8
    assert ep["state"].shape == (T, 7) and ep["state"].dtype == np.float32
    assert ep["actions"].shape == (T, 7) and ep["actions"].dtype == np.float32
    assert ep["tactile"].shape == (T, 2, 7, 4) and ep["tactile"].dtype == np.float32
    assert (ep["task"], ep["env"], ep["success"], ep["interrupted"], ep["seed"]) == ("peg", "real", True, False, 0)
    assert ep["instruction"] == cfg.instructions["peg"]
    # action_t = the joint position measured at t + 1 (freedrive) and the gripper's next opening
    np.testing.assert_allclose(ep["actions"][:-1, :6], ep["state"][1:, :6], atol=1e-6)
    assert ep["actions"][:, 6].max() > 0  # the operator closed the gripper with 'c'
    assert ur.names().count("teachMode") == 1 and ur.names().count("endTeachMode") == 1


def test_record_demos_external_uses_commanded_positions(cell):
    cfg, make, ur, *_ = cell
    saved: dict = {}
    paths = _record(cell, ScriptedKeys([""], marks={4: "f"}), saved, mode="external")
    ep = saved[paths[0]]
    assert not ep["success"] and "teachMode" not in ur.names()
    np.testing.assert_allclose(ep["actions"][:, :6], ep["state"][:, :6] + 0.001, atol=1e-6)  # getTargetQ


def test_record_demos_interrupt_saves_interrupted_episode(cell):
    cfg, make, ur, urcap, tsf, logs = cell
    ur.fail, ur.fail_after = KeyboardInterrupt(), 6
    saved: dict = {}
    with pytest.raises(KeyboardInterrupt):
        _record(cell, ScriptedKeys([""]), saved)
    (ep,) = saved.values()
    assert ep["interrupted"] and not ep["success"] and len(ep["actions"]) == 5  # 6 frames -> 5 (obs, action) pairs
    assert any("as interrupted" in m and "servoStop, stopScript" in m for m in logs)
    assert "stopScript" in ur.names() and ur.names().count("endTeachMode") == 1


def _fault_on_frame(cell, fault: str, frame: int) -> None:
    """Make the measured state of recording frame `frame` (1-based) break one limit, as a rig or a hand would."""
    cfg, make, ur, urcap, tsf, logs = cell
    home = np.array(cfg.arm.home_q)
    if fault == "joint":  # wrist 3 turns past joint_max[5]; it does not move the TCP
        ur.q = home.copy()
        ur.q[5] = cfg.safety.joint_max[5] - (frame - 0.5) * 0.01
        ur.drive = np.array([0, 0, 0, 0, 0, 0.01])
    elif fault == "box":  # the shoulder lowers the TCP through the floor of the box
        s = robot.SafetyLayer(cfg.safety, cfg.arm)
        step = np.array([0, 0.01, 0, 0, 0, 0])
        edge = _target_outside(s, home, 100 * step, 1e-9)
        ur.q = edge - (frame - 0.5) * step
        ur.drive = step
        assert s.state_violation(edge + 0.5 * step) is not None and s.state_violation(edge - 0.5 * step) is None
    else:
        calls = {"n": 0}

        def count() -> bool:
            calls["n"] += 1
            return calls["n"] >= frame

        if fault == "force":
            ur.getActualTCPForce = lambda: [0, 0, 200.0, 0, 0, 0] if count() else [0.0] * 6
        else:
            ur.isProtectiveStopped = count


@pytest.mark.parametrize("fault, reason", [("joint", "joint 5 at 3.145 rad is beyond safety.joint_max[5]=3.14"),
                                           ("box", "mm outside the workspace box"), ("force", "TCP force 200.0 N"),
                                           ("protective", "protective or emergency stop")])
def test_record_external_watches_the_measured_state(cell, fault, reason):
    """The rig drives the arm, this program only reads it: a violation ends the episode as a failure and
    tells the operator to stop the rig; nothing is sent to the arm (there is no control interface)."""
    cfg, make, ur, urcap, tsf, logs = cell
    _fault_on_frame(cell, fault, 4)
    saved: dict = {}
    paths = _record(cell, ScriptedKeys([""]), saved, mode="external")
    ep = saved[paths[0]]
    assert not ep["success"] and not ep["interrupted"] and len(ep["actions"]) == 3  # 4 frames -> 3 pairs
    (line,) = [m for m in logs if m.startswith("episode ended")]
    assert reason in line and "stop the teleoperation rig" in line and "\n" not in line
    assert ur.calls == []  # read-only: no servoStop, no stopScript, no teach mode


def test_record_freedrive_violation_ends_teach_mode(cell):
    cfg, make, ur, urcap, tsf, logs = cell
    _fault_on_frame(cell, "joint", 4)
    saved: dict = {}
    paths = _record(cell, ScriptedKeys([""]), saved)
    assert len(saved[paths[0]]["actions"]) == 3 and not saved[paths[0]]["success"]
    assert any("joint 5" in m and "freedrive ends, so the arm holds" in m for m in logs)
    assert ur.names() == ["teachMode", "endTeachMode", "servoStop", "stopScript"]  # and stopped on the way out


def test_record_external_interrupt_does_not_claim_a_stop(cell):
    cfg, make, ur, urcap, tsf, logs = cell
    ur.fail, ur.fail_after = KeyboardInterrupt(), 4
    saved: dict = {}
    with pytest.raises(KeyboardInterrupt):
        _record(cell, ScriptedKeys([""]), saved, mode="external")
    (line,) = [m for m in logs if m.startswith("recording interrupted")]
    assert "cannot stop it: stop the teleoperation rig" in line and "servoStop" not in line
    assert next(iter(saved.values()))["interrupted"]


def test_episode_pairs_each_frame_with_the_next_command():
    rng = np.random.default_rng(0)
    frames = {"images": [rng.integers(0, 256, (2, 3, 4, 5), dtype=np.uint8) for _ in range(4)],
              "state": [rng.normal(size=7).astype(np.float32) for _ in range(4)],
              "tactile": [rng.random((2, 7, 4), dtype=np.float32) for _ in range(4)],
              "command": [rng.normal(size=7).astype(np.float32) for _ in range(4)]}
    ep = robot_tools._episode(frames, "peg", "insert the peg into the hole", 9, True, False)
    np.testing.assert_array_equal(ep["actions"], np.stack(frames["command"][1:]))  # action t = command t + 1
    np.testing.assert_array_equal(ep["state"], np.stack(frames["state"][:3]))
    np.testing.assert_array_equal(ep["images"], np.stack(frames["images"][:3]))
    np.testing.assert_array_equal(ep["tactile"], np.stack(frames["tactile"][:3]))
    assert (ep["seed"], ep["success"], ep["interrupted"], ep["env"]) == (9, True, False, "real")
    one = {k: v[:1] for k, v in frames.items()}
    assert robot_tools._episode(one, "peg", "insert the peg into the hole", 0, True, False) is None


def test_record_demos_files_are_training_format(cell, tmp_path):
    """Through data.save_episode: failures are written but only successes count and get indexed."""
    data = pytest.importorskip("data")
    cfg, make, ur, urcap, tsf, logs = cell
    out = tmp_path / "real"
    arm = robot_drivers.Arm(cfg.arm, cfg.control_hz, control=ur, receive=ur)
    keys = ScriptedKeys(["", "", ""], marks={3: "f", 6: "s"})  # episode 0 fails, episode 1 succeeds
    paths = robot_tools.record_demos(cfg, "peg", 1, out, mode="external", arm=arm, gripper=gripper_for(urcap),
                                     tactile=make.pads, cameras=FakeCameras(cfg.image_size), keys=keys,
                                     log=logs.append)
    assert [p.name for p in paths] == ["peg_000000.npz", "peg_000001.npz"]
    ep = data.load_episode(paths[1])
    assert ep["success"] and ep["env"] == "real" and ep["images"].shape[1:] == (2, 3, *cfg.image_size)
    meta = data.index_folder(out, env="real", fps=cfg.control_hz)
    assert [e["file"] for e in meta["episodes"]] == ["peg_000001.npz"]
    # Resuming with the target already met records nothing more.
    assert robot_tools.record_demos(cfg, "peg", 1, out, mode="external", arm=arm, gripper=gripper_for(urcap),
                                    tactile=make.pads, cameras=FakeCameras(cfg.image_size), keys=ScriptedKeys([]),
                                    log=logs.append) == []


def test_instructions_default_to_the_shared_sentences():
    cfg = robot.RobotConfig()
    assert cfg.instructions == common.INSTRUCTIONS and set(cfg.instructions) == set(common.TASKS)
    # A copy per config, so editing one config's sentences changes neither the shared dict nor another config.
    assert cfg.instructions is not common.INSTRUCTIONS and cfg.instructions is not robot.RobotConfig().instructions


def test_tactile_flips_orient_pads(tsf, tmp_path):
    cfg = make_cfg(tmp_path, tsf.port)
    cfg.tactile.flip_rows, cfg.tactile.flip_cols = (True, False), (False, True)
    pads = robot_drivers.TactilePads(cfg.tactile).connect()
    try:
        raw = pads.read_raw()
        np.testing.assert_array_equal(raw[0], LEFT[::-1])
        np.testing.assert_array_equal(raw[1], RIGHT[:, ::-1])
    finally:
        pads.close()


def test_robot_check_reports_every_part(cell):
    cfg, make, ur, urcap, tsf, logs = cell
    env = make()
    rows = robot_tools.robot_check(cfg, arm=env.arm, gripper=gripper_for(urcap), tactile=env.tactile,
                                   cameras=FakeCameras(cfg.image_size), log=logs.append)
    assert [r["part"] for r in rows] == ["arm", "gripper", "tactile", "cameras"]
    assert all(r["status"] == "ok" for r in rows)
    assert "kinematics vs controller TCP 0 mm" in rows[0]["detail"]
    assert "STA=3" in rows[1]["detail"] and "left 7x4" in rows[2]["detail"]
    assert "servoJ" not in ur.names()  # nothing moved
    table = logs[-1].splitlines()  # printed as one aligned table: header, rule, one line per part
    assert table[0].split() == ["part", "address", "status", "detail"] and len(table) == 2 + len(rows)
    assert [line.split()[0] for line in table[2:]] == ["arm", "gripper", "tactile", "cameras"]
    assert table[2].index(rows[0]["address"]) == table[0].index("address")  # columns aligned


def test_robot_check_unreachable_parts_fail_fast(tmp_path):
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    cfg = make_cfg(tmp_path, str(tmp_path / "no-such-tty"))
    cfg.arm.ip = "127.0.0.1"
    cfg.gripper = robot_drivers.GripperConfig(port=port, timeout_s=0.3)
    t0 = time.monotonic()
    with pytest.raises(UserError) as e:
        robot_tools.robot_check(cfg, log=lambda m: None)
    assert time.monotonic() - t0 < 5
    msg = str(e.value)
    assert "arm at 127.0.0.1:30004" in msg and f"gripper at 127.0.0.1:{port}" in msg and "no-such-tty" in msg


def test_config_yaml_loads_and_rejects_unknown_keys(tmp_path):
    cfg = robot.load_robot_config(Path(__file__).parent.parent / "configs" / "robot.yaml")
    assert cfg.control_hz == 60.0 and cfg.gripper.port == 63352
    bad = tmp_path / "bad.yaml"
    bad.write_text("arm:\n  ipp: 1.2.3.4\n")
    with pytest.raises(UserError, match="unknown config key 'arm.ipp'"):
        robot.load_robot_config(bad)
    bad.write_text("arm:\n  watchdog_hz: 10.0\nsafety:\n  action_deadline_s: 0.5\n")
    with pytest.raises(UserError, match="watchdog"):
        robot.load_robot_config(bad)


J6 = "[-3.14, -3.14, -2.8, -3.14, -3.14, -3.14]"  # the default joint_min, edited below


@pytest.mark.parametrize("key, value", [
    ("safety.max_joint_step_rad", ".nan"), ("safety.max_joint_step_rad", "1.0e9"), ("safety.max_joint_step_rad", ".inf"),
    ("safety.max_joint_step_rad", "0.0"), ("safety.max_joint_step_rad", "-0.01"),
    ("safety.max_joint_step_rad", "0.06"),  # 3.6 rad/s at 60 Hz: faster than the UR7e's joints
    ("safety.tactile_overload", ".nan"), ("safety.tactile_overload", "-1.0"), ("safety.tactile_overload", "0.0"),
    ("safety.tactile_overload", "40.0"),  # 80,000 counts: beyond the TSF-85's 16 bits, never triggers
    ("safety.tcp_force_limit_n", ".nan"), ("safety.tcp_force_limit_n", ".inf"), ("safety.tcp_force_limit_n", "-5.0"),
    ("safety.tcp_force_limit_n", "1.0e4"),
    ("safety.action_deadline_s", ".nan"), ("safety.action_deadline_s", "-0.1"), ("safety.action_deadline_s", "0.0"),
    ("safety.tcp_box_min", "[-0.8, -0.5, .nan]"), ("safety.tcp_box_min", "[0.1, -0.5, 0.05]"),  # min above max
    ("safety.tcp_box_min", "[-0.8, -0.5, -3.0]"), ("safety.tcp_box_max", "[0.0, .inf, 0.7]"),
    ("safety.joint_max", "[3.14, .nan, 2.8, 3.14, 3.14, 3.14]"),
    ("safety.joint_max", "[7.0, 0.0, 2.8, 3.14, 3.14, 3.14]"),  # beyond 2 pi
    ("safety.joint_max", "[3.14, 0.0, 3.5, 3.14, 3.14, 3.14]"),  # elbow beyond pi
    ("safety.joint_min", J6.replace("-3.14, -3.14, -2.8", "-3.14, 0.5, -2.8")),  # above joint_max = 0
    ("safety.joint_min", J6.replace("-2.8", "-1.0e9")),
    ("control_hz", ".nan"), ("control_hz", "1000.0"),
    ("arm.home_q", "[0.0, 0.5, 1.5708, -1.5708, -1.5708, 0.0]"),  # shoulder above joint_max = 0
    ("arm.home_q", "[0.0, -0.2, 2.6, -1.5708, -1.5708, 0.0]"),  # TCP beyond the box (x > 0)
])
def test_config_rejects_unsafe_values(tmp_path, capsys, key, value):
    """A NaN or out-of-range limit would switch its rule off: one sentence naming the key, exit status 2."""
    cli = pytest.importorskip("cli")
    bad = tmp_path / "bad.yaml"
    section, _, name = key.rpartition(".")
    bad.write_text(f"{section}:\n  {name}: {value}\n" if section else f"{name}: {value}\n")
    with pytest.raises(UserError, match=re.escape(key)) as e:
        robot.load_robot_config(bad)
    assert "\n" not in str(e.value)
    assert cli.main(["robot-check", "--robot", str(bad)]) == 2  # refused before connecting to anything
    err = capsys.readouterr().err
    assert err.startswith("error: ") and key in err and err.count("\n") == 1


@pytest.mark.slow  # imports torch (seconds)
def test_resize_image_crops_centre_and_resizes():
    img = np.zeros((480, 640, 3), dtype=np.uint8)
    img[:, :80] = 255  # cropped away by a square centre crop (columns 80..560 remain)
    img[:, 560:] = 255
    out = robot_drivers.resize_image(img, (96, 96))
    assert out.shape == (3, 96, 96) and out.dtype == np.uint8 and out.max() == 0
    flat = np.full((480, 640, 3), 77, dtype=np.uint8)
    assert (robot_drivers.resize_image(flat, (32, 40)) == 77).all()


def test_operator_keys_never_block_the_loop():
    r, w = os.pipe()
    with os.fdopen(r) as stream, os.fdopen(w, "w") as writer:
        keys = robot.OperatorKeys(stream, out=lambda m: None)
        assert keys.poll() is None  # nothing typed: returns at once
        writer.write("S\nyes\n")
        writer.flush()
        kicks = []
        wait_until(lambda: keys._lines.qsize() == 2)
        assert keys.poll() == "s"
        assert keys.wait_line("?", keepalive=lambda: kicks.append(1)) == "yes"
        writer.close()
        with pytest.raises(UserError, match="standard input closed"):
            keys.wait_line("?")


def test_hung_library_connect_is_bounded():
    t0 = time.monotonic()
    with pytest.raises(robot_drivers.HardwareError, match="did not finish within 0.2 s"):
        robot_drivers._call_with_timeout(lambda: time.sleep(5), 0.2, "arm: RTDE receive connection to 10.0.0.1")
    assert time.monotonic() - t0 < 1.0
    with pytest.raises(robot_drivers.HardwareError, match="failed \\(boom\\)"):
        robot_drivers._call_with_timeout(lambda: (_ for _ in ()).throw(RuntimeError("boom")), 1.0, "arm: RTDE")


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory) -> Path:
    """A smoke-config checkpoint trained for one step on synthetic episodes (seconds, imports torch)."""
    synthetic = pytest.importorskip("synthetic")
    train = pytest.importorskip("train")
    import config

    root = tmp_path_factory.mktemp("ckpt")
    demos = synthetic.make_dataset(root / "demos", episodes_per_task=3, steps=30)
    cfg = config.load_config(Path(__file__).parent.parent / "configs" / "smoke.yaml",
                             ["train.val_fraction=0.34", "train.steps=1"])
    train.train(demos, root / "run", cfg, progress=False)
    return root / "run" / "last.pt"


@pytest.mark.slow  # imports torch and trains a one-step checkpoint (seconds)
@pytest.mark.parametrize("error", [KeyboardInterrupt, RuntimeError])
def test_evaluate_stops_the_arm_when_inference_fails(cell, tiny_checkpoint, tmp_path, monkeypatch, error):
    """Ctrl-C or a crash in the policy, between two step() calls, still ends with servoStop + stopScript."""
    evaluate = pytest.importorskip("evaluate")
    cfg, make, ur, urcap, tsf, logs = cell
    calls = []

    def act(self, obs):
        calls.append(1)
        if len(calls) == 3:
            raise error("inference failed")
        return np.concatenate([obs["state"][:6], [0.0]])

    monkeypatch.setattr(evaluate.Policy, "act", act)
    with pytest.raises(error, match="inference failed"):
        evaluate.evaluate(tiny_checkpoint, ["peg"], 1, tmp_path / "ev", make_env=lambda task: make(keys=ScriptedKeys([""])),
                          progress=False)
    assert ur.names().count("servoJ") >= 2 and ur.names()[-2:] == ["servoStop", "stopScript"]
    assert ur.names().count("stopScript") == 1


@pytest.mark.slow  # imports torch and the model (seconds)
def test_evaluate_rollout_runs_on_realenv(cell):
    """The rollout code used in simulation drives RealEnv unchanged."""
    evaluate = pytest.importorskip("evaluate")
    cfg, make, ur, urcap, tsf, logs = cell
    cfg.max_steps = 4

    class Reach:  # duck-typed like evaluate.Policy: reset(seed), act(obs) -> action [A]
        def reset(self, seed):
            pass

        def act(self, obs):
            return np.concatenate([obs["state"][:6] + 0.02, [0.5]])

    env = make(keys=ScriptedKeys(["", "n"]))
    res = evaluate.rollout(env, Reach(), seed=7)
    assert res["steps"] == 4 and not res["success"] and res["tactile"].shape == (5, 2, 7, 4)
    assert urcap.reg["PRE"] == 128
