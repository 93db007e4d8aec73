"""The ground-truth index of :class:`nbp.mapping.coverage.CoverageTracker`: bit helpers of the 4 x 4 x 4
cell bricks, the brick hash and the sorted cell table (numba kernels; see that module's docstring)."""

from __future__ import annotations

import numpy as np
from numba import njit

from nbp.errors import NbpError

__all__ = ["CoverageTracker", "completeness", "brute_force_covered"]

# uint64 constants: numba keeps module-level numpy scalars typed, which avoids uint64/int64 mixing
# (that silently promotes to float64).
_U0 = np.uint64(0)
_U1 = np.uint64(1)
_S1 = np.uint64(1)
_S2 = np.uint64(2)
_S3 = np.uint64(3)
_S4 = np.uint64(4)
_S12 = np.uint64(12)
_S16 = np.uint64(16)
_S48 = np.uint64(48)
_S56 = np.uint64(56)
# Cell bit = lx + 4 * ly + 16 * lz inside a brick.
_XLO = np.uint64(0x1111111111111111)  # lx == 0
_XHI = np.uint64(0x8888888888888888)  # lx == 3
_YLO = np.uint64(0x000F000F000F000F)  # ly == 0
_YHI = np.uint64(0xF000F000F000F000)  # ly == 3
_M1 = np.uint64(0x5555555555555555)
_M2 = np.uint64(0x3333333333333333)
_M4 = np.uint64(0x0F0F0F0F0F0F0F0F)
_H01 = np.uint64(0x0101010101010101)
_HASH_MUL = np.int64(-7046029254386353131)  # 0x9E3779B97F4A7C15 as int64 (wrapping multiply)
_REL_PAD = 1e-6


# --------------------------------------------------------------------------------------------
# bit helpers


@njit(cache=True, inline="always")
def _popcount(x):
    x = x - ((x >> _S1) & _M1)
    x = (x & _M2) + ((x >> _S2) & _M2)
    x = (x + (x >> _S4)) & _M4
    return np.int64((x * _H01) >> _S56)


@njit(cache=True, inline="always")
def _spill_x(m, d):
    if d == 0:
        return m | ((m & ~_XHI) << _S1) | ((m & ~_XLO) >> _S1)
    if d > 0:
        return (m & _XHI) >> _S3
    return (m & _XLO) << _S3


@njit(cache=True, inline="always")
def _spill_y(m, d):
    if d == 0:
        return m | ((m & ~_YHI) << _S4) | ((m & ~_YLO) >> _S4)
    if d > 0:
        return (m & _YHI) >> _S12
    return (m & _YLO) << _S12


@njit(cache=True, inline="always")
def _spill_z(m, d):
    if d == 0:
        return m | (m << _S16) | (m >> _S16)
    if d > 0:
        return m >> _S48
    return m << _S48


@njit(cache=True, inline="always")
def _hash_slot(key, mask):
    h = key * _HASH_MUL
    h = h ^ (h >> 29)
    return h & mask


@njit(cache=True, inline="always")
def _lookup(tkey, tval, tmask, key):
    s = _hash_slot(key, tmask)
    while True:
        k = tkey[s]
        if k == key:
            return tval[s]
        if k == -1:
            return -1
        s = (s + 1) & tmask


# --------------------------------------------------------------------------------------------
# build


@njit(cache=True)
def _gt_keys(pts, ox, oy, oz, inv, nbx, nby, out):
    """Sort key brick * 64 + bit of every GT point (pts: flat float32 xyz). The cell formula
    floor((x - origin) * inv) is the same one the frame kernel uses."""
    n = pts.shape[0] // 3
    for i in range(n):
        ix = np.int64(np.floor((np.float64(pts[3 * i]) - ox) * inv))
        iy = np.int64(np.floor((np.float64(pts[3 * i + 1]) - oy) * inv))
        iz = np.int64(np.floor((np.float64(pts[3 * i + 2]) - oz) * inv))
        bk = (ix >> 2) + nbx * ((iy >> 2) + nby * (iz >> 2))
        bit = (ix & 3) + 4 * (iy & 3) + 16 * (iz & 3)
        out[i] = bk * 64 + bit


@njit(cache=True)
def _build_cells(skeys):
    n = skeys.shape[0]
    ncell = 0
    nbrick = 0
    prev_c = np.int64(-1)
    prev_b = np.int64(-1)
    for i in range(n):
        k = skeys[i]
        if k != prev_c:
            ncell += 1
            prev_c = k
            b = k >> 6
            if b != prev_b:
                nbrick += 1
                prev_b = b
    cell_start = np.empty(ncell + 1, np.int32)
    cell_brick = np.empty(ncell, np.int32)
    cell_bit = np.empty(ncell, np.uint8)
    brick_key = np.empty(nbrick, np.int64)
    brick_occ = np.zeros(nbrick, np.uint64)
    brick_base = np.empty(nbrick, np.int32)
    ci = -1
    bi = -1
    prev_c = np.int64(-1)
    prev_b = np.int64(-1)
    for i in range(n):
        k = skeys[i]
        if k != prev_c:
            ci += 1
            prev_c = k
            b = k >> 6
            if b != prev_b:
                bi += 1
                prev_b = b
                brick_key[bi] = b
                brick_base[bi] = ci
            bit = k & 63
            cell_start[ci] = i
            cell_brick[ci] = bi
            cell_bit[ci] = bit
            brick_occ[bi] |= _U1 << np.uint64(bit)
    cell_start[ncell] = n
    return cell_start, cell_brick, cell_bit, brick_key, brick_occ, brick_base


@njit(cache=True)
def _hash_build(keys, tsize):
    tkey = np.full(tsize, -1, np.int64)
    tval = np.empty(tsize, np.int32)
    tmask = np.int64(tsize - 1)
    for i in range(keys.shape[0]):
        s = _hash_slot(keys[i], tmask)
        while tkey[s] != -1:
            s = (s + 1) & tmask
        tkey[s] = keys[i]
        tval[s] = i
    return tkey, tval


@njit(cache=True)
def _diff_i32(a, out):
    for i in range(out.shape[0]):
        out[i] = a[i + 1] - a[i]


# --------------------------------------------------------------------------------------------


def _pow2_at_least(n: int) -> int:
    return 1 << max(10, int(n - 1).bit_length())


def _as_points(points, what: str) -> np.ndarray:
    a = np.asarray(points)
    if a.ndim != 2 or a.shape[1] != 3:
        raise NbpError(f"{what}: expected an (N, 3) array of points, got shape {a.shape}")
    return np.ascontiguousarray(a, dtype=np.float32)
