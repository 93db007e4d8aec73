"""CoverageTracker: exactness against brute force, incremental = batch, edge cases; completeness."""

import numba
import numpy as np
import pytest

from nbp.errors import NbpError
from nbp.mapping.coverage import CoverageTracker, brute_force_covered, completeness


def brute(gt, pts, eps):
    """(N,) bool, pure numpy: the module's test, squared float64 distance from float32 <= eps^2."""
    gt = np.asarray(gt, np.float32).astype(np.float64)
    pts = np.asarray(pts, np.float32)
    pts = pts[np.all(np.isfinite(pts), axis=1)].astype(np.float64)
    out = np.zeros(len(gt), bool)
    eps2 = eps * eps
    for i in range(0, len(pts), 256):
        p = pts[i:i + 256]
        dx = gt[:, None, 0] - p[None, :, 0]
        dy = gt[:, None, 1] - p[None, :, 1]
        dz = gt[:, None, 2] - p[None, :, 2]
        out |= np.any(dx * dx + dy * dy + dz * dz <= eps2, axis=1)
    return out


def walls(spacing, offset=(-1.3, -0.4, -2.1), size=(2.0, 1.5, 2.0)):
    """GT on three planar walls (floor and two walls), lattice spacing, negative coordinates."""
    ox, oy, oz = offset
    a = np.arange(0, size[0], spacing)
    b = np.arange(0, size[1], spacing)
    c = np.arange(0, size[2], spacing)
    A, C = np.meshgrid(a, c, indexing="ij")
    floor = np.stack([A.ravel() + ox, np.full(A.size, oy), C.ravel() + oz], 1)
    A, B = np.meshgrid(a, b, indexing="ij")
    wall1 = np.stack([A.ravel() + ox, B.ravel() + oy, np.full(A.size, oz)], 1)
    B, C = np.meshgrid(b, c, indexing="ij")
    wall2 = np.stack([np.full(B.size, ox), B.ravel() + oy, C.ravel() + oz], 1)
    return np.concatenate([floor, wall1, wall2]).astype(np.float32)


def check_frames(gt, frames, eps, **kw):
    tr = CoverageTracker(gt, eps, **kw)
    seen = []
    cov = np.zeros(len(gt), bool)
    for f in frames:
        ids = tr.update(f)
        assert ids.dtype == np.int64
        ref = brute(gt, f, eps) & ~cov
        assert np.array_equal(np.sort(ids), np.flatnonzero(ref))
        cov |= ref
        seen.append(ids)
    allids = np.concatenate(seen)
    assert len(np.unique(allids)) == len(allids)  # each id once
    assert np.array_equal(tr.covered, cov)
    assert tr.n_covered == cov.sum()
    assert tr.fraction == pytest.approx(cov.mean())
    return tr


@pytest.mark.parametrize("parallel", [False, True])
@pytest.mark.parametrize("eps", [0.05, 0.5])
def test_random_exact(eps, parallel):
    rng = np.random.default_rng(1)
    gt = (rng.random((6000, 3)) * [3, 2, 3] - [1.5, 0.7, 2.0]).astype(np.float32)
    frames = [(rng.random((1500, 3)) * [3.4, 2.4, 3.4] - [1.7, 0.9, 2.2]).astype(np.float32)
              for _ in range(4)]
    check_frames(gt, frames, eps, parallel=parallel)


@pytest.mark.parametrize("eps", [0.05, 0.5])
def test_planar_walls_exact(eps):
    rng = np.random.default_rng(2)
    gt = walls(0.05)
    frames = []
    for k in range(5):
        # Depth-like frames: points on the walls, jittered off the plane by up to eps.
        f = gt[rng.choice(len(gt), 800, replace=False)].copy()
        f += rng.normal(0, eps * 0.6, f.shape).astype(np.float32)
        frames.append(f)
    check_frames(gt, frames, eps)


@pytest.mark.parametrize("eps", [0.05, 0.5])
def test_borders_and_exact_distances(eps):
    # Lattice of spacing eps/2: many GT points exactly eps (in float32) from frame points, and on
    # cell borders; negative and positive coordinates.
    h = eps / 2
    g = np.arange(-6, 7) * h
    X, Y, Z = np.meshgrid(g, g, g, indexing="ij")
    gt = np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1).astype(np.float32)
    frames = [gt[::7] + np.float32(eps) * np.array([1, 0, 0], np.float32),
              gt[3::11] - np.float32(eps) * np.array([0, 0, 1], np.float32),
              gt[5::13] + np.float32(h) * np.array([1, 1, 0], np.float32)]
    check_frames(gt, frames, eps)


