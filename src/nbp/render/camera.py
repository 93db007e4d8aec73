"""Pinhole camera model: intrinsics and per-pixel ray directions.

Depth everywhere in nbp is **z-depth** (distance along the camera's optical axis), float32
metres, NaN where the ray hits nothing (or beyond ``max_range``).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from nbp.config import CameraConfig


def intrinsics(cam: CameraConfig) -> np.ndarray:
    """``(3, 3)`` K. Square pixels; principal point at the image centre."""
    if cam.vfov_deg is not None:
        f = 0.5 * cam.height / math.tan(math.radians(cam.vfov_deg) / 2)
    else:
        f = 0.5 * cam.width / math.tan(math.radians(cam.hfov_deg) / 2)
    return np.array([[f, 0, cam.width / 2], [0, f, cam.height / 2], [0, 0, 1]], dtype=np.float64)


def pixel_rays(cam: CameraConfig) -> np.ndarray:
    """``(H*W, 3)`` float64 directions in the camera frame with z = 1 (row-major pixels, centres)."""
    k = intrinsics(cam)
    v, u = np.meshgrid(np.arange(cam.height) + 0.5, np.arange(cam.width) + 0.5, indexing="ij")
    x = (u.ravel() - k[0, 2]) / k[0, 0]
    y = (v.ravel() - k[1, 2]) / k[1, 1]
    return np.stack([x, y, np.ones_like(x)], axis=1)


def backproject(depth: np.ndarray, cam: CameraConfig, cam_to_world: np.ndarray, stride: int = 1) -> np.ndarray:
    """Eq. 4 of the paper: world points of the valid pixels of a z-depth image.

    ``depth``: ``(H, W)`` float32 metres, NaN = no depth. ``cam_to_world``: ``(4, 4)``.
    ``stride``: keep every n-th pixel. Returns ``(M, 3)`` float32 world points.
    """
    d = depth.reshape(-1)
    rays = pixel_rays(cam)
    if stride > 1:
        d = d[::stride]
        rays = rays[::stride]
    ok = np.isfinite(d)
    pts_cam = rays[ok] * d[ok, None]
    return (pts_cam @ cam_to_world[:3, :3].T + cam_to_world[:3, 3]).astype(np.float32)


@numba.njit(cache=True)
def backproject_fast(depth: np.ndarray, rays: np.ndarray, cam_to_world: np.ndarray, stride: int) -> np.ndarray:
    """Same as :func:`backproject` for ``depth`` flattened ``(H*W,)`` and ``rays`` from
    :func:`pixel_rays` ``(H*W, 3)`` float32, without temporaries (the simulator's hot path)."""
    n = depth.shape[0]
    out = np.empty(((n + stride - 1) // stride, 3), dtype=np.float32)
    r = cam_to_world
    m = 0
    for i in range(0, n, stride):
        d = depth[i]
        if np.isfinite(d):
            x, y, z = rays[i, 0] * d, rays[i, 1] * d, rays[i, 2] * d
            out[m, 0] = r[0, 0] * x + r[0, 1] * y + r[0, 2] * z + r[0, 3]
            out[m, 1] = r[1, 0] * x + r[1, 1] * y + r[1, 2] * z + r[1, 3]
            out[m, 2] = r[2, 0] * x + r[2, 1] * y + r[2, 2] * z + r[2, 3]
            m += 1
    return out[:m]
