"""The real cell: UR7e + Robotiq 2F-85 + two Robotiq TSF-85 pads + two RealSense D455f, behind `sim.Env`'s interface.

Holds the cell's config (`RobotConfig`, `SafetyConfig`, `load_robot_config`), the safety layer, the
operator's keys and `RealEnv`. The part drivers and their config sections are in `robot_drivers.py`;
the commands built on this module (robot-check, calibrate-tactile, recording) are in `robot_tools.py`.

Follows the paper's platform (Sec. IV-A: UR7e, 2F-85 with TSF-85 sensors on both fingers, one fixed
and one wrist D455f, data at 60 Hz). `RealEnv` offers exactly `sim.Env`'s interface, so collection,
training and evaluation run the same code in simulation and on hardware (shape letters: the glossary
at the top of foretac.py):

    obs = {"images":      uint8   [V, C, Hi, Wi]  (external, wrist), RGB
           "state":       float32 [S]             6 joint positions (rad) + gripper opening (0 open .. 1 closed)
           "tactile":     float32 [F, 7, 4]       (left, right) pads, normalized pressure in [0, 1]
           "instruction": str}
    action = float [A]: 6 absolute joint targets (rad) + gripper command (0 open .. 1 closed)

      policy ──action──> SafetyLayer ──q_safe──> Arm (servoJ, 60 Hz) ───┐
         ^               (clip, rate-limit,      Gripper (URCap socket)  │  the cell
         │                overload, deadline)                            │
         └──obs── Cameras (pyrealsense2) + TactilePads (pyrobotiqtactile) + Arm/Gripper state

Design choices:
- Every part can be passed in already built (`RealEnv(cfg, arm=..., gripper=..., tactile=..., cameras=...)`),
  which is how the tests run the gripper against a URCap-protocol server on loopback, the pads
  against a fake TSF-85 on a pseudo-terminal and the arm against an object with `ur_rtde`'s method names.
- `SafetyLayer` is pure logic (no I/O): joint limits, a TCP workspace box (forward kinematics from
  `kinematics.py` with the configured DH table, so the check costs no round trip to the controller),
  a per-period joint step limit, tactile and TCP-force overload. Every command `RealEnv` sends
  (homing and rollouts) goes through `filter` and is followed by the overload and protective-stop
  checks. Recording sends no joint commands (a person or a rig moves the arm), so there the same
  limits are only watched on the measured state (`state_violation`, `robot_tools.record_demos`).
- A failed part is a `robot_drivers.HardwareError` (a `UserError`: one sentence, exit status 2, no
  traceback). On any exception in `reset()` / `step()`, and in `close()` (which every caller runs in
  a `finally`), the arm gets `servoStop` + `stopScript`; the gripper is left as it is, so a grasped
  object is not dropped.
"""
from __future__ import annotations

import math
import queue
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

import kinematics
from common import INSTRUCTIONS, UserError, from_dict, load_yaml
from robot_drivers import (Arm, ArmConfig, CameraConfig, Cameras, Gripper, GripperConfig, HardwareError,
                           TactileCalibration, TactileConfig, TactilePads)


# ---------------------------------------------------------------------------------------------
# configuration
# ---------------------------------------------------------------------------------------------
# The ranges a safety value must lie in; a value outside is a typo or would switch its rule off.
JOINT_SPEED_LIMIT = math.pi  # rad/s, UR7e datasheet: 180 deg/s on every joint (as sim.SimConfig.joint_speed_limit)
RTDE_MAX_HZ = 500.0  # the e-Series RTDE interface runs at up to 500 Hz
BOX_REACH_M = 1.5  # |box face| from the base: a UR7e (0.85 m reach) with a gripper reaches nothing beyond
TCP_FORCE_MAX_N = 250.0  # a larger limit is taken for a typo: the 7.5 kg payload weighs 74 N, the default is 60 N
DEADLINE_MAX_S = 1.0  # an observation older than this is stale for any contact task
TSF85_MAX_COUNTS = 65535  # the TSF-85 reports 16-bit counts: no normalized taxel can exceed 65535 / full_scale_counts
BOX_TOLERANCE_M = 1e-4  # how far a commanded TCP may end outside the workspace box (SafetyLayer.filter)


