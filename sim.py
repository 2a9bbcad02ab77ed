"""The simulated robot cell: UR7e + 2F-85-like gripper + two 7x4 tactile pads, four contact-rich tasks.

Follows the paper's real cell (ForeTac-VLA Sec. IV-A, Fig. 2) in PyBullet (DIRECT mode, CPU). The tasks,
their hidden variables and the scripted controllers are in `tasks.py`; this module builds the cell around
them and steps it.

Design choices
- **Arm.** UR7e kinematics (= UR5e), the DH chain of `kinematics.py`; link masses `UR_MASSES`. Each URDF
  joint origin is one DH step (Tz(d) Tx(a) Rx(alpha)), so `tool0` is exactly the DH end frame and the
  forward kinematics equal the real arm's (base frame = UR's DH "base" frame, which ur_description's
  `base_link` is rotated pi about z from). Links are cylinders: the tiny renderer draws primitives cheaply.
  Joints are position servos (PyBullet motors) with the UR5e torque limits (150 / 150 / 150 / 28 / 28 / 28 N m)
  and the 180 deg/s speed limit.
- **Gripper.** Two prismatic fingers coupled by a gear constraint (ratio -1) so they stay symmetric like the
  2F-85 linkage; 85 mm stroke. The drive is a position command with a force cap that behaves like a spring:
  each control step the finger motor's force limit is set to twice `SimConfig.grip_force(|target - position|)`
  (capped): by default `grip_stiffness * |target - position|`, so a target 1 mm past the contact point
  squeezes each pad with ~1 N and a target 10 mm past it with ~10 N, while the motor stays an implicit
  (stable) constraint. `grip_spring_scale` bends that line (see `SimConfig.grip_force`).
  `grip_spring_scales` draws the spring per episode, so that one command does not always mean one force.
- **Tactile pads** (TSF-85-like, 22 x 37.5 mm, 7 rows along the finger x 4 columns across it, row 0 at the
  palm end, row 6 at the fingertip, column 0 at the finger's -x side). Reading = normal force per taxel /
  full-scale force (2 N), clipped to [0, 1]. The pad's total normal force is PyBullet's contact force on the
  finger; it is spread over the real contact area with a 2x2 grid of rays per taxel cast from 3 mm inside
  the finger through the pad surface, against the primitive shapes of the bodies touching that finger
  (analytic ray-box / ray-cylinder tests in numpy, see `TactilePads`): a ray whose hit lies within
  `tactile_proximity` (1 mm) of the surface, or behind it, gets a weight growing linearly with penetration,
  and each taxel gets the force share of its rays' weights. This is zero without contact, covers the whole
  touching face of a box (not its 4 contact points) and moves in steps of half a taxel (one sub-ray) as an
  object slides. Optional Gaussian noise (`tactile_noise`, default off).
  Pads are normal-pressure only, like the TSF-85: shear (an object's weight, a twist) is not measured.
- **Cameras.** External (fixed, front right, 0.55 m from the work area: ~1 cm per pixel at 64 x 64, every
  task's objects in view) and wrist (on the gripper, looking along the fingers); RGB, default 64 x 64,
  tiny renderer without shadows or segmentation (the cheap path).
- **Timing.** Physics 240 Hz, 4 substeps per control step: control, tactile and images at 60 Hz (paper).
- **Actions.** float [A] (A = 7) = 6 absolute joint-position targets (rad) + gripper command in [0 open, 1 closed];
  out-of-limit values are clipped and counted in `info["clipped"]`. A wrong shape or NaN/inf raises
  `ValueError` before anything is touched.
- **State.** float32 [S] (S = 7) = 6 joint positions (rad) + gripper closure in [0 open, 1 closed] (finger travel /
  42.5 mm), the same unit as the gripper command; `grip_command_state` appends the command in force (S = 8),
  `privileged_state` the hidden variable (last).
- **Episodes.** Every episode is fixed by its seed (one local `np.random.Generator`); it terminates on the
  task's success or irrecoverable failure and truncates at the task's step limit. Reward is 1 on the
  success step.
- **Friction.** Grasped parts and pads use PyBullet's friction anchors, which stop most of the creep that
  otherwise lets held objects slide out slowly; Bullet combines friction coefficients by multiplying.
  Table friction 0.6.
- **Conditions** (paper Sec. IV-D): `low_light` scales the images by 0.3 and adds Gaussian noise (sigma 6
  grey levels, the gain noise of a dark scene); `clutter` puts 4-7 static task-irrelevant objects into the
  workspace, around and between the task objects, about half of them look-alikes of the task's objects,
  never inside the room the task needs (`Task.keep_out`). Neither changes the hidden variables or the
  success check.

Every physical parameter is a field of `SimConfig` with the reason for its value. Imports `tasks.py`,
`kinematics.py` and `common.py`, nothing of the model (torch-free).
"""
from __future__ import annotations

import dataclasses
import math
import os
import tempfile
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from common import CONDITIONS, INSTRUCTIONS, TASKS, from_dict, load_yaml, tally
from kinematics import (FINGER_LENGTH, FINGER_THICK, JOINT_LIMITS, PALM_LENGTH, TCP_OFFSET, UR_A, UR_ALPHA, UR_D,
                        down_rotation, ur_ik)
from tasks import MODES, TASK_CLASSES, Expert, Task, _body, pb  # pb: pybullet, imported quietly by tasks.py


