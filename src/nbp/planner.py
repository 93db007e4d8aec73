"""Exploration planning from your own sensor: a policy driven by depth frames you capture.

In the benchmark the simulator (:class:`nbp.sim.env.ExplorationEnv`) renders the frames a policy
sees. On a robot, in another simulator or on a recorded sequence, something else captures them;
:class:`Planner` takes the simulator's place between that source and any policy that needs no
ground truth (``random``, ``fbe``, ``nbv-ig``, ``nbp``, ``nbp-rate``, ``nbp-rate-random-headings``,
``nbp-rate-gain-headings``, ``nbp-rate-gain-headings-frontier``, ``nbp-frontier``)::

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
is Z up (ROS) converts with :func:`nbp.pose.from_z_up` (its matrices and points),
:func:`nbp.pose.pose_from_z_up` (its start), :func:`nbp.pose.pose_to_z_up` (each target) and
:func:`nbp.pose.allowed_moves_from_z_up` (the moves its body can make). Each frame is checked
against the pose: its camera on the way from the pose to the target and looking between their
headings (a world-to-camera matrix, millimetres or a Z-up world fail from the first moves on);
a frame without depth within range warns; :meth:`Planner.next_pose` needs a frame first. Set
``config.agent`` to the robot: ``camera_height`` above the floor, the body's ``body_radius`` /
``body_below`` / ``body_above`` around the camera, ``move_step``. Fed the simulator's own frames,
the planner makes the decisions :func:`nbp.eval.episode.run_episode` makes (``tests/test_planner.py``).

The planner never ends an episode: the caller keeps its own step budget, and may stop earlier
when :attr:`Planner.done` says the policy sees nothing left to explore (FBE);
:attr:`Planner.planned_path` holds the points the policy means to pass on the way to its goal. FBE takes a pixel without
depth for "nothing within ``camera.max_range``" and clears its ray (``clear_no_return``, an FBE
option): right for a sensor whose only misses are far ones; pass ``clear_no_return=False`` for one
that also drops out on near or dark surfaces.

The shipped NBP checkpoint learnt with the ``aimdoom`` agent (1.5 m moves, camera 1.65 m above the
floor, 8 headings) on Doom-like levels: other moves, heights or surroundings run, outside what it
learnt; FBE has no such limit.
"""

from __future__ import annotations

import warnings

import numpy as np

