"""Which ground-truth points can be seen from the reachable free space, and where the walkable
floor is: both by ray casting against the scene's mesh (:class:`nbp.render.raycast.RayCaster`).

A ground-truth point ``g`` is **visible** when the ray from some viewpoint ``v`` towards it meets
the mesh first no nearer than ``tol`` metres before ``g`` (``t >= |g - v| - tol``; a ray that
misses, through a crack between triangles, counts as reaching ``g``). Viewpoints lie on the
agent's moving plane (``FreeSpace.plane_y``, where the camera always is) over the reachable free
space, one per ``spacing`` x ``spacing`` block of reachable cells. Each point is tried from its
``nearest`` viewpoints first, then from ``random`` viewpoints drawn over the whole reachable space
in rounds (a point found visible is not tried again). A point that no try reaches is dropped: the
outer faces of outer walls, a slab's underside, the inside of closed boxes, surfaces of rooms the
agent can neither enter nor look into. The test ignores the camera's field of view and range: a
point is kept when some direction from the plane sees it.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from nbp.config import CoverageConfig
from nbp.render.raycast import RayCaster
from nbp.scenes.freespace import FreeSpace

#: Rays cast per call of the ray caster: bounds the memory of one batch (about 100 bytes a ray).
RAY_BATCH = 1 << 20


def viewpoints(free: FreeSpace, spacing: float) -> np.ndarray:
    """One viewpoint per ``spacing`` x ``spacing`` m block of the grid that holds reachable cells:
    the reachable cell nearest the block's centre, at the moving plane's height.

    Returns ``(V, 3)`` float64 world metres (x, ``free.plane_y``, z); empty when nothing is reachable.
    Every reachable cell has a viewpoint within ``spacing * sqrt(2)`` (a narrow corridor too)."""
    cells = np.argwhere(free.reachable)
    if len(cells) == 0:
        return np.zeros((0, 3))
    k = max(1, int(round(spacing / free.frame.cell)))
    block = cells // k
    off = cells - (block * k + (k - 1) / 2.0)
    dist = (off**2).sum(axis=1)
    block_id = block[:, 0] * (int(block[:, 1].max()) + 1) + block[:, 1]
    order = np.lexsort((dist, block_id))  # by block, nearest the centre first
    first = np.ones(len(order), dtype=bool)
    first[1:] = block_id[order[1:]] != block_id[order[:-1]]
    xz = free.frame.to_world(cells[order[first]])
    return np.column_stack([xz[:, 0], np.full(len(xz), free.plane_y), xz[:, 1]])


def visible_points(caster: RayCaster, points: np.ndarray, views: np.ndarray, nearest: int, random: int,
                   tol: float, seed: int) -> np.ndarray:
    """Which of ``points`` ``(N, 3)`` float metres some of ``views`` ``(V, 3)`` float metres sees
    (module docstring): ``nearest`` nearest viewpoints, then up to ``random`` random ones, with
    the occlusion tolerance ``tol`` metres; random viewpoints are drawn with ``seed``.

    Returns ``(N,)`` bool. Same inputs, same result."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    seen = np.zeros(len(points), dtype=bool)
    if len(points) == 0 or len(views) == 0:
        return seen
    if nearest > 0:
        k = min(nearest, len(views))
        idx = cKDTree(views).query(points, k=k)[1].reshape(len(points), k)
        _try(caster, points, views, idx, np.arange(len(points)), seen, tol)
    rng = np.random.default_rng(seed)
    done = 0
    while done < random:  # rounds, so that a point seen early costs no more rays
        n = min(max(nearest, 8), random - done)
        todo = np.flatnonzero(~seen)
        if len(todo) == 0:
            break
        idx = rng.integers(0, len(views), size=(len(todo), n))
        _try(caster, points[todo], views, idx, todo, seen, tol)
        done += n
    return seen


