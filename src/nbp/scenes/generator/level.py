"""One generated map: layout, geometry, checks (connected free space holding every room), stats."""

from __future__ import annotations

import io
import zlib
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from nbp.config import AgentConfig, CoverageConfig
from nbp.errors import NbpError
from nbp.scenes.generator.geometry import Tiles, build_mesh, draw_tiles, tile_to_world, world_to_tile
from nbp.scenes.generator.layout import Layout, add_extra_links, assign_heights, grow_layout
from nbp.scenes.generator.params import level_params
from nbp.scenes.mesh import mesh_from_arrays
from nbp.scenes.navigation import floor_space, lattice_reachable, navigation_complexity
from nbp.scenes.scene import build_scene

GENERATOR_VERSION = 1
#: Free-space grid used for the checks and the stats at generation (coarser than simulation's).
CHECK_AGENT = AgentConfig(grid_cell=0.1)


@dataclass
class GeneratedMap:
    level: str
    seed: int
    params: dict
    vertices: np.ndarray  # (V, 3) float64 metres, Y up
    faces: np.ndarray  # (F, 3) int64
    meta: dict
    layout: Layout
    tiles: Tiles

    def obj_text(self) -> str:
        return obj_text(self.vertices, self.faces, f"nbp generator v{GENERATOR_VERSION} level={self.level} seed={self.seed}")


def obj_text(vertices: np.ndarray, faces: np.ndarray, comment: str = "") -> str:
    """Wavefront OBJ with fixed formatting (4 decimals), so equal arrays give equal bytes."""
    buf = io.StringIO()
    if comment:
        buf.write(f"# {comment}\n")
    np.savetxt(buf, vertices, fmt="v %.4f %.4f %.4f")
    np.savetxt(buf, faces + 1, fmt="f %d %d %d")
    return buf.getvalue()


def _check_params(p: dict) -> None:
    k = p["seed_size"] / p["tile"]
    if abs(k - round(k)) > 1e-9 or abs(p["tile"] * 16 - round(p["tile"] * 16)) > 1e-9:
        raise NbpError(f"generator: tile ({p['tile']}) must be a multiple of 1/16 m dividing seed_size ({p['seed_size']})")
    if round(k) < 8:
        raise NbpError("generator: a seed must be at least 8 tiles (raise seed_size or lower tile)")
    m = p["seed_size"] / p["lattice"]
    if abs(m - round(m)) > 1e-9 or round(m) % 2 == 0:
        raise NbpError(f"generator: seed_size ({p['seed_size']}) must be an odd multiple of lattice ({p['lattice']}), "
                       f"so that a lattice line runs through the middle of every seed")
    for low in sorted(k for k in p if k.endswith("_min") and k[:-4] + "_max" in p):
        high = low[:-4] + "_max"
        if p[low] > p[high]:
            raise NbpError(f"generator: {low} ({p[low]}) > {high} ({p[high]})")


