"""The planner for frames from outside the simulator (nbp.planner)."""

import numpy as np
import pytest

from nbp.errors import NbpError
from nbp.eval.episode import run_episode
from nbp.planner import Planner
from nbp.policies.registry import make_policy
from nbp.pose import Pose, Z_UP_TO_Y_UP, camera_to_world, from_z_up, pose_from_z_up, pose_to_z_up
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


@pytest.mark.parametrize("name", ["fbe", "random", "nbp", "nbp-rate-gain-headings",
                                  "nbp-rate-gain-headings-frontier"])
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
    the policy keeps them blocked, and the agent still explores the scene (with the shipped model's
    chosen policy: its value-map headings carry no information, docs/nbp.md)."""
    sim = tiny_sim.replace(max_steps=40)
    env = ExplorationEnv(small_scene, sim)
    start = small_scene.start_poses(1, 0, sim.agent.n_headings, sim.agent.move_step)[0]
    planner = Planner("nbp-rate-random-headings", sim)
    trajectory = _drive(env, planner, start, give_allowed=False)
    refused = sum(np.allclose(a[:2], b[:2]) for a, b in zip(trajectory, trajectory[1:]))
    assert refused >= 1 and len(planner.policy.known.blocked) >= refused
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
    m = camera_to_world(start.position, start.yaw)
    a = Planner("fbe", tiny_sim)
    a.reset(start)
    a.observe(depth, m)
    depth[:4] = np.nan
    b = Planner("fbe", tiny_sim)
    b.reset(start)
    b.observe(depth[:, :, None].astype(np.float64), m)  # (H, W, 1) float64 is the same image
    assert len(a.reconstruction) == len(b.reconstruction) > 0
    assert np.array_equal(a.reconstruction.points, b.reconstruction.points)


def test_a_z_up_robot_converted_with_the_helpers_makes_the_same_episode(small_scene, tiny_sim):
    """The robot speaks ROS (Z up, yaw counter-clockwise about +Z): its frames, start and targets go
    through nbp.pose's conversions, and the episode is the Y-up one."""
    sim = tiny_sim.replace(max_steps=15)
    env = ExplorationEnv(small_scene, sim)
    start = small_scene.start_poses(1, 0, sim.agent.n_headings, sim.agent.move_step)[0]
    reference = run_episode(env, make_policy("fbe"), start, seed=0).trajectory
    to_z = np.eye(4)
    to_z[:3, :3] = Z_UP_TO_Y_UP.T  # Y-up -> Z-up: what the robot's own localisation reports
    obs, info = env.reset(start=start)
    x, y, z, yaw = pose_to_z_up(env.pose)
    planner = Planner("fbe", sim)
    planner.reset(pose_from_z_up(x, y, z, yaw))
    for _ in range(sim.max_steps):
        for f in obs["frames"]:
            planner.observe(points=from_z_up(f.points @ Z_UP_TO_Y_UP), cam_to_world=from_z_up(to_z @ f.cam_to_world))
        tx, ty, tz, tyaw = pose_to_z_up(planner.next_pose())
        target = pose_from_z_up(tx, ty, tz, tyaw)  # the robot drives there, in its world
        obs, _, _, _, info = env.step((move_between(env.pose.xz, target.xz, sim.agent.move_step), target.heading))
        if info["blocked"]:
            planner.report(reached=False)
    assert [[p.x, p.z, p.heading] for p in env.trajectory] == reference


def test_frames_in_the_wrong_convention_are_refused(tiny_sim):
    cam = tiny_sim.camera
    start = Pose(5.0, 1.65, -3.0, 2)  # world-to-camera is caught by where it puts the camera: not near the origin
    good = camera_to_world(start.position, start.yaw)
    depth = np.full((cam.height, cam.width), 2.0, np.float32)
    p = Planner("fbe", tiny_sim)
    p.reset(start)
    p.observe(depth, good)
    opengl = good.copy()
    opengl[:3, 1:3] *= -1  # y up, z backwards
    zup = np.eye(4)
    zup[:3, :3] = Z_UP_TO_Y_UP.T
    mm = good.copy()
    mm[:3, 3] *= 1000
    scaled = good.copy()
    scaled[:3, :3] *= 2
    for bad, match in ((opengl, "OpenGL"), (zup @ good, "Z-up"), (np.linalg.inv(good), "world-to-camera"),
                       (mm, "millimetres"), (scaled, "rigid")):
        with pytest.raises(NbpError, match=match):
            p.observe(depth, bad)
    with pytest.raises(NbpError, match="millimetres"):
        p.observe((depth * 1000).astype(np.uint16), good)
    with pytest.raises(NbpError, match="transposed"):
        p.observe(np.ascontiguousarray(depth.T), good)
    assert len(p.policy.grid.state) and p.steps == 0


