"""The Gymnasium env (nbp.sim.gym_env): one scene or a set, one observation space for all, masks, SB3."""

import json

import gymnasium as gym
import numpy as np
import pytest
import trimesh
from gymnasium.utils.env_checker import check_env

import nbp.sim.gym_env as gym_env
from nbp.errors import NbpError, NbpWarning
from nbp.scenes.builtin import rooms_mesh
from nbp.sim.gym_env import GymExplorationEnv, make_env
from tests.test_scenes import box_room


@pytest.fixture()
def two_scenes(tmp_path):
    """A folder of two scene folders of different sizes: the small built-in rooms (12 m x 9 m) and a
    hall of 7.5 m x 6 m with a pillar."""
    root = tmp_path / "two"
    mesh, meta = rooms_mesh("small")
    (root / "rooms").mkdir(parents=True)
    mesh.export(root / "rooms" / "mesh.obj")
    (root / "rooms" / "meta.json").write_text(json.dumps(meta))
    pillar = trimesh.creation.box(extents=[0.6, 3.0, 0.6])
    pillar.apply_translation([5.0, 1.5, 3.0])
    hall = trimesh.util.concatenate([box_room(7.5, 6.0, 3.0), pillar])
    (root / "hall").mkdir()
    hall.export(root / "hall" / "mesh.obj")
    (root / "hall" / "meta.json").write_text(json.dumps({"start": [1.5, 0.0, 1.5]}))
    return root


def test_gymnasium_wrapper(small_scene, tiny_sim):
    env = GymExplorationEnv(small_scene, tiny_sim)
    check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=0)
    assert obs["depth"].shape == (tiny_sim.camera.height, tiny_sim.camera.width)
    assert info["scene"] == "small" and info["scene_index"] == 0
    assert info["new_voxels"] > 0  # the first frame opens voxels of the agent's own reconstruction
    obs, r, term, trunc, info = env.step(env.action_space.sample())
    assert 0 <= info["coverage"] <= 1
    wait = env.inner.pose.heading  # stay facing the same way: the same view again opens nothing
    assert env.step(wait)[4]["new_voxels"] == 0
    # Gymnasium's convention: the seed draws the start; the benchmark's starts are an option
    starts = {(i["start"].x, i["start"].z) for i in (env.reset(seed=s)[1] for s in range(4))}
    assert len(starts) > 1
    assert env.reset(seed=3)[1]["start"] == env.reset(seed=3)[1]["start"]
    start = small_scene.start_poses(2, 5)[1]
    obs, info = env.reset(seed=5, options={"start_index": 1})
    assert (info["start"].x, info["start"].z) == (start.x, start.z) and np.array_equal(obs["pose"][:3], [0, 0, 0])
    with pytest.raises(ValueError, match="not in Discrete"):
        env.step(3.7)  # never truncated to 3
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"start_pose": 0})


def test_gymnasium_make(small_scene_dir):
    env = gym.make(gym_env.ENV_ID, scenes=str(small_scene_dir), preset="tiny", max_steps=3)
    env.reset(seed=0)
    for _ in range(3):
        *_, truncated, info = env.step(0)
    assert truncated and info["step"] == 3
    with pytest.warns(NbpWarning, match="now scenes="):  # the old keyword still works
        old = gym.make(gym_env.ENV_ID, scene=str(small_scene_dir), preset="tiny", max_steps=3)
    assert old.unwrapped.scene_names == ["small"]