def _check_finite_range(name: str, value: float, high: float, unit: str) -> None:
    """ValueError naming safety.`name` unless 0 < value <= high (NaN and inf fail)."""
    if not (math.isfinite(value) and 0 < value <= high):
        raise ValueError(f"safety.{name}={value} must be a finite number above 0 and at most {high:g} {unit}")


@dataclass
class SafetyConfig:
    """Limits enforced on every command (none of this is optional).

    joint_min / joint_max (rad, within the UR7e's ranges in kinematics.JOINT_LIMITS) and the TCP box
    (m, robot base frame as on the pendant, faces within BOX_REACH_M of the base): a target outside
    is clipped. max_joint_step_rad: largest change of any joint per control period (0.01 rad at
    60 Hz = 0.6 rad/s; at most JOINT_SPEED_LIMIT / control_hz, checked by RobotConfig).
    tactile_overload: any normalized taxel above this stops the motion. tcp_force_limit_n: |F_xyz|
    from getActualTCPForce above this stops the motion. action_deadline_s: a step() arriving later
    than this after the previous observation holds position instead of executing a stale action.
    Every value must be finite and in its range: a NaN would silently turn its rule off.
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
        for name, n in (("joint_min", 6), ("joint_max", 6), ("tcp_box_min", 3), ("tcp_box_max", 3)):
            values = getattr(self, name)
            if len(values) != n:
                raise ValueError(f"safety.{name} must have {n} entries, got {len(values)}")
            if not all(math.isfinite(v) for v in values):
                raise ValueError(f"safety.{name}={list(values)} must hold finite numbers")
        for i, (lo, hi) in enumerate(zip(self.joint_min, self.joint_max)):
            low, high = kinematics.JOINT_LIMITS[i]
            if not low <= lo < hi <= high:
                raise ValueError(f"safety.joint_min[{i}]={lo} and safety.joint_max[{i}]={hi} must satisfy "
                                 f"{low:.4f} <= joint_min < joint_max <= {high:.4f} rad (the UR7e's range of joint {i})")
        for i, (lo, hi) in enumerate(zip(self.tcp_box_min, self.tcp_box_max)):
            if not -BOX_REACH_M <= lo < hi <= BOX_REACH_M:
                raise ValueError(f"safety.tcp_box_min[{i}]={lo} and safety.tcp_box_max[{i}]={hi} must satisfy "
                                 f"{-BOX_REACH_M} <= min < max <= {BOX_REACH_M} m")
        if not (math.isfinite(self.max_joint_step_rad) and self.max_joint_step_rad > 0):
            raise ValueError(f"safety.max_joint_step_rad={self.max_joint_step_rad} must be a finite number above 0")
        if not (math.isfinite(self.tactile_overload) and self.tactile_overload > 0):
            raise ValueError(f"safety.tactile_overload={self.tactile_overload} must be a finite number above 0")
        _check_finite_range("tcp_force_limit_n", self.tcp_force_limit_n, TCP_FORCE_MAX_N, "N")
        _check_finite_range("action_deadline_s", self.action_deadline_s, DEADLINE_MAX_S, "s")


@dataclass
class RobotConfig:
    """The whole cell. control_hz: the paper's 60 Hz. image_size: (Hi, Wi) of the model's images, the
    same as the simulator's (64 x 64 by default). instructions: task name -> language instruction,
    by default the simulator's sentences (common.INSTRUCTIONS), so a policy trained in sim hears the
    same words. max_steps: episode length before truncation (the operator may end it earlier)."""

    arm: ArmConfig = field(default_factory=ArmConfig)
    gripper: GripperConfig = field(default_factory=GripperConfig)
    tactile: TactileConfig = field(default_factory=TactileConfig)
    cameras: CameraConfig = field(default_factory=CameraConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    control_hz: float = 60.0
    image_size: tuple[int, int] = (64, 64)
    max_steps: int = 1800
    instructions: dict[str, str] = field(default_factory=lambda: dict(INSTRUCTIONS))

    def __post_init__(self) -> None:
        if not (math.isfinite(self.control_hz) and 0 < self.control_hz <= RTDE_MAX_HZ):
            raise ValueError(f"control_hz={self.control_hz} must be a finite number above 0 and at most "
                             f"{RTDE_MAX_HZ:g} Hz (the RTDE interface's rate)")
        if self.max_steps < 1 or min(self.image_size) < 1:
            raise ValueError("max_steps and image_size must be positive")
        s = self.safety
        if s.action_deadline_s >= 1.0 / self.arm.watchdog_hz:
            raise ValueError(f"safety.action_deadline_s={s.action_deadline_s} must be shorter than the "
                             f"RTDE watchdog period 1/arm.watchdog_hz={1.0 / self.arm.watchdog_hz:.3g} s")
        if s.max_joint_step_rad * self.control_hz > JOINT_SPEED_LIMIT:
            raise ValueError(f"safety.max_joint_step_rad={s.max_joint_step_rad} at control_hz={self.control_hz:g} is "
                             f"{s.max_joint_step_rad * self.control_hz:.3g} rad/s, above the UR7e's joint speed limit "
                             f"pi rad/s; use at most {JOINT_SPEED_LIMIT / self.control_hz:.4g}")
        if s.tactile_overload * self.tactile.full_scale_counts >= TSF85_MAX_COUNTS:
            raise ValueError(f"safety.tactile_overload={s.tactile_overload} can never trigger: the TSF-85's 16-bit "
                             f"counts reach at most {TSF85_MAX_COUNTS / self.tactile.full_scale_counts:.3g} in units "
                             f"of tactile.full_scale_counts={self.tactile.full_scale_counts:g}")
        home = self.arm.home_q
        if not all(lo <= h <= hi for lo, h, hi in zip(s.joint_min, home, s.joint_max)):
            raise ValueError(f"arm.home_q={list(home)} must lie within safety.joint_min / safety.joint_max, "
                             f"or homing could never reach it")
        if SafetyLayer(s, self.arm).box_violation(np.array(home)) > 0:
            raise ValueError(f"arm.home_q={list(home)} puts the TCP outside safety.tcp_box_min / tcp_box_max, "
                             f"or homing could never reach it")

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
# safety (pure logic)
# ---------------------------------------------------------------------------------------------
class SafetyLayer:
    """Turns a requested joint target into one that is safe to send, and spots overloads. No I/O."""

    def __init__(self, safety: SafetyConfig, arm: ArmConfig):
        self.cfg = safety
        self.arm = arm
        self.jmin, self.jmax = np.array(safety.joint_min), np.array(safety.joint_max)
        self.box_min, self.box_max = np.array(safety.tcp_box_min), np.array(safety.tcp_box_max)

    def tcp(self, q: np.ndarray) -> np.ndarray:
        """TCP position [3] of q from the configured kinematics."""
        return kinematics.tcp_position(q, self.arm.dh_a, self.arm.dh_d, self.arm.dh_alpha, self.arm.tcp_offset_m)

    def box_violation(self, q: np.ndarray) -> float:
        """Distance (m) of q's TCP outside the workspace box; 0 inside."""
        p = self.tcp(q)
        return float(np.linalg.norm(np.maximum(self.box_min - p, 0) + np.maximum(p - self.box_max, 0)))

    def filter(self, q_now: np.ndarray, q_target: np.ndarray) -> tuple[np.ndarray, list[str]]:
        """Safe joint target [6] for this period from the measured q_now [6], and the names of the limits
        that changed it: joint limits clip the target, the rate limit clips the step, the box cuts it.

        Box rule: the target's TCP may end at most `bound = max(BOX_TOLERANCE_M, box_violation(q_now))`
        outside the box. From inside (or within the tolerance) a target is therefore never more than
        BOX_TOLERANCE_M outside, however long the episode: the bound is absolute, not relative to
        the last step, so nothing accumulates. From further outside (started there, or pushed out)
        a target is never further out than the arm is now: it may come back or hold, not go further.
        The guarantee is on the commanded targets through the configured kinematics; the measured
        TCP adds servoJ's tracking error and the kinematics' error (robot-check prints the latter).
        """
        if not (np.isfinite(q_now).all() and np.isfinite(q_target).all()):
            raise ValueError(f"safety filter needs finite joint positions, got q_now={np.asarray(q_now).tolist()} "
                             f"and target={np.asarray(q_target).tolist()}")
        notes = []
        q = np.clip(q_target, self.jmin, self.jmax)
        if not np.allclose(q, q_target):
            notes.append("joint limits")
        dq = q - q_now
        step = self.cfg.max_joint_step_rad
        if np.abs(dq).max() > step:
            dq = np.clip(dq, -step, step)
            notes.append("rate limit")
        bound = max(BOX_TOLERANCE_M, self.box_violation(q_now))
        q_safe = q_now + dq
        if self.box_violation(q_safe) > bound:
            # The largest fraction of this (short) step that keeps the TCP within bound, by bisection.
            # Only fractions that passed the check are kept (the fraction 0, holding q_now, always
            # does), so the result is within bound even where the TCP does not move monotonically.
            lo, hi, q_safe = 0.0, 1.0, np.array(q_now, dtype=np.float64)
            for _ in range(12):
                mid = 0.5 * (lo + hi)
                q_mid = q_now + mid * dq
                if self.box_violation(q_mid) <= bound:
                    lo, q_safe = mid, q_mid
                else:
                    hi = mid
            notes.append("tcp box")
        return q_safe, notes

    def state_violation(self, q: np.ndarray) -> str | None:
        """Which limit the *measured* joint positions q [6] break (joint limits, the box beyond
        BOX_TOLERANCE_M), or None: the check for motion this program does not command (recording)."""
        if not np.isfinite(q).all():
            return f"the arm reported non-finite joint positions {np.asarray(q).tolist()}"
        out = np.flatnonzero((q < self.jmin) | (q > self.jmax))
        if len(out):
            i = int(out[0])
            name, limit = ("joint_min", self.jmin[i]) if q[i] < self.jmin[i] else ("joint_max", self.jmax[i])
            return f"joint {i} at {q[i]:.3f} rad is beyond safety.{name}[{i}]={limit:g}"
        v = self.box_violation(q)
        if v > BOX_TOLERANCE_M:
            return f"the TCP is {v * 1e3:.1f} mm outside the workspace box (safety.tcp_box_min / tcp_box_max)"
        return None

    def overload(self, tactile: np.ndarray, wrench: np.ndarray) -> str | None:
        """Reason to stop (tactile [F, 7, 4] unclipped normalized, wrench [6] N/Nm), or None.
        A non-finite reading is a reason too: NaN compares false against any limit."""
        if not np.isfinite(tactile).all():
            return "tactile: a taxel reading is not finite"
        peak = float(tactile.max())
        if peak > self.cfg.tactile_overload:
            side, r, c = np.unravel_index(int(tactile.argmax()), tactile.shape)
            return (f"tactile overload: {('left', 'right')[side]} pad taxel (row {r}, col {c}) at {peak:.2f} "
                    f"> safety.tactile_overload={self.cfg.tactile_overload}")
        force = float(np.linalg.norm(np.asarray(wrench, dtype=float)[:3]))
        if not math.isfinite(force):
            return "the controller's TCP force reading is not finite"
        if force > self.cfg.tcp_force_limit_n:
            return f"TCP force {force:.1f} N > safety.tcp_force_limit_n={self.cfg.tcp_force_limit_n} N"
        return None

    def late(self, waited_s: float) -> bool:
        """True when an action arrived after the deadline and must not be executed."""
        return waited_s > self.cfg.action_deadline_s


