"""The 2D free-space grid of the agent's moving plane.

A cell is *free* when the agent's body (a vertical cylinder of radius ``body_radius`` spanning
``[plane_y - body_below, plane_y + body_above]``) centred on it meets no geometry. Grids are
indexed ``[iz, ix]``: rows follow world Z, columns world X (see docs/conventions.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy import ndimage

from nbp.errors import NbpError
from nbp.grid import GridFrame


class NoRoomAtStart(NbpError):
    """The agent's body has no enclosed free space at the start, or at the height the start sets
    (a start room too low, a closet, a start outside the walls): another start may do."""


@dataclass
class FreeSpace:
    """Free cells of the moving plane at height ``plane_y``.

    ``geometry_free``: ``(nz, nx)`` bool, the body fits there. ``reachable``: ``(nz, nx)`` bool,
    the connected component (4-connected) of ``geometry_free`` that the agent can reach.
    ``obstacles``: ``(nz, nx)`` bool, cells where the mesh cuts the body's slab (undilated).
    """

    frame: GridFrame
    plane_y: float
    geometry_free: np.ndarray
    reachable: np.ndarray
    obstacles: np.ndarray

    def is_free(self, xz: np.ndarray) -> np.ndarray:
        """Whether world points ``(..., 2)`` lie on reachable cells."""
        idx = self.frame.to_index(xz)
        ok = self.frame.inside(idx)
        out = np.zeros(ok.shape, dtype=bool)
        out[ok] = self.reachable[idx[ok][:, 0], idx[ok][:, 1]]
        return out

    def segment_free(self, a_xz: np.ndarray, b_xz: np.ndarray) -> bool:
        """Whether the body can sweep in a straight line from ``a`` to ``b`` (world x, z)."""
        a = np.asarray(a_xz, dtype=np.float64)
        b = np.asarray(b_xz, dtype=np.float64)
        if not self.is_free(np.stack([a, b])).all():  # first: a move far off the grid costs no samples
            return False
        n = int(np.ceil(np.linalg.norm(b - a) / (0.5 * self.frame.cell))) + 1
        t = np.linspace(0.0, 1.0, n)[:, None]
        return bool(np.all(self.is_free(a + t * (b - a))))

    def nearest_free(self, xz: np.ndarray, max_distance: float) -> np.ndarray | None:
        """The reachable cell centre nearest to the world point ``xz`` ``(2,)``, if one lies within
        ``max_distance`` metres (``xz`` itself when it is free), else None."""
        xz = np.asarray(xz, dtype=np.float64)
        if self.is_free(xz[None])[0]:
            return xz
        r = int(np.ceil(max_distance / self.frame.cell)) + 1
        iz, ix = self.frame.to_index(xz)
        lo = np.maximum([iz - r, ix - r], 0)
        hi = np.minimum([iz + r + 1, ix + r + 1], self.frame.shape)
        if np.any(hi <= lo):
            return None
        window = self.reachable[lo[0]:hi[0], lo[1]:hi[1]]
        if not window.any():
            return None
        cells = np.argwhere(window)
        centres = self.frame.to_world(cells + lo)
        d = np.linalg.norm(centres - xz, axis=1)
        best = int(np.argmin(d))
        return centres[best] if d[best] <= max_distance else None

    @property
    def area(self) -> float:
        """Reachable floor space in m^2."""
        return float(self.reachable.sum()) * self.frame.cell**2


def slab_obstacles(mesh: trimesh.Trimesh, y_lo: float, y_hi: float, frame: GridFrame) -> np.ndarray:
    """Cells whose column meets the mesh between heights ``y_lo`` and ``y_hi``.

    Cross-sections of the mesh are taken every half cell in height (walls, pillars, slopes) and
    triangles lying wholly inside the slab (props, platform tops) are filled by rasterisation.
    Returns ``(nz, nx)`` bool.
    """
    occ = np.zeros(frame.shape, dtype=bool)
    step = 0.5 * frame.cell
    # Sections beyond the mesh's own heights meet nothing: a slab reaching far above or below it (a
    # body of 1e20 m) costs no more than one spanning the mesh. Kept on the grid of heights from y_lo.
    skip = max(0.0, np.floor((mesh.bounds[0][1] - y_lo) / step))
    last = np.floor((min(y_hi, mesh.bounds[1][1] + step) - y_lo) / step + 1e-9)
    heights = y_lo + step * np.arange(skip, last + 1) if last >= skip else np.zeros(0)
    if len(heights) == 0 or heights[-1] < y_hi - 1e-9:
        heights = np.append(heights, y_hi)
    tri = mesh.triangles  # (F, 3, 3)
    ty = tri[:, :, 1]
    near = (ty.max(axis=1) >= y_lo) & (ty.min(axis=1) <= y_hi)
    if not np.any(near):
        return occ
    sub = trimesh.Trimesh(vertices=mesh.vertices, faces=mesh.faces[near], process=False)
    points = []
    for h in heights:
        # Nudge off exact vertex heights: sections through vertices of horizontal faces are ill-posed.
        lines = trimesh.intersections.mesh_plane(sub, plane_normal=[0, 1, 0], plane_origin=[0, h + 1e-7, 0])
        if len(lines):
            points.append(_sample_segments(lines[:, :, [0, 2]], step))
    inside = (ty[near].min(axis=1) >= y_lo) & (ty[near].max(axis=1) <= y_hi)
    if np.any(inside):
        _fill_triangles(occ, tri[near][inside][:, :, [0, 2]], frame, step)
    if points:
        idx = frame.to_index(np.concatenate(points))
        idx = idx[frame.inside(idx)]
        occ[idx[:, 0], idx[:, 1]] = True
    return occ


def _sample_segments(seg: np.ndarray, step: float) -> np.ndarray:
    """Points every ``step`` along ``(N, 2, 2)`` segments, endpoints included."""
    length = np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1)
    n = np.ceil(length / step).astype(np.int64) + 1
    which = np.repeat(np.arange(len(seg)), n)
    start = np.repeat(np.cumsum(n) - n, n)
    t = (np.arange(n.sum()) - start) / np.maximum(np.repeat(n - 1, n), 1)
    a, b = seg[which, 0], seg[which, 1]
    return a + t[:, None] * (b - a)


def _fill_triangles(occ: np.ndarray, tri: np.ndarray, frame: GridFrame, step: float) -> None:
    """Mark the cells of ``(N, 3, 2)`` world (x, z) triangles in ``occ``: their interiors by polygon
    rasterisation (memory does not grow with their area), their edges by sampling (thin slivers)."""
    from skimage.draw import polygon

    cols = (tri[:, :, 0] - frame.x0) / frame.cell - 0.5
    rows = (tri[:, :, 1] - frame.z0) / frame.cell - 0.5
    for r, c in zip(rows, cols):
        rr, cc = polygon(r, c, shape=frame.shape)
        occ[rr, cc] = True
    edges = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    idx = frame.to_index(_sample_segments(edges, step))
    idx = idx[frame.inside(idx)]
    occ[idx[:, 0], idx[:, 1]] = True


def grid_frame_for(mesh: trimesh.Trimesh, cell: float, margin: float = 1.0) -> GridFrame:
    """A grid covering the mesh's XZ bounds plus ``margin`` on every side."""
    lo = mesh.bounds[0]
    hi = mesh.bounds[1]
    x0 = np.floor((lo[0] - margin) / cell) * cell
    z0 = np.floor((lo[2] - margin) / cell) * cell
    nx = int(np.ceil((hi[0] + margin - x0) / cell))
    nz = int(np.ceil((hi[2] + margin - z0) / cell))
    if nx * nz > 400_000_000:
        raise NbpError(f"free-space grid of {nz:.3g}x{nx:.3g} cells (the mesh's extent and {margin:.3g} m around it, "
                       f"at agent.grid_cell = {cell:g} m) is too large; raise agent.grid_cell")
    return GridFrame(float(x0), float(z0), float(cell), (nz, nx))


