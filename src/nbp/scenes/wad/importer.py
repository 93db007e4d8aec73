"""Turning the maps of a WAD file into nbp scene folders.

A scene folder per map: ``mesh.obj`` (Y up, metres) and ``meta.json`` (source WAD and its
SHA-256, map name, format, units per metre, the player-1 start, floor space, navigation
complexity, triangle count, what was opened). See docs/wad-import.md.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from shapely.errors import GEOSException

from nbp.errors import NbpError
from nbp.scenes.wad.geometry import (SKY, build_mesh, indexed, sector_at, sector_shapes, to_world)
from nbp.scenes.wad.reader import MapEntry, WadFile, open_wad, read_map, texture_heights
from nbp.scenes.wad.specials import open_map

#: Doom units per metre: the 56-unit player is 1.75 m tall (see docs/wad-import.md).
DEFAULT_UNITS_PER_METRE = 32.0
PLAYER1_START = 1


@dataclass
class ImportedMap:
    """One converted map: world mesh arrays and the metadata written to ``meta.json``."""

    name: str
    vertices: np.ndarray  # (V, 3) float64 world metres, Y up
    faces: np.ndarray  # (F, 3) int64
    meta: dict
    sector_area_error: float = 0.0  # max |triangle area - polygon area| / polygon area over sectors
    shapes: dict = field(default_factory=dict, repr=False)
    mapdata: object = field(default=None, repr=False)  # the MapData, planes as opened


@dataclass
class MapResult:
    name: str
    ok: bool
    message: str = ""
    path: Path | None = None
    meta: dict = field(default_factory=dict)
    seconds: float = 0.0


def convert_map(wad: WadFile, entry: MapEntry, units_per_metre: float = DEFAULT_UNITS_PER_METRE,
                tex_heights: dict[str, int] | None = None, open_doors: bool = True,
                sky_caps: bool = True) -> ImportedMap:
    """Geometry and start of one map (no free-space analysis). Raises NbpError.

    ``open_doors=False`` keeps doors and lifts as the map starts; ``sky_caps=False`` leaves sky
    ceilings open as the engine draws them (both for comparisons with the engine only)."""
    if not (math.isfinite(units_per_metre) and units_per_metre > 0):
        raise NbpError(f"--units-per-metre must be a positive number, got {units_per_metre}")
    md = read_map(wad, entry)
    opened = open_map(md) if open_doors else {"doors": 0, "lifts": 0, "floors": 0}
    try:
        shapes = sector_shapes(md)
    except (GEOSException, ValueError) as exc:  # degenerate geometry GEOS cannot node
        raise NbpError(f"cannot build the sector polygons: {str(exc).splitlines()[0][:200]}") from None
    if not shapes:
        raise NbpError("no sector has boundary lines")
    starts = md.things[md.things[:, 3] == PLAYER1_START]
    if len(starts) == 0:
        raise NbpError("the map has no player-1 start (THING type 1)")
    sx, sy, angle = starts[0, 0], starts[0, 1], starts[0, 2]
    sec = sector_at(shapes, sx, sy)
    if sec is None:
        raise NbpError(f"the player-1 start ({sx:.0f}, {sy:.0f}) lies in no sector")
    mm = build_mesh(md, shapes, tex_heights or {}, sky_caps=sky_caps)
    verts, faces = indexed(to_world(mm.tri, units_per_metre))
    if len(faces) == 0:
        raise NbpError("the map has no geometry")
    err = 0.0
    for sh in shapes.values():
        if sh.area > 0:
            err = max(err, abs(sh.triangle_area - sh.area) / sh.area)
    start = to_world(np.array([sx, sy, md.floor[sec]]), units_per_metre)
    # Doom angles count counter-clockwise from east (+x); the world's yaw counts from +X towards +Z
    # and Doom's north (+y) is world -Z, so the sign flips.
    yaw_deg = (-angle) % 360.0
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    meta = {
        "source": {"wad": wad.path.name, "sha256": wad.sha256, "map": entry.name, "format": md.fmt},
        "map": entry.name,
        "units_per_metre": float(units_per_metre),
        "start": [float(v) for v in start],
        "start_yaw_deg": float(yaw_deg),
        # The player start as the first recorded start pose (heading k of 8 nearest its facing).
        "start_poses": [[float(start[0]), float(start[2]), int(round(yaw_deg / 45.0)) % 8]],
        "start_sector": int(sec),
        "doom_start": [float(sx), float(sy), float(angle)],
        "bounds": [lo.tolist(), hi.tolist()],
        "counts": {"vertices": int(len(md.vertices)), "linedefs": int(len(md.v1)), "sidedefs": int(len(md.side_sector)),
                   "sectors": int(len(md.floor)), "things": int(len(md.things)),
                   "sky_sectors": int(sum(1 for t in md.tex_ceil if t == SKY))},
        "opened": opened,
        "triangles": int(len(faces)),
        "sector_area_rel_error": float(err),
        "dangling_edges": int(sum(sh.dangling for sh in shapes.values())),
        "warnings": list(md.warnings),
    }
    return ImportedMap(entry.name, verts, faces, meta, err, shapes, md)


def analyse(imported: ImportedMap, grid_cell: float = 0.1) -> dict:
    """Free space reachable from the player-1 start at the agent's height: floor space (m^2),
    navigation complexity, reachable fraction of all sector floor area. Adds them to ``meta``."""
    from nbp.config import AgentConfig, CoverageConfig
    from nbp.scenes.mesh import mesh_from_arrays
    from nbp.scenes.navigation import floor_space, navigation_complexity
    from nbp.scenes.scene import build_scene

    import trimesh

    # Same surface, triangles no longer than 1 m: the free-space code samples triangles lying
    # inside the body's slab on a grid sized by the *largest* such triangle, and Doom floors are
    # large (one 30 m triangle cost gigabytes). The saved mesh is not subdivided.
    v, f = trimesh.remesh.subdivide_to_size(imported.vertices, imported.faces, max_edge=1.0, max_iter=12)
    mesh = mesh_from_arrays(v, f, name=imported.name)
    agent = AgentConfig(grid_cell=grid_cell)
    # gt_max_points=1: ground truth is not needed here, only the free space.
    scene = build_scene(mesh, agent, CoverageConfig(gt_max_points=1), meta=imported.meta, name=imported.name)
    free = scene.free
    r = free.reachable
    if r[0].any() or r[-1].any() or r[:, 0].any() or r[:, -1].any():
        # Free space running to the grid's edge means the mesh has a hole at the agent's height.
        raise NbpError("the reachable free space leaks out of the map (a hole in the mesh)")
    upm = imported.meta["units_per_metre"]
    total = sum(sh.area for sh in imported.shapes.values()) / upm ** 2
    out = {
        "floor_space": round(floor_space(free, agent.body_radius), 2),
        "navigation_complexity": round(navigation_complexity(free), 3),
        "reachable_cells_area": round(free.area, 2),
        "sector_floor_area": round(total, 2),
        "analysis_grid_cell": grid_cell,
    }
    imported.meta.update(out)
    return out


def write_obj(path: Path, vertices: np.ndarray, faces: np.ndarray, header: str = "") -> None:
    """A plain Wavefront OBJ (``v`` and ``f`` lines only, 1-based)."""
    with open(path, "w") as f:
        if header:
            f.write("".join(f"# {line}\n" for line in header.splitlines()))
        np.savetxt(f, vertices, fmt="v %.6f %.6f %.6f")
        np.savetxt(f, faces + 1, fmt="f %d %d %d")


def write_scene(imported: ImportedMap, folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    src = imported.meta["source"]
    write_obj(folder / "mesh.obj", imported.vertices, imported.faces,
              header=f"{src['wad']} {src['map']} (nbp import-wad), Y up, metres")
    (folder / "meta.json").write_text(json.dumps(imported.meta, indent=1) + "\n")
    return folder


def select_maps(wad: WadFile, maps: list[str] | None) -> list[MapEntry]:
    if not maps:
        return list(wad.maps)
    by_name = {m.name: m for m in wad.maps}
    missing = [m for m in maps if m.upper() not in by_name]
    if missing:
        have = ", ".join(m.name for m in wad.maps[:12]) + (" ..." if len(wad.maps) > 12 else "")
        raise NbpError(f"{wad.path.name} has no map {', '.join(missing)} (it has: {have or 'none'})")
    return [by_name[m.upper()] for m in maps]


def import_wad(path: str | Path, out_dir: str | Path, maps: list[str] | None = None,
               units_per_metre: float = DEFAULT_UNITS_PER_METRE, analyse_free_space: bool = True,
               grid_cell: float = 0.1, extra_textures: list[str | Path] = (), progress=None) -> list[MapResult]:
    """Import maps of one WAD into ``out_dir/<MAP>/``. A problem with one map becomes that map's
    failed :class:`MapResult`; a problem with the file as a whole raises NbpError."""
    wad = path if isinstance(path, WadFile) else open_wad(path)
    if not wad.maps:
        raise NbpError(f"{wad.path.name} holds no maps")
    entries = select_maps(wad, maps)
    tex = texture_heights([open_wad(p) for p in extra_textures] + [wad])
    out_dir = Path(out_dir)
    results = []
    for entry in entries:
        t0 = time.perf_counter()
        try:
            imported = convert_map(wad, entry, units_per_metre, tex)
            if analyse_free_space:
                analyse(imported, grid_cell)
            imported.meta["import_seconds"] = round(time.perf_counter() - t0, 2)
            folder = write_scene(imported, out_dir / entry.name)
            results.append(MapResult(entry.name, True, path=folder, meta=imported.meta,
                                     seconds=time.perf_counter() - t0))
        except NbpError as exc:
            results.append(MapResult(entry.name, False, message=str(exc), seconds=time.perf_counter() - t0))
        if progress is not None:
            progress(results[-1])
    return results
