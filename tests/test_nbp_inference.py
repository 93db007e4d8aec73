"""Inference choices of the NBP policy: calibrated obstacle threshold, no goal on visited points."""

import json

import numpy as np
import pytest
import torch
from torch import nn

from nbp.errors import NbpError
from nbp.eval.episode import run_episode
from nbp.mapping.projection import window_centres, window_index
from nbp.model import NbpNet, preset, save_checkpoint
from nbp.model.planning import calibrate_threshold, map_graph, node_values, plan_greedy, window_lattice
from nbp.policies.nbp import NBPPolicy
from nbp.train.calibration import validation_threshold
from nbp.sim.env import ExplorationEnv


def test_calibrate_threshold_separates_free_from_blocked():
    rng = np.random.default_rng(0)
    obstacle = rng.random((20, 16, 16)) < 0.7
    # An under-trained head: every probability above the published 0.13, but still ordered.
    prob = np.where(obstacle, rng.uniform(0.6, 0.8, obstacle.shape), rng.uniform(0.35, 0.55, obstacle.shape))
    t, table = calibrate_threshold(prob, obstacle)
    assert 0.55 <= t < 0.6
    best = next(r for r in table if r["t"] == t)
    assert best["iou"] == pytest.approx(1.0) and best["precision"] == pytest.approx(1.0)
    at_013 = min(table, key=lambda r: abs(r["t"] - 0.13))
    assert at_013["clear"] == 0.0 and at_013["iou"] == 0.0
    t_f1, _ = calibrate_threshold(prob, obstacle, metric="f1")
    assert 0.55 <= t_f1 < 0.6
    with pytest.raises(ValueError):
        calibrate_threshold(prob, obstacle, metric="acc")


def test_greedy_goal_skips_excluded_points_and_falls_back():
    extent, step = 20.0, 1.5
    lat = window_lattice(np.zeros(2), step, extent)
    graph = map_graph(lat, np.ones((40, 40), dtype=bool), extent)
    value = np.zeros((8, 10, 10), dtype=np.float32)
    best, second = np.array([-1.5, 0.0]), np.array([4.5, 0.0])
    for p, v in ((best, 10.0), (second, 5.0)):
        ij = window_index(p, np.zeros(2), extent, 10)
        value[2, ij[0], ij[1]] = v
    assert np.allclose(plan_greedy(lat, graph, value, extent).positions[-1], best)
    exclude = node_values(lat, value, extent).max(axis=1) > 9.0  # every point of the best cell
    plan = plan_greedy(lat, graph, value, extent, exclude=exclude)
    assert np.allclose(plan.positions[-1], second) and plan.goal_value == pytest.approx(5.0)
    # Everything excluded: the exclusion is dropped rather than leaving no goal.
    plan = plan_greedy(lat, graph, value, extent, exclude=np.ones(len(lat.xz), dtype=bool))
    assert np.allclose(plan.positions[-1], best)


def test_gain_per_move_prefers_a_near_goal_to_a_far_better_one():
    extent, step = 20.0, 1.5
    lat = window_lattice(np.zeros(2), step, extent)
    graph = map_graph(lat, np.ones((40, 40), dtype=bool), extent)
    value = np.full((8, 10, 10), -1.0, dtype=np.float32)
    near, far = np.array([1.5, 0.0]), np.array([-7.5, 0.0])  # 1 move / 5 moves, each alone in its cell
    for p, v in ((near, 4.0), (far, 8.0)):
        ij = window_index(p, np.zeros(2), extent, 10)
        value[2, ij[0], ij[1]] = v
    assert np.allclose(plan_greedy(lat, graph, value, extent).positions[-1], far)  # the paper's rule: the max
    plan = plan_greedy(lat, graph, value, extent, rate_offset=1.0)  # 4 / (1 + 1) against 8 / (5 + 1)
    assert np.allclose(plan.positions[-1], near) and plan.goal_value == pytest.approx(4.0)
    assert np.allclose(plan_greedy(lat, graph, value, extent, rate_offset=20.0).positions[-1], far)
    # Nothing positive left: the plain maximum.
    plan = plan_greedy(lat, graph, value - 10.0, extent, rate_offset=1.0)
    assert np.allclose(plan.positions[-1], far)


