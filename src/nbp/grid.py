"""The placement of a 2D grid of the agent's moving plane (the XZ plane): rows follow world Z,
columns world X (docs/conventions.md). Used by the free-space grid, occupancy grids, window maps
and the pose lattice."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class GridFrame:
    """Placement of a 2D grid in the XZ plane: cell ``[iz, ix]`` has its centre at
    ``(x0 + (ix + 0.5) * cell, z0 + (iz + 0.5) * cell)``."""

    x0: float
    z0: float
    cell: float
    shape: tuple[int, int]  # (nz, nx)

    def to_index(self, xz: np.ndarray) -> np.ndarray:
        """``(..., 2)`` world (x, z) -> ``(..., 2)`` int (iz, ix); may fall outside the grid."""
        xz = np.asarray(xz, dtype=np.float64)
        ix = np.floor((xz[..., 0] - self.x0) / self.cell).astype(np.int64)
        iz = np.floor((xz[..., 1] - self.z0) / self.cell).astype(np.int64)
        return np.stack([iz, ix], axis=-1)

    def to_world(self, idx: np.ndarray) -> np.ndarray:
        """``(..., 2)`` int (iz, ix) -> ``(..., 2)`` world (x, z) of the cell centres."""
        idx = np.asarray(idx)
        x = self.x0 + (idx[..., 1] + 0.5) * self.cell
        z = self.z0 + (idx[..., 0] + 0.5) * self.cell
        return np.stack([x, z], axis=-1)

    def inside(self, idx: np.ndarray) -> np.ndarray:
        idx = np.asarray(idx)
        return (idx[..., 0] >= 0) & (idx[..., 0] < self.shape[0]) & (idx[..., 1] >= 0) & (idx[..., 1] < self.shape[1])

    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, z_min, z_max), for plotting."""
        return (self.x0, self.x0 + self.shape[1] * self.cell, self.z0, self.z0 + self.shape[0] * self.cell)