def test_bad_use_is_one_line_errors(tiny_sim):
    from nbp.config import CameraConfig
    from nbp.policies.fbe import FrontierPolicy

    with pytest.raises(NbpError, match="oracle"):
        Planner("nbp-oracle-obstacles", tiny_sim)
    with pytest.raises(NbpError, match="unknown policy"):
        Planner("nope", tiny_sim)
    with pytest.raises(NbpError, match="SimConfig"):
        Planner("fbe", CameraConfig())
    with pytest.raises(NbpError, match="policy name or a Policy"):
        Planner(FrontierPolicy, tiny_sim)
    with pytest.raises(NbpError, match="seed"):
        Planner("fbe", tiny_sim, seed="x")
    with pytest.raises(NbpError, match="with a policy name"):
        Planner(FrontierPolicy(), tiny_sim, goal_radius=2.0)
    p = Planner("fbe", tiny_sim)
    with pytest.raises(NbpError, match="reset"):
        p.next_pose()
    with pytest.raises(NbpError, match="reset"):
        p.observe(np.zeros((2, 2)), np.eye(4))
    with pytest.raises(NbpError, match="Pose"):
        p.reset((0.0, 1.0, 0.0, 0))
    with pytest.raises(NbpError, match="not an angle"):
        p.reset(Pose(0.0, 1.0, 0.0, 1.57))
    with pytest.raises(NbpError, match="4 headings"):
        p.reset(Pose(0.0, 1.0, 0.0, 1, n_headings=4))
    with pytest.raises(NbpError, match="finite"):
        p.reset(Pose(float("nan"), 1.0, 0.0, 0))
    start = Pose(0.0, 1.0, 0.0, 0)
    p.reset(start)
    m = camera_to_world(start.position, start.yaw)
    shape = (tiny_sim.camera.height, tiny_sim.camera.width)
    with pytest.raises(NbpError, match="rows, columns"):
        p.observe(np.zeros((5, 7), np.float32), m)
    with pytest.raises(NbpError, match="4, 4"):
        p.observe(np.zeros(shape, np.float32), np.eye(3))
    with pytest.raises(NbpError, match="either"):
        p.observe(cam_to_world=m)
    with pytest.raises(NbpError, match=r"\(M, 3\)"):
        p.observe(points=np.zeros((4, 2)), cam_to_world=m)
    with pytest.raises(NbpError, match="numeric"):
        p.observe("depth.png", m)
    with pytest.raises(NbpError, match="report"):
        p.report(reached=False)
    with pytest.raises(NbpError, match="observe"):
        p.next_pose()
    p.observe(np.full(shape, 2.0, np.float32), m)
    with pytest.raises(NbpError, match="5 booleans"):
        p.next_pose(np.ones(4, bool))
    allowed = np.array([False, True, True, True, True])
    p.next_pose(allowed)
    assert not allowed[0]  # the caller's array is left alone
    with pytest.raises(NbpError, match="True or False"):
        p.report("no")


def test_policy_options_reach_the_policy_and_mismatches_are_refused(tiny_sim):
    from nbp.config import AgentConfig

    assert Planner("fbe", tiny_sim, goal_radius=2.0).policy.cfg.goal_radius == 2.0
    assert Planner("nbp", tiny_sim, rate_offset=3).policy.nbp.rate_offset == 3.0
    with pytest.raises(NbpError, match="no option bananas"):
        Planner("fbe", tiny_sim, bananas=1)
    four = tiny_sim.replace(agent=AgentConfig(n_headings=4))
    with pytest.raises(NbpError, match="8 headings, the agent has 4"):
        Planner("nbp", four)
    from nbp.eval.benchmark import check_run

    check_run(["fbe", "nbp"], 1, sim=tiny_sim)
    with pytest.raises(NbpError, match="8 headings, the agent has 4"):  # a benchmark: before any episode
        check_run(["fbe", "nbp"], 1, sim=four)
    with pytest.raises(NbpError, match="below the floor"):
        AgentConfig(camera_height=0.5, body_below=0.6)


