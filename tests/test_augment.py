"""The window's symmetries move every map and the heading channels together."""

import numpy as np
import pytest

from nbp.mapping.projection import window_index
from nbp.pose import camera_to_world
from nbp.train.augment import N_TRANSFORMS, heading_permutation, transform_maps, transform_sample

SIZE, EXTENT, H = 16, 40.0, 8


def _transform_point(xz: np.ndarray, t: int) -> np.ndarray:
    x, z = xz
    if t & 1:
        x, z = z, x
    if t & 2:
        x = -x
    if t & 4:
        z = -z
    return np.array([x, z])


def _cell(xz: np.ndarray) -> tuple[int, int]:
    iz, ix = window_index(xz, np.zeros(2), EXTENT, SIZE)
    return int(iz), int(ix)


@pytest.mark.parametrize("t", range(N_TRANSFORMS))
def test_a_label_and_its_heading_move_with_the_world(t):
    # heading k's camera looks along camera_to_world's forward; the turned / mirrored world turns
    # that direction into heading perm[k]'s, and a wall 7 m along it (a little off the cell
    # boundaries) moves to the cell where the transformed wall lies, in every map of the sample
    perm = heading_permutation(t, H)
    assert sorted(perm) == list(range(H))
    for k in range(H):
        forward = camera_to_world(np.zeros(3), 2 * np.pi * k / H)[[0, 2], 2]
        turned = camera_to_world(np.zeros(3), 2 * np.pi * perm[k] / H)[[0, 2], 2]
        assert np.allclose(_transform_point(forward, t), turned)
        wall = 7.0 * forward + np.array([0.13, 0.29])
        before, after = _cell(wall), _cell(_transform_point(wall, t))
        vt = np.zeros((H, SIZE, SIZE), np.float32)
        vm = np.zeros((H, SIZE, SIZE), bool)
        vt[(k, *before)], vm[(k, *before)] = 5.0, True
        inputs = np.zeros((2, SIZE, SIZE), np.float32)
        inputs[(1, *before)] = 1.0
        obstacle = np.zeros((SIZE, SIZE), np.float32)
        obstacle[before] = 1.0
        i2, vt2, vm2, o2 = transform_sample(inputs, vt, vm, obstacle, t)
        assert vt2[(perm[k], *after)] == 5.0 and vm2.sum() == 1 and vm2[(perm[k], *after)]
        assert i2[(1, *after)] == 1.0 and o2[after] == 1.0


def test_each_generator_undoes_itself_and_the_identity_changes_nothing():
    rng = np.random.default_rng(0)
    maps = rng.random((3, SIZE, SIZE))
    assert np.array_equal(transform_maps(maps, 0), maps)
    assert list(heading_permutation(0, H)) == list(range(H))
    for t in (1, 2, 4):
        assert np.array_equal(transform_maps(transform_maps(maps, t), t), maps)
        perm = heading_permutation(t, H)
        assert list(perm[perm]) == list(range(H))
    assert len({tuple(heading_permutation(t, H)) for t in range(N_TRANSFORMS)}) == N_TRANSFORMS


def test_headings_not_divisible_by_four_are_refused():
    with pytest.raises(ValueError, match="divisible by 4"):
        heading_permutation(1, 6)