# ---------------------------------------------------------------------------------------------
# configuration
# ---------------------------------------------------------------------------------------------
@dataclass
class SimConfig:
    """Physical and task parameters of the cell; every field has a default and says why it has that value."""

    # timing (paper Sec. IV-A: everything recorded at 60 Hz)
    physics_hz: int = 240  # PyBullet's default step; stable for the contact stiffness used here
    control_hz: int = 60  # control, tactile and image rate of the paper
    solver_iterations: int = 50  # PyBullet default; at 30 the peg jams on the chamfer and grasps creep more
    # arm
    joint_speed_limit: float = math.pi  # rad/s, UR7e datasheet: 180 deg/s on every joint
    joint_torques: tuple[float, ...] = (150.0, 150.0, 150.0, 28.0, 28.0, 28.0)  # N m, UR5e/UR7e joint sizes
    # gripper (Robotiq 2F-85-like)
    stroke: float = 0.085  # m, 2F-85 full opening
    grip_stiffness: float = 1000.0  # N/m per finger: 1 N per pad for each mm the target lies past contact
    grip_spring_scale: float = 0.0  # m, lambda of the drive's spring (`grip_force`); 0 keeps it linear (k d).
    #   Above 0 the force grows exponentially with the overshoot d, k d_ref (e^(d/lambda) - 1) / (e^(d_ref/lambda) - 1):
    #   soft where the light chips are held and stiff near d_ref, so the window between a chip's holding and
    #   breaking force spans a similar stretch of command for every mass instead of 10x less for the lightest
    #   (the real 2F-85 squeezes with its set force, not with millimetres of command)
    grip_spring_ref: float = 0.01  # m, d_ref: the overshoot at which the exponential spring equals the linear one
    grip_spring_scales: tuple[float, ...] = ()  # m; when given, every episode draws its grip_spring_scale from
    #   these (uniformly, from its seed, on a stream of its own so that no other draw of the episode moves):
    #   a command then means a different force from episode to episode and only the pads say which; the
    #   experts but the oracle know only grip_spring_scale, the cell's nominal spring (tasks.Expert._grip_for)
    grip_force_cap: float = 30.0  # N per pad; well below the 2F-85's 235 N, enough for every task here
    finger_speed: float = 0.05  # m/s per finger (100 mm/s closing), within the 2F-85's 20-150 mm/s
    finger_friction: float = 1.0  # rubber pad on plastic/metal
    # tactile pads (TSF-85-like)
    pad_size: tuple[float, float] = (0.022, 0.0375)  # m, (across, along) the finger
    taxel_full_scale: float = 2.0  # N per taxel at reading 1.0: a 30 N grasp over ~15 taxels stays unsaturated
    tactile_proximity: float = 0.001  # m; surfaces this close to the pad count as touching (soft skin)
    tactile_noise: float = 0.0  # std of additive Gaussian noise on each reading (normalized units)
    # cameras
    camera_fov: float = 60.0  # deg, vertical field of view of both cameras (D455-like narrow crop)
    external_eye: tuple[float, float, float] = (0.80, -0.25, 0.40)  # m, external camera position: 0.55 m
    #   from the work area, so at 64 px one pixel is ~1 cm there and every task's objects stay in view
    external_target: tuple[float, float, float] = (0.49, 0.02, 0.04)  # m, the point it looks at
    low_light_gain: float = 0.3  # image scale in the low_light condition
    low_light_noise: float = 6.0  # grey levels, Gaussian noise in the low_light condition
    # object and start poses
    pose_scale: float = 1.0  # scales every per-episode pose offset (objects +-2-4 cm, start +-1-2 cm at 1):
    #   0 puts each task's objects and start pose at their nominal places, so only the hidden variable changes
    grip_command_state: bool = False  # append the gripper command in force (the last action's, 0..1) to
    #   obs["state"] (S = 8). The fingers stop at a grasped object, so the closure alone does not say how hard
    #   they squeeze; command minus closure does (the drive is a spring: force per pad = F(s/2 (cmd - closure)), `grip_force`).
    #   A real cell knows the command it sent last (the 2F-85 also echoes it, register PRE).
    privileged_state: bool = False  # a diagnostic, never the task: append the hidden variable, scaled to
    #   [-1, 1] (`Task.hidden_feature`), to obs["state"] (last, after the gripper command when that is on),
    #   to check whether a policy that is told it learns the oracle (the learner-capacity check)
    # peg
    peg_offset_range: tuple[float, float] = (0.0015, 0.004)  # m, |hidden hole offset|: > clearance, < chamfer
    peg_clearance: float = 0.0005  # m per side; tight fit, so a visible-pose insertion jams
    peg_clearance_x: float = 0.0005  # m per side across the closing axis (world x), where no offset is hidden;
    #   widening it leaves the touch-decided fit along y as it is (the chamfer already forgives ~3 mm of x aim)
    peg_chamfer: float = 0.005  # m, 45 deg chamfer width; catches the peg for every hidden offset
    peg_depth: float = 0.015  # m of insertion counted as success
    # chip
    chip_mass_range: tuple[float, float] = (0.02, 0.32)  # kg, log-uniform: 16x range of needed grip
    chip_mass_nominal: float = 0.08  # kg assumed without touch: geometric mean of the range
    chip_break_ratio: tuple[float, float] = (2.0, 3.0)  # breaking force / force needed to hold
    chip_friction: float = 0.5  # chip-pad friction; Coulomb grip per pad = m g / (2 mu)
    chip_creep_factor: float = 1.5  # holding force / Coulomb bound, measured for Bullet's creeping friction
    # cap
    cap_turns_range: tuple[float, float] = (0.5, 1.25)  # turns until the thread releases
    cap_turns_nominal: float = 0.75  # what a controller without touch assumes: a common 3/4-turn thread
    cap_pitch: float = 0.002  # m per turn (bottle thread)
    cap_friction_torque: float = 0.05  # N m of thread friction, well inside the grasp's torque capacity
    # wipe
    wipe_stiffness_range: tuple[float, float] = (250.0, 4000.0)  # N/m, log-uniform board mount stiffness
    wipe_stiffness_nominal: float = 1000.0  # N/m assumed without touch: geometric mean of the range
    wipe_force_band: tuple[float, float] = (2.5, 6.0)  # N, press force that wipes without damage
    wipe_fraction: float = 0.8  # of the 10 marks, for success
    # step limits (60 Hz): a few seconds each, paper-like short episodes
    max_steps: dict[str, int] = dataclasses.field(
        default_factory=lambda: {"peg": 360, "chip": 600, "cap": 600, "wipe": 540})

    # Every number must be finite; positions may have any sign, these may be zero, and every other
    # number (a mass, a length, a rate ...) must be > 0.
    _SIGNED = ("external_eye", "external_target")
    _MAY_BE_ZERO = ("pose_scale", "grip_spring_scale", "grip_spring_scales", "tactile_noise", "low_light_noise",
                    "finger_friction")

    def grip_force(self, overshoot: float) -> float:
        """N per pad that the gripper drive squeezes with when its target lies `overshoot` m (>= 0) past the
        contact, before the cap `grip_force_cap`: k d (k = grip_stiffness) with grip_spring_scale = 0, else
        k d_ref (e^(d/lambda) - 1) / (e^(d_ref/lambda) - 1) (lambda = grip_spring_scale, d_ref = grip_spring_ref),
        which tends to k d as lambda grows. `grip_overshoot` is its inverse."""
        d, k, lam, d_ref = max(overshoot, 0.0), self.grip_stiffness, self.grip_spring_scale, self.grip_spring_ref
        return float(k * d if lam == 0 else k * d_ref * math.expm1(d / lam) / math.expm1(d_ref / lam))

    def grip_overshoot(self, force: float) -> float:
        """m past the contact at which the gripper drive squeezes each pad with `force` N (>= 0): the
        inverse of `grip_force`."""
        f, k, lam, d_ref = max(force, 0.0), self.grip_stiffness, self.grip_spring_scale, self.grip_spring_ref
        return float(f / k if lam == 0 else lam * math.log1p(f * math.expm1(d_ref / lam) / (k * d_ref)))

    def grip_command(self, half_width: float, force: float) -> float:
        """Gripper command (0 open, 1 closed) that squeezes an object of this half width (m, along the
        closing axis) with `force` N per pad; above 1 when the stroke cannot reach that force."""
        return float((self.stroke / 2 - half_width + self.grip_overshoot(force)) / (self.stroke / 2))

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or f.name == "max_steps":
                continue
            for x in (v if isinstance(v, tuple) else (v,)):
                if f.name in self._SIGNED:
                    ok, need = math.isfinite(x), "finite"
                elif f.name in self._MAY_BE_ZERO:
                    ok, need = math.isfinite(x) and x >= 0, "finite and >= 0"
                else:
                    ok, need = math.isfinite(x) and x > 0, "finite and > 0"
                if not ok:
                    raise ValueError(f"{f.name}={v} must be {need}")
        if self.physics_hz % self.control_hz:
            raise ValueError(f"physics_hz={self.physics_hz} must be a multiple of control_hz={self.control_hz}")
        if len(self.joint_torques) != 6 or len(self.pad_size) != 2:
            raise ValueError("joint_torques needs 6 values (one per UR joint) and pad_size 2 (across, along)")
        if not self.camera_fov < 180:
            raise ValueError(f"camera_fov={self.camera_fov} must be below 180 degrees")
        if not (self.low_light_gain <= 1 and self.wipe_fraction <= 1):
            raise ValueError("low_light_gain and wipe_fraction must be at most 1")
        for name in ("peg_offset_range", "chip_mass_range", "chip_break_ratio", "cap_turns_range",
                     "wipe_stiffness_range", "wipe_force_band"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValueError(f"{name}={getattr(self, name)} must satisfy 0 < low <= high")
        if not self.peg_clearance < self.peg_offset_range[0]:
            raise ValueError(f"peg_clearance={self.peg_clearance} must be below the smallest hole offset "
                             f"{self.peg_offset_range[0]}, or a peg aimed at the visible hole slides in")
        if not self.peg_offset_range[1] < self.peg_chamfer:
            raise ValueError(f"peg_chamfer={self.peg_chamfer} must exceed the largest hole offset "
                             f"{self.peg_offset_range[1]}, or no search finds the hole")
        if not self.chip_break_ratio[0] > 1:
            raise ValueError(f"chip_break_ratio={self.chip_break_ratio} must start above 1, or a chip breaks "
                             f"before it is held")
        unknown = sorted(set(self.max_steps) - set(TASKS))
        if unknown:
            raise ValueError(f"max_steps has unknown tasks {unknown}; valid tasks are {', '.join(TASKS)}")
        if any(not (isinstance(n, int) and n >= 1) for n in self.max_steps.values()):
            raise ValueError(f"max_steps={self.max_steps} must give every task a whole number of steps >= 1")


def load_config(path: str | os.PathLike | None = None) -> SimConfig:
    """SimConfig from a flat YAML mapping (e.g. configs/sim.yaml); None gives the defaults.

    Unknown keys and wrong types are `common.UserError`s naming the key.
    """
    return SimConfig() if path is None else from_dict(SimConfig, load_yaml(path))


def segment_distance(p: Sequence[float], a: Sequence[float], b: Sequence[float]) -> float:
    """Distance on the table from point p to the segment a-b (a point when a == b), all (x, y)."""
    p, a, b = (np.asarray(v, np.float64) for v in (p, a, b))
    ab = b - a
    u = 0.0 if not ab.any() else float(np.clip(np.dot(p - a, ab) / np.dot(ab, ab), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + u * ab)))


