"""The procedural level generator: determinism, connectivity, closed walls, stats, CLI, bad input."""

import json

import numpy as np
import pytest

from nbp.config import CoverageConfig
from nbp.errors import NbpError
from nbp.scenes.generator import level as level_mod
from nbp.scenes.generator.dataset import find_maps, map_stats, plan_dataset, stats_table
from nbp.scenes.generator.level import CHECK_AGENT, generate_map
from nbp.scenes.generator.params import LEVELS, level_params, parse_param_overrides
from nbp.scenes.mesh import mesh_from_arrays
from nbp.scenes.scene import build_scene


@pytest.fixture(scope="module")
def simple_map():
    return generate_map("simple", 7)


@pytest.fixture(scope="module")
def simple_scene(simple_map):
    mesh = mesh_from_arrays(simple_map.vertices, simple_map.faces)
    return build_scene(mesh, CHECK_AGENT, CoverageConfig(gt_spacing=1.0), simple_map.meta)


def test_deterministic(simple_map):
    again = generate_map("simple", 7)
    assert again.obj_text() == simple_map.obj_text()
    assert json.dumps(again.meta, sort_keys=True) == json.dumps(simple_map.meta, sort_keys=True)
    other = generate_map("simple", 8, stats=False)
    assert other.obj_text() != simple_map.obj_text()
    # Parameters are part of the identity.
    tweaked = generate_map("simple", 7, {"loop_prob": 0.5}, stats=False)
    assert tweaked.obj_text() != simple_map.obj_text()


def test_obj_text_is_fixed_format(simple_map):
    text = simple_map.obj_text()
    v_lines = [ln for ln in text.splitlines() if ln.startswith("v ")]
    assert len(v_lines) == len(simple_map.vertices)
    assert all(len(part.split(".")[1]) == 4 for part in v_lines[0].split()[1:])


def test_connected_and_every_room_reachable(simple_map, simple_scene):
    free = simple_scene.free
    assert level_mod._rooms_missing(free, simple_map.tiles, simple_map.layout) == []
    # One component: the reachable set is a single 4-connected blob.
    from scipy import ndimage

    _, n = ndimage.label(free.reachable)
    assert n == 1
    # Start poses are reachable and have room to move.
    for x, z, h in simple_map.meta["start_poses"]:
        assert free.is_free(np.array([x, z]))
        assert 0 <= h < 8
    assert len(simple_map.meta["start_poses"]) == 5


def test_every_room_reachable_on_the_pose_lattice(simple_map, simple_scene):
    from nbp.scenes.navigation import lattice_reachable

    start = simple_map.meta["start"]
    nodes, reached = lattice_reachable(simple_scene.free, (start[0], start[2]), 1.5)
    assert reached.any()
    assert level_mod._rooms_missing_nodes(nodes[reached], simple_map.tiles, simple_map.layout) == []
    # Recorded start poses are reached lattice nodes.
    got = {(round(x, 3), round(z, 3)) for x, z in nodes[reached]}
    for x, z, _ in simple_map.meta["start_poses"]:
        assert (round(x, 3), round(z, 3)) in got


def test_heights_respect_the_agent_band(simple_map):
    t = simple_map.tiles
    lay = simple_map.layout
    for link in lay.links:
        assert link.bottom <= 0.875 + 1e-9 and link.top >= 2.125 - 1e-9
    for r in lay.rooms:
        assert r.floor <= 0.875 + 1e-9 and r.ceil >= 2.375 - 1e-9
    assert np.all(t.ceil[t.open] > t.floor[t.open])


def test_walls_are_closed(simple_map, simple_scene):
    from nbp.render.raycast import RayCaster

    free = simple_scene.free
    rng = np.random.default_rng(0)
    cells = np.argwhere(free.reachable)
    pick = cells[rng.choice(len(cells), size=400, replace=False)]
    xz = free.frame.to_world(pick)
    origins = np.repeat(np.stack([xz[:, 0], np.full(len(xz), simple_scene.camera_y), xz[:, 1]], 1), 64, axis=0)
    dirs = rng.normal(size=origins.shape)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    t, face = RayCaster(simple_map.vertices, simple_map.faces).intersect(origins.astype(np.float32),
                                                                           dirs.astype(np.float32))
    assert np.all(np.isfinite(t)), f"{int(np.sum(~np.isfinite(t)))} rays escaped the map"
    assert np.all(face >= 0)


def test_stats_small_sample(simple_map):
    # Floor space and navigation complexity of a few Simple maps in a broad band around Table 1.
    metas = [simple_map.meta] + [generate_map("simple", s).meta for s in (11, 12)]
    fs = np.array([m["floor_space"] for m in metas])
    nc = np.array([m["navigation_complexity"] for m in metas])
    assert np.all((fs > 300) & (fs < 1100)), fs
    assert np.all((nc > 2) & (nc < 40)), nc
    assert 400 < fs.mean() < 900
    rows = [{"map": str(i), "level": "simple", "split": "train", "floor_space": m["floor_space"],
             "navigation_complexity": m["navigation_complexity"], "triangles": m["triangles"]} for i, m in enumerate(metas)]
    table, summary = stats_table(rows)
    assert summary[0]["scenes"] == 3 and "simple" in table


