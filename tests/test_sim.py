import math

import numpy as np
import pytest

from nbp.config import CameraConfig, parse_overrides, sim_preset
from nbp.errors import NbpError
from nbp.pose import Pose, camera_to_world
from nbp.render.camera import backproject, backproject_fast, intrinsics, pixel_rays
from nbp.sim.env import ExplorationEnv
from nbp.render.raycast import RayCaster, available_backends
from tests.test_scenes import box_room


def test_presets_and_overrides():
    cfg = sim_preset("aimdoom")
    assert (cfg.camera.width, cfg.camera.height, cfg.camera.vfov_deg) == (456, 256, 60.0)
    assert cfg.agent.camera_height == 1.65 and cfg.agent.move_step == 1.5 and cfg.agent.n_headings == 8
    mp3d = sim_preset("mp3d")
    assert mp3d.camera.hfov_deg == 90 and mp3d.coverage.epsilon == 0.05
    cfg2 = parse_overrides(cfg, ["camera.width=128", "max_steps=7"])
    assert cfg2.camera.width == 128 and cfg2.max_steps == 7
    with pytest.raises(NbpError, match="unknown setting"):
        parse_overrides(cfg, ["camera.nope=1"])
    with pytest.raises(NbpError, match="unknown simulator preset"):
        sim_preset("nope")
    with pytest.raises(NbpError, match="max_steps"):
        cfg.replace(max_steps=0)


def test_intrinsics_match_field_of_view():
    cam = CameraConfig(width=456, height=256, vfov_deg=60.0)
    k = intrinsics(cam)
    assert 2 * math.degrees(math.atan(128 / k[1, 1])) == pytest.approx(60.0)
    cam = CameraConfig(width=256, height=256, vfov_deg=None, hfov_deg=90.0)
    assert intrinsics(cam)[0, 0] == pytest.approx(128.0)


@pytest.mark.parametrize("backend", available_backends())
def test_camera_sees_a_known_wall_at_its_distance(backend):
    room = box_room(w=6.0, d=4.0)
    rc = RayCaster(room.vertices, room.faces, backend=backend)
    cam = CameraConfig(width=64, height=36, vfov_deg=60.0)
    # At x = 1 looking +X (heading 0): the wall x = 6 is 5 m away in z-depth at every pixel that hits it.
    depth = rc.render(camera_to_world(np.array([1.0, 1.65, 2.0]), 0.0), cam)
    assert depth.shape == (36, 64) and depth.dtype == np.float32
    centre = depth[12:24, 26:38]
    assert np.allclose(centre, 5.0, atol=1e-3)
    # Heading 2 of 8 (90 deg) looks +Z: the wall z = 4 is 2 m away.
    depth = rc.render(camera_to_world(np.array([1.0, 1.65, 2.0]), math.pi / 2), cam)
    assert depth[18, 32] == pytest.approx(2.0, abs=1e-3)
    # Image row 0 is the top: looking level, the top rows see the ceiling (y = 3), bottom rows the floor.
    pts = backproject(depth, cam, camera_to_world(np.array([1.0, 1.65, 2.0]), math.pi / 2))
    assert pts[:, 1].max() <= 3.0 + 1e-3 and pts[:, 1].min() >= -1e-3
    rows = np.arange(36)[:, None].repeat(64, axis=1)
    world_y = backproject(np.where(rows < 18, depth, np.nan), cam, camera_to_world(np.array([1.0, 1.65, 2.0]),
                                                                                     math.pi / 2))[:, 1]
    assert np.all(world_y >= 1.65 - 1e-3)  # the upper half of the image looks upwards


def test_rays_that_miss_are_nan_and_inf():
    room = box_room()
    rc = RayCaster(room.vertices, room.faces)
    cam = CameraConfig(width=16, height=8, vfov_deg=60.0)
    depth = rc.render(camera_to_world(np.array([-10.0, 1.65, 2.0]), math.pi), cam)  # outside, looking away
    assert np.all(np.isnan(depth))
    t, face = rc.intersect(np.array([[-10.0, 1.0, 2.0]]), np.array([[-1.0, 0.0, 0.0]]))
    assert np.isinf(t[0]) and face[0] == -1


@pytest.mark.skipif(len(available_backends()) < 2, reason="needs both backends")
def test_backends_agree():
    room = box_room()
    cam = CameraConfig(width=48, height=27, vfov_deg=60.0)
    m = camera_to_world(np.array([2.0, 1.65, 1.5]), 0.7)
    a = RayCaster(room.vertices, room.faces, "mitsuba").render(m, cam)
    b = RayCaster(room.vertices, room.faces, "embree").render(m, cam)
    assert np.nanmax(np.abs(a - b)) < 1e-3


def test_fast_backprojection_matches_reference():
    cam = CameraConfig(width=20, height=10, vfov_deg=60.0)
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 5, (10, 20)).astype(np.float32)
    depth[rng.random((10, 20)) < 0.2] = np.nan
    m = camera_to_world(np.array([1.0, 2.0, 3.0]), 1.1)
    ref = backproject(depth, cam, m, stride=3)
    fast = backproject_fast(depth.ravel(), pixel_rays(cam).astype(np.float32), m, 3)
    assert np.allclose(ref, fast, atol=1e-4)