def test_gymnasium_make_as_the_readme_does_it(small_scene_dir):
    """A str path without max_steps (the budget then read from the scene's meta), settings as
    --set strings, the depth image rendered, and bad arguments as one-line errors."""
    env = gym.make(gym_env.ENV_ID, scenes=str(small_scene_dir), preset="tiny", render_mode="rgb_array",
                   overrides=["camera.width=32", "camera.height=24", "max_steps=7"])
    assert env.unwrapped.max_steps == 7 and env.observation_space["depth"].shape == (24, 32)
    check_env(env.unwrapped)
    obs, _ = env.reset(seed=0)
    image = env.render()
    assert image.shape == (24, 32, 3) and image.dtype == np.uint8
    assert ((image[:, :, 0] > 0) == (obs["depth"] > 0)).all()  # black exactly where there is no depth
    with pytest.raises(ValueError, match="not in Discrete"):
        env.step(True)
    with pytest.raises(ValueError, match="integer >= 0"):
        env.reset(options={"start_index": 1.7})
    with pytest.raises(ValueError, match="Pose"):
        env.reset(options={"start": (0.0, 0.0, 0.0)})
    for bad, message in ((dict(render_mode="human"), "render_mode"), (dict(max_steps="10"), "max_steps"),
                         (dict(scale="0.5"), "scale"), (dict(overrides="max_steps=3"), "overrides"),
                         (dict(overrides=["camera.widht=3"]), "unknown setting"), (dict(depth="mm"), "depth"),
                         (dict(pose_radius=0), "pose_radius"), (dict(pose_radius=float("nan")), "pose_radius")):
        with pytest.raises(NbpError, match=message):
            gym.make(gym_env.ENV_ID, scenes=str(small_scene_dir), preset="tiny", **bad)
    for bad, message in (({}, "scenes must be a path"), (dict(scenes=[]), "no scenes"),
                         (dict(scenes=[str(small_scene_dir), 3]), "each scene must be"),
                         (dict(scenes=[str(small_scene_dir)] * 2), "given twice"),
                         (dict(scenes=str(small_scene_dir / "nope")), "not found")):
        with pytest.raises(NbpError, match=message):
            gym.make(gym_env.ENV_ID, preset="tiny", **bad)
    plain = make_env(str(small_scene_dir), preset="tiny", max_steps=2)
    plain.reset(seed=0)
    assert plain.render() is None  # no render mode, no picture (Gymnasium's convention)


def test_an_env_mid_episode_pickles_and_the_copy_goes_on_the_same(small_scene, tiny_sim):
    import copy
    import pickle

    env = GymExplorationEnv(small_scene, tiny_sim)
    env.reset(seed=0)
    env.step(9)
    for other in (pickle.loads(pickle.dumps(env)), copy.deepcopy(env)):
        mine, theirs = env.step(17), other.step(17)
        assert np.array_equal(mine[0]["depth"], theirs[0]["depth"]) and mine[1] == theirs[1]
        assert np.array_equal(mine[0]["pose"], theirs[0]["pose"]) and mine[4] == theirs[4]
        env.reset(seed=0)
        env.step(9)


def test_a_folder_of_scenes_draws_one_per_reset_loads_it_once_and_says_which(two_scenes):
    env = make_env(str(two_scenes), preset="tiny", max_steps=5)
    assert env.scene_names == ["hall", "rooms"] and env.loaded == []  # nothing loaded before it is drawn
    drawn = [env.reset(seed=s)[1]["scene"] for s in range(8)]
    assert set(drawn) == {"hall", "rooms"} and env.loaded == ["hall", "rooms"]
    assert drawn == [env.reset(seed=s)[1]["scene"] for s in range(8)]  # the seed draws the scene
    scene = env.scene
    env.reset(seed=drawn.index(scene.name))
    assert env.scene is scene  # kept, not loaded again
    obs, info = env.reset(seed=0, options={"scene": "hall"})
    assert info["scene"] == "hall" and info["scene_index"] == 0 and env.scene.name == "hall"
    assert env.reset(options={"scene": 1})[1]["scene"] == "rooms"
    for bad, message in (("attic", "no scene named 'attic'"), (2, r"0\.\.1"), (True, "name or an index")):
        with pytest.raises(ValueError, match=message):
            env.reset(options={"scene": bad})
    with pytest.raises(ValueError, match="needs 'scene'"):
        env.reset(options={"start": info["start"]})
    assert env.reset(options={"scene": "hall", "start": info["start"]})[1]["start"] == info["start"]
    # a list of paths, a dict naming them, and one scene's own env all give the same observation space
    listed = make_env([str(two_scenes / "rooms"), str(two_scenes / "hall")], preset="tiny", max_steps=5)
    named = make_env({"a": two_scenes / "hall", "b": two_scenes / "rooms"}, preset="tiny", max_steps=5)
    one = make_env(str(two_scenes / "hall"), preset="tiny", max_steps=5)
    assert listed.scene_names == ["rooms", "hall"] and named.scene_names == ["a", "b"]
    assert listed.observation_space == named.observation_space == one.observation_space == env.observation_space
    check_env(env, skip_render_check=True)