def _tiny_memory(root, model, n=6, seed=0):
    """A replay memory folder with one shard whose samples are all validation rows."""
    cfg = model.cfg
    rng = np.random.default_rng(seed)
    (root / "shards").mkdir(parents=True)
    x = rng.integers(0, 5, (n, cfg.in_channels, cfg.input_size, cfg.input_size)).astype(np.uint16)
    obstacle = rng.random((n, cfg.obstacle_size ** 2)) < 0.6
    np.savez_compressed(root / "shards" / "s0.npz", inputs=x, obstacle=np.packbits(obstacle, axis=1))
    (root / "index.json").write_text(json.dumps({"shards": [{"name": "s0", "n": n}], "val": {"s0": list(range(n))}}))
    return x, obstacle.reshape(n, cfg.obstacle_size, cfg.obstacle_size)


def test_validation_threshold_reads_the_memory(tmp_path):
    torch.manual_seed(0)
    model = NbpNet(preset("tiny")[0]).eval()
    x, obstacle = _tiny_memory(tmp_path / "memory", model)
    t, table = validation_threshold(model, tmp_path / "memory")
    with torch.no_grad():
        _, p = model.predict(torch.from_numpy(x.astype(np.float32)))
    t2, table2 = calibrate_threshold(p.numpy(), obstacle)
    assert t == pytest.approx(t2)
    assert [r["iou"] for r in table] == pytest.approx([r["iou"] for r in table2], abs=1e-6)
    with pytest.raises(NbpError):
        validation_threshold(model, tmp_path / "nothing")


def test_threshold_precedence(tmp_path):
    cfg = preset("tiny")[0]
    model = NbpNet(cfg).eval()
    path = tmp_path / "m.pt"
    save_checkpoint(path, model, meta={"obstacle_threshold": 0.42})
    assert NBPPolicy(checkpoint=path, device="cpu").threshold == pytest.approx(0.42)
    assert NBPPolicy(checkpoint=path, device="cpu", obstacle_threshold=0.3).threshold == pytest.approx(0.3)
    save_checkpoint(path, model)
    assert NBPPolicy(checkpoint=path, device="cpu").threshold == pytest.approx(cfg.obstacle_threshold)


class _NearFirst(nn.Module):
    """A stand-in model: value falls with the distance from the agent, obstacle probability 0 (so
    only the observed points and the bump sensor limit the moves)."""

    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        self.w = nn.Parameter(torch.zeros(1))
        v = cfg.value_size
        yy, xx = np.mgrid[:v, :v] - (v - 1) / 2
        self.value = torch.from_numpy(np.broadcast_to(10.0 - np.hypot(yy, xx), (cfg.n_headings, v, v)).copy()).float()

    def predict(self, x):
        b, o = x.shape[0], self.cfg.obstacle_size
        return self.value[None].expand(b, -1, -1, -1), torch.zeros(b, o, o)


