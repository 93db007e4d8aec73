"""The true value map: the coverage gain of every path the agent can take from where it stands.

The agent stands at lattice point ``s`` with the ground-truth set ``C`` covered. For every lattice
point ``j`` it can reach on a graph of allowed moves and every heading ``h``, walking the shortest
path ``s -> j`` and looking along ``h`` at ``j`` gains

    G(j, h) = | (A(parent(j)) | V(j, h)) - C | / n

where ``V`` are the view sets (:class:`nbp.oracle.views.LatticeViews`, ``n`` subsample points),
``A(s)`` is empty (the agent's current view is in ``C``) and ``A(j) = A(parent(j)) | V(j, h*(j))``
with ``h*(j)`` the heading of largest ``G(j, .)``: every point of a path looks where it gains most
given the path so far (greedy headings), the goal along the heading asked for. The frames the
simulator renders between two poses are not counted (they can only add), so ``G`` is a lower bound
of what the walk covers, up to the views' stride.

In NBP's label shape (:func:`value_window`): ``G x value_scale`` at each reachable lattice point's
cell of the model's window, one channel per heading.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nbp.lattice import Lattice, path_to, shortest_paths
from nbp.oracle.views import LatticeViews, popcount


@dataclass
class PathGains:
    """Gains of every path from ``source`` (a node of ``lattice``).

    ``gains`` ``(n_nodes, n_headings)`` float64 share of the ground truth (NaN where unreachable;
    the source's row: turning on the spot); ``moves`` ``(n_nodes,)`` float64 moves to each node
    (inf where unreachable); ``headings`` ``(n_nodes,)`` int64 each node's greedy heading ``h*``;
    ``pred`` the shortest-path predecessors; ``union`` ``(n_nodes, n_words)`` uint64 ``A(j)`` (zero
    where unreachable)."""

    lattice: Lattice
    source: int
    gains: np.ndarray
    moves: np.ndarray
    headings: np.ndarray
    pred: np.ndarray
    union: np.ndarray

    def path(self, goal: int) -> list[int]:
        """Node ids from the source to ``goal`` (both included); empty when unreachable."""
        return path_to(self.pred, self.source, int(goal))

    def walk_bits(self, goal: int, heading: int, views: LatticeViews) -> np.ndarray:
        """``(n_words,)`` uint64: the set the walk to ``goal`` looking along ``heading`` there sees."""
        parent = self.pred[goal] if goal != self.source else -1
        base = self.union[parent] if parent >= 0 else np.zeros(views.n_words, dtype=np.uint64)
        return base | views.bits(views.keys(self.lattice.xz[[goal]]))[0, heading]


def path_gains(views: LatticeViews, lattice: Lattice, graph, covered: np.ndarray, source: int | None = None) -> PathGains:
    """:class:`PathGains` of the paths on ``graph`` (a lattice graph, e.g.
    :func:`nbp.model.planning.freespace_graph`) from ``source`` (default: the node at the
    lattice's origin), with ``covered`` ``(n_words,)`` uint64 already covered (a bitset of
    ``views``)."""
    source = lattice.node_of(lattice.origin) if source is None else int(source)
    dist, pred = shortest_paths(graph, source)
    n_nodes, h, w = len(lattice.xz), views.n_headings, views.n_words
    moves = np.where(np.isfinite(dist), np.round(dist / lattice.step), np.inf)
    gains = np.full((n_nodes, h), np.nan)
    headings = np.zeros(n_nodes, dtype=np.int64)
    union = np.zeros((n_nodes, w), dtype=np.uint64)
    uncovered = ~np.asarray(covered, dtype=np.uint64)
    keys = views.keys(lattice.xz)
    level_of = np.where(np.isfinite(moves), moves, -1).astype(np.int64)
    for level in range(int(level_of.max()) + 1):
        nodes = np.flatnonzero(level_of == level)
        if not len(nodes):
            continue
        v = views.bits(keys[nodes])  # (k, h, w)
        base = union[pred[nodes]] if level else np.zeros((len(nodes), w), dtype=np.uint64)
        counts = popcount((base[:, None, :] | v) & uncovered)  # (k, h)
        gains[nodes] = counts / max(views.n_points, 1)
        best = np.argmax(counts, axis=1)
        headings[nodes] = best
        if level:  # the source's own view is already covered: its paths start from nothing
            union[nodes] = base | v[np.arange(len(nodes)), best]
    return PathGains(lattice, source, gains, moves, headings, pred, union)


def value_window(gains: PathGains, extent: float, size: int, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """The true value map in NBP's label layout, for a ``lattice`` centred on the agent
    (:func:`nbp.model.planning.window_lattice`): ``(flat index (L,) int32, value (L,) float32)`` with
    flat index ``heading * size^2 + iz * size + ix`` of each reachable node's cell in the
    ``extent``-metre window and value ``G x scale``, for every heading; the source is left out
    (a goal is somewhere else)."""
    from nbp.mapping.projection import window_index

    lat = gains.lattice
    ok = np.isfinite(gains.moves)
    ok[gains.source] = False
    nodes = np.flatnonzero(ok)
    idx = window_index(lat.xz[nodes], lat.origin, extent, size)
    inside = (idx >= 0).all(axis=1) & (idx < size).all(axis=1)
    nodes, idx = nodes[inside], idx[inside]
    n_h = gains.gains.shape[1]
    cell = idx[:, 0] * size + idx[:, 1]
    flat = (np.arange(n_h)[None, :] * size * size + cell[:, None]).ravel()
    value = (gains.gains[nodes] * scale).ravel()
    return flat.astype(np.int32), value.astype(np.float32)
