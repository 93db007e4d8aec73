"""A ``gymnasium.Env`` over one scene or a set of scenes, around :class:`nbp.sim.env.ExplorationEnv`.

Scenes: a mesh file, a scene folder, a folder of scenes or a dataset (``<level>/<split>/<map>/``), found as
``nbp evaluate --scenes`` finds them (:func:`nbp.scenes.discovery.discover_scenes`, ``split`` keeps one split) and
named as it names them (:func:`nbp.scenes.discovery.scene_key`); or a list of such paths and loaded
:class:`nbp.scenes.scene.Scene` s; or a dict ``{name: scene}``. Each :meth:`GymExplorationEnv.reset` draws a
scene with the env's random generator (same seed, same scene and start) unless ``options={"scene": i}``
chooses it (an index into :attr:`GymExplorationEnv.scene_names` or a name). A scene is loaded the first time it
is drawn and kept with its ray caster, so only the first episode on each scene pays for loading.

Action: ``Discrete(5 * n_headings)``, ``a = move * n_headings + heading``: the move (0..4: stay, +X, -X, +Z,
-Z along the world axes, ``agent.move_step`` metres), then the heading to face (absolute: yaw ``2 pi h / n``).
The ``n`` stay actions are not copies: stay with heading ``h`` turns on the spot to ``h`` (the frames on the way
show the turn); with the current heading it waits (renders one view again, costs a step). A move the body cannot
make is refused: the agent stays and turns, as stay with that heading would, and ``info["blocked"]`` is True.
:meth:`GymExplorationEnv.action_masks` (``(5 * n,)`` bool: ``allowed_moves`` repeated for each heading) masks
those for sb3-contrib's ``MaskablePPO``.

Observation, one space for every scene (so ``SyncVectorEnv`` or SB3's ``DummyVecEnv`` take envs over different
scenes): ``{"depth", "pose", "allowed_moves"}``.

- ``pose``: ``(4,)`` float32 ``[x, y, z, yaw]``: metres from the episode's start along the world axes (the start
  is the origin; ``y`` stays 0, the camera moves in a plane), each within +-``pose_radius`` (default
  :data:`POSE_RADIUS`; a scene whose reachable floor spans more is refused when it is loaded), and the world yaw
  in ``[0, 2 pi)`` radians from +X towards +Z (the axes the moves and ``allowed_moves`` use). The start in the
  world is ``info["start"]``: world position = start + pose.
- ``depth`` of the step's last frame, ``depth="metres"`` (default): ``(H, W)`` float32 z-depth in metres,
  ``[0, camera.max_range]``, 0 = no depth (no hit within ``max_range``; a hit is never at 0 m).
  ``depth="normalized"``: ``(1, H, W)`` float32 depth / ``max_range`` in ``[0, 1]``, 1 = no depth: nothing within
  range reads as far as the sensor sees (as FBE reads it), so an image shows no edge where a wall passes out of
  range. That is the channel-first image SB3's ``MultiInputPolicy`` gives its CNN when told the image is already
  scaled, ``policy_kwargs=dict(normalize_images=False)`` (SB3 otherwise takes only uint8 0-255 boxes for images
  and flattens float ones into its MLP; ``CnnPolicy`` takes a Box, not this Dict). The simulator's frames and
  :class:`nbp.planner.Planner` mark no depth with NaN, which a Box with finite bounds cannot hold.
- ``allowed_moves``: ``(5,)`` int8, 1 for the moves stay, +X, -X, +Z, -Z the body can make from the pose.

Reward: the coverage gained by the step, counting all of its ``1 + agent.interp_frames`` frames (the way there
too). ``terminated`` is always False; ``truncated`` comes at ``config.max_steps``. Info (reset and step):
``coverage`` (fraction covered so far), ``step``, ``blocked``, ``scene`` (its name), ``scene_index``, ``start``
(the episode's start, an :class:`nbp.pose.Pose` in the world), ``new_voxels`` (int: the voxels of the agent's
own reconstruction, one per ``coverage.recon_voxel``, that the step's frames opened; a gain measured without the
ground truth, the one that ``macarons``' labels count).

Start poses: ``reset(seed=s)`` starts at a pose drawn on the scene's reachable free space by the env's random
generator. ``options={"start_index": k}`` starts at the k-th of the scene's benchmark start poses (its recorded
starts first, then ones sampled with the seed: episode k of ``nbp evaluate --seed s``); ``options={"start": pose}``
at a given :class:`nbp.pose.Pose` (with several scenes, name the scene too).

Rendering: ``render_mode="rgb_array"`` makes :meth:`GymExplorationEnv.render` return the last depth image as
``(H, W, 3)`` uint8 (near bright, no depth black), e.g. for ``gymnasium.wrappers.RecordVideo``.

Registered as ``nbp/Exploration-v0``: ``gymnasium.make("nbp/Exploration-v0", scenes="data/aimdoom/simple",
split="train")`` (keywords of :func:`make_env`) once this module is imported.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Mapping
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from nbp.config import SimConfig
from nbp.errors import NbpError, NbpWarning
from nbp.pose import Pose
from nbp.scenes.scene import Scene
from nbp.sim.env import ExplorationEnv

ENV_ID = "nbp/Exploration-v0"

#: Default bound (metres) of the pose observation around the start: more than any generated level spans (Insane:
#: 26 seeds of 4.5 m, 117 m) and than most Doom maps at 32 units per metre.
POSE_RADIUS = 256.0

#: The ``depth`` observation formats: ``(H, W)`` metres, or ``(1, H, W)`` in [0, 1] for SB3's CNN.
DEPTH_FORMATS = ("metres", "normalized")

_PATH_HINT = "a path (a mesh file, a scene folder, a folder of scenes) or a loaded Scene"


def scene_sources(scenes, split: str | None = None) -> tuple[list[str], list[Scene | Path]]:
    """The names and sources (a loaded :class:`Scene` or the path of one scene) of ``scenes``: a path, a
    :class:`Scene`, a list of those, or a dict ``{name: scene}``. A folder of scenes gives each scene its
    ``nbp evaluate`` name below it; two scenes of a list of the same name are named by their paths below the
    folder the list shares. One-line :class:`NbpError` s for anything else, an empty set, a name given twice."""
    from nbp.scenes.discovery import discover_scenes, scene_key

    if isinstance(scenes, Mapping):
        names, sources = [], []
        for name, source in scenes.items():
            if not isinstance(name, str) or not name:
                raise NbpError(f"scene names must be non-empty strings, got {name!r}")
            if not isinstance(source, (Scene, str, os.PathLike)):
                raise NbpError(f"scene {name!r} must be {_PATH_HINT}, got {type(source).__name__}")
            names.append(name)
            sources.append(source if isinstance(source, Scene) else Path(source))
        if not names:
            raise NbpError("no scenes given")
        return names, sources
    items = [scenes] if isinstance(scenes, (Scene, str, os.PathLike)) else scenes
    if not isinstance(items, (list, tuple)):
        raise NbpError(f"scenes must be {_PATH_HINT}, or a list of them, got {type(scenes).__name__}")
    if not items:
        raise NbpError("no scenes given (an empty list)")
    names, sources = [], []
    for item in items:
        if isinstance(item, Scene):
            names.append(item.name)
            sources.append(item)
        elif isinstance(item, (str, os.PathLike)):
            root = Path(item)
            for p in discover_scenes(root, split):
                names.append(scene_key(p, root))
                sources.append(p)
        else:
            raise NbpError(f"each scene must be {_PATH_HINT}, got {type(item).__name__}")
    if len(set(names)) < len(names) and all(isinstance(s, Path) for s in sources):
        real = [s.resolve() for s in sources]
        twice = sorted({str(p) for p in real if real.count(p) > 1})
        if twice:
            raise NbpError(f"scene {twice[0]} is given twice")
        common = Path(os.path.commonpath(real))
        names = [scene_key(p, common) for p in real]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise NbpError(f"two scenes are named {twice[0]!r}: give them as a dict {{name: scene}} to name them apart")
    return names, sources


class GymExplorationEnv(gym.Env):
    """Exploration of ``scenes`` (see the module) with the simulator ``config`` (its ``max_steps`` truncates each
    episode: :attr:`max_steps`). Loaded scenes must be loaded for ``config``'s agent (``load_scene(path,
    config.agent, config.coverage)``; another agent is an error); paths are loaded when first drawn, with ``up``
    and ``scale`` as ``load_scene`` takes them. ``depth``: one of :data:`DEPTH_FORMATS`; ``pose_radius``: the
    bound of the pose observation in metres."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, scenes, config: SimConfig | None = None, render_mode: str | None = None,
                 depth: str = "metres", pose_radius: float = POSE_RADIUS, split: str | None = None,
                 up: str | None = None, scale: float | None = None):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise NbpError(f"render_mode {render_mode!r} is not supported (None or 'rgb_array': the depth image)")
        if depth not in DEPTH_FORMATS:
            raise NbpError(f"depth {depth!r} is not a depth format (choose from {', '.join(DEPTH_FORMATS)})")
        if (isinstance(pose_radius, bool) or not isinstance(pose_radius, (int, float, np.number))
                or not 0 < pose_radius < 1e9):
            raise NbpError(f"pose_radius must be a number of metres, > 0 and < 1e9, got {pose_radius!r}")
        self.render_mode = render_mode
        self.config = cfg = config or SimConfig()
        self.depth_format = depth
        self.pose_radius = float(pose_radius)
        self.max_steps = cfg.max_steps
        self.scene_names, self._sources = scene_sources(scenes, split)
        self._load_args = {"up": up, "scale": scale}
        for name, source in zip(self.scene_names, self._sources):
            if isinstance(source, Scene):  # what can be checked without loading anything, now
                source.check_agent(cfg.agent)
                self._check_radius(source, name)
        self._envs: list[ExplorationEnv | None] = [None] * len(self._sources)
        #: the current scene's simulator (None before the first reset), its index and the episode's start
        self.inner: ExplorationEnv | None = None
        self.scene_index: int | None = None
        self._start: Pose | None = None
        self._last_depth: np.ndarray | None = None
        cam, r = cfg.camera, np.float32(self.pose_radius)
        depth_space = (spaces.Box(0.0, np.float32(cam.max_range), (cam.height, cam.width), dtype=np.float32)
                       if depth == "metres" else spaces.Box(0.0, 1.0, (1, cam.height, cam.width), dtype=np.float32))
        self.action_space = spaces.Discrete(5 * cfg.agent.n_headings)
        self.observation_space = spaces.Dict({
            "depth": depth_space,
            "pose": spaces.Box(np.array([-r, -r, -r, 0.0], np.float32), np.array([r, r, r, 2 * np.pi], np.float32),
                               dtype=np.float32),
            "allowed_moves": spaces.MultiBinary(5),
        })

    @property
    def scene(self) -> Scene | None:
        """The current episode's scene (None before the first reset)."""
        return None if self.inner is None else self.inner.scene

    @property
    def loaded(self) -> list[str]:
        """Names of the scenes loaded so far."""
        return [n for n, e in zip(self.scene_names, self._envs) if e is not None]

    def _check_radius(self, scene: Scene, name: str) -> None:
        """Refuse a scene where the pose could leave the observation's bounds: the agent stays on the reachable
        cells, at most ``max_steps`` moves from the start."""
        frame = scene.free.frame
        xz = frame.to_world(np.argwhere(scene.free.reachable))
        span = float(np.ptp(xz, axis=0).max()) + frame.cell if len(xz) else 0.0
        if min(span, self.max_steps * self.config.agent.move_step) > self.pose_radius:
            raise NbpError(f"scene {name}: its reachable floor spans {span:.1f} m, more than pose_radius = "
                           f"{self.pose_radius:g} m, the bound of the pose observation: give pose_radius="
                           f"{math.ceil(span)} (the same to every env of a vector env)")

    def _env(self, i: int) -> ExplorationEnv:
        if self._envs[i] is None:
            from nbp.scenes.scene import load_scene

            source, cfg = self._sources[i], self.config
            scene = source if isinstance(source, Scene) else load_scene(source, cfg.agent, cfg.coverage,
                                                                         **self._load_args)
            self._check_radius(scene, self.scene_names[i])
            self._envs[i] = ExplorationEnv(scene, cfg)
        return self._envs[i]

    def _scene_option(self, value) -> int:
        if isinstance(value, str):
            if value not in self.scene_names:
                near = ", ".join(self.scene_names[:5]) + (", ..." if len(self.scene_names) > 5 else "")
                raise ValueError(f"no scene named {value!r} (scenes: {near})")
            return self.scene_names.index(value)
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) \
                or not 0 <= value < len(self.scene_names):
            raise ValueError(f"reset option 'scene' must be a name or an index in 0..{len(self.scene_names) - 1}, "
                             f"got {value!r}")
        return int(value)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        unknown = set(options) - {"scene", "start", "start_index"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}: 'scene' (an index or a name), 'start' "
                             "(a Pose) or 'start_index' (an int)")
        start = options.get("start")
        if start is not None and not isinstance(start, Pose):
            raise ValueError(f"reset option 'start' must be an nbp.pose.Pose, got {type(start).__name__}")
        if start is not None and "scene" not in options and len(self.scene_names) > 1:
            raise ValueError("reset option 'start' needs 'scene' too: a start pose belongs to one scene")
        k = options.get("start_index")
        if "start_index" in options and (isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 0):
            raise ValueError(f"start_index must be an integer >= 0, got {k!r}")
        if "scene" in options:
            i = self._scene_option(options["scene"])
        else:  # one scene draws nothing: its starts are those of a single-scene env before scene sets
            i = int(self.np_random.integers(len(self.scene_names))) if len(self.scene_names) > 1 else 0
        env = self._env(i)
        agent = self.config.agent
        if start is None and k is not None:
            start = env.scene.start_poses(int(k) + 1, 0 if seed is None else seed, agent.n_headings,
                                          agent.move_step)[int(k)]
        elif start is None:
            start = env.scene.start_poses(1, int(self.np_random.integers(2**31)), agent.n_headings, agent.move_step,
                                          recorded=False)[0]
        obs, info = env.reset(start=start)
        self.inner, self.scene_index, self._start = env, i, obs["pose"]
        return self._obs(obs, info), self._info(info)

    def step(self, action):
        if self.inner is None:
            raise RuntimeError("call reset() before step()")
        # Discrete.contains takes True for 1; the simulator refuses booleans, so does this
        if isinstance(action, (bool, np.bool_)) or not self.action_space.contains(action):
            raise ValueError(f"action {action!r} is not in {self.action_space}")
        obs, reward, terminated, truncated, info = self.inner.step(int(action))
        return self._obs(obs, info), float(reward), terminated, truncated, self._info(info)

    def action_masks(self) -> np.ndarray:
        """``(5 * n_headings,)`` bool: True for the actions whose move the body can make from the current pose
        (``allowed_moves`` of the observation, each repeated for the ``n_headings`` headings; every stay action
        is allowed). sb3-contrib's ``MaskablePPO`` calls it."""
        if self.inner is None:
            raise RuntimeError("call reset() before action_masks()")
        return np.repeat(self.inner.allowed_moves(), self.config.agent.n_headings)

    def _obs(self, obs: dict, info: dict) -> dict:
        raw = obs["frames"][-1].depth  # (H, W) float32 metres, NaN = no depth
        self._last_depth = np.nan_to_num(raw, nan=0.0).astype(np.float32)
        if self.depth_format == "normalized":
            depth = np.where(np.isnan(raw), 1.0, np.clip(raw / self.config.camera.max_range, 0.0, 1.0))
            depth = depth.astype(np.float32)[None]
        else:
            depth = self._last_depth.copy()
        p, s = obs["pose"], self._start
        return {"depth": depth, "pose": np.array([p.x - s.x, p.y - s.y, p.z - s.z, p.yaw], dtype=np.float32),
                "allowed_moves": info["allowed_moves"].astype(np.int8)}

    def _info(self, info: dict) -> dict:
        return {"coverage": info["coverage"], "step": info["step"], "blocked": info["blocked"],
                "scene": self.scene_names[self.scene_index], "scene_index": self.scene_index, "start": self._start,
                "new_voxels": info["new_voxels"]}

    def render(self):
        """The last depth image as ``(H, W, 3)`` uint8 (``render_mode="rgb_array"``), or ``None``
        before the first reset or without a render mode."""
        if self.render_mode != "rgb_array" or self._last_depth is None:
            return None  # Gymnasium's convention without a render mode
        d = self._last_depth
        grey = np.where(d > 0, 255.0 * (1.0 - np.clip(d / self.config.camera.max_range, 0.0, 1.0)) ** 0.5, 0.0)
        return np.repeat(grey.astype(np.uint8)[:, :, None], 3, axis=2)


