"""The real cell: UR7e + Robotiq 2F-85 + two Robotiq TSF-85 pads + two RealSense D455f, behind `sim.Env`'s interface.

Follows the paper's platform (Sec. IV-A: UR7e, 2F-85 with TSF-85 sensors on both fingers, one fixed
and one wrist D455f, data at 60 Hz). `RealEnv` offers exactly `sim.Env`'s interface, so collection,
training and evaluation run the same code in simulation and on hardware:

    obs = {"images":      uint8   [2, 3, H, W]  (external, wrist), RGB
           "state":       float32 [7]           6 joint positions (rad) + gripper opening (0 open .. 1 closed)
           "tactile":     float32 [2, 7, 4]     (left, right) pads, normalized pressure in [0, 1]
           "instruction": str}
    action = float [7]: 6 absolute joint targets (rad) + gripper command (0 open .. 1 closed)

      policy ──action──> SafetyLayer ──q_safe──> Arm (servoJ, 60 Hz) ───┐
         ^               (clip, rate-limit,      Gripper (URCap socket)  │  the cell
         │                overload, deadline)                            │
         └──obs── Cameras (pyrealsense2) + TactilePads (pyrobotiqtactile) + Arm/Gripper state

Design choices:
- One small class per part, each built on the library made for that hardware (`ur_rtde`,
  the Robotiq URCap socket protocol, `pyrobotiqtactile`, `pyrealsense2`). The libraries are optional
  and imported only when a part is used; a missing one is a `UserError` naming the package.
- Every part can be passed in already built (`RealEnv(cfg, arm=..., gripper=..., tactile=..., cameras=...)`),
  which is how the tests run the gripper against a URCap-protocol server on loopback, the pads
  against a fake TSF-85 on a pseudo-terminal and the arm against an object with `ur_rtde`'s method names.
- `SafetyLayer` is pure logic (no I/O): joint limits, a TCP workspace box (own UR forward kinematics,
  so the check costs no round trip to the controller), a per-period joint step limit, tactile and
  TCP-force overload. It sits between every command and the arm, in recording, homing and rollouts.
- A failed part is a `HardwareError` (a `UserError`: one sentence, exit status 2, no traceback).
  On any exception the arm gets `servoStop` + `stopScript`; the gripper is left as it is, so a
  grasped object is not dropped.
"""
from __future__ import annotations

import datetime
import json
import math
import queue
import re
import select
import socket
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from common import UserError, atomic_write_text, from_dict, load_yaml, require

RTDE_PORT = 30004  # UR controller's RTDE server; probed before ur_rtde is asked to connect (it can block)
DASHBOARD_PORT = 29999
TAXEL_ROWS, TAXEL_COLS = 7, 4  # TSF-85 static pressure grid per finger


class HardwareError(UserError):
    """A part of the cell is unreachable, failed or disconnected; the message names it and what to do."""


# ---------------------------------------------------------------------------------------------
# configuration
# ---------------------------------------------------------------------------------------------
@dataclass
class ArmConfig:
    """UR7e over RTDE (ur_rtde).

    ip: controller address. servo_lookahead_s / servo_gain: servoJ's lookahead_time (0.03..0.2 s,
    longer is smoother but lags) and proportional gain (100..2000). watchdog_hz: ur_rtde's RTDE
    watchdog; the controller stops the script when no command or keep-alive arrives for
    1/watchdog_hz s (process died, cable pulled). home_q: joint configuration `reset()` returns to.
    dh_a / dh_d / dh_alpha: UR DH table (UR7e shares the UR5e arm geometry, per Universal Robots'
    DH parameter table). tcp_offset_m: flange -> fingertip centre along tool z (2F-85 + coupling);
    robot-check prints its disagreement with the TCP pose the controller reports.
    """

    ip: str = "192.168.1.10"
    connect_timeout_s: float = 5.0
    servo_lookahead_s: float = 0.1
    servo_gain: float = 300.0
    watchdog_hz: float = 1.0
    home_q: tuple[float, ...] = (0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0)
    home_tolerance_rad: float = 0.005
    dh_a: tuple[float, ...] = (0.0, -0.425, -0.3922, 0.0, 0.0, 0.0)
    dh_d: tuple[float, ...] = (0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996)
    dh_alpha: tuple[float, ...] = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)
    tcp_offset_m: float = 0.174

    def __post_init__(self) -> None:
        for name in ("home_q", "dh_a", "dh_d", "dh_alpha"):
            if len(getattr(self, name)) != 6:
                raise ValueError(f"arm.{name} must have 6 entries, got {len(getattr(self, name))}")
        if not 0.03 <= self.servo_lookahead_s <= 0.2:
            raise ValueError(f"arm.servo_lookahead_s={self.servo_lookahead_s} is outside servoJ's range [0.03, 0.2]")
        if not 100 <= self.servo_gain <= 2000:
            raise ValueError(f"arm.servo_gain={self.servo_gain} is outside servoJ's range [100, 2000]")
        if self.watchdog_hz <= 0 or self.connect_timeout_s <= 0:
            raise ValueError("arm.watchdog_hz and arm.connect_timeout_s must be positive")


@dataclass
class GripperConfig:
    """Robotiq 2F-85 through the Robotiq URCap's ASCII socket on the UR controller.

    timeout_s bounds every socket call. pos_open / pos_closed: the POS register (0..255) read at
    fully open / fully closed on *this* gripper (its calibration); the [0, 1] command and the
    reported opening are mapped linearly between them. speed / force: SPE / FOR registers (0..255).
    """

    port: int = 63352
    timeout_s: float = 1.0
    activation_timeout_s: float = 10.0
    speed: int = 255
    force: int = 100
    pos_open: int = 0
    pos_closed: int = 255

    def __post_init__(self) -> None:
        for name in ("speed", "force", "pos_open", "pos_closed"):
            if not 0 <= getattr(self, name) <= 255:
                raise ValueError(f"gripper.{name}={getattr(self, name)} must be in [0, 255]")
        if self.pos_open == self.pos_closed:
            raise ValueError("gripper.pos_open and gripper.pos_closed must differ")
        if self.timeout_s <= 0 or self.activation_timeout_s <= 0:
            raise ValueError("gripper timeouts must be positive")


@dataclass
class TactileConfig:
    """Two TSF-85 pads through pyrobotiqtactile (serial, autosend).

    Both fingers usually share one serial port (the Robotiq master hub); give the same port twice
    with the hub's finger ids. update_period_ms: the sensor's autosend period (faster than the
    60 Hz control period, so every step sees a fresh frame). stale_after_s: no new packet for this
    long is a lost pad. full_scale_counts: raw counts above baseline that map to the simulator's
    1.0 (sim.SimConfig.taxel_full_scale = 2 N on one taxel). overload checks use the unclipped
    normalized value. flip_rows / flip_cols (left, right): mirror a pad's map so that row 0 is at the
    palm end and column 0 at the finger's -x side, the simulator's layout, whatever way it is mounted.
    """

    left_port: str = "/dev/ttyACM0"
    left_finger: int = 0
    right_port: str = "/dev/ttyACM0"
    right_finger: int = 1
    update_period_ms: int = 10
    read_timeout_s: float = 0.02
    connect_timeout_s: float = 2.0
    stale_after_s: float = 0.25
    full_scale_counts: float = 2000.0
    flip_rows: tuple[bool, bool] = (False, False)
    flip_cols: tuple[bool, bool] = (False, False)
    calibration_file: str = "calibration/tactile.json"
    calibration_frames: int = 120

    def __post_init__(self) -> None:
        if not 0 <= self.update_period_ms <= 255:
            raise ValueError(f"tactile.update_period_ms={self.update_period_ms} must be in [0, 255]")
        if self.full_scale_counts <= 0 or self.calibration_frames < 1:
            raise ValueError("tactile.full_scale_counts and tactile.calibration_frames must be positive")
        if (self.left_port, self.left_finger) == (self.right_port, self.right_finger):
            raise ValueError("tactile left and right pads are the same port and finger id")


