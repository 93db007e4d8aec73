"""Decision making of section 4.3 on the agent's pose lattice, built on
:mod:`nbp.lattice` (its ``Lattice``, graph of allowed moves and scipy Dijkstra).

The lattice around the agent covers the model's window: ``(2L + 1)^2`` points ``step`` apart
with ``L * step < extent / 2``. Maps of the window (obstacle map ``(O, O)``, value map
``(N_c, V, V)``) are placed by :func:`window_frame`: rows = world Z, columns = world X.

- :func:`plan_greedy` (inference): goal = the reachable lattice point and heading of maximum value
  (minus an optional penalty map, skipping excluded points such as the ones already visited), each
  point's heading the best one of the value map there; optionally only among the points within a
  few moves (``max_moves``: MACARONS' neighbouring candidate poses).
- :func:`calibrate_threshold`: the obstacle-probability threshold that best separates free from
  blocked cells on labelled samples (the validation samples of the replay memory).
- :func:`plan_boltzmann` (training data collection): goal drawn with probability
  ``exp(M / beta)`` (Eq. 1) over reachable points and headings; headings along the path drawn
  from the value map there (or uniformly with probability ``heading_random``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nbp.mapping.projection import window_index
from nbp.lattice import Lattice, path_to, shortest_paths
from nbp.grid import GridFrame


def window_frame(center_xz: np.ndarray, extent: float, size: int) -> GridFrame:
    """The :class:`GridFrame` of a ``size`` x ``size`` map of the window centred on ``center_xz``."""
    c = np.asarray(center_xz, dtype=np.float64)
    return GridFrame(float(c[0] - 0.5 * extent), float(c[1] - 0.5 * extent), extent / size, (size, size))


def window_lattice(center_xz: np.ndarray, step: float, extent: float) -> Lattice:
    """The lattice points of the window around the agent at ``center_xz``."""
    half = max(1, int(np.floor(0.5 * extent / step - 1e-6)))
    return Lattice(center_xz, step, half)


def map_graph(lat: Lattice, clear: np.ndarray, extent: float, blocked_edges: set | None = None):
    """Graph of moves whose segment crosses only ``clear`` cells of a window map ``(O, O)`` bool."""
    return lat.graph(clear, window_frame(lat.origin, extent, clear.shape[0]), blocked_edges)


def freespace_graph(lat: Lattice, free):
    """Graph of the moves the body can sweep, from a scene's ground-truth free space."""
    return lat.graph(free.reachable, free.frame)


