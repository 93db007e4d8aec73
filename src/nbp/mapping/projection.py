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
                  n_slices: int, size: int, extent: float) -> np.ndarray:
    """The ``(n_slices + 1, size, size)`` float32 encoder input: point counts per cell of
    ``n_slices`` equal height slices of ``[y_lo, y_hi)`` (Eq. 6-9), then visit counts of the past
    camera positions (Eq. 10-11).

    ``points``: ``(N, 3)`` world points of the reconstruction (metres). ``past_xz``: ``(T, 2)``
    world (x, z) of the camera positions before the current one. ``center_xz``: the agent's
    (x, z). ``y_range``: ``(y_lo, y_hi)`` metres, the exploration box's height span.
    """
    n_cells = size * size
    out = np.zeros((n_slices + 1, n_cells), dtype=np.float32)
    y_lo, y_hi = float(y_range[0]), float(y_range[1])
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    if len(pts) and y_hi > y_lo:
        idx = window_index(pts[:, [0, 2]], center_xz, extent, size)
        j = np.floor((pts[:, 1] - y_lo) * (n_slices / (y_hi - y_lo))).astype(np.int64)
        ok = (idx[:, 0] >= 0) & (idx[:, 0] < size) & (idx[:, 1] >= 0) & (idx[:, 1] < size) & (j >= 0) & (j < n_slices)
        flat = j[ok] * n_cells + idx[ok, 0] * size + idx[ok, 1]
        out[:n_slices] = _counts(flat, n_slices * n_cells).reshape(n_slices, n_cells)
    past = np.asarray(past_xz, dtype=np.float64).reshape(-1, 2)
    if len(past):
        idx = window_index(past, center_xz, extent, size)
        ok = (idx[:, 0] >= 0) & (idx[:, 0] < size) & (idx[:, 1] >= 0) & (idx[:, 1] < size)
        out[n_slices] = _counts(idx[ok, 0] * size + idx[ok, 1], n_cells)
    return out.reshape(n_slices + 1, size, size)


def slice_range(bounds: np.ndarray, margin: float) -> tuple[float, float]:
    """Height span of the slices from a scene's ``(2, 3)`` bounds: ``[y_min + margin, y_max - margin]``."""
    lo, hi = float(bounds[0][1]) + margin, float(bounds[1][1]) - margin
    if hi <= lo:  # a very flat scene: use its whole height
        lo, hi = float(bounds[0][1]), float(bounds[1][1]) + 1e-3
    return lo, hi


def encode_env(env, cfg) -> np.ndarray:
    """:func:`encode_inputs` for the current state of an :class:`nbp.sim.env.ExplorationEnv`
    with the sizes of a :class:`nbp.model.config.ModelConfig`."""
    pose = env.trajectory[-1]
    past = np.array([[p.x, p.z] for p in env.trajectory[:-1]], dtype=np.float64).reshape(-1, 2)
    return encode_inputs(env.reconstruction.points, past, pose.xz, slice_range(env.scene.bounds, cfg.slice_margin),
                         cfg.n_slices, cfg.input_size, cfg.extent)
