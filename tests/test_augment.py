"""The dihedral augmentation of training samples matches turning / mirroring the scene."""

import numpy as np
import pytest
import torch

from nbp.errors import NbpError
from nbp.mapping.projection import encode_inputs
from nbp.train.augment import (N_TRANSFORMS, augment_batch, heading_permutation, transform_offset, transform_points,
                               undo_map, value_gather)
from nbp.train.labels import dense_value_target, value_labels


def test_heading_permutation_by_hand():
    # A quarter turn (torch.rot90: [i, j] -> [n-1-j, i], rows z, columns x) sends +x to -z and +z to +x.
    assert heading_permutation(1, 8).tolist() == [6, 7, 0, 1, 2, 3, 4, 5]
    # Mirroring x: +x <-> -x, +z stays.
    assert heading_permutation(4, 8).tolist() == [4, 3, 2, 1, 0, 7, 6, 5]
    perms = {tuple(heading_permutation(t, 8)) for t in range(N_TRANSFORMS)}
    assert len(perms) == N_TRANSFORMS  # eight different symmetries
    with pytest.raises(NbpError, match="divisible by 4"):
        heading_permutation(1, 6)
    assert heading_permutation(4, 6).tolist() == [3, 2, 1, 0, 5, 4]


@pytest.mark.parametrize("t", range(1, N_TRANSFORMS))
def test_augmented_sample_is_the_sample_of_the_turned_scene(t):
    rng = np.random.default_rng(t)
    size, extent, n_slices = 16, 16.0, 4
    # Value cells of 1.5 m, odd count: every lattice point is a cell centre, never on a boundary
    # (a point on one would land in the neighbour cell after a mirror; see nbp.train.augment).
    vsize, vextent = 9, 13.5
    center = np.array([3.25, -2.5])
    # Points and past positions near cell centres, so no rounding puts one in another cell.
    cells = rng.integers(-8, 8, (400, 2)) + 0.5 + rng.uniform(-0.3, 0.3, (400, 2))
    pts = np.column_stack([center[0] + cells[:, 0], rng.uniform(0.1, 3.9, 400), center[1] + cells[:, 1]])
    past = center + rng.integers(-8, 8, (12, 2)) + 0.5
    x = encode_inputs(pts, past, center, (0.0, 4.0), n_slices, size, extent)
    past_t = transform_points(t, past, center)
    x_turned = encode_inputs(transform_points(t, pts, center), past_t, center, (0.0, 4.0), n_slices, size, extent)

    # A path of lattice moves with headings, its value labels, and the same path turned.
    steps = np.array([[1.5, 0], [0, 1.5], [1.5, 0], [0, -1.5], [-1.5, 0]])
    path = center + np.vstack([[0, 0], np.cumsum(steps, axis=0)])
    heads = rng.integers(0, 8, len(path))
    gains = np.triu(rng.uniform(0, 1, (len(path), len(path))), 1)
    lab = value_labels(path, heads, gains, vextent, vsize, 100.0)[0]
    path_t = np.array([np.add(center, transform_offset(t, *(p - center))) for p in path])
    lab_t = value_labels(path_t, heading_permutation(t, 8)[heads], gains, vextent, vsize, 100.0)[0]
    vt, vm = dense_value_target(lab, 8, vsize)
    vt_t, vm_t = dense_value_target(lab_t, 8, vsize)
    obst = rng.uniform(size=(size, size)) > 0.5

    batch = (torch.from_numpy(np.stack([x, x])),
             torch.from_numpy(np.stack([vt, vt])), torch.from_numpy(np.stack([vm, vm])),
             torch.from_numpy(np.stack([obst, obst]).astype(np.float32)))
    ax, avt, avm, aot = augment_batch(np.array([0, t]), *batch)
    assert torch.equal(ax[0], batch[0][0]) and torch.equal(avt[0], batch[1][0])  # transform 0 is the identity
    assert np.array_equal(ax[1].numpy(), x_turned)
    assert vm.sum() >= 3 and np.array_equal(avm[1].numpy(), vm_t) and np.allclose(avt[1].numpy(), vt_t)
    assert not np.array_equal(avm[1].numpy(), vm)  # the transform did something
    assert torch.equal(aot[1], torch.from_numpy(np.asarray(_rot(obst, t), dtype=np.float32)))


def _rot(a, t):
    if t >= 4:
        a = a[:, ::-1]
    return np.rot90(a, t % 4)


@pytest.mark.parametrize("t", range(N_TRANSFORMS))
def test_value_gather_reads_the_turned_scene_labels_on_cell_boundaries(t):
    """The shipped sizes (32 value cells over 40 m, 1.5 m moves) put lattice points on cell
    boundaries (the agent's own row and column, every 7.5 m): the turned scene labels them in other
    cells than the array map says, and `value_gather` must read those."""
    vsize, vextent, step = 32, 40.0, 1.5
    rng = np.random.default_rng(10 + t)
    center = np.array([0.0, 0.0])
    steps = np.array([[1.5, 0], [0, 1.5], [-1.5, 0], [-1.5, 0], [0, -1.5], [0, -1.5], [1.5, 1.5], [1.5, 0]])
    path = center + np.vstack([[0, 0], np.cumsum(steps, axis=0)])  # passes dx = 0 and dz = 0 often
    heads = rng.integers(0, 8, len(path))
    gains = np.triu(rng.uniform(0.1, 1, (len(path), len(path))), 1)
    vt, vm = dense_value_target(value_labels(path, heads, gains, vextent, vsize, 100.0)[0], 8, vsize)
    path_t = np.array([np.add(center, transform_offset(t, *(p - center))) for p in path])
    vt_t, vm_t = dense_value_target(value_labels(path_t, heading_permutation(t, 8)[heads], gains, vextent,
                                                 vsize, 100.0)[0], 8, vsize)
    rows, cols = value_gather(t, vsize, vextent, step)
    perm = heading_permutation(t, 8)
    back, back_mask = vt_t[perm][:, rows, cols], vm_t[perm][:, rows, cols]
    assert vm.sum() >= 8 and np.array_equal(back_mask[vm > 0], vm[vm > 0]) and np.allclose(back[vm > 0], vt[vm > 0])
    if t not in (0, 5):  # the plain array map puts the boundary labels one cell off (5 swaps x and z: exact)
        naive = undo_map(torch.from_numpy(vt_t[perm]), t).numpy()
        assert not np.allclose(naive[vm > 0], vt[vm > 0])


def test_transform_points_matches_the_offsets():
    pts = np.array([[1.0, 0.5, 2.0], [-3.0, 1.0, 0.25]])
    c = np.array([0.5, -1.0])
    for t in range(N_TRANSFORMS):
        out = transform_points(t, pts, c)
        assert np.allclose(out[:, 1], pts[:, 1])
        for p, q in zip(pts, out):
            assert np.allclose(q[[0, 2]] - c, transform_offset(t, p[0] - c[0], p[2] - c[1]))
        assert np.allclose(transform_points(t, pts[:, [0, 2]], c), out[:, [0, 2]])
