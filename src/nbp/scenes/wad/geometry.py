"""From map arrays to a triangle mesh: sector polygons, floors, ceilings, walls.

Sector outlines: each sector collects its boundary edges (lines with that sector on exactly one
side), shapely nodes and polygonizes them into the faces of their arrangement, and a face belongs
to the sector when an odd number of face outlines contain it (even-odd, which resolves holes and
islands). Faces are triangulated with mapbox-earcut; the triangles' area equals the polygons'.

All coordinates here are Doom units; :func:`to_world` maps Doom (x, y, z) to the Y-up world
(x, z, -y) / units_per_metre.
"""

from __future__ import annotations

from dataclasses import dataclass

import mapbox_earcut
import numpy as np
import shapely
from shapely.geometry import Polygon

from nbp.errors import NbpError
from nbp.scenes.wad.reader import MapData

SKY = "F_SKY1"


@dataclass
class SectorShape:
    polygons: list[Polygon]  # disjoint pieces (with holes), Doom units
    area: float  # shapely area of the pieces
    triangles: np.ndarray  # (T, 3, 2) float64 Doom x, y
    dangling: int  # boundary edges that close no polygon

    @property
    def triangle_area(self) -> float:
        return float(_tri_area(self.triangles).sum())


def _tri_area(tri: np.ndarray) -> np.ndarray:
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    return 0.5 * np.abs((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))


def line_sectors(md: MapData) -> tuple[np.ndarray, np.ndarray]:
    """Front and back sector of every line, -1 where the side is absent: two ``(L,)`` int64."""
    fs = np.where(md.front >= 0, md.side_sector[np.maximum(md.front, 0)], -1)
    bs = np.where(md.back >= 0, md.side_sector[np.maximum(md.back, 0)], -1)
    return fs, bs


def sector_shapes(md: MapData) -> dict[int, SectorShape]:
    """Polygons and triangles of every sector that has boundary lines. Raises NbpError for a
    sector whose lines close no polygon at all."""
    fs, bs = line_sectors(md)
    a = md.vertices[md.v1]
    b = md.vertices[md.v2]
    nonzero = np.any(a != b, axis=1)
    edges: dict[int, list[int]] = {}
    for i in np.flatnonzero(nonzero & (fs != bs)):
        for s in (fs[i], bs[i]):
            if s >= 0:
                edges.setdefault(int(s), []).append(int(i))
    out = {}
    for s, ids in edges.items():
        out[s] = _sector_shape(s, a[ids], b[ids])
    return out


def _sector_shape(s: int, a: np.ndarray, b: np.ndarray) -> SectorShape:
    segs = np.stack([a, b], axis=1)
    noded = shapely.node(shapely.multilinestrings(shapely.linestrings(segs)))
    faces, cuts, dangles, invalid = shapely.polygonize_full(shapely.get_parts(noded))
    faces = [f for f in shapely.get_parts(faces) if f.area > 0]
    n_dangling = len(shapely.get_parts(dangles)) + len(shapely.get_parts(cuts))
    if not faces:
        # A sliver sector (its lines drawn over each other, zero area) is harmless; lines that
        # leave the outline open are an error.
        und = np.sort(segs.reshape(-1, 2, 2).view(np.complex128).reshape(-1, 2), axis=1)
        _, counts = np.unique(und, axis=0, return_counts=True)
        if np.all(counts % 2 == 0):
            return SectorShape(polygons=[], area=0.0, triangles=np.zeros((0, 3, 2)), dangling=0)
        raise NbpError(f"sector {s} is not closed: its {len(segs)} boundary lines form no polygon")
    shells = [Polygon(f.exterior) for f in faces]
    tree = shapely.STRtree(shells)
    keep = []
    for f in faces:
        p = f.representative_point()
        hits = tree.query(p, predicate="within")
        if len(hits) % 2 == 1:
            keep.append(f)
    tris = [_triangulate(f) for f in keep]
    tri = np.concatenate(tris, axis=0) if tris else np.zeros((0, 3, 2))
    return SectorShape(polygons=keep, area=float(sum(f.area for f in keep)), triangles=tri, dangling=n_dangling)


