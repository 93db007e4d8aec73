import numpy as np
import pytest

from nbp.eval.episode import run_episode
from nbp.eval.metrics import coverage_auc, final_coverage, padded_curve
from nbp.mapping.occupancy import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from nbp.policies.fbe import FrontierPolicy
from nbp.lattice import Lattice, lattice_coords, path_to, shortest_paths
from nbp.policies.random_walk import RandomPolicy
from nbp.policies.registry import make_policy, policy_class
from nbp.errors import NbpError
from nbp.grid import GridFrame
from nbp.sim.env import ExplorationEnv


def test_auc_and_final_coverage():
    assert coverage_auc([0.0, 1.0], 1) == pytest.approx(0.5)
    assert coverage_auc([1.0, 1.0, 1.0], 2) == pytest.approx(1.0)
    assert coverage_auc([0.0, 0.5, 1.0], 2) == pytest.approx((0.25 + 0.75) / 2)
    # An episode that ended early is padded with its last value.
    assert coverage_auc([0.2, 0.4], 4) == pytest.approx((0.3 + 0.4 * 3) / 4)
    assert final_coverage([0.2, 0.4], 4) == 0.4
    assert len(padded_curve([0.1] * 10, 3)) == 4


def test_lattice_planning_goes_around_a_wall():
    frame = GridFrame(-5.0, -5.0, 0.1, (100, 100))
    clear = np.ones(frame.shape, dtype=bool)
    clear[:80, 48:52] = False  # a wall at x = -0.2..0.2 from z = -5 to z = 3
    lat = Lattice(np.array([0.0, 0.0]), 1.0, 4)
    g = lat.graph(clear, frame)
    a, b = lat.node_of(np.array([-2.0, 0.0])), lat.node_of(np.array([2.0, 0.0]))
    dist, pred = shortest_paths(g, a)
    path = path_to(pred, a, b)
    assert path[0] == a and path[-1] == b
    assert max(lat.xz[i][1] for i in path) >= 3.0  # it had to go round the end of the wall
    assert dist[b] == pytest.approx(4 + 2 * 3)  # 4 m across, plus up to z = 3 (the free row) and back


def test_lattice_coordinates_are_the_nearest_point_and_node_ids_follow_them():
    anchor = np.array([0.3, -1.2])
    xz = np.array([[0.3, -1.2], [1.7, -1.2], [0.3 - 2.3, -1.2 + 4.4], [-0.5, 0.0]])
    assert lattice_coords(xz, anchor, 1.5).tolist() == [[0, 0], [1, 0], [-2, 3], [-1, 1]]
    assert lattice_coords(xz[1], anchor, 1.5).shape == (1, 2)
    lat = Lattice(anchor, 1.5, 2)
    assert lat.xz[lat.node_of(xz[2])].tolist() == pytest.approx([0.3 - 3.0, -1.2 + 3.0])  # clipped to the square
    mask = lat.mask_of(xz)
    assert mask.sum() == 3  # the third point lies off the 5 x 5 square
    assert [lat.node_of(p) for p in xz[[0, 1, 3]]] == [12, 13, 16]  # row (Z) * 5 + column (X)
    assert np.flatnonzero(mask).tolist() == [12, 13, 16]


def test_occupancy_grid_marks_free_and_occupied():
    grid = OccupancyGrid(np.array([0.0, 0.0]), plane_y=1.65, extent=20, cell=0.1, ray_stride=1)
    cam = np.array([0.0, 1.65, 0.0])
    hits = np.array([[5.0, 1.65, 0.0], [0.0, 0.0, 3.0]], dtype=np.float32)  # a wall hit, a floor hit
    grid.integrate(cam, hits)
    f = grid.frame
    iz, ix = f.to_index(np.array([5.0, 0.0]))
    assert grid.state[iz, ix] == OCCUPIED
    iz, ix = f.to_index(np.array([2.5, 0.0]))
    assert grid.state[iz, ix] == FREE
    # The floor ray leaves the body band 0.6 m below the camera, about 1.09 m out: beyond is unknown.
    iz, ix = f.to_index(np.array([0.0, 2.5]))
    assert grid.state[iz, ix] == UNKNOWN
    iz, ix = f.to_index(np.array([0.0, 0.5]))
    assert grid.state[iz, ix] == FREE


def test_random_walk_only_takes_allowed_moves(small_scene, tiny_sim):
    env = ExplorationEnv(small_scene, tiny_sim)
    policy = RandomPolicy()
    start = small_scene.start_poses(1, seed=0)[0]
    result = run_episode(env, policy, start, seed=0)
    assert result.blocked_moves == 0


