"""The simulated robot cell: UR7e + 2F-85-like gripper + two 7x4 tactile pads, four contact-rich tasks.

Follows the paper's real cell (ForeTac-VLA Sec. IV-A, Fig. 2) in PyBullet (DIRECT mode, CPU). Every task
has a hidden physical variable that decides success, is not visible to the cameras, and is felt by the pads.

Design choices
- **Arm.** UR7e kinematics (= UR5e): DH d1=0.1625, a2=-0.425, a3=-0.3922, d4=0.1333, d5=0.0997,
  d6=0.0996 m, alpha=(pi/2, 0, 0, pi/2, -pi/2, 0); link masses 3.761, 8.058, 2.846, 1.37, 1.3, 0.365 kg.
  Each URDF joint origin is one DH step (Tz(d) Tx(a) Rx(alpha)), so `tool0` is exactly the DH end frame and
  the forward kinematics equal the real arm's (base frame = UR's DH "base" frame, which ur_description's
  `base_link` is rotated pi about z from). Links are cylinders: the tiny renderer draws primitives cheaply.
  Joints are position servos (PyBullet motors) with the UR5e torque limits (150 / 150 / 150 / 28 / 28 / 28 N m)
  and the 180 deg/s speed limit.
- **Gripper.** Two prismatic fingers coupled by a gear constraint (ratio -1) so they stay symmetric like the
  2F-85 linkage; 85 mm stroke. The drive is a position command with a force cap that behaves like a spring:
  each control step the finger motor's force limit is set to `2 * grip_stiffness * |target - position|`
  (capped), so a target 1 mm past the contact point squeezes each pad with ~1 N and a target 10 mm past it
  with ~10 N, as on the real gripper, while the motor stays an implicit (stable) constraint.
- **Tactile pads** (TSF-85-like, 22 x 37.5 mm, 7 rows along the finger x 4 columns across it, row 0 at the
  palm end, row 6 at the fingertip, column 0 at the finger's -x side). Reading = normal force per taxel /
  full-scale force (2 N), clipped to [0, 1]. The pad's total normal force is PyBullet's contact force on the
  finger; it is spread over the real contact area with a 2x2 grid of rays per taxel cast from 3 mm inside
  the finger through the pad surface, against the primitive shapes of the bodies touching that finger
  (analytic ray-box / ray-cylinder tests in numpy: ~0.1 ms per step, against 0.7-0.9 ms measured for
  PyBullet's rayTestBatch): a ray whose hit lies within `tactile_proximity` (1 mm) of the surface, or
  behind it, gets a weight growing linearly with penetration, and each taxel gets the force share of its
  rays' weights. This is zero without contact, covers the whole touching face of a box (not its 4
  contact points) and moves in steps of half a taxel (one sub-ray) as an object slides. Optional
  Gaussian noise (`tactile_noise`, default off).
  Pads are normal-pressure only, like the TSF-85: shear (an object's weight, a twist) is not measured.
- **Cameras.** External (fixed, front right, 0.55 m from the work area: ~1 cm per pixel at 64 x 64, every
  task's objects in view) and wrist (on the gripper, looking along the fingers); RGB, default 64 x 64,
  tiny renderer without shadows or segmentation (the cheap path).
- **Timing.** Physics 240 Hz, 4 substeps per control step: control, tactile and images at 60 Hz (paper).
- **Actions.** float[7] = 6 absolute joint-position targets (rad) + gripper command in [0 open, 1 closed];
  out-of-limit values are clipped and counted in `info["clipped"]`. A wrong shape or NaN/inf raises
  `ValueError` before anything is touched.
- **State.** float32[7] = 6 joint positions (rad) + gripper closure in [0 open, 1 closed] (finger travel /
  42.5 mm), the same unit as the gripper command.
- **Tasks.** Object poses are randomized per episode within a few cm; every episode is fixed by its seed
  (one local `np.random.Generator`). Episodes terminate on success or on an irrecoverable failure (broken
  chip, board pressed too hard) and truncate at the task's step limit. Reward is 1 on the success step.
  * `peg`: a 20 mm square peg (held at the start) into a chamfered hole with 0.5 mm clearance per side.
    Hidden: the hole's collision body is offset along the gripper's closing axis by 1.5-4 mm from where it
    is drawn (the error of a camera estimate). The chamfer pushes the peg sideways, which the pads feel as a
    left/right imbalance. Success: peg inserted 15 mm.
  * `chip`: pick a fragile chip and place it in a tray. Hidden: its mass (25-250 g, log-uniform) and its
    breaking force (2-3x the grip force per pad needed to hold it, which is 1.5x the Coulomb bound
    m g / (2 mu) because Bullet's friction creeps). Too weak a grip slips out; too strong breaks it (the
    chip turns red). The pads feel the contact shrink toward the fingertip rows when it slips. Success: in the
    tray, unbroken, released.
  * `cap`: unscrew a cap from a fixed bottle and lift it. The cap is a link of the bottle on a prismatic
    (thread lift, 2 mm per turn, stiff while engaged) and a revolute joint (0.05 N m thread friction).
    Hidden: the number of turns before the thread releases (0.5-1.25, nominal 3/4). While engaged, pulling
    up makes the pads slide up the cap (the contact moves toward the fingertip rows); once released the cap
    slides off freely and comes with the fingers. Success: cap lifted 30 mm off its seat.
  * `wipe`: press an eraser (held at the start) against a vertical board and wipe a marked strip of 10
    marks. Hidden: the stiffness of the board's compliant mount (250-4000 N/m, log-uniform; an explicit
    spring-damper, damping ratio 0.7, on a 0.5 kg plate), so a fixed press depth gives a force anywhere
    from 1 to 17 N. The board is vertical so that the press force pushes the eraser along the closing axis:
    the pads feel it as a left/right imbalance (a normal-pressure pad cannot feel a push along the finger).
    A mark is wiped (turns white) while the press force is inside [2.5, 6] N; above 6 N the board is
    damaged (failure). Success: 80 % of the marks wiped.
- **Scripted controllers** (`Expert`): Cartesian smoothstep moves of the grasp point, turned into joint
  targets by damped-least-squares IK on the DH chain. `oracle` reads the hidden variable and adds
  0.5-0.8 s free-space detours of 1-2.5 cm that it returns from (executed, but recorded as the
  unperturbed path, as in DART, so demonstrations show recoveries and never the detour itself);
  `nominal` assumes the nominal value (hole where drawn, 79 g chip, 3/4 turn, 1000 N/m board);
  `tactile` gets it from the pads: slides the peg toward the weaker pad while the chamfer pushes, raises
  the grip 1.5x each time a 12 mm lift test shows slip, turns the cap a quarter at a time and tests
  whether a pull slides the pads, and measures the board's force-vs-depth slope on contact, then holds
  the press force with integral control on the imbalance.
- **Friction.** Grasped parts and pads use PyBullet's friction anchors, which stop most of the creep that
  otherwise lets held objects slide out slowly; Bullet combines friction coefficients by multiplying.
- **Fixed object values** (class constants of the tasks): peg 20 x 20 x 60 mm, 50 g, friction 0.3 (a
  smooth machined part), hole block friction 0.3; chip 30 x 20 x 16 mm; tray 90 x 70 mm inside, 15 mm
  walls; bottle 30 mm radius with a 14 mm neck, cap 18 mm radius x 20 mm, 20 g, friction 1.0 (ribbed);
  eraser: 40 x 20 x 35 mm handle + 50 x 90 x 20 mm felt, 60 g, felt-board friction 0.24 (0.8 x 0.3);
  board 320 x 200 mm, 0.5 kg; table friction 0.6. Object poses vary by +-2-4 cm per episode, scaled by
  `SimConfig.pose_scale` (0: fixed poses, only the hidden variable changes).
- **Conditions** (paper Sec. IV-D): `low_light` scales the images by 0.3 and adds Gaussian noise (sigma 6
  grey levels, the gain noise of a dark scene); `clutter` adds 3-6 static task-irrelevant objects outside
  the task's working area. Neither changes the hidden variables or the success check.

Every physical parameter is a field of `SimConfig` with the reason for its value.
"""
from __future__ import annotations

