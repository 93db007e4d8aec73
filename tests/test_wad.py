"""WAD import: a hand-built map for exact checks, Freedoom maps for real ones, ViZDoom depth
cross-check, bad input and a seeded fuzz loop. Freedoom WADs come from scripts/fetch_freedoom.sh
(.cache/freedoom/); tests that need them skip when they are missing. No network here."""

from __future__ import annotations

import math
import os
import struct
import time
from pathlib import Path

import numpy as np
import pytest

from nbp.errors import NbpError
from nbp.scenes.wad import analyse, convert_map, import_wad, open_wad, parse_wad_bytes
from nbp.scenes.wad.geometry import sector_shapes
from nbp.scenes.wad.reader import read_map

omg = pytest.importorskip("omg")
from omg.mapedit import Linedef, MapEditor, Sector, Sidedef, Thing, Vertex  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
FREEDOOM = Path(os.environ.get("NBP_FREEDOOM", ROOT / ".cache" / "freedoom"))
FD1 = FREEDOOM / "freedoom1.wad"
FD2 = FREEDOOM / "freedoom2.wad"
need_fd2 = pytest.mark.skipif(not FD2.exists(), reason=f"{FD2} missing: run scripts/fetch_freedoom.sh")
need_fd1 = pytest.mark.skipif(not FD1.exists(), reason=f"{FD1} missing: run scripts/fetch_freedoom.sh")
# Debian's freedoom 0.12.1: the figures and poses below are for these files (the vizdoom wheel
# ships a newer Freedoom with other maps).
DEBIAN_FD2_SHA256 = "c72de2af7e2d0c17f6213e751a167e2f1913278aaf37ae6957854fe3cd6588ca"


def _require_debian_fd2():
    if open_wad(FD2).sha256 != DEBIAN_FD2_SHA256:
        pytest.skip(f"{FD2} is not Debian's freedoom 0.12.1 (the expected figures are for that release)")


# --- a tiny hand-built map -------------------------------------------------------------------
# Room A (sector 0): 512x512, floor 0, ceiling 128, with a 128x128 void pillar in the middle.
# Door (sector 1): 32x128 between A and B, shut (ceiling 0), manual door special 1 on both faces.
# Room B (sector 2): 512x512, floor 16, ceiling 160, sky. Player 1 at (128, 128) facing north.

def tiny_map(unclosed: bool = False, bad_vertex: bool = False) -> MapEditor:
    m = MapEditor()
    m.sectors = [Sector(z_floor=0, z_ceil=128, tx_floor="FLOOR4_8", tx_ceil="CEIL3_5"),
                 Sector(z_floor=0, z_ceil=0, tx_floor="FLOOR4_8", tx_ceil="CEIL3_5"),
                 Sector(z_floor=16, z_ceil=160, tx_floor="FLOOR4_8", tx_ceil="F_SKY1")]
    vid: dict[tuple[int, int], int] = {}

    def v(x, y):
        if (x, y) not in vid:
            vid[(x, y)] = len(m.vertexes)
            m.vertexes.append(Vertex(x=x, y=y))
        return vid[(x, y)]

    def side(sector, mid="-"):
        m.sidedefs.append(Sidedef(sector=sector, tx_mid=mid, tx_up="STARTAN3", tx_low="STARTAN3"))
        return len(m.sidedefs) - 1

    def wall(path, sector):
        for (x0, y0), (x1, y1) in zip(path[:-1], path[1:]):
            m.linedefs.append(Linedef(vx_a=v(x0, y0), vx_b=v(x1, y1), front=side(sector, "STARTAN3"), impassable=True))

    def two(p, q, front, back, action=0):
        m.linedefs.append(Linedef(vx_a=v(*p), vx_b=v(*q), front=side(front), back=side(back), two_sided=True,
                                  action=action))

    wall([(0, 0), (0, 512), (512, 512), (512, 320)], 0)
    wall([(512, 192), (512, 0), (0, 0)], 0)
    wall([(192, 192), (320, 192), (320, 320), (192, 320), (192, 192)], 0)  # pillar, facing out
    two((512, 320), (512, 192), 0, 1, action=1)
    wall([(544, 192), (512, 192)], 1)
    wall([(512, 320), (544, 320)], 1)
    two((544, 192), (544, 320), 2, 1, action=1)
    if unclosed:
        wall([(544, 320), (544, 512), (1056, 512), (1056, 0)], 2)  # B's outline left open
    else:
        wall([(544, 320), (544, 512), (1056, 512), (1056, 0), (544, 0), (544, 192)], 2)
    if bad_vertex:
        m.linedefs[3].vx_b = 999
    m.things = [Thing(x=128, y=128, angle=90, type=1), Thing(x=800, y=256, angle=0, type=2001)]
    return m


