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
