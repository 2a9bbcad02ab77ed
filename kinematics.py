"""UR7e kinematics in numpy: the one Denavit-Hartenberg chain the simulator and the real cell share.

- The UR7e has the UR5e's kinematics: d1=0.1625, a2=-0.425, a3=-0.3922, d4=0.1333, d5=0.0997,
  d6=0.0996 m, alpha=(pi/2, 0, 0, pi/2, -pi/2, 0) (Universal Robots' published DH parameters; the base
  frame is UR's DH "base" frame).
- `dh_frames` takes the parameters as arguments, because a real arm's calibrated values
  (`robot_drivers.ArmConfig.dh_*`) differ from the nominal ones by fractions of a millimetre.
- `ur_ik` is local damped least squares: the scripted controllers move in small steps, so the seed is
  always close. Deterministic, no randomness.

Imports nothing of the project, pybullet or torch: `sim.py` and `robot.py` both build on it.
"""
from __future__ import annotations

import math
from typing import Iterable

import numpy as np

UR_D = (0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996)  # m
UR_A = (0.0, -0.425, -0.3922, 0.0, 0.0, 0.0)  # m
UR_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)  # rad
JOINT_LIMITS = np.array([[-2 * math.pi, 2 * math.pi]] * 6)  # rad, [6, 2]
JOINT_LIMITS[2] = (-math.pi, math.pi)  # elbow: the UR's own limit (self-collision beyond)
PALM_LENGTH, FINGER_LENGTH, FINGER_THICK = 0.10, 0.05, 0.01  # m, 2F-85-like: flange to fingertip 150 mm
TCP_OFFSET = PALM_LENGTH + FINGER_LENGTH - 0.0375 / 2  # m, tool0 -> centre of the pads (grasp point)


def dh_frames(q: Iterable[float], a: Iterable[float] = UR_A, d: Iterable[float] = UR_D,
              alpha: Iterable[float] = UR_ALPHA) -> list[np.ndarray]:
    """Frames [T_0 .. T_6] (4x4 each, base frame) of joint angles q [6], standard DH; T_6 is tool0."""
    frames, T = [np.eye(4)], np.eye(4)
    for qi, ai, di, al in zip(q, a, d, alpha):
        ct, st, ca, sa = math.cos(qi), math.sin(qi), math.cos(al), math.sin(al)
        T = T @ np.array([[ct, -st * ca, st * sa, ai * ct],
                          [st, ct * ca, -ct * sa, ai * st],
                          [0.0, sa, ca, di],
                          [0.0, 0.0, 0.0, 1.0]])
        frames.append(T)
    return frames


def tcp_position(q: Iterable[float], a: Iterable[float], d: Iterable[float], alpha: Iterable[float],
                 tcp_offset: float) -> np.ndarray:
    """TCP position [3] (m, base frame): `tcp_offset` along tool0's z axis."""
    return (dh_frames(q, a, d, alpha)[-1] @ np.array([0.0, 0.0, tcp_offset, 1.0]))[:3]


def down_rotation(yaw: float) -> np.ndarray:
    """Tool orientation pointing down (tool z = -world z), closing axis (tool y) at angle yaw from world y."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[-c, -s, 0.0], [-s, c, 0.0], [0.0, 0.0, -1.0]])  # Rz(yaw) @ Ry(pi)


def ur_ik(p_tcp: np.ndarray, R: np.ndarray, q_seed: np.ndarray, iters: int = 30) -> np.ndarray:
    """Joint angles [6] putting the grasp point (TCP) at p_tcp [3] with tool rotation R [3, 3], from q_seed."""
    p_tool = p_tcp - R[:, 2] * TCP_OFFSET
    q = np.array(q_seed, dtype=float)
    for _ in range(iters):
        F = dh_frames(q)
        T = F[-1]
        e_p = p_tool - T[:3, 3]
        e_r = 0.5 * sum(np.cross(T[:3, k], R[:, k]) for k in range(3))
        err = np.concatenate([e_p, e_r])  # [6] position + orientation error
        if np.abs(err).max() < 1e-7:
            break
        J = np.zeros((6, 6))  # geometric Jacobian of tool0
        for i in range(6):
            z, o = F[i][:3, 2], F[i][:3, 3]
            J[:3, i] = np.cross(z, T[:3, 3] - o)
            J[3:, i] = z
        q += J.T @ np.linalg.solve(J @ J.T + 1e-6 * np.eye(6), err)
    return np.clip(q, JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1])