def _segment_cells(center_xz: np.ndarray, extent: float, size: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(n, 2)`` indices of the window-map cells on the segments ``a[i] -> b[i]`` (``(S, 2)`` world)."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 2)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 2)
    if not len(a):
        return np.zeros((0, 2), dtype=np.int64)
    k = int(np.ceil(np.max(np.linalg.norm(b - a, axis=1), initial=0.0) / (0.5 * extent / size))) + 1
    t = np.linspace(0.0, 1.0, k)[None, :, None]
    idx = window_index(a[:, None] + t * (b - a)[:, None], center_xz, extent, size).reshape(-1, 2)
    return idx[(idx >= 0).all(axis=1) & (idx < size).all(axis=1)]


def clear_segments(clear: np.ndarray, center_xz: np.ndarray, extent: float, a: np.ndarray, b: np.ndarray) -> None:
    """Mark the cells of a window map on the segments ``a[i] -> b[i]`` (``(S, 2)`` world) clear, in place."""
    idx = _segment_cells(center_xz, extent, clear.shape[0], a, b)
    clear[idx[:, 0], idx[:, 1]] = True


def path_is_clear(clear: np.ndarray, center_xz: np.ndarray, extent: float, positions: np.ndarray) -> bool:
    """Whether the polyline ``positions`` ``(m, 2)`` world crosses only ``clear`` cells of a window map
    (the parts outside the window are not checked)."""
    positions = np.asarray(positions, dtype=np.float64)
    idx = _segment_cells(center_xz, extent, clear.shape[0], positions[:-1], positions[1:])
    return bool(clear[idx[:, 0], idx[:, 1]].all())


def node_values(lat: Lattice, value: np.ndarray, extent: float) -> np.ndarray:
    """``(n_nodes, N_c)``: the value-map ``(N_c, V, V)`` cell holding each lattice point."""
    size = value.shape[1]
    idx = np.clip(window_index(lat.xz, lat.origin, extent, size), 0, size - 1)
    return value[:, idx[:, 0], idx[:, 1]].T


def observed_penalty_map(points: np.ndarray, center_xz: np.ndarray, extent: float, size: int,
                         penalty: float) -> np.ndarray | None:
    """``(size, size)`` float32 value-map penalty: ``penalty`` (label units) on every cell of the
    window centred on ``center_xz`` that holds one of the observed ``points`` ``(n, 3)`` world
    metres, 0 elsewhere; ``None`` when ``penalty`` <= 0. The published code's rule: a goal where
    points were already observed is worth less."""
    if penalty <= 0:
        return None
    idx = window_index(np.asarray(points)[:, [0, 2]], center_xz, extent, size)
    idx = idx[(idx >= 0).all(axis=1) & (idx < size).all(axis=1)]
    pen = np.zeros((size, size), dtype=np.float32)
    pen[idx[:, 0], idx[:, 1]] = penalty
    return pen


@dataclass
class Plan:
    """A path on the lattice: ``positions`` ``(m + 1, 2)`` world (x, z) from the agent (index 0)
    to the goal, ``headings`` ``(m + 1,)`` int (index 0 = the current heading). With no reachable
    goal, the plan turns on the spot: ``positions`` holds the agent's point twice."""

    positions: np.ndarray
    headings: np.ndarray
    goal_value: float
    reachable: int = 0  # reachable lattice points, the agent's excluded


def _softmax_sample(logits: np.ndarray, rng: np.random.Generator) -> int:
    p = np.exp(logits - logits.max())
    p /= p.sum()
    return int(rng.choice(len(p), p=p))


def _reachable(lat: Lattice, graph) -> tuple[np.ndarray, np.ndarray, int, np.ndarray]:
    source = lat.node_of(lat.origin)
    dist, pred = shortest_paths(graph, source)
    ok = np.isfinite(dist)
    ok[source] = False
    return ok, pred, source, dist


def _check_moves(max_moves: int | None) -> None:
    if max_moves is not None and max_moves < 1:
        raise ValueError(f"max_moves must be >= 1, got {max_moves}")


def _candidates(lat: Lattice, ok: np.ndarray, dist: np.ndarray, max_moves: int | None,
                exclude: np.ndarray | None) -> np.ndarray:
    """``(n_nodes,)`` bool goal candidates: the reachable points ``ok``, within ``max_moves`` moves
    of ``dist`` (metres on the graph) if given, less ``exclude`` unless it excludes every one."""
    cand = ok
    if max_moves is not None:
        cand = ok & (dist <= (max_moves + 0.5) * lat.step)  # whole moves: half a move of slack for rounding
    if exclude is not None and (cand & ~exclude).any():
        cand = cand & ~exclude
    return cand


def plan_greedy(lat: Lattice, graph, value: np.ndarray, extent: float, current_heading: int = 0,
                penalty: np.ndarray | None = None, exclude: np.ndarray | None = None,
                rate_offset: float | None = None, max_moves: int | None = None) -> Plan:
    """Inference: goal = reachable point and heading of maximum ``value`` ``(N_c, V, V)`` (minus
    ``penalty`` ``(V, V)`` if given); every point of the path gets its best heading.

    ``exclude``: ``(n_nodes,)`` bool, points not to take as a goal (e.g. already visited: the
    value map is relative to the current pose, so without it two neighbours can each rate the
    other best and the agent shuttles between them); ignored when it excludes every candidate.

    ``rate_offset`` (moves): rank the goals of positive score by gain per move instead,
    ``score / (moves to the goal + rate_offset)``; goals of score <= 0 only when no other is left.

    ``max_moves`` (>= 1): the candidates are only the points within that many moves on ``graph``
    (its edges are one move, ``lat.step`` metres, each), not in a straight line: a point behind a wall
    is as far as the way round it. A point is reachable only through a neighbour, so with any point
    reachable there is a candidate; with none the plan turns on the spot, as always."""
    _check_moves(max_moves)
    ok, pred, source, dist = _reachable(lat, graph)
    vals = node_values(lat, value, extent)
    score = vals.max(axis=1)
    if penalty is not None:
        score = score - node_values(lat, penalty[None], extent)[:, 0]
    if not ok.any():
        h = int(np.argmax(vals[source]))
        return Plan(np.stack([lat.xz[source]] * 2), np.array([current_heading, h]), float(vals[source, h]), 0)
    cand = _candidates(lat, ok, dist, max_moves, exclude)
    rank = score
    if rate_offset is not None and (score[cand] > 0).any():
        moves = np.where(ok, dist, np.inf) / lat.step
        rank = np.where(score > 0, score / (moves + rate_offset), -np.inf)
    goal = int(np.flatnonzero(cand)[np.argmax(rank[cand])])
    nodes = path_to(pred, source, goal)
    headings = vals[nodes].argmax(axis=1).astype(np.int64)
    headings[0] = current_heading
    return Plan(lat.xz[nodes], headings, float(score[goal]), int(ok.sum()))


def plan_boltzmann(lat: Lattice, graph, value: np.ndarray, extent: float, beta: float, heading_random: float,
                   rng: np.random.Generator, current_heading: int = 0, max_moves: int | None = None,
                   exclude: np.ndarray | None = None) -> Plan:
    """Training: goal (point, heading) drawn by Boltzmann exploration (Eq. 1) over reachable
    points; intermediate headings from the value map (uniform with probability ``heading_random``).
    ``max_moves`` and ``exclude`` restrict the candidates as in :func:`plan_greedy` (the draw then
    explores around a greedy rule's choice: ``macarons``' neighbours, on-policy)."""
    _check_moves(max_moves)
    ok, pred, source, dist = _reachable(lat, graph)
    vals = node_values(lat, value, extent)
    n_c = vals.shape[1]
    if not ok.any():
        h = int(rng.integers(n_c))
        return Plan(np.stack([lat.xz[source]] * 2), np.array([current_heading, h]), float(vals[source, h]), 0)
    cand = np.flatnonzero(_candidates(lat, ok, dist, max_moves, exclude))
    flat = _softmax_sample(vals[cand].ravel() / beta, rng)
    goal, goal_h = int(cand[flat // n_c]), int(flat % n_c)
    nodes = path_to(pred, source, goal)
    headings = np.empty(len(nodes), dtype=np.int64)
    headings[0] = current_heading
    for i in range(1, len(nodes) - 1):
        if rng.random() < heading_random:
            headings[i] = rng.integers(n_c)
        else:
            headings[i] = _softmax_sample(vals[nodes[i]] / beta, rng)
    headings[-1] = goal_h
    return Plan(lat.xz[nodes], headings, float(vals[goal, goal_h]), int(ok.sum()))


def calibrate_threshold(prob: np.ndarray, obstacle: np.ndarray, thresholds: np.ndarray | None = None,
                        metric: str = "iou") -> tuple[float, list[dict]]:
    """The obstacle threshold that best recovers the free cells of labelled samples.

    ``prob``: predicted obstacle probabilities, ``obstacle``: the labels (True = cannot stand
    there), same shape (any, e.g. ``(n, O, O)``). A cell is *clear* when ``prob <= t``; ``metric``
    (``iou`` or ``f1``) of clear against free is computed for every ``t`` of ``thresholds``
    (default 0.02 .. 0.98 by 0.02) and the best ``t`` returned with the table (``t``, ``clear``
    share, ``precision``, ``recall``, ``iou``, ``f1`` per row). A model that is not trained far
    enough puts every probability above the published 0.13, which makes planning use nothing of
    the predicted map; this picks the threshold the model actually supports."""
    if metric not in ("iou", "f1"):
        raise ValueError(f"metric must be iou or f1, got {metric!r}")
    p = np.asarray(prob, dtype=np.float32).ravel()
    free = ~np.asarray(obstacle, dtype=bool).ravel()
    ts = np.arange(0.02, 0.99, 0.02) if thresholds is None else np.asarray(thresholds, dtype=np.float64)
    # Counts for every threshold at once from the sorted probabilities.
    order = np.argsort(p, kind="stable")
    ps, fs = p[order], free[order]
    cum_free = np.concatenate([[0], np.cumsum(fs)])
    n_free = int(free.sum())
    table = []
    for t in ts:
        k = int(np.searchsorted(ps, t, side="right"))  # cells with prob <= t
        tp = int(cum_free[k])
        fp, fn = k - tp, n_free - tp
        table.append({"t": float(t), "clear": k / max(len(p), 1), "precision": tp / max(k, 1),
                      "recall": tp / max(n_free, 1), "iou": tp / max(tp + fp + fn, 1),
                      "f1": 2 * tp / max(2 * tp + fp + fn, 1)})
    best = max(table, key=lambda r: (r[metric], -abs(r["t"] - 0.5)))
    return best["t"], table