def test_visited_points_are_not_goals(small_scene, tiny_sim):
    env = ExplorationEnv(small_scene, tiny_sim)
    model = _NearFirst(preset("tiny")[0])
    start = small_scene.start_poses(1, 0, tiny_sim.agent.n_headings, tiny_sim.agent.move_step)[0]
    policy = NBPPolicy(model=model, avoid_visited=True)
    run_episode(env, policy, start, seed=0)
    st = policy.stats
    assert st["decisions"] > 0 and st["no_path"] == 0
    # A goal on a visited point only when nothing unvisited is reachable: rare on this scene.
    assert st["visited_goal"] <= st["decisions"] // 4
    unique = {(round(p.x, 2), round(p.z, 2)) for p in env.trajectory}
    assert len(unique) >= min(10, len(env.trajectory) // 3)


def test_yes_no_options_are_checked():
    from nbp.policies.options import parse_flag

    assert parse_flag("x", True) is True and parse_flag("x", 0) is False
    assert parse_flag("x", "yes") is True and parse_flag("x", "Off") is False and parse_flag("x", "true") is True
    with pytest.raises(NbpError, match="avoid_visited"):
        parse_flag("avoid_visited", "maybe")
    with pytest.raises(NbpError):
        parse_flag("x", 2)


def test_bad_policy_option_values_are_one_line_errors(tmp_path):
    from nbp.policies.registry import make_policy

    ckpt = tmp_path / "m.pt"
    save_checkpoint(ckpt, NbpNet(preset("tiny")[0]))
    with pytest.raises(NbpError, match="rate_offset must be a number"):
        make_policy("nbp", checkpoint=str(ckpt), device="cpu", rate_offset="abc")
    with pytest.raises(NbpError, match="no option"):
        make_policy("nbp", checkpoint=str(ckpt), device="cpu", no_such_option=1)
    with pytest.raises(NbpError, match="goal must be one of max, rate"):
        make_policy("nbp", checkpoint=str(ckpt), device="cpu", goal="far")
    with pytest.raises(NbpError, match="ground truth"):  # an oracle part in a policy not declared oracle
        make_policy("nbp", checkpoint=str(ckpt), device="cpu", traversability="true")


def test_a_word_the_command_line_read_as_json_stays_the_word_for_a_text_option():
    from nbp.policies.nbp.config import NBPConfig
    from nbp.policies.options import with_options

    # --policy-option traversability=true arrives as JSON's True
    assert with_options(NBPConfig(), {"traversability": True}, "nbp-oracle-value").traversability == "true"


def test_frontier_fallback_without_a_limit_walks_like_fbe(tiny_sim):
    """With an infinite threshold every decision hands over to the frontier rule: the hybrid takes
    FBE's poses step for step until FBE first turns in place for want of a reachable frontier
    (there the hybrid lets the model plan instead), and most of its moves are frontier moves."""
    from nbp.policies.fbe import FrontierPolicy
    from nbp.scenes.builtin import rooms_mesh
    from nbp.scenes.scene import build_scene

    sim = tiny_sim.replace(max_steps=30)
    mesh, meta = rooms_mesh("demo")
    scene = build_scene(mesh, sim.agent, sim.coverage, meta=meta, name="demo")
    env = ExplorationEnv(scene, sim)
    longest = 0
    for start in scene.start_poses(3, seed=0):
        fbe = np.array(run_episode(env, FrontierPolicy(), start, seed=0).trajectory)
        policy = NBPPolicy(model=_NearFirst(preset("tiny")[0]), fallback="frontier", fallback_gain=float("inf"))
        hybrid = np.array(run_episode(env, policy, start, seed=0).trajectory)
        stays = np.flatnonzero(np.all(np.isclose(fbe[1:, :2], fbe[:-1, :2]), axis=1))
        idle = int(stays[0]) + 1 if len(stays) else len(fbe)
        assert np.allclose(fbe[:idle], hybrid[:idle])
        assert policy.stats["fallback_moves"] >= 2 * sim.max_steps // 3
        longest = max(longest, idle)
    assert longest >= 6


def test_frontier_fallback_below_the_values_changes_nothing(small_scene, tiny_sim):
    """A threshold below every predicted score never triggers: the paper's policy, move for move."""
    env = ExplorationEnv(small_scene, tiny_sim)
    start = small_scene.start_poses(1, 0, tiny_sim.agent.n_headings, tiny_sim.agent.move_step)[0]
    plain = run_episode(env, NBPPolicy(model=_NearFirst(preset("tiny")[0])), start, seed=0).trajectory
    policy = NBPPolicy(model=_NearFirst(preset("tiny")[0]), fallback="frontier", fallback_gain=-1e9)
    hybrid = run_episode(env, policy, start, seed=0).trajectory
    assert np.allclose(plain, hybrid)
    assert policy.stats["fallbacks"] == 0 and policy.stats["decisions"] > 0


def test_frontier_fallback_on_the_measured_unknown_voxels(small_scene, tiny_sim):
    """A voxel count no view reaches hands every decision over, whatever the values say: the
    walk of the infinite value threshold, move for move; the paper's headings stay (the voxel map
    is kept for the test only)."""
    env = ExplorationEnv(small_scene, tiny_sim)
    start = small_scene.start_poses(1, 0, tiny_sim.agent.n_headings, tiny_sim.agent.move_step)[0]
    by_value = NBPPolicy(model=_NearFirst(preset("tiny")[0]), fallback="frontier", fallback_gain=float("inf"))
    expected = run_episode(env, by_value, start, seed=0).trajectory
    policy = NBPPolicy(model=_NearFirst(preset("tiny")[0]), fallback="frontier", fallback_gain=-1e9,
                       fallback_min_unknown=10**9)
    assert np.allclose(run_episode(env, policy, start, seed=0).trajectory, expected)
    assert policy.stats["fallbacks"] == by_value.stats["fallbacks"] > 0
    with pytest.raises(NbpError, match="fallback_min_unknown"):
        NBPPolicy(model=_NearFirst(preset("tiny")[0]), fallback="frontier", fallback_min_unknown=-1)


class _Alternating(_NearFirst):
    """``_NearFirst`` whose values drop by 5 at every other call: decisions of two score levels."""

    calls = 0

    def predict(self, x):
        value, obstacle = super().predict(x)
        self.calls += 1
        return value - 5.0 * (self.calls % 2 == 0), obstacle


def test_frontier_fallback_mixes_both_rules(small_scene, tiny_sim):
    """A threshold between two score levels: the low decisions hand over to the frontier rule, the
    others stay the model's, and no move the hybrid makes is refused."""
    env = ExplorationEnv(small_scene, tiny_sim)
    start = small_scene.start_poses(1, 0, tiny_sim.agent.n_headings, tiny_sim.agent.move_step)[0]
    plain = NBPPolicy(model=_Alternating(preset("tiny")[0]))
    scores, decide = [], plain._decide

    def recording(*args):
        plan = decide(*args)
        scores.append(plan.goal_value)
        return plan

    plain._decide = recording
    run_episode(env, plain, start, seed=0)
    high, low = max(scores), min(scores)
    assert high - low >= 4
    scale = preset("tiny")[0].value_scale  # fallback_gain is a coverage gain, the scores are label units
    policy = NBPPolicy(model=_Alternating(preset("tiny")[0]), fallback="frontier", fallback_gain=(high + low) / 2 / scale)
    result = run_episode(env, policy, start, seed=0)
    st = policy.stats
    assert 0 < st["fallbacks"] < st["decisions"] and 0 < st["fallback_moves"] < tiny_sim.max_steps
    assert result.blocked_moves == 0
    assert result.to_dict()["policy_stats"] == st  # the counters reach the episode file


def test_named_policies_are_configs_of_parts():
    from nbp.policies.nbp import POLICY_CONFIGS, NBPConfig
    from nbp.policies.registry import is_oracle, make_policy

    assert make_policy("nbp", device="cpu").nbp == NBPConfig()
    frontier = make_policy("nbp-frontier", device="cpu")
    assert frontier.nbp.fallback == "frontier" and frontier.fallback_below == pytest.approx(10.0)  # 0.10 x 100
    assert make_policy("nbp-frontier", device="cpu", fallback_gain=0.03).fallback_below == pytest.approx(3.0)
    with pytest.raises(NbpError, match="no option"):
        make_policy("nbp-frontier", fallback_gian=3)
    assert make_policy("nbp-rate", device="cpu").nbp.goal == "rate"
    rh = make_policy("nbp-rate-random-headings", device="cpu").nbp
    assert (rh.goal, rh.headings, rh.rate_offset) == ("rate", "uniform", 3.0)
    assert make_policy("nbp", device="cpu", goal="rate", headings="uniform").nbp == rh
    gf = make_policy("nbp-rate-gain-headings-frontier", device="cpu")
    assert gf.nbp == NBPConfig(goal="rate", headings="gain", fallback="frontier", fallback_gain=0.02)
    assert gf.fallback_below == pytest.approx(2.0)
    for name, config in POLICY_CONFIGS.items():  # an oracle is a swapped part, declared by its config
        assert is_oracle(name) == config.oracle == name.startswith("nbp-oracle")


class _WallsEverywhere(_NearFirst):
    """``_NearFirst`` that calls every cell blocked: planning sees only what the agent knows."""

    def predict(self, x):
        value, obstacle = super().predict(x)
        return value, torch.ones_like(obstacle)


@pytest.mark.parametrize("remember", [True, False])
def test_moves_the_bump_sensor_allowed_stay_open(tiny_sim, remember):
    """A move allowed where the agent stood stays known free after it walked on (a doorway the
    model calls a wall), unless ``remember_allowed`` is off; a refused move never opens."""
    from nbp.model.planning import path_is_clear
    from nbp.policies.base import EpisodeContext
    from nbp.pose import Pose
    from nbp.sim.motion import MOVES

    cfg = preset("tiny")[0]
    n_h, step = tiny_sim.agent.n_headings, tiny_sim.agent.move_step
    policy = NBPPolicy(model=_WallsEverywhere(cfg), observed_free=False, remember_allowed=remember)
    start = Pose(0.0, 1.0, 0.0, 0, n_h)
    policy.reset(EpisodeContext(config=tiny_sim, start=start, seed=0))
    west = next(m for m in range(1, len(MOVES)) if MOVES[m][0] < 0)
    east = next(m for m in range(1, len(MOVES)) if MOVES[m][0] > 0)
    along_z = [m for m in range(1, len(MOVES)) if MOVES[m][1] != 0]
    allowed = np.ones(len(MOVES), dtype=bool)
    allowed[west] = False
    policy.act({"pose": start, "frames": []}, {"allowed_moves": allowed, "blocked": False})
    known = policy.known
    there = MOVES[east] * step  # the agent walked east; there only the way back is allowed
    known.trajectory.append(there)
    back = np.zeros(len(MOVES), dtype=bool)
    back[[0, west]] = True
    prob = np.ones((cfg.obstacle_size, cfg.obstacle_size), np.float32)
    clear, _ = known.clear_map(Pose(float(there[0]), 1.0, float(there[1]), 0, n_h), there, prob, back, policy.threshold,
                               remember)
    origin = np.zeros(2)
    assert path_is_clear(clear, there, cfg.extent, np.array([origin, there]))  # walked
    for m in along_z:
        assert path_is_clear(clear, there, cfg.extent, np.array([origin, MOVES[m] * step])) == remember
    assert not path_is_clear(clear, there, cfg.extent, np.array([origin, MOVES[west] * step]))


def test_uniform_headings_draw_the_path_headings_seeded(small_scene, tiny_sim):
    """``headings="uniform"``: the path's headings drawn uniformly (seeded by the episode); the goals'
    headings stay the model's. (What the camera sees changes the planning map, so the paths may
    differ too.)"""
    env = ExplorationEnv(small_scene, tiny_sim)
    start = small_scene.start_poses(1, 0, tiny_sim.agent.n_headings, tiny_sim.agent.move_step)[0]

    def poses(rule, seed=0):
        policy = NBPPolicy(model=_NearFirst(preset("tiny")[0]), headings=rule)
        traj = np.array(run_episode(env, policy, start, seed=seed).trajectory)  # (n, 3) x, z, heading
        return traj[:, 2].astype(int), policy

    head, _ = poses("value")
    assert (head[1:] == 0).all()  # _NearFirst's values are the same for every heading: the first wins
    head1, policy = poses("uniform")
    assert policy.stats["decisions"] > 0 and policy.stats["path_moves"] > policy.stats["decisions"]
    assert len(set(head1[1:].tolist())) >= 4  # one-move plans keep the goal heading, 0
    assert np.array_equal(head1, poses("uniform")[0]) and not np.array_equal(head1, poses("uniform", seed=1)[0])
    with pytest.raises(NbpError, match="headings must be one of"):
        NBPPolicy(model=_NearFirst(preset("tiny")[0]), headings="random")


def test_gain_headings_face_the_view_of_most_unknown_voxels_on_the_way(small_scene, tiny_sim):
    """``headings="gain"``: at every point on the way to a goal the camera faces the heading whose
    view crosses most unknown voxels of the agent's voxel map as it is when the move is made (the
    gains nbv-ig's tests check against a brute-force count); the goals keep the model's heading."""
    env = ExplorationEnv(small_scene, tiny_sim)
    start = small_scene.start_poses(1, 0, tiny_sim.agent.n_headings, tiny_sim.agent.move_step)[0]
    policy = NBPPolicy(model=_NearFirst(preset("tiny")[0]), headings="gain")
    asked = []
    original = type(policy).act

    def act(obs, info):
        move, heading = original(policy, obs, info)
        if asked and asked[-1][0] is None:  # gains were asked this step
            asked[-1][0] = heading
        return move, heading

    def reset(context, reset=policy.reset):
        reset(context)
        gains = policy.views.gains

        def spy(positions, weights=None):
            out = gains(positions, weights)
            asked.append([None, positions.copy(), out.copy()])
            return out

        policy.views.gains = spy

    policy.reset, policy.act = reset, act
    traj = np.array(run_episode(env, policy, start, seed=0).trajectory)
    assert len(asked) >= 5 and policy.stats["path_moves"] > policy.stats["decisions"]
    for heading, positions, gains in asked:
        assert positions.shape == (1, 3) and heading == int(np.argmax(gains[0]))
    assert len({h for h, _, _ in asked}) >= 2
    on_the_way = {tuple(np.round(p[0, [0, 2]], 3)) for _, p, _ in asked}
    goals = [i for i, row in enumerate(traj[1:], 1) if tuple(np.round(row[:2], 3)) not in on_the_way]
    assert goals and all(traj[i, 2] == 0 for i in goals)  # _NearFirst: every heading the same, the first wins


def test_a_doorway_the_body_fits_through_stays_open_on_the_planning_map():
    """Observed wall points block the cells within the body radius of them, not whole grown cells:
    a 1 m doorway (0.5 m each side of the move, body radius 0.3 m) stays open at 31 cm cells (one
    grown by a whole cell closed it)."""
    from nbp.policies.nbp.maps import near_points

    extent, size, radius = 40.0, 128, 0.3
    centre = np.array([0.3, 0.1])  # the lattice is not aligned with the window's cells
    ys = np.arange(-6.0, 6.0, 0.05)
    wall = np.stack([np.full_like(ys, 2.25 + centre[0]), ys + centre[1]], axis=1)
    wall = wall[np.abs(wall[:, 1] - centre[1]) > 0.5]  # the doorway: 1 m on the move's line
    blocked = near_points(wall, window_centres(centre, extent, size), radius)
    c = window_centres(centre, extent, size)
    d = np.min(np.linalg.norm(c[..., None, :] - wall[None, None], axis=-1), axis=-1)
    assert np.array_equal(blocked, d < radius)
    lat = window_lattice(centre, 1.5, extent)
    graph = map_graph(lat, ~blocked, extent)
    a, b = lat.node_of(centre + [1.5, 0.0]), lat.node_of(centre + [3.0, 0.0])
    assert graph[a, b] > 0  # through the doorway
    a, b = lat.node_of(centre + [1.5, 1.5]), lat.node_of(centre + [3.0, 1.5])
    assert graph[a, b] == 0  # through the wall
    assert not near_points(np.zeros((0, 2)), c, radius).any()
