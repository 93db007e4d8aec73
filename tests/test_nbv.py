"""nbv-ig: the classical next-best-view planner (nbp.policies.nbv)."""

import numpy as np
import pytest

from nbp.errors import NbpError
from nbp.eval.episode import run_episode
from nbp.mapping.occupancy import FREE, OCCUPIED, UNKNOWN
from nbp.policies.base import EpisodeContext
from nbp.policies.nbv import NBVConfig, NBVPolicy, VoxelMap
from nbp.policies.random_walk import RandomPolicy
from nbp.policies.registry import make_policy
from nbp.pose import Pose
from nbp.sim.env import ExplorationEnv


def test_an_episode_covers_more_than_a_random_walk(small_scene, tiny_sim):
    sim = tiny_sim.replace(max_steps=24)
    env = ExplorationEnv(small_scene, sim)
    start = small_scene.start_poses(1, seed=0)[0]
    nbv = run_episode(env, make_policy("nbv-ig"), start, seed=0)
    rnd = run_episode(env, RandomPolicy(), start, seed=0)
    print(f"\nnbv-ig {nbv.final_coverage:.3f} / {nbv.auc:.3f}, random {rnd.final_coverage:.3f} / {rnd.auc:.3f} "
          f"(final / AUC, {sim.max_steps} steps), nbv-ig stats {nbv.policy_stats}")
    assert nbv.final_coverage > rnd.final_coverage
    assert nbv.auc > rnd.auc + 0.03
    assert nbv.blocked_moves == 0  # it never plans a move the bump sensor refuses
    assert nbv.policy_stats["decisions"] == sim.max_steps


def test_depth_rays_free_what_they_cross_and_occupy_what_they_hit():
    m = VoxelMap(np.array([0.0, 0.0]), floor_y=0.0, extent=20.0, voxel=0.25, below=1.0, above=4.0)
    cam = np.array([0.0, 1.65, 0.0])
    m.integrate(cam, np.array([[3.0, 1.65, 0.0]], dtype=np.float32))  # a wall 3 m along +X
    cell = lambda x: tuple(m.index(np.array([x, 1.65, 0.0])))  # noqa: E731
    assert m.state[cell(3.0)] == OCCUPIED
    assert all(m.state[cell(x)] == FREE for x in np.arange(0.0, 2.8, 0.1))
    assert m.state[cell(3.3)] == UNKNOWN
    m.integrate(cam, np.array([[0.0, 1.65, -3.0]], dtype=np.float32))
    m.integrate(cam, np.array([[-1.0, 1.65, 0.0]], dtype=np.float32))  # later free rays never clear a hit
    m.integrate(cam, np.array([[3.5, 1.65, 0.0]], dtype=np.float32))
    assert m.state[cell(3.0)] == OCCUPIED
    # A ray without a return clears its voxels to its end, and marks none occupied.
    m.integrate(cam, None, open_ends=np.array([[0.0, 1.65, 6.0]], dtype=np.float32))
    z = [m.state[tuple(m.index(np.array([0.0, 1.65, z])))] for z in np.arange(0.0, 6.0, 0.1)]
    assert all(s == FREE for s in z)
    # The floor under the start sits in the middle of a layer: floor hits all land in one.
    assert m.index(np.array([0.0, -0.12, 0.0]))[0] == m.index(np.array([0.0, 0.12, 0.0]))[0]


def _fine_step_gain(vmap: VoxelMap, position: np.ndarray, directions: np.ndarray, t_end: float,
                    step: float) -> int:
    """The obvious count: walk each ray in steps of ``step`` metres of z-depth from ``position``,
    stop at the first point in an occupied voxel or outside the map, gather the unknown voxels."""
    shape = np.array(vmap.state.shape)
    seen = set()
    for d in directions:
        t = np.arange(0.0, t_end, step)
        idx = vmap.index(position + t[:, None] * d)
        outside = np.flatnonzero(np.any((idx < 0) | (idx >= shape), axis=1))
        idx = idx[:outside[0]] if len(outside) else idx
        s = vmap.state[idx[:, 0], idx[:, 1], idx[:, 2]]
        hit = np.flatnonzero(s == OCCUPIED)
        before = idx[:hit[0]] if len(hit) else idx
        unknown = before[vmap.state[before[:, 0], before[:, 1], before[:, 2]] == UNKNOWN]
        seen.update(map(tuple, unknown))
    return len(seen)