def _triangulate(poly: Polygon) -> np.ndarray:
    """Earcut, or GEOS's constrained Delaunay triangulation where earcut's triangles do not add up
    to the polygon's area (it can fail on polygons with many holes)."""
    tri = _earcut(poly)
    if abs(_tri_area(tri).sum() - poly.area) <= 1e-9 * max(poly.area, 1.0):
        return tri
    parts = shapely.get_parts(shapely.constrained_delaunay_triangles(poly))
    return np.array([np.asarray(t.exterior.coords)[:3] for t in parts], dtype=np.float64).reshape(-1, 3, 2)


def _earcut(poly: Polygon) -> np.ndarray:
    """``(T, 3, 2)`` triangles of a polygon with holes."""
    rings = [np.asarray(poly.exterior.coords)[:-1]] + [np.asarray(r.coords)[:-1] for r in poly.interiors]
    verts = np.concatenate(rings, axis=0)
    ends = np.cumsum([len(r) for r in rings]).astype(np.uint32)
    idx = mapbox_earcut.triangulate_float64(verts, ends)
    return verts[np.asarray(idx, dtype=np.int64).reshape(-1, 3)]


def sector_at(shapes: dict[int, SectorShape], x: float, y: float) -> int | None:
    """The sector whose polygon contains Doom point (x, y); the smallest one if several do."""
    p = shapely.Point(x, y)
    best = None
    for s, sh in shapes.items():
        for poly in sh.polygons:
            if poly.covers(p) and (best is None or sh.area < shapes[best].area):
                best = s
    return best


@dataclass
class MapMesh:
    """Triangles in Doom units: ``tri (F, 3, 3)`` float64 Doom (x, y, z); ``kind (F,)`` uint8
    (0 floor, 1 ceiling, 2 wall, 3 mid texture); ``unknown_mid_textures``: names of the mid
    textures drawn without a known height (over the whole opening)."""

    tri: np.ndarray
    kind: np.ndarray
    unknown_mid_textures: tuple[str, ...] = ()


def _quads(p: np.ndarray, q: np.ndarray, z0: np.ndarray, z1: np.ndarray) -> np.ndarray:
    """Vertical quads over 2D segments p->q from z0 to z1, as ``(2N, 3, 3)`` triangles."""
    n = len(p)
    a0 = np.column_stack([p, z0])
    b0 = np.column_stack([q, z0])
    a1 = np.column_stack([p, z1])
    b1 = np.column_stack([q, z1])
    t1 = np.stack([a0, b0, b1], axis=1)
    t2 = np.stack([a0, b1, a1], axis=1)
    return np.stack([t1, t2], axis=1).reshape(2 * n, 3, 3)


