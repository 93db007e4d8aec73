"""The ground truth of a user's mesh is the surface the reachable free space sees, and its floor
is the walkable one (issue 28, points 1 and 2): a hand-built house of thick walls and slabs."""

import dataclasses
import json

import numpy as np
import pytest
import trimesh

from nbp.config import AgentConfig, CameraConfig, CoverageConfig, parse_overrides, sim_preset
from nbp.errors import NbpError
from nbp.scenes.scene import build_scene, floor_height, load_scene, sample_surface_points

W, D, H, T, SLAB = 9.0, 6.0, 2.6, 0.2, 0.1  # house inside (m), wall height, wall and slab thickness
TABLE = (1.0, 2.0, 0.0, 0.75, 4.0, 5.0)  # a closed box standing on the floor: x0, x1, y0, y1, z0, z1
START = [1.5, 0.0, 1.5]  # the doors (1.2 m) lie on the 1.5 m lattice through it


def _box(x0, x1, y0, y1, z0, z1):
    b = trimesh.creation.box(extents=[x1 - x0, y1 - y0, z1 - z0])
    b.apply_translation([(x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2])
    return b


def house() -> trimesh.Trimesh:
    """Three rooms (A: x < 4.4; B and C east of it, split at z = 3) of 0.2 m walls with 1.2 m doors
    (A-B at z 0.9-2.1, B-C at x 6.9-8.1), 0.1 m floor and ceiling slabs (the floor's top at y = 0),
    a table in A and a box shut inside the table."""
    parts = [_box(-T, W + T, -SLAB, 0.0, -T, D + T), _box(-T, W + T, H, H + SLAB, -T, D + T)]
    parts += [_box(-T, 0, 0, H, -T, D + T), _box(W, W + T, 0, H, -T, D + T), _box(0, W, 0, H, -T, 0),
              _box(0, W, 0, H, D, D + T)]
    parts += [_box(4.4, 4.6, 0, H, 0, 0.9), _box(4.4, 4.6, 0, H, 2.1, D), _box(4.4, 4.6, 2.2, H, 0.9, 2.1)]
    parts += [_box(4.6, 6.9, 0, H, 2.9, 3.1), _box(8.1, W, 0, H, 2.9, 3.1), _box(6.9, 8.1, 2.2, H, 2.9, 3.1)]
    parts += [_box(*TABLE), _box(1.4, 1.6, 0.2, 0.4, 4.4, 4.6)]
    return trimesh.util.concatenate(parts)


@pytest.fixture(scope="module")
def house_scene():
    return build_scene(house(), AgentConfig(grid_cell=0.1), CoverageConfig(gt_spacing=0.1), name="house")


def _near(values, target, tol=1e-3):
    return np.abs(values - target) < tol


def test_the_visible_ground_truth_of_a_house(house_scene):
    every = sample_surface_points(house_scene.mesh, 0.1, None, 0)
    kept = house_scene.gt_points
    assert house_scene.gt_sampled == len(every) and 0.3 < house_scene.gt_visible_share < 0.7
    assert "the reachable free space sees" in house_scene.describe_ground_truth()
    assert len(kept) == len(np.unique(kept, axis=0)) and np.isin(kept.view("V12"), every.view("V12")).all()

    def where(p):
        x, y, z = p[:, 0], p[:, 1], p[:, 2]
        inside_x, inside_z, wall_y = (x > 0.05) & (x < W - 0.05), (z > 0.05) & (z < D - 0.05), (y > 0.05) & (y < H - 0.05)
        joint = (z > 2.85) & (z < 3.15)  # where the wall of B and C meets the others
        joint_outer = joint | (x > 4.35) & (x < 4.65)  # where the inner walls meet the outer ones
        return {
            "outer faces of the outer walls": wall_y & (_near(x, -T) | _near(x, W + T) | _near(z, -T) | _near(z, D + T)),
            "the floor slab's underside": _near(y, -SLAB),
            "the ceiling slab's top": _near(y, H + SLAB),
            "the floor under the table": _near(y, 0) & (x > TABLE[0] + 0.02) & (x < TABLE[1] - 0.02)
                                         & (z > TABLE[4] + 0.02) & (z < TABLE[5] - 0.02),
            "the box inside the table": (x > 1.39) & (x < 1.61) & (y > 0.19) & (y < 0.41) & (z > 4.39) & (z < 4.61),
            "the inner faces of the outer walls": wall_y & ~joint_outer & ((_near(x, 0) | _near(x, W)) & inside_z
                                                                          | (_near(z, 0) | _near(z, D)) & inside_x),
            "the faces of the inner walls": wall_y & ~joint & (_near(x, 4.4) | _near(x, 4.6)) & inside_z,
            "the slab's top": _near(y, 0) & inside_x & inside_z,
        }

    every_at, kept_at = where(every), where(kept)
    for hidden in ("outer faces of the outer walls", "the floor slab's underside", "the ceiling slab's top",
                   "the floor under the table", "the box inside the table"):
        assert every_at[hidden].sum() > 0 and kept_at[hidden].sum() == 0, hidden
    for seen in ("the inner faces of the outer walls", "the faces of the inner walls"):
        assert kept_at[seen].sum() > 0.995 * every_at[seen].sum(), seen
    # the slab's top under the walls and the table is hidden, the rest seen
    assert 0.8 * every_at["the slab's top"].sum() < kept_at["the slab's top"].sum() < every_at["the slab's top"].sum()


def test_the_camera_is_above_the_top_of_the_floor_slab(house_scene):
    assert house_scene.floor_y == pytest.approx(0.0, abs=1e-6)
    assert house_scene.camera_y == pytest.approx(1.65, abs=1e-6)
    flipped = house()
    flipped.invert()  # the other winding: the slab's top faces down, the floor is the same
    assert floor_height(flipped) == pytest.approx(0.0, abs=1e-6)
    raised = house().apply_translation([0.0, 3.0, 0.0])
    assert floor_height(raised) == pytest.approx(3.0, abs=1e-6)


def test_generated_builtin_and_wad_maps_keep_their_whole_ground_truth():
    from nbp.scenes.builtin import rooms_mesh
    from nbp.scenes.generator.level import CHECK_AGENT, generate_map
    from nbp.scenes.mesh import mesh_from_arrays

    level = generate_map("simple", 3, stats=False)
    mesh = mesh_from_arrays(level.vertices, level.faces)
    cov = CoverageConfig(gt_spacing=0.5)
    auto = build_scene(mesh, CHECK_AGENT, cov, level.meta)
    assert auto.gt_sampled is None and auto.gt_visible_share is None
    assert np.array_equal(auto.gt_points, sample_surface_points(mesh, 0.5, None, 0))
    on = build_scene(mesh, CHECK_AGENT, dataclasses.replace(cov, gt_visible="on"), level.meta)
    assert len(on.gt_points) < len(auto.gt_points) and on.floor_y == auto.floor_y == 0.0
    wad_meta = {"source": {"wad": "freedoom1.wad", "sha256": "0", "map": "E1M1", "format": "doom"}}
    small, meta = rooms_mesh("small")
    for m, meta in ((small, meta), (small, {**wad_meta, "start": meta["start"]})):
        scene = build_scene(m, CHECK_AGENT, cov, meta)
        assert scene.gt_sampled is None and np.array_equal(scene.gt_points, sample_surface_points(m, 0.5, None, 0))
    assert build_scene(small, CHECK_AGENT, dataclasses.replace(cov, gt_visible="off")).gt_sampled is None


def test_the_scene_cache_keys_on_the_setting(tmp_path):
    d = tmp_path / "house"
    d.mkdir()
    house().export(d / "mesh.ply")
    (d / "meta.json").write_text(json.dumps({"start": START}))
    agent, cov = AgentConfig(grid_cell=0.1), CoverageConfig(gt_spacing=0.2)
    a = load_scene(d, agent, cov)
    b = load_scene(d, agent, cov)  # from the cache
    assert len(list((d / ".nbpcache").glob("*.npz"))) == 1
    assert np.array_equal(a.gt_points, b.gt_points) and a.gt_sampled == b.gt_sampled is not None
    off = load_scene(d, agent, dataclasses.replace(cov, gt_visible="off"))
    assert off.gt_sampled is None and len(off.gt_points) == a.gt_sampled
    load_scene(d, agent, dataclasses.replace(cov, gt_visible_random=0))
    assert len(list((d / ".nbpcache").glob("*.npz"))) == 3


def test_bad_settings_are_one_line_errors():
    for item, message in (("coverage.gt_visible=yes", "gt_visible must be one of auto, on, off"),
                          ("coverage.gt_visible_spacing=0", "must be positive"),
                          ("coverage.gt_visible_nearest=-1", "must be in"),
                          ("coverage.gt_visible_tol=true", "must be a number")):
        with pytest.raises(NbpError, match=message) as err:
            parse_overrides(sim_preset("tiny"), [item])
        assert "\n" not in str(err.value)


@pytest.mark.slow
def test_fbe_covers_the_visible_house_at_5_cm():
    """FBE in the 5 cm protocol (the mp3d preset's camera, 128 x 128 pixels) from the recorded start."""
    from nbp.eval.episode import run_episode
    from nbp.policies.registry import make_policy
    from nbp.pose import Pose
    from nbp.sim.env import ExplorationEnv

    mp3d = sim_preset("mp3d")
    sim = mp3d.replace(camera=CameraConfig(width=128, height=128, vfov_deg=None, hfov_deg=90.0), max_steps=40,
                       agent=dataclasses.replace(mp3d.agent, grid_cell=0.1),
                       coverage=dataclasses.replace(mp3d.coverage, gt_spacing=0.1, completeness=False))
    final = {}
    for setting in ("off", "on"):
        cfg = sim.replace(coverage=dataclasses.replace(sim.coverage, gt_visible=setting))
        scene = build_scene(house(), cfg.agent, cfg.coverage, meta={"start": START}, name="house")
        env = ExplorationEnv(scene, cfg)
        start = Pose(START[0], scene.camera_y, START[2], 0, cfg.agent.n_headings)
        final[setting] = run_episode(env, make_policy("fbe"), start, seed=0).final_coverage
    assert final["on"] > 0.9
    assert final["off"] < 0.5  # the whole mesh's: outer faces, slab undersides, the inside of boxes count
