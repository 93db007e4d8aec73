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

import os

import numba
import numpy as np

from nbp.errors import NbpError
from nbp.mapping.coverage_frame import _cover, _cover_serial, _frame_active, _frame_group, _frame_sort, _merge
from nbp.mapping.coverage_index import (_REL_PAD, _as_points, _build_cells, _diff_i32, _gt_keys, _hash_build,
                                       _pow2_at_least)

__all__ = ["CoverageTracker", "completeness", "brute_force_covered"]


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
