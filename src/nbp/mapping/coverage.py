"""Exact, incremental surface coverage: which ground-truth points have a reconstructed point within
``epsilon``.

A ground-truth (GT) point ``g`` is covered by a reconstructed point ``p`` when

    (g.x - p.x)**2 + (g.y - p.y)**2 + (g.z - p.z)**2 <= epsilon**2

computed in float64 from the float32 coordinates, in that order. This one test is used everywhere
(tracker, tests, brute-force references), so borderline points never differ between methods.

Design (see docs/coverage.md): GT points are binned into cubic cells of side ``epsilon * (1 + 1e-6)``
(a hair larger than epsilon, so a covering pair is always in the same or a neighbouring cell despite
rounding). Cells are grouped into 4x4x4 bricks; each occupied brick has a 64-bit mask of occupied
cells and a 64-bit mask of cells that still hold uncovered points, and is found through an
open-addressing hash of brick keys. GT points are stored sorted by (brick, cell). Per frame:

1. group the frame's points by brick (runs of pixels in one brick skip the hash);
2. per frame brick, dilate its cell mask by one cell into the 27 neighbouring bricks with bit
   operations and AND it with their "still uncovered" masks; frame bricks and cells that touch no
   uncovered GT cell are dropped here, so a view of already covered surfaces costs little;
3. counting-sort the remaining points by (brick, cell, sub-voxel) and take the box of every cell and
   sub-voxel (``sub``**3 sub-voxels a cell: 1 for small epsilon, 64 for large);
4. per active frame brick (numba ``prange`` over chunks), test each still uncovered GT point of the
   reached cells against the adjacent frame cells: box reject per cell, then per sub-voxel a box
   reject / box accept (every point of the box within epsilon), then points; stop at the first hit;
5. commit the claimed ids serially (de-duplicated; updates the per-cell counts and masks).

The cost of a frame depends on the frame, not on the size of the reconstruction or of the map.

Only finite points may be passed; non-finite frame points are ignored (dropped), non-finite GT points
are rejected with :class:`nbp.errors.NbpError`.

Threads: step 4 runs on numba's thread pool (``numba.set_num_threads`` / ``NUMBA_NUM_THREADS``) when
parallel mode is on, more than one thread is set and the frame has enough work. On a machine whose
cores are busy with other processes the serial kernel is faster (OpenMP workers spin after each
parallel region and take the core the serial steps need) unless ``OMP_WAIT_POLICY=PASSIVE`` is set
before the OpenMP runtime starts; by default (``parallel=None``) the tracker picks parallel mode only
when the load average leaves a core free or that policy is set. The first call in a
fresh process loads the cached kernels (``cache=True``; the first ever run compiles them, ~10-20 s).
"""

from __future__ import annotations

import os

import numba
import numpy as np
from numba import njit, prange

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


# --------------------------------------------------------------------------------------------
# per frame


