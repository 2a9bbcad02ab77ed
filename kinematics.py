"""UR7e kinematics in numpy: the one Denavit-Hartenberg chain the simulator and the real cell share.

- The UR7e has the UR5e's kinematics: d1=0.1625, a2=-0.425, a3=-0.3922, d4=0.1333, d5=0.0997,
  d6=0.0996 m, alpha=(pi/2, 0, 0, pi/2, -pi/2, 0) (Universal Robots' published DH parameters; the base
  frame is UR's DH "base" frame).
- `dh_frames` takes the parameters as arguments, because a real arm's calibrated values
  (`robot_drivers.ArmConfig.dh_*`) differ from the nominal ones by fractions of a millimetre.
- `ur_ik` is local damped least squares: the scripted controllers move in small steps, so the seed is
  always close. Deterministic, no randomness.
- `tcp_pose` is the batched forward kinematics (any leading axes), `rotvec` / `rotmat` the rotation
  log and exp maps: what the policy's TCP-frame action option (`data.to_tcp_delta`) is made of.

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
    """TCP position [3] (m, base frame): `tcp_offset` along tool0's z axis (`tcp_pose`'s position)."""
    return tcp_pose(np.asarray(q, dtype=np.float64), a, d, alpha, tcp_offset)[0]


def tcp_pose(q: np.ndarray, a: Iterable[float] = UR_A, d: Iterable[float] = UR_D,
             alpha: Iterable[float] = UR_ALPHA, tcp_offset: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Batched forward kinematics: joint angles q [..., 6] -> TCP position [..., 3] (m) and tool
    rotation [..., 3, 3], base frame; the same chain as `dh_frames`, vectorized over the leading axes."""
    q = np.asarray(q, dtype=np.float64)
    T = np.broadcast_to(np.eye(4), (*q.shape[:-1], 4, 4))
    for i, (ai, di, al) in enumerate(zip(a, d, alpha)):
        ct, st = np.cos(q[..., i]), np.sin(q[..., i])
        ca, sa = math.cos(al), math.sin(al)
        z, o = np.zeros_like(ct), np.ones_like(ct)
        A = np.stack([np.stack([ct, -st * ca, st * sa, ai * ct], -1),
                      np.stack([st, ct * ca, -ct * sa, ai * st], -1),
                      np.stack([z, z + sa, z + ca, z + di], -1),
                      np.stack([z, z, z, o], -1)], -2)  # [..., 4, 4]
        T = T @ A
    R = T[..., :3, :3]
    off = TCP_OFFSET if tcp_offset is None else tcp_offset
    return T[..., :3, 3] + off * R[..., :, 2], R


def rotvec(R: np.ndarray) -> np.ndarray:
    """Rotation matrices [..., 3, 3] -> rotation vectors [..., 3] (axis · angle, angle in [0, π]).

    R = cos θ I + sin θ [k]× + (1 − cos θ) k kᵀ: its antisymmetric part is w = sin θ · k, so
    θ = atan2(|w|, cos θ) is accurate at every angle and v = w θ / |w|. Near π, where w vanishes, the
    axis comes from the symmetric part instead, (R + Rᵀ)/2 − cos θ I = (1 − cos θ) k kᵀ, signed like w.
    """
    R = np.asarray(R, dtype=np.float64)
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1) / 2  # [...]
    w = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1) / 2
    sin = np.linalg.norm(w, axis=-1)  # [...]
    theta = np.arctan2(sin, cos)
    v = w * np.where(sin > 0, theta / np.where(sin > 0, sin, 1.0), 1.0)[..., None]  # θ/sin θ -> 1 as θ -> 0
    near_pi = (sin < 1e-3) & (cos < 0)
    if near_pi.any():
        S = (R[near_pi] + np.swapaxes(R[near_pi], -1, -2)) / 2 - cos[near_pi][:, None, None] * np.eye(3)  # ∝ k kᵀ
        i = np.argmax(np.diagonal(S, axis1=-2, axis2=-1), axis=-1)  # the axis' largest component
        k = S[np.arange(len(S)), :, i]  # k · k_i (1 − cos θ)
        k /= np.linalg.norm(k, axis=-1, keepdims=True)
        k *= np.where((k * w[near_pi]).sum(-1) < 0, -1.0, 1.0)[:, None]  # the sign of w, where w is not zero
        v[near_pi] = k * theta[near_pi][:, None]
    return v


def rotmat(v: np.ndarray) -> np.ndarray:
    """Rotation vectors [..., 3] -> rotation matrices [..., 3, 3] (Rodrigues' formula)."""
    v = np.asarray(v, dtype=np.float64)
    theta = np.linalg.norm(v, axis=-1)[..., None, None]  # [..., 1, 1]
    k = v / np.where(theta[..., 0] > 1e-12, theta[..., 0], 1.0)
    K = np.zeros((*v.shape[:-1], 3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = k[..., 2], -k[..., 1], k[..., 0]
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * (K @ K)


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
