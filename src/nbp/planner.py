"""Exploration planning from your own sensor: a policy driven by depth frames you capture.

In the benchmark the simulator (:class:`nbp.sim.env.ExplorationEnv`) renders the frames a policy
sees. On a robot, in another simulator or on a recorded sequence, something else captures them;
:class:`Planner` takes the simulator's place between that source and any policy that needs no
ground truth (``random``, ``fbe``, ``nbp``, ``nbp-rate``, ``nbp-frontier``)::

    from nbp.config import sim_preset
    from nbp.planner import Planner
    from nbp.pose import Pose

    planner = Planner("nbp", sim_preset("aimdoom"))   # the camera of config.camera, the agent of config.agent
    planner.reset(Pose(x, y, z, heading))              # y: the camera's height in the world (Y up)
    planner.observe(depth, cam_to_world)               # the frame at the start
    while True:
        target = planner.next_pose()                   # a lattice neighbour (or here) and a heading
        ok = robot.go_to(target)                       # capture frames on the way, and at the target:
        for depth, cam_to_world in robot.frames():
            planner.observe(depth, cam_to_world)
        planner.report(reached=ok)                     # False: the robot could not make the move

Conventions are the simulator's (docs/conventions.md): metres, world Y up, the camera frame as
OpenCV's (x right, y down, z forward), z-depth. Positions live on a lattice of
``config.agent.move_step`` metres anchored at the start; headings are ``config.agent.n_headings``
yaw angles, heading ``k`` looking along ``(cos 2 pi k / n, 0, sin 2 pi k / n)``. A robot whose world
is Z up maps its points with ``(x, y, z) -> (x, z, -y)``. Fed the simulator's own frames, the
planner makes the decisions :func:`nbp.eval.episode.run_episode` makes (``tests/test_planner.py``).

The shipped NBP checkpoint learnt with the ``aimdoom`` agent (1.5 m moves, camera 1.65 m above the
floor, 8 headings) on Doom-like levels: other moves, heights or surroundings run, outside what it
learnt; FBE has no such limit.
"""

from __future__ import annotations

import numpy as np

from nbp.config import SimConfig
from nbp.errors import NbpError
from nbp.mapping.reconstruction import VoxelReconstruction
from nbp.policies.base import EpisodeContext, Policy
from nbp.pose import Pose
from nbp.sim.camera import backproject_fast, pixel_rays
from nbp.sim.env import Frame
from nbp.sim.motion import MOVES, moved