@njit(cache=True)
def _frame_group(pts, ox, oy, oz, inv, nx, ny, nz, nbx, nby, sub, ftkey, ftval, lb_key, lb_mask,
                 lb_slot, pt_lb, pt_key, runs):
    """Group frame points by brick: local brick id per point (-1: dropped: non-finite, or outside
    the padded grid, where no GT cell is a neighbour), brick keys, occupied-cell masks, and per
    point its cell bit * sub**3 + sub-voxel. Runs of points in one brick skip the hash. Returns the
    number of local bricks; the frame hash is left filled (_frame_sort clears it). ``runs`` gets
    the start of each run of points with the same local brick (runs[0] = count, then starts)."""
    m = pts.shape[0] // 3
    nrun = 0
    last = -2
    tmask = np.int64(ftkey.shape[0] - 1)
    nlb = 0
    prev = np.int64(-1)
    cur = -1
    s3 = sub * sub * sub
    fsub = np.float64(sub)
    for i in range(m):
        ux = (np.float64(pts[3 * i]) - ox) * inv
        uy = (np.float64(pts[3 * i + 1]) - oy) * inv
        uz = (np.float64(pts[3 * i + 2]) - oz) * inv
        fx = np.floor(ux)
        fy = np.floor(uy)
        fz = np.floor(uz)
        # NaN fails every comparison, so non-finite points are dropped here too.
        if not (fx >= 0.0 and fy >= 0.0 and fz >= 0.0 and fx < nx and fy < ny and fz < nz):
            pt_lb[i] = -1
            if last != -1:
                last = -1
                nrun += 1
                runs[nrun] = i
            continue
        ix = np.int64(fx)
        iy = np.int64(fy)
        iz = np.int64(fz)
        bk = (ix >> 2) + nbx * ((iy >> 2) + nby * (iz >> 2))
        bit = (ix & 3) + 4 * (iy & 3) + 16 * (iz & 3)
        if bk != prev or last == -1:
            prev = bk
            s = _hash_slot(bk, tmask)
            while True:
                k = ftkey[s]
                if k == bk:
                    cur = ftval[s]
                    break
                if k == -1:
                    cur = nlb
                    ftkey[s] = bk
                    ftval[s] = cur
                    lb_key[cur] = bk
                    lb_mask[cur] = _U0
                    lb_slot[cur] = s
                    nlb += 1
                    break
                s = (s + 1) & tmask
        if cur != last:
            last = cur
            nrun += 1
            runs[nrun] = i
        pt_lb[i] = cur
        if sub > 1:
            # The sub-voxel only groups points: rounding here is harmless.
            sx = min(np.int64((ux - fx) * fsub), sub - 1)
            sy = min(np.int64((uy - fy) * fsub), sub - 1)
            sz = min(np.int64((uz - fz) * fsub), sub - 1)
            pt_key[i] = bit * s3 + sx + sub * (sy + sub * sz)
        else:
            pt_key[i] = bit
        lb_mask[cur] |= _U1 << np.uint64(bit)
    runs[0] = nrun
    runs[nrun + 1] = m
    return nlb