import dataclasses
import math
import os
import tempfile
import time
from dataclasses import dataclass
from typing import Any, Callable, Iterator

import numpy as np


def _import_pybullet_quietly() -> Any:
    """Import pybullet without its C-level "pybullet build time" banner on stderr, which would
    otherwise precede every one-sentence error message of the command line."""
    import sys

    sys.stderr.flush()
    saved = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        import pybullet
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)
    return pybullet


pb = _import_pybullet_quietly()

TASKS = ("peg", "chip", "cap", "wipe")
CONDITIONS = ("normal", "low_light", "clutter")
MODES = ("oracle", "nominal", "tactile")

INSTRUCTIONS = {
    "peg": "insert the peg into the hole",
    "chip": "pick up the chip and place it in the tray",
    "cap": "unscrew the bottle cap and lift it off",
    "wipe": "wipe the marks off the board",
}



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
    pose_scale: float = 1.0  # scales every per-episode pose offset (+-2-4 cm at 1): 0 puts each task's
    #   objects and start pose at their nominal places, so only the hidden variable changes between episodes
    # peg
    peg_offset_range: tuple[float, float] = (0.0015, 0.004)  # m, |hidden hole offset|: > clearance, < chamfer
    peg_clearance: float = 0.0005  # m per side; tight fit, so a visible-pose insertion jams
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

    def __post_init__(self) -> None:
        if self.physics_hz % self.control_hz:
            raise ValueError(f"physics_hz={self.physics_hz} must be a multiple of control_hz={self.control_hz}")
        for name in ("peg_offset_range", "chip_mass_range", "chip_break_ratio", "cap_turns_range",
                     "wipe_stiffness_range", "wipe_force_band"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValueError(f"{name}={getattr(self, name)} must satisfy 0 < low <= high")
        if not (math.isfinite(self.pose_scale) and self.pose_scale >= 0):
            raise ValueError(f"pose_scale={self.pose_scale} must be a finite number >= 0")
        if self.tactile_noise < 0:
            raise ValueError(f"tactile_noise={self.tactile_noise} must be >= 0")
        unknown = sorted(set(self.max_steps) - set(TASKS))
        if unknown:
            raise ValueError(f"max_steps has unknown tasks {unknown}; valid tasks are {', '.join(TASKS)}")


def load_config(path: str | os.PathLike | None = None) -> SimConfig:
    """SimConfig from a flat YAML mapping (e.g. configs/sim.yaml); None gives the defaults.

    Unknown keys and wrong types are `common.UserError`s naming the key.
    """
    from common import from_dict, load_yaml

    return SimConfig() if path is None else from_dict(SimConfig, load_yaml(path))


# ---------------------------------------------------------------------------------------------
# UR7e kinematics (numpy; used by the scripted controllers and to place the arm at reset)
# ---------------------------------------------------------------------------------------------
UR_D = (0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996)
UR_A = (0.0, -0.425, -0.3922, 0.0, 0.0, 0.0)
UR_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)
UR_MASSES = (3.761, 8.058, 2.846, 1.37, 1.3, 0.365)
JOINT_NAMES = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
               "wrist_3_joint")
LINK_NAMES = ("shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link", "wrist_3_link")
JOINT_LIMITS = np.array([[-2 * math.pi, 2 * math.pi]] * 6)
JOINT_LIMITS[2] = (-math.pi, math.pi)  # elbow: the UR's own limit (self-collision beyond)
PALM_LENGTH, FINGER_LENGTH, FINGER_THICK = 0.10, 0.05, 0.01  # m, 2F-85-like: flange to fingertip 150 mm
TCP_OFFSET = PALM_LENGTH + FINGER_LENGTH - 0.0375 / 2  # m, tool0 -> centre of the pads (grasp point)
HOME_Q = np.array([math.pi, -1.75, 1.75, -math.pi / 2, -math.pi / 2, 0.0])  # tool down in front of the base


def ur_fk(q: np.ndarray) -> list[np.ndarray]:
    """DH frames [T_0 .. T_6] (4x4 each, base frame) of joint angles q[6]; T_6 is tool0."""
    frames, T = [np.eye(4)], np.eye(4)
    for i in range(6):
        ct, st, ca, sa = math.cos(q[i]), math.sin(q[i]), math.cos(UR_ALPHA[i]), math.sin(UR_ALPHA[i])
        T = T @ np.array([[ct, -st * ca, st * sa, UR_A[i] * ct], [st, ct * ca, -ct * sa, UR_A[i] * st],
                          [0, sa, ca, UR_D[i]], [0, 0, 0, 1]])
        frames.append(T)
    return frames


def down_rotation(yaw: float) -> np.ndarray:
    """Tool orientation pointing down (tool z = -world z), closing axis (tool y) at angle yaw from world y."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[-c, -s, 0.0], [-s, c, 0.0], [0.0, 0.0, -1.0]])  # Rz(yaw) @ Ry(pi)


def ur_ik(p_tcp: np.ndarray, R: np.ndarray, q_seed: np.ndarray, iters: int = 30) -> np.ndarray:
    """Joint angles putting the grasp point (TCP) at p_tcp with tool rotation R; damped least squares from q_seed.

    Local and deterministic: the scripted controllers move in small steps, so the seed is always close.
    """
    p_tool = p_tcp - R[:, 2] * TCP_OFFSET
    q = np.array(q_seed, dtype=float)
    for _ in range(iters):
        F = ur_fk(q)
        T = F[-1]
        e_p = p_tool - T[:3, 3]
        e_r = 0.5 * sum(np.cross(T[:3, k], R[:, k]) for k in range(3))
        err = np.concatenate([e_p, e_r])
        if np.abs(err).max() < 1e-7:
            break
        J = np.zeros((6, 6))
        for i in range(6):
            z, o = F[i][:3, 2], F[i][:3, 3]
            J[:3, i] = np.cross(z, T[:3, 3] - o)
            J[3:, i] = z
        q += J.T @ np.linalg.solve(J @ J.T + 1e-6 * np.eye(6), err)
    return np.clip(q, JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1])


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
        zs = FINGER_LENGTH - l + (np.arange(R * S) + 0.5) * l / (R * S)  # [R*S]
        xs = -w / 2 + (np.arange(C * S) + 0.5) * w / (C * S)  # [C*S]
        zz, xx = np.meshgrid(zs, xs, indexing="ij")  # [R*S, C*S]
        self.back, self.reach = 0.003, 0.003  # m: rays start inside the finger and end in the gap
        self.local = []  # per finger: (ray origins [N, 3], ray direction [3]) in the finger's COM frame
        com = [np.array(pb.getDynamicsInfo(robot, f, physicsClientId=client)[3]) for f in fingers]
        for sgn, c in zip((1, -1), com):  # left finger's inner face faces -y of its frame, right finger's +y
            start = np.stack([xx, np.full_like(xx, sgn * self.back), zz], -1).reshape(-1, 3) - c  # [N, 3]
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
        """Distance along each ray (origins O [N, 3], unit directions D [N, 3], in a frame with world pose
        (P, R)) to the first surface of the touching bodies' boxes and cylinders; inf where none."""
        best = np.full(len(O), np.inf)
        for body, link in touching:
            Pb, Rb = self._com_pose(body, link)
            for gtype, dims, lp, lR in self._shape_list(body, link):
                Rs = R.T @ (Rb @ lR)  # shape frame in the ray frame
                o = (O - R.T @ (Pb + Rb @ lp - P)) @ Rs  # [N, 3] ray origins in the shape frame
                ds = D @ Rs  # [N, 3]
                ds = np.where(np.abs(ds) < 1e-12, 1e-12, ds)
                if gtype == pb.GEOM_BOX:  # slab test
                    h = dims / 2
                    t1, t2 = (-h - o) / ds, (h - o) / ds  # [N, 3]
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
        """Readings [2, 7, 4] (left, right) in [0, 1]."""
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
            w = w[:, :, 0, :, 0] + w[:, :, 0, :, 1] + w[:, :, 1, :, 0] + w[:, :, 1, :, 1]  # [active, R, C]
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
# scene helpers
# ---------------------------------------------------------------------------------------------
def _shape_array(cid: int, boxes: list[tuple], rgba: tuple, offset=(0.0, 0.0, 0.0)) -> tuple[int, int]:
    """(collision, visual) compound shapes of boxes [(half_extents, position, orientation)]; visual shifted by offset."""
    halves = [list(b[0]) for b in boxes]
    pos = [list(b[1]) for b in boxes]
    orn = [list(b[2]) for b in boxes]
    col = pb.createCollisionShapeArray([pb.GEOM_BOX] * len(boxes), halfExtents=halves, collisionFramePositions=pos,
                                       collisionFrameOrientations=orn, physicsClientId=cid)
    vpos = [[p[0] + offset[0], p[1] + offset[1], p[2] + offset[2]] for p in pos]
    vis = pb.createVisualShapeArray([pb.GEOM_BOX] * len(boxes), halfExtents=halves, visualFramePositions=vpos,
                                    visualFrameOrientations=orn, rgbaColors=[list(rgba)] * len(boxes),
                                    physicsClientId=cid)
    return col, vis


