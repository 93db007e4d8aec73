"""A ``gymnasium.Env`` around :class:`nbp.sim.env.ExplorationEnv`, for RL libraries.

Action: ``Discrete(5 * n_headings)``, ``a = move * n_headings + heading``.
Observation: ``{"depth": (H, W) float32 metres with 0 where no depth, "pose": (4,) float32
[x, y, z, yaw radians], "allowed_moves": (5,) int8}``. Reward: coverage gained by the step.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from nbp.config import SimConfig
from nbp.scenes.scene import Scene
from nbp.sim.env import ExplorationEnv


class GymExplorationEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, scene: Scene, config: SimConfig | None = None):
        self.inner = ExplorationEnv(scene, config)
        cfg = self.inner.config
        self.action_space = spaces.Discrete(5 * cfg.agent.n_headings)
        self.observation_space = spaces.Dict({
            "depth": spaces.Box(0.0, np.float32(cfg.camera.max_range), (cfg.camera.height, cfg.camera.width),
                                dtype=np.float32),
            "pose": spaces.Box(-np.inf, np.inf, (4,), dtype=np.float32),
            "allowed_moves": spaces.MultiBinary(5),
        })

    def _obs(self, obs: dict, info: dict) -> dict:
        depth = np.nan_to_num(obs["frames"][-1].depth, nan=0.0)
        p = obs["pose"]
        return {"depth": depth.astype(np.float32), "pose": np.array([p.x, p.y, p.z, p.yaw], dtype=np.float32),
                "allowed_moves": info["allowed_moves"].astype(np.int8)}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        start_seed = int(self.np_random.integers(2**31)) if seed is None else seed
        obs, info = self.inner.reset(seed=start_seed, start=(options or {}).get("start"))
        return self._obs(obs, info), {"coverage": info["coverage"], "step": info["step"]}

    def step(self, action):
        obs, reward, terminated, truncated, info = self.inner.step(int(action))
        return (self._obs(obs, info), float(reward), terminated, truncated,
                {"coverage": info["coverage"], "step": info["step"], "blocked": info["blocked"]})
