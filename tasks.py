"""The four contact-rich tasks of the simulated cell and the scripted controllers that solve them.

Every task has a hidden physical variable that decides success, is not visible to the cameras, and is felt
by the pads (ForeTac-VLA Sec. IV-A). A `Task` builds its objects in the scene of a `sim.Env`, keeps its
hidden variable, drives its mechanisms each step and judges success; the `Expert` next to them knows, per
task, how each controller copes with that variable. The env owns the scene, the arm and the pads.

Design choices
- **Episodes.** Object poses are randomized per episode by +-2-4 cm (the arm's start pose by +-1-2 cm),
  scaled by `SimConfig.pose_scale` (0: fixed poses, only the hidden variable changes); every draw comes
  from the env's one local `np.random.Generator`, so an episode is fixed by its seed. Episodes terminate
  on success or on an irrecoverable failure (broken chip, damaged board) and truncate at the task's step
  limit (`SimConfig.max_steps`).
- **Tasks.**
  * `peg`: a 20 mm square peg (held at the start) into a chamfered hole with 0.5 mm clearance per side.
    Hidden: the hole's collision body is offset along the gripper's closing axis by 1.5-4 mm from where it
    is drawn (the error of a camera estimate). The chamfer pushes the peg sideways, which the pads feel as a
    left/right imbalance. Success: peg inserted 15 mm.
  * `chip`: pick a fragile chip and place it in a tray. Hidden: its mass (20-320 g, log-uniform) and its
    breaking force (2-3x the grip force per pad needed to hold it, which is 1.5x the Coulomb bound
    m g / (2 mu) because Bullet's friction creeps). Too weak a grip slips out; too strong breaks it (the
    chip turns red). The pads feel the contact shrink toward the fingertip rows when it slips. Success: in
    the tray, unbroken, released.
  * `cap`: unscrew a cap from a fixed bottle and lift it. The cap is a link of the bottle on a prismatic
    (thread lift, 2 mm per turn, stiff while engaged) and a revolute joint (0.05 N m thread friction).
    Hidden: the number of turns before the thread releases (0.5-1.25, nominal 3/4). While engaged, pulling
    up makes the pads slide up the cap (the contact moves toward the fingertip rows); once released the cap
    slides off freely and comes with the fingers. Success: cap lifted 30 mm above the height at which the
    thread released it.
  * `wipe`: press an eraser (held at the start) against a vertical board and wipe a marked strip of 10
    marks. Hidden: the stiffness of the board's compliant mount (250-4000 N/m, log-uniform; an explicit
    spring-damper, damping ratio 0.7, on a 0.5 kg plate), so the press depth that gives 4 N at the nominal
    1000 N/m gives anywhere from 1 to 16 N. The board is vertical so that the press force pushes the eraser
    along the closing axis: the pads feel it as a left/right imbalance (a normal-pressure pad cannot feel a
    push along the finger). A mark is wiped (turns white) while the press force is inside [2.5, 6] N; above
    6 N the board is damaged (failure). Success: 80 % of the marks wiped.
- **Fixed object values** (class constants of the tasks): peg 20 x 20 x 60 mm, 50 g, friction 0.3 (a
  smooth machined part), hole block friction 0.3; chip 30 x 20 x 16 mm; tray 90 x 70 mm inside, 15 mm
  walls; bottle 30 mm radius with a 14 mm neck, cap 18 mm radius x 20 mm, 20 g, friction 1.0 (ribbed);
  eraser: 40 x 20 x 35 mm handle + 50 x 90 x 20 mm felt, 60 g, felt-board friction 0.24 (0.8 x 0.3);
  board 320 x 200 mm, 0.5 kg. The ranges and nominal values of the hidden variables are `SimConfig` fields.
- **Scripted controllers** (`Expert`, one per mode of `MODES`): Cartesian smoothstep moves of the grasp
  point, turned into joint targets by `kinematics.ur_ik`. Every controller adds 0.5-0.8 s free-space
  detours of 1-2.5 cm that it returns from (`detours`; executed, but recorded as the unperturbed path,
  as in DART, so demonstrations show recoveries and never the detour itself); the peg's last approach
  above the block may also veer 2-6 mm sideways and come back before contact. `oracle` reads the
  hidden variable; `nominal` assumes the nominal value (hole where drawn, 80 g chip, 3/4 turn, 1000 N/m board);
  `tactile` gets it from the pads: slides the peg toward the weaker pad while the chamfer pushes, raises
  the grip 1.5x each time a 12 mm lift test shows slip, turns the cap a quarter at a time and tests
  whether a pull slides the pads (each later quarter turn made on the way back down), and measures the
  board's force-vs-depth slope on contact, then holds the press force with integral control on the imbalance. Whatever `tactile` decides rests on the
  observations (object poses, joints, pads), never on the hidden variable; it does keep memory of earlier
  readings (the imbalance before a descent, the slope it measured, the force it reached, the turns so far).
- **Failures.** `Task.failure()` says why an unsuccessful episode failed, one of the task's `FAILURES`;
  `sim.Env` reports it in `info["failure"]` at the last step.

Imports numpy, pybullet and `kinematics`; `sim.py` builds on this module, never the other way round.
"""
from __future__ import annotations

