"""Frontier-based exploration (Yamauchi 1997), the paper's strong baseline.

The agent keeps a 2D occupancy grid of the moving plane from its own depth frames
(:class:`nbp.mapping.occupancy.OccupancyGrid`; a pixel without depth saw nothing within the
camera's range, and its ray clears cells too: ``clear_no_return``). Frontiers are known-free cells next to unknown
cells, grouped into 8-connected clusters (small ones dropped). The goal is the lattice point
nearest along the path (scipy Dijkstra over moves whose sweep crosses only known-free cells
clear of observed obstacles; if no frontier is reachable that way, also through unknown cells;
if still none, with ``clearance_slack`` less clearance from the walls) that lies within
``goal_radius`` of a frontier cluster and was not visited before. Along the path, each pose faces
the heading that sees most frontier cells. The goal is kept until reached, or until no frontier is
left near it; a refused move, or one the bump sensor (``allowed_moves``) refuses before it is made,
removes that edge and replans. With no reachable frontier the agent turns in place once, then stays.

Why the last tier: wall hits are binned into cells, so a wall that the body clears by a few
centimetres can look closer than ``body_radius`` on the grid. Next to a wall that is not aligned
with the grid (common in Doom maps) the agent's own cell then looks blocked, every plan fails and
the agent would stay there for the rest of the episode; the bump sensor makes a slightly
optimistic plan safe (a refused move costs one step and removes that edge).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from nbp.errors import NbpError
from nbp.mapping.occupancy import FREE, OCCUPIED, OccupancyGrid, no_return_ends
from nbp.policies.base import EpisodeContext, Policy
from nbp.policies.options import with_options
from nbp.lattice import Lattice, path_to, shortest_paths
from nbp.grid import GridFrame
from nbp.render.camera import pixel_rays
from nbp.sim.motion import MOVES, move_between


@dataclass
class FBEConfig:
    extent: float = 160.0  # side of the occupancy grid (m), centred on the start
    cell: float = 0.1
    rays_per_frame: int = 12000  # integrate about this many depth hits a frame (every n-th pixel)
    min_cluster_cells: int = 8  # frontier clusters smaller than this are noise
    goal_radius: float = 1.2  # a lattice point this close to a frontier cell serves it
    view_radius: float = 8.0  # frontier cells counted for choosing headings
    clearance_slack: float = 0.1  # wall clearance (m) the last-resort plan gives up: one cell
    # A pixel without depth saw nothing within camera.max_range: its ray clears the cells it crosses.
    # Exact in the simulator; turn it off for a sensor that also drops out on near or dark surfaces.
    clear_no_return: bool = True
    # The moves the bump sensor (info["allowed_moves"]) refuses from a point are never planned; off,
    # FBE learns of them only by bumping (a refused move costs a step), as before 2026-12-17.
    use_allowed_moves: bool = True


class FrontierPolicy(Policy):
    name = "fbe"
    reusable = True
    options_config = FBEConfig

    def __init__(self, config: FBEConfig | None = None, **options):
        """``config``, or single :class:`FBEConfig` fields as keywords (``goal_radius=2.0``)."""
        self.cfg = with_options(config or FBEConfig(), options, "fbe")

    def reset(self, context: EpisodeContext) -> None:
        super().reset(context)
        agent = context.config.agent
        self.step = agent.move_step
        self.n_headings = agent.n_headings
        self.radius = agent.body_radius
        n_pixels = context.config.camera.width * context.config.camera.height
        stride = max(1, n_pixels // self.cfg.rays_per_frame)
        self.grid = OccupancyGrid(context.start.xz, context.start.y, self.cfg.extent, self.cfg.cell,
                                  agent.body_below, agent.body_above, stride)
        # the pixels whose missing depth is used: about as many as the hits
        self._miss_pixels = np.arange(0, n_pixels, stride)
        self._miss_rays = pixel_rays(context.config.camera)[self._miss_pixels]
        self._max_range = context.config.camera.max_range
        self.lattice = Lattice(context.start.xz, self.step, int(self.cfg.extent / 2 / self.step) - 1)
        self.visited: set[int] = set()
        self.blocked_edges: set[tuple[int, int]] = set()
        self.path: list[int] = []
        self.goal: int | None = None
        self.idle_turns = 0
        self._last_target: int | None = None
        self._heading_offsets = self._sector_offsets()
        # per episode: plans made, and those that needed the last tier (reduced wall clearance)
        self.stats = {"plans": 0, "relaxed_plans": 0}

    # -- the decision ---------------------------------------------------------------------
    def act(self, obs: dict, info: dict) -> tuple[int, int]:
        self.observe(obs, info)
        return self.choose(obs["pose"])

    def observe(self, obs: dict, info: dict) -> None:
        """Update the map with a step's frames and bump sensor (``act`` = ``observe`` + ``choose``;
        a policy that moves the agent itself calls ``observe`` every step and ``moved_to`` after
        each move it makes, so that the map stays whole and a refused move is blamed on its edge)."""
        for frame in obs["frames"]:
            ends = None
            if self.cfg.clear_no_return and frame.depth is not None:
                ends = no_return_ends(frame.depth.reshape(-1)[self._miss_pixels], self._miss_rays,
                                      frame.cam_to_world, self._max_range)
            self.grid.integrate(frame.cam_to_world[:3, 3], frame.points, ends)
        pose = obs["pose"]
        here = self.lattice.node_of(pose.xz)
        self.grid.mark_free(pose.xz)
        self.visited.add(here)
        if info.get("blocked") and self._last_target is not None:
            self.blocked_edges.add((min(here, self._last_target), max(here, self._last_target)))
            self.path = []
        allowed = info.get("allowed_moves")
        if self.cfg.use_allowed_moves and allowed is not None:
            for m in np.flatnonzero(~np.asarray(allowed, dtype=bool)[1:]) + 1:
                there = self.lattice.node_of(pose.xz + MOVES[m] * self.step)
                edge = (min(here, there), max(here, there))
                if edge not in self.blocked_edges:
                    self.blocked_edges.add(edge)
                    if len(self.path) > 1 and self.path[0] == here and self.path[1] == there:
                        self.path = []  # the bump sensor already says no: plan again

    def moved_to(self, target_xz: np.ndarray | None) -> None:
        """Another policy sent the agent towards ``target_xz`` (world x, z; ``None``: stayed)."""
        self._last_target = None if target_xz is None else self.lattice.node_of(np.asarray(target_xz))
        self.path = []

    def refuse(self, from_xz: np.ndarray, to_xz: np.ndarray) -> None:
        """The move from ``from_xz`` to ``to_xz`` (world x, z) is blocked: never plan it again."""
        a, b = self.lattice.node_of(np.asarray(from_xz)), self.lattice.node_of(np.asarray(to_xz))
        self.blocked_edges.add((min(a, b), max(a, b)))
        self.path = []

    def choose(self, pose) -> tuple[int, int]:
        """The action from the current map: the next move towards the goal, and a heading."""
        here = self.lattice.node_of(pose.xz)
        self._set_window()
        frontier = self._frontier_clusters()
        goal_ok = self.goal is not None and self.goal != here and self._frontier_near(frontier, self.goal)
        if not (goal_ok and self.path and self.path[0] == here and len(self.path) > 1):
            self._replan(here, frontier)
        if not self.path or len(self.path) < 2:
            self._last_target = None
            self.idle_turns += 1
            heading = (pose.heading + 1) % self.n_headings if self.idle_turns <= self.n_headings else pose.heading
            return 0, heading
        self.idle_turns = 0
        nxt = self.path[1]
        self.path = self.path[1:]
        self._last_target = nxt
        move = move_between(self.lattice.xz[here], self.lattice.xz[nxt], self.step)
        return move, self._best_heading(self.lattice.xz[nxt], frontier, self.lattice.xz[nxt] - self.lattice.xz[here])


    def planned_path(self) -> np.ndarray:
        if len(self.path) < 1:
            return np.zeros((0, 2))
        return self.lattice.xz[np.asarray(self.path)].astype(np.float64)

    @property
    def done(self) -> bool:
        # choose() turns on the spot for n_headings idle decisions; one more without a frontier
        # means it has looked all round and still sees none.
        return self.idle_turns > self.n_headings

    # -- pieces ---------------------------------------------------------------------------
    def _set_window(self) -> None:
        """Work on the bounding box of the known cells (plus a margin): costs follow what was seen,
        not the size of the grid."""
        known = np.flatnonzero(self.grid.state.any(axis=1)), np.flatnonzero(self.grid.state.any(axis=0))
        f = self.grid.frame
        m = int(np.ceil((self.step + self.cfg.goal_radius) / f.cell)) + 2
        z0, z1 = max(known[0][0] - m, 0), min(known[0][-1] + m + 1, f.shape[0])
        x0, x1 = max(known[1][0] - m, 0), min(known[1][-1] + m + 1, f.shape[1])
        self.win = (slice(z0, z1), slice(x0, x1))
        self.win_frame = GridFrame(f.x0 + x0 * f.cell, f.z0 + z0 * f.cell, f.cell, (z1 - z0, x1 - x0))

    def _frontier_near(self, frontier: np.ndarray, node: int) -> bool:
        r = int(np.ceil(self.cfg.goal_radius / self.win_frame.cell))
        iz, ix = self.win_frame.to_index(self.lattice.xz[node])
        z0, x0 = max(iz - r, 0), max(ix - r, 0)
        patch = frontier[z0:iz + r + 1, x0:ix + r + 1]
        if patch.size == 0 or not patch.any():
            return False
        pz, px = np.nonzero(patch)
        d2 = (pz + z0 - iz) ** 2 + (px + x0 - ix) ** 2
        return bool(np.any(d2 * self.win_frame.cell**2 <= self.cfg.goal_radius**2))

    def _frontier_clusters(self) -> np.ndarray:
        """Frontier cells of clusters big enough, on the window: ``(wz, wx)`` bool."""
        f = self.grid.frontiers(self.win)
        labels, n = ndimage.label(f, structure=np.ones((3, 3), dtype=bool))
        if n == 0:
            return f
        sizes = np.bincount(labels.ravel())
        sizes[0] = 0
        return sizes[labels] >= self.cfg.min_cluster_cells

    def _near_frontier(self, frontier: np.ndarray) -> np.ndarray:
        """``(n_nodes,)`` bool: lattice nodes within ``goal_radius`` of a frontier cell."""
        if not frontier.any():
            return np.zeros(len(self.lattice.xz), dtype=bool)
        dist = ndimage.distance_transform_edt(~frontier) * self.win_frame.cell
        idx = self.win_frame.to_index(self.lattice.xz)
        inside = self.win_frame.inside(idx)
        out = np.zeros(len(idx), dtype=bool)
        out[inside] = dist[idx[inside][:, 0], idx[inside][:, 1]] <= self.cfg.goal_radius
        return out

    def _replan(self, here: int, frontier: np.ndarray) -> None:
        """Nearest unvisited lattice node serving a frontier, first over known-free cells only; if
        none is reachable that way, optimistically through unknown cells too (a refused move then
        removes the edge), so that a frontier seen through a doorway is still pursued; if still
        none, with ``clearance_slack`` less wall clearance (module docstring)."""
        state = self.grid.state[self.win]
        occupied = state == OCCUPIED
        wall_distance = np.full(state.shape, np.inf)
        if occupied.any():
            wall_distance = ndimage.distance_transform_edt(~occupied) * self.win_frame.cell
        far_from_walls = wall_distance > self.radius
        near = self._near_frontier(frontier)
        if self.visited:
            near[list(self.visited)] = False
        tiers = ((state == FREE) & far_from_walls, (state != OCCUPIED) & far_from_walls,
                 (state != OCCUPIED) & (wall_distance > self.radius - self.cfg.clearance_slack))
        self.stats["plans"] += 1
        for tier, clear in enumerate(tiers if near.any() else ()):
            graph = self.lattice.graph(clear, self.win_frame, self.blocked_edges)
            dist, pred = shortest_paths(graph, here)
            candidates = near & np.isfinite(dist)
            if candidates.any():
                ids = np.flatnonzero(candidates)
                self.goal = int(ids[np.argmin(dist[ids])])
                self.path = path_to(pred, here, self.goal)
                self.stats["relaxed_plans"] += int(tier == 2)
                return
        self.goal, self.path = None, []

    def _sector_offsets(self):
        cell = self.grid.frame.cell
        r = int(self.cfg.view_radius / cell)
        dz, dx = np.mgrid[-r:r + 1:3, -r:r + 1:3]
        keep = (dx**2 + dz**2 <= r * r) & ((dx != 0) | (dz != 0))
        dx, dz = dx[keep], dz[keep]
        ang = np.arctan2(dz, dx)
        sectors = []
        for h in range(self.n_headings):
            yaw = 2 * np.pi * h / self.n_headings
            diff = np.abs((ang - yaw + np.pi) % (2 * np.pi) - np.pi)
            sel = diff <= np.pi / 4  # about the camera's half horizontal field of view
            sectors.append((dz[sel], dx[sel]))
        return sectors

    def _best_heading(self, xz: np.ndarray, frontier: np.ndarray, motion: np.ndarray) -> int:
        iz, ix = self.win_frame.to_index(xz)
        nz, nx = frontier.shape
        scores = np.zeros(self.n_headings)
        for h, (dz, dx) in enumerate(self._heading_offsets):
            zz, xx = iz + dz, ix + dx
            ok = (zz >= 0) & (zz < nz) & (xx >= 0) & (xx < nx)
            scores[h] = frontier[zz[ok], xx[ok]].sum()
        motion_heading = int(np.round(np.arctan2(motion[1], motion[0]) / (2 * np.pi / self.n_headings))) % self.n_headings
        if scores.max() <= 0:
            return motion_heading
        best = np.flatnonzero(scores == scores.max())
        return int(motion_heading) if motion_heading in best else int(best[0])