def config_from(overrides: dict | None) -> SimConfig:
    """SimConfig with `overrides` (e.g. {"pose_scale": 0.0}) applied; a bad key or value is a
    `common.UserError` naming it as `sim.<key>`."""
    return from_dict(SimConfig, dict(overrides or {}), prefix="sim")


# ---------------------------------------------------------------------------------------------
# arm and gripper model (URDF); the kinematic chain is kinematics.py's
# ---------------------------------------------------------------------------------------------
UR_MASSES = (3.761, 8.058, 2.846, 1.37, 1.3, 0.365)  # kg, UR5e link masses
JOINT_NAMES = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
               "wrist_3_joint")
LINK_NAMES = ("shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link", "wrist_3_link")
HOME_Q = np.array([math.pi, -1.75, 1.75, -math.pi / 2, -math.pi / 2, 0.0])  # tool down in front of the base


def _quat_matrix(q) -> np.ndarray:
    """3x3 rotation matrix of a PyBullet quaternion (x, y, z, w)."""
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _cyl_inertia(m: float, r: float, h: float) -> tuple[float, float, float]:
    """Principal inertias (about the axis last) of a solid cylinder."""
    side = m * (3 * r * r + h * h) / 12
    return side, side, m * r * r / 2


def robot_urdf(cfg: SimConfig) -> str:
    """URDF text of the UR7e from cylinders, plus a 2F-85-like gripper with two prismatic fingers at tool0."""
    # (radius, length, axis-placement) per link, in the DH frame of that link: the body spans the DH step
    geom = [(0.06, UR_D[0] - 0.05, "z"), (0.054, -UR_A[1], "x"), (0.04, -UR_A[2], "x"), (0.035, UR_D[3], "z"),
            (0.035, UR_D[4], "z"), (0.035, UR_D[5], "z")]
    grey, blue = "0.55 0.58 0.62 1", "0.35 0.45 0.6 1"

    def link(name, mass, shapes, inertia, com=(0, 0, 0)):
        vis = "".join(f'<visual><origin xyz="{o}" rpy="{r}"/><geometry>{g}</geometry>'
                      f'<material name="m{name}{i}"><color rgba="{c}"/></material></visual>'
                      for i, (o, r, g, c) in enumerate(shapes))
        col = "".join(f'<collision><origin xyz="{o}" rpy="{r}"/><geometry>{g}</geometry></collision>'
                      for o, r, g, c in shapes)
        ixx, iyy, izz = inertia
        return (f'<link name="{name}"><inertial><origin xyz="{com[0]} {com[1]} {com[2]}"/><mass value="{mass}"/>'
                f'<inertia ixx="{ixx}" iyy="{iyy}" izz="{izz}" ixy="0" ixz="0" iyz="0"/></inertial>{vis}{col}</link>')

    parts = ['<robot name="ur7e_2f85">',
             link("base_link", 4.0, [("0 0 0.025", "0 0 0", '<cylinder radius="0.075" length="0.05"/>', grey)],
                  (0.01, 0.01, 0.01))]
    joint_origins = []  # origin of joint i in link i-1: the DH step of link i-1
    prev_step = ("0 0 0", "0 0 0")
    for i in range(6):
        r, length, ax = geom[i]
        if ax == "z":
            z0 = UR_D[i] - length  # the shoulder starts above the 50 mm base, clear of the table
            o, rpy, com = f"0 0 {z0 + length / 2}", "0 0 0", (0, 0, z0 + length / 2)
            inertia = _cyl_inertia(UR_MASSES[i], r, length)
        else:  # along -x (a2, a3 are negative)
            o, rpy, com = f"{-length / 2} 0 0", f"0 {math.pi / 2} 0", (-length / 2, 0, 0)
            ix, iy, iz = _cyl_inertia(UR_MASSES[i], r, length)
            inertia = (iz, iy, ix)
        color = blue if i % 2 else grey
        parts.append(link(LINK_NAMES[i], UR_MASSES[i],
                          [(o, rpy, f'<cylinder radius="{r}" length="{length}"/>', color)], inertia, com))
        joint_origins.append(prev_step)
        prev_step = (f"{UR_A[i]} 0 {UR_D[i]}", f"{UR_ALPHA[i]} 0 0")  # Tz(d) Tx(a) Rx(alpha)
    for i in range(6):
        parent = "base_link" if i == 0 else LINK_NAMES[i - 1]
        lo, hi = JOINT_LIMITS[i]
        parts.append(f'<joint name="{JOINT_NAMES[i]}" type="revolute"><parent link="{parent}"/>'
                     f'<child link="{LINK_NAMES[i]}"/><origin xyz="{joint_origins[i][0]}" rpy="{joint_origins[i][1]}"/>'
                     f'<axis xyz="0 0 1"/><limit lower="{lo}" upper="{hi}" effort="{cfg.joint_torques[i]}" '
                     f'velocity="{cfg.joint_speed_limit}"/></joint>')
    parts.append(link("tool0", 0.001, [], (1e-6, 1e-6, 1e-6)))
    parts.append(f'<joint name="wrist_3-tool0" type="fixed"><parent link="wrist_3_link"/><child link="tool0"/>'
                 f'<origin xyz="{prev_step[0]}" rpy="0 0 0"/></joint>')
    dark, pad = "0.15 0.15 0.17 1", "0.85 0.45 0.15 1"
    parts.append(link("gripper_base", 0.9, [(f"0 0 {PALM_LENGTH / 2}", "0 0 0",
                                             f'<box size="0.06 0.11 {PALM_LENGTH}"/>', dark)],
                      (0.002, 0.002, 0.001), (0, 0, PALM_LENGTH / 2)))
    parts.append('<joint name="tool0-gripper" type="fixed"><parent link="tool0"/><child link="gripper_base"/>'
                 '<origin xyz="0 0 0"/></joint>')
    half = cfg.stroke / 2
    for side, sgn in (("left", 1), ("right", -1)):
        shapes = [(f"0 {sgn * FINGER_THICK / 2} {FINGER_LENGTH / 2}", "0 0 0",
                   f'<box size="{cfg.pad_size[0]} {FINGER_THICK} {FINGER_LENGTH}"/>', pad)]
        parts.append(link(f"{side}_finger", 0.03, shapes, (1e-5, 1e-5, 1e-5), (0, sgn * FINGER_THICK / 2, FINGER_LENGTH / 2)))
        parts.append(f'<joint name="{side}_finger_joint" type="prismatic"><parent link="gripper_base"/>'
                     f'<child link="{side}_finger"/><origin xyz="0 {sgn * half} {PALM_LENGTH}"/>'
                     f'<axis xyz="0 {-sgn} 0"/><limit lower="0" upper="{half}" effort="{2 * cfg.grip_force_cap}" '
                     f'velocity="{cfg.finger_speed}"/></joint>')
    parts.append("</robot>")
    return "".join(parts)


