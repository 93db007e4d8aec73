"""The agent's pose lattice and shortest paths on it over a 2D traversability grid (scipy's Dijkstra),
used by every planner: FBE, NBP, the oracle."""

from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from nbp.grid import GridFrame


def lattice_coords(xz: np.ndarray, anchor_xz: np.ndarray, step: float) -> np.ndarray:
    """``(n, 2)`` int64 coordinates (i along X, j along Z, in ``step`` units) of the lattice point nearest to
    each world point ``xz`` ``(n, 2)`` (or ``(2,)``) metres, on the lattice of spacing ``step`` through
    ``anchor_xz``. The one rule every planner, the oracle's view sets and the motion model share."""
    d = np.asarray(xz, dtype=np.float64).reshape(-1, 2) - np.asarray(anchor_xz, dtype=np.float64).reshape(1, 2)
    return np.round(d / float(step)).astype(np.int64)


class Lattice:
    """A square lattice of ``(2 * half + 1)^2`` points spaced ``step`` around ``origin_xz``.

    Node ``(a, b)`` (flat id ``a * side + b``) sits at world ``origin + ((b - half), (a - half)) * step``,
    so rows follow Z and columns X as everywhere in nbp.
    """

    def __init__(self, origin_xz: np.ndarray, step: float, half: int):
        self.origin = np.asarray(origin_xz, dtype=np.float64)
        self.step = float(step)
        self.half = int(half)
        self.side = 2 * self.half + 1
        a, b = np.meshgrid(np.arange(self.side), np.arange(self.side), indexing="ij")
        self.xz = np.stack([self.origin[0] + (b.ravel() - self.half) * step,
                            self.origin[1] + (a.ravel() - self.half) * step], axis=1)

    def node_of(self, xz: np.ndarray) -> int:
        """Flat id of the lattice node nearest to world ``xz`` (clipped to the lattice)."""
        b, a = np.clip(lattice_coords(xz, self.origin, self.step)[0] + self.half, 0, self.side - 1)
        return int(a) * self.side + int(b)

    def mask_of(self, xz: np.ndarray) -> np.ndarray:
        """``(n_nodes,)`` bool: True at the nodes nearest to the world points ``xz`` ``(n, 2)``
        (points of the same lattice, e.g. the poses stood on); points off the lattice's square are left out."""
        ba = lattice_coords(xz, self.origin, self.step) + self.half
        inside = ((ba >= 0) & (ba < self.side)).all(axis=1)
        mask = np.zeros(self.side * self.side, dtype=bool)
        mask[ba[inside, 1] * self.side + ba[inside, 0]] = True
        return mask

    def graph(self, clear: np.ndarray, frame: GridFrame, blocked_edges: set | None = None,
              cell_cost: np.ndarray | None = None, length_weight: float = 1.0) -> csr_matrix:
        """4-connected graph whose edges are the moves whose straight segment crosses only
        ``clear`` cells (``(nz, nx)`` bool on ``frame``). Edge weights are metres, or with
        ``cell_cost`` (``(nz, nx)`` float >= 0 on ``frame``): ``length_weight x metres + the
        largest cost of a cell the segment crosses``."""
        side = self.side
        ids = np.arange(side * side).reshape(side, side)
        rows, cols, costs = [], [], []
        x_min, x_max, z_min, z_max = frame.extent()
        node_in = ((self.xz[:, 0] >= x_min) & (self.xz[:, 0] < x_max) & (self.xz[:, 1] >= z_min)
                   & (self.xz[:, 1] < z_max))
        for a_ids, b_ids in ((ids[:, :-1], ids[:, 1:]), (ids[:-1, :], ids[1:, :])):
            a_ids, b_ids = a_ids.ravel(), b_ids.ravel()
            both = node_in[a_ids] & node_in[b_ids]
            a_ids, b_ids = a_ids[both], b_ids[both]
            idx, inside = self.move_cells(a_ids, b_ids, frame)
            ok_cell = np.zeros(inside.shape, dtype=bool)
            ok_cell[inside] = clear[idx[inside][:, 0], idx[inside][:, 1]]
            ok = ok_cell.all(axis=1)
            rows.append(a_ids[ok])
            cols.append(b_ids[ok])
            if cell_cost is not None:
                cost = np.zeros(inside.shape)
                cost[inside] = cell_cost[idx[inside][:, 0], idx[inside][:, 1]]
                costs.append(cost[ok].max(axis=1, initial=0.0))
        r = np.concatenate(rows)
        c = np.concatenate(cols)
        w = np.full(len(r), self.step) if cell_cost is None else length_weight * self.step + np.concatenate(costs)
        if blocked_edges:
            keep = np.array([(int(i), int(j)) not in blocked_edges and (int(j), int(i)) not in blocked_edges
                             for i, j in zip(r, c)], dtype=bool)
            r, c, w = r[keep], c[keep], w[keep]
        n = side * side
        return csr_matrix((np.concatenate([w, w]), (np.concatenate([r, c]), np.concatenate([c, r]))), shape=(n, n))

    def move_cells(self, a_ids: np.ndarray, b_ids: np.ndarray, frame: GridFrame) -> tuple[np.ndarray, np.ndarray]:
        """The cells of ``frame`` that :meth:`graph` checks on the moves ``a_ids[m] -> b_ids[m]``
        (node ids): indices ``(m, k, 2)`` of ``k`` points sampled every half cell or closer, and
        ``(m, k)`` bool whether each lies inside ``frame``."""
        t = np.linspace(0.0, 1.0, max(2, int(np.ceil(self.step / (0.5 * frame.cell))) + 1))
        pa, pb = self.xz[a_ids], self.xz[b_ids]
        idx = frame.to_index(pa[:, None, :] + t[None, :, None] * (pb - pa)[:, None, :])
        return idx, frame.inside(idx)


def shortest_paths(graph: csr_matrix, source: int) -> tuple[np.ndarray, np.ndarray]:
    """Distances ``(n,)`` (inf where unreachable) and predecessors from ``source``."""
    return dijkstra(graph, directed=False, indices=source, return_predecessors=True)


def path_to(pred: np.ndarray, source: int, target: int) -> list[int]:
    """Node ids from ``source`` to ``target`` (both included); empty if unreachable."""
    if target == source:
        return [source]
    if pred[target] < 0:
        return []
    path = [target]
    while path[-1] != source:
        path.append(int(pred[path[-1]]))
    return path[::-1]