def make_env(scenes=None, preset: str = "aimdoom", max_steps: int | None = None, up: str | None = None,
             scale: float | None = None, overrides: list[str] | tuple[str, ...] = (),
             render_mode: str | None = None, depth: str = "metres", pose_radius: float = POSE_RADIUS,
             split: str | None = None, scene=None) -> GymExplorationEnv:
    """The environment of ``nbp explore`` on ``scenes`` (a mesh file, a scene folder, a folder of scenes or a
    dataset, ``split`` keeping one of its splits; a list of those; see the module), with the simulator preset
    ``preset`` (``aimdoom``, ``mp3d``, ``tiny``), its settings changed by ``overrides`` (``nbp explore --set``
    strings: ``["camera.width=128", "camera.height=72"]``) and a step budget (default: the scenes' level's when
    they share one, as in ``nbp evaluate``, else the preset's). ``depth``, ``pose_radius``: see
    :class:`GymExplorationEnv`. ``scene=``: the old name of ``scenes=`` (a warning)."""
    from nbp.config import level_budget, parse_overrides, sets_key, sim_preset
    from nbp.scenes.scene import find_mesh, read_meta

    if scene is not None:
        if scenes is not None:
            raise NbpError("give scenes=, not scene= as well (scene= is its old name)")
        warnings.warn("make_env(scene=...) is now scenes=... (a folder or a list of scenes too)", NbpWarning,
                      stacklevel=2)
        scenes = scene
    if isinstance(overrides, str) or not all(isinstance(o, str) for o in overrides):
        raise NbpError(f"overrides must be a list of 'key=value' strings, got {overrides!r}")
    if max_steps is not None and (isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer))):
        raise NbpError(f"max_steps must be an integer, got {max_steps!r}")
    if scale is not None and (isinstance(scale, bool) or not isinstance(scale, (int, float, np.number))):
        raise NbpError(f"scale must be a number, got {scale!r}")
    sim = parse_overrides(sim_preset(preset), list(overrides))
    names, sources = scene_sources(scenes, split)
    if max_steps is not None:
        if max_steps < 1:
            raise NbpError(f"max_steps must be >= 1, got {max_steps}")
        sim = sim.replace(max_steps=int(max_steps))
    else:  # the scenes' level's budget, unless the overrides set one (as `--set max_steps=N` does)
        levels = {(s.meta if isinstance(s, Scene) else read_meta(find_mesh(s))).get("level") for s in sources}
        sim = level_budget(sim, levels, sets_key(list(overrides), "max_steps"))
    return GymExplorationEnv(dict(zip(names, sources)), sim, render_mode=render_mode, depth=depth,
                             pose_radius=pose_radius, up=up, scale=scale)


if ENV_ID not in gym.registry:
    gym.register(ENV_ID, entry_point="nbp.sim.gym_env:make_env", disable_env_checker=True)
