"""Bounded-memory reconstruction: one point per voxel.

Long episodes see millions of depth points, most of them on surfaces already seen. The
reconstruction keeps only the **first point seen in each voxel** of side ``voxel`` metres (its exact
float32 coordinates, not the voxel centre), so memory grows with the observed surface area, not with
the number of frames: about 12 bytes of point plus 12-24 bytes of hash per voxel.

Voxel keys are ``floor(coord / voxel)`` per axis, packed into one int64 (21 bits per axis, signed):
coordinates must lie within ``+-2**20 * voxel`` (about +-52 km at 5 cm); points outside raise
:class:`nbp.errors.NbpError`. Non-finite points (NaN depth) are dropped; callers should pass finite
points only. The hash is an open-addressing table in numba arrays that doubles when half full.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from nbp.errors import NbpError

__all__ = ["VoxelReconstruction"]

_BITS = 21
_OFF = 1 << (_BITS - 1)
_LIMIT = float(_OFF - 1)
_HASH_MUL = np.int64(-7046029254386353131)  # 0x9E3779B97F4A7C15, wrapping multiply


@njit(cache=True, inline="always")
def _slot(key, mask):
    h = key * _HASH_MUL
    h = h ^ (h >> 31)
    return h & mask


@njit(cache=True)
def _add(pts, inv, tkey, tval, buf, count):
    """Insert flat float32 xyz points. Returns (new count, status): status 0 ok, 1 out of range."""
    m = pts.shape[0] // 3
    mask = np.int64(tkey.shape[0] - 1)
    prev = np.int64(-1)
    for i in range(m):
        x = pts[3 * i]
        y = pts[3 * i + 1]
        z = pts[3 * i + 2]
        if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)):
            continue
        fx = np.floor(np.float64(x) * inv)
        fy = np.floor(np.float64(y) * inv)
        fz = np.floor(np.float64(z) * inv)
        if abs(fx) > _LIMIT or abs(fy) > _LIMIT or abs(fz) > _LIMIT:
            return count, 1
        key = ((np.int64(fx) + _OFF) << 42) | ((np.int64(fy) + _OFF) << 21) | (np.int64(fz) + _OFF)
        if key == prev:  # consecutive pixels often share a voxel
            continue
        prev = key
        s = _slot(key, mask)
        while True:
            k = tkey[s]
            if k == key:
                break
            if k == -1:
                tkey[s] = key
                tval[s] = count
                buf[3 * count] = x
                buf[3 * count + 1] = y
                buf[3 * count + 2] = z
                count += 1
                break
            s = (s + 1) & mask
    return count, 0


@njit(cache=True)
def _rehash(tkey, tval, nkey, nval):
    mask = np.int64(nkey.shape[0] - 1)
    for i in range(tkey.shape[0]):
        k = tkey[i]
        if k == -1:
            continue
        s = _slot(k, mask)
        while nkey[s] != -1:
            s = (s + 1) & mask
        nkey[s] = k
        nval[s] = tval[i]


class VoxelReconstruction:
    """Accumulated world points, one per voxel of side ``voxel`` metres (the first seen).

    :meth:`add` inserts ``(M, 3)`` float32 world points and returns how many voxels were new;
    :attr:`points` is the ``(K, 3)`` float32 view of the kept points, in insertion order (valid
    until the next :meth:`add` or :meth:`reset`; copy it to keep it).
    """

    def __init__(self, voxel: float, capacity: int = 1 << 16):
        if not np.isfinite(voxel) or voxel <= 0:
            raise NbpError(f"VoxelReconstruction: voxel must be positive, got {voxel}")
        self.voxel = float(voxel)
        self._inv = 1.0 / self.voxel
        cap = max(1024, int(capacity))
        self._buf = np.empty(3 * cap, np.float32)
        tsize = 1 << (2 * cap - 1).bit_length()
        self._tkey = np.full(tsize, -1, np.int64)
        self._tval = np.empty(tsize, np.int32)
        self._count = 0

    def _reserve(self, extra: int) -> None:
        need = self._count + extra
        if 3 * need > len(self._buf):
            nb = np.empty(3 * max(need, 2 * (len(self._buf) // 3)), np.float32)
            nb[: 3 * self._count] = self._buf[: 3 * self._count]
            self._buf = nb
        if 2 * need > len(self._tkey):
            tsize = 1 << (2 * need - 1).bit_length()
            nkey = np.full(tsize, -1, np.int64)
            nval = np.empty(tsize, np.int32)
            _rehash(self._tkey, self._tval, nkey, nval)
            self._tkey, self._tval = nkey, nval

    def add(self, points: np.ndarray) -> int:
        """Insert ``(M, 3)`` float32 world points (metres); returns the number of new voxels."""
        a = np.asarray(points)
        if a.ndim != 2 or a.shape[1] != 3:
            raise NbpError(f"VoxelReconstruction.add: expected (M, 3) points, got shape {a.shape}")
        if a.shape[0] == 0:
            return 0
        pts = np.ascontiguousarray(a, dtype=np.float32).reshape(-1)
        self._reserve(a.shape[0])
        before = self._count
        self._count, status = _add(pts, self._inv, self._tkey, self._tval, self._buf, before)
        if status:
            raise NbpError(f"VoxelReconstruction: a point lies beyond +-{_LIMIT * self.voxel:.0f} m")
        return self._count - before

    @property
    def points(self) -> np.ndarray:
        """``(K, 3)`` float32 metres: one point per occupied voxel (a view, no copy)."""
        return self._buf[: 3 * self._count].reshape(-1, 3)

    def __len__(self) -> int:
        return self._count

    @property
    def nbytes(self) -> int:
        """Bytes held (point buffer and hash table, including their spare capacity)."""
        return self._buf.nbytes + self._tkey.nbytes + self._tval.nbytes

    def reset(self) -> None:
        """Drop every point (keeps the allocated capacity)."""
        self._tkey[:] = -1
        self._count = 0