def test_fbe_beats_random(tiny_sim):
    from nbp.scenes.builtin import rooms_mesh
    from nbp.scenes.scene import build_scene

    sim = tiny_sim.replace(max_steps=40)
    mesh, meta = rooms_mesh("demo")
    scene = build_scene(mesh, sim.agent, sim.coverage, meta=meta, name="demo")
    env = ExplorationEnv(scene, sim)
    fbe, rnd = [], []
    for k, start in enumerate(scene.start_poses(3, seed=0)):
        fbe.append(run_episode(env, FrontierPolicy(), start, seed=k).final_coverage)
        rnd.append(run_episode(env, RandomPolicy(), start, seed=k).final_coverage)
    assert np.mean(fbe) > np.mean(rnd) + 0.1


def test_fbe_stops_when_nothing_is_left(small_scene, tiny_sim):
    env = ExplorationEnv(small_scene, tiny_sim.replace(max_steps=60))
    start = small_scene.start_poses(1, seed=0)[0]
    result = run_episode(env, FrontierPolicy(), start, seed=0)
    assert result.final_coverage > 0.9
    tail = result.trajectory[-10:]
    assert len({(round(x, 3), round(z, 3)) for x, z, _ in tail}) == 1  # it stays once everything is seen


@pytest.mark.parametrize("slack, moves", [(0.1, True), (0.0, False)])
def test_fbe_leaves_a_cell_that_looks_too_close_to_a_wall(tiny_sim, slack, moves):
    """A wall the body clears, binned into cells, can look closer than the body radius: the agent's
    own cell then looks blocked. The last-resort plan (one cell less clearance) still leaves it;
    without it the agent would stay for the rest of the episode."""
    from nbp.policies.base import EpisodeContext
    from nbp.policies.fbe import FBEConfig
    from nbp.pose import Pose

    sim = tiny_sim
    start = Pose(0.0, sim.agent.camera_height, 0.0, 0, sim.agent.n_headings)
    policy = FrontierPolicy(FBEConfig(clearance_slack=slack))
    policy.reset(EpisodeContext(config=sim, start=start, seed=0, reconstruction=None, scene=None))
    grid = policy.grid
    iz, ix = grid.frame.to_index(np.array([0.0, 0.0]))
    r = int(round(5.0 / grid.frame.cell))
    grid.state[iz - r:iz + r, ix - r:ix + r] = FREE  # a free 10 m square, unknown around it: frontiers
    # The start lies on a cell corner of the grid: take the agent's cell as the planner sees it.
    policy._set_window()
    iz, ix = policy.win_frame.to_index(start.xz) + [policy.win[0].start, policy.win[1].start]
    # A diagonal wall whose nearest cell is k cells diagonally away: inside the body radius on the
    # grid, outside it by less than one cell.
    k = int(sim.agent.body_radius / (np.sqrt(2) * grid.frame.cell))
    assert sim.agent.body_radius - 0.1 < k * np.sqrt(2) * grid.frame.cell <= sim.agent.body_radius
    for j in range(-r + 2 * k + 2, r - 2):
        grid.state[iz + j, ix + 2 * k - j] = OCCUPIED
    move, _ = policy.choose(start)
    assert (move != 0) is moves
    assert policy.stats["relaxed_plans"] == int(moves)


def test_unknown_policy_is_a_clear_error():
    with pytest.raises(NbpError, match="unknown policy"):
        make_policy("teleport")


@pytest.mark.parametrize("use", [True, False])
def test_fbe_does_not_plan_a_move_the_bump_sensor_refuses(small_scene, tiny_sim, use):
    env = ExplorationEnv(small_scene, tiny_sim.replace(max_steps=60))
    policy = FrontierPolicy(use_allowed_moves=use)
    obs, info = env.reset(start=small_scene.start_poses(2, seed=0)[1])  # a start where FBE bumps without it
    policy.reset(__import__("nbp.policies.base", fromlist=["EpisodeContext"]).EpisodeContext(
        config=env.config, start=env.pose, seed=0, reconstruction=env.reconstruction))
    refused = blocked = 0
    for _ in range(59):
        move, heading = policy.act(obs, info)
        refused += int(not info["allowed_moves"][move])
        obs, _, _, _, info = env.step((move, heading))
        blocked += int(info["blocked"])
    assert refused == blocked  # the bump sensor and the simulator agree
    assert (refused == 0) if use else (refused > 0)


def _reusable_builtins() -> list[str]:
    from nbp.policies.registry import POLICIES, policy_class

    return [name for name in POLICIES if policy_class(name).reusable]


def test_the_builtin_policies_are_reusable():
    from nbp.policies.registry import POLICIES

    assert _reusable_builtins() == list(POLICIES)


