"""The per-frame kernels of :class:`nbp.mapping.coverage.CoverageTracker` (numba): group a frame's points by
brick, keep the bricks that touch uncovered ground truth, sort their points by cell and sub-voxel, test the
uncovered ground-truth points of the reached cells (in parallel chunks), merge the claims (see that module's
docstring)."""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from nbp.mapping.coverage_index import (_U0, _U1, _hash_slot, _lookup, _popcount, _spill_x, _spill_y, _spill_z)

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


@njit(cache=True)
def _cover_chunk(ch, chunk_hi, resume, fill, buf, cap, act_list, lb_key, lb_mask, nbr_gb, cell_sv, sv_start,
                 sv_box, cell_box, fpts, gpts, cell_start, cell_unc, brick_occ, brick_unc, brick_base, claim,
                 hint, nbx, nby, eps2):
    """Test chunk ``ch``'s bricks from where it stopped, until its buffer is full or its bricks are done."""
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


@njit(cache=True, parallel=True)
def _cover(chunk_hi, resume, fill, buf, cap, act_list, lb_key, lb_mask, nbr_gb, cell_sv, sv_start,
           sv_box, cell_box, fpts, gpts, cell_start, cell_unc, brick_occ, brick_unc, brick_base, claim,
           hint, nbx, nby, eps2):
    for ch in prange(chunk_hi.shape[0]):
        _cover_chunk(ch, chunk_hi, resume, fill, buf, cap, act_list, lb_key, lb_mask, nbr_gb, cell_sv, sv_start,
                     sv_box, cell_box, fpts, gpts, cell_start, cell_unc, brick_occ, brick_unc, brick_base, claim,
                     hint, nbx, nby, eps2)


@njit(cache=True)
def _cover_serial(chunk_hi, resume, fill, buf, cap, act_list, lb_key, lb_mask, nbr_gb, cell_sv, sv_start,
                  sv_box, cell_box, fpts, gpts, cell_start, cell_unc, brick_occ, brick_unc, brick_base, claim,
                  hint, nbx, nby, eps2):
    # The same loop without the thread pool: cheaper for small frames or a busy machine.
    for ch in range(chunk_hi.shape[0]):
        _cover_chunk(ch, chunk_hi, resume, fill, buf, cap, act_list, lb_key, lb_mask, nbr_gb, cell_sv, sv_start,
                     sv_box, cell_box, fpts, gpts, cell_start, cell_unc, brick_occ, brick_unc, brick_base, claim,
                     hint, nbx, nby, eps2)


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
