"""The classical next-best-view planner (``nbv-ig``): information gain counted by casting rays through
the agent's own 3D voxel map, on the receding horizon of the aerial exploration planners.

No learning, no ground truth. The agent keeps two maps built only from its depth frames:

- a 3D voxel map (:class:`VoxelMap`) of a height band around the floor under the start, each voxel
  unknown / free / occupied, updated by walking every (strided) depth ray through it: the voxels it
  crosses become free, the voxel of its hit occupied (occupied is sticky); a pixel without depth
  saw nothing within the camera's range, and its ray clears voxels up to that range;
- FBE's 2D occupancy grid of the moving plane (:class:`nbp.policies.fbe.FrontierPolicy`, composed),
  which plans the motion: lattice moves whose sweep crosses known-free cells clear of observed
  obstacles by the body radius, never a move the bump sensor (``info["allowed_moves"]``) refused.

A decision: the candidate views are the lattice points reachable within ``horizon`` moves on that
plan graph (the agent's own point too: turning on the spot takes a step as well), each with every
heading. The gain of a view is the number of distinct unknown voxels its strided camera rays cross
before their first occupied voxel, up to ``gain_range`` (z-depth). Score (``score``):
``gain x exp(-distance_weight x path metres)`` (``discounted``, the receding-horizon rule, the
default) or gain per move (``rate``); the agent's own point counts as one move. The agent makes the
first move of the best candidate's path and decides again at the next step; on the way it faces the
heading with most gain at the point it reaches. When no candidate gains ``min_gain`` voxels, the
decision goes to FBE's nearest frontier (over its tiers: known free, then through unknown cells,
then with less wall clearance), so that the agent does not stall in a seen neighbourhood.

Why these choices: docs/baselines.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from scipy import ndimage

from nbp.errors import NbpError
from nbp.lattice import path_to, shortest_paths
from nbp.mapping.occupancy import FREE, OCCUPIED, UNKNOWN, no_return_ends
from nbp.policies.base import EpisodeContext, Policy
from nbp.policies.fbe import FBEConfig, FrontierPolicy
from nbp.policies.options import with_options
from nbp.pose import camera_to_world
from nbp.render.camera import pixel_rays
from nbp.sim.motion import move_between

#: At most this many voxels in a map (1 byte each, plus 4 for the gain's marks): a mistyped
#: ``voxel`` or ``extent`` is refused in one line instead of filling the memory.
MAX_VOXELS = 200_000_000
SCORES = ("discounted", "rate")


@dataclass(frozen=True)
class NBVConfig:
    """Every setting of ``nbv-ig``. Metres unless named otherwise."""

    voxel: float = 0.25  # side of a voxel of the 3D map
    extent: float = 160.0  # side of the map's square footprint, centred on the start (as FBE's grid)
    band_below: float = 1.0  # the map spans from this far below the floor under the start ...
    band_above: float = 4.0  # ... to this far above it
    rays_per_frame: int = 12000  # depth rays integrated a frame (every n-th pixel), as FBE
    gain_rays: int = 600  # about this many rays cast per candidate view: a regular subgrid of the camera's pixels
    gain_range: float = 10.0  # z-depth up to which a candidate ray counts unknown voxels (<= camera.max_range)
    horizon: int = 2  # candidates: lattice points within this many moves
    score: str = "discounted"  # "discounted": gain x exp(-distance_weight x metres); "rate": gain per move
    distance_weight: float = 0.2  # lambda of "discounted", per metre of path
    min_gain: int = 300  # a best view gaining fewer unknown voxels than this hands the decision to FBE's frontier
    # A pixel without depth saw nothing within camera.max_range: its ray clears both maps (as FBE's option).
    clear_no_return: bool = True
    # The moves the bump sensor refuses are never planned (as FBE's option).
    use_allowed_moves: bool = True

    def __post_init__(self):
        for name in ("voxel", "extent", "gain_range"):
            if not 0 < getattr(self, name) < math.inf:
                raise NbpError(f"nbv-ig: {name} must be positive and finite, got {getattr(self, name)}")
        for name in ("band_below", "band_above", "distance_weight"):
            if not 0 <= getattr(self, name) < math.inf:
                raise NbpError(f"nbv-ig: {name} must be a finite number >= 0, got {getattr(self, name)}")
        if self.band_below + self.band_above < self.voxel:
            raise NbpError(f"nbv-ig: the height band ({self.band_below} + {self.band_above} m) must hold at least "
                           f"one voxel of {self.voxel} m")
        for name, lo in (("rays_per_frame", 1), ("gain_rays", 1), ("horizon", 1), ("min_gain", 0)):
            if getattr(self, name) < lo:
                raise NbpError(f"nbv-ig: {name} must be at least {lo}, got {getattr(self, name)}")
        if self.score not in SCORES:
            raise NbpError(f"nbv-ig: score must be one of {', '.join(SCORES)}, got {self.score!r}")
        side = math.ceil(self.extent / self.voxel)
        layers = round((self.band_below + self.band_above) / self.voxel)
        if side * side * layers > MAX_VOXELS:
            raise NbpError(f"nbv-ig: a map of {self.extent} m at {self.voxel} m voxels over {layers} layers has "
                           f"{side * side * layers:.3g} voxels (at most {MAX_VOXELS:.0e}): larger voxels or a "
                           "smaller extent")


# -- ray traversal through the voxel map ----------------------------------------------------------
@numba.njit(cache=True)
def _traverse(state, p, d, t_end, stop_at_occupied, out):
    """The voxels a ray crosses, in order (Amanatides & Woo's traversal): from ``p`` (voxel units,
    ``(x, y, z)`` relative to the map's corner) along ``d`` (voxel units per unit of ``t``) for
    ``t`` in ``[0, t_end)``, until it leaves the map, or after the first occupied voxel when
    ``stop_at_occupied``. Writes flat indices into ``out`` (long enough for ``nx + ny + nz``) and
    returns how many."""
    ny, nz, nx = state.shape
    ix, iy, iz = int(math.floor(p[0])), int(math.floor(p[1])), int(math.floor(p[2]))
    inf = np.inf
    sx = 1 if d[0] > 0 else (-1 if d[0] < 0 else 0)
    sy = 1 if d[1] > 0 else (-1 if d[1] < 0 else 0)
    sz = 1 if d[2] > 0 else (-1 if d[2] < 0 else 0)
    # t of the next boundary along each axis, and t between two boundaries
    tx = ((ix + 1 if sx > 0 else ix) - p[0]) / d[0] if sx != 0 else inf
    ty = ((iy + 1 if sy > 0 else iy) - p[1]) / d[1] if sy != 0 else inf
    tz = ((iz + 1 if sz > 0 else iz) - p[2]) / d[2] if sz != 0 else inf
    dtx = abs(1.0 / d[0]) if sx != 0 else inf
    dty = abs(1.0 / d[1]) if sy != 0 else inf
    dtz = abs(1.0 / d[2]) if sz != 0 else inf
    flat = state.ravel()
    n = 0
    while 0 <= ix < nx and 0 <= iy < ny and 0 <= iz < nz and n < out.shape[0]:
        j = (iy * nz + iz) * nx + ix
        out[n] = j
        n += 1
        if stop_at_occupied and flat[j] == 2:
            break
        if tx <= ty and tx <= tz:
            if tx >= t_end:
                break
            ix += sx
            tx += dtx
        elif ty <= tz:
            if ty >= t_end:
                break
            iy += sy
            ty += dty
        else:
            if tz >= t_end:
                break
            iz += sz
            tz += dtz
    return n


@numba.njit(cache=True)
def _integrate(state, corner, voxel, camera, ends, stride, hits):
    """Walk the rays from ``camera`` (3,) world to every ``stride``-th of ``ends`` (M, 3) world:
    the voxels crossed become free unless occupied; with ``hits`` the end's voxel becomes occupied."""
    ny, nz, nx = state.shape
    flat = state.ravel()
    out = np.empty(nx + ny + nz + 3, dtype=np.int64)
    p = np.empty(3)
    d = np.empty(3)
    for a in range(3):
        p[a] = (camera[a] - corner[a]) / voxel
    for k in range(0, ends.shape[0], stride):
        for a in range(3):
            d[a] = (ends[k, a] - corner[a]) / voxel - p[a]
        ex = int(math.floor((ends[k, 0] - corner[0]) / voxel))
        ey = int(math.floor((ends[k, 1] - corner[1]) / voxel))
        ez = int(math.floor((ends[k, 2] - corner[2]) / voxel))
        inside = hits and 0 <= ex < nx and 0 <= ey < ny and 0 <= ez < nz
        end = (ey * nz + ez) * nx + ex if inside else -1  # the voxel to occupy; a ray without a return has none
        n = _traverse(state, p, d, 1.0, False, out)
        for i in range(n):
            j = out[i]
            if j != end and flat[j] == 0:
                flat[j] = 1
        if inside:
            flat[end] = 2


@numba.njit(cache=True)
def _view_gains(state, marks, mark, corner, voxel, positions, directions, t_end, weights, weighted, gains):
    """``gains[v, h]`` = distinct unknown voxels crossed by the rays ``directions[h]`` (R, 3) world
    (z-depth 1 per unit of ``t``) from ``positions[v]`` (3,) world, before their first occupied
    voxel and for ``t < t_end``; with ``weighted``, the sum of those voxels' ``weights`` (same
    shape as ``state``) instead of their number. ``marks`` (same shape as ``state``) int32
    remembers which view counted a voxel last (``mark`` onwards): no clearing between views.
    Returns the next mark."""
    ny, nz, nx = state.shape
    flat = state.ravel()
    seen = marks.ravel()
    w = weights.ravel()
    out = np.empty(nx + ny + nz + 3, dtype=np.int64)
    p = np.empty(3)
    d = np.empty(3)
    for v in range(positions.shape[0]):
        for a in range(3):
            p[a] = (positions[v, a] - corner[a]) / voxel
        for h in range(directions.shape[0]):
            mark += 1
            g = 0.0
            for r in range(directions.shape[1]):
                for a in range(3):
                    d[a] = directions[h, r, a] / voxel
                n = _traverse(state, p, d, t_end, True, out)
                for i in range(n):
                    j = out[i]
                    if flat[j] == 0 and seen[j] != mark:
                        seen[j] = mark
                        g += w[j] if weighted else 1.0
            gains[v, h] = g
    return mark


class VoxelMap:
    """``state``: ``(ny, nz, nx)`` uint8 UNKNOWN / FREE / OCCUPIED (the codes of
    :mod:`nbp.mapping.occupancy`); ``state[iy]`` is a 2D grid ``[iz, ix]`` as everywhere in nbp.

    ``centre_xz``: the start (m) lies on the centre of a voxel in the middle of the footprint;
    ``floor_y``: the floor under it lies on the centre of a layer, ``below`` / ``above`` metres of
    layers under / over it. ``extent``: side of the square footprint (m); ``voxel``: side (m).
    Centring them so puts the axis-aligned walls and floors of maps built on a grid of the voxel's
    multiple inside one layer of voxels, not on a boundary that rounding splits over two.
    """

    def __init__(self, centre_xz: np.ndarray, floor_y: float, extent: float, voxel: float, below: float,
                 above: float):
        n = int(math.ceil(extent / voxel))
        n_below = int(round(below / voxel))
        ny = max(1, int(round((below + above) / voxel)))
        self.voxel = float(voxel)
        self.corner = np.array([centre_xz[0] - (n // 2 + 0.5) * voxel, floor_y - (n_below + 0.5) * voxel,
                                centre_xz[1] - (n // 2 + 0.5) * voxel], dtype=np.float64)
        self.state = np.zeros((ny, n, n), dtype=np.uint8)
        self._marks = np.zeros(self.state.shape, dtype=np.int32)
        self._mark = 0

    def index(self, points: np.ndarray) -> np.ndarray:
        """``(..., 3)`` world x, y, z -> ``(..., 3)`` int64 ``(iy, iz, ix)``; may fall outside."""
        i = np.floor((np.asarray(points, dtype=np.float64) - self.corner) / self.voxel).astype(np.int64)
        return i[..., [1, 2, 0]]

    def integrate(self, camera: np.ndarray, points: np.ndarray | None, stride: int = 1,
                  open_ends: np.ndarray | None = None) -> None:
        """Add one frame: ``camera`` ``(3,)`` world, ``points`` ``(M, 3)`` float32 world hits
        (every ``stride``-th), ``open_ends`` ``(K, 3)`` the far ends of rays without a return."""
        c = np.asarray(camera, dtype=np.float64)
        for pts, s, hits in ((points, stride, True), (open_ends, 1, False)):
            if pts is not None and len(pts):
                _integrate(self.state, self.corner, self.voxel, c, np.ascontiguousarray(pts, dtype=np.float64),
                           int(s), hits)

    def gains(self, positions: np.ndarray, directions: np.ndarray, t_end: float,
              weights: np.ndarray | None = None) -> np.ndarray:
        """``(V, H)`` int64: the information gain of a view at each of ``positions`` ``(V, 3)``
        world with each ray bundle ``directions`` ``(H, R, 3)`` world (z-depth 1 per unit:
        camera rays of :func:`nbp.render.camera.pixel_rays` turned into the world): distinct
        unknown voxels the rays cross before their first occupied voxel, up to z-depth ``t_end``.
        ``weights`` (float32, the shape of ``state``): ``(V, H)`` float64, the sum of those voxels'
        weights instead of their number (the ``scone`` policy's: each voxel's predicted surface probability)."""
        positions = np.ascontiguousarray(np.atleast_2d(positions), dtype=np.float64)
        directions = np.ascontiguousarray(directions, dtype=np.float64)
        out = np.zeros((len(positions), len(directions)), dtype=np.float64)
        weighted = weights is not None
        if weighted and weights.shape != self.state.shape:
            raise ValueError(f"weights of shape {weights.shape}, the map's is {self.state.shape}")
        w = np.ascontiguousarray(weights, dtype=np.float32) if weighted else np.zeros((1, 1, 1), np.float32)
        if self._mark > np.iinfo(np.int32).max - len(out.ravel()) - 1:  # the marks would wrap: start afresh
            self._marks[:] = 0
            self._mark = 0
        self._mark = _view_gains(self.state, self._marks, self._mark, self.corner, self.voxel, positions,
                                 directions, float(t_end), w, weighted, out)
        return out if weighted else out.astype(np.int64)  # counts: exact in float64


class ViewGains:
    """The information gain of candidate views from the agent's own frames: ``nbv-ig``'s voxel map
    (:class:`VoxelMap`, of ``cfg``'s extent, voxel and height band, centred on the episode's start)
    and its view rays (about ``cfg.gain_rays`` of the camera's pixels, turned to each of the agent's
    headings), for any policy that ranks views by the unknown voxels they would see (``nbv-ig``,
    ``scone``, NBP's ``headings="gain"``).

    ``map``: the :class:`VoxelMap`; ``directions``: ``(n_headings, R, 3)`` world directions of the
    view rays (z-depth 1 per unit); ``gain_range``: z-depth (m) up to which a ray counts."""

    def __init__(self, cfg: NBVConfig, context: EpisodeContext):
        agent, cam = context.config.agent, context.config.camera
        self.clear_no_return = cfg.clear_no_return
        self.map = VoxelMap(context.start.xz, context.start.y - agent.camera_height, cfg.extent, cfg.voxel,
                            cfg.band_below, cfg.band_above)
        n_pixels = cam.width * cam.height
        self._stride = max(1, n_pixels // cfg.rays_per_frame)
        self._miss_pixels = np.arange(0, n_pixels, self._stride)
        rays = pixel_rays(cam)
        self._miss_rays = rays[self._miss_pixels]
        self._max_range = cam.max_range
        sub = view_rays(rays.reshape(cam.height, cam.width, 3), cfg.gain_rays)
        turns = [camera_to_world(np.zeros(3), 2 * np.pi * h / agent.n_headings)[:3, :3]
                 for h in range(agent.n_headings)]
        self.directions = np.stack([sub @ r.T for r in turns])
        self.gain_range = min(cfg.gain_range, cam.max_range)

    def observe(self, frames) -> None:
        """Integrate a step's frames (their ``points``, ``cam_to_world`` and ``depth``)."""
        for frame in frames:
            ends = None
            if self.clear_no_return and frame.depth is not None:
                ends = no_return_ends(frame.depth.reshape(-1)[self._miss_pixels], self._miss_rays,
                                      frame.cam_to_world, self._max_range)
            self.map.integrate(frame.cam_to_world[:3, 3], frame.points, self._stride, ends)

    def gains(self, positions: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
        """``(V, n_headings)``: :meth:`VoxelMap.gains` of the views at ``positions`` ``(V, 3)`` world."""
        return self.map.gains(positions, self.directions, self.gain_range, weights)


class NBVPolicy(Policy):
    """``nbv-ig``: the module docstring; ``config`` or single :class:`NBVConfig` fields as keywords."""

    name = "nbv-ig"
    reusable = True
    options_config = NBVConfig

    def __init__(self, config: NBVConfig | None = None, **options):
        self.cfg = with_options(config or NBVConfig(), options, self.name)

    def reset(self, context: EpisodeContext) -> None:
        super().reset(context)
        cfg, agent = self.cfg, context.config.agent
        self.step = agent.move_step
        self.n_headings = agent.n_headings
        self.radius = agent.body_radius
        # FBE's 2D map, lattice and bump-sensor memory plan the moves; its frontier rule is the fallback.
        self.fbe = FrontierPolicy(FBEConfig(extent=cfg.extent, rays_per_frame=cfg.rays_per_frame,
                                            clear_no_return=cfg.clear_no_return,
                                            use_allowed_moves=cfg.use_allowed_moves))
        self.fbe.reset(context)
        self.lattice = self.fbe.lattice
        self.views = ViewGains(cfg, context)
        self.path: list[int] = []
        self.fallback = False
        self.last_gains: dict[int, np.ndarray] = {}  # node -> (n_headings,) gains of the last decision
        self.stats = {"decisions": 0, "fallbacks": 0, "turns_in_place": 0, "best_gain_sum": 0}

    # -- the decision ---------------------------------------------------------------------
    def act(self, obs: dict, info: dict) -> tuple[int, int]:
        self.observe(obs, info)
        return self.choose(obs["pose"])

    def observe(self, obs: dict, info: dict) -> None:
        """Both maps from a step's frames; the bump sensor and refused moves into FBE's memory."""
        self.views.observe(obs["frames"])
        self.fbe.observe(obs, info)

    def choose(self, pose) -> tuple[int, int]:
        """The action from the current maps: the first move of the best candidate view's path."""
        here = self.lattice.node_of(pose.xz)
        self.stats["decisions"] += 1
        nodes, moves, pred = self._candidates(here)
        positions = np.column_stack([self.lattice.xz[nodes, 0], np.full(len(nodes), pose.y),
                                     self.lattice.xz[nodes, 1]])
        gains = self.view_gains(positions, pose)
        self.last_gains = dict(zip(nodes.tolist(), gains))
        steps = np.maximum(moves, 1)[:, None]  # turning on the spot takes a step too
        if self.cfg.score == "discounted":
            score = gains * np.exp(-self.cfg.distance_weight * self.step * steps)
        else:
            score = gains / steps
        best = np.unravel_index(int(np.argmax(score)), score.shape)
        goal, heading = int(nodes[best[0]]), int(best[1])
        if gains[best] < self.cfg.min_gain:
            return self._fall_back(pose)
        self.fallback = False
        self.fbe.idle_turns = 0
        self.stats["best_gain_sum"] += gains[best].item()  # an int for counts, a float for weighted gains
        if goal == here:
            self.path = []
            self.stats["turns_in_place"] += 1
            self.fbe.moved_to(None)
            return 0, heading
        path = path_to(pred, here, goal)
        nxt = path[1]
        if nxt != goal:  # on the way: the view with most gain where the move ends
            heading = int(np.argmax(self.last_gains[nxt]))
        self.path = path[1:]
        self.fbe.moved_to(self.lattice.xz[nxt])
        return move_between(self.lattice.xz[here], self.lattice.xz[nxt], self.step), heading

    def view_gains(self, positions: np.ndarray, pose) -> np.ndarray:
        """``(C, n_headings)``: the gain of every candidate view (``positions`` ``(C, 3)`` world, each
        heading): the unknown voxels their rays cross (:meth:`VoxelMap.gains`). A subclass weighs
        them (``scone``)."""
        return self.views.gains(positions)

    def _fall_back(self, pose) -> tuple[int, int]:
        """FBE's nearest frontier (or its turn on the spot / stay when it has none)."""
        self.fallback = True
        self.stats["fallbacks"] += 1
        move, heading = self.fbe.choose(pose)
        self.path = []
        return move, heading

    def _candidates(self, here: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Lattice nodes within ``horizon`` moves of ``here`` over known-free cells clear of
        observed obstacles by the body radius, without the refused edges (FBE's first tier):
        ``(nodes (C,) int, moves (C,) int, predecessors)``; ``here`` is always among them."""
        fbe = self.fbe
        fbe._set_window()  # FBE's window: the known cells plus a margin
        state = fbe.grid.state[fbe.win]
        occupied = state == OCCUPIED
        wall_distance = np.full(state.shape, np.inf)
        if occupied.any():
            wall_distance = ndimage.distance_transform_edt(~occupied) * fbe.win_frame.cell
        clear = (state == FREE) & (wall_distance > self.radius)
        graph = self.lattice.graph(clear, fbe.win_frame, fbe.blocked_edges)
        dist, pred = shortest_paths(graph, here)
        moves = np.round(dist / self.step)
        near = np.isfinite(dist) & (moves <= self.cfg.horizon)
        near[here] = True
        nodes = np.flatnonzero(near)
        return nodes, np.where(nodes == here, 0, moves[nodes]).astype(np.int64), pred

    def planned_path(self) -> np.ndarray:
        if self.fallback:
            return self.fbe.planned_path()
        if not self.path:
            return np.zeros((0, 2))
        return self.lattice.xz[np.asarray(self.path)].astype(np.float64)

    @property
    def done(self) -> bool:
        # No view nearby gains anything and FBE, looking all round, found no frontier either.
        return self.fallback and self.fbe.done


def view_rays(rays: np.ndarray, count: int) -> np.ndarray:
    """``(R, 3)`` camera-frame directions (z = 1) of a regular subgrid of about ``count`` of the
    camera's pixels ``rays`` ``(H, W, 3)`` (:func:`nbp.render.camera.pixel_rays` reshaped): every
    ``s``-th row and column, centred in the image, ``s`` the same on both axes (square pixels)."""
    h, w = rays.shape[:2]
    s = max(1, int(math.ceil(math.sqrt(h * w / count))))
    r0, c0 = (h - 1 - (h - 1) // s * s) // 2, (w - 1 - (w - 1) // s * s) // 2
    return np.ascontiguousarray(rays[r0::s, c0::s].reshape(-1, 3))