# ---------------------------------------------------------------------------------------------
# tactile pads
# ---------------------------------------------------------------------------------------------
class TactilePads:
    """Two 7x4 pressure arrays on the fingers' inner faces: contact force spread over the area touched by rays.

    Rays are cast in numpy against the primitive collision shapes (boxes, cylinders) of the bodies that
    touch the finger: about 0.1 ms per step, against 0.7-0.9 ms for PyBullet's rayTestBatch on the same
    2 x 112 rays.
    """

    ROWS, COLS, SUB = 7, 4, 2  # taxel grid and sub-rays per taxel side (2x2 rays per taxel)

    def __init__(self, cfg: SimConfig, robot: int, fingers: tuple[int, int], client: int):
        self.cfg, self.robot, self.fingers, self.client = cfg, robot, fingers, client
        w, l = cfg.pad_size
        R, C, S = self.ROWS, self.COLS, self.SUB
        # sub-ray centres on the pad, finger frame: x across (col), z along (row 0 at the palm end)
        zs = FINGER_LENGTH - l + (np.arange(R * S) + 0.5) * l / (R * S)  # [14]: 7 rows x 2 sub-rays
        xs = -w / 2 + (np.arange(C * S) + 0.5) * w / (C * S)  # [8]: 4 columns x 2 sub-rays
        zz, xx = np.meshgrid(zs, xs, indexing="ij")  # [14, 8]
        self.back, self.reach = 0.003, 0.003  # m: rays start inside the finger and end in the gap
        self.local = []  # per finger: (ray origins [112, 3], ray direction [3]) in the finger's COM frame
        com = [np.array(pb.getDynamicsInfo(robot, f, physicsClientId=client)[3]) for f in fingers]
        for sgn, c in zip((1, -1), com):  # left finger's inner face faces -y of its frame, right finger's +y
            start = np.stack([xx, np.full_like(xx, sgn * self.back), zz], -1).reshape(-1, 3) - c  # [112, 3]
            self.local.append((start, np.array([0.0, -sgn, 0.0])))
        self._shapes: dict[tuple[int, int], list] = {}

    def _shape_list(self, body: int, link: int) -> list:
        """Cached [(geometry type, dimensions, local position, local rotation 3x3)] of a body's link."""
        key = (body, link)
        if key not in self._shapes:
            out = []
            for sd in pb.getCollisionShapeData(body, link, physicsClientId=self.client):
                out.append((sd[2], np.array(sd[3]), np.array(sd[5]),
                            np.array(pb.getMatrixFromQuaternion(sd[6])).reshape(3, 3)))
            self._shapes[key] = out
        return self._shapes[key]

    def _com_pose(self, body: int, link: int) -> tuple[np.ndarray, np.ndarray]:
        """World position and rotation of a link's centre-of-mass frame (collision shapes are given in it)."""
        if link < 0:
            p, q = pb.getBasePositionAndOrientation(body, physicsClientId=self.client)
        else:
            p, q = pb.getLinkState(body, link, physicsClientId=self.client)[:2]
        return np.array(p), _quat_matrix(q)

    def _ray_entry(self, O: np.ndarray, D: np.ndarray, P: np.ndarray, R: np.ndarray, touching: set) -> np.ndarray:
        """Distance along each ray (origins O [rays, 3], unit directions D [rays, 3], in a frame with world pose
        (P, R)) to the first surface of the touching bodies' boxes and cylinders; inf where none."""
        best = np.full(len(O), np.inf)
        for body, link in touching:
            Pb, Rb = self._com_pose(body, link)
            for gtype, dims, lp, lR in self._shape_list(body, link):
                Rs = R.T @ (Rb @ lR)  # shape frame in the ray frame
                o = (O - R.T @ (Pb + Rb @ lp - P)) @ Rs  # [rays, 3] ray origins in the shape frame
                ds = D @ Rs  # [rays, 3]
                ds = np.where(np.abs(ds) < 1e-12, 1e-12, ds)
                if gtype == pb.GEOM_BOX:  # slab test
                    h = dims / 2
                    t1, t2 = (-h - o) / ds, (h - o) / ds  # [rays, 3]
                    lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
                    # max / min over the 3 axes written out: a reduction over a length-3 axis is 5x slower
                    t_in = np.maximum(np.maximum(lo[:, 0], lo[:, 1]), lo[:, 2])
                    t_out = np.minimum(np.minimum(hi[:, 0], hi[:, 1]), hi[:, 2])
                elif gtype == pb.GEOM_CYLINDER:  # side (quadratic in the xy plane) and the two caps
                    hl, r = dims[0] / 2, dims[1]
                    a = ds[:, 0] ** 2 + ds[:, 1] ** 2
                    b = 2 * (o[:, 0] * ds[:, 0] + o[:, 1] * ds[:, 1])
                    c = o[:, 0] ** 2 + o[:, 1] ** 2 - r * r
                    disc = b * b - 4 * a * c
                    sq = np.sqrt(np.maximum(disc, 0.0))
                    s_in = np.where(disc >= 0, (-b - sq) / (2 * a), np.inf)
                    s_out = np.where(disc >= 0, (-b + sq) / (2 * a), -np.inf)
                    z1, z2 = (-hl - o[:, 2]) / ds[:, 2], (hl - o[:, 2]) / ds[:, 2]
                    t_in, t_out = np.maximum(s_in, np.minimum(z1, z2)), np.minimum(s_out, np.maximum(z1, z2))
                else:  # only primitive boxes and cylinders are built in this cell
                    continue
                best = np.where((t_in <= t_out) & (t_out >= 0.0), np.minimum(best, t_in), best)
        return best

    def read(self, rng: np.random.Generator | None) -> np.ndarray:
        """Readings [F, 7, 4] (left, right) in [0, 1]."""
        out = np.zeros((2, self.ROWS, self.COLS), dtype=np.float32)
        R, C, S = self.ROWS, self.COLS, self.SUB
        cps = [pb.getContactPoints(bodyA=self.robot, linkIndexA=f, physicsClientId=self.client) for f in self.fingers]
        forces = [sum(c[9] for c in cp) for cp in cps]
        active = [k for k in (0, 1) if forces[k] > 0]
        if active:
            # one batch of rays for both pads, in the first active finger's frame (the fingers only translate
            # relative to each other), against every body touching either pad
            poses = [self._com_pose(self.robot, self.fingers[k]) for k in active]
            P0, R0 = poses[0]
            O = np.concatenate([self.local[k][0] + R0.T @ (p - P0) for k, (p, _) in zip(active, poses)])
            D = np.repeat(np.stack([self.local[k][1] for k in active]), len(self.local[0][0]), axis=0)
            touching = {(c[2], c[4]) for k in active for c in cps[k]}
            t = self._ray_entry(O, D, P0, R0, touching)
            s = t - self.back  # signed distance of the surface from the pad (negative: pressed into it)
            prox = self.cfg.tactile_proximity
            w = np.where(t <= self.back + self.reach, np.minimum(np.maximum((prox - s) / prox, 0.0), 3.0), 0.0)
            w = w.reshape(len(active), R, S, C, S)
            w = w[:, :, 0, :, 0] + w[:, :, 0, :, 1] + w[:, :, 1, :, 0] + w[:, :, 1, :, 1]  # [active, 7, 4]
            for i, k in enumerate(active):
                wk = w[i] if w[i].sum() > 0 else self._rim_fallback(k, cps[k])  # rim contact missed by all rays
                out[k] = forces[k] * wk / wk.sum() / self.cfg.taxel_full_scale
        if rng is not None and self.cfg.tactile_noise > 0:
            out += rng.normal(0.0, self.cfg.tactile_noise, out.shape).astype(np.float32)
        return np.clip(out, 0.0, 1.0)

    def _rim_fallback(self, k: int, cps) -> np.ndarray:
        """Weight map putting a missed contact on the taxel nearest its mean contact point."""
        st = pb.getLinkState(self.robot, self.fingers[k], physicsClientId=self.client)
        R = np.array(pb.getMatrixFromQuaternion(st[5])).reshape(3, 3)
        loc = (np.mean([c[5] for c in cps], 0) - np.array(st[4])) @ R
        w, l = self.cfg.pad_size
        row = int(np.clip((loc[2] - (FINGER_LENGTH - l)) / l * self.ROWS, 0, self.ROWS - 1))
        col = int(np.clip((loc[0] + w / 2) / w * self.COLS, 0, self.COLS - 1))
        m = np.zeros((self.ROWS, self.COLS))
        m[row, col] = 1.0
        return m



