"""What an NBP agent knows of the scene from its own observations, and the traversability part:
the lattice graph planning may use.

:class:`Knowledge` keeps, over an episode, the encoder's sub-voxels of the observed points, the
cells the camera's rays crossed at body height (:class:`nbp.mapping.occupancy.OccupancyGrid`),
the trajectory, the lattice points stood on, the moves found blocked and the moves the bump sensor
allowed. :func:`planning_graph` turns a predicted obstacle map and that knowledge (or, for the
oracles, the scene's free space) into the graph of allowed moves of the window's lattice.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from nbp.lattice import lattice_coords
from nbp.mapping.occupancy import FREE, OccupancyGrid
from nbp.mapping.projection import SubVoxels, encode_state, window_centres
from nbp.model.planning import clear_segments, freespace_graph, map_graph
from nbp.sim.motion import MOVES


class Knowledge:
    """The agent's observations in one episode (``cfg``: the model's :class:`ModelConfig`;
    ``context``: the episode's :class:`nbp.policies.base.EpisodeContext`)."""

    def __init__(self, cfg, context, observed_free: bool, max_frame_points: int):
        agent = context.config.agent
        self.cfg, self.context, self.agent, self.step = cfg, context, agent, agent.move_step
        self.max_frame_points = int(max_frame_points)
        self.voxels = SubVoxels(cfg) if cfg.density_sub > 0 else None
        self.occupancy = OccupancyGrid(np.array([context.start.x, context.start.z]), context.start.y,
                                       below=agent.body_below, above=agent.body_above) if observed_free else None
        self.trajectory: list[np.ndarray] = []
        self.blocked: list[tuple[np.ndarray, np.ndarray]] = []  # moves found blocked (world a -> b)
        self.visited: set[tuple[int, int]] = set()  # lattice points stood on, in move_step units
        self.allowed_from: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}  # point -> (xz, allowed moves)

    def key(self, xz: np.ndarray) -> tuple[int, int]:
        """Lattice coordinates (move_step units from the start) of world ``xz``."""
        s = self.context.start
        i, j = lattice_coords(xz, (s.x, s.z), self.step)[0]
        return (int(i), int(j))

    def observe(self, obs: dict, info: dict, remember_allowed: bool) -> np.ndarray:
        """Integrate a step's frames and where the agent stands; returns the ``(5,)`` bool moves
        the bump sensor allows here (all when ``info`` has none)."""
        here = np.array([obs["pose"].x, obs["pose"].z])
        for f in obs["frames"]:
            if self.voxels is not None:
                self.voxels.add(f.points[:: max(1, len(f.points) // max(1, self.max_frame_points))])
            if self.occupancy is not None:
                self.occupancy.integrate(f.cam_to_world[:3, 3], f.points)
        if not self.trajectory or not np.allclose(self.trajectory[-1], here):
            self.trajectory.append(here)
        self.visited.add(self.key(here))
        allowed = np.asarray(info.get("allowed_moves", np.ones(len(MOVES), dtype=bool)), dtype=bool)
        if remember_allowed and "allowed_moves" in info:
            self.allowed_from[self.key(here)] = (here.copy(), allowed.copy())
        return allowed

    def observed_points(self) -> np.ndarray:
        """``(n, 3)`` float32 world points observed so far (the sub-voxels' points)."""
        if self.voxels is not None:
            return self.voxels.points()
        rec = self.context.reconstruction
        return rec.points if rec is not None else np.zeros((0, 3), np.float32)

    def encode(self, pose) -> np.ndarray:
        """The encoder input ``(K+1, S, S)`` of the model (:func:`nbp.mapping.projection.encode_state`)
        for the agent at ``pose``: the sub-voxels' centres (or the reconstruction's points) and the
        trajectory so far."""
        raw = self.voxels is not None
        points = self.voxels.points() if raw else self.context.reconstruction.points
        return encode_state(points, np.array(self.trajectory), pose.y, self.agent.camera_height, self.cfg, raw=raw)

    def clear_map(self, pose, here: np.ndarray, prob: np.ndarray, allowed: np.ndarray, threshold: float,
                  remember_allowed: bool) -> tuple[np.ndarray, np.ndarray]:
        """``(clear, known)`` ``(O, O)`` bool: where planning may go (predicted obstacle probability
        ``prob`` <= ``threshold``, or known free), and where the agent knows the floor is free (rays
        crossed the cell at body height, it walked there, the bump sensor allows it). A cell whose
        centre lies within the body radius of an observed point in the body's height band is never
        clear (cells holding such points, grown by the radius in whole cells, closed doorways the
        body fits through: docs/experiments.md, "Hard")."""
        cfg, size = self.cfg, prob.shape[0]
        centres = window_centres(here, cfg.extent, size)
        clear = prob <= threshold
        known = np.zeros((size, size), dtype=bool)
        if self.occupancy is not None:  # cells the rays crossed at body height
            occ = self.occupancy
            idx = occ.frame.to_index(centres)
            inside = occ.frame.inside(idx)
            known[inside] = occ.state[idx[inside][:, 0], idx[inside][:, 1]] == FREE
        clear |= known
        pts = self.observed_points()
        if len(pts):
            band = (pts[:, 1] >= pose.y - self.agent.body_below) & (pts[:, 1] <= pose.y + self.agent.body_above)
            hit = near_points(pts[band][:, [0, 2]], centres, self.agent.body_radius)
            clear &= ~hit
            known &= ~hit
        traj = np.array(self.trajectory)
        if len(traj) > 1:
            clear_segments(known, here, cfg.extent, traj[:-1], traj[1:])
        # The moves the bump sensor allows here, and (remember_allowed) those it allowed wherever the
        # agent stood: a doorway the model calls a wall stays open once the agent stood next to it.
        starts, ends = [here], [here]
        sensed = list(self.allowed_from.values()) if remember_allowed else []
        for xz, ok in [(here, allowed)] + sensed:
            for m in range(1, len(MOVES)):
                if ok[m]:
                    starts.append(xz)
                    ends.append(xz + MOVES[m] * self.step)
        clear_segments(known, here, cfg.extent, np.array(starts), np.array(ends))
        return clear | known, known

    def blocked_edges(self, lat, allowed: np.ndarray, here: np.ndarray) -> set:
        """Lattice edges ``(i, j)`` found blocked, and those the bump sensor refuses from here."""
        out = set()
        for a, b in self.blocked:
            i, j = lat.node_of(a), lat.node_of(b)
            if np.allclose(lat.xz[i], a, atol=1e-3) and np.allclose(lat.xz[j], b, atol=1e-3):
                out.add((i, j))
        src = lat.node_of(here)
        for m in range(1, len(MOVES)):
            if not allowed[m]:
                out.add((src, lat.node_of(here + MOVES[m] * self.step)))
        return out


def near_points(points_xz: np.ndarray, centres: np.ndarray, radius: float) -> np.ndarray:
    """``centres.shape[:-1]`` bool: whether each point of ``centres`` ``(..., 2)`` lies within
    ``radius`` metres of one of ``points_xz`` ``(n, 2)`` (world x, z)."""
    flat = centres.reshape(-1, 2)
    # Only the points that can be that near one of the centres go into the tree (the map holds the
    # whole episode's points, a window only those around the agent).
    lo, hi = flat.min(axis=0) - radius, flat.max(axis=0) + radius
    points_xz = points_xz[((points_xz >= lo) & (points_xz <= hi)).all(axis=1)]
    if not len(points_xz):
        return np.zeros(centres.shape[:-1], dtype=bool)
    distance, _ = cKDTree(points_xz).query(flat, distance_upper_bound=radius)
    return (distance < radius).reshape(centres.shape[:-1])


def true_free_window(free, center_xz: np.ndarray, extent: float, size: int) -> np.ndarray:
    """``(size, size)`` bool: the cells of the ``extent``-metre window around ``center_xz`` that lie in
    a scene's ground-truth reachable free space ``free`` (outside its grid: not free)."""
    return free.is_free(window_centres(center_xz, extent, size))


def planning_graph(kind: str, knowledge: Knowledge, lat, pose, here: np.ndarray, prob: np.ndarray,
                   allowed: np.ndarray, threshold: float, remember_allowed: bool, scene=None):
    """The traversability part (:data:`nbp.policies.nbp.config.TRAVERSABILITY`): the lattice graph of
    the moves planning may take. ``prob``: ``(O, O)`` predicted obstacle probabilities; ``scene``:
    the scene, for the oracle kinds."""
    if kind == "true":
        return freespace_graph(lat, scene.free)
    blocked = knowledge.blocked_edges(lat, allowed, here)
    clear, _ = knowledge.clear_map(pose, here, prob, allowed, threshold, remember_allowed)
    extent = knowledge.cfg.extent
    if kind == "no-false-free":
        clear = clear & true_free_window(scene.free, here, extent, clear.shape[0])
    elif kind == "no-missed-free":
        clear = clear | true_free_window(scene.free, here, extent, clear.shape[0])
    return map_graph(lat, clear, extent, blocked)