@dataclass
class CameraConfig:
    """Two RealSense D455f selected by serial number (`rs-enumerate-devices` lists them).

    width / height / fps: the colour stream requested from the camera; frames are then centre-cropped
    to the model's aspect ratio and resized to `RobotConfig.image_size`.
    """

    external_serial: str = ""
    wrist_serial: str = ""
    width: int = 640
    height: int = 480
    fps: int = 60
    timeout_ms: int = 1000


@dataclass
class SafetyConfig:
    """Limits enforced on every command (none of this is optional).

    joint_min / joint_max (rad) and the TCP box (m, robot base frame as on the pendant): a target
    outside is clipped. max_joint_step_rad: largest change of any joint per control period
    (0.01 rad at 60 Hz = 0.6 rad/s). tactile_overload: any normalized taxel above this stops the
    motion. tcp_force_limit_n: |F_xyz| from getActualTCPForce above this stops the motion.
    action_deadline_s: a step() arriving later than this after the previous observation holds
    position instead of executing a stale action.
    """

    joint_min: tuple[float, ...] = (-3.14, -3.14, -2.8, -3.14, -3.14, -3.14)
    joint_max: tuple[float, ...] = (3.14, 0.0, 2.8, 3.14, 3.14, 3.14)
    tcp_box_min: tuple[float, ...] = (-0.8, -0.5, 0.05)
    tcp_box_max: tuple[float, ...] = (0.0, 0.5, 0.7)
    max_joint_step_rad: float = 0.01
    tactile_overload: float = 1.5
    tcp_force_limit_n: float = 60.0
    action_deadline_s: float = 0.1

    def __post_init__(self) -> None:
        if len(self.joint_min) != 6 or len(self.joint_max) != 6:
            raise ValueError("safety.joint_min and safety.joint_max must have 6 entries")
        if len(self.tcp_box_min) != 3 or len(self.tcp_box_max) != 3:
            raise ValueError("safety.tcp_box_min and safety.tcp_box_max must have 3 entries (x, y, z)")
        if any(lo >= hi for lo, hi in zip(self.joint_min, self.joint_max)):
            raise ValueError(f"safety.joint_min {self.joint_min} must be below safety.joint_max {self.joint_max}")
        if any(lo >= hi for lo, hi in zip(self.tcp_box_min, self.tcp_box_max)):
            raise ValueError(f"safety.tcp_box_min {self.tcp_box_min} must be below safety.tcp_box_max {self.tcp_box_max}")
        if self.max_joint_step_rad <= 0 or self.action_deadline_s <= 0:
            raise ValueError("safety.max_joint_step_rad and safety.action_deadline_s must be positive")


