"""The planner for frames from outside the simulator (nbp.planner)."""

import numpy as np
import pytest

from nbp.errors import NbpError
from nbp.eval.episode import run_episode
from nbp.planner import Planner
from nbp.policies.registry import make_policy
from nbp.pose import Pose
from nbp.sim.env import ExplorationEnv
from nbp.sim.motion import move_between


def _drive(env, planner, start, use_points=False, give_allowed=True):
    """Run the planner for a whole budget with the simulator as "the robot": only the frames'
    depth images (or points) and matrices, and whether each move was made, reach the planner."""
    obs, info = env.reset(start=start)
    planner.reset(env.pose)  # the start at the scene's camera height
    truncated = False
    while True:
        for f in obs["frames"]:
            if use_points:
                planner.observe(points=f.points, cam_to_world=f.cam_to_world)
            else:
                planner.observe(f.depth, f.cam_to_world)
        if truncated:
            break
        target = planner.next_pose(info["allowed_moves"] if give_allowed else None)
        move = move_between(env.pose.xz, target.xz, env.config.agent.move_step)
        obs, _, _, truncated, info = env.step((move, target.heading))
        if info["blocked"]:
            planner.report(reached=False)
    return [[p.x, p.z, p.heading] for p in env.trajectory]


@pytest.mark.parametrize("name", ["fbe", "random", "nbp"])
def test_planner_fed_the_simulators_frames_makes_the_episodes_decisions(small_scene, tiny_sim, name):
    sim = tiny_sim.replace(max_steps=25)
    env = ExplorationEnv(small_scene, sim)
    start = small_scene.start_poses(1, 0, sim.agent.n_headings, sim.agent.move_step)[0]
    reference = run_episode(env, make_policy(name), start, seed=3).trajectory
    planner = Planner(name, sim, seed=3)
    assert _drive(env, planner, start) == reference
    assert len(planner.reconstruction) == len(env.reconstruction)
    assert planner.steps == sim.max_steps - 1  # the last move's result is never asked for


def test_planner_takes_world_points_instead_of_depth(small_scene, tiny_sim):
    sim = tiny_sim.replace(max_steps=20)
    env = ExplorationEnv(small_scene, sim)
    start = small_scene.start_poses(1, 0, sim.agent.n_headings, sim.agent.move_step)[0]
    reference = run_episode(env, make_policy("fbe"), start, seed=0).trajectory
    assert _drive(env, Planner("fbe", sim), start, use_points=True) == reference


def test_refused_moves_without_a_bump_sensor_are_learnt_from_reports(small_scene, tiny_sim):
    """No allowed_moves given: NBP asks for some moves into walls, the robot reports them refused,
    the policy keeps them blocked, and the agent still explores the scene."""
    sim = tiny_sim.replace(max_steps=40)
    env = ExplorationEnv(small_scene, sim)
    start = small_scene.start_poses(1, 0, sim.agent.n_headings, sim.agent.move_step)[0]
    planner = Planner("nbp", sim)
    trajectory = _drive(env, planner, start, give_allowed=False)
    refused = sum(np.allclose(a[:2], b[:2]) for a, b in zip(trajectory, trajectory[1:]))
    assert refused >= 1 and len(planner.policy.blocked) >= refused
    assert len({(round(x, 2), round(z, 2)) for x, z, _ in trajectory}) >= 10
    assert env.coverage.fraction > 0.5


def test_depth_without_a_reading_is_nan_zero_or_negative(tiny_sim):
    cam = tiny_sim.camera
    start = Pose(0.0, 1.0, 0.0, 0)
    depth = np.full((cam.height, cam.width), 2.0, np.float32)
    depth[0] = 0.0
    depth[1] = -1.0
    depth[2] = np.inf
    depth[3] = cam.max_range * 2
    m = np.eye(4)
    a = Planner("fbe", tiny_sim)
    a.reset(start)
    a.observe(depth, m)
    depth[:4] = np.nan
    b = Planner("fbe", tiny_sim)
    b.reset(start)
    b.observe(depth, m)
    assert len(a.reconstruction) == len(b.reconstruction) > 0
    assert np.array_equal(a.reconstruction.points, b.reconstruction.points)


def test_bad_use_is_one_line_errors(tiny_sim):
    with pytest.raises(NbpError, match="oracle"):
        Planner("nbp-oracle-obstacles", tiny_sim)
    with pytest.raises(NbpError, match="unknown policy"):
        Planner("nope", tiny_sim)
    p = Planner("fbe", tiny_sim)
    with pytest.raises(NbpError, match="reset"):
        p.next_pose()
    with pytest.raises(NbpError, match="reset"):
        p.observe(np.zeros((2, 2)), np.eye(4))
    p.reset(Pose(0.0, 1.0, 0.0, 0))
    with pytest.raises(NbpError, match="W x H"):
        p.observe(np.zeros((5, 7), np.float32), np.eye(4))
    with pytest.raises(NbpError, match="4, 4"):
        p.observe(np.zeros((tiny_sim.camera.height, tiny_sim.camera.width)), np.eye(3))
    with pytest.raises(NbpError, match="either"):
        p.observe(cam_to_world=np.eye(4))
    with pytest.raises(NbpError, match=r"\(M, 3\)"):
        p.observe(points=np.zeros((4, 2)), cam_to_world=np.eye(4))
    with pytest.raises(NbpError, match="report"):
        p.report(reached=False)
    with pytest.raises(NbpError, match="5 booleans"):
        p.next_pose(np.ones(4, bool))
    with pytest.raises(NbpError, match="non-finite"):
        p.reset(Pose(float("nan"), 1.0, 0.0, 0))