def write_wad(path: Path, maps: dict[str, MapEditor], udmf: bool = False) -> Path:
    w = omg.WAD()
    for name, m in maps.items():
        if udmf:
            w.udmfmaps[name] = omg.UMapEditor(m.to_lumps(), namespace="Doom").to_lumps()
        else:
            w.maps[name] = m.to_lumps()
    w.to_file(str(path))
    return path


@pytest.fixture(scope="module")
def tiny_wad(tmp_path_factory) -> Path:
    return write_wad(tmp_path_factory.mktemp("wad") / "tiny.wad", {"MAP01": tiny_map()})


def _convert(path: Path, name: str = "MAP01", **kw):
    wad = open_wad(path)
    return convert_map(wad, next(m for m in wad.maps if m.name == name), **kw)


def test_tiny_exact(tiny_wad):
    im = _convert(tiny_wad)
    md = im.mapdata
    assert im.shapes[0].area == 512 * 512 - 128 * 128
    assert im.shapes[1].area == 32 * 128 and im.shapes[2].area == 512 * 512
    assert len(im.shapes[0].polygons) == 1 and len(im.shapes[0].polygons[0].interiors) == 1
    for sh in im.shapes.values():
        assert sh.triangle_area == sh.area
    assert md.ceil[1] == 124  # door opened to the lowest neighbouring ceiling (128) minus 4
    assert im.meta["opened"]["doors"] == 1
    assert im.meta["start"] == [4.0, 0.0, -4.0]  # (128, 128) units at 32/m; Doom y -> world -z
    assert im.meta["start_yaw_deg"] == 270.0  # Doom north is world -Z
    assert im.meta["start_poses"] == [[4.0, -4.0, 6]]  # heading 6 of 8 looks along -Z
    assert im.meta["counts"]["sky_sectors"] == 1
    y = im.vertices[:, 1]
    assert y.min() == 0.0 and y.max() == 160 / 32
    tri = im.vertices[im.faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(n, axis=1)
    vertical = n[:, 1] == 0
    # Walls: 16 one-sided quads, the A/door upper part, the door/B lower and upper parts.
    assert vertical.sum() == 2 * (16 + 1 + 2)
    # A: (outline 2048 - door 128 + pillar 512) x 128; door sides 2 x 32 x 124; B: (2048 - 128) x 144;
    # A/door upper 128 x 4; door/B lower 128 x 16 and upper 128 x 36.
    walls = (1920 + 512) * 128 + 2 * 32 * 124 + 1920 * 144 + 128 * (4 + 16 + 36)
    assert math.isclose(area[vertical].sum(), walls / 32 ** 2)
    # Floors face up, ceilings down; both cover the sector areas (the shut door has its own ceiling now).
    floors = (245760 + 4096 + 262144) / 32 ** 2
    assert math.isclose(area[n[:, 1] > 0].sum(), floors) and math.isclose(area[n[:, 1] < 0].sum(), floors)
    assert im.meta["triangles"] == len(im.faces) == 66


@pytest.mark.parametrize("blocking", [True, False])
def test_tiny_mid_texture_only_on_blocking_lines(tmp_path, blocking):
    m = tiny_map()
    line = m.linedefs[9]  # room A -> door, two-sided
    assert line.back != Linedef.NONE
    m.sidedefs[line.front].tx_mid = "MIDBARS3"
    line.impassable = blocking
    im = _convert(write_wad(tmp_path / "mid.wad", {"MAP01": m}))
    base = _convert(write_wad(tmp_path / "base.wad", {"MAP01": tiny_map()}))
    extra = im.meta["triangles"] - base.meta["triangles"]
    # No TEXTURE1 here, so the bars fill the whole opening: 128 wide, floor 0 to door ceiling 124.
    assert extra == (2 if blocking else 0)
    if blocking:
        tri = im.vertices[im.faces]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
        tri0 = base.vertices[base.faces]
        area0 = 0.5 * np.linalg.norm(np.cross(tri0[:, 1] - tri0[:, 0], tri0[:, 2] - tri0[:, 0]), axis=1).sum()
        assert math.isclose(area - area0, 128 * 124 / 32 ** 2)
    unknown = [w for w in im.meta["warnings"] if "no known height" in w]
    assert len(unknown) == (1 if blocking else 0) and all("MIDBARS3" in w and "--textures-from" in w for w in unknown)


def test_tiny_units_per_metre(tiny_wad):
    im = _convert(tiny_wad, units_per_metre=50.0)
    assert im.meta["start"] == [128 / 50, 0.0, -128 / 50]
    assert np.isclose(im.vertices[:, 1].max(), 160 / 50)
    with pytest.raises(NbpError, match="units-per-metre"):
        _convert(tiny_wad, units_per_metre=0.0)


def test_tiny_udmf_matches_classic(tiny_wad, tmp_path):
    udmf = write_wad(tmp_path / "tiny_udmf.wad", {"MAP01": tiny_map()}, udmf=True)
    wad = open_wad(udmf)
    assert [(m.name, m.fmt) for m in wad.maps] == [("MAP01", "udmf")]
    a = _convert(tiny_wad)
    b = _convert(udmf)
    assert b.meta["source"]["format"] == "udmf"
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)
    assert a.meta["start"] == b.meta["start"] and a.meta["opened"] == b.meta["opened"]


