"""Agent motion on the pose lattice: 4 neighbouring cells (or stay) and ``n`` headings."""

from __future__ import annotations

import numpy as np

from nbp.lattice import lattice_coords
from nbp.pose import Pose
from nbp.scenes.freespace import FreeSpace

#: Move index -> unit step in world (x, z): stay, +X, -X, +Z, -Z.
MOVES = np.array([[0, 0], [1, 0], [-1, 0], [0, 1], [0, -1]], dtype=np.float64)


def moved(pose: Pose, move: int, heading: int, step: float) -> Pose:
    """The pose after ``move`` (index into :data:`MOVES`) and turning to ``heading``."""
    dx, dz = MOVES[move] * step
    return Pose(pose.x + dx, pose.y, pose.z + dz, int(heading) % pose.n_headings, pose.n_headings)


def allowed_moves(free: FreeSpace, pose: Pose, step: float) -> np.ndarray:
    """``(5,)`` bool: which moves the body can sweep without touching the mesh (stay is always allowed)."""
    out = np.ones(len(MOVES), dtype=bool)
    for i in range(1, len(MOVES)):
        out[i] = free.segment_free(pose.xz, pose.xz + MOVES[i] * step)
    return out


def move_between(a_xz: np.ndarray, b_xz: np.ndarray, step: float) -> int:
    """Move index taking lattice point ``a`` to its neighbour ``b`` (or 0 when equal)."""
    d = lattice_coords(b_xz, a_xz, step)[0]
    for i, m in enumerate(MOVES.astype(int)):
        if d[0] == m[0] and d[1] == m[1]:
            return i
    raise ValueError(f"{b_xz} is not a lattice neighbour of {a_xz}")