def test_incremental_equals_batch():
    rng = np.random.default_rng(3)
    gt = walls(0.04)
    pts = gt[rng.choice(len(gt), 4000)] + rng.normal(0, 0.03, (4000, 3)).astype(np.float32)
    batch = CoverageTracker(gt, 0.05)
    batch.update(pts)
    inc = CoverageTracker(gt, 0.05)
    ids = np.concatenate([inc.update(p) for p in np.array_split(pts, 7)])
    assert len(np.unique(ids)) == len(ids)
    assert np.array_equal(np.sort(ids), np.flatnonzero(batch.covered))
    assert np.array_equal(inc.covered, batch.covered)
    # the same frame again covers nothing new
    assert len(inc.update(pts)) == 0


def test_serial_parallel_and_small_buffers_agree():
    rng = np.random.default_rng(4)
    gt = walls(0.04)
    frames = [gt[rng.choice(len(gt), 1500)] + rng.normal(0, 0.2, (1500, 3)).astype(np.float32)
              for _ in range(3)]
    ref = check_frames(gt, frames, 0.5, parallel=False).covered.copy()
    tr = CoverageTracker(gt, 0.5, parallel=True)
    tr._cap = 3  # forces the resume-after-overflow path
    for f in frames:
        tr.update(f)
    assert np.array_equal(tr.covered, ref)
    old = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        tr1 = CoverageTracker(gt, 0.5, sub=2)
        for f in frames:
            tr1.update(f)
        assert np.array_equal(tr1.covered, ref)
    finally:
        numba.set_num_threads(old)


def test_empty_nonfinite_and_far_points():
    gt = walls(0.1)
    tr = CoverageTracker(gt, 0.05)
    assert tr.update(np.empty((0, 3), np.float32)).shape == (0,)
    far = np.array([[1e4, 0, 0], [-1e4, 5, 3], [np.nan, 0, 0], [0, np.inf, 0]], np.float32)
    assert len(tr.update(far)) == 0
    # non-finite rows are ignored, finite rows still count
    mix = np.concatenate([far, gt[:5]])
    assert np.array_equal(np.sort(tr.update(mix)), np.flatnonzero(brute(gt, gt[:5], 0.05)))
    tr.reset()
    assert tr.n_covered == 0 and not tr.covered.any() and tr.fraction == 0.0
    # float64 input is accepted (converted to float32)
    assert len(tr.update(gt[:5].astype(np.float64))) > 0
    empty = CoverageTracker(np.empty((0, 3), np.float32), 0.5)
    assert empty.fraction == 0.0 and len(empty.update(gt)) == 0
    one = CoverageTracker(gt[:1], 0.5)
    assert list(one.update(gt[:1] + 0.1)) == [0] and one.fraction == 1.0


def test_first_frame_far_from_gt_inside_grid():
    # Frame points inside the grid but touching no GT cell: nothing active on the first frame.
    gt = np.array([[0, 0, 0], [10, 10, 10]], np.float32)
    for eps in (0.05, 0.5):
        tr = CoverageTracker(gt, eps)
        assert len(tr.update(np.array([[5, 5, 5]], np.float32))) == 0
        assert list(tr.update(np.array([[0.01, 0, 0]], np.float32))) == [0]
        assert list(tr.update(np.array([[10, 10, 10.01]], np.float32))) == [1]
        assert tr.fraction == 1.0
        assert len(tr.update(np.array([[10, 10, 10.01]], np.float32))) == 0


def test_errors():
    gt = walls(0.1)
    with pytest.raises(NbpError):
        CoverageTracker(gt, 0.0)
    with pytest.raises(NbpError):
        CoverageTracker(gt[:, :2], 0.1)
    bad = gt.copy()
    bad[3, 1] = np.nan
    with pytest.raises(NbpError):
        CoverageTracker(bad, 0.1)
    with pytest.raises(NbpError):
        CoverageTracker(gt, 0.1).update(np.zeros((4, 2), np.float32))


def test_covered_is_read_only_and_nbytes():
    gt = walls(0.1)
    tr = CoverageTracker(gt, 0.1)
    with pytest.raises(ValueError):
        tr.covered[0] = True
    assert tr.nbytes > gt.nbytes


def test_brute_force_helper_matches():
    rng = np.random.default_rng(5)
    gt = (rng.random((2000, 3))).astype(np.float32)
    pts = (rng.random((300, 3))).astype(np.float32)
    assert np.array_equal(brute_force_covered(gt, pts, 0.07), brute(gt, pts, 0.07))


def test_completeness_hand_example():
    gt = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]], np.float32)
    rec = np.array([[0, 0.03, 0], [1, 0, 0.04], [2.1, 0, 0]], np.float32)
    ratio, dist = completeness(gt, rec, threshold=0.05)
    # distances 0.03, 0.04, 0.1, 0.9 (to [2.1, 0, 0])
    assert ratio == pytest.approx(0.5)
    assert dist == pytest.approx((0.03 + 0.04 + 0.1 + 0.9) / 4, abs=1e-6)
    assert completeness(gt, np.empty((0, 3), np.float32)) == (0.0, float("inf"))
    assert completeness(gt, gt) == (1.0, 0.0)
    with pytest.raises(NbpError):
        completeness(np.empty((0, 3)), rec)