import math
import os
import sys
from typing import TYPE_CHECKING, Any, Iterator

import numpy as np

from kinematics import down_rotation, ur_ik

if TYPE_CHECKING:
    from sim import Env, SimConfig


def _import_pybullet_quietly() -> Any:
    """Import pybullet without its C-level "pybullet build time" banner on stderr, which would
    otherwise precede every one-sentence error message of the command line."""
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

MODES = ("oracle", "nominal", "tactile")  # the scripted controllers, see `Expert`


# ---------------------------------------------------------------------------------------------
# scene primitives (also used by sim.Env for the table and the clutter)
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


def _jitter(rng: np.random.Generator, cfg: SimConfig, half: float) -> float:
    """A pose offset in [-half, half]·cfg.pose_scale (one draw whatever the scale, so a seed's hidden
    variables do not depend on it)."""
    return float(rng.uniform(-1.0, 1.0)) * half * cfg.pose_scale


def _unit(x: float, lo: float, hi: float) -> float:
    """x in [lo, hi] -> [-1, 1]."""
    return float(2 * (x - lo) / (hi - lo) - 1) if hi > lo else 0.0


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

    def __init__(self, env: Env, rng: np.random.Generator):
        self.env, self.cid, self.cfg = env, env.cid, env.cfg
        self.hidden: dict[str, float] = {}  # the privileged variable(s), only the oracle reads them
        self.visible: dict[str, Any] = {}  # what a vision system could estimate (object poses, sizes)
        self.failed = False
        self.build(rng)

    HELD_GRIP = 0.95  # start command of a pre-grasped 20 mm object on the linear spring: 7.9 mm past it, 7.9 N per pad

    def _held_grip(self, half_width: float) -> float:
        """Start command for a pre-grasped object of this half width: `HELD_GRIP` on the linear spring, and
        on a bent one (`SimConfig.grip_spring_scale`) the command that squeezes it as hard."""
        cfg = self.cfg
        if cfg.grip_spring_scale == 0:
            return self.HELD_GRIP
        force = cfg.grip_stiffness * (self.HELD_GRIP * cfg.stroke / 2 - (cfg.stroke / 2 - half_width))
        return cfg.grip_command(half_width, force)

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

    def hidden_feature(self) -> float:
        """The hidden variable scaled to [-1, 1] over its range (log scale where it is drawn log-uniformly);
        for `SimConfig.privileged_state` (the learner-capacity check) and for reports (`hidden_summary`)."""
        raise NotImplementedError

    HIDDEN: tuple[str, str, float] = ("", "", 1.0)  # (key of `hidden` that is drawn, unit, scale to that unit)

    def hidden_summary(self) -> dict:
        """The drawn hidden variable as evaluation reports it: {"name", "unit", "value" (in unit), "feature"}."""
        key, unit, scale = self.HIDDEN
        return {"name": key.replace("_", " "), "unit": unit, "value": float(self.hidden[key]) * scale,
                "feature": float(self.hidden_feature())}

    FAILURES: tuple[str, ...] = ()  # every reason `failure` can give, in the order tables list them

    def failure(self) -> str:
        """Why the episode has not succeeded (one of `FAILURES`), judged from the scene as it is now."""
        raise NotImplementedError

    def _held(self, body: int, link: int | None = None) -> bool:
        """True while `body` (or its `link`) touches both fingers (it is in the grasp)."""
        env = self.env
        return all(_contact_force(self.cid, env.robot, body, f, link) > 0 for f in env.finger_links)

    def keep_out(self) -> list[tuple[float, float, float, float, float]]:
        """Capsules (x0, y0, x1, y1, radius) on the table that clutter must stay out of: each task object
        with the room the open fingers need around it, and the tool's path between its working points
        (a disc is a capsule of zero length)."""
        return []

    def looks(self) -> list[tuple[str, tuple, tuple]]:
        """(shape, size, rgba) of the task's own objects ("box": half extents, "cyl": (radius, height)), so
        that clutter can put look-alikes beside them."""
        return []