def build_mesh(md: MapData, shapes: dict[int, SectorShape], tex_heights: dict[str, int],
               sky_caps: bool = True) -> MapMesh:
    """Floors, ceilings (sky ceilings included, as caps) and walls of the map.

    One-sided lines: a wall from floor to ceiling. Two-sided lines: the lower part between the two
    floors and the upper part between the two ceilings (also between two sky ceilings, where the
    engine draws nothing, so that the caps close); on blocking lines, a mid texture where set, over the texture's
    height (from TEXTURE1/2; the whole opening when unknown), clipped to the opening.
    ``sky_caps=False`` drops sky ceilings and the upper walls between two sky sectors, as the
    engine draws them (for comparing with its depth buffer; such a mesh is not closed).
    """
    sky = np.array([t == SKY for t in md.tex_ceil], dtype=bool)
    parts, kinds = [], []
    for s, sh in shapes.items():
        if len(sh.triangles) == 0:
            continue
        t = sh.triangles
        n = len(t)
        fz = np.full((n, 3, 1), md.floor[s])
        cz = np.full((n, 3, 1), md.ceil[s])
        floor = np.concatenate([t, fz], axis=2)
        ceil = np.concatenate([t[:, ::-1], cz], axis=2)
        parts += [floor]
        kinds += [np.zeros(n, np.uint8)]
        if md.ceil[s] != md.floor[s] and (sky_caps or not sky[s]):
            parts.append(ceil)
            kinds.append(np.ones(n, np.uint8))
    fs, bs = line_sectors(md)
    a = md.vertices[md.v1]
    b = md.vertices[md.v2]
    ok = np.any(a != b, axis=1) & (fs >= 0)
    one = ok & (bs < 0)
    if np.any(one):
        # The front side is on the right of v1 -> v2; the quad faces it.
        w = _quads(b[one], a[one], md.floor[fs[one]], md.ceil[fs[one]])
        parts.append(w)
        kinds.append(np.full(len(w), 2, np.uint8))
    two = ok & (bs >= 0) & (fs != bs)
    if np.any(two):
        f1, f2 = md.floor[fs[two]], md.floor[bs[two]]
        c1, c2 = md.ceil[fs[two]], md.ceil[bs[two]]
        pa, pb = a[two], b[two]
        lo = f1 != f2
        if np.any(lo):
            w = _quads(pb[lo], pa[lo], np.minimum(f1, f2)[lo], np.maximum(f1, f2)[lo])
            parts.append(w)
            kinds.append(np.full(len(w), 2, np.uint8))
        hi = c1 != c2
        if not sky_caps:
            hi &= ~(sky[fs[two]] & sky[bs[two]])
        if np.any(hi):
            w = _quads(pb[hi], pa[hi], np.minimum(c1, c2)[hi], np.maximum(c1, c2)[hi])
            parts.append(w)
            kinds.append(np.full(len(w), 2, np.uint8))
    mids, unknown = _mid_textures(md, fs, bs, a, b, ok, tex_heights)
    if mids is not None:
        parts.append(mids)
        kinds.append(np.full(len(mids), 3, np.uint8))
    if not parts:
        raise NbpError("the map has no geometry")
    tri = np.concatenate(parts, axis=0)
    kind = np.concatenate(kinds)
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    keep = area > 0
    return MapMesh(tri=tri[keep], kind=kind[keep], unknown_mid_textures=tuple(sorted(unknown)))


def _mid_textures(md, fs, bs, a, b, ok, tex_heights):
    # Only lines that block the player: there a middle texture is bars, a railing or a window.
    # On passable lines it is decoration the player walks through (waterfalls, vines).
    two = np.flatnonzero(ok & (md.back >= 0) & (fs != bs) & md.blocking)
    p, q, z0, z1 = [], [], [], []
    unknown: set[str] = set()
    for i in two:
        for side in (md.front[i], md.back[i]):
            tex = md.tex_mid[side]
            if tex in ("-", "", "AASTINKY"):
                continue
            lo = max(md.floor[fs[i]], md.floor[bs[i]])
            hi = min(md.ceil[fs[i]], md.ceil[bs[i]])
            if hi <= lo:
                break
            h = tex_heights.get(tex)
            off = md.side_offset_y[side]
            if h is None:
                bot, top = lo, hi
                unknown.add(tex)
            elif md.lower_unpegged[i]:
                bot = lo + off
                top = bot + h
            else:
                top = hi + off
                bot = top - h
            bot, top = max(bot, lo), min(top, hi)
            if top > bot:
                p.append(b[i])
                q.append(a[i])
                z0.append(bot)
                z1.append(top)
            break  # one quad per line even when both sides set a mid texture
    if not p:
        return None, unknown
    return _quads(np.array(p), np.array(q), np.array(z0), np.array(z1)), unknown


def to_world(points: np.ndarray, units_per_metre: float) -> np.ndarray:
    """Doom ``(..., 3)`` (x, y, z) -> world Y-up metres (x, z, -y) / units_per_metre."""
    p = np.asarray(points, dtype=np.float64)
    return np.stack([p[..., 0], p[..., 2], -p[..., 1]], axis=-1) / units_per_metre


def indexed(tri_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Triangle soup ``(F, 3, 3)`` -> ``vertices (V, 3)``, ``faces (F, 3)`` with exact duplicates merged."""
    flat = tri_world.reshape(-1, 3)
    verts, inv = np.unique(flat, axis=0, return_inverse=True)
    return verts, inv.reshape(-1, 3).astype(np.int64)