def _body(cid: int, shape: str, size, pos, rgba, mass: float = 0.0, friction: float = 0.5, collide: bool = True,
          orn=(0, 0, 0, 1)) -> int:
    """A single box (size = half extents) or cylinder (size = (radius, length)) body."""
    if shape == "box":
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=size, rgbaColor=rgba, physicsClientId=cid)
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=size, physicsClientId=cid) if collide else -1
    else:
        vis = pb.createVisualShape(pb.GEOM_CYLINDER, radius=size[0], length=size[1], rgbaColor=rgba, physicsClientId=cid)
        col = pb.createCollisionShape(pb.GEOM_CYLINDER, radius=size[0], height=size[1], physicsClientId=cid) if collide else -1
    b = pb.createMultiBody(mass, col, vis, basePosition=pos, baseOrientation=orn, physicsClientId=cid)
    # friction anchors stop the slow creep of Bullet's friction, which would let grasped parts slide out
    pb.changeDynamics(b, -1, lateralFriction=friction, frictionAnchor=1, physicsClientId=cid)
    return b


def _contact_force(cid: int, a: int, b: int, link_a: int | None = None, link_b: int | None = None) -> float:
    """Sum of normal contact forces (N) between bodies a and b (optionally given links)."""
    kw = {}
    if link_a is not None:
        kw["linkIndexA"] = link_a
    if link_b is not None:
        kw["linkIndexB"] = link_b
    return float(sum(c[9] for c in pb.getContactPoints(bodyA=a, bodyB=b, physicsClientId=cid, **kw)))


def _pos(cid: int, body: int, link: int = -1) -> np.ndarray:
    """World position of a body's base or link frame."""
    if link < 0:
        return np.array(pb.getBasePositionAndOrientation(body, physicsClientId=cid)[0])
    return np.array(pb.getLinkState(body, link, physicsClientId=cid)[4])


def _jitter(rng: np.random.Generator, cfg: "SimConfig", half: float) -> float:
    """A pose offset in [-half, half]·cfg.pose_scale (one draw whatever the scale, so a seed's hidden
    variables do not depend on it)."""
    return float(rng.uniform(-1.0, 1.0)) * half * cfg.pose_scale


def _loguniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    """Log-uniform sample: the hidden variables span a ratio, so every octave is equally likely."""
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


# ---------------------------------------------------------------------------------------------
# tasks: each builds its objects, keeps its hidden variable, updates its mechanisms, judges success
# ---------------------------------------------------------------------------------------------
class Task:
    """Base class. `start_tcp`, `start_yaw`, `start_grip`: where the arm begins; `held`: object pre-grasped."""

    name = ""
    held: tuple[int, float] | None = None  # (body, z of its centre below the TCP) placed in the closed gripper

    def __init__(self, env: "Env", rng: np.random.Generator):
        self.env, self.cid, self.cfg = env, env.cid, env.cfg
        self.hidden: dict[str, float] = {}  # the privileged variable(s), only the oracle reads them
        self.visible: dict[str, Any] = {}  # what a vision system could estimate (object poses, sizes)
        self.failed = False
        self.build(rng)

    def build(self, rng: np.random.Generator) -> None:
        raise NotImplementedError

    def control(self) -> None:
        """Once per control step, before the substeps: drive the task's mechanisms (springs, threads)."""

    def pre_substep(self) -> None:
        """Before each physics substep: explicit spring forces."""

    def substep(self) -> None:
        """After each physics substep: accumulate forces for the break/damage checks."""

    def end_step(self) -> None:
        """After the substeps of a control step: apply the checks."""

    def success(self) -> bool:
        raise NotImplementedError

    def keep_out(self) -> list[tuple[float, float, float]]:
        """(x, y, radius) discs clutter must avoid."""
        return []


class PegTask(Task):
    """Peg insertion; hidden offset of the hole along the closing axis (world y)."""

    name = "peg"
    PEG_HALF = (0.01, 0.01, 0.03)  # m, 20 x 20 x 60 mm peg
    Z_TOP = 0.03  # m, top of the hole block
    GRIP = 0.95  # command: 8 mm per finger past the 20 mm peg -> ~8 N per pad

    def build(self, rng):
        cfg, cid = self.cfg, self.cid
        xh, yh = 0.52 + _jitter(rng, cfg, 0.03), 0.04 + _jitter(rng, cfg, 0.03)
        delta = float(rng.choice([-1.0, 1.0]) * rng.uniform(*cfg.peg_offset_range))
        self.hidden = {"hole_offset_y": delta}
        self.visible = {"hole_xy": np.array([xh, yh]), "z_top": self.Z_TOP}
        h, c, out, zt = self.PEG_HALF[0] + cfg.peg_clearance, cfg.peg_chamfer, 0.045, self.Z_TOP
        boxes = [((out, out, 0.0025), (0, 0, 0.0025), (0, 0, 0, 1))]  # floor, hole 25 mm deep
        L, T = c * math.sqrt(2), 0.004
        for axis in (0, 1):  # walls normal to x (axis 0) and to y (axis 1)
            for s in (1.0, -1.0):
                def vec(n, t, z):  # (normal, tangential, z) -> xyz for this wall
                    return (n, t, z) if axis == 0 else (t, n, z)
                boxes.append((vec((out - h - c) / 2, out, zt / 2), vec(s * (h + c + out) / 2, 0, zt / 2), (0, 0, 0, 1)))
                boxes.append((vec(c / 2, out, (zt - c) / 2), vec(s * (h + c / 2), 0, (zt - c) / 2), (0, 0, 0, 1)))
                # chamfer: a thin box whose top face is the 45 deg plane from (h, zt - c) to (h + c, zt)
                normal = np.array(vec(-s, 0, 1.0)) / math.sqrt(2)
                mid = np.array(vec(s * (h + c / 2), 0, zt - c / 2)) - normal * T / 2
                euler = (s * math.pi / 4, 0, 0) if axis == 1 else (0, -s * math.pi / 4, 0)
                boxes.append((vec(L / 2, out, T / 2), tuple(mid), pb.getQuaternionFromEuler(euler)))
        col, vis = _shape_array(cid, boxes, (0.6, 0.62, 0.66, 1), offset=(0, -delta, 0))
        self.block = pb.createMultiBody(0, col, vis, basePosition=(xh, yh + delta, 0), physicsClientId=cid)
        pb.changeDynamics(self.block, -1, lateralFriction=0.3, physicsClientId=cid)
        self.peg = _body(cid, "box", self.PEG_HALF, (0, 0, 0.5), (0.8, 0.2, 0.2, 1), mass=0.05, friction=0.3)
        self.held = (self.peg, 0.015)
        self.true_xy = np.array([xh, yh + delta])
        self.start_tcp = np.array([0.44 + _jitter(rng, cfg, 0.02), -0.10 + _jitter(rng, cfg, 0.02), 0.20])
        self.start_yaw, self.start_grip = 0.0, self.GRIP

    def success(self):
        p = _pos(self.cid, self.peg)
        inside = np.all(np.abs(p[:2] - self.true_xy) < self.PEG_HALF[0] + self.cfg.peg_clearance + 0.002)
        return bool(inside and p[2] - self.PEG_HALF[2] <= self.Z_TOP - self.cfg.peg_depth)

    def keep_out(self):
        return [(self.true_xy[0], self.true_xy[1], 0.12), (self.start_tcp[0], self.start_tcp[1], 0.08)]