def test_a_candidate_views_gain_is_the_brute_force_count_of_unknown_voxels_its_rays_cross(tiny_sim):
    sim = tiny_sim
    start = Pose(0.0, sim.agent.camera_height, 0.0, 0, sim.agent.n_headings)
    policy = NBVPolicy(extent=24.0, gain_rays=100, gain_range=6.0, min_gain=0)
    policy.reset(EpisodeContext(config=sim, start=start, seed=0))
    vmap = policy.views.map
    # A hand-made map: a room with walls 4 m out (a doorway in one), a pillar, known free space
    # around the agent, and beyond it a random mix of unknown and free voxels.
    rng = np.random.default_rng(3)
    iy, iz, ix = np.indices(vmap.state.shape)
    centres = vmap.corner + (np.stack([ix, iy, iz], axis=-1) + 0.5) * vmap.voxel
    x, y, z = centres[..., 0], centres[..., 1], centres[..., 2]
    vmap.state[:] = np.where(rng.random(vmap.state.shape) < 0.6, UNKNOWN, FREE)
    vmap.state[np.hypot(x, z) < 2.0] = FREE
    wall = (np.abs(np.maximum(np.abs(x), np.abs(z)) - 4.0) < 0.13) & ~((np.abs(z) < 0.6) & (x > 0))
    vmap.state[wall | ((np.abs(x + 1.5) < 0.3) & (np.abs(z - 1.5) < 0.3)) | (y < 0.0)] = OCCUPIED
    vmap.state[rng.random(vmap.state.shape) < 0.01] = OCCUPIED
    # the 2D plan map: a known-free square around the agent, so that there are candidates to move to
    grid = policy.fbe.grid
    i0, j0 = grid.frame.to_index(np.array([-4.5, -4.5]))
    i1, j1 = grid.frame.to_index(np.array([4.5, 4.5]))
    grid.state[i0:i1, j0:j1] = FREE
    policy.choose(start)
    nodes = sorted(policy.last_gains)
    assert len(nodes) == 13  # every lattice point within 2 moves
    views = [(nodes[0], 3), (policy.lattice.node_of(start.xz), 1), (nodes[-1], 6), (nodes[5], 4)]
    for node, heading in views:
        position = np.array([policy.lattice.xz[node, 0], start.y, policy.lattice.xz[node, 1]])
        expected = _fine_step_gain(vmap, position, policy.views.directions[heading], policy.views.gain_range, 1e-4)
        assert policy.last_gains[node][heading] == expected > 0


def test_it_moves_towards_the_best_view_and_faces_it(tiny_sim):
    sim = tiny_sim
    start = Pose(0.0, sim.agent.camera_height, 0.0, 0, sim.agent.n_headings)
    policy = NBVPolicy(extent=24.0, horizon=1)
    policy.reset(EpisodeContext(config=sim, start=start, seed=0))
    vmap = policy.views.map
    vmap.state[:] = FREE
    # All known and free but one unknown block 6 m along -Z, behind a wall for views from here.
    lo, hi = vmap.index(np.array([-1.0, 0.5, -7.0])), vmap.index(np.array([1.0, 3.0, -5.0]))
    vmap.state[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] = UNKNOWN
    wall_lo, wall_hi = vmap.index(np.array([-3.0, -1.0, -2.5])), vmap.index(np.array([0.8, 4.0, -2.3]))
    vmap.state[wall_lo[0]:wall_hi[0], wall_lo[1]:wall_hi[1], wall_lo[2]:wall_hi[2]] = OCCUPIED
    grid = policy.fbe.grid
    i0, j0 = grid.frame.to_index(np.array([-4.0, -4.0]))
    i1, j1 = grid.frame.to_index(np.array([4.0, 4.0]))
    grid.state[i0:i1, j0:j1] = FREE
    move, heading = policy.choose(start)
    # The wall hides the block from here and from the neighbours at -X and -Z; from +X it shows.
    assert move == 1
    assert heading in (5, 6, 7)  # -Z lies at heading 6 (docs/conventions.md)
    assert not policy.fallback and len(policy.planned_path()) >= 1


def test_options_are_config_fields_and_mistakes_are_one_line_errors():
    assert make_policy("nbv-ig", horizon="3", score="rate").cfg == NBVConfig(horizon=3, score="rate")
    for options, words in (({"horizn": 3}, "has no option horizn"), ({"score": "best"}, "score must be one of"),
                           ({"voxel": "-1"}, "voxel must be positive"), ({"horizon": 1.5}, "must be an integer"),
                           ({"voxel": 0.01}, "voxels")):
        with pytest.raises(NbpError, match=words) as err:
            make_policy("nbv-ig", **options)
        assert "\n" not in str(err.value)


def test_it_drives_a_robot_through_the_planner(tiny_sim):
    """Frames from outside the simulator (nbp.planner.Planner): depth images, then world points."""
    from nbp.planner import Planner
    from nbp.pose import camera_to_world

    sim = tiny_sim
    planner = Planner("nbv-ig", sim, horizon=1)
    start = Pose(0.0, sim.agent.camera_height, 0.0, 0, sim.agent.n_headings)
    planner.reset(start)
    depth = np.full((sim.camera.height, sim.camera.width), 6.0, dtype=np.float32)  # a wall 6 m ahead
    depth[:, :8] = np.nan  # nothing within range on the left
    planner.observe(depth, camera_to_world(start.position, start.yaw))
    target = planner.next_pose()
    assert isinstance(target, Pose) and np.abs(target.xz - start.xz).sum() <= sim.agent.move_step + 1e-9
    planner.observe(points=np.array([[0.0, 1.0, 5.0], [1.0, 1.5, -4.0]]),
                    cam_to_world=camera_to_world(target.position, target.yaw))
    assert isinstance(planner.next_pose(allowed_moves=[True, False, False, False, False]), Pose)
    assert planner.policy.stats["decisions"] == 2