def test_tiny_free_space_doors_and_watertight(tiny_wad):
    from nbp.render.raycast import RayCaster

    im = _convert(tiny_wad)
    out = analyse(im, grid_cell=0.1)
    # A (240 m2) + door (4 m2) + B (256 m2) are all reachable once the door is open.
    assert 485 < out["floor_space"] <= 500.5
    assert out["sector_floor_area"] == 500.0
    shut = _convert(tiny_wad, open_doors=False)
    assert 225 < analyse(shut, grid_cell=0.1)["floor_space"] <= 240.5
    _assert_watertight(im, RayCaster(im.vertices, im.faces), n_cells=60)


def _assert_watertight(im, rc, n_cells: int, n_dirs: int = 32, seed: int = 0):
    """Rays in random directions from random points of reachable cells at the agent's height all
    hit something. (Random, not axis-aligned: a ray aimed exactly through a shared mesh edge can
    slip between the two triangles in a non-watertight intersector; that is not a hole.)"""
    from nbp.config import AgentConfig, CoverageConfig
    from nbp.scenes.mesh import mesh_from_arrays
    from nbp.scenes.scene import build_scene

    scene = build_scene(mesh_from_arrays(im.vertices, im.faces), AgentConfig(grid_cell=0.2),
                        CoverageConfig(gt_max_points=1), meta=im.meta)
    cells = np.argwhere(scene.free.reachable)
    rng = np.random.default_rng(seed)
    pick = cells[rng.choice(len(cells), size=min(n_cells, len(cells)), replace=False)]
    cell = scene.free.frame.cell
    xz = scene.free.frame.to_world(pick) + rng.uniform(-0.4 * cell, 0.4 * cell, size=(len(pick), 2))
    origins = np.repeat(np.column_stack([xz[:, 0], np.full(len(xz), scene.camera_y), xz[:, 1]]), n_dirs, axis=0)
    dirs = rng.normal(size=(len(origins), 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    t, face = rc.intersect(origins, dirs)
    assert np.all(np.isfinite(t)), f"{int((~np.isfinite(t)).sum())} of {len(t)} rays escaped"
    return scene


def test_the_start_is_the_engines_with_fallbacks(tmp_path):
    """The engine spawns player 1 at the last type-1 thing; a map without a usable one falls back to
    the player 2-4 starts, then to deathmatch starts, and says so."""
    def with_things(things):
        m = tiny_map()
        m.things = [Thing(x=x, y=y, angle=a, type=t) for x, y, a, t in things]
        return m

    path = write_wad(tmp_path / "starts.wad", {
        "MAP01": with_things([(128, 128, 90, 1), (400, 400, 0, 1), (800, 256, 0, 11)]),
        "MAP02": with_things([(800, 256, 180, 11), (900, 100, 0, 11)]),
        "MAP03": with_things([(256, 256, 0, 1), (128, 400, 0, 2)]),  # player 1 in the pillar's void
        "MAP04": with_things([(800, 256, 0, 2001)]),
    })
    last = _convert(path, "MAP01")
    assert last.meta["doom_start"][:2] == [400.0, 400.0] and last.meta["start_thing"] == 1
    assert not any("start" in w for w in last.meta["warnings"])
    deathmatch = _convert(path, "MAP02")
    assert deathmatch.meta["doom_start"][:2] == [800.0, 256.0] and deathmatch.meta["start_thing"] == 11
    assert any("no player-1 start" in w for w in deathmatch.meta["warnings"])
    void = _convert(path, "MAP03")
    assert void.meta["start_thing"] == 2 and any("lies in no sector" in w for w in void.meta["warnings"])
    with pytest.raises(NbpError, match="no player start"):
        _convert(path, "MAP04")
    res = import_wad(path, tmp_path / "out", maps=["MAP01", "map01"], analyse_free_space=False)
    assert [r.name for r in res] == ["MAP01"]  # named twice, imported once


def test_a_start_without_room_for_the_agent_falls_back_to_the_next(tmp_path):
    m = tiny_map()
    m.sectors[0].z_ceil = 56  # room A: 1.75 m high, the Doom player fits, the agent's body (1.95 m) does not
    m.things = [Thing(x=128, y=128, angle=90, type=1), Thing(x=800, y=256, angle=0, type=2)]
    path = write_wad(tmp_path / "low.wad", {"MAP01": m})
    im = _convert(path)
    assert im.meta["start_thing"] == 1
    analyse(im, grid_cell=0.2)
    assert im.meta["start_thing"] == 2 and im.meta["doom_start"][:2] == [800.0, 256.0]
    assert any("has no room for the agent" in w for w in im.meta["warnings"])
    m.things = m.things[:1]
    alone = _convert(write_wad(tmp_path / "alone.wad", {"MAP01": m}))
    with pytest.raises(NbpError, match="no other start"):
        analyse(alone, grid_cell=0.2)


def test_tiny_scene_folder_loads(tiny_wad, tmp_path):
    from nbp.config import AgentConfig, CoverageConfig
    from nbp.scenes.scene import load_scene

    res = import_wad(tiny_wad, tmp_path / "out", grid_cell=0.2)
    assert [r.ok for r in res] == [True]
    folder = tmp_path / "out" / "MAP01"
    assert (folder / "mesh.obj").exists() and (folder / "meta.json").exists()
    scene = load_scene(folder, AgentConfig(grid_cell=0.2), CoverageConfig(gt_spacing=0.5), use_cache=False)
    assert np.isclose(scene.camera_y, 1.65)
    first = scene.start_poses(3, seed=0)[0]
    assert (first.x, first.z, first.heading) == (4.0, -4.0, 6)
    assert scene.free.is_free(np.array([[4.0, -4.0], [25.0, -8.0]])).all()  # start room and room B
    meta = res[0].meta
    for key in ("floor_space", "navigation_complexity", "triangles", "units_per_metre", "import_seconds"):
        assert key in meta
    assert meta["source"]["sha256"] == open_wad(tiny_wad).sha256


# --- Freedoom ------------------------------------------------------------------------------

@need_fd2
@pytest.mark.parametrize("name", ["MAP01", "MAP02", "MAP20", "MAP30"])
def test_freedoom2_maps_convert(name):
    im = _convert(FD2, name)
    assert im.meta["triangles"] > 1000
    for s, sh in im.shapes.items():
        # Earcut (or the constrained Delaunay fallback) covers each sector polygon exactly.
        assert abs(sh.triangle_area - sh.area) <= 1e-6 * max(sh.area, 1.0), f"sector {s}"
    assert im.meta["start_sector"] in im.shapes


@need_fd2
def test_freedoom_start_pit_raised():
    _require_debian_fd2()
    # MAP07 starts in a pit (floor -128) that a switch raises to its neighbours' floor (0).
    im = _convert(FD2, "MAP07")
    assert im.meta["start"][1] == 0.0 and im.meta["opened"]["floors"] > 0
    assert _convert(FD2, "MAP07", open_doors=False).meta["start"][1] == -4.0


@need_fd2
def test_freedoom_udmf_same_mesh(tmp_path):
    # A real map rewritten as UDMF by omgifol imports to exactly the same mesh.
    src = omg.WAD()
    src.from_file(str(FD2))
    w = omg.WAD()
    w.udmfmaps["MAP01"] = omg.UMapEditor(src.maps["MAP01"], namespace="Doom").to_lumps()
    w.to_file(str(tmp_path / "u.wad"))
    a = _convert(tmp_path / "u.wad")
    b = _convert(FD2)
    assert a.meta["source"]["format"] == "udmf"
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)
    assert a.meta["opened"] == b.meta["opened"] and a.meta["start"] == b.meta["start"]


@need_fd1
@pytest.mark.parametrize("name", ["E1M1", "E1M4", "E3M6"])
def test_freedoom1_maps_convert(name):
    # E1M4 needs the CDT fallback (earcut fails on a sector with 21 holes); E3M6 has a sliver sector.
    im = _convert(FD1, name)
    assert im.meta["sector_area_rel_error"] <= 1e-9


@need_fd2
def test_freedoom_sector_areas_known():
    _require_debian_fd2()
    # Sum of sector polygon areas at 32 units per metre (independently measured figures, m^2).
    for name, area in (("MAP01", 4042), ("MAP02", 3370)):
        im = _convert(FD2, name)
        total = sum(sh.area for sh in im.shapes.values()) / 32 ** 2
        assert abs(total - area) < 1.0


@need_fd2
def test_freedoom_connectivity_and_watertight():
    from nbp.render.raycast import RayCaster

    im = _convert(FD2, "MAP02")
    rc = RayCaster(im.vertices, im.faces)
    scene = _assert_watertight(im, rc, n_cells=150)
    # The reachable set is one component holding the player start.
    from scipy import ndimage

    labels, n = ndimage.label(scene.free.reachable)
    assert n == 1
    start = np.array([im.meta["start"][0], im.meta["start"][2]])
    assert scene.free.is_free(start[None])[0]
    # MAP02: a large part of the map is reachable at the start's height (see docs/wad-import.md).
    if open_wad(FD2).sha256 == DEBIAN_FD2_SHA256:
        assert scene.free.area > 1000


@need_fd2
def test_vizdoom_depth_agrees():
    from nbp.scenes.wad.vizdoom_check import VizdoomUnavailable, compare_depth, vizdoom_available

    why = vizdoom_available()
    if why:
        pytest.skip(f"vizdoom not importable: {why}")
    _require_debian_fd2()
    # Poses (Doom x, y, angle) where no sprite fills the view: the start, the start turned north,
    # and three rooms (docs/wad-import.md also shows a pose facing a tree sprite, 73% agreement).
    poses = [(-192, -160, 0), (-192, -160, 90), (1204, -995, 225), (-62, -1510, 180), (923, -584, 90)]
    try:
        r = compare_depth(FD2, "MAP01", poses=poses)
    except VizdoomUnavailable as exc:
        pytest.skip(str(exc))
    # One depth-buffer level is about 7.1 Doom units (ViZDoom's own unit); the fit is two scalars
    # over all poses, so a wrong scale, axis, yaw sign or eye height shows as low agreement.
    assert 6.6 < r.gain < 7.6 and -5 < r.offset < 25
    assert r.agreement > 0.98, r
    assert min(r.per_pose) > 0.97, r.per_pose


# --- bad input -----------------------------------------------------------------------------

def test_not_a_wad(tmp_path):
    p = tmp_path / "x.wad"
    p.write_text("hello, this is not a WAD file at all")
    with pytest.raises(NbpError, match="not a WAD"):
        open_wad(p)
    with pytest.raises(NbpError, match="not found"):
        open_wad(tmp_path / "missing.wad")
    with pytest.raises(NbpError, match="only 4 bytes"):
        parse_wad_bytes(b"PWAD")


def test_truncated_and_directory_past_end(tiny_wad):
    data = tiny_wad.read_bytes()
    with pytest.raises(NbpError, match="directory"):
        parse_wad_bytes(data[: len(data) - 20])
    bad = bytearray(data)
    struct.pack_into("<I", bad, 8, len(data) + 1000)
    with pytest.raises(NbpError, match="past the end"):
        parse_wad_bytes(bytes(bad))


def _two_map_wad(tmp_path, bad: MapEditor | None = None) -> Path:
    return write_wad(tmp_path / "two.wad", {"MAP01": tiny_map(), "MAP02": bad or tiny_map()})


def _lump_entry(data: bytes, map_index: int, name: str) -> int:
    """Offset of the directory entry of lump ``name`` in the map_index-th map."""
    count, dofs = struct.unpack_from("<II", data, 4)
    seen = -1
    for i in range(count):
        n = data[dofs + 16 * i + 8: dofs + 16 * i + 16].rstrip(b"\0").decode()
        if n.startswith("MAP"):
            seen += 1
        if seen == map_index and n == name:
            return dofs + 16 * i
    raise KeyError(name)


def test_lump_past_end_fails_only_that_map(tmp_path):
    p = _two_map_wad(tmp_path)
    data = bytearray(p.read_bytes())
    struct.pack_into("<I", data, _lump_entry(data, 1, "SIDEDEFS"), len(data) + 5)
    p.write_bytes(bytes(data))
    res = import_wad(p, tmp_path / "out", analyse_free_space=False)
    assert [r.ok for r in res] == [True, False]
    assert "SIDEDEFS" in res[1].message and "past the end" in res[1].message


def test_a_negative_lump_size_is_told_as_negative(tmp_path):
    # The directory's fields are signed 32-bit: -5 is shown as -5, not as 4294967291.
    p = _two_map_wad(tmp_path)
    data = bytearray(p.read_bytes())
    struct.pack_into("<i", data, _lump_entry(data, 1, "SIDEDEFS") + 4, -5)
    p.write_bytes(bytes(data))
    res = import_wad(p, tmp_path / "out", analyse_free_space=False)
    assert [r.ok for r in res] == [True, False]
    assert "SIDEDEFS" in res[1].message and "-5 bytes" in res[1].message
    assert "4294967291" not in res[1].message
    bad = bytearray(data)
    struct.pack_into("<i", bad, 4, -5)  # the header's lump count
    with pytest.raises(NbpError, match="claims -5 lumps"):
        parse_wad_bytes(bytes(bad))


def test_missing_lump(tmp_path):
    p = _two_map_wad(tmp_path)
    data = bytearray(p.read_bytes())
    e = _lump_entry(data, 0, "LINEDEFS")
    data[e + 8: e + 16] = b"JUNKJUNK"  # MAP01's LINEDEFS no longer counts as a map lump
    p.write_bytes(bytes(data))
    res = import_wad(p, tmp_path / "out", analyse_free_space=False)
    assert not res[0].ok and "LINEDEFS" in res[0].message
    assert res[1].ok


def test_unclosed_sector_and_bad_vertex(tmp_path):
    p = write_wad(tmp_path / "bad.wad", {"MAP01": tiny_map(unclosed=True), "MAP02": tiny_map(bad_vertex=True),
                                         "MAP03": tiny_map()})
    res = import_wad(p, tmp_path / "out", analyse_free_space=False)
    assert [r.ok for r in res] == [False, False, True]
    assert "sector 2 is not closed" in res[0].message
    assert "linedef 3 references vertex 999" in res[1].message


def test_cli_exit_status(tmp_path):
    import argparse

    from nbp.scenes.wad.cli import register

    good = _two_map_wad(tmp_path)
    bad = write_wad(tmp_path / "bad.wad", {"MAP01": tiny_map(unclosed=True), "MAP02": tiny_map()})
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())

    def run(*argv):
        args = parser.parse_args(list(argv))
        return args.handler(args)

    assert run("import-wad", str(good), "--out", str(tmp_path / "o1"), "--no-analysis") == 0
    assert run("import-wad", str(bad), "--out", str(tmp_path / "o2"), "--no-analysis") == 1
    assert (tmp_path / "o2" / "MAP02" / "mesh.obj").exists()
    assert run("import-wad", str(good), "--maps", "MAP07", "--out", str(tmp_path / "o3")) == 2
    assert run("import-wad", str(tmp_path / "nope.wad"), "--out", str(tmp_path / "o4")) == 2
    assert run("import-wad", str(good), "--maps", "map02", "--out", str(tmp_path / "o5"), "--no-analysis") == 0
    assert sorted(os.listdir(tmp_path / "o5")) == ["MAP02"]


