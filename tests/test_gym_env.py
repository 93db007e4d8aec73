"""The Gymnasium wrapper (nbp.sim.gym_env), moved out of test_sim.py."""

import numpy as np
import pytest

from nbp.errors import NbpError


def test_gymnasium_wrapper(small_scene, tiny_sim):
    from gymnasium.utils.env_checker import check_env

    from nbp.sim.gym_env import GymExplorationEnv

    env = GymExplorationEnv(small_scene, tiny_sim)
    check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=0)
    assert obs["depth"].shape == (tiny_sim.camera.height, tiny_sim.camera.width)
    obs, r, term, trunc, info = env.step(env.action_space.sample())
    assert 0 <= info["coverage"] <= 1
    # Gymnasium's convention: the seed draws the start; the benchmark's starts are an option
    poses = {tuple(env.reset(seed=s)[0]["pose"]) for s in range(4)}
    assert len(poses) > 1
    assert tuple(env.reset(seed=3)[0]["pose"]) == tuple(env.reset(seed=3)[0]["pose"])
    start = small_scene.start_poses(2, 5)[1]
    pose = env.reset(seed=5, options={"start_index": 1})[0]["pose"]
    assert np.allclose(pose[[0, 2]], [start.x, start.z])
    with pytest.raises(ValueError, match="not in Discrete"):
        env.step(3.7)  # never truncated to 3
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"start_pose": 0})


def test_gymnasium_make(small_scene_dir):
    import gymnasium as gym

    import nbp.sim.gym_env as gym_env

    env = gym.make(gym_env.ENV_ID, scene=str(small_scene_dir), preset="tiny", max_steps=3)
    env.reset(seed=0)
    for _ in range(3):
        *_, truncated, info = env.step(0)
    assert truncated and info["step"] == 3


def test_gymnasium_make_as_the_readme_does_it(small_scene_dir):
    """A str path without max_steps (the budget then read from the scene's meta), settings as
    --set strings, the depth image rendered, and bad arguments as one-line errors."""
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    import nbp.sim.gym_env as gym_env

    env = gym.make(gym_env.ENV_ID, scene=str(small_scene_dir), preset="tiny", render_mode="rgb_array",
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
                         (dict(overrides=["camera.widht=3"]), "unknown setting")):
        with pytest.raises(NbpError, match=message):
            gym.make(gym_env.ENV_ID, scene=str(small_scene_dir), preset="tiny", **bad)
    with pytest.raises(NbpError, match="scene must be a path"):
        gym.make(gym_env.ENV_ID, scene=None)
    plain = gym_env.make_env(str(small_scene_dir), preset="tiny", max_steps=2)
    plain.reset(seed=0)
    assert plain.render() is None  # no render mode, no picture (Gymnasium's convention)


def test_an_env_mid_episode_pickles_and_the_copy_goes_on_the_same(small_scene, tiny_sim):
    import copy
    import pickle

    from nbp.sim.gym_env import GymExplorationEnv

    env = GymExplorationEnv(small_scene, tiny_sim)
    env.reset(seed=0)
    env.step(9)
    for other in (pickle.loads(pickle.dumps(env)), copy.deepcopy(env)):
        mine, theirs = env.step(17), other.step(17)
        assert np.array_equal(mine[0]["depth"], theirs[0]["depth"]) and mine[1] == theirs[1]
        env.reset(seed=0)
        env.step(9)
