"""Decision making of section 4.3 on the agent's pose lattice.

The agent moves between lattice points ``step`` metres apart. Around the agent we take the
``(2L + 1) x (2L + 1)`` lattice points of the model's window (``L = floor(extent / 2 / step)``),
indexed ``[b + L, a + L]`` for the point ``center + step * (a, b)`` (rows = world Z, columns =
world X like every grid). Edges join 4-neighbours whose straight segment crosses no blocked
cell of an obstacle map. Shortest paths come from ``scipy.sparse.csgraph.dijkstra``.

- :func:`plan_greedy` (inference): goal = the lattice point and heading of maximum value (minus an
  optional penalty), the path's headings the best ones of the value map at each point.
- :func:`plan_boltzmann` (training data collection): goal drawn with probability
  ``exp(M / beta)`` (Eq. 1) over reachable points and headings, headings along the path drawn from
  the value map (or uniformly with probability ``heading_random``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from nbp.mapping.projection import window_index


@dataclass
class Lattice:
    """The lattice points of the window around ``center_xz`` (world metres)."""

    center_xz: np.ndarray
    step: float
    half: int  # L

    @classmethod
    def around(cls, center_xz, step: float, extent: float) -> "Lattice":
        half = max(1, int(np.floor(0.5 * extent / step + 1e-9)))
        # Points on the window's far edge would fall outside the maps.
        while half * step >= 0.5 * extent - 1e-6 and half > 1:
            half -= 1
        return cls(np.asarray(center_xz, dtype=np.float64), float(step), half)

    @property
    def n(self) -> int:
        return 2 * self.half + 1

    @property
    def source(self) -> int:
        """Node index of the centre (the agent)."""
        return self.half * self.n + self.half

    def nodes_xz(self) -> np.ndarray:
        """``(n * n, 2)`` world (x, z) of every node, node ``k = row * n + col``."""
        off = (np.arange(self.n) - self.half) * self.step
        zz, xx = np.meshgrid(self.center_xz[1] + off, self.center_xz[0] + off, indexing="ij")
        return np.stack([xx.ravel(), zz.ravel()], axis=1)

    def node_of(self, xz: np.ndarray) -> np.ndarray:
        """Node index of world points ``(..., 2)`` on the lattice; -1 outside."""
        ab = np.rint((np.asarray(xz, dtype=np.float64) - self.center_xz) / self.step).astype(np.int64) + self.half
        ok = (ab[..., 0] >= 0) & (ab[..., 0] < self.n) & (ab[..., 1] >= 0) & (ab[..., 1] < self.n)
        return np.where(ok, ab[..., 1] * self.n + ab[..., 0], -1)


def _segment_samples(a: np.ndarray, b: np.ndarray, spacing: float) -> np.ndarray:
    """``(E, k, 2)`` points from ``a`` to ``b`` (``(E, 2)`` each), ends included, as
    :meth:`nbp.scenes.freespace.FreeSpace.segment_free` samples them."""
    length = float(np.linalg.norm(b[0] - a[0])) if len(a) else 0.0
    k = int(np.ceil(length / spacing)) + 1
    t = np.linspace(0.0, 1.0, k)[None, :, None]
    return a[:, None, :] + t * (b - a)[:, None, :]


def _edge_ends(lat: Lattice) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Endpoints of the horizontal (+x) and vertical (+z) edges: node indices ``(u, v)`` and world
    points ``(a, b)``. Horizontal edges first."""
    n = lat.n
    grid = np.arange(n * n).reshape(n, n)
    u = np.concatenate([grid[:, :-1].ravel(), grid[:-1, :].ravel()])
    v = np.concatenate([grid[:, 1:].ravel(), grid[1:, :].ravel()])
    xz = lat.nodes_xz()
    return u, v, xz[u], xz[v]