# ---------------------------------------------------------------------------------------------
# environment
# ---------------------------------------------------------------------------------------------
class Env:
    """One PyBullet cell for one task; Gymnasium-style `reset(seed)` / `step(action)` without depending on it.

    obs = {"images": uint8 [V, C, Hi, Wi] (external, wrist; Hi = Wi = image_size; absent with render=False),
           "state": float32 [S] (6 joint positions rad, gripper closure 0 open..1 closed; then the gripper
                    command with `grip_command_state`, the hidden variable with `privileged_state`),
           "tactile": float32 [F, 7, 4] (left = +y finger of the tool, right), "instruction": str}
    (axis letters: the glossary at the top of foretac.py)
    info = {"success": bool, "failed": bool (irrecoverable: broken chip, damaged board),
            "clipped": action entries clipped this step, "clipped_total": since reset, "steps": int}
    `env.task.hidden` holds the episode's hidden variable (privileged: only the oracle reads it) and
    `env.task.visible` what a vision system could estimate (object poses and sizes).
    """

    fps = 60

    def __init__(self, task: str, condition: str = "normal", image_size: int = 64, render: bool = True,
                 config: SimConfig | None = None, tactile_noise: float | None = None):
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; valid tasks are {', '.join(TASKS)}")
        if condition not in CONDITIONS:
            raise ValueError(f"unknown condition {condition!r}; valid conditions are {', '.join(CONDITIONS)}")
        if not isinstance(image_size, int) or image_size < 8:
            raise ValueError(f"image_size={image_size!r} must be an integer >= 8")
        cfg = config or SimConfig()
        if tactile_noise is not None:
            cfg = dataclasses.replace(cfg, tactile_noise=float(tactile_noise))
        self.task_name, self.condition, self.image_size, self.render, self.cfg = task, condition, image_size, render, cfg
        self.base_cfg = cfg  # `cfg` is this episode's cell (`episode_config`), `base_cfg` the one asked for
        self.instruction = INSTRUCTIONS[task]
        self.max_steps = int(cfg.max_steps.get(task, 600))
        self.substeps = cfg.physics_hz // cfg.control_hz
        self.cid = pb.connect(pb.DIRECT)
        self._tmp = tempfile.TemporaryDirectory(prefix="foretac_sim_")
        self._urdf = os.path.join(self._tmp.name, "ur7e_2f85.urdf")
        with open(self._urdf, "w") as f:
            f.write(robot_urdf(cfg))
        self.proj = pb.computeProjectionMatrixFOV(cfg.camera_fov, 1.0, 0.02, 3.0, physicsClientId=self.cid)
        self.ext_view = pb.computeViewMatrix(tuple(cfg.external_eye), tuple(cfg.external_target), (0, 0, 1),
                                             physicsClientId=self.cid)
        self.task: Task | None = None
        self.episode = 0  # counts resets, so controllers notice a new episode

    # -- building --------------------------------------------------------------------------
    def _build_robot(self) -> None:
        cid, cfg = self.cid, self.cfg
        self.robot = pb.loadURDF(self._urdf, (0, 0, 0), useFixedBase=True, physicsClientId=cid)
        names = [pb.getJointInfo(self.robot, j, physicsClientId=cid)[1].decode() for j in
                 range(pb.getNumJoints(self.robot, physicsClientId=cid))]
        self.arm_joints = [names.index(n) for n in JOINT_NAMES]
        self.finger_links = (names.index("left_finger_joint"), names.index("right_finger_joint"))
        self.tool0 = names.index("wrist_3-tool0")
        for f in self.finger_links:
            pb.changeDynamics(self.robot, f, lateralFriction=cfg.finger_friction, frictionAnchor=1, physicsClientId=cid)
        g = pb.createConstraint(self.robot, self.finger_links[0], self.robot, self.finger_links[1], pb.JOINT_GEAR,
                                (0, 1, 0), (0, 0, 0), (0, 0, 0), physicsClientId=cid)
        pb.changeConstraint(g, gearRatio=-1, maxForce=1000, erp=0.2, physicsClientId=cid)  # symmetric fingers
        pb.setJointMotorControl2(self.robot, self.finger_links[1], pb.VELOCITY_CONTROL, force=0, physicsClientId=cid)

    def _add_clutter(self, rng: np.random.Generator) -> None:
        """4-7 static, task-irrelevant objects in the workspace, around and between the task objects (paper
        Fig. 5): none within the task's keep-out capsules (its objects, the fingers' room and the tool's path)
        nor on another, about half of them look-alikes of the task's own objects (their shape and colour,
        0.8-1.2x their size), the rest random boxes and cylinders. Drawn after the task, so the hidden
        variables are those of the same seed without clutter."""
        capsules = self.task.keep_out()
        pts = np.array([c[:2] for c in capsules] + [c[2:4] for c in capsules])  # [2n, 2]
        x_lo, y_lo = np.maximum(pts.min(0) - 0.12, (0.25, -0.38))
        x_hi, y_hi = np.minimum(pts.max(0) + 0.12, (0.78, 0.38))
        capsules = capsules + [(0.0, 0.0, 0.0, 0.0, 0.22)]  # and off the robot's base
        looks = self.task.looks()
        n, placed, tries = int(rng.integers(4, 8)), [], 0
        while len(placed) < n and tries < 500:
            tries += 1
            if looks and rng.random() < 0.5:
                shape, size, rgba = looks[int(rng.integers(len(looks)))]
                size = tuple(float(v) * rng.uniform(0.8, 1.2) for v in size)
            else:
                rgba = (*rng.uniform(0.1, 1.0, 3), 1.0)
                shape = "box" if rng.random() < 0.5 else "cyl"
                size = tuple(rng.uniform(0.01, 0.03, 3)) if shape == "box" else (rng.uniform(0.01, 0.025), rng.uniform(0.02, 0.06))
            if shape == "box":
                size = (size[0], size[1], min(size[2], 0.03))  # at most 6 cm tall
                footprint = math.hypot(size[0], size[1])
            else:
                size = (size[0], min(size[1], 0.06))
                footprint = size[0]
            x, y = rng.uniform(x_lo, x_hi), rng.uniform(y_lo, y_hi)
            if any(segment_distance((x, y), c[:2], c[2:4]) < c[4] + footprint for c in capsules):
                continue
            if any(math.hypot(x - px, y - py) < pr + footprint + 0.01 for px, py, pr in placed):
                continue
            if shape == "box":
                body = _body(self.cid, "box", size, (x, y, size[2]), rgba,
                             orn=pb.getQuaternionFromEuler((0, 0, rng.uniform(0, math.pi))))
            else:
                body = _body(self.cid, "cyl", size, (x, y, size[1] / 2), rgba)
            placed.append((x, y, footprint))
            self.clutter.append(body)

    SPRING_STREAM = 7  # the second word of the seed of `episode_config`'s own Generator

    def episode_config(self, seed: int) -> SimConfig:
        """The cell of episode `seed`: `base_cfg`, with its `grip_spring_scale` drawn from `grip_spring_scales`
        when that lists any. The draw has a Generator of its own, so the episode's objects and hidden
        variable are those of the same seed without the list."""
        base = self.base_cfg
        if not base.grip_spring_scales:
            return base
        k = int(np.random.default_rng((seed, self.SPRING_STREAM)).integers(len(base.grip_spring_scales)))
        return dataclasses.replace(base, grip_spring_scale=float(base.grip_spring_scales[k]))

    def reset(self, seed: int | None = None) -> tuple[dict, dict]:
        """Rebuild the scene for episode `seed` (everything random comes from one local Generator, the drawn
        gripper spring from one of its own, `episode_config`; None = 0)."""
        self.seed = int(seed) if seed is not None else 0
        self.cfg = self.episode_config(self.seed)
        cid, cfg = self.cid, self.cfg
        self.rng = np.random.default_rng(self.seed)
        pb.resetSimulation(physicsClientId=cid)
        pb.setPhysicsEngineParameter(fixedTimeStep=1.0 / cfg.physics_hz, numSolverIterations=cfg.solver_iterations,
                                     deterministicOverlappingPairs=1, physicsClientId=cid)
        pb.setGravity(0, 0, -9.81, physicsClientId=cid)
        _body(cid, "box", (0.9, 0.9, 0.02), (0.3, 0, -0.02), (0.72, 0.6, 0.45, 1), friction=0.6)  # table top at z = 0
        self._build_robot()
        self.pads = TactilePads(cfg, self.robot, self.finger_links, cid)
        self.task = TASK_CLASSES[self.task_name](self, self.rng)
        t = self.task
        seed_q = HOME_Q.copy()
        if t.start_yaw != 0.0:  # wrist_3 sits at pi/2 - yaw for the down-pointing tool
            seed_q[5] = math.pi / 2 - t.start_yaw + (2 * math.pi if t.start_yaw > 0 else 0)
        else:
            seed_q[5] = math.pi / 2
        q0 = ur_ik(t.start_tcp, down_rotation(t.start_yaw), seed_q, iters=100)
        grip_q = t.start_grip * cfg.stroke / 2
        for j, q in zip(self.arm_joints, q0):
            pb.resetJointState(self.robot, j, q, physicsClientId=cid)
        self.q_target = q0.copy()
        self.grip_cmd = float(t.start_grip)
        if t.held is not None:  # place the object between the open fingers, close on it without gravity
            body, dz = t.held
            pos = t.start_tcp - np.array([0, 0, dz])
            pb.resetBasePositionAndOrientation(body, pos, pb.getQuaternionFromEuler((0, 0, t.start_yaw)),
                                               physicsClientId=cid)
            pb.setGravity(0, 0, 0, physicsClientId=cid)
            for f in self.finger_links:
                pb.resetJointState(self.robot, f, 0.02, physicsClientId=cid)
            self._command_arm()
            for _ in range(60):
                self._drive_gripper()
                pb.stepSimulation(physicsClientId=cid)
            pb.setGravity(0, 0, -9.81, physicsClientId=cid)
        else:
            for f in self.finger_links:
                pb.resetJointState(self.robot, f, grip_q, physicsClientId=cid)
        self.clutter: list[int] = []  # body ids of the distractors
        if self.condition == "clutter":
            self._add_clutter(self.rng)
        self.steps, self.clipped_total = 0, 0
        self.episode += 1
        obs = self._observe()
        return obs, self._info(False, 0)

    # -- stepping --------------------------------------------------------------------------
    def _command_arm(self) -> None:
        for j, q, tau in zip(self.arm_joints, self.q_target, self.cfg.joint_torques):
            pb.setJointMotorControl2(self.robot, j, pb.POSITION_CONTROL, targetPosition=float(q), force=tau,
                                     maxVelocity=self.cfg.joint_speed_limit, physicsClientId=self.cid)

    def _drive_gripper(self) -> None:
        """Spring-like drive: force limit 2 F(|target - position|) (both pads' share, `grip_force`), capped."""
        cfg = self.cfg
        target = self.grip_cmd * cfg.stroke / 2
        q = pb.getJointState(self.robot, self.finger_links[0], physicsClientId=self.cid)[0]
        force = min(2 * cfg.grip_force_cap, 2 * cfg.grip_force(abs(target - q)) + 0.05)
        pb.setJointMotorControl2(self.robot, self.finger_links[0], pb.POSITION_CONTROL, targetPosition=target,
                                 force=force, maxVelocity=cfg.finger_speed, physicsClientId=self.cid)

    def step(self, action) -> tuple[dict, float, bool, bool, dict]:
        """Apply one 60 Hz action: float [A] = 6 joint targets (rad) + gripper command (0 open, 1 closed)."""
        if self.task is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (7,):
            raise ValueError(f"action must have shape (7,) (6 joint targets + gripper), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action contains NaN or inf: {a.tolist()}")
        lo = np.append(JOINT_LIMITS[:, 0], 0.0)
        hi = np.append(JOINT_LIMITS[:, 1], 1.0)
        clipped = int(np.sum((a < lo) | (a > hi)))
        a = np.clip(a, lo, hi)
        self.q_target, self.grip_cmd = a[:6], float(a[6])
        self.clipped_total += clipped
        t = self.task
        self._command_arm()
        self._drive_gripper()
        t.control()
        for _ in range(self.substeps):
            t.pre_substep()
            pb.stepSimulation(physicsClientId=self.cid)
            t.substep()
        t.end_step()
        self.steps += 1
        success = t.success()
        terminated = bool(success or t.failed)
        truncated = bool(not terminated and self.steps >= self.max_steps)
        return self._observe(), float(success), terminated, truncated, self._info(success, clipped, terminated or truncated)

    # -- observing -------------------------------------------------------------------------
    def joint_state(self) -> np.ndarray:
        """float32 [S]: 6 joint positions (rad) + gripper closure (0 open, 1 closed)."""
        st = pb.getJointStates(self.robot, self.arm_joints + [self.finger_links[0]], physicsClientId=self.cid)
        s = np.array([x[0] for x in st], dtype=np.float32)
        s[6] /= self.cfg.stroke / 2
        return s

    def _camera(self, view) -> np.ndarray:
        n = self.image_size
        img = pb.getCameraImage(n, n, view, self.proj, shadow=0, renderer=pb.ER_TINY_RENDERER,
                                flags=pb.ER_NO_SEGMENTATION_MASK, physicsClientId=self.cid)[2]
        return np.asarray(img, dtype=np.uint8).reshape(n, n, 4)[:, :, :3].transpose(2, 0, 1)

    def wrist_view(self) -> list:
        """View matrix of the wrist camera: beside the palm, looking along the fingers."""
        st = pb.getLinkState(self.robot, self.tool0, physicsClientId=self.cid)
        R = np.array(pb.getMatrixFromQuaternion(st[5])).reshape(3, 3)
        p = np.array(st[4])
        eye = p + R @ np.array([0.06, 0.0, PALM_LENGTH - 0.015])  # beside the palm, near its lower edge
        target = p + R @ np.array([0.0, 0.0, TCP_OFFSET + 0.05])  # 5 cm beyond the grasp point
        return pb.computeViewMatrix(eye.tolist(), target.tolist(), (-R[:, 0]).tolist(), physicsClientId=self.cid)

    def _observe(self) -> dict:
        state = self.joint_state()  # [7]
        if self.cfg.grip_command_state:
            state = np.append(state, np.float32(self.grip_cmd))  # [8]
        if self.cfg.privileged_state:
            state = np.append(state, np.float32(self.task.hidden_feature()))  # [S]
        obs = {"state": state,
               "tactile": self.pads.read(self.rng),
               "instruction": self.instruction}
        if self.render:
            imgs = np.empty((2, 3, self.image_size, self.image_size), dtype=np.uint8)  # [V, C, Hi, Wi]
            for i, v in enumerate((self.ext_view, self.wrist_view())):
                imgs[i] = self._camera(v)
            if self.condition == "low_light":
                noise = self.rng.normal(0.0, self.cfg.low_light_noise, imgs.shape)
                imgs = np.clip(imgs * self.cfg.low_light_gain + noise, 0, 255).astype(np.uint8)
            obs["images"] = imgs
        return obs

    def _info(self, success: bool, clipped: int, done: bool = False) -> dict:
        """`failure`: at the last step of an unsuccessful episode, why (one of the task's FAILURES); else None."""
        t = self.task
        return {"success": bool(success), "failed": bool(t.failed), "clipped": clipped,
                "clipped_total": self.clipped_total, "steps": self.steps,
                "failure": t.failure() if done and not success else None}

    def close(self) -> None:
        """Disconnect from PyBullet and remove the temporary URDF."""
        if self.cid is not None and pb.isConnected(self.cid):
            pb.disconnect(self.cid)
        self.cid = None
        self._tmp.cleanup()