class ChipTask(Task):
    """Fragile chip of hidden mass and breaking force: pick from the table, place in the tray."""

    name = "chip"
    CHIP_HALF = (0.015, 0.010, 0.008)  # m, 30 x 20 x 16 mm package: about 3 taxel rows in the grasp
    GRASP_Z = 0.0015  # m, fingertip height above the table when grasping
    TRAY_INNER = (0.045, 0.035)  # m, half inner size of the tray
    FLOOR = 0.005  # m, tray floor top

    def build(self, rng):
        cfg, cid = self.cfg, self.cid
        m = _loguniform(rng, *cfg.chip_mass_range)
        # N per pad that holds it through the lift: 1.5x the Coulomb bound m g / (2 mu), because Bullet's
        # friction creeps (measured here: at 1.3x the chip slides 5-20 mm out during a 6 cm lift, at 1.6x ~3 mm)
        hold = cfg.chip_creep_factor * m * 9.81 / (2 * cfg.chip_friction)
        self.hidden = {"mass": m, "hold_force": hold, "break_force": hold * float(rng.uniform(*cfg.chip_break_ratio))}
        chip_xy = np.array([0.48 + _jitter(rng, cfg, 0.03), -0.08 + _jitter(rng, cfg, 0.03)])
        tray_xy = np.array([0.50 + _jitter(rng, cfg, 0.03), 0.12 + _jitter(rng, cfg, 0.02)])
        self.visible = {"chip_xy": chip_xy, "tray_xy": tray_xy, "chip_half": self.CHIP_HALF}
        self.chip = _body(cid, "box", self.CHIP_HALF, (*chip_xy, self.CHIP_HALF[2]), (0.15, 0.5, 0.25, 1), mass=m,
                          friction=cfg.chip_friction)
        ix, iy = self.TRAY_INNER
        t, hgt = 0.005, 0.015
        boxes = [((ix + t, iy + t, self.FLOOR / 2), (0, 0, self.FLOOR / 2), (0, 0, 0, 1)),
                 ((t / 2, iy + t, hgt / 2), (ix + t / 2, 0, hgt / 2), (0, 0, 0, 1)),
                 ((t / 2, iy + t, hgt / 2), (-ix - t / 2, 0, hgt / 2), (0, 0, 0, 1)),
                 ((ix + t, t / 2, hgt / 2), (0, iy + t / 2, hgt / 2), (0, 0, 0, 1)),
                 ((ix + t, t / 2, hgt / 2), (0, -iy - t / 2, hgt / 2), (0, 0, 0, 1))]
        col, vis = _shape_array(cid, boxes, (0.3, 0.3, 0.75, 1))
        self.tray = pb.createMultiBody(0, col, vis, basePosition=(*tray_xy, 0), physicsClientId=cid)
        self.start_tcp = np.array([0.45 + _jitter(rng, cfg, 0.02), 0.0 + _jitter(rng, cfg, 0.02), 0.20])
        self.start_yaw, self.start_grip = 0.0, 0.0
        self.broken, self._f = False, np.zeros(2)

    def control(self):
        self._f[:] = 0.0

    def substep(self):
        for k, f in enumerate(self.env.finger_links):
            self._f[k] += _contact_force(self.cid, self.env.robot, self.chip, f)

    def end_step(self):
        if not self.broken and self._f.max() / self.env.substeps > self.hidden["break_force"]:
            self.broken = self.failed = True
            pb.changeVisualShape(self.chip, -1, rgbaColor=(0.9, 0.1, 0.1, 1), physicsClientId=self.cid)

    def success(self):
        if self.broken:
            return False
        p = _pos(self.cid, self.chip)
        t = self.visible["tray_xy"]
        inside = abs(p[0] - t[0]) < self.TRAY_INNER[0] and abs(p[1] - t[1]) < self.TRAY_INNER[1]
        touching = _contact_force(self.cid, self.env.robot, self.chip) > 0
        return bool(inside and p[2] < self.FLOOR + 0.02 and not touching)

    def keep_out(self):
        v = self.visible
        return [(v["chip_xy"][0], v["chip_xy"][1], 0.1), (v["tray_xy"][0], v["tray_xy"][1], 0.12),
                (self.start_tcp[0], self.start_tcp[1], 0.08)]