@pytest.mark.parametrize("clear", [True, False])
def test_fbe_clears_the_rays_that_saw_nothing_within_range(tiny_sim, clear):
    """A camera looking into a void (all depth missing, range 5 m): FBE's map is free along the
    rays up to 5 m, and nowhere beyond, unless that is turned off."""
    from dataclasses import replace

    from nbp.mapping.occupancy import FREE, OCCUPIED

    sim = tiny_sim.replace(camera=replace(tiny_sim.camera, max_range=5.0))
    start = Pose(0.0, 1.65, 0.0, 0)
    p = Planner("fbe", sim, clear_no_return=clear)
    p.reset(start)
    from nbp.errors import NbpWarning

    with pytest.warns(NbpWarning, match="open space"):
        p.observe(np.full((sim.camera.height, sim.camera.width), np.nan, np.float32),
                  camera_to_world(start.position, 0.0))
    p.next_pose()
    grid = p.policy.grid
    iz, ix = np.nonzero(grid.state == FREE)
    x, z = grid.frame.x0 + (ix + 0.5) * grid.frame.cell, grid.frame.z0 + (iz + 0.5) * grid.frame.cell
    assert not np.any(grid.state == OCCUPIED)
    if clear:
        assert x.max() > 4.5 and np.hypot(x, z).max() < 5.0 / np.cos(np.radians(60)) and x.min() > -0.5
    else:
        assert np.hypot(x, z).max() < 0.5  # only the agent's own cell


def test_points_take_the_sensor_position_whatever_its_axes(tiny_sim):
    start = Pose(0.0, 1.65, 0.0, 0)
    lidar = np.eye(4)  # x forward, y left, z up: not a camera's axes, and not needed for points
    lidar[:3, :3] = [[0, 0, 1], [1, 0, 0], [0, 1, 0]]
    lidar[:3, 3] = start.position
    p = Planner("fbe", tiny_sim)
    p.reset(start)
    p.observe(points=np.array([[3.0, 1.5, 0.0], [0.0, 1.5, 2.0]]), cam_to_world=lidar)
    assert len(p.reconstruction) == 2
    with pytest.raises(NbpError, match="OpenGL"):
        p.observe(np.full((tiny_sim.camera.height, tiny_sim.camera.width), 2.0, np.float32), lidar)


@pytest.mark.parametrize("name", ["fbe", "nbp-rate-random-headings"])  # the shipped model's chosen policy
def test_planned_path_starts_at_the_target_and_is_followed(small_scene, tiny_sim, name):
    sim = tiny_sim.replace(max_steps=60)
    env = ExplorationEnv(small_scene, sim)
    start = small_scene.start_poses(1, 0, sim.agent.n_headings, sim.agent.move_step)[0]
    planner = Planner(name, sim)
    assert planner.planned_path.shape == (0, 2)
    obs, info = env.reset(start=start)
    planner.reset(env.pose)
    followed = chances = planned = 0
    previous = np.zeros((0, 2))
    for _ in range(sim.max_steps - 1):
        for f in obs["frames"]:
            planner.observe(f.depth, f.cam_to_world)
        target = planner.next_pose(info["allowed_moves"])
        path = planner.planned_path
        if len(previous) > 1:
            chances += 1
            followed += bool(np.allclose(previous[1], target.xz))
        if len(path):
            planned += 1
            assert np.allclose(path[0], target.xz)
            steps = np.abs(np.diff(path, axis=0)).sum(axis=1)
            assert np.allclose(steps, sim.agent.move_step)  # lattice neighbours, one move apart
        previous = path
        obs, _, _, _, info = env.step((move_between(env.pose.xz, target.xz, sim.agent.move_step), target.heading))
    assert planned >= 10 and chances >= 5
    assert followed >= 0.8 * chances  # the path is a plan: the next targets are its next points