class Planner:
    """Drive ``policy`` (a name of :mod:`nbp.policies.registry` with its ``options``, or a
    :class:`nbp.policies.base.Policy`) with frames from outside the simulator.

    ``config`` describes the camera that took the depth images (``config.camera``: size, field of
    view, ``max_range``; ``config.coverage.pixel_stride``: every n-th pixel is used) and the agent
    (``config.agent``: move step, headings, body). ``seed`` seeds the policy (the random walk)."""

    def __init__(self, policy: str | Policy = "nbp", config: SimConfig | None = None, seed: int = 0, **options):
        from nbp.policies.registry import make_policy

        self.config = config or SimConfig()
        if isinstance(policy, str):
            policy = make_policy(policy, **options)
        elif options:
            raise NbpError("policy options go with a policy name, not with a Policy object")
        if policy.oracle:
            raise NbpError(f"policy {policy.name!r} is an oracle: it needs the scene's ground truth, which only "
                           "the simulator has (use nbp.sim.env.ExplorationEnv)")
        self.policy = policy
        self.seed = int(seed)
        self.reconstruction = VoxelReconstruction(self.config.coverage.recon_voxel)
        self._rays = np.ascontiguousarray(pixel_rays(self.config.camera), dtype=np.float32)
        self.pose: Pose | None = None
        self.target: Pose | None = None
        self.steps = 0
        self._frames: list[Frame] = []
        self._blocked = False

    def reset(self, start: Pose) -> None:
        """Start an episode at ``start`` (world metres; ``y`` the camera's height, kept for the
        episode). The observations and the map of the previous episode are dropped."""
        n = self.config.agent.n_headings
        values = np.array([start.x, start.y, start.z], dtype=float)
        if not np.all(np.isfinite(values)):
            raise NbpError(f"start pose has a non-finite coordinate: {start}")
        self.pose = Pose(float(start.x), float(start.y), float(start.z), int(start.heading) % n, n)
        self.target = None
        self.steps = 0
        self._frames = []
        self._blocked = False
        self.reconstruction.reset()
        self.policy.reset(EpisodeContext(config=self.config, start=self.pose, seed=self.seed,
                                         reconstruction=self.reconstruction))

    def observe(self, depth: np.ndarray | None = None, cam_to_world: np.ndarray | None = None,
                points: np.ndarray | None = None) -> None:
        """Add one frame taken since the last :meth:`next_pose` (or at the start).

        ``depth``: ``(H, W)`` z-depth in metres of the size of ``config.camera`` (NaN, infinite, 0 or
        negative = no depth; farther than ``camera.max_range`` dropped). ``cam_to_world``: ``(4, 4)``
        camera-to-world matrix of that frame (OpenCV camera axes, world Y up). Or, from a sensor
        that gives points (a lidar, a camera of another model): ``points`` ``(M, 3)`` world metres
        with ``cam_to_world`` placing the sensor (its translation is where the rays start)."""
        if self.pose is None:
            raise NbpError("call reset(start) before observe()")
        if cam_to_world is None:
            raise NbpError("observe() needs the frame's cam_to_world (4, 4) matrix")
        m = np.asarray(cam_to_world, dtype=np.float64)
        if m.shape != (4, 4) or not np.all(np.isfinite(m)):
            raise NbpError(f"cam_to_world must be a finite (4, 4) matrix, got shape {m.shape}")
        if (depth is None) == (points is None):
            raise NbpError("observe() takes either a depth image or world points, not both or neither")
        if depth is not None:
            cam = self.config.camera
            d = np.asarray(depth, dtype=np.float32)
            if d.shape != (cam.height, cam.width):
                raise NbpError(f"depth image is {d.shape[::-1] if d.ndim == 2 else d.shape} (W x H), the camera of "
                               f"the config is {cam.width} x {cam.height}: set config.camera to your camera")
            d = np.where((d > 0) & (d <= cam.max_range), d, np.float32(np.nan))
            p = backproject_fast(np.ascontiguousarray(d.reshape(-1)), self._rays, m,
                                 self.config.coverage.pixel_stride)
        else:
            d = None
            p = np.asarray(points, dtype=np.float32)
            if p.ndim != 2 or p.shape[1] != 3:
                raise NbpError(f"points must be (M, 3) world coordinates, got shape {p.shape}")
            p = np.ascontiguousarray(p[np.all(np.isfinite(p), axis=1)])
        self.reconstruction.add(p)
        self._frames.append(Frame(d, m, p))

    def report(self, reached: bool) -> None:
        """Say whether the robot made the last move of :meth:`next_pose` (``False``: it stayed
        where it was, turned to the asked heading). Not calling it means the move was made."""
        if self.target is None:
            raise NbpError("report() follows next_pose(): there is no move to report on")
        self._blocked = not reached

    def next_pose(self, allowed_moves: np.ndarray | None = None) -> Pose:
        """Decide, and return the pose to go to: a lattice neighbour of the current pose along
        +-X or +-Z (or the pose itself) with a heading. ``allowed_moves``: ``(5,)`` bool, the moves
        stay, +X, -X, +Z, -Z the robot's body can make from here (a bump sensor or local costmap;
        default: all, the policy learns of walls from refused moves and from its map)."""
        if self.pose is None:
            raise NbpError("call reset(start) before next_pose()")
        if self.target is not None:
            t = self.target
            self.pose = Pose(self.pose.x, self.pose.y, self.pose.z, t.heading, t.n_headings) if self._blocked else t
            self.steps += 1
        if allowed_moves is None:
            allowed = np.ones(len(MOVES), dtype=bool)
        else:
            allowed = np.asarray(allowed_moves, dtype=bool).reshape(-1)
            if allowed.shape != (len(MOVES),):
                raise NbpError(f"allowed_moves must be {len(MOVES)} booleans (stay, +X, -X, +Z, -Z), "
                               f"got shape {np.shape(allowed_moves)}")
            allowed[0] = True
        obs = {"frames": self._frames, "pose": self.pose}
        info = {"blocked": self._blocked, "allowed_moves": allowed, "step": self.steps}
        move, heading = self.policy.act(obs, info)
        self._frames = []
        self._blocked = False
        self.target = moved(self.pose, int(move), int(heading), self.config.agent.move_step)
        return self.target