class CapTask(Task):
    """Cap on a fixed bottle; hidden number of turns before the thread releases."""

    name = "cap"
    CAP_R, CAP_H, CAP_Z = 0.018, 0.02, 0.11  # m: cap radius, height, centre height when seated

    def build(self, rng):
        cfg, cid = self.cfg, self.cid
        self.hidden = {"turns": float(rng.uniform(*cfg.cap_turns_range))}
        xy = np.array([0.50 + _jitter(rng, cfg, 0.03), 0.0 + _jitter(rng, cfg, 0.04)])
        self.visible = {"bottle_xy": xy, "cap_z": self.CAP_Z, "cap_r": self.CAP_R, "pitch": cfg.cap_pitch}
        body_col = pb.createCollisionShapeArray([pb.GEOM_CYLINDER] * 2, radii=[0.03, 0.014], lengths=[0.08, 0.02],
                                                collisionFramePositions=[[0, 0, 0.04], [0, 0, 0.09]],
                                                physicsClientId=cid)
        body_vis = pb.createVisualShapeArray([pb.GEOM_CYLINDER] * 2, radii=[0.03, 0.014], lengths=[0.08, 0.02],
                                             visualFramePositions=[[0, 0, 0.04], [0, 0, 0.09]],
                                             rgbaColors=[[0.2, 0.55, 0.3, 1]] * 2, physicsClientId=cid)
        cap_col = pb.createCollisionShape(pb.GEOM_CYLINDER, radius=self.CAP_R, height=self.CAP_H, physicsClientId=cid)
        cap_vis = pb.createVisualShape(pb.GEOM_CYLINDER, radius=self.CAP_R, length=self.CAP_H,
                                       rgbaColor=(0.9, 0.85, 0.2, 1), physicsClientId=cid)
        # base (bottle, fixed) -> link 0: thread lift (prismatic z) -> link 1: cap (revolute z)
        self.bottle = pb.createMultiBody(
            0, body_col, body_vis, basePosition=(*xy, 0),
            linkMasses=[0.005, 0.02], linkCollisionShapeIndices=[-1, cap_col], linkVisualShapeIndices=[-1, cap_vis],
            linkPositions=[[0, 0, self.CAP_Z], [0, 0, 0]], linkOrientations=[[0, 0, 0, 1]] * 2,
            linkInertialFramePositions=[[0, 0, 0]] * 2, linkInertialFrameOrientations=[[0, 0, 0, 1]] * 2,
            linkParentIndices=[0, 1], linkJointTypes=[pb.JOINT_PRISMATIC, pb.JOINT_REVOLUTE],
            linkJointAxis=[[0, 0, 1], [0, 0, 1]], physicsClientId=cid)
        pb.changeDynamics(self.bottle, 1, lateralFriction=1.0, frictionAnchor=1, physicsClientId=cid)
        self.released = False
        self.start_tcp = np.array([xy[0] - 0.05 + _jitter(rng, cfg, 0.02), xy[1] + _jitter(rng, cfg, 0.02), 0.22])
        self.start_yaw, self.start_grip = math.pi, 0.0  # yaw pi puts wrist_3 near +1.5 pi: room to turn 1.5 turns

    def control(self):
        cid, b = self.cid, self.bottle
        theta = pb.getJointState(b, 1, physicsClientId=cid)[0]
        if not self.released and theta >= 2 * math.pi * self.hidden["turns"]:
            self.released = True
        if self.released:  # off the thread: slides freely, a little friction holds it against gravity
            pb.setJointMotorControl2(b, 0, pb.VELOCITY_CONTROL, targetVelocity=0, force=1.0, physicsClientId=cid)
            pb.setJointMotorControl2(b, 1, pb.VELOCITY_CONTROL, targetVelocity=0, force=0.005, physicsClientId=cid)
        else:  # on the thread: height follows the angle, turning costs the thread friction torque
            lift = self.cfg.cap_pitch * max(theta, 0.0) / (2 * math.pi)
            pb.setJointMotorControl2(b, 0, pb.POSITION_CONTROL, targetPosition=lift, force=500.0, positionGain=1.0,
                                     velocityGain=1.0, physicsClientId=cid)  # stiff: a thread does not stretch
            pb.setJointMotorControl2(b, 1, pb.VELOCITY_CONTROL, targetVelocity=0,
                                     force=self.cfg.cap_friction_torque, physicsClientId=cid)

    def cap_height(self) -> float:
        """Lift of the cap above its seat (m)."""
        return float(pb.getJointState(self.bottle, 0, physicsClientId=self.cid)[0])

    def success(self):
        return bool(self.released and self.cap_height() > self.cfg.cap_pitch * self.hidden["turns"] + 0.03)

    def keep_out(self):
        xy = self.visible["bottle_xy"]
        return [(xy[0], xy[1], 0.12), (self.start_tcp[0], self.start_tcp[1], 0.08)]


class WipeTask(Task):
    """Eraser pressed on a vertical board whose compliant mount has hidden stiffness; wipe the marked strip."""

    name = "wipe"
    N_MARKS, MARK_PITCH, STRIP_Z = 10, 0.02, 0.07  # marks along x on the board face, strip height (m)
    HANDLE = ((0.02, 0.01, 0.0175), (0, 0, -0.00425))  # half extents, centre rel. TCP: gripped part
    FELT = ((0.025, 0.045, 0.01), (0, 0.035, -0.03175))  # below the fingertips, reaches 25 mm past the palm

    def build(self, rng):
        cfg, cid = self.cfg, self.cid
        k = _loguniform(rng, *cfg.wipe_stiffness_range)
        self.hidden = {"stiffness": k}
        xc, yb = 0.50 + _jitter(rng, cfg, 0.03), 0.12 + _jitter(rng, cfg, 0.02)
        self.visible = {"board_x": xc, "board_y": yb, "strip_z": self.STRIP_Z,
                        "mark_x": xc + (np.arange(self.N_MARKS) - (self.N_MARKS - 1) / 2) * self.MARK_PITCH}
        frame_vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=(0.17, 0.01, 0.11), rgbaColor=(0.3, 0.3, 0.3, 1),
                                         physicsClientId=cid)
        plate_col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=(0.16, 0.01, 0.10), physicsClientId=cid)
        plate_vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=(0.16, 0.01, 0.10), rgbaColor=(0.95, 0.95, 0.95, 1),
                                         physicsClientId=cid)
        mark_vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=(0.008, 0.0005, 0.006),
                                        rgbaColor=(0.1, 0.2, 0.7, 1), physicsClientId=cid)
        n = self.N_MARKS
        # base: frame behind the plate (static); link 0: plate on a prismatic y mount; links 1..n: marks on it
        self.board = pb.createMultiBody(
            0, -1, frame_vis, basePosition=(xc, yb + 0.04, 0.11),
            linkMasses=[0.5] + [0.001] * n, linkCollisionShapeIndices=[plate_col] + [-1] * n,
            linkVisualShapeIndices=[plate_vis] + [mark_vis] * n,
            linkPositions=[[0, -0.03, -0.01]] + [[mx - xc, -0.0105, self.STRIP_Z - 0.10] for mx in self.visible["mark_x"]],
            linkOrientations=[[0, 0, 0, 1]] * (n + 1), linkInertialFramePositions=[[0, 0, 0]] * (n + 1),
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * (n + 1), linkParentIndices=[0] + [1] * n,
            linkJointTypes=[pb.JOINT_PRISMATIC] + [pb.JOINT_FIXED] * n, linkJointAxis=[[0, 1, 0]] * (n + 1),
            physicsClientId=cid)
        pb.changeDynamics(self.board, 0, lateralFriction=0.3, physicsClientId=cid)
        pb.setJointMotorControl2(self.board, 0, pb.VELOCITY_CONTROL, force=0, physicsClientId=cid)  # spring only
        col, vis = _shape_array(cid, [(self.HANDLE[0], self.HANDLE[1], (0, 0, 0, 1)),
                                      (self.FELT[0], self.FELT[1], (0, 0, 0, 1))], (0.55, 0.35, 0.2, 1))
        self.eraser = pb.createMultiBody(0.06, col, vis, basePosition=(0, 0, 0.5), physicsClientId=cid)
        pb.changeDynamics(self.eraser, -1, lateralFriction=0.8, frictionAnchor=1, physicsClientId=cid)
        self.held = (self.eraser, 0.0)
        self.wiped = np.zeros(n, dtype=bool)
        self._f = 0.0
        self.start_tcp = np.array([xc - 0.12 + _jitter(rng, cfg, 0.01), yb - 0.11 + _jitter(rng, cfg, 0.01), 0.16])
        self.start_yaw, self.start_grip = 0.0, 0.95  # 8 mm per finger past the 20 mm handle: ~8 N per pad

    def control(self):
        self._f = 0.0

    def pre_substep(self):
        # the mount: spring k and damping ratio 0.7 on the 0.5 kg plate, applied explicitly each substep
        # (stable: omega dt <= 0.37 at the stiffest k)
        d, v = pb.getJointState(self.board, 0, physicsClientId=self.cid)[:2]
        k = self.hidden["stiffness"]
        f = -k * d - 2 * 0.7 * math.sqrt(k * 0.5) * v
        pb.setJointMotorControl2(self.board, 0, pb.TORQUE_CONTROL, force=f, physicsClientId=self.cid)

    def substep(self):
        self._f += _contact_force(self.cid, self.eraser, self.board, None, 0)

    def end_step(self):
        f = self._f / self.env.substeps
        self.press_force = f
        lo, hi = self.cfg.wipe_force_band
        if f > hi:
            self.failed = True
        elif f >= lo:
            p = _pos(self.cid, self.eraser)
            felt_x, felt_z = p[0] + self.FELT[1][0], p[2] + self.FELT[1][2]
            if abs(felt_z - self.STRIP_Z) < self.FELT[0][2]:
                hit = np.abs(self.visible["mark_x"] - felt_x) < self.FELT[0][0]
                for i in np.flatnonzero(hit & ~self.wiped):
                    pb.changeVisualShape(self.board, 1 + int(i), rgbaColor=(0.95, 0.95, 0.95, 1),
                                         physicsClientId=self.cid)
                self.wiped |= hit

    def success(self):
        return bool(not self.failed and self.wiped.mean() >= self.cfg.wipe_fraction)

    def keep_out(self):
        return [(self.visible["board_x"], self.visible["board_y"], 0.2), (self.start_tcp[0], self.start_tcp[1], 0.08)]


