"""Geometry stage: the layout drawn on a fine tile grid, then turned into a closed triangle mesh.

Like a Doom map, the level is 2.5D: every tile (``tile`` metres, a seed is ``seed_size / tile``
tiles) is either solid or open with a floor and a ceiling height. Rooms fill their seeds minus a
one-tile wall where they meet other spaces or the outside; corridors open a band along their
seeds; connections carve the walls (doors with a lintel, wide openings, windows with a sill and a
top); rooms get stairs, platforms, pits, crates, columns and pillars, and octagons their cut
corners.

The mesh has a horizontal quad per run of open tiles at each floor and ceiling height and a
vertical quad wherever the open height range of a tile is not open in its neighbour (walls, step
faces, lintels, sills, crate sides). Every such change of a closed surface gets a face, so the
mesh encloses the open space: a ray starting in open space always hits it. Only faces seen from
open space are emitted. Runs of equal faces are merged, and coordinates are multiples of 1/16 m,
so the mesh is exact and the same on every machine.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from nbp.scenes.generator.layout import CLEAR_MIN, FLOOR_MAX, Layout, q

QUANT = 16  # coordinates are multiples of 1/QUANT metres


@dataclass
class Tiles:
    """``(N, N)`` tile arrays: ``open`` bool; ``floor``, ``ceil`` float metres; ``room`` int id (-1);
    ``kind`` uint8 marks (0 plain, 1 door, 2 window, 3 opening, 4 stairs, 5 prop)."""

    tile: float
    open: np.ndarray
    floor: np.ndarray
    ceil: np.ndarray
    room: np.ndarray
    kind: np.ndarray
    interior: np.ndarray


def draw_tiles(lay: Layout, rng: np.random.Generator, p: dict, props: bool = True) -> Tiles:
    t = p["tile"]
    k = int(round(lay.seed_size / t))
    n = lay.grid * k + 2  # one solid tile of margin all round
    room = -np.ones((n, n), dtype=np.int64)
    room[1:-1, 1:-1] = np.kron(lay.owner, np.ones((k, k), dtype=np.int64))
    # Interior: every tile within one tile (Chebyshev) has the same room; this leaves a one-tile
    # wall on each side of a boundary between two spaces.
    same = room >= 0
    for dz in (-1, 0, 1):
        for dx in (-1, 0, 1):
            same &= np.roll(np.roll(room, dz, 0), dx, 1) == room
    interior = same
    is_corr = np.array([r.kind == "corridor" for r in lay.rooms] + [False])
    corr_tiles = is_corr[room]
    interior &= ~corr_tiles
    floor = np.zeros((n, n))
    ceil = np.zeros((n, n))
    floors = np.array([r.floor for r in lay.rooms] + [0.0])
    ceils = np.array([r.ceil for r in lay.rooms] + [0.0])
    floor[:] = floors[room]
    ceil[:] = ceils[room]
    kind = np.zeros((n, n), dtype=np.uint8)

    def seed_origin(s):  # tile index of a seed's low corner
        return 1 + s[0] * k, 1 + s[1] * k

    # Corridors: a band through seed centres, plus a stub to every connection on their seeds.
    for r in lay.rooms:
        if r.kind != "corridor":
            continue
        wt = int(round(r.width / t))
        lo = (k - wt) // 2
        for i, s in enumerate(r.seeds):
            z0, x0 = seed_origin(s)
            interior[z0 + lo:z0 + lo + wt, x0 + lo:x0 + lo + wt] = True
            if i + 1 < len(r.seeds):
                nz, nx = seed_origin(r.seeds[i + 1])
                za, zb = sorted((z0, nz))
                xa, xb = sorted((x0, nx))
                interior[za + lo:zb + lo + wt, xa + lo:xb + lo + wt] = True
    for link in lay.links:
        for r_id, s, other in ((link.a, link.seed_a, link.seed_b), (link.b, link.seed_b, link.seed_a)):
            if lay.rooms[r_id].kind != "corridor":
                continue
            wt = int(round(link.width / t))
            lo = (k - wt) // 2
            z0, x0 = seed_origin(s)
            dz, dx = other[0] - s[0], other[1] - s[1]
            c = k // 2
            if dz:  # stub from the centre to the z edge
                za, zb = (z0 + c, z0 + k) if dz > 0 else (z0, z0 + c)
                interior[za:zb, x0 + lo:x0 + lo + wt] = True
            else:
                xa, xb = (x0 + c, x0 + k) if dx > 0 else (x0, x0 + c)
                interior[z0 + lo:z0 + lo + wt, xa:xb] = True
    interior &= room >= 0
    open_ = interior.copy()

    # Connections: carve the two wall tiles across the shared edge.
    passages = []
    for link in lay.links:
        sa, sb = link.seed_a, link.seed_b
        dz, dx = sb[0] - sa[0], sb[1] - sa[1]
        za, xa = seed_origin(sa)
        wt = max(1, int(round(link.width / t)))
        o = int(round(link.offset / t)) - wt // 2
        code = {"door": 1, "window": 2, "open": 3}[link.kind]
        if dz:  # edge along x at the boundary row
        # rows: last row of the lower seed and first row of the upper one
            edge = za + k if dz > 0 else za
            zs = slice(edge - 1, edge + 1)
            xs = slice(xa + o, xa + o + wt)
        else:
            edge = xa + k if dx > 0 else xa
            xs = slice(edge - 1, edge + 1)
            zs = slice(za + o, za + o + wt)
        open_[zs, xs] = True
        floor[zs, xs] = link.bottom
        ceil[zs, xs] = link.top
        kind[zs, xs] = code
        passages.append((zs, xs, link))

    _octagons(lay, open_, interior, room, kind, k, rng, t)
    _stairs(lay, passages, open_, interior, floor, room, kind, rng, t, p["stairs_prob"])
    if props:
        _platforms_and_pits(lay, interior, floor, room, kind, rng, p, k)
        _props(lay, open_, interior, floor, ceil, room, kind, rng, p, k, t)
    floor[~open_] = 0.0
    ceil[~open_] = 0.0
    return Tiles(t, open_, floor, ceil, room, kind, interior)


def _octagons(lay, open_, interior, room, kind, k, rng, t):
    for r in lay.rooms:
        if r.kind != "octagon":
            continue
        zs = [s[0] for s in r.seeds]
        xs = [s[1] for s in r.seeds]
        z0, z1 = 1 + min(zs) * k + 1, 1 + (max(zs) + 1) * k - 1  # interior bounds (exclusive end)
        x0, x1 = 1 + min(xs) * k + 1, 1 + (max(xs) + 1) * k - 1
        side = min(z1 - z0, x1 - x0)
        c = int(rng.integers(max(2, side // 5), max(3, side // 3) + 1))
        zz, xx = np.mgrid[z0:z1, x0:x1]
        # Keep doors reachable: no cut within three tiles of a passage.
        m = 4  # the dilation sees passages up to m tiles outside the box
        za, xa = max(0, z0 - m), max(0, x0 - m)
        near = ndimage.binary_dilation(kind[za:z1 + m, xa:x1 + m] > 0, iterations=3)
        near = near[z0 - za:z0 - za + (z1 - z0), x0 - xa:x0 - xa + (x1 - x0)]
        for cz, cx in ((z0, x0), (z0, x1 - 1), (z1 - 1, x0), (z1 - 1, x1 - 1)):
            cut = (np.abs(zz - cz) + np.abs(xx - cx)) < c
            cut &= room[z0:z1, x0:x1] == r.id
            if np.any(cut & near):
                continue
            open_[z0:z1, x0:x1][cut] = False
            interior[z0:z1, x0:x1][cut] = False


def _stairs(lay, passages, open_, interior, floor, room, kind, rng, t, prob):
    """Stairs down into the lower space of a tree connection whose floors differ."""
    tread = max(1, int(round(0.5 / t)))
    for zs, xs, link in passages:
        if link.kind == "window" or not link.tree:
            continue
        ra, rb = lay.rooms[link.a], lay.rooms[link.b]
        low = ra if ra.floor < rb.floor else rb
        diff = abs(ra.floor - rb.floor)
        if diff < 0.25 or rng.random() >= prob:
            continue
        seed = link.seed_a if low is ra else link.seed_b
        other = link.seed_b if low is ra else link.seed_a
        dz, dx = seed[0] - other[0], seed[1] - other[1]  # into the low space
        steps = int(np.ceil(diff / 0.25))
        # Walk into the low space from the passage, tread by tread, while the tiles are its interior.
        z_lo, z_hi, x_lo, x_hi = zs.start, zs.stop, xs.start, xs.stop
        if dz:
            row = z_hi if dz > 0 else z_lo - 1
            cells = [(slice(row + dz * i, row + dz * i + 1), slice(x_lo, x_hi)) for i in range(steps * tread)]
        else:
            col = x_hi if dx > 0 else x_lo - 1
            cells = [(slice(z_lo, z_hi), slice(col + dx * i, col + dx * i + 1)) for i in range(steps * tread)]
        ok = 0
        for zsl, xsl in cells:
            if zsl.start < 0 or xsl.start < 0 or zsl.stop > room.shape[0] or xsl.stop > room.shape[1]:
                break
            sub_i = interior[zsl, xsl]
            if sub_i.size == 0 or not sub_i.all() or not (room[zsl, xsl] == low.id).all() or (kind[zsl, xsl] != 0).any():
                break
            ok += 1
        n_steps = ok // tread
        if n_steps < 2:
            continue
        top = link.bottom
        levels = [q(top - (i + 1) * (top - low.floor) / (n_steps + 1), 1 / QUANT) for i in range(n_steps)]
        for i in range(n_steps):
            for j in range(tread):
                zsl, xsl = cells[i * tread + j]
                floor[zsl, xsl] = levels[i]
                kind[zsl, xsl] = 4


def _platforms_and_pits(lay, interior, floor, room, kind, rng, p, k):
    for r in lay.rooms:
        if r.kind == "corridor":
            continue
        for what, prob in (("platform", p["platform_prob"]), ("pit", p["pit_prob"])):
            if rng.random() >= prob * min(3, len(r.seeds)):
                continue
            s = r.seeds[int(rng.integers(len(r.seeds)))]
            z0, x0 = 1 + s[0] * k, 1 + s[1] * k
            hz, hx = (int(rng.integers(k // 3, k - 3)) for _ in range(2))
            oz, ox = (int(rng.integers(2, max(3, k - h - 1))) for h in (hz, hx))
            zsl, xsl = slice(z0 + oz, z0 + oz + hz), slice(x0 + ox, x0 + ox + hx)
            # Only plain interior tiles of this room, away from its walls and doors.
            safe = ndimage.binary_erosion(interior & (room == r.id) & (kind == 0), iterations=3)
            region = np.zeros_like(interior)
            region[zsl, xsl] = True
            region &= safe
            if not region.any():
                continue
            if what == "platform":
                floor[region] = min(FLOOR_MAX, q(r.floor + rng.uniform(0.25, 0.75)))
            else:
                floor[region] = q(r.floor - rng.uniform(1.0, 3.0))
            kind[region] = 6 if what == "platform" else 7


def _props(lay, open_, interior, floor, ceil, room, kind, rng, p, k, t):
    """Crates (boxes, low ones seen over, tall ones blocking), columns, hall pillars."""
    for r in lay.rooms:
        if r.kind == "corridor":
            continue
        mine = interior & (room == r.id)
        safe = ndimage.binary_erosion(mine & (kind == 0), iterations=4)
        if r.kind == "hall":
            seeds = set(r.seeds)
            for sz, sx in r.seeds:
                # A pillar at each seed corner shared by four seeds of the hall.
                if {(sz + 1, sx), (sz, sx + 1), (sz + 1, sx + 1)} <= seeds:
                    cz, cx = 1 + (sz + 1) * k, 1 + (sx + 1) * k
                    open_[cz - 1:cz + 1, cx - 1:cx + 1] = False
                    kind[cz - 1:cz + 1, cx - 1:cx + 1] = 5
        n_crates = int(rng.poisson(p["crates"] * len(r.seeds) * (1.5 if r.kind == "yard" else 1.0)))
        n_cols = int(rng.poisson(p["columns"] * (1 + len(r.seeds) / 4)))
        cells = np.argwhere(safe)
        if len(cells) == 0:
            continue
        for i in range(n_crates + n_cols):
            cz, cx = cells[int(rng.integers(len(cells)))]
            size = int(rng.integers(2, 5))
            zsl, xsl = slice(cz, cz + size), slice(cx, cx + size)
            if not safe[zsl, xsl].all() or (kind[zsl, xsl] != 0).any():
                continue
            if i < n_crates:
                base = float(floor[zsl, xsl].max())
                hgt = q(rng.choice([0.5, 0.75, 1.0, 1.25, 1.5, 2.0]))
                floor[zsl, xsl] = min(q(base + hgt), float(ceil[zsl, xsl].min()) - 0.5)
            else:
                open_[zsl, xsl] = False
            kind[zsl, xsl] = 5


# --------------------------------------------------------------------------------------------- mesh


def _runs(valid: np.ndarray, keys: tuple[np.ndarray, ...]):
    """Runs along axis 1 of ``valid`` tiles with equal ``keys``: (row, start, stop, key values...)."""
    nz, nx = valid.shape
    v = valid
    change = np.zeros_like(v)
    change[:, 0] = v[:, 0]
    diff = np.zeros((nz, nx - 1), dtype=bool)
    for key in keys:
        diff |= key[:, 1:] != key[:, :-1]
    change[:, 1:] = v[:, 1:] & (~v[:, :-1] | diff)
    iz, ix = np.nonzero(change)
    # Each run ends at the first tile after its start that is invalid or starts a new run.
    ends = np.zeros_like(v)
    ends[:, :-1] = v[:, :-1] & (~v[:, 1:] | diff)
    ends[:, -1] = v[:, -1]
    ez, ex = np.nonzero(ends)
    return iz, ix, ex + 1, tuple(key[iz, ix] for key in keys)


def _rects(valid: np.ndarray, value: np.ndarray):
    """Greedy rectangles of ``valid`` tiles with equal ``value``: rows of runs merged when a run
    repeats exactly on the next row. Returns (z0, z1, x0, x1, value) arrays (tile units)."""
    iz, x0, x1, (val,) = _runs(valid, (value,))
    if len(iz) == 0:
        return (np.zeros(0, dtype=np.int64),) * 4 + (np.zeros(0),)
    order = np.lexsort((iz, val, x1, x0))
    iz, x0, x1, val = iz[order], x0[order], x1[order], val[order]
    new = np.ones(len(iz), dtype=bool)
    new[1:] = ~((x0[1:] == x0[:-1]) & (x1[1:] == x1[:-1]) & (val[1:] == val[:-1]) & (iz[1:] == iz[:-1] + 1))
    first = np.nonzero(new)[0]
    last = np.append(first[1:] - 1, len(iz) - 1)
    return iz[first], iz[last] + 1, x0[first], x1[first], val[first]


def build_mesh(tiles: Tiles) -> tuple[np.ndarray, np.ndarray]:
    """The closed mesh of the open tiles: ``(V, 3)`` float64 vertices, ``(F, 3)`` int64 faces.

    Tile ``[iz, ix]`` spans x in ``[ix, ix+1] * tile`` and z in ``[iz, iz+1] * tile``; faces face
    the open side. Vertex order and face order depend only on the tiles.
    """
    t = tiles.tile
    op, fl, ce = tiles.open, tiles.floor, tiles.ceil
    quads = []  # (M, 4, 3) corner arrays, each with its wanted normal (M, 3)
    normals = []
    for value, up in ((fl, 1.0), (ce, -1.0)):
        z0, z1, x0, x1, y = _rects(op, value)
        c = np.stack([
            np.stack([x0, y / t, z0], 1), np.stack([x1, y / t, z0], 1),
            np.stack([x1, y / t, z1], 1), np.stack([x0, y / t, z1], 1)], 1).astype(np.float64)
        quads.append(c)
        normals.append(np.tile([0.0, up, 0.0], (len(c), 1)))
    # Vertical faces: for each side of each open tile, the parts of its open height range that
    # are closed on the other side.
    nz, nx = op.shape
    for axis in (0, 1):
        for sgn in (1, -1):
            nb_open = np.roll(op, -sgn, axis)
            nb_f = np.roll(fl, -sgn, axis)
            nb_c = np.roll(ce, -sgn, axis)
            if axis == 0:
                edge = slice(nz - 1, nz) if sgn > 0 else slice(0, 1)
                nb_open[edge, :] = False
            else:
                edge = slice(nx - 1, nx) if sgn > 0 else slice(0, 1)
                nb_open[:, edge] = False
            parts = []
            full = op & ~nb_open
            parts.append((full, fl, ce))
            both = op & nb_open
            parts.append((both & (nb_f > fl), fl, np.minimum(ce, nb_f)))
            parts.append((both & (nb_c < ce), np.maximum(fl, nb_c), ce))
            for valid, y0, y1 in parts:
                valid = valid & (y1 > y0)
                if not valid.any():
                    continue
                if axis == 0:  # faces on z lines, runs along x
                    iz, a0, a1, (lo, hi) = _runs(valid, (y0, y1))
                    zl = (iz + (1 if sgn > 0 else 0)).astype(np.float64)
                    c = np.stack([
                        np.stack([a0, lo / t, zl], 1), np.stack([a1, lo / t, zl], 1),
                        np.stack([a1, hi / t, zl], 1), np.stack([a0, hi / t, zl], 1)], 1).astype(np.float64)
                    nrm = np.tile([0.0, 0.0, -float(sgn)], (len(c), 1))
                else:  # faces on x lines, runs along z (transpose)
                    ix, a0, a1, (lo, hi) = _runs(valid.T, (y0.T, y1.T))
                    xl = (ix + (1 if sgn > 0 else 0)).astype(np.float64)
                    c = np.stack([
                        np.stack([xl, lo / t, a0], 1), np.stack([xl, lo / t, a1], 1),
                        np.stack([xl, hi / t, a1], 1), np.stack([xl, hi / t, a0], 1)], 1).astype(np.float64)
                    nrm = np.tile([-float(sgn), 0.0, 0.0], (len(c), 1))
                quads.append(c)
                normals.append(nrm)
    quads = np.concatenate(quads) * t  # metres
    normals = np.concatenate(normals)
    # Centre the map on the origin in XZ.
    half = 0.5 * nx * t
    quads[:, :, 0] -= half
    quads[:, :, 2] -= half
    tri = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]], axis=0)
    nrm = np.concatenate([normals, normals])
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    flip = np.einsum("ij,ij->i", cross, nrm) < 0
    tri[flip] = tri[flip][:, [0, 2, 1]]
    keys = np.round(tri.reshape(-1, 3) * QUANT).astype(np.int64)
    uniq, inv = np.unique(keys, axis=0, return_inverse=True)
    faces = inv.reshape(-1, 3).astype(np.int64)
    vertices = uniq.astype(np.float64) / QUANT
    return vertices, faces


def tile_to_world(tiles: Tiles, iz: np.ndarray, ix: np.ndarray) -> np.ndarray:
    """Centres of tiles ``[iz, ix]`` as world ``(..., 2)`` (x, z)."""
    n = tiles.open.shape[1]
    half = 0.5 * n * tiles.tile
    return np.stack([(np.asarray(ix) + 0.5) * tiles.tile - half, (np.asarray(iz) + 0.5) * tiles.tile - half], -1)


def world_to_tile(tiles: Tiles, xz: np.ndarray) -> np.ndarray:
    n = tiles.open.shape[1]
    half = 0.5 * n * tiles.tile
    xz = np.asarray(xz, dtype=np.float64)
    ix = np.floor((xz[..., 0] + half) / tiles.tile).astype(np.int64)
    iz = np.floor((xz[..., 1] + half) / tiles.tile).astype(np.int64)
    return np.stack([iz, ix], -1)


__all__ = ["Tiles", "draw_tiles", "build_mesh", "tile_to_world", "world_to_tile", "CLEAR_MIN"]
