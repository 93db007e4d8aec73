"""The mapping-progress encoder input of appendix B, and the agent-centred window shared by every map.

The window is a square of side ``extent`` metres centred on the agent, axis-aligned (not rotated
with the heading). A map of ``size`` x ``size`` cells over it is indexed ``[iz, ix]`` like every
2D grid of nbp: row ``iz`` covers world z in ``[cz - r + iz * c, cz - r + (iz + 1) * c)`` with
``r = extent / 2`` and ``c = extent / size`` (Eq. 8 of the paper), column ``ix`` likewise in x.
"""

from __future__ import annotations

import numpy as np


def window_index(xz: np.ndarray, center_xz: np.ndarray, extent: float, size: int) -> np.ndarray:
    """``(..., 2)`` world (x, z) -> ``(..., 2)`` int64 (iz, ix) in a ``size`` map of the window
    centred on ``center_xz``; may fall outside ``[0, size)``."""
    xz = np.asarray(xz, dtype=np.float64)
    c = np.asarray(center_xz, dtype=np.float64)
    scale = size / extent
    ix = np.floor((xz[..., 0] - c[0] + 0.5 * extent) * scale).astype(np.int64)
    iz = np.floor((xz[..., 1] - c[1] + 0.5 * extent) * scale).astype(np.int64)
    return np.stack([iz, ix], axis=-1)


def window_centres(center_xz: np.ndarray, extent: float, size: int) -> np.ndarray:
    """``(size, size, 2)`` float64 world (x, z) of the cell centres, indexed ``[iz, ix]``."""
    c = np.asarray(center_xz, dtype=np.float64)
    t = (np.arange(size) + 0.5) * (extent / size) - 0.5 * extent
    zz, xx = np.meshgrid(c[1] + t, c[0] + t, indexing="ij")
    return np.stack([xx, zz], axis=-1)


def _counts(flat: np.ndarray, n: int) -> np.ndarray:
    return np.bincount(flat, minlength=n).astype(np.float32)


def encode_inputs(points: np.ndarray, past_xz: np.ndarray, center_xz: np.ndarray, y_range: tuple[float, float],
                  n_slices: int, size: int, extent: float, sub: int = 0, sub_dy: float = 0.25) -> np.ndarray:
    """The ``(n_slices + 1, size, size)`` float32 encoder input: point counts per cell of
    ``n_slices`` equal height slices of ``[y_lo, y_hi)`` (Eq. 6-9), then visit counts of the past
    camera positions (Eq. 10-11).

    ``points``: ``(N, 3)`` world points of the reconstruction (metres). ``past_xz``: ``(T, 2)``
    world (x, z) of the camera positions before the current one. ``center_xz``: the agent's
    (x, z). ``y_range``: ``(y_lo, y_hi)`` metres, the exploration box's height span.

    ``sub > 0`` counts occupied sub-voxels instead of points: each cell is split into ``sub`` x
    ``sub`` columns and each slice into layers ``sub_dy`` metres high, and a cell's value is the
    number of those sub-voxels holding at least one point (at most ``sub^2 * ceil(slice / sub_dy)``).
    This keeps the input independent of how densely the camera's pixels were sampled.
    """
    n_cells = size * size
    out = np.zeros((n_slices + 1, n_cells), dtype=np.float32)
    y_lo, y_hi = float(y_range[0]), float(y_range[1])
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    if len(pts) and y_hi > y_lo:
        f = max(1, sub)  # fine cells per cell along x and z
        layers = max(1, int(np.ceil((y_hi - y_lo) / n_slices / sub_dy))) if sub > 0 else 1
        n_f, n_l = size * f, n_slices * layers
        # float32 on purpose: this runs on every step over the whole reconstruction.
        scale = np.float32(n_f / extent)
        ix = np.floor((pts[:, 0] - np.float32(center_xz[0] - 0.5 * extent)) * scale)
        iz = np.floor((pts[:, 2] - np.float32(center_xz[1] - 0.5 * extent)) * scale)
        il = np.floor((pts[:, 1] - np.float32(y_lo)) * np.float32(n_l / (y_hi - y_lo)))
        ok = (ix >= 0) & (ix < n_f) & (iz >= 0) & (iz < n_f) & (il >= 0) & (il < n_l)
        key = (il[ok].astype(np.int64) * n_f + iz[ok].astype(np.int64)) * n_f + ix[ok].astype(np.int64)
        if sub > 0:
            occ = np.zeros(n_l * n_f * n_f, dtype=bool)
            occ[key] = True
            grid = occ.reshape(n_slices, layers, size, f, size, f).sum(axis=(1, 3, 5), dtype=np.int32)
        else:
            grid = np.bincount(key, minlength=n_l * n_f * n_f)
        out[:n_slices] = grid.reshape(n_slices, n_cells)
    past = np.asarray(past_xz, dtype=np.float64).reshape(-1, 2)
    if len(past):
        idx = window_index(past, center_xz, extent, size)
        ok = (idx[:, 0] >= 0) & (idx[:, 0] < size) & (idx[:, 1] >= 0) & (idx[:, 1] < size)
        out[n_slices] = _counts(idx[ok, 0] * size + idx[ok, 1], n_cells)
    return out.reshape(n_slices + 1, size, size)