def test_names_apart_when_two_scene_folders_share_a_name(tmp_path):
    mesh, meta = rooms_mesh("small")
    for part in ("a", "b"):
        d = tmp_path / part / "test" / "map"
        d.mkdir(parents=True)
        mesh.export(d / "mesh.obj")
    env = make_env([str(tmp_path / "a" / "test" / "map"), str(tmp_path / "b" / "test" / "map")], preset="tiny")
    assert env.scene_names == ["a__test__map", "b__test__map"]
    assert make_env(str(tmp_path), preset="tiny", split="test").scene_names == ["a__test__map", "b__test__map"]


def test_the_pose_is_relative_to_the_start_and_bounded(two_scenes):
    env = make_env(str(two_scenes / "hall"), preset="tiny", max_steps=20)
    obs, info = env.reset(seed=0)
    start, rng, moved = info["start"], np.random.default_rng(0), False
    assert np.array_equal(obs["pose"], np.float32([0, 0, 0, start.yaw]))
    for _ in range(6):
        obs, *_ = env.step(int(rng.choice(np.flatnonzero(env.action_masks()[8:])) + 8))  # a move, not a stay
        world = env.unwrapped.inner.pose
        moved |= (world.x, world.z) != (start.x, start.z)
        assert np.allclose(obs["pose"], [world.x - start.x, 0, world.z - start.z, world.yaw])
        assert env.observation_space["pose"].contains(obs["pose"])
    assert moved
    r = gym_env.POSE_RADIUS
    assert np.array_equal(env.observation_space["pose"].high, np.float32([r, r, r, 2 * np.pi]))
    small = make_env(str(two_scenes), preset="tiny", pose_radius=7.0)  # the hall fits, the rooms do not
    small.reset(options={"scene": "hall"})
    with pytest.raises(NbpError, match=r"scene rooms: its reachable floor spans 11\.\d m, more than pose_radius = 7"):
        small.reset(options={"scene": "rooms"})
    # a short budget keeps the agent near its start: 4 moves of 1.5 m fit in 7 m
    make_env(str(two_scenes), preset="tiny", pose_radius=7.0, max_steps=4).reset(options={"scene": "rooms"})


def test_stay_with_a_heading_turns_on_the_spot(small_scene, tiny_sim):
    env = GymExplorationEnv(small_scene, tiny_sim)
    obs, info = env.reset(seed=0)
    n = tiny_sim.agent.n_headings
    for h in (3, 3, 6):
        before = env.inner.pose
        obs, _, _, _, info = env.step(0 * n + h)
        pose = env.inner.pose
        assert (pose.x, pose.z, pose.heading) == (before.x, before.z, h) and not info["blocked"]
        assert np.isclose(obs["pose"][3], 2 * np.pi * h / n)


def test_action_masks_agree_with_allowed_moves_and_a_masked_move_is_blocked(small_scene, tiny_sim):
    env = GymExplorationEnv(small_scene, tiny_sim.replace(max_steps=60))
    with pytest.raises(RuntimeError, match="reset"):
        env.action_masks()
    obs, _ = env.reset(seed=2)
    rng = np.random.default_rng(0)
    n, seen_refused = tiny_sim.agent.n_headings, False
    for _ in range(40):
        mask = env.action_masks()
        assert mask.shape == (5 * n,) and mask.dtype == bool
        assert np.array_equal(mask.reshape(5, n), np.repeat(obs["allowed_moves"].astype(bool)[:, None], n, axis=1))
        assert np.array_equal(mask.reshape(5, n)[:, 0], env.inner.allowed_moves()) and mask[:n].all()
        refused = np.flatnonzero(~mask)
        if len(refused) and not seen_refused:  # a masked action is one the simulator refuses
            copy = GymExplorationEnv(small_scene, tiny_sim.replace(max_steps=60))
            copy.reset(options={"start": env.inner.pose})
            assert copy.step(int(refused[0]))[4]["blocked"]
            seen_refused = True
        obs, _, _, _, info = env.step(int(rng.choice(np.flatnonzero(mask))))
        assert not info["blocked"]
    assert seen_refused