@dataclass
class RobotConfig:
    """The whole cell. control_hz: the paper's 60 Hz. image_size: (H, W) of the model's images, the
    same as the simulator's (64 x 64 by default). instructions: task name -> language instruction.
    max_steps: episode length before truncation (the operator may end it earlier)."""

    arm: ArmConfig = field(default_factory=ArmConfig)
    gripper: GripperConfig = field(default_factory=GripperConfig)
    tactile: TactileConfig = field(default_factory=TactileConfig)
    cameras: CameraConfig = field(default_factory=CameraConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    control_hz: float = 60.0
    image_size: tuple[int, int] = (64, 64)
    max_steps: int = 1800
    # The simulator's wording (sim.INSTRUCTIONS), so a policy trained in sim hears the same sentence.
    instructions: dict[str, str] = field(default_factory=lambda: {
        "peg": "insert the peg into the hole",
        "chip": "pick up the chip and place it in the tray",
        "cap": "unscrew the bottle cap and lift it off",
        "wipe": "wipe the marks off the board",
    })

    def __post_init__(self) -> None:
        if self.control_hz <= 0 or self.max_steps < 1 or min(self.image_size) < 1:
            raise ValueError("control_hz, max_steps and image_size must be positive")
        if self.safety.action_deadline_s >= 1.0 / self.arm.watchdog_hz:
            raise ValueError(f"safety.action_deadline_s={self.safety.action_deadline_s} must be shorter than the "
                             f"RTDE watchdog period 1/arm.watchdog_hz={1.0 / self.arm.watchdog_hz:.3g} s")

    def instruction(self, task: str) -> str:
        """The instruction for `task`, or a UserError listing the configured tasks."""
        if task not in self.instructions:
            raise UserError(f"task '{task}' has no instruction in the robot config; add it under 'instructions' "
                            f"(configured: {', '.join(self.instructions) or 'none'}).")
        return self.instructions[task]


def load_robot_config(path: str | Path) -> RobotConfig:
    """Read the robot YAML into a RobotConfig (unknown keys and wrong types are UserErrors naming the key)."""
    return from_dict(RobotConfig, load_yaml(path))


# ---------------------------------------------------------------------------------------------
# kinematics + safety (pure logic)
# ---------------------------------------------------------------------------------------------
def forward_kinematics(q: np.ndarray, a: Iterable[float], d: Iterable[float], alpha: Iterable[float],
                       tcp_offset: float) -> np.ndarray:
    """TCP position [3] (m, base frame) of joint vector q [6] with the standard DH convention UR uses."""
    T = np.eye(4)
    for qi, ai, di, al in zip(q, a, d, alpha):
        ct, st, ca, sa = math.cos(qi), math.sin(qi), math.cos(al), math.sin(al)
        T = T @ np.array([[ct, -st * ca, st * sa, ai * ct],
                          [st, ct * ca, -ct * sa, ai * st],
                          [0.0, sa, ca, di],
                          [0.0, 0.0, 0.0, 1.0]])
    return (T @ np.array([0.0, 0.0, tcp_offset, 1.0]))[:3]


class SafetyLayer:
    """Turns a requested joint target into one that is safe to send, and spots overloads. No I/O."""

    def __init__(self, safety: SafetyConfig, arm: ArmConfig):
        self.cfg = safety
        self.arm = arm
        self.jmin, self.jmax = np.array(safety.joint_min), np.array(safety.joint_max)
        self.box_min, self.box_max = np.array(safety.tcp_box_min), np.array(safety.tcp_box_max)

    def tcp(self, q: np.ndarray) -> np.ndarray:
        """TCP position [3] of q from the configured kinematics."""
        return forward_kinematics(q, self.arm.dh_a, self.arm.dh_d, self.arm.dh_alpha, self.arm.tcp_offset_m)

    def box_violation(self, q: np.ndarray) -> float:
        """Distance (m) of q's TCP outside the workspace box; 0 inside."""
        p = self.tcp(q)
        return float(np.linalg.norm(np.maximum(self.box_min - p, 0) + np.maximum(p - self.box_max, 0)))

    def filter(self, q_now: np.ndarray, q_target: np.ndarray) -> tuple[np.ndarray, list[str]]:
        """Safe joint target [6] for this period and the names of the limits that changed it."""
        notes = []
        q = np.clip(q_target, self.jmin, self.jmax)
        if not np.allclose(q, q_target):
            notes.append("joint limits")
        dq = q - q_now
        step = self.cfg.max_joint_step_rad
        if np.abs(dq).max() > step:
            dq = np.clip(dq, -step, step)
            notes.append("rate limit")
        # The box lives in Cartesian space: keep the largest fraction of this (short) step whose TCP
        # does not end further outside the box than where the arm is now. Bisection, since the
        # step is at most max_joint_step_rad and the TCP moves monotonically along it in practice.
        allowed = self.box_violation(q_now) + 1e-6
        if self.box_violation(q_now + dq) > allowed:
            lo, hi = 0.0, 1.0
            for _ in range(12):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if self.box_violation(q_now + mid * dq) <= allowed else (lo, mid)
            dq = lo * dq
            notes.append("tcp box")
        return q_now + dq, notes

    def overload(self, tactile: np.ndarray, wrench: np.ndarray) -> str | None:
        """Reason to stop (tactile [2,7,4] unclipped normalized, wrench [6] N/Nm), or None."""
        peak = float(tactile.max())
        if peak > self.cfg.tactile_overload:
            side, r, c = np.unravel_index(int(tactile.argmax()), tactile.shape)
            return (f"tactile overload: {('left', 'right')[side]} pad taxel (row {r}, col {c}) at {peak:.2f} "
                    f"> safety.tactile_overload={self.cfg.tactile_overload}")
        force = float(np.linalg.norm(np.asarray(wrench, dtype=float)[:3]))
        if force > self.cfg.tcp_force_limit_n:
            return f"TCP force {force:.1f} N > safety.tcp_force_limit_n={self.cfg.tcp_force_limit_n} N"
        return None

    def late(self, waited_s: float) -> bool:
        """True when an action arrived after the deadline and must not be executed."""
        return waited_s > self.cfg.action_deadline_s


# ---------------------------------------------------------------------------------------------
# parts
# ---------------------------------------------------------------------------------------------
def _probe_tcp(host: str, port: int, timeout_s: float, part: str) -> None:
    """Raise HardwareError naming `part` and the address when nothing answers on host:port in time."""
    try:
        socket.create_connection((host, port), timeout=timeout_s).close()
    except OSError as e:
        raise HardwareError(f"{part}: cannot reach {host}:{port} within {timeout_s:g} s ({e}); check the cable, "
                            f"the address in the robot config and that the controller is on.") from None


def _call_with_timeout(fn: Callable[[], Any], timeout_s: float, what: str) -> Any:
    """Run a blocking library constructor in a daemon thread so that a hung connect cannot hang us."""
    box: dict[str, Any] = {}

    def run() -> None:
        try:
            box["value"] = fn()
        except BaseException as e:  # handed to the caller below
            box["error"] = e

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(timeout_s)
    if t.is_alive():
        raise HardwareError(f"{what} did not finish within {timeout_s:g} s; check the controller and retry.")
    if "error" in box:
        raise HardwareError(f"{what} failed ({box['error']}); check the controller (remote control mode, no "
                            f"other RTDE client controlling it) and retry.")
    return box["value"]


class Arm:
    """UR7e through ur_rtde: servoJ streaming paced by initPeriod/waitPeriod, state from RTDE receive.

    `control` may be None (read-only: dry runs, external teleoperation), then nothing can move
    the arm and pacing uses the local clock.
    """

    def __init__(self, cfg: ArmConfig, control_hz: float, control: Any = None, receive: Any = None):
        self.cfg = cfg
        self.dt = 1.0 / control_hz
        self.control = control
        self.receive = receive
        self.address = f"{cfg.ip}:{RTDE_PORT}"
        self.script_stopped = False  # after stopScript nothing can move the arm until a new connection

    @classmethod
    def connect(cls, cfg: ArmConfig, control_hz: float, read_only: bool = False) -> "Arm":
        """Connect receive (and control unless read_only) interfaces; HardwareError naming the address."""
        _probe_tcp(cfg.ip, RTDE_PORT, min(cfg.connect_timeout_s, 3.0), "arm (RTDE)")
        rtde_receive = require("rtde_receive", "ur_rtde", "driving the UR7e arm")
        receive = _call_with_timeout(lambda: rtde_receive.RTDEReceiveInterface(cfg.ip), cfg.connect_timeout_s,
                                     f"arm: RTDE receive connection to {cfg.ip}")
        control = None
        if not read_only:
            try:
                rtde_control = require("rtde_control", "ur_rtde", "driving the UR7e arm")
                # Uploads and starts ur_rtde's control script; from here on the watchdog guards the arm.
                control = _call_with_timeout(lambda: rtde_control.RTDEControlInterface(cfg.ip), cfg.connect_timeout_s,
                                             f"arm: RTDE control connection to {cfg.ip}")
                control.setWatchdog(cfg.watchdog_hz)
            except BaseException:
                receive.disconnect()
                raise
        return cls(cfg, control_hz, control=control, receive=receive)

    def q(self) -> np.ndarray:
        """Measured joint positions [6] (rad)."""
        return self._read(self.receive.getActualQ, "joint positions")

    def target_q(self) -> np.ndarray:
        """Joint positions [6] the controller is currently commanded to (an external teleop's command)."""
        return self._read(self.receive.getTargetQ, "target joint positions")

    def tcp_pose(self) -> np.ndarray:
        """Controller-reported TCP pose [6] (x, y, z, rx, ry, rz)."""
        return self._read(self.receive.getActualTCPPose, "TCP pose")

    def tcp_force(self) -> np.ndarray:
        """Controller-reported TCP wrench [6] (N, Nm)."""
        return self._read(self.receive.getActualTCPForce, "TCP force")

    def _read(self, fn: Callable[[], list[float]], what: str) -> np.ndarray:
        if not self.receive.isConnected():
            raise HardwareError(f"arm: lost the RTDE connection to {self.address} while reading {what}; "
                                f"check the network cable and the controller, then rerun.")
        return np.asarray(fn(), dtype=np.float64)

    def init_period(self) -> Any:
        """Start of a control period (ur_rtde's initPeriod, or the local clock when read-only)."""
        return self.control.initPeriod() if self.control is not None else time.perf_counter()

    def wait_period(self, t_start: Any) -> None:
        """Sleep until the control period that began at t_start is over."""
        if self.control is not None:
            self.control.waitPeriod(t_start)
        else:
            time.sleep(max(0.0, t_start + self.dt - time.perf_counter()))

    def servo(self, q: np.ndarray) -> None:
        """Stream one joint target with servoJ (speed/acceleration are unused by ur_rtde's servoJ)."""
        if self.control is None:
            raise RuntimeError("Arm.servo called on a read-only arm")
        if self.script_stopped:
            raise HardwareError("arm: the control script was stopped after an error; fix the cause and rerun.")
        self.control.kickWatchdog()
        ok = self.control.servoJ([float(v) for v in q], 0.5, 0.5, self.dt, self.cfg.servo_lookahead_s,
                                 self.cfg.servo_gain)
        if not ok:
            raise HardwareError(f"arm: servoJ was refused by {self.cfg.ip} (script stopped: watchdog, protective "
                                f"stop or another client); check the pendant, then rerun.")

    def keepalive(self) -> None:
        """Kick the RTDE watchdog while waiting for the operator."""
        if self.control is not None:
            self.control.kickWatchdog()

    def protective_stop(self) -> bool:
        """True when the controller is in protective or emergency stop."""
        return bool(self.receive.isProtectiveStopped() or self.receive.isEmergencyStopped())

    def teach_mode(self, on: bool) -> None:
        """Freedrive on/off, for recording by hand guiding."""
        if self.control is None:
            raise RuntimeError("freedrive needs the RTDE control interface")
        (self.control.teachMode if on else self.control.endTeachMode)()

    def servo_stop(self) -> None:
        """Decelerate and end servoing; the control script keeps running."""
        if self.control is not None:
            self.control.servoStop()

    def stop(self) -> list[str]:
        """servoStop then stopScript, each attempted even if the other fails; returns what failed."""
        failed: list[str] = []
        if self.control is not None and not self.script_stopped:
            self.script_stopped = True
            for name in ("servoStop", "stopScript"):
                try:
                    getattr(self.control, name)()
                except Exception as e:  # a dead link must not keep the second call from running
                    failed.append(f"{name} ({e})")
        return failed

    def close(self) -> None:
        """Stop and disconnect."""
        self.stop()
        for iface in (self.control, self.receive):
            if iface is not None:
                try:
                    iface.disconnect()
                except Exception:
                    pass  # already gone; nothing else to release


class Gripper:
    """Robotiq 2F-85 through the Robotiq URCap's ASCII socket (port 63352 on the UR controller).

    Request/response lines: `SET VAR value [VAR value ...]` -> `ack`, `GET VAR` -> `VAR value`.
    Registers: ACT activate, GTO go-to, POS position (0 open .. 255 closed; GET returns the measured
    one), SPE speed, FOR force, STA status (3 = activated), OBJ object detection (0 moving,
    1 contact while opening, 2 contact while closing, 3 at requested position), FLT fault code.
    Every socket call has a timeout; a closed or silent peer is a HardwareError, never a hang.
    """

    OBJ_NAMES = {0: "moving", 1: "contact opening", 2: "contact closing", 3: "at position"}

    def __init__(self, cfg: GripperConfig, host: str):
        self.cfg = cfg
        self.host = host
        self.address = f"{host}:{cfg.port}"
        self._sock: socket.socket | None = None
        self._last_pos: int | None = None

    def connect(self) -> "Gripper":
        """Open the socket (bounded by timeout_s)."""
        try:
            self._sock = socket.create_connection((self.host, self.cfg.port), timeout=self.cfg.timeout_s)
        except OSError as e:
            raise HardwareError(f"gripper: cannot reach the Robotiq URCap at {self.address} within "
                                f"{self.cfg.timeout_s:g} s ({e}); check that the URCap is installed and the IP.") from None
        self._sock.settimeout(self.cfg.timeout_s)
        return self

    def _drain(self) -> None:
        """Drop bytes that arrived unasked (the protocol is strict request/response)."""
        while self._sock is not None and select.select([self._sock], [], [], 0)[0]:
            if not self._sock.recv(4096):
                raise HardwareError(f"gripper: the URCap at {self.address} closed the connection; check the "
                                    f"controller and rerun.")

    def _exchange(self, line: str) -> str:
        """Send one request line, return the reply without its line ending."""
        if self._sock is None:
            raise RuntimeError("Gripper used before connect()")
        deadline = time.monotonic() + self.cfg.timeout_s
        try:
            self._drain()
            self._sock.sendall((line + "\n").encode("ascii"))
            buf = b""
            while True:
                if b"\n" in buf:
                    return buf.split(b"\n", 1)[0].decode("ascii", "replace").strip()
                # The URCap answers each request in one segment; some versions omit the newline.
                if re.fullmatch(rb"ack|[A-Z]{3} -?\d+", buf.strip()):
                    return buf.decode("ascii").strip()
                left = deadline - time.monotonic()
                if left <= 0:
                    raise socket.timeout
                self._sock.settimeout(left)
                chunk = self._sock.recv(1024)
                if not chunk:
                    raise HardwareError(f"gripper: the URCap at {self.address} closed the connection during "
                                        f"'{line}'; check the controller and rerun.")
                buf += chunk
        except socket.timeout:
            raise HardwareError(f"gripper: no answer to '{line}' from {self.address} within {self.cfg.timeout_s:g} s; "
                                f"check that the Robotiq URCap is running.") from None
        except OSError as e:
            raise HardwareError(f"gripper: lost the connection to {self.address} during '{line}' ({e}); check the "
                                f"network and rerun.") from None

    def set(self, **registers: int) -> None:
        """SET one or more registers in one line; the URCap must answer `ack`."""
        line = "SET " + " ".join(f"{k} {int(v)}" for k, v in registers.items())
        reply = self._exchange(line)
        if reply != "ack":
            raise HardwareError(f"gripper: '{line}' was answered '{reply}' instead of 'ack' by {self.address}; "
                                f"check the URCap version.")

    def get(self, register: str) -> int:
        """GET one register; the URCap answers `REGISTER value`."""
        reply = self._exchange(f"GET {register}")
        parts = reply.split()
        if len(parts) != 2 or parts[0] != register or not re.fullmatch(r"-?\d+", parts[1]):
            raise HardwareError(f"gripper: 'GET {register}' was answered '{reply}' by {self.address}; "
                                f"check the URCap version.")
        return int(parts[1])

    def _wait_for(self, cond: Callable[[], bool], timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not cond():
            if time.monotonic() > deadline:
                raise HardwareError(f"gripper at {self.address}: {what} did not happen within {timeout_s:g} s "
                                    f"(FLT={self.get('FLT')}); check the gripper's LED and cable.")
            time.sleep(0.02)

    def activate(self) -> None:
        """Reset + activate and wait for STA = 3; an already active gripper is left alone (keeps its grasp)."""
        if self.get("ACT") == 1 and self.get("STA") == 3:
            return
        self.set(ACT=0)
        self._wait_for(lambda: self.get("STA") == 0, self.cfg.activation_timeout_s, "reset (STA = 0)")
        self.set(ACT=1)
        self._wait_for(lambda: self.get("STA") == 3, self.cfg.activation_timeout_s, "activation (STA = 3)")
        self.set(SPE=self.cfg.speed, FOR=self.cfg.force, GTO=1)
        self._last_pos = None

    def command_to_pos(self, command: float) -> int:
        """[0 open, 1 closed] -> POS register."""
        c = min(max(float(command), 0.0), 1.0)
        return int(round(self.cfg.pos_open + c * (self.cfg.pos_closed - self.cfg.pos_open)))

    def move(self, command: float) -> int:
        """Request opening `command` (0 open .. 1 closed); sends nothing when POS is unchanged."""
        pos = self.command_to_pos(command)
        if pos != self._last_pos:
            self.set(POS=pos, SPE=self.cfg.speed, FOR=self.cfg.force, GTO=1)
            self._last_pos = pos
        return pos

    def opening(self) -> float:
        """Measured opening, normalized like the simulator's state (0 open .. 1 closed)."""
        pos = self.get("POS")
        c = (pos - self.cfg.pos_open) / (self.cfg.pos_closed - self.cfg.pos_open)
        return min(max(c, 0.0), 1.0)

    def status(self) -> dict[str, int]:
        """Registers worth printing: STA, OBJ, FLT, POS."""
        return {name: self.get(name) for name in ("STA", "OBJ", "FLT", "POS")}

    def close(self) -> None:
        """Close the socket; the gripper keeps whatever it holds."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None


@dataclass
class TactileCalibration:
    """Per-taxel baseline and scale: normalized = (raw - baseline) / scale, arrays [2, 7, 4] (left, right)."""

    baseline: np.ndarray
    scale: np.ndarray
    noise_std: np.ndarray
    pads: dict[str, Any]
    frames: int
    created: str

    def save(self, path: str | Path) -> None:
        """Write as JSON (atomic)."""
        d = {"format": "foretac-tactile-calibration", "version": 1, "created": self.created, "frames": self.frames,
             "pads": self.pads, "baseline": self.baseline.tolist(), "scale": self.scale.tolist(),
             "noise_std": self.noise_std.tolist()}
        atomic_write_text(path, json.dumps(d, indent=1))

    @classmethod
    def load(cls, path: str | Path, cfg: TactileConfig) -> "TactileCalibration":
        """Read and check a calibration file; a missing or foreign one is a UserError saying to calibrate."""
        p = Path(path)
        todo = "run `python cli.py calibrate-tactile --robot <robot.yaml>` with nothing touching the pads"
        if not p.is_file():
            raise UserError(f"no tactile calibration at '{p}'; {todo}.")
        try:
            d = json.loads(p.read_text())
            cal = cls(baseline=np.asarray(d["baseline"], dtype=np.float32), scale=np.asarray(d["scale"], dtype=np.float32),
                      noise_std=np.asarray(d["noise_std"], dtype=np.float32), pads=d["pads"], frames=int(d["frames"]),
                      created=str(d["created"]))
        except (ValueError, KeyError, TypeError) as e:
            raise UserError(f"tactile calibration '{p}' is unreadable ({e}); {todo}.") from None
        shape = (2, TAXEL_ROWS, TAXEL_COLS)
        if cal.baseline.shape != shape or cal.scale.shape != shape or not (cal.scale > 0).all():
            raise UserError(f"tactile calibration '{p}' does not hold two positive 7x4 maps; {todo}.")
        if cal.pads != _pad_ids(cfg):
            raise UserError(f"tactile calibration '{p}' was recorded for pads {cal.pads}, not {_pad_ids(cfg)}; {todo}.")
        return cal


def _pad_ids(cfg: TactileConfig) -> dict[str, Any]:
    return {"left": [cfg.left_port, cfg.left_finger], "right": [cfg.right_port, cfg.right_finger]}


class TactilePads:
    """Left and right TSF-85 pads through pyrobotiqtactile; raw counts -> simulator units via a calibration.

    One RobotiqTactileSensor per serial port (a master hub carries both fingers). A read takes the
    newest decoded frame; a port that delivers no new packet for stale_after_s is a lost pad.
    """

    def __init__(self, cfg: TactileConfig, calibration: TactileCalibration | None = None):
        self.cfg = cfg
        self.calibration = calibration
        self.sensors: dict[str, Any] = {}
        self._seen: dict[str, tuple[int, float]] = {}  # port -> (packet count, time it last grew)

    def connect(self) -> "TactilePads":
        """Open each port, start autosend, wait for the first packet (bounded by connect_timeout_s)."""
        tactile = require("pyrobotiqtactile", "pyrobotiqtactile", "reading the TSF-85 tactile pads")
        require("serial", "pyserial", "reading the TSF-85 tactile pads")
        for port in dict.fromkeys([self.cfg.left_port, self.cfg.right_port]):
            sensor = tactile.RobotiqTactileSensor(port=port, timeout=self.cfg.read_timeout_s)
            try:
                sensor.connect()
                sensor.configure(update_period_ms=self.cfg.update_period_ms, synchronous=True)
            except Exception as e:  # serial.SerialException, OSError, pyrobotiqtactile errors
                raise HardwareError(f"tactile: cannot open the TSF-85 on {port} ({e}); check the USB cable, the port "
                                    f"in the robot config and its permissions (dialout group).") from None
            self.sensors[port] = sensor
            deadline = time.monotonic() + self.cfg.connect_timeout_s
            while sensor.parser.packet_count == 0:
                if time.monotonic() > deadline:
                    raise HardwareError(f"tactile: no data from the TSF-85 on {port} within "
                                        f"{self.cfg.connect_timeout_s:g} s; check the cable and the port.")
                sensor.read_frame(timeout=self.cfg.read_timeout_s)
            self._seen[port] = (sensor.parser.packet_count, time.monotonic())
        return self

    def read_raw(self) -> np.ndarray:
        """Raw static pressure counts [2, 7, 4] (left, right)."""
        frames = {}
        for port, sensor in self.sensors.items():
            try:
                frames[port] = sensor.read_frame(timeout=self.cfg.read_timeout_s).pressure
            except Exception as e:  # serial errors when the USB link drops
                raise HardwareError(f"tactile: lost the TSF-85 on {port} ({e}); check the USB cable and rerun.") from None
            count, since = self._seen[port]
            now = time.monotonic()
            if sensor.parser.packet_count > count:
                self._seen[port] = (sensor.parser.packet_count, now)
            elif now - since > self.cfg.stale_after_s:
                raise HardwareError(f"tactile: the TSF-85 on {port} sent nothing for {now - since:.2f} s; "
                                    f"check the USB cable and rerun.")
        pads = []
        for i, (port, finger) in enumerate(((self.cfg.left_port, self.cfg.left_finger),
                                            (self.cfg.right_port, self.cfg.right_finger))):
            m = frames[port][finger]  # [7, 4] as the sensor orders it
            m = m[::-1] if self.cfg.flip_rows[i] else m
            pads.append(m[:, ::-1] if self.cfg.flip_cols[i] else m)
        return np.stack(pads).astype(np.float32)  # [2, 7, 4]

    def normalize(self, raw: np.ndarray) -> np.ndarray:
        """Raw counts [2, 7, 4] -> normalized units, unclipped (overload checks need values above 1)."""
        if self.calibration is None:
            raise UserError("the tactile pads have no calibration; run `python cli.py calibrate-tactile "
                            "--robot <robot.yaml>` with nothing touching the pads.")
        return (raw - self.calibration.baseline) / self.calibration.scale

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        """(obs tactile clipped to [0, 1], unclipped normalized), both float32 [2, 7, 4]."""
        norm = self.normalize(self.read_raw()).astype(np.float32)
        return np.clip(norm, 0.0, 1.0), norm

    def close(self) -> None:
        """Close the serial ports."""
        for sensor in self.sensors.values():
            try:
                sensor.close()
            except Exception:
                pass  # port already gone
        self.sensors.clear()


def resize_image(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """uint8 [H0, W0, 3] camera frame -> uint8 [3, H, W]: centre crop to the target aspect, then area-resize."""
    import torch
    import torch.nn.functional as F

    H, W = size
    h0, w0 = img.shape[:2]
    if h0 * W > w0 * H:  # too tall: crop rows
        ch = max(1, round(w0 * H / W))
        img = img[(h0 - ch) // 2:(h0 - ch) // 2 + ch]
    else:  # too wide: crop columns
        cw = max(1, round(h0 * W / H))
        img = img[:, (w0 - cw) // 2:(w0 - cw) // 2 + cw]
    x = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)[None].float()  # [1, 3, h, w]
    x = F.interpolate(x, size=(H, W), mode="bilinear", antialias=True, align_corners=False)  # [1, 3, H, W]
    return x[0].round().clamp(0, 255).to(torch.uint8).numpy()


class Cameras:
    """External and wrist D455f through pyrealsense2, selected by serial number; RGB frames resized."""

    def __init__(self, cfg: CameraConfig, image_size: tuple[int, int]):
        self.cfg = cfg
        self.image_size = image_size
        self.pipelines: list[Any] = []

    def connect(self) -> "Cameras":
        """Start a colour stream on each camera."""
        rs = require("pyrealsense2", "pyrealsense2", "reading the RealSense cameras")
        for name, serial in (("external", self.cfg.external_serial), ("wrist", self.cfg.wrist_serial)):
            if not serial:
                raise UserError(f"cameras.{name}_serial is empty in the robot config; set it to the serial number "
                                f"printed by `rs-enumerate-devices`.")
            pipe, conf = rs.pipeline(), rs.config()
            conf.enable_device(serial)
            conf.enable_stream(rs.stream.color, self.cfg.width, self.cfg.height, rs.format.rgb8, self.cfg.fps)
            try:
                pipe.start(conf)
            except RuntimeError as e:
                raise HardwareError(f"cameras: cannot start the {name} D455f (serial {serial}) ({e}); check the USB3 "
                                    f"cable and `rs-enumerate-devices`.") from None
            self.pipelines.append((name, serial, pipe))
        return self

    def read(self) -> np.ndarray:
        """uint8 [2, 3, H, W] (external, wrist)."""
        images = []
        for name, serial, pipe in self.pipelines:
            try:
                frames = pipe.wait_for_frames(self.cfg.timeout_ms)
            except RuntimeError as e:
                raise HardwareError(f"cameras: no frame from the {name} D455f (serial {serial}) within "
                                    f"{self.cfg.timeout_ms} ms ({e}); check its USB3 cable.") from None
            images.append(resize_image(np.asanyarray(frames.get_color_frame().get_data()), self.image_size))
        return np.stack(images)

    def close(self) -> None:
        """Stop the streams."""
        for _, _, pipe in self.pipelines:
            try:
                pipe.stop()
            except RuntimeError:
                pass  # never started
        self.pipelines.clear()


class OperatorKeys:
    """Lines typed by the operator, read in a background thread so the control loop never blocks on input.

    Marks: Enter start, `s` success, `f` failure, `q` stop, `o` / `c` open / close the gripper.
    """

    def __init__(self, stream: Any = None, out: Callable[[str], None] = print):
        self.stream = stream if stream is not None else sys.stdin
        self.out = out
        self._lines: queue.Queue[str | None] = queue.Queue()
        self._thread: threading.Thread | None = None

    def _pump(self) -> None:
        for line in iter(self.stream.readline, ""):
            self._lines.put(line.strip().lower())
        self._lines.put(None)  # end of input

    def _start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._pump, daemon=True)
            self._thread.start()

    def poll(self) -> str | None:
        """The next typed line, or None when nothing was typed."""
        self._start()
        try:
            line = self._lines.get_nowait()
        except queue.Empty:
            return None
        if line is None:
            self._lines.put(None)
        return line

    def wait_line(self, prompt: str, keepalive: Callable[[], None] | None = None) -> str:
        """Print `prompt` and wait for a line, calling keepalive() every 0.1 s meanwhile."""
        self._start()
        self.out(prompt)
        while True:
            try:
                line = self._lines.get(timeout=0.1)
            except queue.Empty:
                if keepalive is not None:
                    keepalive()
                continue
            if line is None:
                self._lines.put(None)
                raise UserError("standard input closed while waiting for the operator; run the command in a terminal.")
            return line


# ---------------------------------------------------------------------------------------------
# the environment
# ---------------------------------------------------------------------------------------------
class RealEnv:
    """The real cell with `sim.Env`'s interface: reset(seed) -> (obs, info), step(action) -> 5-tuple, close().

    Parts not passed in are connected from `cfg`. dry_run: read every sensor, send no motion, print
    what would be commanded (the arm is opened read-only). yes: skip the confirmation before the
    first motion. The operator ends an episode with `s` (success) or `f` (failure); at truncation
    they are asked. info carries sim.Env's keys (success, failed, clipped, clipped_total, steps)
    plus deadline_missed, limits (the safety limits that changed this step's target), commanded
    (the joint target sent) and stop_reason when a safety stop ended the episode. reward = success.
    """

    def __init__(self, cfg: RobotConfig, task: str = "peg", *, arm: Arm | None = None, gripper: Gripper | None = None,
                 tactile: TactilePads | None = None, cameras: Cameras | None = None, keys: OperatorKeys | None = None,
                 dry_run: bool = False, yes: bool = False, log: Callable[[str], None] = print):
        self.cfg = cfg
        self.task = task
        self.instruction = cfg.instruction(task)
        self.dry_run = dry_run
        self.log = log
        self.safety = SafetyLayer(cfg.safety, cfg.arm)
        self.keys = keys or OperatorKeys(out=log)
        self._confirmed = yes or dry_run
        self.max_steps = cfg.max_steps  # as sim.Env.max_steps
        self._steps, self._done, self._stopped, self._obs_time, self._clipped_total = 0, True, False, 0.0, 0
        self._owned: list[Any] = []  # parts connected here; parts passed in belong to the caller
        try:
            # The calibration is checked first: refusing to run costs nothing when nothing is connected yet.
            if tactile is None:
                calibration = TactileCalibration.load(cfg.tactile.calibration_file, cfg.tactile)
                tactile = self._own(TactilePads(cfg.tactile, calibration).connect())
            if tactile.calibration is None:
                raise UserError("the tactile pads passed to RealEnv have no calibration; run `python cli.py "
                                "calibrate-tactile --robot <robot.yaml>`.")
            self.tactile = tactile
            self.arm = arm or self._own(Arm.connect(cfg.arm, cfg.control_hz, read_only=dry_run))
            self.gripper = gripper or self._own(Gripper(cfg.gripper, cfg.arm.ip).connect())
            self.cameras = cameras or self._own(Cameras(cfg.cameras, cfg.image_size).connect())
            if not dry_run:
                self.gripper.activate()
        except BaseException:
            self.close()
            raise

    def _own(self, part: Any) -> Any:
        self._owned.append(part)
        return part

    # -- observation ---------------------------------------------------------------------------
    def _observe(self) -> tuple[dict[str, Any], np.ndarray]:
        """(obs, unclipped normalized tactile [2, 7, 4]) read from every sensor now."""
        q = self.arm.q()
        tactile, tactile_raw = self.tactile.read()
        state = np.concatenate([q, [self.gripper.opening()]]).astype(np.float32)  # [7]
        obs = {"images": self.cameras.read(), "state": state, "tactile": tactile, "instruction": self.instruction}
        return obs, tactile_raw

    # -- motion --------------------------------------------------------------------------------
    def _confirm(self, what: str) -> None:
        if not self._confirmed:
            reply = self.keys.wait_line(f"About to move the arm ({what}). Type 'yes' to continue: ", self.arm.keepalive)
            if reply != "yes":
                raise UserError("motion was not confirmed; rerun and type 'yes' at the prompt (or pass --yes).")
            self._confirmed = True

    def _command(self, q_safe: np.ndarray, gripper: float | None, observe: bool = False) -> Any:
        """One control period: send the commands (printed instead in a dry run), optionally read every
        sensor, then wait for the period's end; returns `_observe()`'s result when observe is set.

        The sensors are read inside the period, right after the command: a camera frame takes up to
        one frame time to arrive, so reading after the period would halve the 60 Hz rate.
        """
        t0 = self.arm.init_period()
        if self.dry_run:
            grip = "" if gripper is None else f" gripper POS {self.gripper.command_to_pos(gripper)}"
            self.log(f"dry run: would servoJ q={np.round(q_safe, 4).tolist()}{grip}")
        else:
            self.arm.servo(q_safe)
            if gripper is not None:
                self.gripper.move(gripper)
        result = self._observe() if observe else None
        self.arm.wait_period(t0)
        return result

    def _go_home(self) -> None:
        """Servo to cfg.arm.home_q through the safety layer (rate-limited), then open the gripper."""
        home = np.array(self.cfg.arm.home_q)
        q = self.arm.q()
        self._confirm(f"to home {list(self.cfg.arm.home_q)}")
        # Bounded: the rate limit needs ceil(distance / step) periods; allow 2 s more to settle.
        n_max = int(np.abs(home - q).max() / self.cfg.safety.max_joint_step_rad) + int(2 * self.cfg.control_hz) + 1
        if self.dry_run:
            self.log(f"dry run: would servo home from q={np.round(q, 4).tolist()} to {list(self.cfg.arm.home_q)}")
        for _ in range(n_max):
            if np.abs(home - q).max() < self.cfg.arm.home_tolerance_rad or self.dry_run:
                break
            q_safe, _ = self.safety.filter(q, home)
            self._command(q_safe, None)
            q = self.arm.q()
        else:
            raise HardwareError(f"arm: did not reach home within {n_max / self.cfg.control_hz:.1f} s (off by "
                                f"{np.abs(home - q).max():.3f} rad); check arm.home_q, the safety limits and the pendant.")
        self._command(q if self.dry_run else self.safety.filter(q, home)[0], 0.0)

    def emergency_stop(self, why: str) -> None:
        """servoStop + stopScript, gripper left as it is, and a message saying so."""
        if self._stopped:
            return
        self._stopped = True
        failed = self.arm.stop()
        extra = f" ({'; '.join(failed)} failed: use the pendant's stop)" if failed else ""
        self.log(f"stopped the arm (servoStop, stopScript) after {why}; the gripper was left as it is{extra}.")

    # -- sim.Env interface ---------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
        """Home the arm, open the gripper, let the operator set the scene; the seed is only recorded."""
        if self._stopped:
            raise UserError("the arm was stopped after an error; fix the cause and rerun the command.")
        try:
            self._go_home()
            self.keys.wait_line(f"Set up the scene for '{self.task}', then press Enter "
                                f"(during the episode: s = success, f = failure).", self.arm.keepalive)
            obs, _ = self._observe()
        except BaseException as e:
            self.emergency_stop(type(e).__name__ if not str(e) else str(e))
            raise
        self._steps, self._done, self._clipped_total = 0, False, 0
        self._obs_time = time.monotonic()
        return obs, {"success": False, "seed": seed}

    def step(self, action: Any) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        """One 1/control_hz period: safety-filter the action, send it, read every sensor."""
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (7,) or not np.isfinite(a).all():
            raise ValueError(f"action must be 7 finite numbers (6 joint targets in rad + gripper in [0, 1]), "
                             f"got shape {a.shape}")
        if self._done:
            raise RuntimeError("step() called before reset() or after the episode ended")
        info: dict[str, Any] = {"success": False, "deadline_missed": False, "limits": []}
        try:
            q_now = self.arm.q()
            waited = time.monotonic() - self._obs_time
            if self.safety.late(waited):
                # A late action was computed from a stale observation: hold, report, observe afresh.
                info["deadline_missed"] = True
                self.log(f"policy action came {waited * 1e3:.0f} ms after the observation (deadline "
                         f"{self.cfg.safety.action_deadline_s * 1e3:.0f} ms); holding position this step.")
                q_safe, gripper = q_now, None
            else:
                q_safe, info["limits"] = self.safety.filter(q_now, a[:6])
                gripper = float(a[6])
            self._confirm(f"first policy target {np.round(q_safe, 3).tolist()}")
            obs, tactile = self._command(q_safe, gripper, observe=True)
            info["commanded"] = q_safe.tolist()
            self._steps += 1
            reason = self.safety.overload(tactile, self.arm.tcp_force())
            if reason is None and self.arm.protective_stop():
                reason = "the controller reports a protective or emergency stop"
            terminated = truncated = False
            if reason is not None:
                # servoStop only: the script keeps running, so the next reset() can home the arm again.
                self.arm.servo_stop()
                self.log(f"stopped the motion: {reason}; the gripper was left as it is.")
                info["stop_reason"] = reason
                terminated = True
            else:
                mark = self.keys.poll()
                if mark in ("s", "f"):
                    info["success"], terminated = mark == "s", True
                elif self._steps >= self.cfg.max_steps:
                    truncated = True
                    reply = self.keys.wait_line("Time is up. Was the episode a success? [y/N] ", self.arm.keepalive)
                    info["success"] = reply in ("y", "yes")
        except BaseException as e:
            self.emergency_stop(str(e) or type(e).__name__)
            raise
        self._done = terminated or truncated
        # The keys sim.Env reports too, so the same rollout and result code reads both.
        self._clipped_total += len(info["limits"])
        info.update(failed=bool(terminated and not info["success"]), clipped=len(info["limits"]),
                    clipped_total=self._clipped_total, steps=self._steps)
        self._obs_time = time.monotonic()
        return obs, float(info["success"]), terminated, truncated, info

    def close(self) -> None:
        """Stop the arm and release the parts connected here (the gripper keeps its position)."""
        arm = getattr(self, "arm", None)
        if arm is not None:
            arm.stop()
        for part in reversed(self._owned):
            try:
                part.close()
            except Exception as e:  # releasing the rest matters more than this one
                self.log(f"closing {type(part).__name__} failed: {e}")
        self._owned.clear()


# ---------------------------------------------------------------------------------------------
# commands: robot-check, calibrate-tactile, recording
# ---------------------------------------------------------------------------------------------
def format_table(rows: list[dict[str, str]]) -> str:
    """Rows of equal keys -> an aligned text table."""
    keys = list(rows[0])
    widths = [max(len(k), *(len(str(r[k])) for r in rows)) for k in keys]
    lines = ["  ".join(k.ljust(w) for k, w in zip(keys, widths)), "  ".join("-" * w for w in widths)]
    lines += ["  ".join(str(r[k]).ljust(w) for k, w in zip(keys, widths)) for r in rows]
    return "\n".join(lines)


def _map_summary(m: np.ndarray) -> str:
    return f"min {m.min():.0f} max {m.max():.0f} mean {m.mean():.0f}"


def robot_check(cfg: RobotConfig, *, arm: Arm | None = None, gripper: Gripper | None = None,
                tactile: TactilePads | None = None, cameras: Cameras | None = None,
                log: Callable[[str], None] = print) -> list[dict[str, str]]:
    """Connect to every part, read one frame of each, move nothing; print and return a status table.

    Parts not passed in are connected from cfg (the arm read-only: no control script is started,
    the gripper is not activated). Any unreachable part -> UserError naming it and its address,
    after the whole table is printed.
    """
    rows: list[dict[str, str]] = []
    opened: list[Any] = []  # parts connected here; parts passed in belong to the caller

    def own(part: Any) -> Any:
        opened.append(part)
        return part

    def check(part: str, address: str, probe: Callable[[], str]) -> None:
        try:
            detail, status = probe(), "ok"
        except UserError as e:
            detail, status = str(e), "FAILED"
        rows.append({"part": part, "address": address, "status": status, "detail": detail})

    def arm_probe() -> str:
        a = arm or own(Arm.connect(cfg.arm, cfg.control_hz, read_only=True))
        q, pose = a.q(), a.tcp_pose()
        fk_err = np.linalg.norm(SafetyLayer(cfg.safety, cfg.arm).tcp(q) - pose[:3]) * 1e3
        f = np.linalg.norm(a.tcp_force()[:3])
        # A large FK error means arm.tcp_offset_m / the DH table disagree with the pendant's TCP:
        # the workspace box would then be checked at the wrong place.
        return (f"q={np.round(q, 3).tolist()} tcp={np.round(pose[:3], 3).tolist()} m, |F|={f:.1f} N, "
                f"kinematics vs controller TCP {fk_err:.0f} mm")

    def gripper_probe() -> str:
        g = gripper or own(Gripper(cfg.gripper, cfg.arm.ip).connect())
        st = g.status()
        return (f"STA={st['STA']} ({'active' if st['STA'] == 3 else 'not activated'}) OBJ={st['OBJ']} "
                f"({Gripper.OBJ_NAMES.get(st['OBJ'], '?')}) FLT={st['FLT']} POS={st['POS']} opening={g.opening():.2f}")

    def tactile_probe() -> str:
        t = tactile or own(TactilePads(cfg.tactile).connect())
        raw = t.read_raw()
        cal = Path(cfg.tactile.calibration_file)
        note = f"calibration {cal}" if cal.is_file() else f"NOT calibrated ({cal} missing)"
        return f"left 7x4 {_map_summary(raw[0])}; right 7x4 {_map_summary(raw[1])}; {note}"

    def cameras_probe() -> str:
        c = cameras or own(Cameras(cfg.cameras, cfg.image_size).connect())
        images = c.read()
        return f"external + wrist frames -> {list(images.shape)} uint8 (requested {cfg.cameras.width}x{cfg.cameras.height})"

    try:
        check("arm", f"{cfg.arm.ip}:{RTDE_PORT}", arm_probe)
        check("gripper", f"{cfg.arm.ip}:{cfg.gripper.port}", gripper_probe)
        check("tactile", f"{cfg.tactile.left_port}#{cfg.tactile.left_finger}, "
                         f"{cfg.tactile.right_port}#{cfg.tactile.right_finger}", tactile_probe)
        check("cameras", f"serials {cfg.cameras.external_serial or '?'}, {cfg.cameras.wrist_serial or '?'}", cameras_probe)
    finally:
        for part in opened:
            try:
                part.close()  # a read-only Arm has no control interface, so closing it stops nothing
            except Exception:
                pass  # the check is over; a part that fails to close is reported by its row already
    log(format_table(rows))
    failed = [r for r in rows if r["status"] != "ok"]
    if failed:
        raise UserError("cannot use " + "; ".join(f"{r['part']} at {r['address']}" for r in failed)
                        + " (see the table above); fix those parts and rerun robot-check.")
    return rows


def calibrate_tactile(cfg: RobotConfig, out_path: str | Path | None = None, *, tactile: TactilePads | None = None,
                      log: Callable[[str], None] = print) -> TactileCalibration:
    """Record the no-contact baseline of both pads and write the calibration file RealEnv needs.

    baseline = per-taxel mean over calibration_frames fresh frames; scale = full_scale_counts for
    every taxel (a per-taxel gain from a reference weight is not measured here).
    """
    out = Path(out_path or cfg.tactile.calibration_file)
    pads = tactile or TactilePads(cfg.tactile).connect()
    try:
        n = cfg.tactile.calibration_frames
        log(f"recording {n} frames of the tactile pads; nothing may touch them.")
        frames = []
        for _ in range(n):
            frames.append(pads.read_raw())
            time.sleep(max(cfg.tactile.update_period_ms, 1) / 1000.0)  # wait for the next autosend frame
        stack = np.stack(frames)  # [N, 2, 7, 4]
    finally:
        if tactile is None:
            pads.close()
    cal = TactileCalibration(baseline=stack.mean(0), scale=np.full(stack.shape[1:], cfg.tactile.full_scale_counts,
                                                                    dtype=np.float32),
                             noise_std=stack.std(0), pads=_pad_ids(cfg.tactile), frames=n,
                             created=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"))
    noisy = float(cal.noise_std.max()) / cfg.tactile.full_scale_counts
    if noisy > 0.05:
        log(f"warning: a taxel varied by {noisy:.0%} of full scale during calibration; if something touched the "
            f"pads, rerun calibrate-tactile.")
    cal.save(out)
    log(f"wrote tactile calibration to {out} (baseline left {_map_summary(cal.baseline[0])}, "
        f"right {_map_summary(cal.baseline[1])}).")
    return cal


def record_demos(cfg: RobotConfig, task: str, episodes: int, out: str | Path, *, mode: str = "freedrive",
                 dry_run: bool = False, yes: bool = False, arm: Arm | None = None, gripper: Gripper | None = None,
                 tactile: TactilePads | None = None, cameras: Cameras | None = None, keys: OperatorKeys | None = None,
                 save: Callable[[Path, dict], None] | None = None, log: Callable[[str], None] = print) -> list[Path]:
    """Record `episodes` human demonstrations of `task` into `out`, at control_hz, in the training format.

    mode "freedrive": the arm is hand-guided (teachMode); the action is the next measured joint
    position and the operator opens/closes the gripper with `o` / `c`. mode "external": another
    program (e.g. a GELLO rig) drives arm and gripper; the arm is opened read-only and the action is
    the next commanded joint position (getTargetQ). In both the gripper command is the gripper's next
    reported opening. `episodes` counts successful demonstrations, those already in `out` included
    (rerun to resume); failed and interrupted ones are written too (data.index_folder leaves them out
    of training). The seed of an episode is its index. dry_run: record but write nothing and enable
    no freedrive. Returns the paths written.
    """
    if mode not in ("freedrive", "external"):
        raise UserError(f"recording mode '{mode}' is unknown; use 'freedrive' or 'external'.")
    import data  # lazily: its episode naming and format

    save = save or data.save_episode
    out = Path(out)

    def path_of(index: int) -> Path:
        return out / data.episode_name(task, index)

    def done() -> int:
        eps = [data.load_episode(f, keys=("state",)) for f in sorted(out.glob(f"{task}_*.npz"))]
        return sum(bool(e["success"]) and not bool(e["interrupted"]) for e in eps)

    instruction = cfg.instruction(task)
    keys = keys or OperatorKeys(out=log)
    safety = SafetyLayer(cfg.safety, cfg.arm)
    calibration = TactileCalibration.load(cfg.tactile.calibration_file, cfg.tactile) if tactile is None else None
    parts: list[Any] = []  # parts connected here; parts passed in belong to the caller
    written: list[Path] = []

    def own(part: Any) -> Any:
        parts.append(part)
        return part

    try:
        tactile = tactile or own(TactilePads(cfg.tactile, calibration).connect())
        arm = arm or own(Arm.connect(cfg.arm, cfg.control_hz, read_only=dry_run or mode == "external"))
        gripper = gripper or own(Gripper(cfg.gripper, cfg.arm.ip).connect())
        cameras = cameras or own(Cameras(cfg.cameras, cfg.image_size).connect())
        if mode == "freedrive" and not dry_run:
            if not yes and keys.wait_line("Freedrive will release the arm to your hand and may activate the gripper. "
                                          "Type 'yes' to continue: ", arm.keepalive) != "yes":
                raise UserError("freedrive was not confirmed; rerun and type 'yes' at the prompt (or pass --yes).")
            gripper.activate()
        index, successes = 0, done() if out.is_dir() else 0
        while successes < episodes:
            while path_of(index).exists():
                index += 1
            path = path_of(index)
            line = keys.wait_line(f"{task}: {successes}/{episodes} successful demonstrations; next {path.name}: set up "
                                  f"the scene, press Enter to start, 'q' + Enter to stop.", arm.keepalive)
            if line == "q":
                break
            frames: dict[str, list] = {"images": [], "state": [], "tactile": [], "command": []}
            try:
                result = _record_one(cfg, mode, dry_run, arm, gripper, tactile, cameras, keys, safety, frames, log)
            except BaseException as e:
                # Ctrl-C, a lost part or a bug: stop first, then keep what was recorded.
                failed = arm.stop()
                episode = _episode(frames, task, instruction, index, False, True)
                kept = f"saved {len(episode['actions'])} steps to {path} as interrupted" if episode and not dry_run \
                    else "nothing was saved"
                log(f"recording interrupted ({str(e) or type(e).__name__}); stopped the arm (servoStop, stopScript), "
                    f"the gripper was left as it is{'; ' + ', '.join(failed) + ' failed' if failed else ''}; {kept}.")
                if episode and not dry_run:
                    save(path, episode)
                raise
            if result is None:
                continue
            episode = _episode(frames, task, instruction, index, result, False)
            if episode is None:
                continue
            if dry_run:
                log(f"dry run: would write {path} ({len(episode['actions'])} steps, success={episode['success']}).")
            else:
                save(path, episode)
                written.append(path)
                successes += episode["success"]
                log(f"wrote {path} ({len(episode['actions'])} steps, success={episode['success']}).")
            index += 1
            if dry_run:
                break
    finally:
        for part in reversed(parts):
            try:
                part.close()
            except Exception as e:  # keep releasing the others
                log(f"closing {type(part).__name__} failed: {e}")
    return written


def _record_one(cfg: RobotConfig, mode: str, dry_run: bool, arm: Arm, gripper: Gripper, tactile: TactilePads,
                cameras: Cameras, keys: OperatorKeys, safety: SafetyLayer, frames: dict[str, list],
                log: Callable[[str], None]) -> bool | None:
    """Record one episode into `frames` at control_hz; returns success, or None when the operator discarded it."""
    log("recording: s = success, f = failure, d = discard" + (", o / c = open / close gripper" if mode == "freedrive" else ""))
    freedrive = mode == "freedrive" and not dry_run
    if freedrive:
        arm.teach_mode(True)
    try:
        for _ in range(cfg.max_steps + 1):
            t0 = time.perf_counter()
            q = arm.q()
            command_q = arm.target_q() if mode == "external" else q
            opening = gripper.opening()
            obs_tactile, norm = tactile.read()
            frames["images"].append(cameras.read())
            frames["state"].append(np.concatenate([q, [opening]]).astype(np.float32))
            frames["tactile"].append(obs_tactile)
            frames["command"].append(np.concatenate([command_q, [opening]]).astype(np.float32))
            arm.keepalive()
            reason = safety.overload(norm, arm.tcp_force())
            if reason is not None:
                log(f"episode ended: {reason}; recorded as a failure.")
                return False
            mark = keys.poll()
            if mark in ("s", "f"):
                return mark == "s"
            if mark == "d":
                log("episode discarded.")
                return None
            if mark in ("o", "c") and mode == "freedrive":
                if dry_run:
                    log(f"dry run: would {'open' if mark == 'o' else 'close'} the gripper")
                else:
                    gripper.move(0.0 if mark == "o" else 1.0)
            time.sleep(max(0.0, t0 + 1.0 / cfg.control_hz - time.perf_counter()))
        log(f"episode reached max_steps={cfg.max_steps}; recorded as a failure.")
        return False
    finally:
        if freedrive:
            try:
                arm.teach_mode(False)
            except Exception as e:  # the link may be gone; the caller stops the arm anyway
                log(f"ending freedrive failed: {e}")


def _episode(frames: dict[str, list], task: str, instruction: str, index: int, success: bool,
             interrupted: bool) -> dict | None:
    """Frames -> episode dict; action_t = commanded position and gripper opening at t + 1. None if < 2 frames."""
    T = len(frames["state"]) - 1
    if T < 1:
        return None
    command = np.stack(frames["command"])  # [T+1, 7]
    return {"images": np.stack(frames["images"][:T]).astype(np.uint8),  # [T, 2, 3, H, W]
            "state": np.stack(frames["state"][:T]),  # [T, 7]
            "actions": command[1:].astype(np.float32),  # [T, 7]
            "tactile": np.stack(frames["tactile"][:T]).astype(np.float32),  # [T, 2, 7, 4]
            "task": task, "instruction": instruction, "seed": index, "success": bool(success), "env": "real",
            "interrupted": bool(interrupted)}
