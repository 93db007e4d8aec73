"""The agent's pose: a position in the world and one of ``n_headings`` yaw angles.

Heading ``k`` looks along ``(cos(2 pi k / n), 0, sin(2 pi k / n))`` in world XZ (heading 0 = +X,
heading n/4 = +Z). The camera is level (no pitch, no roll). Camera frame follows OpenCV:
x right, y down, z forward.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Pose:
    """``x, y, z`` in metres (y = camera height in the world), ``heading`` an index in [0, n)."""

    x: float
    y: float
    z: float
    heading: int
    n_headings: int = 8

    @property
    def yaw(self) -> float:
        """Radians, counted from +X towards +Z."""
        return 2.0 * math.pi * self.heading / self.n_headings

    @property
    def position(self) -> np.ndarray:
        return np.array([self.x, self.y, self.z], dtype=np.float64)

    @property
    def xz(self) -> np.ndarray:
        return np.array([self.x, self.z], dtype=np.float64)

    def to_dict(self) -> dict:
        return {"x": self.x, "y": self.y, "z": self.z, "heading": self.heading}


def camera_to_world(position: np.ndarray, yaw: float) -> np.ndarray:
    """``(4, 4)`` float64 matrix taking OpenCV camera coordinates to world coordinates."""
    forward = np.array([math.cos(yaw), 0.0, math.sin(yaw)])
    up = np.array([0.0, 1.0, 0.0])
    right = np.cross(forward, up)
    m = np.eye(4)
    m[:3, 0] = right
    m[:3, 1] = -up
    m[:3, 2] = forward
    m[:3, 3] = position
    return m


def interpolate(a: Pose, b: Pose, n_between: int) -> list[tuple[np.ndarray, float]]:
    """The camera placements from ``a`` (excluded) to ``b`` (included): ``n_between`` linearly
    interpolated ones, then ``b``. Yaw turns the short way round. Returns (position, yaw) pairs."""
    da = (b.yaw - a.yaw + math.pi) % (2 * math.pi) - math.pi
    out = []
    for i in range(1, n_between + 2):
        t = i / (n_between + 1)
        out.append((a.position + t * (b.position - a.position), a.yaw + t * da))
    return out


# -- worlds with Z up (ROS REP-103, many scans and CAD files) -----------------------------------
#: Rotation taking a Z-up world to nbp's Y-up one: ``(x, y, z) -> (x, z, -y)`` (as ``--up z``).
Z_UP_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def from_z_up(a: np.ndarray) -> np.ndarray:
    """Points ``(N, 3)`` or a ``(4, 4)`` camera-to-world matrix of a Z-up world, in the Y-up world.
    A matrix keeps its camera axes (OpenCV's): only the world it maps into turns."""
    a = np.asarray(a, dtype=np.float64)
    if a.shape == (4, 4):
        out = a.copy()
        out[:3] = Z_UP_TO_Y_UP @ a[:3]
        return out
    if a.ndim == 2 and a.shape[1] == 3:
        return np.stack([a[:, 0], a[:, 2], -a[:, 1]], axis=1)  # exact: no products with 0
    raise ValueError(f"from_z_up takes (N, 3) points or a (4, 4) matrix, got shape {a.shape}")


def pose_from_z_up(x: float, y: float, z: float, yaw: float, n_headings: int = 8) -> Pose:
    """The pose of a camera at ``(x, y, z)`` of a Z-up world (``z`` its height) looking along
    ``yaw`` radians counter-clockwise about +Z from +X, at the nearest of ``n_headings`` headings.
    (Seen from above, the turn from +X to +Y of a Z-up world is the turn from +X to -Z here.)"""
    heading = int(round(-yaw * n_headings / (2 * math.pi))) % n_headings
    return Pose(float(x), float(z), float(-y), heading, n_headings)


def pose_to_z_up(pose: Pose) -> tuple[float, float, float, float]:
    """``(x, y, z, yaw)`` of ``pose`` in the Z-up world of :func:`pose_from_z_up` (yaw in radians,
    counter-clockwise about +Z, in (-pi, pi])."""
    yaw = -pose.yaw
    yaw = math.atan2(math.sin(yaw), math.cos(yaw))
    return pose.x, -pose.z, pose.y, yaw


def allowed_moves_from_z_up(allowed) -> np.ndarray:
    """``(5,)`` bool: the moves a Z-up robot can make, given in its own order (stay, +x, -x, +y, -y
    of its world), in the planner's order (stay, +X, -X, +Z, -Z of the Y-up world): +Z here is -y
    there (:data:`Z_UP_TO_Y_UP`)."""
    a = np.asarray(allowed, dtype=bool).reshape(-1)
    if a.shape != (5,):
        raise ValueError(f"allowed moves are 5 booleans (stay, +x, -x, +y, -y), got shape {np.shape(allowed)}")
    return a[[0, 1, 2, 4, 3]].copy()
