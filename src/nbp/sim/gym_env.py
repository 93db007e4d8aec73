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

Each step renders ``1 + agent.interp_frames`` frames (the way there and the target); the reward
counts what all of them covered, ``depth`` is the last one. ``allowed_moves`` are the moves stay,
+X, -X, +Z, -Z (world axes) the body can make from the pose.

Rendering: ``render_mode="rgb_array"`` makes :meth:`GymExplorationEnv.render` return the last depth
image as ``(H, W, 3)`` uint8 (near bright, no depth black), e.g. for ``gymnasium.wrappers.RecordVideo``.

Registered as ``nbp/Exploration-v0``: ``gymnasium.make("nbp/Exploration-v0", scene="path/to/mesh.obj")``
(keywords of :func:`make_env`) once this module is imported.
"""

from __future__ import annotations

import os
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from nbp.config import SimConfig
from nbp.errors import NbpError
from nbp.pose import Pose
from nbp.scenes.scene import Scene
from nbp.sim.env import ExplorationEnv

ENV_ID = "nbp/Exploration-v0"


class GymExplorationEnv(gym.Env):
    """``scene`` must be loaded for ``config``'s agent (``load_scene(path, config.agent,
    config.coverage)``; another agent is an error). The episode truncates itself at
    ``config.max_steps`` (:attr:`max_steps`)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, scene: Scene, config: SimConfig | None = None, render_mode: str | None = None):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise NbpError(f"render_mode {render_mode!r} is not supported (None or 'rgb_array': the depth image)")
        self.render_mode = render_mode
        self.inner = ExplorationEnv(scene, config)
        cfg = self.inner.config
        self.max_steps = cfg.max_steps
        self._last_depth: np.ndarray | None = None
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
        self._last_depth = depth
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
        if start is not None and not isinstance(start, Pose):
            raise ValueError(f"reset option 'start' must be an nbp.pose.Pose, got {type(start).__name__}")
        if start is None:
            if "start_index" in options:
                k = options["start_index"]
                if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 0:
                    raise ValueError(f"start_index must be an integer >= 0, got {k!r}")
                k = int(k)
                start = self.inner.scene.start_poses(k + 1, 0 if seed is None else seed, agent.n_headings,
                                                     agent.move_step)[k]
            else:
                start = self.inner.scene.start_poses(1, int(self.np_random.integers(2**31)), agent.n_headings,
                                                     agent.move_step, recorded=False)[0]
        obs, info = self.inner.reset(start=start)
        return self._obs(obs, info), self._info(info)

    def step(self, action):
        # Discrete.contains takes True for 1; the simulator refuses booleans, so does this
        if isinstance(action, (bool, np.bool_)) or not self.action_space.contains(action):
            raise ValueError(f"action {action!r} is not in {self.action_space}")
        obs, reward, terminated, truncated, info = self.inner.step(int(action))
        return self._obs(obs, info), float(reward), terminated, truncated, self._info(info)

    def render(self):
        """The last depth image as ``(H, W, 3)`` uint8 (``render_mode="rgb_array"``), or ``None``
        before the first reset or without a render mode."""
        if self.render_mode != "rgb_array" or self._last_depth is None:
            return None  # Gymnasium's convention without a render mode
        d = self._last_depth
        grey = np.where(d > 0, 255.0 * (1.0 - np.clip(d / self.inner.config.camera.max_range, 0.0, 1.0)) ** 0.5, 0.0)
        return np.repeat(grey.astype(np.uint8)[:, :, None], 3, axis=2)


def make_env(scene: str | os.PathLike, preset: str = "aimdoom", max_steps: int | None = None, up: str | None = None,
             scale: float | None = None, overrides: list[str] | tuple[str, ...] = (),
             render_mode: str | None = None) -> GymExplorationEnv:
    """The environment of ``nbp explore`` on the mesh file or scene folder ``scene``, with the
    simulator preset ``preset`` (``aimdoom``, ``mp3d``, ``tiny``), its settings changed by
    ``overrides`` (``nbp explore --set`` strings: ``["camera.width=128", "camera.height=72"]``) and
    a step budget (default: the scene's level's, else the preset's)."""
    from nbp.config import level_budget, parse_overrides, sets_key, sim_preset
    from nbp.scenes.scene import find_mesh, load_scene, read_meta

    if not isinstance(scene, (str, os.PathLike)):
        raise NbpError(f"scene must be a path to a mesh file or scene folder, got {type(scene).__name__}")
    if isinstance(overrides, str) or not all(isinstance(o, str) for o in overrides):
        raise NbpError(f"overrides must be a list of 'key=value' strings, got {overrides!r}")
    if max_steps is not None and (isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer))):
        raise NbpError(f"max_steps must be an integer, got {max_steps!r}")
    if scale is not None and (isinstance(scale, bool) or not isinstance(scale, (int, float, np.number))):
        raise NbpError(f"scale must be a number, got {scale!r}")
    scene = Path(scene)
    sim = parse_overrides(sim_preset(preset), list(overrides))
    if max_steps is not None:
        if max_steps < 1:
            raise NbpError(f"max_steps must be >= 1, got {max_steps}")
        sim = sim.replace(max_steps=int(max_steps))
    else:  # the scene's level's budget, unless the overrides set one (as `--set max_steps=N` does)
        sim = level_budget(sim, {read_meta(find_mesh(scene)).get("level")}, sets_key(list(overrides), "max_steps"))
    return GymExplorationEnv(load_scene(scene, sim.agent, sim.coverage, up=up, scale=scale), sim,
                             render_mode=render_mode)


if ENV_ID not in gym.registry:
    gym.register(ENV_ID, entry_point="nbp.sim.gym_env:make_env", disable_env_checker=True)