def compute_free_space(mesh: trimesh.Trimesh, plane_y: float, body_radius: float, body_below: float,
                       body_above: float, cell: float, start_xz: np.ndarray | None = None,
                       min_area: float = 2.0) -> FreeSpace:
    """Free space of the moving plane at ``plane_y`` (world metres).

    With ``start_xz`` the reachable set is the component holding that point (an error if it is not
    free). Without, it is the largest component that does not touch the grid's border (the
    inside of the building). A reachable set that touches the border (free space that leads out of
    the mesh) is an error, and so is a start whose pocket of free space is under ``min_area`` m^2
    (the inside of a hollow pillar or crate).
    """
    frame = grid_frame_for(mesh, cell, margin=max(1.0, 2 * body_radius + 2 * cell))
    obstacles = slab_obstacles(mesh, plane_y - body_below, plane_y + body_above, frame)
    if np.any(obstacles):
        clearance = ndimage.distance_transform_edt(~obstacles) * cell
        geometry_free = clearance > body_radius
    else:
        geometry_free = np.ones(frame.shape, dtype=bool)
    labels, n = ndimage.label(geometry_free)
    if n == 0:
        raise (NbpError if start_xz is None else NoRoomAtStart)(
            f"the scene has no free space at the agent's height (y = {plane_y:.2f} m)")
    # Components touching the grid's border reach outside the mesh: the agent would fly out of the scene.
    border = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    if start_xz is not None:
        iz, ix = frame.to_index(np.asarray(start_xz, dtype=np.float64))
        if not frame.inside(np.array([iz, ix])) or labels[iz, ix] == 0:
            raise NoRoomAtStart(f"the start position ({start_xz[0]:.2f}, {start_xz[1]:.2f}) is inside geometry "
                                f"or outside the scene at the agent's height")
        keep = labels[iz, ix]
        pocket = float((labels == keep).sum()) * cell**2
        if pocket < min_area:
            raise NoRoomAtStart(f"the start position ({start_xz[0]:.2f}, {start_xz[1]:.2f}) is inside geometry "
                                f"(its free pocket at the agent's height is only {pocket:.2f} m^2)")
        if keep in border:
            raise NoRoomAtStart(f"the free space around the start at the agent's height (y = {plane_y:.2f} m) is "
                                "not enclosed: it leads outside the scene (open walls, a start room too low for the "
                                "agent, or the camera above the mesh)")
    else:
        sizes = np.bincount(labels.ravel())
        sizes[0] = 0
        sizes[border] = 0
        if sizes.max() == 0:
            raise NbpError(f"the scene has no enclosed free space at the agent's height (y = {plane_y:.2f} m): "
                           "the space there reaches the edge of the mesh (an open or outdoor scene, which is not "
                           "supported), or the height is wrong: check --up and --scale")
        keep = int(np.argmax(sizes))
    reachable = labels == keep
    return FreeSpace(frame=frame, plane_y=float(plane_y), geometry_free=geometry_free, reachable=reachable,
                     obstacles=obstacles)