def test_normalized_depth_is_the_channel_first_image_in_0_1_with_no_depth_1(small_scene, tiny_sim):
    metres = GymExplorationEnv(small_scene, tiny_sim.replace(camera=tiny_sim.camera.__class__(
        width=64, height=36, vfov_deg=60.0, max_range=4.0)))  # a short range: some pixels see nothing
    unit = GymExplorationEnv(small_scene, metres.config, depth="normalized")
    h, w = 36, 64
    assert unit.observation_space["depth"] == gym.spaces.Box(0.0, 1.0, (1, h, w), np.float32)
    check_env(unit, skip_render_check=True)
    a, _ = metres.reset(seed=1)
    b, _ = unit.reset(seed=1)
    none = a["depth"] == 0
    assert none.any() and (~none).any() and b["depth"].shape == (1, h, w) and b["depth"].dtype == np.float32
    assert (b["depth"][0][none] == 1).all()
    assert np.allclose(b["depth"][0][~none], a["depth"][~none] / 4.0)
    assert np.array_equal(a["pose"], b["pose"])


def test_a_vector_env_over_two_scenes_of_different_sizes_is_deterministic(two_scenes):
    def run():
        fns = [lambda name=name: make_env(str(two_scenes / name), preset="tiny", max_steps=6, depth="normalized")
               for name in ("rooms", "hall")]
        vec = gym.vector.SyncVectorEnv(fns)
        obs, info = vec.reset(seed=7)
        assert list(info["scene"]) == ["rooms", "hall"]
        rng, frames = np.random.default_rng(7), [obs]
        for _ in range(8):  # past the budget: the sub-envs reset themselves
            masks = np.stack(vec.call("action_masks"))
            obs, reward, term, trunc, info = vec.step(np.array([rng.choice(np.flatnonzero(m)) for m in masks]))
            frames.append(obs)
            assert vec.observation_space.contains(obs)
        vec.close()
        return frames

    a, b = run(), run()
    assert all(np.array_equal(x[k], y[k]) for x, y in zip(a, b) for k in x)
    # one env over both scenes, several copies in a vector env with their own seeds
    vec = gym.vector.SyncVectorEnv([lambda: make_env(str(two_scenes), preset="tiny", max_steps=3)] * 2)
    _, info = vec.reset(seed=[0, 1])
    vec.step(np.zeros(2, dtype=np.int64))
    assert set(info["scene"]) <= {"rooms", "hall"}


@pytest.mark.slow
def test_sb3_ppo_learns_on_two_scenes_with_the_cnn(two_scenes):
    sb3 = pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.torch_layers import NatureCNN
    from stable_baselines3.common.vec_env import DummyVecEnv

    vec = DummyVecEnv([lambda name=name: make_env(str(two_scenes / name), preset="tiny", max_steps=16,
                                                  depth="normalized") for name in ("rooms", "hall")])
    model = sb3.PPO("MultiInputPolicy", vec, n_steps=32, batch_size=64, n_epochs=1, seed=0, device="cpu",
                    policy_kwargs=dict(normalize_images=False))  # the image is scaled already: SB3's CNN takes it
    assert isinstance(model.policy.features_extractor.extractors["depth"], NatureCNN)
    model.learn(total_timesteps=128)  # two rollouts of 32 steps in each env, across episode ends
    assert model.num_timesteps == 128


@pytest.mark.slow
def test_maskable_ppo_takes_the_masks(two_scenes):
    pytest.importorskip("sb3_contrib")
    from sb3_contrib import MaskablePPO

    env = make_env(str(two_scenes), preset="tiny", max_steps=16, depth="normalized")
    model = MaskablePPO("MultiInputPolicy", env, n_steps=32, batch_size=32, n_epochs=1, seed=0, device="cpu",
                        policy_kwargs=dict(normalize_images=False))
    model.learn(total_timesteps=32)
    obs, _ = env.reset(seed=0)
    for _ in range(10):
        action, _ = model.predict(obs, action_masks=env.action_masks())
        obs, _, _, _, info = env.step(int(action))
        assert not info["blocked"]