TASK_CLASSES = {"peg": PegTask, "chip": ChipTask, "cap": CapTask, "wipe": WipeTask}


# ---------------------------------------------------------------------------------------------
# environment
# ---------------------------------------------------------------------------------------------
class Env:
    """One PyBullet cell for one task; Gymnasium-style `reset(seed)` / `step(action)` without depending on it.

    obs = {"images": uint8 [2, 3, H, W] (external, wrist; absent with render=False),
           "state": float32 [7] (6 joint positions rad, gripper closure 0 open..1 closed),
           "tactile": float32 [2, 7, 4] (left = +y finger of the tool, right), "instruction": str}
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
        """3-6 static, task-irrelevant objects outside the task's keep-out discs."""
        keep = self.task.keep_out() + [(0.0, 0.0, 0.22)]  # and off the robot base
        n, placed, tries = int(rng.integers(3, 7)), 0, 0
        while placed < n and tries < 200:
            tries += 1
            x, y = rng.uniform(0.25, 0.75), rng.uniform(-0.35, 0.35)
            if any((x - kx) ** 2 + (y - ky) ** 2 < kr ** 2 for kx, ky, kr in keep):
                continue
            rgba = (*rng.uniform(0.1, 1.0, 3), 1.0)
            if rng.random() < 0.5:
                half = rng.uniform(0.01, 0.03, 3)
                _body(self.cid, "box", tuple(half), (x, y, half[2]), rgba,
                      orn=pb.getQuaternionFromEuler((0, 0, rng.uniform(0, math.pi))))
            else:
                r, h = rng.uniform(0.01, 0.025), rng.uniform(0.02, 0.07)
                _body(self.cid, "cyl", (r, h), (x, y, h / 2), rgba)
            keep.append((x, y, 0.05))
            placed += 1

    def reset(self, seed: int | None = None) -> tuple[dict, dict]:
        """Rebuild the scene for episode `seed` (everything random comes from one local Generator; None = 0)."""
        cid, cfg = self.cid, self.cfg
        self.seed = int(seed) if seed is not None else 0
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
        """Spring-like drive: force limit 2 k |target - position| (both pads' share), capped."""
        cfg = self.cfg
        target = self.grip_cmd * cfg.stroke / 2
        q = pb.getJointState(self.robot, self.finger_links[0], physicsClientId=self.cid)[0]
        force = min(2 * cfg.grip_force_cap, 2 * cfg.grip_stiffness * abs(target - q) + 0.05)
        pb.setJointMotorControl2(self.robot, self.finger_links[0], pb.POSITION_CONTROL, targetPosition=target,
                                 force=force, maxVelocity=cfg.finger_speed, physicsClientId=self.cid)

    def step(self, action) -> tuple[dict, float, bool, bool, dict]:
        """Apply one 60 Hz action: float[7] = 6 joint targets (rad) + gripper command (0 open, 1 closed)."""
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
        return self._observe(), float(success), terminated, truncated, self._info(success, clipped)

    # -- observing -------------------------------------------------------------------------
    def joint_state(self) -> np.ndarray:
        """float32 [7]: 6 joint positions (rad) + gripper closure (0 open, 1 closed)."""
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
        obs = {"state": self.joint_state(),
               "tactile": self.pads.read(self.rng),
               "instruction": self.instruction}
        if self.render:
            self.views = (self.ext_view, self.wrist_view())  # kept for the benchmark's raw bound
            imgs = np.empty((2, 3, self.image_size, self.image_size), dtype=np.uint8)  # [2, 3, H, W]
            for i, v in enumerate(self.views):
                imgs[i] = self._camera(v)
            if self.condition == "low_light":
                noise = self.rng.normal(0.0, self.cfg.low_light_noise, imgs.shape)
                imgs = np.clip(imgs * self.cfg.low_light_gain + noise, 0, 255).astype(np.uint8)
            obs["images"] = imgs
        return obs

    def _info(self, success: bool, clipped: int) -> dict:
        t = self.task
        return {"success": bool(success), "failed": bool(t.failed), "clipped": clipped,
                "clipped_total": self.clipped_total, "steps": self.steps}

    def close(self) -> None:
        """Disconnect from PyBullet and remove the temporary URDF."""
        if self.cid is not None and pb.isConnected(self.cid):
            pb.disconnect(self.cid)
        self.cid = None
        self._tmp.cleanup()