@njit(cache=True)
def _frame_active(nlb, lb_key, lb_mask, nbx, nby, nbz, tkey, tval, tmask, brick_unc, nbr_gb, act):
    """Per frame brick: the GT bricks among its 27 neighbours that its dilated cell mask reaches
    (-1 where none), and whether any of them still has uncovered points there."""
    nbxy = nbx * nby
    for b in range(nlb):
        bkey = lb_key[b]
        bz = bkey // nbxy
        r = bkey - bz * nbxy
        by = r // nbx
        bx = r - by * nbx
        m = lb_mask[b]
        am = _U0
        for k in range(27):
            dx = (k % 3) - 1
            dy = ((k // 3) % 3) - 1
            dz = (k // 9) - 1
            gb = -1
            dm = _spill_z(_spill_y(_spill_x(m, dx), dy), dz)
            qx = bx + dx
            qy = by + dy
            qz = bz + dz
            if dm != _U0 and qx >= 0 and qy >= 0 and qz >= 0 and qx < nbx and qy < nby and qz < nbz:
                gb = _lookup(tkey, tval, tmask, qx + nbx * (qy + nby * qz))
                if gb >= 0:
                    un = brick_unc[gb]
                    if (dm & un) == _U0:
                        gb = -1
                    else:
                        # Frame cells that touch a still uncovered GT cell of that brick.
                        am |= _spill_z(_spill_y(_spill_x(un, -dx), -dy), -dz)
            nbr_gb[27 * b + k] = gb
        am &= m
        # From here on the frame brick's mask holds only its active cells.
        lb_mask[b] = am
        act[b] = 1 if am != _U0 else 0


@njit(cache=True)
def _frame_sort(pts, nlb, runs, pt_lb, pt_key, lb_mask, ftkey, lb_slot, act, s3, sh, fcnt, fpts,
                cell_sv, sv_start, sv_box, cell_box):
    """Counting sort of the points of active frame bricks by (active brick, cell, sub-voxel); the
    non-empty sub-voxels of each frame cell (contiguous, ``cell_sv``), each with its point range
    ``sv_start`` and box ``sv_box``; and the box of each frame cell. Returns the number of sorted
    points. ``act`` holds the active index of each local brick (-1: inactive)."""
    m = pts.shape[0] // 3
    for lb in range(nlb):
        ftkey[lb_slot[lb]] = -1
    na = 0
    for lb in range(nlb):
        if act[lb] >= 0:
            na = max(na, act[lb] + 1)
    nslot = na * 64 * s3
    for j in range(nslot + 1):
        fcnt[j] = 0
    nrun = runs[0]
    for r in range(nrun):
        lb = pt_lb[runs[r + 1]]
        if lb < 0:
            continue
        a = act[lb]
        if a < 0:
            continue
        am = lb_mask[lb]
        o = a * 64 * s3 + 1
        for i in range(runs[r + 1], runs[r + 2]):
            key = pt_key[i]
            if (am >> np.uint64(key >> sh)) & _U1 != _U0:
                fcnt[o + key] += 1
    for j in range(nslot):
        fcnt[j + 1] += fcnt[j]
    total = fcnt[nslot]
    # Sub-voxel list: slots in order, so each frame cell's sub-voxels are contiguous.
    nsv = 0
    for c in range(na * 64):
        cell_sv[c] = nsv
        for j in range(c * s3, (c + 1) * s3):
            if fcnt[j + 1] > fcnt[j]:
                sv_start[nsv] = fcnt[j]
                nsv += 1
    cell_sv[na * 64] = nsv
    sv_start[nsv] = total
    for r in range(nrun):
        lb = pt_lb[runs[r + 1]]
        if lb < 0:
            continue
        a = act[lb]
        if a < 0:
            continue
        am = lb_mask[lb]
        o = a * 64 * s3
        for i in range(runs[r + 1], runs[r + 2]):
            key = pt_key[i]
            if (am >> np.uint64(key >> sh)) & _U1 == _U0:
                continue
            slot = o + key
            q = fcnt[slot]
            fcnt[slot] = q + 1
            fpts[3 * q] = pts[3 * i]
            fpts[3 * q + 1] = pts[3 * i + 1]
            fpts[3 * q + 2] = pts[3 * i + 2]
    for v in range(nsv):
        q0 = sv_start[v]
        for d in range(3):
            lo = fpts[3 * q0 + d]
            hi = lo
            for q in range(q0 + 1, sv_start[v + 1]):
                t = fpts[3 * q + d]
                lo = min(lo, t)
                hi = max(hi, t)
            sv_box[6 * v + d] = lo
            sv_box[6 * v + 3 + d] = hi
    for c in range(na * 64):
        v0 = cell_sv[c]
        v1 = cell_sv[c + 1]
        if v1 == v0:
            continue
        for d in range(3):
            lo = sv_box[6 * v0 + d]
            hi = sv_box[6 * v0 + 3 + d]
            for v in range(v0 + 1, v1):
                lo = min(lo, sv_box[6 * v + d])
                hi = max(hi, sv_box[6 * v + 3 + d])
            cell_box[6 * c + d] = lo
            cell_box[6 * c + 3 + d] = hi
    return total


@njit(cache=True, inline="always")
def _box_test(gx, gy, gz, box, o, eps2):
    """0: no point of the box is within eps of g; 2: every point is; 1: undecided. Exact with
    respect to the float64 test, as its rounding is monotone in the coordinate differences."""
    near = 0.0
    t1 = np.float64(box[o]) - gx
    t2 = gx - np.float64(box[o + 3])
    if t1 > 0.0:
        near += t1 * t1
    elif t2 > 0.0:
        near += t2 * t2
    far = max(t1 * t1, t2 * t2)
    t1 = np.float64(box[o + 1]) - gy
    t2 = gy - np.float64(box[o + 4])
    if t1 > 0.0:
        near += t1 * t1
    elif t2 > 0.0:
        near += t2 * t2
    far += max(t1 * t1, t2 * t2)
    t1 = np.float64(box[o + 2]) - gz
    t2 = gz - np.float64(box[o + 5])
    if t1 > 0.0:
        near += t1 * t1
    elif t2 > 0.0:
        near += t2 * t2
    far += max(t1 * t1, t2 * t2)
    if near > eps2:
        return 0
    if far <= eps2:
        return 2
    return 1


@njit(cache=True)
def _do_brick(b, a, lb_key, lb_mask, nbr_gb, cell_sv, sv_start, sv_box, cell_box, fpts, gpts,
              cell_start, cell_unc, brick_occ, brick_unc, brick_base, claim, hint, nbx, nby, eps2, buf,
              base, n, cap):
    """Test the uncovered GT points near active frame brick b (active index a). Appends
    (sorted GT id, cell id) pairs to buf from position n; returns the new n, or -(n + 1) when the
    buffer could overflow (the brick is then redone; what was appended stays valid)."""
    m = lb_mask[b]
    fc0 = a * 64
    for k in range(27):
        gb = nbr_gb[27 * b + k]
        if gb < 0:
            continue
        dx = (k % 3) - 1
        dy = ((k // 3) % 3) - 1
        dz = (k // 9) - 1
        cand = _spill_z(_spill_y(_spill_x(m, dx), dy), dz) & brick_unc[gb]
        occ = brick_occ[gb]
        cb = np.int64(brick_base[gb])
        while cand != _U0:
            low = cand & (~cand + _U1)
            cand ^= low
            bit = _popcount(low - _U1)
            gc = cb + _popcount(occ & (low - _U1))
            if hint[gc] != 0:
                continue
            u = cell_unc[gc]
            if cap - n < u:
                return -(n + 1)
            # The GT cell in the frame brick's local cell coordinates (-4..7).
            gx = (bit & 3) + 4 * dx
            gy = ((bit >> 2) & 3) + 4 * dy
            gz = (bit >> 4) + 4 * dz
            x0 = max(gx - 1, 0)
            x1 = min(gx + 1, 3)
            y0 = max(gy - 1, 0)
            y1 = min(gy + 1, 3)
            z0 = max(gz - 1, 0)
            z1 = min(gz + 1, 3)
            full = True
            for s in range(cell_start[gc], cell_start[gc + 1]):
                if claim[s] != 0:
                    continue
                px = np.float64(gpts[3 * s])
                py = np.float64(gpts[3 * s + 1])
                pz = np.float64(gpts[3 * s + 2])
                hit = False
                for fz in range(z0, z1 + 1):
                    for fy in range(y0, y1 + 1):
                        for fx in range(x0, x1 + 1):
                            fb = fx + 4 * fy + 16 * fz
                            if (m >> np.uint64(fb)) & _U1 == _U0:
                                continue
                            fc = fc0 + fb
                            if _box_test(px, py, pz, cell_box, 6 * fc, eps2) == 0:
                                continue
                            for v in range(cell_sv[fc], cell_sv[fc + 1]):
                                r = _box_test(px, py, pz, sv_box, 6 * v, eps2)
                                if r == 0:
                                    continue
                                if r == 2:
                                    hit = True
                                    break
                                for q in range(sv_start[v], sv_start[v + 1]):
                                    ex = px - np.float64(fpts[3 * q])
                                    ey = py - np.float64(fpts[3 * q + 1])
                                    ez = pz - np.float64(fpts[3 * q + 2])
                                    if ex * ex + ey * ey + ez * ez <= eps2:
                                        hit = True
                                        break
                                if hit:
                                    break
                            if hit:
                                break
                        if hit:
                            break
                    if hit:
                        break
                if hit:
                    claim[s] = 1
                    buf[2 * (base + n)] = s
                    buf[2 * (base + n) + 1] = gc
                    n += 1
                else:
                    full = False
            if full:
                hint[gc] = 1
    return n


@njit(cache=True, parallel=True)
def _cover(chunk_hi, resume, fill, buf, cap, act_list, lb_key, lb_mask, nbr_gb, cell_sv, sv_start,
           sv_box, cell_box, fpts, gpts, cell_start, cell_unc, brick_occ, brick_unc, brick_base, claim,
           hint, nbx, nby, eps2):
    for ch in prange(chunk_hi.shape[0]):
        n = fill[ch]
        a = resume[ch]
        hi = chunk_hi[ch]
        while a < hi:
            r = _do_brick(act_list[a], a, lb_key, lb_mask, nbr_gb, cell_sv, sv_start, sv_box,
                          cell_box, fpts, gpts, cell_start, cell_unc, brick_occ, brick_unc,
                          brick_base, claim, hint, nbx, nby, eps2, buf, ch * cap, n, cap)
            if r < 0:
                n = -r - 1
                break
            n = r
            a += 1
        resume[ch] = a
        fill[ch] = n



@njit(cache=True)
def _cover_serial(chunk_hi, resume, fill, buf, cap, act_list, lb_key, lb_mask, nbr_gb, cell_sv, sv_start,
           sv_box, cell_box, fpts, gpts, cell_start, cell_unc, brick_occ, brick_unc, brick_base, claim,
           hint, nbx, nby, eps2):
    # The same loop without the thread pool: cheaper for small frames or a busy machine.
    for ch in range(chunk_hi.shape[0]):
        n = fill[ch]
        a = resume[ch]
        hi = chunk_hi[ch]
        while a < hi:
            r = _do_brick(act_list[a], a, lb_key, lb_mask, nbr_gb, cell_sv, sv_start, sv_box,
                          cell_box, fpts, gpts, cell_start, cell_unc, brick_occ, brick_unc,
                          brick_base, claim, hint, nbx, nby, eps2, buf, ch * cap, n, cap)
            if r < 0:
                n = -r - 1
                break
            n = r
            a += 1
        resume[ch] = a
        fill[ch] = n




@njit(cache=True)
def _merge(fill, buf, cap, claim, hint, perm, covered, cell_unc, cell_brick, cell_bit, brick_unc, out, o):
    """Commit the claimed ids chunk by chunk (serial: de-duplicates and keeps counts exact)."""
    for ch in range(fill.shape[0]):
        base = ch * cap
        for i in range(fill[ch]):
            s = buf[2 * (base + i)]
            hint[buf[2 * (base + i) + 1]] = 0
            if claim[s] != 1:
                continue
            claim[s] = 2
            g = perm[s]
            covered[g] = True
            out[o] = g
            o += 1
            gc = buf[2 * (base + i) + 1]
            u = cell_unc[gc] - 1
            cell_unc[gc] = u
            if u == 0:
                brick_unc[cell_brick[gc]] &= ~(_U1 << np.uint64(cell_bit[gc]))
        fill[ch] = 0
    return o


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


class CoverageTracker:
    """Incremental exact coverage of ground-truth surface points.

    ``gt_points``: ``(N, 3)`` float32 metres, finite. ``epsilon``: coverage radius in metres.
    :meth:`update` takes a frame's reconstructed points ``(M, 3)`` float32 metres (finite; non-finite
    rows are ignored) and returns the int64 ids (indices into ``gt_points``) that this frame covered
    for the first time, each id reported once over the episode (order unspecified).

    ``parallel``: use numba's thread pool for the per-frame kernel (True / False); None (default):
    only when the machine's 1-minute load average leaves a core free or ``OMP_WAIT_POLICY=PASSIVE``
    is set, checked at construction and at each :meth:`reset` (on a busy machine with spinning
    OpenMP workers the serial kernel is faster). Results never depend on it.
    ``sub``: sub-voxels per frame-cell axis (1, 2 or 4; default 1 below epsilon 0.1 m, else 4); a
    speed knob only, results do not depend on it.
    """

    def __init__(self, gt_points: np.ndarray, epsilon: float, parallel: bool | None = None,
                 sub: int | None = None):
        gt = _as_points(gt_points, "CoverageTracker gt_points")
        if not np.isfinite(epsilon) or epsilon <= 0:
            raise NbpError(f"CoverageTracker: epsilon must be positive, got {epsilon}")
        if not np.all(np.isfinite(gt)):
            raise NbpError("CoverageTracker: gt_points contain non-finite values")
        if gt.shape[0] >= 2**31 - 1:
            raise NbpError("CoverageTracker: at most 2**31 - 2 ground-truth points")
        self.epsilon = float(epsilon)
        self._parallel_opt = parallel
        self._parallel = False
        self._eps2 = float(epsilon) * float(epsilon)
        self._c = float(epsilon) * (1.0 + _REL_PAD)
        n = gt.shape[0]
        self._n = n
        c = self._c
        if n:
            lo = gt.min(axis=0).astype(np.float64)
            hi = gt.max(axis=0).astype(np.float64)
        else:
            lo = hi = np.zeros(3)
        # One empty cell of margin below the GT, at least one above: frame points outside
        # [0, dims) have no GT cell among their neighbours.
        self._origin = lo - c
        dims = np.floor((hi - self._origin) / c).astype(np.int64) + 2
        self._dims = dims
        nb = (dims + 3) // 4
        self._nb = nb
        if int(nb[0]) * int(nb[1]) * int(nb[2]) * 64 >= 2**62:
            raise NbpError("CoverageTracker: map too large for this epsilon")
        ox, oy, oz = (float(v) for v in self._origin)
        keys = np.empty(n, np.int64)
        self._inv = 1.0 / c
        _gt_keys(gt.reshape(-1), ox, oy, oz, self._inv, int(nb[0]), int(nb[1]), keys)
        perm = np.argsort(keys, kind="stable")
        skeys = keys[perm]
        del keys
        self._perm = perm.astype(np.int32)
        del perm
        self._gpts = np.ascontiguousarray(gt[self._perm]).reshape(-1)
        (self._cell_start, self._cell_brick, self._cell_bit, self._brick_key, self._brick_occ,
         self._brick_base) = _build_cells(skeys)
        del skeys
        tsize = _pow2_at_least(2 * len(self._brick_key))
        self._tkey, self._tval = _hash_build(self._brick_key, tsize)
        self._tmask = tsize - 1
        self._cell_unc = np.empty(len(self._cell_bit), np.int32)
        max_cell = int(np.max(np.diff(self._cell_start))) if n else 0
        self._cap = max(4096, 2 * max_cell)
        ncell = len(self._cell_bit)
        # Sub-voxels of the frame cells (sub**3 per cell) sharpen the box tests when a cell holds
        # many frame points (large epsilon).
        self._sub = int(sub) if sub else (1 if self.epsilon < 0.1 else 4)
        if self._sub not in (1, 2, 4):
            raise NbpError(f"CoverageTracker: sub must be 1, 2 or 4, got {sub}")
        self._sh = {1: 0, 2: 3, 4: 6}[self._sub]
        self._s3 = self._sub ** 3
        self._hint = np.zeros(ncell, np.uint8)
        self._claim = np.zeros(n, np.uint8)
        self._covered = np.zeros(n, bool)
        self._brick_unc = np.empty_like(self._brick_occ)
        self._buf = None
        self._frame_cap = 0
        self._nbr_gb = np.empty(0, np.int32)
        self.reset()

    # -- state ---------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget all coverage (start of an episode)."""
        self._claim[:] = 0
        self._hint[:] = 0
        self._covered[:] = False
        _diff_i32(self._cell_start, self._cell_unc)
        self._brick_unc[:] = self._brick_occ
        self._n_covered = 0
        if self._parallel_opt is None:
            try:
                free = os.cpu_count() - os.getloadavg()[0]
            except (AttributeError, OSError):
                free = 0.0
            # With busy cores, OpenMP workers spinning after a parallel region steal the time the
            # serial steps need; OMP_WAIT_POLICY=PASSIVE (read when the runtime starts) avoids it.
            passive = os.environ.get("OMP_WAIT_POLICY", "").upper() == "PASSIVE"
            self._parallel = numba.get_num_threads() > 1 and (free >= 1.0 or passive)
        else:
            self._parallel = bool(self._parallel_opt)

    @property
    def covered(self) -> np.ndarray:
        """``(N,)`` bool: GT points covered so far (a read-only view)."""
        v = self._covered.view()
        v.flags.writeable = False
        return v

    @property
    def n_covered(self) -> int:
        return self._n_covered

    @property
    def n_points(self) -> int:
        return self._n

    @property
    def fraction(self) -> float:
        """Share of GT points covered, in [0, 1] (0 for an empty GT set)."""
        return self._n_covered / self._n if self._n else 0.0

    @property
    def nbytes(self) -> int:
        """Bytes held by the tracker's arrays (GT copy, index, state, frame scratch)."""
        return int(sum(v.nbytes for v in vars(self).values() if isinstance(v, np.ndarray)))

    # -- frames --------------------------------------------------------------------------------
    def _ensure_frame(self, m: int) -> None:
        if m <= self._frame_cap:
            return
        cap = max(m, 2 * self._frame_cap, 1024)
        self._frame_cap = cap
        self._ftkey = np.full(_pow2_at_least(2 * cap), -1, np.int64)
        self._ftval = np.empty(len(self._ftkey), np.int32)
        self._lb_key = np.empty(cap, np.int64)
        self._lb_mask = np.empty(cap, np.uint64)
        self._lb_slot = np.empty(cap, np.int64)
        self._pt_lb = np.empty(cap, np.int32)
        self._runs = np.empty(cap + 2, np.int64)
        self._pt_key = np.empty(cap, np.int32)
        self._fpts = np.empty(3 * cap, np.float32)
        self._sv_start = np.empty(cap + 1, np.int32)
        self._sv_box = np.empty(6 * cap, np.float32)
        self._act = np.empty(cap, np.int64)
        self._fcells = 0

    def _ensure_cells(self, na: int) -> None:
        if na <= self._fcells and self._fcells > 0:
            return
        na = max(na, 2 * self._fcells, 256)
        self._fcells = na
        self._fcnt = np.empty(na * 64 * self._s3 + 1, np.int32)
        self._cell_sv = np.empty(na * 64 + 1, np.int32)
        self._fcell_box = np.empty(6 * 64 * na, np.float32)

    def _ensure_bricks(self, nlb: int) -> None:
        if nlb * 27 <= len(self._nbr_gb):
            return
        self._nbr_gb = np.empty(27 * max(nlb, 2 * (len(self._nbr_gb) // 27), 256), np.int32)

    def update(self, points: np.ndarray) -> np.ndarray:
        """Cover with one frame's points ``(M, 3)`` float32 metres; returns the newly covered GT ids
        (int64, each reported once per episode; order unspecified)."""
        pts = _as_points(points, "CoverageTracker.update points")
        m = pts.shape[0]
        if m == 0 or self._n == 0 or self._n_covered == self._n:
            return np.empty(0, np.int64)
        self._ensure_frame(m)
        flat = pts.reshape(-1)
        ox, oy, oz = (float(v) for v in self._origin)
        nx, ny, nz = (float(v) for v in self._dims)
        nbx, nby, nbz = (int(v) for v in self._nb)
        nlb = _frame_group(flat, ox, oy, oz, self._inv, nx, ny, nz, nbx, nby, self._sub, self._ftkey,
                           self._ftval, self._lb_key, self._lb_mask, self._lb_slot, self._pt_lb,
                           self._pt_key, self._runs)
        if nlb == 0:
            return np.empty(0, np.int64)
        act = self._act[:nlb]
        self._ensure_bricks(nlb)
        _frame_active(nlb, self._lb_key, self._lb_mask, nbx, nby, nbz, self._tkey, self._tval,
                      self._tmask, self._brick_unc, self._nbr_gb, act)
        act_list = np.flatnonzero(act)
        na = len(act_list)
        act[:] = -1
        act[act_list] = np.arange(na)
        self._ensure_cells(na)
        _frame_sort(flat, nlb, self._runs, self._pt_lb, self._pt_key, self._lb_mask, self._ftkey,
                    self._lb_slot, act, self._s3, self._sh,
                    self._fcnt, self._fpts, self._cell_sv, self._sv_start, self._sv_box,
                    self._fcell_box)
        if na == 0:
            return np.empty(0, np.int64)
        nch = min(na, 8 * numba.get_num_threads())
        chunk_hi = (np.arange(1, nch + 1, dtype=np.int64) * na) // nch
        resume = np.zeros(nch, np.int64)
        resume[1:] = chunk_hi[:-1]
        fill = np.zeros(nch, np.int64)
        cap = self._cap
        if self._buf is None or len(self._buf) < 2 * nch * cap:
            self._buf = np.empty(2 * nch * cap, np.int32)
        outs = []
        kernel = _cover if self._parallel and numba.get_num_threads() > 1 and na >= 8 else _cover_serial
        while True:
            kernel(chunk_hi, resume, fill, self._buf, cap, act_list, self._lb_key, self._lb_mask,
                   self._nbr_gb, self._cell_sv, self._sv_start, self._sv_box, self._fcell_box,
                   self._fpts, self._gpts, self._cell_start, self._cell_unc, self._brick_occ,
                   self._brick_unc, self._brick_base, self._claim, self._hint, nbx, nby, self._eps2)
            out = np.empty(int(fill.sum()), np.int64)
            k = _merge(fill, self._buf, cap, self._claim, self._hint, self._perm, self._covered,
                       self._cell_unc, self._cell_brick, self._cell_bit, self._brick_unc, out, 0)
            outs.append(out[:k])
            if np.all(resume >= chunk_hi):
                break
            # A chunk stopped for lack of buffer space; the buffers are empty again: carry on with
            # larger ones.
            cap *= 2
            self._cap = cap
            self._buf = np.empty(2 * nch * cap, np.int32)
        res = outs[0] if len(outs) == 1 else np.concatenate(outs)
        self._n_covered += len(res)
        return res


# --------------------------------------------------------------------------------------------
# references and metrics


def brute_force_covered(gt_points: np.ndarray, recon_points: np.ndarray, epsilon: float) -> np.ndarray:
    """``(N,)`` bool: reference for tests. Candidates from a cKDTree with a padded radius, then the
    exact float64 test of this module (slow; small inputs)."""
    from scipy.spatial import cKDTree

    gt = np.asarray(gt_points, np.float32)
    rc = np.asarray(recon_points, np.float32)
    rc = rc[np.all(np.isfinite(rc), axis=1)]
    out = np.zeros(len(gt), bool)
    if len(gt) == 0 or len(rc) == 0:
        return out
    eps2 = float(epsilon) * float(epsilon)
    tree = cKDTree(rc.astype(np.float64))
    cands = tree.query_ball_point(gt.astype(np.float64), r=float(epsilon) * (1 + 1e-5) + 1e-9)
    g64 = gt.astype(np.float64)
    r64 = rc.astype(np.float64)
    for i, c in enumerate(cands):
        if c:
            d = g64[i] - r64[c]
            d2 = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]
            out[i] = bool(np.any(d2 <= eps2))
    return out


def completeness(gt_points: np.ndarray, recon_points: np.ndarray, threshold: float = 0.05
                 ) -> tuple[float, float]:
    """MP3D completeness metrics.

    Returns ``(comp_ratio, mean_distance_m)``: the share of GT points with a reconstructed point
    within ``threshold`` metres (Comp. %, as a fraction in [0, 1]) and the mean distance in metres
    from each GT point to its nearest reconstructed point (Comp. cm, in metres here). An empty
    reconstruction gives ``(0.0, inf)``. Both inputs ``(N, 3)`` metres, finite.
    """
    from scipy.spatial import cKDTree

    gt = _as_points(gt_points, "completeness gt_points")
    rc = _as_points(recon_points, "completeness recon_points")
    if len(gt) == 0:
        raise NbpError("completeness: no ground-truth points")
    if len(rc) == 0:
        return 0.0, float("inf")
    # The sliding-midpoint tree (not balanced, not compacted) answers the many queries far from the
    # reconstruction ~10x faster than the default median-split tree, with the same exact distances
    # (1.25 M ground-truth points after a 10-step episode: 27 s -> 3 s).
    tree = cKDTree(rc.astype(np.float64), balanced_tree=False, compact_nodes=False)
    d, _ = tree.query(gt.astype(np.float64), k=1, workers=-1)
    return float(np.mean(d <= threshold)), float(np.mean(d))