# ---------------------------------------------------------------------------------------------
# operator input
# ---------------------------------------------------------------------------------------------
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
    Whoever creates a RealEnv closes it in a `finally`: `close()` stops the arm.
    grip_command_state: append the gripper command in force, as last sent on the POS grid (0 before any),
    to obs["state"], for a policy trained with `sim.SimConfig.grip_command_state`.
    """

    def __init__(self, cfg: RobotConfig, task: str = "peg", *, arm: Arm | None = None, gripper: Gripper | None = None,
                 tactile: TactilePads | None = None, cameras: Cameras | None = None, keys: OperatorKeys | None = None,
                 dry_run: bool = False, yes: bool = False, log: Callable[[str], None] = print,
                 grip_command_state: bool = False):
        self.cfg = cfg
        self.grip_command_state = grip_command_state  # obs["state"] gets the gripper command in force (S = 8)
        self._grip_cmd = 0.0
        self.task = task
        self.instruction = cfg.instruction(task)
        self.dry_run = dry_run
        self.log = log
        self.safety = SafetyLayer(cfg.safety, cfg.arm)
        self.keys = keys or OperatorKeys(out=log)
        self._confirmed = yes or dry_run
        self.max_steps = cfg.max_steps  # as sim.Env.max_steps
        self._steps, self._done, self._stopped, self._obs_time, self._clipped_total = 0, True, False, 0.0, 0
        self._closed = False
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
        """(obs, unclipped normalized tactile [F, 7, 4]) read from every sensor now."""
        q = self.arm.q()
        tactile, tactile_raw = self.tactile.read()
        state = [q, [self.gripper.opening()], [self._grip_cmd] if self.grip_command_state else []]
        state = np.concatenate(state).astype(np.float32)  # [S]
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
                self._grip_cmd = self.gripper.pos_to_command(self.gripper.move(gripper))  # as sent, on the POS grid
        result = self._observe() if observe else None
        self.arm.wait_period(t0)
        return result

    def _stop_reason(self, tactile_raw: np.ndarray) -> str | None:
        """Why the motion must stop now (tactile or TCP-force overload, protective stop), or None."""
        reason = self.safety.overload(tactile_raw, self.arm.tcp_force())
        if reason is None and self.arm.protective_stop():
            reason = "the controller reports a protective or emergency stop"
        return reason

    def _go_home(self) -> None:
        """Servo to cfg.arm.home_q through the safety layer (rate-limited, box, joint limits), then open
        the gripper. Before every period the stop checks of step() run on fresh readings; a stop reason
        is a UserError (reset() then sends servoStop + stopScript)."""
        home = np.array(self.cfg.arm.home_q)
        q = self.arm.q()
        self._confirm(f"to home {list(self.cfg.arm.home_q)}")
        # Bounded: the rate limit needs ceil(distance / step) periods; allow 2 s more to settle.
        n_max = int(np.abs(home - q).max() / self.cfg.safety.max_joint_step_rad) + int(2 * self.cfg.control_hz) + 1
        if self.dry_run:
            self.log(f"dry run: would servo home from q={np.round(q, 4).tolist()} to {list(self.cfg.arm.home_q)}")
        for _ in range(n_max):
            reason = self._stop_reason(self.tactile.read()[1])
            if reason is not None:
                raise UserError(f"homing stopped: {reason}; clear the contact (or the stop on the pendant) and rerun.")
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
        if self.arm.control is None:
            self.log(f"stopped after {why}; the arm was opened read-only, so no motion was sent that needs stopping.")
            return
        failed = self.arm.stop()
        extra = f" ({'; '.join(failed)} failed: use the pendant's stop)" if failed else ""
        self.log(f"stopped the arm (servoStop, stopScript) after {why}; the gripper was left as it is{extra}.")

    # -- sim.Env interface ---------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
        """Home the arm, open the gripper, let the operator set the scene; the seed is only recorded."""
        if self._closed:
            raise RuntimeError("reset() called after close()")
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
        """One 1/control_hz period: safety-filter the action, send it, read every sensor.

        Any exception, a bad action included, first stops the arm (servoStop + stopScript)."""
        info: dict[str, Any] = {"success": False, "deadline_missed": False, "limits": []}
        try:
            if self._done or self._closed:
                raise RuntimeError("step() called before reset(), after the episode ended or after close()")
            a = np.asarray(action, dtype=np.float64)
            if a.shape != (7,):
                raise ValueError(f"action must be 7 numbers (6 joint targets in rad + gripper in [0, 1]), "
                                 f"got shape {a.shape}")
            if not np.isfinite(a).all():
                raise UserError(f"the policy returned a non-finite action {a.tolist()}; check the checkpoint "
                                f"(a diverged training gives NaN actions) and rerun.")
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
            reason = self._stop_reason(tactile)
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
                    clipped_total=self._clipped_total, steps=self._steps,
                    tactile_bad_packets=dict(getattr(self.tactile, "bad_packets", {})))  # dropped for a wrong CRC
        self._obs_time = time.monotonic()
        return obs, float(info["success"]), terminated, truncated, info

    def close(self) -> None:
        """Stop the arm (servoStop + stopScript, a passed-in arm too) and release the parts connected here;
        the gripper keeps its position. Calling it again does nothing."""
        if self._closed:
            return
        self._closed = True
        arm = getattr(self, "arm", None)
        if arm is not None:
            failed = arm.stop()
            if failed:
                self.log(f"closing: {'; '.join(failed)} failed; use the pendant's stop.")
        for part in reversed(self._owned):
            try:
                part.close()
            except Exception as e:  # releasing the rest matters more than this one
                self.log(f"closing {type(part).__name__} failed: {e}")
        self._owned.clear()