class PegTask(Task):
    """Peg insertion; hidden offset of the hole along the closing axis (world y)."""

    name = "peg"
    HIDDEN = ("hole_offset_y", "mm", 1e3)
    PEG_HALF = (0.01, 0.01, 0.03)  # m, 20 x 20 x 60 mm peg
    Z_TOP = 0.03  # m, top of the hole block

    def build(self, rng):
        cfg, cid = self.cfg, self.cid
        xh, yh = 0.52 + _jitter(rng, cfg, 0.03), 0.04 + _jitter(rng, cfg, 0.03)
        delta = float(rng.choice([-1.0, 1.0]) * rng.uniform(*cfg.peg_offset_range))
        self.hidden = {"hole_offset_y": delta}
        self.visible = {"hole_xy": np.array([xh, yh]), "z_top": self.Z_TOP}
        c, out, zt, opening = cfg.peg_chamfer, 0.045, self.Z_TOP, self._opening()
        boxes = [((out, out, 0.0025), (0, 0, 0.0025), (0, 0, 0, 1))]  # floor, hole 25 mm deep
        L, T = c * math.sqrt(2), 0.004
        for axis in (0, 1):  # walls normal to x (axis 0) and to y (axis 1)
            h = opening[axis]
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
        self.start_yaw, self.start_grip = 0.0, self._held_grip(self.PEG_HALF[1])

    def success(self):
        p = _pos(self.cid, self.peg)
        return bool(self._over_hole(p) and p[2] - self.PEG_HALF[2] <= self.Z_TOP - self.cfg.peg_depth)

    def _opening(self) -> np.ndarray:
        """Half widths (m) of the hole's straight part along world x and y [2]."""
        return self.PEG_HALF[0] + np.array([self.cfg.peg_clearance_x, self.cfg.peg_clearance])

    def _over_hole(self, p: np.ndarray) -> bool:
        """Whether the peg's centre `p` [3] lies over the true hole's opening (2 mm of slack)."""
        return bool(np.all(np.abs(p[:2] - self.true_xy) < self._opening() + 0.002))

    def hidden_feature(self):
        return self.hidden["hole_offset_y"] / self.cfg.peg_offset_range[1]

    FAILURES = ("peg dropped", "peg jammed in the hole", "peg missed the hole")

    def failure(self):
        p = _pos(self.cid, self.peg)
        if not self._held(self.peg):
            return "peg dropped"
        return "peg jammed in the hole" if self._over_hole(p) else "peg missed the hole"

    def keep_out(self):
        (sx, sy), (hx, hy), (tx, ty) = self.start_tcp[:2], self.visible["hole_xy"], self.true_xy
        return [(tx, ty, tx, ty, 0.085), (sx, sy, hx, hy, 0.07), (sx, sy, tx, ty, 0.07)]

    def looks(self):
        return [("box", self.PEG_HALF, (0.8, 0.2, 0.2, 1)), ("box", (0.045, 0.045, 0.015), (0.6, 0.62, 0.66, 1))]