def test_fbe_is_done_once_the_scene_is_explored_and_stays_put(small_scene, tiny_sim):
    sim = tiny_sim.replace(max_steps=80)
    env = ExplorationEnv(small_scene, sim)
    start = small_scene.start_poses(1, 0, sim.agent.n_headings, sim.agent.move_step)[0]
    planner = Planner("fbe", sim)
    obs, info = env.reset(start=start)
    planner.reset(env.pose)
    done_poses = []
    for _ in range(sim.max_steps - 1):
        for f in obs["frames"]:
            planner.observe(f.depth, f.cam_to_world)
        assert not planner.done or len(planner.planned_path) == 0
        target = planner.next_pose(info["allowed_moves"])
        if planner.done:
            done_poses.append(target)
        obs, _, _, _, info = env.step((move_between(env.pose.xz, target.xz, sim.agent.move_step), target.heading))
    assert done_poses, "FBE never ran out of frontiers in the small closed scene"
    assert env.coverage.fraction > 0.95
    assert len(set(done_poses)) == 1  # done: it stays where it is, facing one way
    assert not Planner("nbp", sim).done


def test_frames_are_checked_against_the_reset_pose_from_the_first_moves(tiny_sim):
    """A world-to-camera matrix a move away from the origin puts the camera where the agent is not;
    a frame looking another way than the agent turns is refused too."""
    cam = tiny_sim.camera
    depth = np.full((cam.height, cam.width), 2.0, np.float32)
    start = Pose(0.0, 1.65, 0.0, 0)
    p = Planner("fbe", tiny_sim)
    p.reset(start)
    p.observe(depth, camera_to_world(start.position, start.yaw))
    target = p.next_pose(np.array([True, True, False, False, False]))  # only +X: a move of 1.5 m
    assert target.x == pytest.approx(tiny_sim.agent.move_step)
    good = camera_to_world(target.position, target.yaw)
    with pytest.raises(NbpError, match="world-to-camera"):
        p.observe(depth, np.linalg.inv(good))
    p.observe(depth, good)
    # at the origin a level camera's matrix is its own inverse (harmless); a yaw counted the other
    # way round (a Z-up robot's yaw taken as is) looks where the agent does not
    turned = Pose(0.0, 1.65, 0.0, 1)
    assert np.allclose(np.linalg.inv(camera_to_world(turned.position, turned.yaw)),
                       camera_to_world(turned.position, turned.yaw))
    q = Planner("fbe", tiny_sim)
    q.reset(turned)
    with pytest.raises(NbpError, match="looks along yaw -45 deg"):
        q.observe(depth, camera_to_world(turned.position, -turned.yaw))


def test_a_frame_without_depth_in_range_warns(tiny_sim):
    from nbp.errors import NbpWarning

    cam = tiny_sim.camera
    start = Pose(0.0, 1.65, 0.0, 0)
    p = Planner("fbe", tiny_sim)
    p.reset(start)
    with pytest.warns(NbpWarning, match="no pixel of the depth image within camera.max_range"):
        p.observe(np.full((cam.height, cam.width), 2500.0, np.float32), camera_to_world(start.position, start.yaw))
    with pytest.warns(NbpWarning, match="no finite point"):
        p.observe(points=np.full((3, 3), np.nan), cam_to_world=camera_to_world(start.position, start.yaw))


def test_allowed_moves_of_a_z_up_robot_convert():
    from nbp.pose import allowed_moves_from_z_up

    # the Z-up robot can go +y (north) only; north is -Z in the Y-up world (Z_UP_TO_Y_UP)
    converted = allowed_moves_from_z_up([True, False, False, True, False])
    assert converted.tolist() == [True, False, False, False, True]
    north = np.array([0.0, 1.0, 0.0]) @ Z_UP_TO_Y_UP.T
    from nbp.sim.motion import MOVES
    assert np.allclose(MOVES[4], north[[0, 2]])
    with pytest.raises(ValueError, match="5 booleans"):
        allowed_moves_from_z_up([True, False])


def test_the_planner_docs_name_every_policy_it_takes():
    """The lists of ground-truth-free policies in the planner's docstring and docs/usage.md are
    written by hand: a new built-in policy must reach both."""
    from pathlib import Path

    import nbp.planner
    from nbp.policies.registry import POLICIES

    usage = (Path(__file__).parents[1] / "docs" / "usage.md").read_text()
    section = usage[usage.index("## On your own robot or simulator"):]
    section = section[:section.index("```")]
    for name in (n for n in POLICIES if "oracle" not in n):
        assert f"`{name}`" in section, f"docs/usage.md's planner section does not name {name}"
        if name not in ("macarons", "scone"):  # the docstring lists those that run with the shipped checkpoints
            assert f"``{name}``" in nbp.planner.__doc__, f"nbp.planner's docstring does not name {name}"