def test_cli_prints_the_reader_warnings(tmp_path, capsys):
    import argparse

    from nbp.scenes.wad.cli import register

    m = tiny_map()
    m.linedefs.append(Linedef(vx_a=0, vx_b=1, front=0xFFFF, back=0xFFFF))  # a line with no side at all
    path = write_wad(tmp_path / "odd.wad", {"MAP01": m})
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(["import-wad", str(path), "--out", str(tmp_path / "o"), "--no-analysis"])
    assert args.handler(args) == 0
    err = capsys.readouterr().err
    assert "warning: " in err and "MAP01: 1 linedefs have no sidedef (ignored)" in err


# --- fuzz ----------------------------------------------------------------------------------

def _corrupt(data: bytes, rng: np.random.Generator) -> bytes:
    b = bytearray(data)
    kind = rng.integers(6)
    if kind == 0:  # flip random bytes anywhere
        for i in rng.integers(0, len(b), size=rng.integers(1, 20)):
            b[i] ^= int(rng.integers(1, 256))
    elif kind == 1:  # truncate
        b = b[: int(rng.integers(0, len(b)))]
    elif kind == 2:  # overwrite a directory field
        count, dofs = struct.unpack_from("<II", data, 4)
        i = int(rng.integers(count))
        struct.pack_into("<I", b, dofs + 16 * i + 4 * int(rng.integers(2)), int(rng.integers(0, 2 ** 32)))
    elif kind == 3:  # overwrite 16-bit fields inside lumps (indices, coordinates, heights)
        for _ in range(int(rng.integers(1, 8))):
            i = int(rng.integers(12, max(13, len(b) - 2)))
            struct.pack_into("<H", b, i, int(rng.integers(0, 2 ** 16)))
    elif kind == 4:  # header fields
        struct.pack_into("<I", b, 4 + 4 * int(rng.integers(2)), int(rng.integers(0, 2 ** 32)))
    else:  # a block of random bytes
        i = int(rng.integers(0, len(b)))
        n = int(rng.integers(1, 64))
        b[i:i + n] = rng.integers(0, 256, size=len(b[i:i + n]), dtype=np.uint8).tobytes()
    return bytes(b)