class ChipTask(Task):
    """Fragile chip of hidden mass and breaking force: pick from the table, place in the tray."""

    name = "chip"
    HIDDEN = ("mass", "g", 1e3)
    CHIP_HALF = (0.015, 0.010, 0.008)  # m, 30 x 20 x 16 mm package: about 3 taxel rows in the grasp
    GRASP_Z = 0.0015  # m, fingertip height above the table when grasping
    TRAY_INNER = (0.045, 0.035)  # m, half inner size of the tray
    FLOOR = 0.005  # m, tray floor top

    def build(self, rng):
        cfg, cid = self.cfg, self.cid
        m = _loguniform(rng, *cfg.chip_mass_range)
        # N per pad that holds it through the lift: chip_creep_factor x the Coulomb bound m g / (2 mu), because
        # Bullet's friction creeps (in this cell at 1.3x the chip slides 5-20 mm out during a 6 cm lift, at 1.6x ~3 mm)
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
        touching = _contact_force(self.cid, self.env.robot, self.chip) > 0
        return bool(self._in_tray(p) and p[2] < self.FLOOR + 0.02 and not touching)

    def _in_tray(self, p: np.ndarray) -> bool:
        """Whether the chip's centre `p` [3] lies within the tray's inner walls (in x and y)."""
        t = self.visible["tray_xy"]
        return bool(abs(p[0] - t[0]) < self.TRAY_INNER[0] and abs(p[1] - t[1]) < self.TRAY_INNER[1])

    def hidden_feature(self):
        return _unit(math.log(self.hidden["mass"]), *np.log(self.cfg.chip_mass_range))

    FAILURES = ("chip broken", "chip not picked up", "chip dropped", "chip not released", "chip not placed in time")

    def failure(self):
        if self.broken:
            return "chip broken"
        p = _pos(self.cid, self.chip)
        if self._held(self.chip):
            return "chip not released" if self._in_tray(p) else "chip not placed in time"
        lifted = p[2] > self.CHIP_HALF[2] + 0.005
        near_start = np.linalg.norm(p[:2] - self.visible["chip_xy"]) < 0.02
        return "chip not picked up" if near_start and not lifted else "chip dropped"

    def keep_out(self):
        (sx, sy), (cx, cy), (tx, ty) = self.start_tcp[:2], self.visible["chip_xy"], self.visible["tray_xy"]
        return [(cx, cy, cx, cy, 0.07), (tx, ty, tx, ty, 0.09), (sx, sy, cx, cy, 0.07), (cx, cy, tx, ty, 0.07)]

    def looks(self):
        return [("box", self.CHIP_HALF, (0.15, 0.5, 0.25, 1)), ("box", (0.05, 0.04, 0.0075), (0.3, 0.3, 0.75, 1))]


class CapTask(Task):
    """Cap on a fixed bottle; hidden number of turns before the thread releases."""

    name = "cap"
    HIDDEN = ("turns", "turns", 1.0)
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

    def hidden_feature(self):
        return _unit(self.hidden["turns"], *self.cfg.cap_turns_range)

    FAILURES = ("cap still threaded", "cap dropped", "cap not lifted in time")

    def failure(self):
        if not self.released:
            return "cap still threaded"
        return "cap not lifted in time" if self._held(self.bottle, link=1) else "cap dropped"  # link 1: the cap

    def keep_out(self):
        (sx, sy), (bx, by) = self.start_tcp[:2], self.visible["bottle_xy"]
        return [(bx, by, bx, by, 0.08), (sx, sy, bx, by, 0.07)]

    def looks(self):
        return [("cyl", (0.03, 0.06), (0.2, 0.55, 0.3, 1)), ("cyl", (self.CAP_R, self.CAP_H), (0.9, 0.85, 0.2, 1))]


class WipeTask(Task):
    """Eraser pressed on a vertical board whose compliant mount has hidden stiffness; wipe the marked strip."""

    name = "wipe"
    HIDDEN = ("stiffness", "N/m", 1.0)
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
        self.start_yaw, self.start_grip = 0.0, self._held_grip(self.HANDLE[0][1])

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

    def hidden_feature(self):
        return _unit(math.log(self.hidden["stiffness"]), *np.log(self.cfg.wipe_stiffness_range))

    FAILURES = ("board pressed too hard", "eraser dropped", "strip not wiped")

    def failure(self):
        if self.failed:
            return "board pressed too hard"
        return "strip not wiped" if self._held(self.eraser) else "eraser dropped"

    def keep_out(self):
        (sx, sy), xc, yb = self.start_tcp[:2], self.visible["board_x"], self.visible["board_y"]
        return [(xc - 0.17, yb + 0.03, xc + 0.17, yb + 0.03, 0.045),  # the board, its frame and mount
                (xc - 0.15, yb - 0.03, xc + 0.15, yb - 0.03, 0.07),  # the stroke along the strip
                (sx, sy, xc - 0.12, yb - 0.03, 0.07)]  # the approach

    def looks(self):
        return [("box", self.HANDLE[0], (0.55, 0.35, 0.2, 1)), ("box", (0.008, 0.008, 0.003), (0.1, 0.2, 0.7, 1))]


TASK_CLASSES = {"peg": PegTask, "chip": ChipTask, "cap": CapTask, "wipe": WipeTask}