def test_cli_generate_resume_stats_show(tmp_path, capsys):
    from nbp.cli import main

    out = tmp_path / "ds"
    args = ["dataset", "generate", "--level", "simple", "--count", "2", "--seed", "5", "--out", str(out),
            "--workers", "1", "--no-progress", "--param", "grid=6", "--param", "rooms_max=6"]
    assert main(args) == 0
    maps = find_maps(out)
    assert [m.parent.name for m in maps] == ["test", "train"]
    mesh_bytes = (maps[0] / "mesh.obj").read_bytes()
    assert main(args) == 0  # resume: nothing regenerated
    assert "0 map(s) written, 2 kept" in capsys.readouterr().out
    assert (maps[0] / "mesh.obj").read_bytes() == mesh_bytes
    meta = json.loads((maps[1] / "meta.json").read_text())
    for key in ("level", "seed", "params", "floor_space", "navigation_complexity", "bounds", "start",
                "start_poses", "triangles"):
        assert key in meta
    assert meta["params"]["grid"] == 6
    assert main(["dataset", "stats", str(out), "--by-split"]) == 0
    assert "| simple | test | 1 |" in capsys.readouterr().out
    # Other parameters into the same folder: refused rather than mixed.
    assert main(args[:-4] + ["--param", "grid=7"]) == 2
    png = tmp_path / "map.png"
    assert main(["dataset", "show", str(maps[1]), "--out", str(png)]) == 0
    assert png.stat().st_size > 1000
    assert map_stats(maps[1])["floor_space"] == meta["floor_space"]
    # Another --count or --split over the folder would put a map in both splits: refused.
    assert main(args[:5] + ["3"] + args[6:]) == 2
    assert "both splits" in capsys.readouterr().err
    assert main(args + ["--split", "0"]) == 2
    # A temporary folder left by a killed run is neither a scene nor kept.
    stale = maps[0].parent / f".{maps[0].name}.tmp-999999999"
    stale.mkdir()
    (stale / "mesh.obj").write_text((maps[0] / "mesh.obj").read_text())
    from nbp.eval.benchmark import discover_scenes

    assert stale not in discover_scenes(out)
    assert main(args) == 0 and not stale.exists()


def test_dataset_without_subcommand_prints_its_own_help(capsys):
    from nbp.cli import main

    assert main(["dataset"]) == 2
    out = capsys.readouterr().out
    assert "usage: nbp dataset" in out and "generate" in out


def test_stats_of_bad_or_level_less_meta_is_one_line(tmp_path, capsys):
    from nbp.cli import main

    folder = tmp_path / "imported" / "MAP01"
    folder.mkdir(parents=True)
    (folder / "mesh.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 0 1\nf 1 2 3\n")
    (folder / "meta.json").write_text(json.dumps({"floor_space": 10.0, "navigation_complexity": 1.0, "triangles": 1}))
    assert map_stats(folder)["level"] == "-"  # not the grandparent folder's name
    (folder / "meta.json").write_text(json.dumps({"floor_space": "x", "navigation_complexity": 1, "triangles": 1}))
    assert main(["dataset", "stats", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: cannot read the statistics") and "\n" not in err


@pytest.mark.parametrize("call, msg", [
    (lambda: level_params("nightmare"), "unknown level"),
    (lambda: level_params("simple", {"bogus": 1}), "unknown generator parameter"),
    (lambda: level_params("simple", {"grid": 1000}), "out of range"),
    (lambda: level_params("simple", {"grid": 2.5}), "integer"),
    (lambda: level_params("simple", {"fill": "lots"}), "number"),
    (lambda: parse_param_overrides(["grid"]), "key=value"),
    (lambda: parse_param_overrides(["grid=abc"]), "not a number"),
    (lambda: plan_dataset("simple", 0, 0, "x"), "--count"),
    (lambda: plan_dataset("simple", 3, -1, "x"), "--seed"),
    (lambda: plan_dataset("simple", 3, 0, "x", split=1.5), "--split"),
    (lambda: generate_map("simple", -3), "seed"),
    (lambda: generate_map("simple", 0, {"room_min": 3, "room_max": 2}), "room_min"),
    (lambda: generate_map("simple", 0, {"door_w_min": 1.9, "door_w_max": 1.2}), "door_w_min"),
    (lambda: level_params("simple", {"grid": float("nan")}), "finite"),
    (lambda: parse_param_overrides(["grid=Infinity"]) and level_params("simple", {"grid": float("inf")}), "finite"),
    (lambda: plan_dataset("simple", 10**9, 0, "x"), "in several calls"),
    (lambda: generate_map("simple", 0, {"tile": 0.3}), "tile"),
    (lambda: generate_map("simple", 0, {"seed_size": 6.0}), "odd multiple"),
])
def test_bad_input(call, msg):
    with pytest.raises(NbpError, match=msg) as exc:
        call()
    assert "\n" not in str(exc.value)


def test_unconnectable_fails_after_bounded_tries(monkeypatch):
    calls = []

    def never(free, tiles, lay):
        calls.append(1)
        return [0]

    monkeypatch.setattr(level_mod, "_rooms_missing", never)
    with pytest.raises(NbpError, match="no connected map after 3 tries"):
        generate_map("simple", 0, {"max_tries": 3, "grid": 5, "rooms_max": 4}, stats=False)
    assert len(calls) == 3


def test_every_level_resolves():
    for lv in LEVELS:
        p = level_params(lv)
        assert p["grid"] >= 3 and 0 < p["fill"] < 1
