"""Bounded-memory reconstruction: one point per voxel.

Long episodes see millions of depth points, most of them on surfaces already seen. The
reconstruction keeps only the **first point seen in each voxel** of side ``voxel`` metres (its exact
float32 coordinates, not the voxel centre), so memory grows with the observed surface area, not with
the number of frames: 12 bytes of point per voxel plus 16-32 bytes of hash per occupied 4 x 4 x 4 brick.

Voxel indices are ``floor(coord * (1 / voxel))`` per axis (float64); coordinates must lie within
``+-2**20 * voxel`` (about +-52 km at 5 cm), points outside raise :class:`nbp.errors.NbpError`.
Non-finite points (NaN depth) are dropped; callers should pass finite points only. Voxels are
grouped into 4 x 4 x 4 bricks: an open-addressing hash (numba arrays, doubled at half load) maps
int64 brick keys to a 64-bit mask of the voxels seen, so the table is small (16 bytes per brick) and
runs of pixels in one brick skip the hash.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from nbp.errors import NbpError

__all__ = ["VoxelReconstruction"]

_BITS = 21
_OFF = 1 << (_BITS - 1)
_LIMIT = float(_OFF - 1)


def coordinate_limit(voxel: float) -> float:
    """The largest |coordinate| (metres) a reconstruction with ``voxel``-metre voxels can index."""
    return _LIMIT * voxel
_HASH_MUL = np.int64(-7046029254386353131)  # 0x9E3779B97F4A7C15, wrapping multiply
_U0 = np.uint64(0)
_U1 = np.uint64(1)


@njit(cache=True, inline="always")
def _slot(key, mask):
    h = key * _HASH_MUL
    h = h ^ (h >> 31)
    return h & mask


@njit(cache=True)
def _add(pts, start, inv, tkey, tocc, nbrick, buf, count):
    """Insert flat float32 xyz points from index ``start``. Voxels are grouped in 4 x 4 x 4 bricks
    (hash of brick keys, a 64-bit mask of seen voxels per brick), which keeps the table small and
    lets runs of points in one brick skip the hash.

    Returns (count, nbrick, stop, status): status 0 done, 1 a point out of range, 2 the table
    reached half load at point ``stop`` (grow it and call again from there)."""
    m = pts.shape[0] // 3
    mask = np.int64(tkey.shape[0] - 1)
    limit = tkey.shape[0] // 2
    prev = np.int64(-1)
    s = np.int64(0)
    for i in range(start, m):
        x = pts[3 * i]
        y = pts[3 * i + 1]
        z = pts[3 * i + 2]
        fx = np.floor(np.float64(x) * inv)
        fy = np.floor(np.float64(y) * inv)
        fz = np.floor(np.float64(z) * inv)
        # NaN fails the comparisons: dropped.
        if not (abs(fx) <= _LIMIT and abs(fy) <= _LIMIT and abs(fz) <= _LIMIT):
            if np.isfinite(x) and np.isfinite(y) and np.isfinite(z):
                return count, nbrick, i, 1
            continue
        ix = np.int64(fx) + _OFF
        iy = np.int64(fy) + _OFF
        iz = np.int64(fz) + _OFF
        key = ((ix >> 2) << 40) | ((iy >> 2) << 20) | (iz >> 2)
        bit = np.uint64((ix & 3) + 4 * (iy & 3) + 16 * (iz & 3))
        if key != prev:
            s = _slot(key, mask)
            while True:
                k = tkey[s]
                if k == key:
                    break
                if k == -1:
                    if nbrick >= limit:
                        return count, nbrick, i, 2
                    tkey[s] = key
                    tocc[s] = _U0
                    nbrick += 1
                    break
                s = (s + 1) & mask
            prev = key
        occ = tocc[s]
        if (occ >> bit) & _U1 == _U0:
            tocc[s] = occ | (_U1 << bit)
            buf[3 * count] = x
            buf[3 * count + 1] = y
            buf[3 * count + 2] = z
            count += 1
    return count, nbrick, m, 0


@njit(cache=True)
def _rehash(tkey, tocc, nkey, nocc):
    mask = np.int64(nkey.shape[0] - 1)
    for i in range(tkey.shape[0]):
        k = tkey[i]
        if k == -1:
            continue
        s = _slot(k, mask)
        while nkey[s] != -1:
            s = (s + 1) & mask
        nkey[s] = k
        nocc[s] = tocc[i]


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
        tsize = 1 << max(10, (cap // 8).bit_length())
        self._tkey = np.full(tsize, -1, np.int64)
        self._tocc = np.empty(tsize, np.uint64)
        self._count = 0
        self._nbrick = 0

    def _reserve(self, extra: int) -> None:
        need = self._count + extra
        if 3 * need > len(self._buf):
            nb = np.empty(3 * max(need, 2 * (len(self._buf) // 3)), np.float32)
            nb[: 3 * self._count] = self._buf[: 3 * self._count]
            self._buf = nb

    def _grow_table(self) -> None:
        tsize = 2 * len(self._tkey)
        nkey = np.full(tsize, -1, np.int64)
        nocc = np.empty(tsize, np.uint64)
        _rehash(self._tkey, self._tocc, nkey, nocc)
        self._tkey, self._tocc = nkey, nocc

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
        start = 0
        while True:
            self._count, self._nbrick, start, status = _add(pts, start, self._inv, self._tkey,
                                                            self._tocc, self._nbrick, self._buf,
                                                            self._count)
            if status == 2:
                self._grow_table()
                continue
            if status == 1:
                raise NbpError(
                    f"VoxelReconstruction: a point lies beyond +-{coordinate_limit(self.voxel):.0f} m")
            break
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
        return self._buf.nbytes + self._tkey.nbytes + self._tocc.nbytes

    def reset(self) -> None:
        """Drop every point (keeps the allocated capacity)."""
        self._tkey[:] = -1
        self._count = 0
        self._nbrick = 0