def edges_from_map(lat: Lattice, blocked: np.ndarray, extent: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Edges of the lattice that cross no ``True`` cell of ``blocked`` ``(O, O)`` (a map of the
    window centred on ``lat.center_xz``). Returns ``(u, v, free)`` with ``free`` ``(E,)`` bool."""
    size = blocked.shape[0]
    u, v, a, b = _edge_ends(lat)
    pts = _segment_samples(a, b, 0.5 * extent / size)
    idx = window_index(pts, lat.center_xz, extent, size)
    inside = (idx[..., 0] >= 0) & (idx[..., 0] < size) & (idx[..., 1] >= 0) & (idx[..., 1] < size)
    hit = np.ones(inside.shape, dtype=bool)
    hit[inside] = blocked[idx[inside][:, 0], idx[inside][:, 1]]
    return u, v, ~hit.any(axis=1)


def edges_from_freespace(lat: Lattice, free) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Edges of the lattice the body can sweep, from a scene's ground-truth
    :class:`nbp.scenes.freespace.FreeSpace` (the same test as the simulator's moves)."""
    u, v, a, b = _edge_ends(lat)
    pts = _segment_samples(a, b, 0.5 * free.frame.cell)
    ok = free.is_free(pts.reshape(-1, 2)).reshape(pts.shape[:2])
    return u, v, ok.all(axis=1)


def override_edges(lat: Lattice, u: np.ndarray, v: np.ndarray, free: np.ndarray,
                   known: list[tuple[np.ndarray, np.ndarray, bool]]) -> np.ndarray:
    """``free`` with the edges between world points ``(p, q)`` set to the known state
    (``True`` = traversable). Edges not on this lattice are ignored."""
    if not known:
        return free
    free = free.copy()
    n = lat.n
    for p, q, state in known:
        a, b = int(lat.node_of(p)), int(lat.node_of(q))
        if a < 0 or b < 0:
            continue
        a, b = min(a, b), max(a, b)
        r, c = divmod(a, n)
        if b == a + 1 and c < n - 1:  # horizontal edge, see _edge_ends for the order
            free[r * (n - 1) + c] = state
        elif b == a + n:
            free[n * (n - 1) + r * n + c] = state
    return free


def shortest_paths(lat: Lattice, u: np.ndarray, v: np.ndarray, free: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Dijkstra from the centre over the free edges (unit length): ``(dist (n*n,), pred (n*n,))``;
    ``inf`` / -9999 where unreachable."""
    m = lat.n * lat.n
    g = coo_matrix((np.ones(int(free.sum())), (u[free], v[free])), shape=(m, m)).tocsr()
    dist, pred = dijkstra(g, directed=False, indices=lat.source, return_predecessors=True)
    return dist, pred


def path_nodes(pred: np.ndarray, source: int, goal: int) -> list[int]:
    """Node indices from ``source`` to ``goal`` (both included) following ``pred``."""
    out = [goal]
    while out[-1] != source:
        p = int(pred[out[-1]])
        if p < 0:
            raise ValueError("goal is not reachable")
        out.append(p)
    return out[::-1]


def node_values(lat: Lattice, value: np.ndarray, extent: float) -> np.ndarray:
    """``(n * n, N_c)`` value of every node: the value-map cell ``(N_c, V, V)`` holding it."""
    size = value.shape[1]
    idx = np.clip(window_index(lat.nodes_xz(), lat.center_xz, extent, size), 0, size - 1)
    return value[:, idx[:, 0], idx[:, 1]].T


@dataclass
class Plan:
    """A path on the lattice: ``positions`` ``(m + 1, 2)`` world (x, z) from the agent (index 0)
    to the goal, ``headings`` ``(m + 1,)`` int (index 0 = the current heading, unused), and the
    goal's score. ``m = 0`` never happens: with no reachable goal the plan turns on the spot
    (``positions`` twice the agent's)."""

    positions: np.ndarray
    headings: np.ndarray
    goal_value: float
    reachable: int = 0  # number of reachable lattice points (centre excluded)
    extra: dict = field(default_factory=dict)


def _softmax_sample(logits: np.ndarray, rng: np.random.Generator) -> int:
    z = logits - logits.max()
    p = np.exp(z)
    p /= p.sum()
    return int(rng.choice(len(p), p=p))


def plan_greedy(lat: Lattice, value: np.ndarray, free_edges: tuple[np.ndarray, np.ndarray, np.ndarray],
                extent: float, current_heading: int = 0, penalty: np.ndarray | None = None) -> Plan:
    """Inference: goal = reachable node and heading of maximum value (``value`` ``(N_c, V, V)``,
    ``penalty`` an optional ``(V, V)`` map subtracted from the goal score), each point's heading
    its best one."""
    u, v, free = free_edges
    dist, pred = shortest_paths(lat, u, v, free)
    vals = node_values(lat, value, extent)
    score = vals.max(axis=1)
    if penalty is not None:
        score = score - node_values(lat, penalty[None], extent)[:, 0]
    ok = np.isfinite(dist)
    ok[lat.source] = False
    xz = lat.nodes_xz()
    if not ok.any():
        h = int(np.argmax(vals[lat.source]))
        return Plan(np.stack([xz[lat.source]] * 2), np.array([current_heading, h]), float(vals[lat.source, h]), 0)
    goal = int(np.flatnonzero(ok)[np.argmax(score[ok])])
    nodes = path_nodes(pred, lat.source, goal)
    headings = vals[nodes].argmax(axis=1)
    headings[0] = current_heading
    return Plan(xz[nodes], headings.astype(np.int64), float(score[goal]), int(ok.sum()))


def plan_boltzmann(lat: Lattice, value: np.ndarray, free_edges: tuple[np.ndarray, np.ndarray, np.ndarray],
                   extent: float, beta: float, heading_random: float, rng: np.random.Generator,
                   current_heading: int = 0) -> Plan:
    """Training: goal (node, heading) drawn by Boltzmann exploration (Eq. 1) over reachable nodes,
    intermediate headings drawn from the value map at each point (uniformly with probability
    ``heading_random``)."""
    u, v, free = free_edges
    dist, pred = shortest_paths(lat, u, v, free)
    vals = node_values(lat, value, extent)
    n_c = vals.shape[1]
    ok = np.isfinite(dist)
    ok[lat.source] = False
    xz = lat.nodes_xz()
    if not ok.any():
        h = int(rng.integers(n_c))
        return Plan(np.stack([xz[lat.source]] * 2), np.array([current_heading, h]), float(vals[lat.source, h]), 0)
    cand = np.flatnonzero(ok)
    flat = _softmax_sample(vals[cand].ravel() / beta, rng)
    goal, goal_h = int(cand[flat // n_c]), int(flat % n_c)
    nodes = path_nodes(pred, lat.source, goal)
    headings = np.empty(len(nodes), dtype=np.int64)
    headings[0] = current_heading
    for i in range(1, len(nodes) - 1):
        if rng.random() < heading_random:
            headings[i] = rng.integers(n_c)
        else:
            headings[i] = _softmax_sample(vals[nodes[i]] / beta, rng)
    headings[-1] = goal_h
    return Plan(xz[nodes], headings, float(vals[goal, goal_h]), int(ok.sum()))