def slice_range(camera_y: float, camera_height: float, cfg) -> tuple[float, float]:
    """Height span ``(y_lo, y_hi)`` of the slices: ``[floor + cfg.slice_lo, floor + cfg.slice_hi]``
    with ``floor = camera_y - camera_height``. The paper takes the scene's exploration box; a
    policy here does not see the mesh, so the box is fixed relative to the agent's floor."""
    floor = float(camera_y) - float(camera_height)
    return floor + cfg.slice_lo, floor + cfg.slice_hi


def surface_slice(y: np.ndarray, camera_y: float, camera_height: float, cfg) -> np.ndarray:
    """``(...)`` int64: the height slice of a surface-occupancy field (``cfg.surface_slices`` equal
    slices of :func:`slice_range`, the encoder's height span) holding the world heights ``y``; -1
    outside the span."""
    n = int(cfg.surface_slices)
    lo, hi = slice_range(camera_y, camera_height, cfg)
    k = np.floor((np.asarray(y, dtype=np.float64) - lo) * (n / (hi - lo))).astype(np.int64)
    return np.where((k >= 0) & (k < n), k, -1)


def surface_cells(points: np.ndarray, center_xz: np.ndarray, camera_y: float, camera_height: float,
                  cfg) -> np.ndarray:
    """``(N,)`` int64 flat index ``slice * V^2 + iz * V + ix`` (V = ``cfg.value_size``) of the
    surface-field cell of each world point ``(N, 3)`` in the window centred on ``center_xz``
    (:func:`window_index`, :func:`surface_slice`); -1 for a point outside the window or the span."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    size = int(cfg.value_size)
    idx = window_index(pts[:, [0, 2]], center_xz, cfg.extent, size)
    k = surface_slice(pts[:, 1], camera_y, camera_height, cfg)
    ok = (k >= 0) & (idx >= 0).all(axis=1) & (idx < size).all(axis=1)
    return np.where(ok, (k * size + idx[:, 0]) * size + idx[:, 1], -1)


def encode_state(points: np.ndarray, trajectory_xz: np.ndarray, camera_y: float, camera_height: float,
                 cfg, raw: bool = False) -> np.ndarray:
    """:func:`encode_inputs` for an agent whose positions so far are ``trajectory_xz`` ``(T, 2)``
    (the last one is the current), with the sizes of a :class:`nbp.model.config.ModelConfig`.
    ``raw``: count points as they are (e.g. :class:`SubVoxels` centres) whatever ``density_sub``."""
    traj = np.asarray(trajectory_xz, dtype=np.float64).reshape(-1, 2)
    return encode_inputs(points, traj[:-1], traj[-1], slice_range(camera_y, camera_height, cfg), cfg.n_slices,
                         cfg.input_size, cfg.extent, 0 if raw else cfg.density_sub, cfg.density_dy)


class SubVoxels:
    """World-aligned occupied sub-voxels of the reconstruction, kept incrementally.

    Cells ``extent / input_size / density_sub`` metres wide in x and z and ``density_dy`` high;
    :meth:`points` gives their centres. Counting these instead of raw points makes the encoder's
    density a count of occupied sub-voxels per cell and slice, independent of how many pixels of
    each frame were kept, and keeps the per-step encoding cheap (tens of thousands of voxels
    instead of the whole point cloud).
    """

    def __init__(self, cfg):
        self.voxel = np.array([cfg.extent / cfg.input_size / max(1, cfg.density_sub), cfg.density_dy,
                               cfg.extent / cfg.input_size / max(1, cfg.density_sub)], dtype=np.float64)
        self.keys = np.zeros(0, dtype=np.int64)

    _B = 1 << 20  # keys pack three offsets of 21 bits

    def reset(self) -> None:
        self.keys = np.zeros(0, dtype=np.int64)

    def add(self, points: np.ndarray) -> None:
        """Add world points ``(M, 3)`` float32."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if not len(pts):
            return
        ijk = np.floor(pts / self.voxel).astype(np.int64) + self._B
        ijk = np.clip(ijk, 0, 2 * self._B - 1)
        k = (ijk[:, 0] << 42) | (ijk[:, 1] << 21) | ijk[:, 2]
        k = np.unique(k)
        pos = np.searchsorted(self.keys, k)
        seen = np.zeros(len(k), dtype=bool)
        inside = pos < len(self.keys)
        seen[inside] = self.keys[pos[inside]] == k[inside]
        self.keys = np.insert(self.keys, pos[~seen], k[~seen])  # stays sorted

    def points(self) -> np.ndarray:
        """``(K, 3)`` float32 centres of the occupied sub-voxels."""
        k = self.keys
        ijk = np.stack([(k >> 42) & 0x1FFFFF, (k >> 21) & 0x1FFFFF, k & 0x1FFFFF], axis=1) - self._B
        return ((ijk + 0.5) * self.voxel).astype(np.float32)


def encode_env(env, cfg, voxels: SubVoxels | None = None) -> np.ndarray:
    """:func:`encode_state` for the current state of an :class:`nbp.sim.env.ExplorationEnv`;
    with ``voxels`` (fed with every frame's points) their centres replace the reconstruction."""
    traj = np.array([[p.x, p.z] for p in env.trajectory], dtype=np.float64)
    pts = env.reconstruction.points if voxels is None else voxels.points()
    return encode_state(pts, traj, env.pose.y, env.config.agent.camera_height, cfg, raw=voxels is not None)