def test_env_reset_step_and_coverage(small_scene, tiny_sim):
    env = ExplorationEnv(small_scene, tiny_sim)
    obs, info = env.reset(seed=0)
    assert len(obs["frames"]) == 1 and info["step"] == 0
    assert 0 < info["coverage"] < 1 and info["allowed_moves"][0]
    move = int(np.flatnonzero(info["allowed_moves"][1:])[0]) + 1
    obs, reward, terminated, truncated, info = env.step((move, 3))
    assert len(obs["frames"]) == 1 + tiny_sim.agent.interp_frames
    assert not info["blocked"] and obs["pose"].heading == 3
    assert reward >= 0 and info["coverage"] == pytest.approx(env.coverage_curve[-1])
    step = tiny_sim.agent.move_step
    start = env.trajectory[0]
    assert math.hypot(obs["pose"].x - start.x, obs["pose"].z - start.z) == pytest.approx(step)
    # Newly covered ids are reported once each and add up to the coverage.
    ids = np.concatenate(info["frame_newly_covered"])
    assert len(np.unique(ids)) == len(ids)


def test_coverage_is_that_of_the_kept_reconstruction(small_scene, tiny_sim):
    from nbp.mapping.coverage import brute_force_covered

    env = ExplorationEnv(small_scene, tiny_sim)
    _, info = env.reset(seed=1)
    for _ in range(4):
        move = int(np.flatnonzero(info["allowed_moves"])[-1])
        _, _, _, _, info = env.step((move, (env.pose.heading + 3) % 8))
    ref = brute_force_covered(small_scene.gt_points, env.reconstruction.points, tiny_sim.coverage.epsilon)
    assert np.array_equal(env.coverage.covered, ref) and ref.any()


@pytest.mark.parametrize("backend", available_backends())
def test_face_ids_name_the_triangle_hit(small_scene, tiny_sim, backend):
    sim = tiny_sim.replace(face_ids=True, backend=backend)
    env = ExplorationEnv(small_scene, sim)
    obs, _ = env.reset(seed=0)
    f = obs["frames"][0]
    assert f.face_ids.shape == f.depth.shape and f.face_ids.dtype == np.int32
    hit = np.isfinite(f.depth)
    assert np.array_equal(f.face_ids >= 0, hit)
    # Every hit point lies on the plane of the triangle named for its pixel.
    ids = f.face_ids.reshape(-1)[::sim.coverage.pixel_stride]
    ids = ids[ids >= 0]
    tri = small_scene.mesh.vertices[small_scene.mesh.faces[ids]]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    dist = np.abs(np.einsum("ij,ij->i", f.points - tri[:, 0], normal))
    assert dist.max() < 1e-3
    assert ExplorationEnv(small_scene, tiny_sim).reset(seed=0)[0]["frames"][0].face_ids is None


def test_blocked_move_is_refused(small_scene, tiny_sim):
    env = ExplorationEnv(small_scene, tiny_sim)
    # 0.5 m from the west wall: moving -X by 1.5 m would cross it.
    start = Pose(0.6, small_scene.camera_y, 1.5, 0)
    env.reset(start=start)
    assert not env.allowed_moves()[2]
    obs, _, _, _, info = env.step((2, 4))
    assert info["blocked"]
    assert (obs["pose"].x, obs["pose"].z) == (start.x, start.z) and obs["pose"].heading == 4


def test_episode_is_deterministic_and_truncates(small_scene, tiny_sim):
    from nbp.policies.random_walk import RandomPolicy
    from nbp.eval.episode import run_episode

    env = ExplorationEnv(small_scene, tiny_sim)
    start = small_scene.start_poses(1, seed=1)[0]
    a = run_episode(env, RandomPolicy(), start, seed=5)
    b = run_episode(env, RandomPolicy(), start, seed=5)
    assert a.coverage_curve == b.coverage_curve and a.trajectory == b.trajectory
    assert len(a.coverage_curve) == tiny_sim.max_steps + 1
    assert all(x <= y + 1e-12 for x, y in zip(a.coverage_curve, a.coverage_curve[1:]))
    with pytest.raises(RuntimeError, match="episode is over"):
        env.step((0, 0))


def test_a_scene_loaded_for_another_agent_is_refused(small_scene, tiny_sim):
    import dataclasses

    with pytest.raises(NbpError, match=r"camera_height 1.65 \(config: 1\)"):
        ExplorationEnv(small_scene, tiny_sim.replace(agent=dataclasses.replace(tiny_sim.agent, camera_height=1.0)))
    ExplorationEnv(small_scene, tiny_sim.replace(agent=dataclasses.replace(tiny_sim.agent, move_step=1.0)))


@pytest.mark.parametrize("action", [3.0, (1.9, 2.2), (1, 2, 3), True, "3"])
def test_bad_actions_are_refused_not_truncated(small_scene, tiny_sim, action):
    env = ExplorationEnv(small_scene, tiny_sim)
    env.reset(seed=0)
    with pytest.raises(ValueError):
        env.step(action)


def test_integer_actions_of_any_kind(small_scene, tiny_sim):
    env = ExplorationEnv(small_scene, tiny_sim)
    assert env.decode_action(np.array(3)) == env.decode_action(np.int64(3)) == env.decode_action(3) == (0, 3)
    assert env.decode_action(np.array([1, 2])) == env.decode_action((np.int32(1), 2)) == (1, 2)
