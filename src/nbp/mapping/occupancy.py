"""A 2D occupancy grid of the moving plane, built only from what the agent observed.

Each depth hit defines a ray from the camera. The part of the ray that stays inside the body's
height band ``[y - below, y + above]`` marks the cells it crosses *free*; a hit inside the band
marks its cell *occupied* (occupied is sticky: later free rays never clear it). A ray without a
return (nothing within the camera's range) may be given by its far end: it clears its cells and
marks none occupied. Everything else is *unknown*. Grid indexing ``[iz, ix]`` as in
:mod:`nbp.scenes.freespace`.
"""

from __future__ import annotations

import numba
import numpy as np

from nbp.grid import GridFrame

UNKNOWN, FREE, OCCUPIED = 0, 1, 2


@numba.njit(cache=True)
def _integrate(state, x0, z0, cell, nz, nx, cx, cy, cz, pts, below, above, stride, hits):
    flat = state.ravel()
    lo, hi = cy - below, cy + above
    for k in range(0, pts.shape[0], stride):
        px, py, pz = pts[k, 0], pts[k, 1], pts[k, 2]
        dy = py - cy
        t_end = 1.0
        inside = lo <= py <= hi
        if not inside:
            t_end = (hi - cy) / dy if dy > 0 else (lo - cy) / dy
        ex = cx + t_end * (px - cx)
        ez = cz + t_end * (pz - cz)
        length = np.sqrt((ex - cx) ** 2 + (ez - cz) ** 2)
        n = int(length / (0.5 * cell)) + 1
        for i in range(n):
            t = i / n
            ix = int(np.floor((cx + t * (ex - cx) - x0) / cell))
            iz = int(np.floor((cz + t * (ez - cz) - z0) / cell))
            if ix < 0 or iz < 0 or ix >= nx or iz >= nz:
                break
            j = iz * nx + ix
            if flat[j] == 0:
                flat[j] = 1
        if inside and hits:
            ix = int(np.floor((px - x0) / cell))
            iz = int(np.floor((pz - z0) / cell))
            if 0 <= ix < nx and 0 <= iz < nz:
                flat[iz * nx + ix] = 2


class OccupancyGrid:
    """``state``: ``(nz, nx)`` uint8 of UNKNOWN / FREE / OCCUPIED around ``centre_xz``.

    ``extent``: side of the square grid in metres; ``cell``: metres; ``below`` / ``above``: the
    height band around the camera height ``plane_y``; ``ray_stride``: use every n-th hit.
    """

    def __init__(self, centre_xz: np.ndarray, plane_y: float, extent: float = 160.0, cell: float = 0.1,
                 below: float = 0.6, above: float = 0.3, ray_stride: int = 8):
        n = int(np.ceil(extent / cell))
        self.frame = GridFrame(float(centre_xz[0] - n * cell / 2), float(centre_xz[1] - n * cell / 2), cell, (n, n))
        self.state = np.zeros((n, n), dtype=np.uint8)
        self.plane_y = plane_y
        self.below, self.above, self.ray_stride = below, above, ray_stride

    def integrate(self, camera_position: np.ndarray, points: np.ndarray, open_ends: np.ndarray | None = None) -> None:
        """Add one frame: ``camera_position`` ``(3,)``, ``points`` ``(M, 3)`` float32 world hits
        (every ``ray_stride``-th used), ``open_ends`` ``(K, 3)`` the far ends of rays that returned
        nothing (all used: the caller picks them)."""
        f = self.frame
        c = np.asarray(camera_position, dtype=np.float64)
        for pts, stride, hits in ((points, self.ray_stride, True), (open_ends, 1, False)):
            if pts is not None and len(pts):
                _integrate(self.state, f.x0, f.z0, f.cell, f.shape[0], f.shape[1], c[0], c[1], c[2],
                           np.ascontiguousarray(pts, dtype=np.float32), self.below, self.above, stride, hits)

    def mark_free(self, xz: np.ndarray) -> None:
        """Cells the agent has stood on are free, whatever the sensor said."""
        idx = self.frame.to_index(np.atleast_2d(xz))
        idx = idx[self.frame.inside(idx)]
        self.state[idx[:, 0], idx[:, 1]] = FREE

    def frontiers(self, window: tuple[slice, slice] | None = None) -> np.ndarray:
        """Free cells with an unknown 4-neighbour: ``(nz, nx)`` bool, or the ``window`` of it."""
        s = self.state if window is None else self.state[window]
        unknown = s == UNKNOWN
        near = np.zeros_like(unknown)
        near[1:] |= unknown[:-1]
        near[:-1] |= unknown[1:]
        near[:, 1:] |= unknown[:, :-1]
        near[:, :-1] |= unknown[:, 1:]
        return (s == FREE) & near


def no_return_ends(depth: np.ndarray, rays: np.ndarray, cam_to_world: np.ndarray, max_range: float) -> np.ndarray:
    """``(K, 3)`` float32 world points at z-depth ``max_range`` along the rays whose ``depth`` is
    not finite: ``depth`` ``(N,)`` z-depths of some pixels, ``rays`` ``(N, 3)`` their directions
    (z = 1, :func:`nbp.render.camera.pixel_rays`), ``cam_to_world`` ``(4, 4)``."""
    miss = ~np.isfinite(depth)
    ends = rays[miss] * max_range
    return (ends @ cam_to_world[:3, :3].T + cam_to_world[:3, 3]).astype(np.float32)