# ---------------------------------------------------------------------------------------------
# scripted controllers
# ---------------------------------------------------------------------------------------------
class Expert:
    """Scripted controller for every task and mode of `MODES`: `act(obs) -> action [A]`, `reset()` between episodes.

    mode `oracle` reads the hidden variable (privileged); `nominal` sees the object poses (what vision could
    estimate) and assumes the hidden variable's nominal value; `tactile` has the same knowledge as `nominal`
    and infers what it needs from the pads online. With `detours` (the default) every mode adds small
    free-space perturbations that it recovers from, so demonstrations contain corrections. Moves are Cartesian (smoothstep profile) and converted
    to joint targets with damped-least-squares IK seeded by the previous command, so they are smooth in
    joint space too.
    """

    YAW_RATE = 0.9 * math.pi  # rad/s of wrist rotation, under the 180 deg/s joint limit
    PERTURB_P, PERTURB_SIZE = 0.5, (0.01, 0.025)  # chance per free-space move, size (m) of a detour
    FINE_P, FINE_SIZE = 0.5, (0.002, 0.006)  # chance per final approach, size (m) of its sideways detour: the
    #   few mm by which a learned policy arrives beside the peg's hole, which the free-space detours never show
    CHIP_RELEASE_Z = 0.012  # m, fingertips above the tray floor where the chip teacher opens: a policy that
    #   descends a few mm further still opens above the floor instead of pressing the chip onto it (the chip
    #   then slides up the pads as in a failed slip test, and a policy answers with a squeeze)

    def __init__(self, env: Env, mode: str, detours: bool = True):
        if mode not in MODES:
            raise ValueError(f"unknown expert mode {mode!r}; valid modes are {', '.join(MODES)}")
        self.env, self.mode, self.detours = env, mode, detours
        self._episode = None

    def reset(self) -> None:
        """Forget the current episode; the next `act` starts the script for the env's current episode."""
        self._episode = None

    def act(self, obs: dict) -> np.ndarray:
        """Next action float [A] for observation `obs`, to execute. `self.label` is then the action a
        demonstration should record for this step: the same, except during a detour (see `_action`)."""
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
        self.offset = np.zeros(3)  # transient perturbation of the commanded TCP (a detour)
        self.free_space = False  # inside a free-space move (`_move(perturb=True)`), read by collect.PerturbedBursts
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
              perturb: bool = False, fine: bool = False) -> Iterator[np.ndarray]:
        """Smoothstep Cartesian move of the TCP (and yaw, grip) to the target at about `speed` m/s.

        `perturb`: maybe a free-space detour (`PERTURB_*`). `fine`: maybe a sideways (x-y) detour of a few mm
        (`FINE_*`) over the first 80 % of the move, for a last approach that ends just above a contact."""
        p0, y0, g0 = self.tcp.copy(), self.yaw, self.grip
        p1 = np.asarray(target, dtype=float)
        y1 = y0 if yaw is None else yaw
        g1 = g0 if grip is None else grip
        dur = max(np.linalg.norm(p1 - p0) / speed, abs(y1 - y0) / self.YAW_RATE, 2 * self.dt)
        n = int(math.ceil(dur / self.dt))
        bump = None
        if perturb and self.detours and n > 60 and self.rng.random() < self.PERTURB_P:
            d = self.rng.normal(size=3)
            d[2] = abs(d[2]) * 0.3  # detours stay above the path, never into the table
            d *= self.rng.uniform(*self.PERTURB_SIZE) / np.linalg.norm(d)
            start = int(self.rng.integers(0, n // 2))
            bump = (d, start, min(n, start + int(self.rng.integers(30, 50))))  # 0.5-0.8 s: < 0.1 g
        elif fine and self.detours and self.rng.random() < self.FINE_P:
            d = np.append(self.rng.normal(size=2), 0.0)
            d *= self.rng.uniform(*self.FINE_SIZE) / np.linalg.norm(d)
            bump = (d, 0, max(2, int(0.8 * n)))  # back on the path before the last fifth of the move
        self.free_space = perturb
        for i in range(1, n + 1):
            s = i / n
            s = s * s * (3 - 2 * s)
            self.tcp, self.yaw, self.grip = p0 + s * (p1 - p0), y0 + s * (y1 - y0), g0 + s * (g1 - g0)
            if bump is not None:
                d, a, b = bump
                self.offset = d * math.sin(math.pi * (i - a) / (b - a)) if a <= i < b else np.zeros(3)
            yield self._action()
        self.offset, self.free_space = np.zeros(3), False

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

    def _squeeze(self) -> float:
        """Mean of the two pads' forces (N): how hard the gripper squeezes a held object."""
        return sum(self._pads()) / 2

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
        """Gripper command that squeezes an object of this half width with `force` N per pad, by the spring
        law this mode knows: the oracle the episode's own, the others the cell's nominal one (`Env.base_cfg`).
        The two differ when the cell draws its spring per episode (`SimConfig.grip_spring_scales`); then only
        the pads tell how hard a command squeezes, and the tactile expert corrects it (`_squeeze_to`)."""
        cfg = self.env.cfg if self.mode == "oracle" else self.env.base_cfg
        return cfg.grip_command(half_width, force)

    SQUEEZE_GAIN, SQUEEZE_STEP = 0.008, 0.002  # command per N of force error (0.34 mm/N), and at most per step
    CONTACT_N = 0.02  # N on a pad that counts as touching: a finger still travelling reads 0

    def _regrip(self, half_width: float, force: float) -> float:
        """Command for a harder (or softer) squeeze of a held object: the present command plus the nominal
        law's difference between `force` and the pads' present reading, so that a spring stiffer or softer
        than the nominal one changes the step, not the force held before it."""
        return self.grip + self._grip_for(half_width, force) - self._grip_for(half_width, self._squeeze())

    def _squeeze_to(self, force: float, max_n: int = 60) -> Iterator[np.ndarray]:
        """Force loop on the pads: while both pads touch (> CONTACT_N) and the reading is steady (it moved
        less than 5 % of `force` since the last step; a closing finger's is not), move the gripper command
        by SQUEEZE_GAIN x (force - mean pad reading), at most SQUEEZE_STEP; stop when the reading is within
        10 % of `force` N for 3 steps in a row. Every step depends on the readings and the command alone,
        which the policy observes too."""
        n_ok, before = 0, None
        for _ in range(max_n):
            l, r = self._pads()
            now = (l + r) / 2
            err = force - now
            n_ok = n_ok + 1 if abs(err) <= 0.1 * force else 0
            if n_ok >= 3:
                return
            if min(l, r) > self.CONTACT_N and before is not None and abs(now - before) < 0.05 * force:
                self.grip += float(np.clip(self.SQUEEZE_GAIN * err, -self.SQUEEZE_STEP, self.SQUEEZE_STEP))
            before = now
            yield self._action()

    # -- task scripts ----------------------------------------------------------------------
    def _script_peg(self) -> Iterator[np.ndarray]:
        t, cfg = self.env.task, self.env.cfg
        (hx, hy), zt = t.visible["hole_xy"], t.visible["z_top"]
        dz = t.held[1] + t.PEG_HALF[2]  # TCP height above the peg's bottom
        dy = t.hidden["hole_offset_y"] if self.mode == "oracle" else 0.0
        yield from self._move((hx, hy + dy, zt + dz + 0.04), 0.15, perturb=True)
        yield from self._move((hx, hy + dy, zt + dz + 0.003), 0.06, fine=True)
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
        yield from self._hold(6)  # the fingers close onto the chip
        if self.mode == "tactile":
            yield from self._squeeze_to(force)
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
                yield from self._move((cx, cy, z_grasp + 0.012), 0.1, grip=self._regrip(half[1], force))
                yield from self._squeeze_to(force)
                yield from self._move((cx, cy, z_grasp), 0.06)
                yield from self._hold(3)
            force *= 1.25  # margin for the transport; 1.5 x 1.25 stays below the 2x breaking margin
            yield from self._move(self.tcp, 0.1, grip=self._regrip(half[1], force))
            yield from self._squeeze_to(force)
        yield from self._move((cx, cy, 0.08), 0.08)
        yield from self._move((tx, ty, 0.08), 0.12)
        yield from self._move((tx, ty, t.FLOOR + self.CHIP_RELEASE_Z + z_grasp), 0.06)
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
        else:  # quarter turns; after each, pull up 8 mm: an engaged cap stays and the pads slide up it.
            # Each later quarter turn is made on the way back down from the pull, so no state recurs: were the
            # descent and the turn separate moves, the state after descending would equal the state after the
            # previous turn, and only the script's memory would tell "pull next" from "turn next".
            turned, down = 0.25, 0.0
            while True:
                yield from self._move(self.tcp + (0, 0, pitch * 0.25 - down), 1.0, yaw=self.yaw + math.pi / 2)
                c0 = self._row_centroid()
                yield from self._move(self.tcp + (0, 0, 0.008), 0.08)
                yield from self._hold(3)
                if not self._row_centroid() - c0 > 0.3 or turned >= 1.6:
                    break
                turned, down = turned + 0.25, 0.008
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

