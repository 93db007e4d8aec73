"""Floor space and navigation complexity on hand-made free-space grids."""

import numpy as np
import pytest

from nbp.grid import GridFrame
from nbp.scenes.freespace import FreeSpace
from nbp.scenes.navigation import floor_space, geodesic_grid, lattice_locations, navigation_complexity


def _free(reach: np.ndarray, cell: float = 0.1) -> FreeSpace:
    frame = GridFrame(0.0, 0.0, cell, reach.shape)
    return FreeSpace(frame=frame, plane_y=1.65, geometry_free=reach.copy(), reachable=reach.copy(),
                     obstacles=np.zeros_like(reach))


def test_open_room_ratio_near_one():
    reach = np.zeros((120, 200), dtype=bool)
    reach[10:110, 10:190] = True
    nc = navigation_complexity(_free(reach))
    assert 1.0 <= nc < 1.12  # 8-connected paths overestimate straight lines by at most ~8%


def test_u_shape_detour():
    # Two 20 m long arms 1 m apart (wall of 1 m), joined at one end: detour ~ 2 x 20 m over ~2-3 m.
    reach = np.zeros((100, 260), dtype=bool)
    reach[10:40, 10:250] = True  # arm A, z in [1, 4]
    reach[50:80, 10:250] = True  # arm B, z in [5, 8]
    reach[10:80, 220:250] = True  # joint at the far end
    free = _free(reach)
    nc = navigation_complexity(free, min_euclidean=2.0)
    # Closest usable pair: same x, 2.0 <= dz; path goes out to x ~ 22.5 and back.
    assert 10.0 < nc < 25.0
    # A larger minimum distance gives a smaller (or equal) maximum.
    assert navigation_complexity(free, min_euclidean=6.0) <= nc


def test_sampling_deterministic_and_bounded():
    rng = np.random.default_rng(3)
    reach = np.zeros((200, 200), dtype=bool)
    reach[5:195, 5:195] = True
    for _ in range(30):  # random interior walls
        z, x = rng.integers(10, 190, size=2)
        reach[z:z + 3, max(5, x - 40):x + 40] = False
    free = _free(reach)
    a = navigation_complexity(free, seed=1, max_sources=20)
    b = navigation_complexity(free, seed=1, max_sources=20)
    full = navigation_complexity(free, max_sources=10_000)
    assert a == b
    assert 1.0 <= a <= full + 1e-9


def test_floor_space_grows_by_body_radius():
    reach = np.zeros((100, 100), dtype=bool)
    reach[20:80, 20:80] = True  # 6 m x 6 m of centre positions
    fs = floor_space(_free(reach), body_radius=0.3)
    assert fs == pytest.approx(6.6 * 6.6, rel=0.05)
    assert floor_space(_free(np.zeros((10, 10), dtype=bool))) == 0.0


def test_coarsening_keeps_corridors():
    reach = np.zeros((50, 50), dtype=bool)
    reach[25, :] = True  # a one-cell corridor
    coarse, ccell, k = geodesic_grid(reach, 0.1, 0.2)
    assert k == 2 and ccell == pytest.approx(0.2)
    assert coarse[12].all()


def test_lattice_locations_on_reachable_cells():
    reach = np.zeros((60, 60), dtype=bool)
    reach[:30, :30] = True
    free = _free(reach)
    locs = lattice_locations(free, 1.5)
    assert len(locs) > 0 and free.is_free(locs).all()