# ---------------------------------------------------------------------------------------------
# scripted controllers
# ---------------------------------------------------------------------------------------------
class Expert:
    """Scripted controller for every task: `act(obs) -> action[7]`, `reset()` between episodes.

    mode `oracle` reads the hidden variable (privileged) and adds small free-space perturbations that it
    recovers from, so demonstrations contain corrections; `nominal` sees the object poses (what vision could
    estimate) and assumes the hidden variable's nominal value; `tactile` has the same knowledge as `nominal`
    and infers what it needs from the pads online. Moves are Cartesian (smoothstep profile) and converted
    to joint targets with damped-least-squares IK seeded by the previous command, so they are smooth in
    joint space too.
    """

    YAW_RATE = 0.9 * math.pi  # rad/s of wrist rotation, under the 180 deg/s joint limit
    PERTURB_P, PERTURB_SIZE = 0.5, (0.01, 0.025)  # chance per free-space move, size (m) of a detour

    def __init__(self, env: Env, mode: str):
        if mode not in MODES:
            raise ValueError(f"unknown expert mode {mode!r}; valid modes are {', '.join(MODES)}")
        self.env, self.mode = env, mode
        self._episode = None

    def reset(self) -> None:
        """Forget the current episode; the next `act` starts the script for the env's current episode."""
        self._episode = None

    def act(self, obs: dict) -> np.ndarray:
        """Next action float[7] for observation `obs`, to execute. `self.label` is then the action a
        demonstration should record for this step: the same, except during an oracle detour (see `_action`)."""
        if self._episode != self.env.episode:
            self._start(obs)
        self.obs = obs
        try:
            return next(self._script)
        except StopIteration:
            return self._action()

    # -- plumbing --------------------------------------------------------------------------
    def _start(self, obs: dict) -> None:
        env, t = self.env, self.env.task
        self._episode = env.episode
        self.rng = np.random.default_rng([env.seed, 1])  # own stream: the env's draws stay the same
        self.q = np.asarray(obs["state"][:6], dtype=float)
        self.tcp, self.yaw, self.grip = t.start_tcp.copy(), t.start_yaw, t.start_grip
        self.offset = np.zeros(3)  # transient perturbation of the commanded TCP (oracle only)
        self.dt = 1.0 / env.fps
        self.obs = obs
        self._script = getattr(self, f"_script_{env.task_name}")()

    def _action(self) -> np.ndarray:
        R = down_rotation(self.yaw)
        self.q = ur_ik(self.tcp + self.offset, R, self.q)
        a = np.append(self.q, self.grip)
        # DART-style label (Laskey et al. 2017): during a detour the arm executes the perturbed target,
        # while a demonstration records the unperturbed one, the action that leads back to the path.
        # Recording the detour itself would teach a policy to wander off for no visible reason.
        self.label = a if not self.offset.any() else np.append(ur_ik(self.tcp, R, self.q), self.grip)
        return a

    def _move(self, target, speed: float, yaw: float | None = None, grip: float | None = None,
              perturb: bool = False) -> Iterator[np.ndarray]:
        """Smoothstep Cartesian move of the TCP (and yaw, grip) to the target at about `speed` m/s."""
        p0, y0, g0 = self.tcp.copy(), self.yaw, self.grip
        p1 = np.asarray(target, dtype=float)
        y1 = y0 if yaw is None else yaw
        g1 = g0 if grip is None else grip
        dur = max(np.linalg.norm(p1 - p0) / speed, abs(y1 - y0) / self.YAW_RATE, 2 * self.dt)
        n = int(math.ceil(dur / self.dt))
        bump = None
        if perturb and self.mode == "oracle" and n > 60 and self.rng.random() < self.PERTURB_P:
            d = self.rng.normal(size=3)
            d[2] = abs(d[2]) * 0.3  # detours stay above the path, never into the table
            d *= self.rng.uniform(*self.PERTURB_SIZE) / np.linalg.norm(d)
            start = int(self.rng.integers(0, n // 2))
            bump = (d, start, min(n, start + int(self.rng.integers(30, 50))))  # 0.5-0.8 s: < 0.1 g
        for i in range(1, n + 1):
            s = i / n
            s = s * s * (3 - 2 * s)
            self.tcp, self.yaw, self.grip = p0 + s * (p1 - p0), y0 + s * (y1 - y0), g0 + s * (g1 - g0)
            if bump is not None:
                d, a, b = bump
                self.offset = d * math.sin(math.pi * (i - a) / (b - a)) if a <= i < b else np.zeros(3)
            yield self._action()
        self.offset = np.zeros(3)

    def _hold(self, n: int) -> Iterator[np.ndarray]:
        for _ in range(n):
            yield self._action()

    def _hold_forever(self) -> Iterator[np.ndarray]:
        while True:
            yield self._action()

    def _wait_grasp(self, max_n: int = 40) -> Iterator[np.ndarray]:
        """Hold still until both pads have felt contact for 3 steps in a row (the fingers have closed)."""
        n_ok = 0
        for _ in range(max_n):
            l, r = self._pads()
            n_ok = n_ok + 1 if min(l, r) > 0.1 else 0
            if n_ok >= 3:
                return
            yield self._action()

    def _pads(self) -> tuple[float, float]:
        """Total left and right pad force (N) from the readings."""
        tac = self.obs["tactile"]
        fs = self.env.cfg.taxel_full_scale
        return float(tac[0].sum() * fs), float(tac[1].sum() * fs)

    def _row_centroid(self) -> float:
        """Mean row (0 palm .. 6 fingertip) of the pressure on both pads; nan without contact."""
        tac = self.obs["tactile"].sum(0)  # [7, 4]
        w = tac.sum(1)
        return float((w * np.arange(len(w))).sum() / w.sum()) if w.sum() > 1e-6 else float("nan")

    def _contact_rows(self) -> float:
        """Length of pad in contact, in rows: each row counts its pressure relative to the most pressed row."""
        rows = self.obs["tactile"].sum((0, 2))  # [7]
        return float((rows / rows.max()).sum()) if rows.max() > 1e-6 else 0.0

    def _grip_for(self, half_width: float, force: float) -> float:
        """Gripper command that squeezes an object of this half width with `force` N per pad."""
        cfg = self.env.cfg
        return float((cfg.stroke / 2 - half_width + force / cfg.grip_stiffness) / (cfg.stroke / 2))

    # -- task scripts ----------------------------------------------------------------------
    def _script_peg(self) -> Iterator[np.ndarray]:
        t, cfg = self.env.task, self.env.cfg
        (hx, hy), zt = t.visible["hole_xy"], t.visible["z_top"]
        dz = t.held[1] + t.PEG_HALF[2]  # TCP height above the peg's bottom
        dy = t.hidden["hole_offset_y"] if self.mode == "oracle" else 0.0
        yield from self._move((hx, hy + dy, zt + dz + 0.04), 0.15, perturb=True)
        yield from self._move((hx, hy + dy, zt + dz + 0.003), 0.06)
        bottom = zt + dz - cfg.peg_depth - 0.006
        if self.mode != "tactile":
            yield from self._move((hx, hy + dy, bottom), 0.02)
        else:  # descend; while the chamfer pushes the peg sideways (pad imbalance), slide toward the hole
            l0, r0 = self._pads()
            base = l0 - r0
            for _ in range(240):
                l, r = self._pads()
                imb = (l - r) - base  # > 0: the peg is pushed toward +y (into the left pad), the hole lies at +y
                if abs(imb) > 0.3:
                    self.tcp[1] += float(np.clip(0.0001 * imb, -0.0003, 0.0003))
                elif self.tcp[2] > bottom:
                    self.tcp[2] = max(bottom, self.tcp[2] - 0.0003)
                yield self._action()
        yield from self._hold_forever()

    def _script_chip(self) -> Iterator[np.ndarray]:
        t, cfg = self.env.task, self.env.cfg
        (cx, cy), (tx, ty), half = t.visible["chip_xy"], t.visible["tray_xy"], t.visible["chip_half"]
        z_grasp = t.GRASP_Z + cfg.pad_size[1] / 2
        g_open = self._grip_for(half[1], 0.0) - 0.3
        if self.mode == "oracle":
            force = 1.5 * t.hidden["hold_force"]
        else:
            m_nom = cfg.chip_mass_nominal
            hold_nom = cfg.chip_creep_factor * m_nom * 9.81 / (2 * cfg.chip_friction)
            force = 1.5 * hold_nom
            if self.mode == "tactile":  # below the weakest chip's breaking force (2x its holding force)
                force = 0.7 * cfg.chip_break_ratio[0] * hold_nom * cfg.chip_mass_range[0] / m_nom
        yield from self._move((cx, cy, 0.10), 0.15, grip=g_open, perturb=True)
        yield from self._move((cx, cy, z_grasp), 0.08)
        yield from self._move((cx, cy, z_grasp), 0.1, grip=self._grip_for(half[1], force))
        yield from self._hold(6)
        if self.mode == "tactile":
            # slip test: lift 12 mm; if the chip stays behind, the length of pad it covers shrinks (or it leaves
            # the pad). Then squeeze 1.5x harder and retry; the first force that holds is < 1.5x the holding force.
            for _ in range(8):
                yield from self._wait_grasp()
                length0 = self._contact_rows()
                yield from self._move((cx, cy, z_grasp + 0.012), 0.06)
                shrink = 0.0
                for _ in range(6):  # watch a moment for slow creep
                    yield self._action()
                    shrink = max(shrink, length0 - self._contact_rows())
                if shrink < 0.7:  # creep of a few mm happens even at twice the Coulomb force
                    break
                force *= 1.5
                yield from self._move((cx, cy, z_grasp + 0.012), 0.1, grip=self._grip_for(half[1], force))
                yield from self._move((cx, cy, z_grasp), 0.06)
                yield from self._hold(3)
            force *= 1.25  # margin for the transport; 1.5 x 1.25 stays below the 2x breaking margin
            yield from self._move(self.tcp, 0.1, grip=self._grip_for(half[1], force))
        yield from self._move((cx, cy, 0.08), 0.08)
        yield from self._move((tx, ty, 0.08), 0.12)
        yield from self._move((tx, ty, t.FLOOR + 0.004 + z_grasp), 0.06)
        yield from self._move(self.tcp, 0.1, grip=g_open)
        yield from self._hold(5)
        yield from self._move((tx, ty, 0.10), 0.1)
        yield from self._hold_forever()

    def _script_cap(self) -> Iterator[np.ndarray]:
        t, cfg = self.env.task, self.env.cfg
        (bx, by), r = t.visible["bottle_xy"], t.visible["cap_r"]
        z_grasp = t.CAP_Z - t.CAP_H / 2 + 0.003 + cfg.pad_size[1] / 2  # fingertips 3 mm above the cap's rim
        g_open, g_close = self._grip_for(r, 0.0) - 0.3, self._grip_for(r, 12.0)
        yield from self._move((bx, by, 0.20), 0.15, grip=g_open, perturb=True)
        yield from self._move((bx, by, z_grasp), 0.08)
        yield from self._move((bx, by, z_grasp), 0.1, grip=g_close)
        yield from self._hold(10)
        pitch = t.visible["pitch"]
        if self.mode != "tactile":
            turns = t.hidden["turns"] + 0.1 if self.mode == "oracle" else cfg.cap_turns_nominal
            yaw = self.yaw + 2 * math.pi * turns
            yield from self._move(self.tcp + (0, 0, pitch * turns), 1.0, yaw=yaw)
        else:  # quarter turns; after each, pull up 8 mm: an engaged cap stays and the pads slide up it
            turned = 0.0
            while turned < 1.6:
                turned += 0.25
                yield from self._move(self.tcp + (0, 0, pitch * 0.25), 1.0, yaw=self.yaw + math.pi / 2)
                c0 = self._row_centroid()
                yield from self._move(self.tcp + (0, 0, 0.008), 0.08)
                yield from self._hold(3)
                if not self._row_centroid() - c0 > 0.3:
                    break
                yield from self._move(self.tcp - (0, 0, 0.008), 0.08)
        yield from self._move(self.tcp + (0, 0, 0.05), 0.06)
        yield from self._hold_forever()

    def _script_wipe(self) -> Iterator[np.ndarray]:
        t, cfg = self.env.task, self.env.cfg
        v = t.visible
        front = t.FELT[1][1] + t.FELT[0][1]  # felt face, m in +y from the TCP
        z = v["strip_z"] - t.FELT[1][2]
        x0, x1 = v["mark_x"][0] - 0.02, v["mark_x"][-1] + 0.02
        y_touch = v["board_y"] - front
        f_target = sum(cfg.wipe_force_band) / 2 - 0.25
        yield from self._move((x0, y_touch - 0.03, z), 0.12, perturb=True)
        if self.mode != "tactile":
            k = t.hidden["stiffness"] if self.mode == "oracle" else cfg.wipe_stiffness_nominal
            yield from self._move((x0, y_touch + f_target / k, z), 0.03)
            n = int((x1 - x0) / 0.07 * self.env.fps)
            for i in range(n):  # the oracle also corrects with the true press force (privileged)
                self.tcp[0] = x0 + (x1 - x0) * (i + 1) / n
                if self.mode == "oracle":
                    err = f_target - getattr(t, "press_force", 0.0)
                    self.tcp[1] += float(np.clip(0.3 * err / k, -0.001, 0.001))
                yield self._action()
        else:  # find contact, measure the mount's stiffness from force vs depth, then regulate the force
            l0, r0 = self._pads()
            press = lambda: (self._pads()[1] - self._pads()[0]) - (r0 - l0)  # N pushing the eraser to -y
            yield from self._move((x0, y_touch - 0.003, z), 0.03)  # 3 mm before the visible board face
            touch = []  # (y, force) while creeping in at 6 mm/s, from first contact up to 1.5 N
            for _ in range(300):
                f = press()
                if f > 0.3:
                    touch.append((self.tcp[1], f))
                if f >= 1.5:
                    break
                self.tcp[1] += 0.0001
                yield self._action()
            yield from self._hold(8)
            f_now = press()
            if len(touch) >= 2 and touch[-1][0] > touch[0][0]:  # slope of force over depth: the stiffness
                k_hat = max(100.0, (touch[-1][1] - touch[0][1]) / (touch[-1][0] - touch[0][0]))
            else:  # reached 1.5 N within one step: as stiff as the cell gets
                k_hat = cfg.wipe_stiffness_range[1]
            yield from self._move((x0, self.tcp[1] + (f_target - f_now) / k_hat, z), 0.02)
            n = int((x1 - x0) / 0.07 * self.env.fps)
            for i in range(n):  # stroke with integral force control on the pad imbalance
                self.tcp[0] = x0 + (x1 - x0) * (i + 1) / n
                self.tcp[1] += float(np.clip(0.3 * (f_target - press()) / k_hat, -0.001, 0.001))
                yield self._action()
        yield from self._move(self.tcp - (0, 0.04, 0), 0.05)
        yield from self._hold_forever()


# ---------------------------------------------------------------------------------------------
# success table and speed benchmark
# ---------------------------------------------------------------------------------------------
def run_episode(env: Env, policy: Callable[[dict], np.ndarray], seed: int) -> dict:
    """Run one episode of `policy` from `env.reset(seed)`; returns {"success", "failed", "steps"}."""
    obs, info = env.reset(seed=seed)
    for _ in range(env.max_steps):
        obs, _, terminated, truncated, info = env.step(policy(obs))
        if terminated or truncated:
            break
    return {"success": bool(info["success"]), "failed": bool(info["failed"]), "steps": int(info["steps"])}


def run_experts(tasks=TASKS, modes=MODES, conditions=("normal",), trials: int = 20, seed: int = 0,
                progress: bool = True) -> dict:
    """Success table of the scripted controllers: {task: {mode: {condition: {"success_rate", ...}}}}.

    Episode i of every cell uses seed `seed + i`, so the controllers face the same scenes. The scripted
    controllers do not look at images, so none are rendered (the condition still changes the scene).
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
            env = Env(task, condition=cond, render=False)
            for mode in modes:
                expert = Expert(env, mode)
                outcomes = []
                for i in range(trials):
                    expert.reset()
                    outcomes.append(run_episode(env, expert.act, seed + i))
                    bar.update(1)
                wins = [o["success"] for o in outcomes]
                table.setdefault(task, {}).setdefault(mode, {})[cond] = {
                    "success_rate": float(np.mean(wins)), "successes": int(sum(wins)), "trials": trials,
                    "seeds": [seed, seed + trials - 1], "mean_steps": float(np.mean([o["steps"] for o in outcomes]))}
            env.close()
    bar.close()
    return table


def benchmark(steps: int = 600, task: str = "peg", image_size: int = 64, seed: int = 0, repeats: int = 5) -> dict:
    """env.step rate with both cameras, the raw PyBullet bound on the same scene, and the rate without images.

    The actions are the oracle's, recorded first (untimed) so the timed loops do only stepping. The raw
    bound runs the same number of stepSimulation calls (substeps per step) and getCameraImage calls (two
    per step, same size, renderer, flags and camera poses as the rendered run) on the same scene, with
    nothing else but one setJointMotorControlArray call per step that moves the arm along the same targets
    (without it the wrist camera would look at an empty scene and draw fewer pixels). Rates in steps/s.
    """
    env = Env(task, image_size=image_size, render=False)
    expert = Expert(env, "oracle")
    obs, _ = env.reset(seed=seed)
    actions = []
    for _ in range(steps):
        a = expert.act(obs)
        actions.append(a)
        obs, *_ = env.step(a)
    env.close()

    views = []  # camera poses of the rendered run, so the raw bound draws the same pictures

    def timed(render: bool) -> float:
        e = Env(task, image_size=image_size, render=render)
        e.reset(seed=seed)
        t0 = time.perf_counter()
        for a in actions:
            e.step(a)
            if render:
                views.append(e.views)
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
        views.clear()
        rendered = max(rendered, timed(True))
        bound = max(bound, raw())
        no_render = max(no_render, timed(False))
    return {"task": task, "steps": steps, "image_size": image_size,
            "steps_per_s_render": round(rendered, 1), "raw_bound_steps_per_s": round(bound, 1),
            "render_over_raw": round(rendered / bound, 3), "steps_per_s_no_render": round(no_render, 1),
            "targets": {"steps_per_s_render": ">= 150", "render_over_raw": ">= 0.85", "steps_per_s_no_render": ">= 1000"}}
