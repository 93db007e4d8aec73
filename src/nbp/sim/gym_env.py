"""A ``gymnasium.Env`` around :class:`nbp.sim.env.ExplorationEnv`, for RL libraries.

Action: ``Discrete(5 * n_headings)``, ``a = move * n_headings + heading``.
Observation: ``{"depth": (H, W) float32 metres with 0 where no depth, "pose": (4,) float32
[x, y, z, yaw radians] within the mesh's bounds, "allowed_moves": (5,) int8}``. Reward: coverage gained by the step.
Info (reset and step): ``coverage`` (fraction covered so far), ``step``, ``blocked``.
``terminated`` is always False; ``truncated`` comes at the simulator's ``max_steps``.

Start poses: ``reset(seed=s)`` starts at a pose drawn on the scene's reachable free space by the
environment's random generator (different seeds, different starts; no seed, a fresh one).
``options={"start_index": k}`` starts at the k-th of the scene's benchmark start poses (its
recorded starts first, then ones sampled with the seed: episode k of ``nbp evaluate --seed s``);
``options={"start": pose}`` at a given :class:`nbp.pose.Pose`.

Registered as ``nbp/Exploration-v0``: ``gymnasium.make("nbp/Exploration-v0", scene="path/to/mesh.obj")``
(keywords of :func:`make_env`) once this module is imported.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from nbp.config import SimConfig
from nbp.errors import NbpError
from nbp.scenes.scene import Scene
from nbp.sim.env import ExplorationEnv

ENV_ID = "nbp/Exploration-v0"


class GymExplorationEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, scene: Scene, config: SimConfig | None = None):
        self.inner = ExplorationEnv(scene, config)
        cfg = self.inner.config
        lo, hi = scene.mesh.vertices.min(axis=0), scene.mesh.vertices.max(axis=0)  # the agent stays inside
        lo[1], hi[1] = min(lo[1], scene.camera_y), max(hi[1], scene.camera_y)
        self.action_space = spaces.Discrete(5 * cfg.agent.n_headings)
        self.observation_space = spaces.Dict({
            "depth": spaces.Box(0.0, np.float32(cfg.camera.max_range), (cfg.camera.height, cfg.camera.width),
                                dtype=np.float32),
            "pose": spaces.Box(np.append(lo, 0.0).astype(np.float32), np.append(hi, 2 * np.pi).astype(np.float32),
                               dtype=np.float32),
            "allowed_moves": spaces.MultiBinary(5),
        })

    def _obs(self, obs: dict, info: dict) -> dict:
        depth = np.nan_to_num(obs["frames"][-1].depth, nan=0.0)
        p = obs["pose"]
        return {"depth": depth.astype(np.float32), "pose": np.array([p.x, p.y, p.z, p.yaw], dtype=np.float32),
                "allowed_moves": info["allowed_moves"].astype(np.int8)}

    @staticmethod
    def _info(info: dict) -> dict:
        return {"coverage": info["coverage"], "step": info["step"], "blocked": info["blocked"]}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        unknown = set(options) - {"start", "start_index"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}: 'start' (a Pose) or 'start_index' (an int)")
        agent = self.inner.config.agent
        start = options.get("start")
        if start is None:
            if "start_index" in options:
                k = int(options["start_index"])
                if k < 0:
                    raise ValueError(f"start_index must be >= 0, got {k}")
                start = self.inner.scene.start_poses(k + 1, 0 if seed is None else seed, agent.n_headings,
                                                     agent.move_step)[k]
            else:
                start = self.inner.scene.start_poses(1, int(self.np_random.integers(2**31)), agent.n_headings,
                                                     agent.move_step, recorded=False)[0]
        obs, info = self.inner.reset(start=start)
        return self._obs(obs, info), self._info(info)

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} is not in {self.action_space}")
        obs, reward, terminated, truncated, info = self.inner.step(int(action))
        return self._obs(obs, info), float(reward), terminated, truncated, self._info(info)


def make_env(scene: str, preset: str = "aimdoom", max_steps: int | None = None, up: str | None = None,
             scale: float | None = None) -> GymExplorationEnv:
    """The environment of ``nbp explore`` on the mesh file or scene folder ``scene``, with the
    simulator preset ``preset`` (``aimdoom``, ``mp3d``, ``tiny``) and a step budget (default: the
    scene's level's, else the preset's)."""
    from nbp.config import STEP_BUDGETS, sim_preset
    from nbp.scenes.scene import find_mesh, load_scene, read_meta

    sim = sim_preset(preset)
    if max_steps is None:
        max_steps = STEP_BUDGETS.get(read_meta(find_mesh(scene)).get("level"), sim.max_steps)
    if max_steps < 1:
        raise NbpError(f"max_steps must be >= 1, got {max_steps}")
    sim = sim.replace(max_steps=int(max_steps))
    return GymExplorationEnv(load_scene(scene, sim.agent, sim.coverage, up=up, scale=scale), sim)


if ENV_ID not in gym.registry:
    gym.register(ENV_ID, entry_point="nbp.sim.gym_env:make_env", disable_env_checker=True)
