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
DEATHMATCH_START = 11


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
    # Other starts to fall back on, best first: (x, y, angle, thing type) in map units.
    other_starts: list = field(default_factory=list, repr=False)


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
    candidates = start_candidates(md.things)
    if not candidates:
        raise NbpError("the map has no player start (THING type 1-4) and no deathmatch start (type 11)")
    warnings = list(md.warnings)
    if candidates[0][3] != PLAYER1_START:
        warnings.append(f"no player-1 start: the {_start_name(candidates[0][3])} is used")
    mm = build_mesh(md, shapes, tex_heights or {}, sky_caps=sky_caps)
    if mm.unknown_mid_textures:
        names = ", ".join(mm.unknown_mid_textures[:5]) + (", ..." if len(mm.unknown_mid_textures) > 5 else "")
        warnings.append(f"{len(mm.unknown_mid_textures)} mid texture(s) of blocking lines have no known height "
                        f"({names}: no TEXTURE1/2 lump read defines them; a PWAD's IWAD goes in --textures-from): "
                        "drawn over the whole opening")
    verts, faces = indexed(to_world(mm.tri, units_per_metre))
    if len(faces) == 0:
        raise NbpError("the map has no geometry")
    err = 0.0
    for sh in shapes.values():
        if sh.area > 0:
            err = max(err, abs(sh.triangle_area - sh.area) / sh.area)
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    meta = {
        "source": {"wad": wad.path.name, "sha256": wad.sha256, "map": entry.name, "format": md.fmt},
        "map": entry.name,
        "units_per_metre": float(units_per_metre),
        "bounds": [lo.tolist(), hi.tolist()],
        "counts": {"vertices": int(len(md.vertices)), "linedefs": int(len(md.v1)), "sidedefs": int(len(md.side_sector)),
                   "sectors": int(len(md.floor)), "things": int(len(md.things)),
                   "sky_sectors": int(sum(1 for t in md.tex_ceil if t == SKY))},
        "opened": opened,
        "triangles": int(len(faces)),
        "sector_area_rel_error": float(err),
        "dangling_edges": int(sum(sh.dangling for sh in shapes.values())),
        "warnings": warnings,
    }
    imported = ImportedMap(entry.name, verts, faces, meta, err, shapes, md)
    for i, cand in enumerate(candidates):  # the first start that lies in a sector
        try:
            set_start(imported, cand)
            break
        except NbpError:
            if i == len(candidates) - 1:
                raise
            warnings.append(f"the {_start_name(cand[3])} at ({cand[0]:.0f}, {cand[1]:.0f}) lies in no sector: "
                            "the next start is used")
    imported.other_starts = candidates[i + 1:]
    return imported


def start_candidates(things: np.ndarray) -> list[tuple[float, float, float, int]]:
    """Starts of the player, best first: ``(x, y, angle, type)`` in map units. The engine spawns
    player 1 at the *last* type-1 thing of the map; then player 2-4 starts, then deathmatch starts
    (a map made for deathmatch only), for a map whose player-1 start is missing or unusable."""
    out = []
    for kind in (PLAYER1_START, 2, 3, 4, DEATHMATCH_START):
        rows = things[things[:, 3] == kind]
        if kind <= 4:
            rows = rows[::-1]  # the last one first: it is the one the engine uses
        out += [(float(r[0]), float(r[1]), float(r[2]), int(kind)) for r in rows]
    return out


def _start_name(kind: int) -> str:
    return "deathmatch start" if kind == DEATHMATCH_START else f"player-{kind} start"


def set_start(imported: ImportedMap, start: tuple[float, float, float, int]) -> None:
    """Make ``start`` (``(x, y, angle, type)``, map units) the map's reference start in its meta."""
    sx, sy, angle, kind = start
    sec = sector_at(imported.shapes, sx, sy)
    if sec is None:
        raise NbpError(f"the {_start_name(kind)} ({sx:.0f}, {sy:.0f}) lies in no sector")
    upm = imported.meta["units_per_metre"]
    pos = to_world(np.array([sx, sy, imported.mapdata.floor[sec]]), upm)
    # Doom angles count counter-clockwise from east (+x); the world's yaw counts from +X towards +Z
    # and Doom's north (+y) is world -Z, so the sign flips.
    yaw_deg = (-angle) % 360.0
    imported.meta.update({
        "start": [float(v) for v in pos],
        "start_yaw_deg": float(yaw_deg),
        # The player start as the first recorded start pose (heading k of 8 nearest its facing).
        "start_poses": [[float(pos[0]), float(pos[2]), int(round(yaw_deg / 45.0)) % 8]],
        "start_sector": int(sec),
        "doom_start": [float(sx), float(sy), float(angle)],
        "start_thing": int(kind),
    })


def analyse(imported: ImportedMap, grid_cell: float = 0.1) -> dict:
    """Free space reachable from the player-1 start at the agent's height: floor space (m^2),
    navigation complexity, reachable fraction of all sector floor area. Adds them to ``meta``."""
    from nbp.config import AgentConfig, CoverageConfig
    from nbp.scenes.freespace import NoRoomAtStart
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
    while True:
        try:
            scene = build_scene(mesh, agent, CoverageConfig(gt_max_points=1), meta=imported.meta, name=imported.name)
            break
        except NoRoomAtStart as exc:  # a start without room for the agent's body: the next start, if any
            if not imported.other_starts:
                raise NbpError(f"{exc} (the agent flies {agent.camera_height} m above the start's floor, its body "
                               f"up to {agent.camera_height + agent.body_above:.2f} m; the map has no other start "
                               "to try)") from None
            kind = imported.meta.get("start_thing", PLAYER1_START)
            set_start(imported, imported.other_starts.pop(0))
            imported.meta["warnings"].append(f"the {_start_name(kind)} has no room for the agent ({exc}): the "
                                             f"{_start_name(imported.meta['start_thing'])} at "
                                             f"{imported.meta['doom_start'][:2]} is used")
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
    maps = list(dict.fromkeys(m.upper() for m in maps))  # a map named twice is imported once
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