def _fuzz(data: bytes, n: int, seed: int, budget_s: float) -> dict:
    rng = np.random.default_rng(seed)
    outcome = {"ok": 0, "error": 0}
    t0 = time.process_time()  # CPU time: a hang spends it, a loaded machine does not
    for _ in range(n):
        blob = _corrupt(data, rng)
        try:
            wad = parse_wad_bytes(blob, "fuzz.wad")
            for entry in wad.maps:
                try:
                    convert_map(wad, entry)
                    outcome["ok"] += 1
                except NbpError:
                    outcome["error"] += 1
        except NbpError:
            outcome["error"] += 1
        assert time.process_time() - t0 < budget_s, "fuzzing took too long (a hang?)"
    return outcome


def test_fuzz_classic_and_udmf(tmp_path):
    classic = write_wad(tmp_path / "c.wad", {"MAP01": tiny_map()}).read_bytes()
    udmf = write_wad(tmp_path / "u.wad", {"MAP01": tiny_map()}, udmf=True).read_bytes()
    a = _fuzz(classic, 300, seed=1, budget_s=40)
    b = _fuzz(udmf, 150, seed=2, budget_s=40)
    assert a["error"] > 0 and a["ok"] > 0 and b["error"] > 0


@need_fd2
def test_fuzz_real_map(tmp_path):
    # MAP30 of Freedoom phase 2 (the smallest map) alone in a PWAD, corrupted 40 times.
    wad = open_wad(FD2)
    entry = next(m for m in wad.maps if m.name == "MAP30")
    lumps = [("MAP30", b"")] + [(n, wad.read(lp)) for n, lp in entry.lumps.items()]
    body = b"".join(d for _, d in lumps)
    out = bytearray(b"PWAD" + struct.pack("<II", len(lumps), 12 + len(body)) + body)
    ofs = 12
    for n, d in lumps:
        out += struct.pack("<II8s", ofs, len(d), n.encode())
        ofs += len(d)
    md = read_map(parse_wad_bytes(bytes(out)), parse_wad_bytes(bytes(out)).maps[0])
    assert len(sector_shapes(md)) > 10
    _fuzz(bytes(out), 40, seed=3, budget_s=40)