from nbp.config import SimConfig
from nbp.errors import NbpError, NbpWarning
from nbp.mapping.reconstruction import VoxelReconstruction
from nbp.policies.base import EpisodeContext, Policy
from nbp.pose import Pose
from nbp.render.camera import backproject_fast, pixel_rays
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

        if config is not None and not isinstance(config, SimConfig):
            raise NbpError(f"config must be a SimConfig (nbp.config.sim_preset(...)), got {type(config).__name__}")
        self.config = config or SimConfig()
        if isinstance(policy, str):
            policy = make_policy(policy, **options)
        elif not isinstance(policy, Policy):
            raise NbpError(f"policy must be a policy name or a Policy object, got {policy!r}")
        elif options:
            raise NbpError("policy options go with a policy name, not with a Policy object")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
            raise NbpError(f"seed must be an integer, got {seed!r}")
        if policy.oracle:
            raise NbpError(f"policy {policy.name!r} is an oracle: it needs the scene's ground truth, which only "
                           "the simulator has (use nbp.sim.env.ExplorationEnv)")
        policy.check_config(self.config)
        self.policy = policy
        self.seed = int(seed)
        self.reconstruction = VoxelReconstruction(self.config.coverage.recon_voxel)
        self._rays = np.ascontiguousarray(pixel_rays(self.config.camera), dtype=np.float32)
        self.pose: Pose | None = None
        self.target: Pose | None = None
        self.steps = 0
        self._frames: list[Frame] = []
        self._blocked = False
        self._observed = False

    def reset(self, start: Pose) -> None:
        """Start an episode at ``start`` (world metres; ``y`` the camera's height, kept for the
        episode). The observations and the map of the previous episode are dropped."""
        n = self.config.agent.n_headings
        if not isinstance(start, Pose):
            raise NbpError(f"start must be an nbp.pose.Pose(x, y, z, heading), got {type(start).__name__}")
        try:
            values = np.array([start.x, start.y, start.z], dtype=float)
        except (TypeError, ValueError):
            values = np.array([np.nan])
        if not np.all(np.isfinite(values)):
            raise NbpError(f"start pose needs finite numbers for x, y, z: {start}")
        if isinstance(start.heading, bool) or not isinstance(start.heading, (int, np.integer)):
            raise NbpError(f"start heading must be an integer index in 0..{n - 1} (not an angle), got "
                           f"{start.heading!r}; nbp.pose.pose_from_z_up turns a yaw into a pose")
        if start.n_headings != n:
            raise NbpError(f"start pose counts {start.n_headings} headings, config.agent.n_headings is {n}")
        self.pose = Pose(float(values[0]), float(values[1]), float(values[2]), int(start.heading) % n, n)
        self.target = None
        self.steps = 0
        self._frames = []
        self._blocked = False
        self._observed = False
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
        with ``cam_to_world`` placing the sensor (its translation is where the rays start; its axes
        are not used)."""
        if self.pose is None:
            raise NbpError("call reset(start) before observe()")
        if (depth is None) == (points is None):
            raise NbpError("observe() takes either a depth image or world points, not both or neither")
        m = self._checked_matrix(cam_to_world, camera_axes=depth is not None)
        if depth is not None:
            cam = self.config.camera
            d = _numeric(depth, "depth")
            if not np.issubdtype(d.dtype, np.floating):
                raise NbpError(f"depth must be float metres, got {d.dtype} (millimetres? divide by 1000)")
            if d.ndim == 3 and d.shape[2] == 1:
                d = d[:, :, 0]
            if d.shape != (cam.height, cam.width):
                hint = " (transposed?)" if d.shape == (cam.width, cam.height) else ""
                raise NbpError(f"depth image has shape {d.shape} (rows, columns), the camera of the config gives "
                               f"({cam.height}, {cam.width}){hint}: set config.camera to your camera")
            d = d.astype(np.float32)
            d = np.where((d > 0) & (d <= cam.max_range), d, np.float32(np.nan))
            p = backproject_fast(np.ascontiguousarray(d.reshape(-1)), self._rays, m,
                                 self.config.coverage.pixel_stride)
        else:
            d = None
            p = _numeric(points, "points").astype(np.float32)
            if p.ndim != 2 or p.shape[1] != 3:
                raise NbpError(f"points must be (M, 3) world coordinates, got shape {p.shape}")
            p = np.ascontiguousarray(p[np.all(np.isfinite(p), axis=1)])
        if not len(p):
            what = (f"no pixel of the depth image within camera.max_range = {self.config.camera.max_range:g} m "
                    "(depth in millimetres? the sensor's code for invalid?)") if depth is not None \
                else "no finite point"
            warnings.warn(f"observe(): the frame has {what}: the map gets no surface from it (FBE takes its rays for "
                          "open space); fine only where the camera faced open space", NbpWarning, stacklevel=2)
        self.reconstruction.add(p)
        self._frames.append(Frame(d, m, p))
        self._observed = True

    def _checked_matrix(self, cam_to_world, camera_axes: bool) -> np.ndarray:
        """``cam_to_world`` as a float64 (4, 4), refusing what cannot be a camera-to-world matrix of
        this planner's world: the usual mix-ups (world-to-camera, OpenGL camera axes, a Z-up world,
        millimetres) each fail one of these checks. Without ``camera_axes`` (points given: only the
        sensor's position is used) its axes may be any."""
        if cam_to_world is None:
            raise NbpError("observe() needs the frame's cam_to_world (4, 4) matrix")
        m = _numeric(cam_to_world, "cam_to_world").astype(np.float64)
        if m.shape != (4, 4) or not np.all(np.isfinite(m)):
            raise NbpError(f"cam_to_world must be a finite (4, 4) matrix, got shape {m.shape}")
        r = m[:3, :3]
        if not (np.allclose(m[3], [0, 0, 0, 1], atol=1e-6) and np.allclose(r.T @ r, np.eye(3), atol=1e-3)
                and np.linalg.det(r) > 0):
            raise NbpError("cam_to_world is not a rigid transform (its 3 x 3 part must be a rotation, its last row "
                           "0 0 0 1)")
        if camera_axes and not r[1, 1] < 0:
            raise NbpError("cam_to_world's camera y axis does not point down in the world: nbp's world is Y up and "
                           "its camera axes are OpenCV's (x right, y down, z forward); an OpenGL camera or a Z-up "
                           "world? (nbp.pose.from_z_up converts the latter)")
        # Where and which way the frame can be: on the way from the pose to the target (at the start,
        # the reset pose), facing between their headings. A world-to-camera matrix, millimetres or a
        # Z-up world fail one of the two from the first frame on, near the origin too.
        a, b = self.pose, self.target or self.pose
        slack = 0.5 * self.config.agent.move_step + 0.25
        if _segment_distance(m[[0, 2], 3], a.xz, b.xz) > slack or abs(m[1, 3] - a.y) > 1.0:
            raise NbpError(f"the frame's camera is at {np.round(m[:3, 3], 2).tolist()}, the agent at "
                           f"{np.round(a.position, 2).tolist()}" + (f" going to {np.round(b.position, 2).tolist()}"
                                                                   if b is not a else "")
                           + f": frames come from the current pose or the way to the target (within {slack:.2f} m, "
                           "and 1 m of its height); cam_to_world given as world-to-camera, in millimetres, or in a "
                           "Z-up world?")
        turn = (b.yaw - a.yaw + np.pi) % (2 * np.pi) - np.pi
        if camera_axes and abs(turn) < np.pi - 1e-6:  # a half turn may go either way round
            step = 2 * np.pi / self.config.agent.n_headings
            yaw = np.arctan2(r[2, 2], r[0, 2])  # of the camera's forward axis; heading k looks along yaw k * step
            off = (yaw - a.yaw + np.pi) % (2 * np.pi) - np.pi  # from the pose's yaw, towards the target's
            beyond = max(-off, off - turn, 0.0) if turn >= 0 else max(off, turn - off, 0.0)
            if beyond > step:
                raise NbpError(f"the frame's camera looks along yaw {np.degrees(yaw):.0f} deg, the agent turns from "
                               f"{np.degrees(a.yaw):.0f} to {np.degrees(b.yaw):.0f} deg (heading k at k x "
                               f"{np.degrees(step):.0f} deg from +X towards +Z): cam_to_world given as world-to-camera, "
                               "or the heading counted the other way (a Z-up world? nbp.pose.from_z_up)")
        return m

    def report(self, reached: bool) -> None:
        """Say whether the robot made the last move of :meth:`next_pose` (``False``: it stayed
        where it was, turned to the asked heading). Not calling it means the move was made."""
        if self.target is None:
            raise NbpError("report() follows next_pose(): there is no move to report on")
        if not isinstance(reached, (bool, np.bool_)):
            raise NbpError(f"report(reached=...) takes True or False, got {reached!r}")
        self._blocked = not reached

    def next_pose(self, allowed_moves: np.ndarray | None = None) -> Pose:
        """Decide, and return the pose to go to: a lattice neighbour of the current pose along
        +-X or +-Z (or the pose itself) with a heading. ``allowed_moves``: ``(5,)`` bool, the moves
        stay, +X, -X, +Z, -Z the robot's body can make from here (a bump sensor or local costmap;
        default: all, the policy learns of walls from refused moves and from its map)."""
        if self.pose is None:
            raise NbpError("call reset(start) before next_pose()")
        if not self._observed:
            raise NbpError("next_pose() decides from what the camera saw: observe() the frame at the start first")
        if self.target is not None:
            t = self.target
            self.pose = Pose(self.pose.x, self.pose.y, self.pose.z, t.heading, t.n_headings) if self._blocked else t
            self.steps += 1
        if allowed_moves is None:
            allowed = np.ones(len(MOVES), dtype=bool)
        else:
            allowed = np.array(allowed_moves, dtype=bool).reshape(-1)  # a copy: the caller's array stays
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

    @property
    def planned_path(self) -> np.ndarray:
        """``(P, 2)`` float64 world x, z (metres) of the lattice points the policy means to pass
        after the last :meth:`next_pose`: that pose's point first, the goal last (to draw the plan,
        or to hand a local planner more than one step). ``(0, 2)`` when the policy follows no plan
        (``random``; FBE or NBP turning on the spot). The policy may change it at any decision."""
        if self.target is None:
            return np.zeros((0, 2))
        return self.policy.planned_path()

    @property
    def done(self) -> bool:
        """``True`` once the policy finds nothing left to explore in what it has seen (FBE: no
        reachable frontier after looking all round); ``next_pose`` then keeps the robot where it
        is. The learned policies always pick a goal and are never done: stop them on a budget."""
        return self.policy.done


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance (metres) of the point ``p`` ``(2,)`` from the segment ``a``-``b``."""
    ab = b - a
    t = 0.0 if not ab.any() else float(np.clip(np.dot(p - a, ab) / np.dot(ab, ab), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * ab)))


def _numeric(value, name: str) -> np.ndarray:
    a = np.asarray(value)
    if not (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
        raise NbpError(f"{name} must be a numeric array, got {type(value).__name__} of {a.dtype}")
    return a
