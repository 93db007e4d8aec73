"""The oracle's view sets, the true value map, and the oracle policy (issue: a planner that knows the scene)."""

import numpy as np
import pytest
import trimesh

from nbp.config import SimConfig, sim_preset
from nbp.eval.episode import run_episode
from nbp.model.planning import freespace_graph, window_lattice
from nbp.oracle.value import path_gains, value_window
from nbp.oracle.views import LatticeViews, pack_ids, popcount, unpack_ids
from nbp.policies.oracle import OraclePolicy, map_lattice
from nbp.pose import Pose
from nbp.scenes.builtin import _box, _wall_x, _wall_z
from nbp.scenes.scene import build_scene
from nbp.sim.env import ExplorationEnv
from nbp.sim.motion import move_between


def two_rooms_scene(sim: SimConfig):
    """A corridor (x 0..12, z 4..6) with a small room at its west end (3 m x 3 m) and a large one
    at its far east end (10 m x 10 m); the start is in the corridor, nearer the small room."""
    h, t = 3.0, 0.2
    parts = [_box(-3.2, 22.2, -t, 0, -0.2, 10.2), _box(-3.2, 22.2, h, h + t, -0.2, 10.2)]
    parts += _wall_x(4.0, 0.0, 12.0, [], h, t) + _wall_x(6.0, 0.0, 12.0, [], h, t)  # corridor sides
    parts += _wall_x(3.5, -3.0, 0.0, [], h, t) + _wall_x(6.5, -3.0, 0.0, [], h, t)  # west room
    parts += _wall_z(-3.0, 3.5, 6.5, [], h, t) + _wall_z(0.0, 3.5, 6.5, [(3.8, 6.2)], h, t)
    parts += _wall_x(0.0, 12.0, 22.0, [], h, t) + _wall_x(10.0, 12.0, 22.0, [], h, t)  # east room
    parts += _wall_z(22.0, 0.0, 10.0, [], h, t) + _wall_z(12.0, 0.0, 10.0, [(3.8, 6.2)], h, t)
    mesh = trimesh.util.concatenate(parts)
    return build_scene(trimesh.Trimesh(mesh.vertices, mesh.faces, process=False), sim.agent, sim.coverage,
                       meta={"start": [4.5, 0.0, 5.0], "start_poses": [[4.5, 5.0, 0]]}, name="two_rooms")


@pytest.fixture(scope="module")
def sim():
    return sim_preset("tiny").replace(max_steps=30)


@pytest.fixture(scope="module")
def scene(sim):
    return two_rooms_scene(sim)


def test_bitsets_round_trip():
    ids = np.array([0, 5, 63, 64, 130])
    bits = pack_ids(ids, 131)
    assert bits.shape == (3,) and bits.dtype == np.uint64
    assert unpack_ids(bits).tolist() == ids.tolist()
    assert popcount(bits) == 5


def test_view_set_is_what_the_simulator_frame_covers(scene, sim):
    """At stride 1 a view's set is the set the simulator's frame at that pose covers."""
    views = LatticeViews(scene, sim, (4.5, 5.0), stride=1, max_points=len(scene.gt_points))
    env = ExplorationEnv(scene, sim)
    for key, heading in [((0, 0), 0), ((0, 0), 4), ((2, 0), 2), ((-3, 0), 4)]:
        xz = views.world(np.array([key]))[0]
        _, info = env.reset(start=Pose(xz[0], scene.camera_y, xz[1], heading, 8))
        sim_ids = set(info["newly_covered"].tolist())
        view_ids = set(unpack_ids(views.bits(np.array([key]))[0, heading]).tolist())
        assert len(sim_ids) > 50
        assert len(sim_ids ^ view_ids) <= 0.005 * len(sim_ids)


def test_path_gain_is_the_coverage_the_walk_reports(scene, sim):
    """Walking a path of the true value map without in-between frames covers what its gain says."""
    flat = sim.replace(agent=sim.agent.__class__(**{**sim.agent.__dict__, "interp_frames": 0}))
    views = LatticeViews(scene, flat, (4.5, 5.0), stride=1, max_points=len(scene.gt_points))
    env = ExplorationEnv(scene, flat)
    obs, info = env.reset(start=Pose(4.5, scene.camera_y, 5.0, 0, 8))
    lat = map_lattice(scene.free, np.array([4.5, 5.0]), flat.agent.move_step)
    covered = views.ids_bits(info["newly_covered"])
    pg = path_gains(views, lat, lat.graph(scene.free.reachable, scene.free.frame), covered)
    for goal, heading in [(int(np.nanargmax(pg.gains[:, 3])), 3), (lat.node_of(np.array([-1.5, 5.0])), 4)]:
        nodes = pg.path(goal)
        assert len(nodes) > 2
        env.reset(start=Pose(4.5, scene.camera_y, 5.0, 0, 8))
        before = env.coverage.n_covered
        for k, node in enumerate(nodes[1:], start=1):
            h = heading if k == len(nodes) - 1 else int(pg.headings[node])
            env.step((move_between(env.pose.xz, lat.xz[node], flat.agent.move_step), h))
        walked = (env.coverage.n_covered - before) / len(scene.gt_points)
        assert walked == pytest.approx(pg.gains[goal, heading], abs=0.01, rel=0.02)


def test_oracle_goes_to_the_far_larger_room_first(scene, sim):
    env = ExplorationEnv(scene, sim)
    policy = OraclePolicy()
    result = run_episode(env, policy, scene.start_poses(1, 0)[0], seed=0)
    xs = [p[0] for p in result.trajectory]
    first_room = next(x for x in xs if x < 0.0 or x > 12.0)
    assert first_room > 12.0  # the large room, though the small one is nearer
    assert max(xs) > 12.0 and min(xs) < 0.0  # and the small one after it


def test_value_window_layout(scene, sim):
    views = LatticeViews(scene, sim, (4.5, 5.0), stride=2, max_points=len(scene.gt_points))
    here = np.array([4.5, 5.0])
    lat = window_lattice(here, sim.agent.move_step, 20.0)
    pg = path_gains(views, lat, freespace_graph(lat, scene.free), np.zeros(views.n_words, np.uint64))
    flat, value = value_window(pg, 20.0, 16, 10.0)
    reachable = np.isfinite(pg.moves).sum() - 1
    assert len(flat) == reachable * 8
    target = np.zeros(8 * 16 * 16)
    target[flat] = value
    from nbp.mapping.projection import window_index

    node = lat.node_of(np.array([7.5, 5.0]))
    iz, ix = window_index(lat.xz[[node]], here, 20.0, 16)[0]
    for h in range(8):
        assert target[h * 256 + iz * 16 + ix] == pytest.approx(10.0 * pg.gains[node, h], rel=1e-5)
    assert np.all(value >= 0)


def test_view_sets_are_kept_on_disk_for_the_same_settings_only(scene, sim, tmp_path):
    views = LatticeViews(scene, sim, (4.5, 5.0), stride=4, max_points=len(scene.gt_points))
    keys = np.array([[0, 0], [1, 0], [-2, 0]])
    bits = views.bits(keys)
    views.save(tmp_path / "v.npz")
    again = LatticeViews(scene, sim, (4.5, 5.0), stride=4, max_points=len(scene.gt_points))
    assert again.load(tmp_path / "v.npz")
    assert np.array_equal(again.bits(keys), bits) and again.rendered == 0  # nothing rendered again
    other = LatticeViews(scene, sim, (4.5, 5.0), stride=2, max_points=len(scene.gt_points))
    assert not other.load(tmp_path / "v.npz") and not other.load(tmp_path / "missing.npz")