def generate_map(level: str, seed: int, overrides: dict | None = None, stats: bool = True) -> GeneratedMap:
    """Generate the map ``(level, seed, overrides)``; raises NbpError after ``max_tries`` failures."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise NbpError(f"seed must be a non-negative integer, got {seed!r}")
    p = level_params(level, overrides)
    _check_params(p)
    salt = zlib.crc32(level.encode())
    last = ""
    for attempt in range(p["max_tries"]):
        rng = np.random.default_rng([int(seed), salt, attempt])
        lay = grow_layout(p, rng)
        add_extra_links(lay, rng, p)
        assign_heights(lay, rng, p)
        # The last tries go without props, which are what most often cuts a narrow passage.
        props = attempt < max(1, p["max_tries"] - 2)
        tiles = draw_tiles(lay, rng, p, props=props)
        vertices, faces = build_mesh(tiles)
        start = _start(tiles, lay, p)
        if start is None:
            last = "no room for the start"
            continue
        meta = {"start": [float(start[0]), 0.0, float(start[1])]}
        mesh = mesh_from_arrays(vertices, faces, name=f"{level}-{seed}")
        try:
            # the check reads the free space only: its ground truth needs no visibility filter
            scene = build_scene(mesh, CHECK_AGENT, CoverageConfig(gt_spacing=1.0, gt_max_points=1000,
                                                                  gt_visible="off"), meta)
        except NbpError as exc:
            last = str(exc)
            continue
        missing = _rooms_missing(scene.free, tiles, lay)
        if missing:
            last = f"{len(missing)} of {len(lay.rooms)} spaces not reachable"
            continue
        # The agent moves on the lattice through the start: every space must hold a lattice
        # node reachable from the start by lattice moves.
        nodes, reached = lattice_reachable(scene.free, tuple(start), p["lattice"])
        missing = _rooms_missing_nodes(nodes[reached], tiles, lay)
        if missing:
            last = f"{len(missing)} of {len(lay.rooms)} spaces not reachable on the pose lattice"
            continue
        meta = _meta(level, seed, p, attempt, vertices, faces, scene, lay, tiles, stats, nodes[reached])
        return GeneratedMap(level, int(seed), p, vertices, faces, meta, lay, tiles)
    raise NbpError(f"level {level} seed {seed}: no connected map after {p['max_tries']} tries ({last}); "
                   f"relax the parameters")


def _start(tiles: Tiles, lay: Layout, p: dict):
    """The reference start: a lattice node of the first room on its plain floor, near its middle.

    Lattice nodes sit at ``lattice * (i + 1/2)`` from every seed's corner, so the lattice through
    the start runs through the middle of every seed (and every door, window and corridor)."""
    ok = tiles.interior & (tiles.room == 0) & tiles.open & (tiles.kind == 0) & (tiles.floor == 0.0)
    ok = ndimage.binary_erosion(ok, iterations=2)
    k = int(round(lay.seed_size / tiles.tile))
    m = int(round(lay.seed_size / p["lattice"]))
    cands = []
    for sz, sx in lay.rooms[0].seeds:
        for a in range(m):
            for b in range(m):
                z = (1 + sz * k) * tiles.tile + p["lattice"] * (a + 0.5)
                x = (1 + sx * k) * tiles.tile + p["lattice"] * (b + 0.5)
                iz, ix = int(np.floor(z / tiles.tile)), int(np.floor(x / tiles.tile))
                # The node lies on a tile corner: all four tiles round it must be fine.
                if ok[iz - 1:iz + 1, ix - 1:ix + 1].all():
                    cands.append((z, x))
    if not cands:
        return None
    c = np.array(cands)
    centre = c.mean(axis=0)
    z, x = c[int(np.argmin(((c - centre) ** 2).sum(axis=1)))]
    half = 0.5 * tiles.open.shape[1] * tiles.tile
    return np.array([x - half, z - half])


def _rooms_missing_nodes(nodes: np.ndarray, tiles: Tiles, lay: Layout) -> list[int]:
    """Spaces without any of ``nodes`` (world x, z) inside their interior."""
    hit = np.zeros(len(lay.rooms) + 1, dtype=bool)
    if len(nodes):
        # Nodes lie on tile corners: look at the four tiles round each.
        for dx in (-0.25, 0.25):
            for dz in (-0.25, 0.25):
                idx = world_to_tile(tiles, nodes + np.array([dx, dz]) * tiles.tile)
                ids = tiles.room[idx[:, 0], idx[:, 1]]
                inner = tiles.interior[idx[:, 0], idx[:, 1]]
                hit[ids[inner & (ids >= 0)]] = True
    return [r.id for r in lay.rooms if not hit[r.id]]


def _rooms_missing(free, tiles: Tiles, lay: Layout) -> list[int]:
    cells = np.argwhere(free.reachable)
    idx = world_to_tile(tiles, free.frame.to_world(cells))
    n = tiles.open.shape[0]
    ok = (idx[:, 0] >= 0) & (idx[:, 0] < n) & (idx[:, 1] >= 0) & (idx[:, 1] < n)
    idx = idx[ok]
    ids = tiles.room[idx[:, 0], idx[:, 1]]
    inner = tiles.interior[idx[:, 0], idx[:, 1]]
    hit = np.zeros(len(lay.rooms) + 1, dtype=bool)
    hit[ids[inner & (ids >= 0)]] = True
    return [r.id for r in lay.rooms if not hit[r.id]]


def _meta(level, seed, p, attempt, vertices, faces, scene, lay, tiles, stats, lattice_nodes) -> dict:
    free = scene.free
    start = scene.reference_start
    meta = {
        "source": f"nbp-generator-v{GENERATOR_VERSION}",
        "level": level,
        "seed": int(seed),
        "attempt": int(attempt),
        "params": p,
        "start": [round(float(start[0]), 4), 0.0, round(float(start[1]), 4)],
        "bounds": [[round(float(v), 4) for v in vertices.min(axis=0)], [round(float(v), 4) for v in vertices.max(axis=0)]],
        "triangles": int(len(faces)),
        "rooms": int(sum(r.kind != "corridor" for r in lay.rooms)),
        "corridors": int(sum(r.kind == "corridor" for r in lay.rooms)),
        "doors": int(sum(l.kind == "door" for l in lay.links)),
        "openings": int(sum(l.kind == "open" for l in lay.links)),
        "windows": int(sum(l.kind == "window" for l in lay.links)),
    }
    meta["start_poses"] = _start_poses(lattice_nodes, scene.free, p["lattice"], seed)
    meta["lattice_nodes"] = int(len(lattice_nodes))
    if stats:
        meta["floor_space"] = round(floor_space(free), 2)
        meta["navigation_complexity"] = round(navigation_complexity(free, origin=tuple(start)), 4)
        meta["stats_grid_cell"] = CHECK_AGENT.grid_cell
    # Openings as segments for pictures: [x0, z0, x1, z1, kind]
    meta["openings_xz"] = _opening_segments(tiles, lay)
    return meta


def _opening_segments(tiles: Tiles, lay: Layout) -> list:
    out = []
    labels, n = ndimage.label(np.isin(tiles.kind, (1, 2, 3)))
    if n == 0:
        return out
    codes = {1: "door", 2: "window", 3: "open"}
    for i, sl in enumerate(ndimage.find_objects(labels), start=1):
        code = int(tiles.kind[sl][labels[sl] == i][0])
        a = tile_to_world(tiles, sl[0].start, sl[1].start) - 0.5 * tiles.tile
        b = tile_to_world(tiles, sl[0].stop - 1, sl[1].stop - 1) + 0.5 * tiles.tile
        out.append([round(float(a[0]), 3), round(float(a[1]), 3), round(float(b[0]), 3), round(float(b[1]), 3), codes[code]])
    return out


def _start_poses(nodes: np.ndarray, free, step: float, seed: int, n: int = 5) -> list:
    """``n`` recorded starts ``[x, z, heading]``: distinct reachable lattice nodes with at least
    two free moves, drawn with ``seed``; headings uniform over 8."""
    rng = np.random.default_rng([int(seed), 5])
    moves = np.array([[step, 0.0], [-step, 0.0], [0.0, step], [0.0, -step]])
    order = rng.permutation(len(nodes))
    out = []
    for i in order:
        xz = nodes[i]
        if sum(free.segment_free(xz, xz + d) for d in moves) >= 2:
            out.append([round(float(xz[0]), 4), round(float(xz[1]), 4), int(rng.integers(8))])
        if len(out) == n:
            break
    if len(out) < n:
        raise NbpError("no start poses with room to move on the pose lattice")
    return out
