"""The exploration environment: a depth camera agent on a pose lattice in a static mesh.

Gymnasium-shaped: ``obs, info = env.reset(seed)``, ``obs, reward, terminated, truncated, info =
env.step((move, heading))``. The reward is the coverage gained by the step. A step renders the
``interp_frames`` in-between frames and the frame at the new pose; the reset renders one frame.

A move that the body cannot sweep (see :func:`nbp.sim.motion.allowed_moves`) is refused: the agent
stays where it is, still turns to the asked heading (so the step renders frames and counts
against the budget, like a robot that bumps), and ``info["blocked"]`` is True.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from nbp.config import SimConfig
from nbp.errors import NbpError
from nbp.mapping.coverage import CoverageTracker
from nbp.mapping.reconstruction import VoxelReconstruction
from nbp.pose import Pose, camera_to_world, interpolate
from nbp.scenes.scene import Scene
from nbp.render.camera import backproject_fast, pixel_rays
from nbp.sim.motion import MOVES, allowed_moves, moved
from nbp.render.raycast import RayCaster


@dataclass
class Frame:
    """One rendered frame. ``depth`` ``(H, W)`` float32 z-depth metres, NaN = no depth;
    ``cam_to_world`` ``(4, 4)`` float64; ``points`` ``(M, 3)`` float32 world points of the valid
    pixels (every ``coverage.pixel_stride``-th pixel); ``face_ids`` ``(H, W)`` int32 index of the
    mesh triangle each pixel hit, -1 = none (only with ``SimConfig.face_ids``, else None)."""

    depth: np.ndarray
    cam_to_world: np.ndarray
    points: np.ndarray
    face_ids: np.ndarray | None = None


class ExplorationEnv:
    """Explore ``scene`` with the camera, agent and coverage settings of ``config``."""

    def __init__(self, scene: Scene, config: SimConfig | None = None, raycaster: RayCaster | None = None):
        self.scene = scene
        self.config = config or SimConfig()
        scene.check_agent(self.config.agent)
        self.raycaster = raycaster or RayCaster(scene.mesh.vertices, scene.mesh.faces, backend=self.config.backend)
        self.coverage = CoverageTracker(scene.gt_points, self.config.coverage.epsilon)
        self.reconstruction = VoxelReconstruction(self.config.coverage.recon_voxel)
        self._rays = np.ascontiguousarray(pixel_rays(self.config.camera), dtype=np.float32)
        self.timings = {"render": 0.0, "backproject": 0.0, "coverage": 0.0, "reconstruction": 0.0}
        self.n_frames = 0
        self.n_points = 0  # depth points back-projected so far (all episodes); len(reconstruction) were kept
        self.pose: Pose | None = None
        self.trajectory: list[Pose] = []
        self.coverage_curve: list[float] = []
        self.step_count = 0

    # -- Gymnasium verbs -------------------------------------------------------------------
    def reset(self, seed: int | None = None, start: Pose | None = None) -> tuple[dict, dict]:
        """Start an episode at ``start``, else at the scene's first start pose for ``seed``
        (:meth:`nbp.scenes.scene.Scene.start_poses`: its first recorded start when it has one, the
        same for every seed, as in ``nbp evaluate``; else one sampled with ``seed``). Warns when the
        lattice through the start reaches too little of the scene's floor
        (:meth:`nbp.scenes.scene.Scene.check_lattice_reach`). Returns ``(obs, info)`` as :meth:`step`
        does, with ``blocked`` False."""
        agent = self.config.agent
        if start is None:
            start = self.scene.start_poses(1, 0 if seed is None else seed, agent.n_headings, agent.move_step)[0]
        if not self.scene.free.is_free(start.xz[None])[0]:
            raise NbpError(f"start pose ({start.x:.2f}, {start.z:.2f}) is inside geometry or not reachable")
        self.scene.check_lattice_reach(start.xz, agent)  # a lattice that misses doorways walls rooms off
        start = Pose(start.x, self.scene.camera_y, start.z, start.heading % agent.n_headings, agent.n_headings)
        self.coverage.reset()
        self.reconstruction.reset()
        self.pose = start
        self.trajectory = [start]
        self.step_count = 0
        before = len(self.reconstruction)
        (frame,), (new_ids,) = self._observe_all([(start.position, start.yaw)])
        self.coverage_curve = [self.coverage.fraction]
        return {"frames": [frame], "pose": start}, self._info(False, [new_ids], len(self.reconstruction) - before)

    def step(self, action) -> tuple[dict, float, bool, bool, dict]:
        """Apply ``(move, heading)`` (or a flat int ``move * n_headings + heading``): ``move`` indexes
        :data:`nbp.sim.motion.MOVES` (0 = stay), ``heading`` in ``0..n_headings-1``.

        Returns ``(obs, reward, terminated, truncated, info)``: ``obs["frames"]`` the rendered
        :class:`Frame` s (the ``interp_frames`` in-between ones, then the new pose's), ``obs["pose"]``
        the new :class:`nbp.pose.Pose`; ``reward`` the coverage gained (fraction of the ground-truth
        points); ``terminated`` always False (there is no goal state); ``truncated`` True at the
        ``max_steps``-th step, after which ``step`` raises until :meth:`reset`. ``info``:
        ``coverage`` (fraction covered so far), ``step`` (steps taken), ``blocked`` (the move was
        refused), ``allowed_moves`` ``(5,)`` bool (the moves the body can make from the new pose),
        ``newly_covered`` ``(N,)`` int64 ids of the ground-truth points this step covered,
        ``frame_newly_covered`` the same per frame (a list of arrays), and ``new_voxels`` (int) the
        voxels of the agent's own reconstruction that the step's frames opened (no ground truth in
        it: the self-supervised labels of :mod:`nbp.train.labels` count these)."""
        if self.pose is None:
            raise RuntimeError("call reset() before step()")
        if self.step_count >= self.config.max_steps:
            raise RuntimeError("episode is over (max_steps reached): call reset()")
        move, heading = self.decode_action(action)
        step = self.config.agent.move_step
        blocked = not allowed_moves(self.scene.free, self.pose, step)[move]
        target = moved(self.pose, 0 if blocked else move, heading, step)
        before, voxels = self.coverage.fraction, len(self.reconstruction)
        frames, new_ids = self._observe_all(interpolate(self.pose, target, self.config.agent.interp_frames))
        self.pose = target
        self.trajectory.append(target)
        self.step_count += 1
        self.coverage_curve.append(self.coverage.fraction)
        reward = self.coverage.fraction - before
        truncated = self.step_count >= self.config.max_steps
        return ({"frames": frames, "pose": target}, reward, False, truncated,
                self._info(blocked, new_ids, len(self.reconstruction) - voxels))

    # -- helpers ---------------------------------------------------------------------------
    def decode_action(self, action) -> tuple[int, int]:
        """``(move, heading)`` of an action given as a pair or as a flat integer; a float, a bool
        or a pair of other length is a ``ValueError`` (never truncated)."""
        n = self.config.agent.n_headings
        parts = np.asarray(action, dtype=object).reshape(-1) if np.ndim(action) else [action]
        if len(parts) not in (1, 2) or not all(_is_integer(a) for a in parts):
            raise ValueError(f"action {action!r} is not an integer or a pair (move, heading) of integers")
        if len(parts) == 1:
            move, heading = divmod(int(parts[0]), n)
        else:
            move, heading = int(parts[0]), int(parts[1])
        if not 0 <= move < len(MOVES) or not 0 <= heading < n:
            raise ValueError(f"action {action!r} out of range: move in 0..{len(MOVES) - 1}, heading in 0..{n - 1}")
        return move, heading

    def allowed_moves(self, pose: Pose | None = None) -> np.ndarray:
        """``(5,)`` bool for ``pose`` (default: the current one)."""
        return allowed_moves(self.scene.free, pose or self.pose, self.config.agent.move_step)

    def _observe_all(self, placements) -> tuple[list[Frame], list[np.ndarray]]:
        """Render and integrate the frames at ``placements`` ((position, yaw) pairs) in order.
        Frame ``i + 1`` is traced while frame ``i`` is back-projected and integrated (the ray
        caster's thread pool and this thread overlap); ``timings["render"]`` counts only the time
        spent waiting for an image."""
        cam, stride = self.config.camera, self.config.coverage.pixel_stride
        mats = [camera_to_world(position, yaw) for position, yaw in placements]
        frames, new_ids = [], []
        t0 = time.perf_counter()
        want_faces = self.config.face_ids
        pending = self.raycaster.render_async(mats[0], cam, want_faces)
        for i, m in enumerate(mats):
            depth, faces = pending.result(), pending.face_ids()
            if i + 1 < len(mats):
                pending = self.raycaster.render_async(mats[i + 1], cam, want_faces)
            t1 = time.perf_counter()
            points = backproject_fast(depth.reshape(-1), self._rays, m, stride)
            t2 = time.perf_counter()
            n_new = self.reconstruction.add(points)
            self.n_points += len(points)
            t3 = time.perf_counter()
            # Only points that opened a voxel can cover anything new: coverage is measured
            # against the kept reconstruction (one point per voxel).
            new_ids.append(self.coverage.update(self.reconstruction.points[len(self.reconstruction) - n_new:]))
            t4 = time.perf_counter()
            tm = self.timings
            tm["render"] += t1 - t0
            tm["backproject"] += t2 - t1
            tm["reconstruction"] += t3 - t2
            tm["coverage"] += t4 - t3
            t0 = t4
            self.n_frames += 1
            frames.append(Frame(depth, m, points, faces))
        return frames, new_ids

    def _info(self, blocked: bool, new_ids: list[np.ndarray], new_voxels: int) -> dict:
        return {
            "coverage": self.coverage.fraction,
            "step": self.step_count,
            "blocked": blocked,
            "allowed_moves": self.allowed_moves(),
            "newly_covered": np.concatenate(new_ids) if new_ids else np.zeros(0, np.int64),
            "frame_newly_covered": new_ids,
            "new_voxels": int(new_voxels),
        }


def _is_integer(value) -> bool:
    if isinstance(value, np.ndarray):
        value = value.item() if value.ndim == 0 else value
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))
