"""VoxelReconstruction: one point per voxel, first seen kept, growth, reset."""

import numpy as np
import pytest

from nbp.errors import NbpError
from nbp.mapping.reconstruction import VoxelReconstruction


def ref_first_per_voxel(pts, voxel):
    pts = np.asarray(pts, np.float32)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    keys = np.floor(pts.astype(np.float64) * (1.0 / voxel)).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return pts[np.sort(first)]


def test_dedup_first_seen_and_order():
    rng = np.random.default_rng(0)
    pts = (rng.random((20000, 3)) * 2 - 1).astype(np.float32)
    rec = VoxelReconstruction(0.1)
    n = rec.add(pts)
    ref = ref_first_per_voxel(pts, 0.1)
    assert n == len(ref) == len(rec)
    assert np.array_equal(rec.points, ref)
    assert rec.points.dtype == np.float32 and rec.points.shape == (n, 3)
    assert rec.add(pts) == 0  # nothing new


def test_growth_beyond_capacity_incremental():
    rng = np.random.default_rng(1)
    rec = VoxelReconstruction(0.05, capacity=16)
    frames = [(rng.random((5000, 3)) * 10 - 5).astype(np.float32) for _ in range(6)]
    total = 0
    for f in frames:
        total += rec.add(f)
    ref = ref_first_per_voxel(np.concatenate(frames), 0.05)
    assert total == len(ref) == len(rec.points)
    assert np.array_equal(rec.points, ref)
    assert rec.nbytes >= rec.points.nbytes


def test_points_is_a_view_and_reset():
    rec = VoxelReconstruction(0.5)
    rec.add(np.array([[0.1, 0.1, 0.1], [0.2, 0.2, 0.2], [-0.1, 0, 0]], np.float32))
    p = rec.points
    assert len(p) == 2 and p.base is not None
    assert np.allclose(p[0], [0.1, 0.1, 0.1])  # first seen kept
    rec.reset()
    assert len(rec.points) == 0
    assert rec.add(np.array([[0.2, 0.2, 0.2]], np.float32)) == 1
    assert np.allclose(rec.points[0], [0.2, 0.2, 0.2])


def test_nonfinite_empty_and_errors():
    rec = VoxelReconstruction(0.1)
    assert rec.add(np.empty((0, 3), np.float32)) == 0
    assert rec.add(np.array([[np.nan, 0, 0], [0, np.inf, 0], [1, 1, 1]], np.float32)) == 1
    with pytest.raises(NbpError):
        rec.add(np.zeros((3, 2), np.float32))
    with pytest.raises(NbpError):
        rec.add(np.array([[1e7, 0, 0]], np.float32))
    with pytest.raises(NbpError):
        VoxelReconstruction(0.0)
    # negative coordinates and voxel borders
    rec = VoxelReconstruction(0.25)
    pts = np.array([[-0.25, 0, 0], [-0.0, 0, 0], [-1e-7, 0, 0], [0.25, 0, 0], [0.2499, 0, 0]], np.float32)
    assert rec.add(pts) == len(ref_first_per_voxel(pts, 0.25)) == 3