def _try(caster: RayCaster, points: np.ndarray, views: np.ndarray, idx: np.ndarray, ids: np.ndarray,
         seen: np.ndarray, tol: float) -> None:
    """Cast from ``views[idx[i, j]]`` towards ``points[i]`` (``idx`` ``(n, k)``); set ``seen[ids[i]]``
    where one of the ``k`` rays reaches the point."""
    k = idx.shape[1]
    per = max(1, RAY_BATCH // k)
    for lo in range(0, len(points), per):
        p = points[lo:lo + per]
        v = views[idx[lo:lo + per]]  # (n, k, 3)
        d = p[:, None, :] - v
        dist = np.linalg.norm(d, axis=2)
        d /= np.maximum(dist, 1e-12)[:, :, None]
        t, _ = caster.intersect(v.reshape(-1, 3), d.reshape(-1, 3))
        reached = (t.reshape(dist.shape) >= dist - tol).any(axis=1)
        seen[ids[lo:lo + per][reached]] = True


def visible_ground_truth(gt_points: np.ndarray, free: FreeSpace, coverage: CoverageConfig,
                         caster: RayCaster) -> np.ndarray:
    """The points of ``gt_points`` ``(N, 3)`` float32 metres that the reachable free space of
    ``free`` sees (the module docstring, with ``coverage``'s ``gt_visible_*`` settings),
    in their order: ``(M, 3)`` float32, ``M <= N``."""
    views = viewpoints(free, coverage.gt_visible_spacing)
    keep = visible_points(caster, gt_points, views, coverage.gt_visible_nearest, coverage.gt_visible_random,
                          coverage.gt_visible_tol, coverage.gt_seed)
    return np.ascontiguousarray(gt_points[keep])


#: Faces whose normal is within this cosine of the vertical are horizontal (candidate floors).
FLOOR_FLAT_COS = 0.985  # 10 degrees
#: Horizontal faces less than this apart in height (metres) form one level.
FLOOR_LEVEL_GAP = 0.02
#: Probes cast upwards from each level, area-weighted over its faces.
FLOOR_PROBES = 64
#: The floor is the lowest level whose walkable area is at least this share of the largest one's.
FLOOR_LEVEL_SHARE = 0.5


def walkable_floor(caster: RayCaster, vertices: np.ndarray, faces: np.ndarray, headroom: float,
                   seed: int = 0) -> float | None:
    """The height (metres, world y) of the walkable floor of a mesh, or None when it has no
    horizontal surface with headroom.

    Horizontal faces (``FLOOR_FLAT_COS``, either winding) are grouped into levels of heights within
    ``FLOOR_LEVEL_GAP``. From ``FLOOR_PROBES`` points of each level, a ray cast upwards from 1 cm
    above it tells whether ``headroom`` metres are free there (a miss counts as free): the top of
    a slab has the room's height above it, its underside the slab's thickness. A level's walkable
    area is its area times the share of its free probes; the floor is the lowest level with at
    least ``FLOOR_LEVEL_SHARE`` of the largest walkable area (a roof over the floor has as much,
    a table top, a step or a speck of scan noise far less). ``vertices`` ``(V, 3)`` float metres,
    ``faces`` ``(F, 3)`` int; ``seed`` draws the probes."""
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(cross, axis=1)
    flat = np.abs(cross[:, 1]) >= FLOOR_FLAT_COS * np.maximum(norm, 1e-300)
    flat &= norm > 0
    if not flat.any():
        return None
    area = 0.5 * norm[flat]
    tri = tri[flat]
    height = tri[:, :, 1].mean(axis=1)
    order = np.argsort(height, kind="stable")
    height, area, tri = height[order], area[order], tri[order]
    level = np.concatenate([[0], np.cumsum(np.diff(height) > FLOOR_LEVEL_GAP)])
    n_levels = int(level[-1]) + 1
    level_area = np.bincount(level, weights=area, minlength=n_levels)
    level_height = np.bincount(level, weights=area * height, minlength=n_levels) / level_area
    rng = np.random.default_rng(seed)
    origins, owner = [], []
    for i in range(n_levels):
        members = np.flatnonzero(level == i)
        pick = rng.choice(members, size=FLOOR_PROBES, p=area[members] / area[members].sum())
        r = rng.random((FLOOR_PROBES, 2))
        r = np.where(r.sum(axis=1, keepdims=True) > 1, 1 - r, r)  # uniform on the triangle
        t = tri[pick]
        origins.append(t[:, 0] + r[:, :1] * (t[:, 1] - t[:, 0]) + r[:, 1:] * (t[:, 2] - t[:, 0]))
        owner.append(np.full(FLOOR_PROBES, i))
    o = np.concatenate(origins)
    o[:, 1] += 0.01
    up = np.broadcast_to(np.array([0.0, 1.0, 0.0]), o.shape)
    t, _ = caster.intersect(o, up)
    free = np.bincount(np.concatenate(owner), weights=(t > headroom).astype(np.float64), minlength=n_levels)
    walkable = level_area * free / FLOOR_PROBES
    if walkable.max() <= 0:
        return None
    return float(level_height[np.flatnonzero(walkable >= FLOOR_LEVEL_SHARE * walkable.max())[0]])
