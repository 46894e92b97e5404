"""Constant-velocity pose prediction: the camera keeps the rigid motion (a body-frame twist) it had between
the last two poses. Exact for a camera moving at constant speed along a circle or a line while turning at a
constant rate, which is what a hand-held camera or a robot does over a fraction of a second."""
from __future__ import annotations

import math

import numpy as np

from .types import Pose


def _hat(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def so3_exp(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    K = _hat(w)
    if th < 1e-9:
        return np.eye(3) + K
    return np.eye(3) + math.sin(th) / th * K + (1.0 - math.cos(th)) / th ** 2 * (K @ K)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector of ``R`` (angle < π)."""
    c = float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))
    th = math.acos(c)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if th < 1e-9:
        return 0.5 * v
    if math.pi - th < 1e-6:          # half a turn: the axis from the symmetric part
        M = (R + np.eye(3)) / 2.0
        axis = M[:, int(np.argmax(np.diag(M)))]
        return th * axis / np.linalg.norm(axis)
    return th / (2.0 * math.sin(th)) * v


def _V(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    K = _hat(w)
    if th < 1e-9:
        return np.eye(3) + 0.5 * K
    return np.eye(3) + (1.0 - math.cos(th)) / th ** 2 * K + (th - math.sin(th)) / th ** 3 * (K @ K)


def predict(pose0: Pose, stamp0: float, pose1: Pose, stamp1: float, stamp: float) -> Pose:
    """cam_from_world at ``stamp`` if the motion from ``pose0`` (at ``stamp0``) to ``pose1`` (``stamp1``)
    goes on at the same rate: ``Δ^f · pose1`` with ``Δ = pose1 · pose0⁻¹`` and ``f = (stamp − stamp1) /
    (stamp1 − stamp0)`` (the power taken in SE(3))."""
    dt = float(stamp1) - float(stamp0)
    if not dt > 0:
        raise ValueError(f"predict needs stamp1 > stamp0, got {stamp0} and {stamp1}")
    f = (float(stamp) - float(stamp1)) / dt
    Rd = pose1.R @ pose0.R.T
    td = pose1.t - Rd @ pose0.t
    w = so3_log(Rd)
    u = np.linalg.solve(_V(w), td)
    R = so3_exp(f * w)
    t = _V(f * w) @ (f * u)
    return Pose(R @ pose1.R, R @ pose1.t + t)