@pytest.mark.parametrize("name", _reusable_builtins())
def test_a_reusable_policy_replays_an_episode_after_another(name, small_scene, tiny_sim):
    """One object, reset per episode, gives the episodes that a new object each time gives (the
    benchmark's workers run it so)."""
    env = ExplorationEnv(small_scene, tiny_sim)
    starts = small_scene.start_poses(2, 0, tiny_sim.agent.n_headings, tiny_sim.agent.move_step)
    kwargs = {}
    family = getattr(policy_class(name), "checkpoint_family", "nbp")
    if family != "nbp":  # macarons, scone: none shipped, a tiny model (scone's with a surface-occupancy head)
        from nbp.model import NbpNet, preset
        from nbp.model.config import replace

        kwargs["model"] = NbpNet(replace(preset("tiny")[0], surface_slices=4 if family == "scone" else 0))
    fresh = run_episode(env, make_policy(name, **kwargs), starts[0], seed=3)
    policy = make_policy(name, **kwargs)
    run_episode(env, policy, starts[1], seed=4)
    again = run_episode(env, policy, starts[0], seed=3)
    assert again.trajectory == fresh.trajectory and again.coverage_curve == fresh.coverage_curve
    assert again.policy_stats == fresh.policy_stats


def test_a_benchmark_worker_makes_a_reusable_policy_once(small_scene_dir, tiny_sim, tmp_path, monkeypatch):
    from nbp.eval.benchmark import evaluate
    from nbp.policies import registry
    from nbp.policies.random_walk import RandomPolicy

    class Fresh(RandomPolicy):  # the default of a policy of one's own: made for each episode
        name = "fresh-random"
        reusable = False

    monkeypatch.setitem(registry.USER_POLICIES, "fresh-random", registry.UserPolicy(Fresh, __file__, __file__))
    made, real = [], registry.make_policy
    monkeypatch.setattr(registry, "make_policy", lambda name, **kw: made.append(name) or real(name, **kw))
    results = evaluate([small_scene_dir], small_scene_dir.parent, ["random", "fresh-random"], 3, 0, tmp_path / "res",
                       tiny_sim.replace(max_steps=3), workers=1, progress=False)
    assert len(results) == 6
    assert made.count("random") == 2  # checked before the run, then once by the worker
    assert made.count("fresh-random") == 1 + 3
    by = {(r["policy"], r["trajectory_index"]): r["trajectory"] for r in results}
    assert all(by["random", k] == by["fresh-random", k] for k in range(3))  # the same seeds, the same walk


def test_policy_options_go_to_the_policies_that_have_them(tmp_path):
    """--policy-option KEY=VALUE reaches every policy of the run with that option (the oracle's
    lookahead, nbv-ig's horizon, not only the learned ones), POLICY:KEY=VALUE one policy; an option
    no run policy has, or a scope not run, is a one-line error."""
    from nbp.eval.run import policy_kwargs
    from nbp.model.checkpoint import save_checkpoint
    from nbp.model.config import preset
    from nbp.model.network import NbpNet

    kw = policy_kwargs(["fbe", "oracle", "nbv-ig"], ["lookahead=4", "horizon=3", "fbe:goal_radius=2"])
    assert kw == {"oracle": {"lookahead": 4}, "nbv-ig": {"horizon": 3}, "fbe": {"goal_radius": 2}}
    assert make_policy("oracle", **kw["oracle"]).cfg.lookahead == 4
    assert make_policy("nbv-ig", **kw["nbv-ig"]).cfg.horizon == 3
    ckpt = tmp_path / "m.pt"
    save_checkpoint(ckpt, NbpNet(preset("tiny")[0]))
    kw = policy_kwargs(["nbp", "oracle"], ["rate_offset=1", "oracle:lookahead=2", "goal=rate"], str(ckpt))
    assert kw["nbp"] == {"rate_offset": 1, "goal": "rate", "checkpoint": str(ckpt)}
    assert kw["oracle"] == {"rate_offset": 1, "lookahead": 2}
    assert policy_kwargs(["random", "fbe"]) == {}
    with pytest.raises(NbpError, match="no policy of this run has an option 'lookahead'.*fbe: .*goal_radius"):
        policy_kwargs(["fbe", "nbp"], ["lookahead=4"])
    with pytest.raises(NbpError, match="policy 'oracle' is not run here"):
        policy_kwargs(["fbe"], ["oracle:lookahead=4"])
    with pytest.raises(NbpError, match="--checkpoint sets the learned"):
        policy_kwargs(["fbe"], [], str(ckpt))
    with pytest.raises(NbpError, match="no option bananas"):  # a scoped option the policy lacks
        make_policy("fbe", **policy_kwargs(["fbe"], ["fbe:bananas=1"])["fbe"])