def env_and_expert(task: str, condition: str, image_size: int, sim_config: dict | None = None,
                   expert: str = "tactile") -> tuple[Env, Expert]:
    """The rendering env of `task` and its scripted `expert` (one of MODES, with DART detours), for
    recording demonstrations; `sim_config` overrides `SimConfig` fields (see `config_from`).
    Module-level, so collect's worker processes can receive it by reference."""
    env = Env(task, condition=condition, image_size=image_size, render=True, config=config_from(sim_config))
    return env, Expert(env, expert)



# ---------------------------------------------------------------------------------------------
# success table and speed benchmark
# ---------------------------------------------------------------------------------------------
def run_episode(env: Env, policy: Callable[[dict], np.ndarray], seed: int) -> dict:
    """Run one episode of `policy` from `env.reset(seed)`; returns {"success", "failed", "failure", "steps"}."""
    obs, info = env.reset(seed=seed)
    for _ in range(env.max_steps):
        obs, _, terminated, truncated, info = env.step(policy(obs))
        if terminated or truncated:
            break
    return {"success": bool(info["success"]), "failed": bool(info["failed"]), "failure": info.get("failure"),
            "steps": int(info["steps"])}


def run_experts(tasks=TASKS, modes=MODES, conditions=("normal",), trials: int = 20, seed: int = 0,
                progress: bool = True, config: SimConfig | None = None) -> dict:
    """Success table of the scripted controllers: {task: {mode: {condition: {"success_rate", ...}}}}.

    Episode i of every cell uses seed `seed + i`, so the controllers face the same scenes. The scripted
    controllers do not look at images, so none are rendered (the condition still changes the scene).
    Each cell also counts why its failed episodes failed (`failures`, the task's FAILURES).
    """
    for name, given, valid in (("task", tasks, TASKS), ("mode", modes, MODES), ("condition", conditions, CONDITIONS)):
        bad = [g for g in given if g not in valid]
        if bad:
            raise ValueError(f"unknown {name} {bad[0]!r}; valid {name}s are {', '.join(valid)}")
    if trials < 1:
        raise ValueError(f"trials={trials} must be >= 1")
    from tqdm import tqdm

    bar = tqdm(total=len(tasks) * len(modes) * len(conditions) * trials, desc="experts", unit="ep",
               disable=not progress)
    table: dict = {}
    for task in tasks:
        for cond in conditions:
            env = Env(task, condition=cond, render=False, config=config)
            for mode in modes:
                expert = Expert(env, mode)
                outcomes = []
                for i in range(trials):
                    expert.reset()
                    outcomes.append(run_episode(env, expert.act, seed + i))
                    bar.update(1)
                wins = [o["success"] for o in outcomes]
                why = [o["failure"] for o in outcomes if not o["success"]]
                table.setdefault(task, {}).setdefault(mode, {})[cond] = {
                    "success_rate": float(np.mean(wins)), "successes": int(sum(wins)), "trials": trials,
                    "seeds": [seed, seed + trials - 1], "mean_steps": float(np.mean([o["steps"] for o in outcomes])),
                    "failures": tally(why)}
            env.close()
    bar.close()
    return table


