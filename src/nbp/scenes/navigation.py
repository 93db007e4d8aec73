"""Floor space and navigation complexity of a free-space grid (Table 1 of the paper).

Both work on a :class:`nbp.scenes.freespace.FreeSpace`, so they apply to any scene: generated
levels, imported WAD maps, meshes from elsewhere.

**Floor space** (:func:`floor_space`): the area the agent's body can sweep at its height, i.e. the
reachable cells (where the body's centre can be) grown by the body radius, minus cells the mesh
occupies. For rooms with vertical walls this is the rooms' floor area minus the footprints of
pillars and props. Square metres.

**Navigation complexity** (:func:`navigation_complexity`): the paper defines it as the maximum,
over pairs of navigable locations, of geodesic over euclidean distance, and estimates it from a
sample of pairs. Our sampling rule:

1. *Locations* are the nodes of the agent's pose lattice: the points ``origin + lattice * (i, j)``
   (``lattice`` = 1.5 m, the move step) that fall on reachable cells. ``origin`` defaults to the
   grid's corner, so every scene gets a fixed, documented set.
2. *Sources*: all locations when there are at most ``max_sources`` of them, otherwise
   ``max_sources`` locations drawn uniformly without replacement with ``numpy.random.default_rng(seed)``.
3. *Pairs*: every source with every location whose euclidean distance is at least
   ``min_euclidean`` (2 m: one lattice diagonal, so that two lattice neighbours on either side of
   a thin wall do not dominate the maximum).
4. *Geodesic distances* are shortest paths through reachable cells on an 8-connected grid
   (diagonal steps cost sqrt 2 cells), computed by Dijkstra (``scipy.sparse.csgraph.dijkstra``)
   on the reachable grid coarsened to ``geo_cell`` (a coarse cell is passable when any fine cell
   in it is reachable). Coarsening never closes a corridor, and cannot bridge a wall: reachable
   points on the two sides of a wall are at least two body radii (0.6 m) apart, while points in
   8-neighbouring coarse cells are less than 2 sqrt 2 ``geo_cell`` (0.57 m at 0.2 m) apart.

The result is the maximum ratio over those pairs, a lower bound of the true maximum like the
paper's. Same free space and arguments, same number.

**The floor the lattice reaches** (:func:`lattice_reach`): the agent stands only on the lattice
nodes it reaches by moves from its start (:func:`lattice_reachable`), so a doorway or corridor that
no lattice line crosses is a wall to it, whatever the free space says. A reachable cell counts as
reached when a reached node lies within one move step of it in the chessboard metric (the larger of
the x and z offsets) along a path through reachable cells, measured on the grid coarsened to
``geo_cell`` as for the geodesic distances (:func:`geodesic_grid`). Within one step, not half: in a
room that holds a node every point is within a step of one (the strip between the last lattice
line and a wall included), while half a step, or the euclidean distance, leaves parts of an open
floor the lattice fully reaches uncounted. Along a path, not straight: a room behind a wall is never
counted, and one behind a doorway the lattice misses only as far as a step through the doorway.
The *share* is the reached cells over the reachable ones (1 from the recorded starts of every generated
map, whose doorways lie on their lattice).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from nbp.lattice import lattice_coords
from nbp.scenes.freespace import FreeSpace

__all__ = ["floor_space", "navigation_complexity", "lattice_locations", "lattice_reachable", "geodesic_grid",
           "LatticeReach", "lattice_reach"]


def floor_space(free: FreeSpace, body_radius: float = 0.3) -> float:
    """Floor space in m^2: reachable cells grown by ``body_radius`` (metres), minus occupied cells."""
    reach = free.reachable
    if not np.any(reach):
        return 0.0
    dist = ndimage.distance_transform_edt(~reach) * free.frame.cell
    swept = (dist <= body_radius + 1e-9) & ~free.obstacles
    return float(swept.sum()) * free.frame.cell ** 2


def lattice_locations(free: FreeSpace, lattice: float = 1.5, origin: tuple[float, float] | None = None) -> np.ndarray:
    """Lattice nodes on reachable cells: ``(K, 2)`` float64 world (x, z), ordered by (z, x)."""
    f = free.frame
    x_lo, x_hi, z_lo, z_hi = f.extent()
    ox, oz = (x_lo, z_lo) if origin is None else (float(origin[0]), float(origin[1]))
    i0 = int(np.ceil((x_lo - ox) / lattice))
    i1 = int(np.floor((x_hi - ox) / lattice))
    j0 = int(np.ceil((z_lo - oz) / lattice))
    j1 = int(np.floor((z_hi - oz) / lattice))
    xs = ox + lattice * np.arange(i0, i1 + 1)
    zs = oz + lattice * np.arange(j0, j1 + 1)
    if len(xs) == 0 or len(zs) == 0:
        return np.zeros((0, 2))
    zz, xx = np.meshgrid(zs, xs, indexing="ij")
    pts = np.stack([xx.ravel(), zz.ravel()], axis=1)
    return pts[free.is_free(pts)]


def geodesic_grid(reachable: np.ndarray, cell: float, geo_cell: float) -> tuple[np.ndarray, float, int]:
    """Coarsen ``(nz, nx)`` bool ``reachable`` by block-any to about ``geo_cell`` metres.

    Returns ``(coarse (mz, mx) bool, coarse cell size in metres, block factor)``.
    """
    k = max(1, int(round(geo_cell / cell)))
    nz, nx = reachable.shape
    mz, mx = -(-nz // k), -(-nx // k)
    pad = np.zeros((mz * k, mx * k), dtype=bool)
    pad[:nz, :nx] = reachable
    coarse = pad.reshape(mz, k, mx, k).any(axis=(1, 3))
    return coarse, cell * k, k


def _grid_graph(mask: np.ndarray, cell: float):
    """Sparse 8-connected graph of the True cells of ``mask``; returns (graph, node index grid)."""
    node = -np.ones(mask.shape, dtype=np.int64)
    cells = np.argwhere(mask)
    node[cells[:, 0], cells[:, 1]] = np.arange(len(cells))
    rows, cols, wts = [], [], []
    nz, nx = mask.shape
    # Four of the eight directions; the graph is undirected.
    for dz, dx, w in ((0, 1, 1.0), (1, 0, 1.0), (1, 1, np.sqrt(2.0)), (1, -1, np.sqrt(2.0))):
        # Pairs (p, p + (dz, dx)) with dz >= 0: a is the block of first cells, b of second cells.
        x0 = max(0, -dx)
        x1 = nx - max(0, dx)
        a = mask[0:nz - dz, x0:x1]
        b = mask[dz:nz, x0 + dx:x1 + dx]
        iz, ix = np.nonzero(a & b)
        ix = ix + x0
        rows.append(node[iz, ix])
        cols.append(node[iz + dz, ix + dx])
        wts.append(np.full(len(iz), w * cell))
    r = np.concatenate(rows)
    c = np.concatenate(cols)
    w = np.concatenate(wts)
    n = len(cells)
    graph = coo_matrix((np.concatenate([w, w]), (np.concatenate([r, c]), np.concatenate([c, r]))), shape=(n, n)).tocsr()
    return graph, node


def navigation_complexity(free: FreeSpace, lattice: float = 1.5, min_euclidean: float = 2.0, seed: int = 0,
                          max_sources: int = 64, geo_cell: float = 0.2,
                          origin: tuple[float, float] | None = None) -> float:
    """Maximum geodesic / euclidean distance ratio over sampled pairs of lattice locations.

    See the module docstring for the sampling rule. ``lattice``, ``min_euclidean``, ``geo_cell``
    in metres. Returns 1.0 when no pair is at least ``min_euclidean`` apart (a tiny scene).
    """
    locs = lattice_locations(free, lattice, origin)
    if len(locs) < 2:
        return 1.0
    coarse, ccell, k = geodesic_grid(free.reachable, free.frame.cell, geo_cell)
    graph, node = _grid_graph(coarse, ccell)
    fine = free.frame.to_index(locs)
    loc_node = node[fine[:, 0] // k, fine[:, 1] // k]
    if len(locs) > max_sources:
        rng = np.random.default_rng(seed)
        src = np.sort(rng.choice(len(locs), size=max_sources, replace=False))
    else:
        src = np.arange(len(locs))
    best = 1.0
    chunk = 32  # bounds memory: chunk x nodes float64 distances
    for s in range(0, len(src), chunk):
        ids = src[s:s + chunk]
        dist = dijkstra(graph, directed=False, indices=loc_node[ids])  # (c, nodes)
        geo = dist[:, loc_node]  # (c, K)
        euc = np.linalg.norm(locs[ids][:, None, :] - locs[None, :, :], axis=2)
        ok = (euc >= min_euclidean) & np.isfinite(geo)
        if np.any(ok):
            best = max(best, float(np.max(geo[ok] / euc[ok])))
    return best


def lattice_reachable(free: FreeSpace, origin: tuple[float, float], step: float = 1.5) -> tuple[np.ndarray, np.ndarray]:
    """The agent's pose lattice through ``origin`` (world x, z) and which nodes it can reach.

    Nodes are ``origin + step * (i, j)`` on reachable cells; two 4-neighbouring nodes are joined
    when the body can sweep the straight segment between them (as the simulator's moves).
    Returns ``(nodes (K, 2) float64 world x, z, reached (K,) bool)``: reached from the node at
    ``origin`` (all False if ``origin`` itself is not free).
    """
    from scipy.sparse.csgraph import breadth_first_order

    nodes = lattice_locations(free, step, origin)
    if len(nodes) == 0:
        return nodes, np.zeros(0, dtype=bool)
    ij = lattice_coords(nodes, origin, step)
    ij -= ij.min(axis=0)
    shape = tuple(ij.max(axis=0) + 1)
    index = -np.ones(shape, dtype=np.int64)
    index[ij[:, 0], ij[:, 1]] = np.arange(len(nodes))
    rows, cols = [], []
    n_samples = int(np.ceil(step / (0.5 * free.frame.cell))) + 1
    t = np.linspace(0.0, 1.0, n_samples)
    for d in ((1, 0), (0, 1)):
        a = index[: shape[0] - d[0], : shape[1] - d[1]]
        b = index[d[0]:, d[1]:]
        ok = (a >= 0) & (b >= 0)
        ia, ib = a[ok], b[ok]
        if len(ia) == 0:
            continue
        pa, pb = nodes[ia], nodes[ib]
        pts = pa[:, None, :] + t[None, :, None] * (pb - pa)[:, None, :]
        free_edge = free.is_free(pts).all(axis=1)
        rows.append(ia[free_edge])
        cols.append(ib[free_edge])
    r = np.concatenate(rows) if rows else np.zeros(0, dtype=np.int64)
    c = np.concatenate(cols) if cols else np.zeros(0, dtype=np.int64)
    graph = coo_matrix((np.ones(len(r)), (r, c)), shape=(len(nodes), len(nodes))).tocsr()
    reached = np.zeros(len(nodes), dtype=bool)
    start = np.nonzero(np.all(np.abs(nodes - np.asarray(origin)) < 1e-6, axis=1))[0]
    if len(start):
        order = breadth_first_order(graph, int(start[0]), directed=False, return_predecessors=False)
        reached[order] = True
    return nodes, reached


@dataclass(frozen=True)
class LatticeReach:
    """What the pose lattice through ``anchor`` reaches of a free space (:func:`lattice_reach`).

    ``anchor`` world (x, z) metres; ``step`` the lattice spacing (metres); ``nodes`` ``(K, 2)``
    float64 world (x, z) of the lattice nodes on reachable cells and ``reached`` ``(K,)`` bool those
    reached by moves from the anchor; ``floor`` ``(nz, nx)`` bool on the free space's grid, the
    reachable cells the lattice reaches; ``share`` their number over the reachable cells' (0 to 1)."""

    anchor: tuple[float, float]
    step: float
    nodes: np.ndarray
    reached: np.ndarray
    floor: np.ndarray
    share: float

    def holds(self, xz: np.ndarray, step: float) -> bool:
        """Whether the lattice of spacing ``step`` through world ``xz`` ``(2,)`` is this one and ``xz``
        one of its reached nodes: then it reaches the same floor."""
        if abs(step - self.step) > 1e-9 or not self.reached.any():
            return False
        return bool(np.any(np.all(np.abs(self.nodes[self.reached] - np.asarray(xz, dtype=np.float64)) < 1e-6,
                                  axis=1)))


def lattice_reach(free: FreeSpace, anchor: tuple[float, float], step: float = 1.5,
                  geo_cell: float = 0.2) -> LatticeReach:
    """The reachable floor of ``free`` that the lattice of spacing ``step`` (metres) through
    ``anchor`` (world x, z) reaches, and its share (the module docstring gives the rule; ``geo_cell``
    metres). About 10 ms on a generated Simple map: the lattice's moves, then one constrained dilation
    of the coarse grid."""
    nodes, reached = lattice_reachable(free, anchor, step)
    coarse, ccell, k = geodesic_grid(free.reachable, free.frame.cell, geo_cell)
    seeds = np.zeros_like(coarse)
    if reached.any():
        idx = free.frame.to_index(nodes[reached])
        seeds[idx[:, 0] // k, idx[:, 1] // k] = True
        # one dilation step moves one coarse cell in x, z or both: the chessboard metric
        seeds = ndimage.binary_dilation(seeds, structure=np.ones((3, 3), dtype=bool),
                                        iterations=max(1, int(round(step / ccell))), mask=coarse)
    floor = np.repeat(np.repeat(seeds, k, axis=0), k, axis=1)[:free.reachable.shape[0], :free.reachable.shape[1]]
    floor &= free.reachable
    total = int(free.reachable.sum())
    return LatticeReach(anchor=(float(anchor[0]), float(anchor[1])), step=float(step), nodes=nodes, reached=reached,
                        floor=floor, share=float(floor.sum()) / total if total else 0.0)