def benchmark(steps: int = 600, task: str = "peg", image_size: int = 64, seed: int = 0, repeats: int = 5) -> dict:
    """env.step rate with both cameras, the raw PyBullet bound on the same scene, and the rate without images.

    The actions are the oracle's, recorded first (untimed) so the timed loops do only stepping. The raw
    bound runs the same number of stepSimulation calls (substeps per step) and getCameraImage calls (two
    per step, same size, renderer, flags and camera poses as the rendered run: the poses are recorded with
    the actions, since a seed's replay is deterministic) on the same scene, with
    nothing else but one setJointMotorControlArray call per step that moves the arm along the same targets
    (without it the wrist camera would look at an empty scene and draw fewer pixels). Rates in steps/s.
    """
    env = Env(task, image_size=image_size, render=False)
    expert = Expert(env, "oracle")
    obs, _ = env.reset(seed=seed)
    actions, views = [], []  # views: the camera poses after each step, the ones the rendered run draws
    for _ in range(steps):
        a = expert.act(obs)
        obs, *_ = env.step(a)
        actions.append(a)
        views.append((env.ext_view, env.wrist_view()))
    env.close()

    def timed(render: bool) -> float:
        e = Env(task, image_size=image_size, render=render)
        e.reset(seed=seed)
        t0 = time.perf_counter()
        for a in actions:
            e.step(a)
        dt = time.perf_counter() - t0
        e.close()
        return steps / dt

    def raw() -> float:
        e = Env(task, image_size=image_size, render=True)
        e.reset(seed=seed)
        cid, n, joints = e.cid, image_size, e.arm_joints + [e.finger_links[0]]
        forces = list(e.cfg.joint_torques) + [2 * e.cfg.grip_force_cap]
        targets = [list(a[:6]) + [a[6] * e.cfg.stroke / 2] for a in actions]
        t0 = time.perf_counter()
        for i in range(steps):
            # one motor call, so the arm moves as in the rendered run and the cameras see the same scene
            pb.setJointMotorControlArray(e.robot, joints, pb.POSITION_CONTROL, targetPositions=targets[i],
                                         forces=forces, physicsClientId=cid)
            for _ in range(e.substeps):
                pb.stepSimulation(physicsClientId=cid)
            for v in views[i]:
                pb.getCameraImage(n, n, v, e.proj, shadow=0, renderer=pb.ER_TINY_RENDERER,
                                  flags=pb.ER_NO_SEGMENTATION_MASK, physicsClientId=cid)
        dt = time.perf_counter() - t0
        e.close()
        return steps / dt

    rendered, bound, no_render = 0.0, 0.0, 0.0
    for _ in range(repeats):  # interleaved, best of `repeats`: other processes only ever slow a run down
        rendered = max(rendered, timed(True))
        bound = max(bound, raw())
        no_render = max(no_render, timed(False))
    return {"task": task, "steps": steps, "image_size": image_size,
            "steps_per_s_render": round(rendered, 1), "raw_bound_steps_per_s": round(bound, 1),
            "render_over_raw": round(rendered / bound, 3), "steps_per_s_no_render": round(no_render, 1),
            "targets": {"steps_per_s_render": ">= 150", "render_over_raw": ">= 0.85", "steps_per_s_no_render": ">= 1000"}}
