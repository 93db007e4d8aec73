import json

import numpy as np
import pytest
import trimesh

from nbp.config import AgentConfig, CoverageConfig
from nbp.errors import NbpError
from nbp.scenes.builtin import rooms_mesh
from nbp.scenes.freespace import compute_free_space
from nbp.scenes.mesh import load_mesh, mesh_from_arrays
from nbp.scenes.scene import build_scene, floor_height, load_scene


def box_room(w=6.0, d=4.0, h=3.0):
    """An inward-facing closed box room with its floor at y = 0."""
    b = trimesh.creation.box(extents=[w, h, d])
    b.apply_translation([w / 2, h / 2, d / 2])
    b.invert()
    return b


def test_load_mesh_up_axis_and_scale(tmp_path):
    m = trimesh.creation.box(extents=[1, 2, 3])
    f = tmp_path / "m.ply"
    m.export(f)
    y_up = load_mesh(f, up="y", scale=2.0)
    assert np.allclose(y_up.extents, [2, 4, 6])
    z_up = load_mesh(f, up="z")
    assert np.allclose(z_up.extents, [1, 3, 2])  # (x, y, z) -> (x, z, -y)


def test_a_z_up_mesh_read_y_up_is_warned_about(tmp_path):
    import warnings

    from nbp.errors import NbpWarning
    from nbp.pose import Z_UP_TO_Y_UP

    room = box_room(8.0, 8.0, 2.5)
    room.export(tmp_path / "y_up.ply")
    z_up = room.copy()
    to_z_up = np.eye(4)
    to_z_up[:3, :3] = Z_UP_TO_Y_UP.T
    z_up.apply_transform(to_z_up)  # as a Z-up tool would save it
    z_up.export(tmp_path / "z_up.ply")
    with pytest.warns(NbpWarning, match="Z-up mesh read as Y up"):
        load_scene(tmp_path / "z_up.ply", use_cache=False)
    corridor = box_room(20.0, 2.0, 3.0)  # the right way up, but its long walls face +-Z 1.5 times its floor
    corridor.export(tmp_path / "corridor.ply")
    with warnings.catch_warnings():
        warnings.simplefilter("error", NbpWarning)
        load_scene(tmp_path / "z_up.ply", up="z", use_cache=False)
        load_scene(tmp_path / "y_up.ply", use_cache=False)
        load_scene(tmp_path / "corridor.ply", use_cache=False)


@pytest.mark.parametrize("content, message", [
    (None, "not found"),
    (b"", "cannot read|no triangles"),
    (b"v 0 0 0\nv 1 0 0\n", "no triangles|cannot read"),
    (b"v 0 0 0\nv 1 0 nan\nv 0 1 0\nf 1 2 3\n", "NaN"),
    (b"this is not a mesh at all \x00\x01", "cannot read|no triangles"),
])
def test_bad_meshes_give_one_line_errors(tmp_path, content, message):
    import re

    f = tmp_path / "bad.obj"
    if content is not None:
        f.write_bytes(content)
    with pytest.raises(NbpError) as err:
        load_mesh(f)
    assert re.search(message, str(err.value))
    assert "\n" not in str(err.value)


def test_mesh_cleaning_drops_repeated_triangles_and_unused_bad_vertices():
    room = box_room()
    v, f = np.asarray(room.vertices), np.asarray(room.faces)
    # three faces again, one with the other winding, and a NaN vertex no triangle uses
    vertices = np.vstack([v, [[np.nan, 0.0, 0.0]]])
    faces = np.vstack([f, f[:2], f[2:3, ::-1]])
    clean = mesh_from_arrays(vertices, faces)
    assert len(clean.faces) == len(f)
    assert clean.area == pytest.approx(room.area)
    with pytest.raises(NbpError, match="NaN"):  # a NaN corner of a triangle is refused
        mesh_from_arrays(vertices, np.vstack([f, [[0, 1, len(v)]]]))


def test_floor_height_ignores_a_speck_below_the_floor():
    room = box_room()
    speck = trimesh.Trimesh([[1, -5, 1], [1.01, -5, 1], [1, -5, 1.01]], [[0, 1, 2]])
    both = trimesh.util.concatenate([room, speck])
    assert floor_height(room) == pytest.approx(0.0)
    assert floor_height(both) == pytest.approx(0.0)
    scene = build_scene(both, AgentConfig(grid_cell=0.1), CoverageConfig(gt_spacing=0.3))
    assert scene.camera_y == pytest.approx(1.65)


def test_meshes_the_simulator_cannot_take_are_refused_before_any_work(tmp_path):
    room = box_room()
    in_mm = room.copy().apply_scale(1000.0)
    with pytest.raises(NbpError, match=r"millimetres.*--scale"):
        build_scene(in_mm, AgentConfig(), CoverageConfig())  # 5e10 points: refused, not allocated
    far = room.copy().apply_translation([500_000.0, 0.0, 0.0])
    with pytest.raises(NbpError, match="from the origin"):
        build_scene(far, AgentConfig(grid_cell=0.1), CoverageConfig(gt_spacing=0.3))
    f = tmp_path / "room.ply"
    room.export(f)
    with pytest.raises(NbpError, match="--scale must be a positive number"):
        load_scene(f, scale=0.0)
    empty = tmp_path / "empty.glb"
    empty.write_bytes(b"")
    with pytest.raises(NbpError, match="empty"):
        load_mesh(empty)


@pytest.mark.parametrize("meta, message", [
    ([1, 2], "JSON object"),
    ({"scale": "abc"}, "'scale' must be a positive number"),
    ({"scale": 0}, "'scale' must be a positive number"),
    ({"up": "Z"}, "'up' must be"),
    ({"start": ["a", "b", "c"]}, "'start' must be"),
    ({"start_poses": [[1, 2]]}, "'start_poses' must be"),
])
def test_bad_meta_json_gives_one_line_errors(tmp_path, meta, message):
    box_room().export(tmp_path / "mesh.ply")
    (tmp_path / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(NbpError, match=message) as err:
        load_scene(tmp_path)
    assert "meta.json" in str(err.value) and "\n" not in str(err.value)


def test_free_space_of_a_box_room():
    room = box_room()
    free = compute_free_space(room, plane_y=1.65, body_radius=0.3, body_below=0.6, body_above=0.3, cell=0.05,
                              start_xz=np.array([3.0, 2.0]))
    # Free where the body's centre is at least 0.3 m from the walls: (6 - 0.6) x (4 - 0.6).
    assert free.area == pytest.approx(5.4 * 3.4, rel=0.05)
    assert free.is_free(np.array([[3.0, 2.0]]))[0]
    assert not free.is_free(np.array([[0.1, 2.0]]))[0]
    assert free.segment_free(np.array([1.0, 2.0]), np.array([5.0, 2.0]))
    assert not free.segment_free(np.array([1.0, 2.0]), np.array([7.0, 2.0]))


def test_start_inside_geometry_is_refused():
    mesh, meta = rooms_mesh("small")
    with pytest.raises(NbpError, match="inside geometry"):
        build_scene(mesh, AgentConfig(grid_cell=0.1), CoverageConfig(gt_spacing=0.3),
                    meta={"start": [2.8, 0.0, 5.8]})  # inside the pillar


def test_no_free_space_is_an_error():
    low = box_room(h=1.0)  # ceiling below the camera
    with pytest.raises(NbpError, match="free space|inside geometry"):
        build_scene(low, AgentConfig(grid_cell=0.1), CoverageConfig(gt_spacing=0.3), meta={"start": [3, 0, 2]})


def test_scene_cache_is_reused_and_invalidated(tmp_path):
    mesh, meta = rooms_mesh("small")
    d = tmp_path / "s"
    d.mkdir()
    mesh.export(d / "mesh.obj")
    (d / "meta.json").write_text(json.dumps(meta))
    agent, cov = AgentConfig(grid_cell=0.1), CoverageConfig(gt_spacing=0.3)
    a = load_scene(d, agent, cov)
    files = list((d / ".nbpcache").glob("*.npz"))
    assert len(files) == 1
    b = load_scene(d, agent, cov)
    assert np.array_equal(a.gt_points, b.gt_points)
    assert len(list((d / ".nbpcache").glob("*.npz"))) == 1
    load_scene(d, agent, CoverageConfig(gt_spacing=0.25))  # new setting -> new entry
    assert len(list((d / ".nbpcache").glob("*.npz"))) == 2
    moved = mesh.copy()
    moved.apply_translation([0.5, 0, 0])
    moved.export(d / "mesh.obj")
    c = load_scene(d, agent, cov)  # changed mesh -> never the stale cache
    assert not np.array_equal(a.gt_points, c.gt_points)


def test_ground_truth_density_and_seed(small_scene):
    mesh = small_scene.mesh
    expected = mesh.area / 0.2**2
    assert len(small_scene.gt_points) == pytest.approx(expected, rel=0.01)
    assert small_scene.gt_points.dtype == np.float32


def test_start_poses_deterministic_and_free(small_scene):
    a = small_scene.start_poses(5, seed=3)
    b = small_scene.start_poses(5, seed=3)
    c = small_scene.start_poses(5, seed=4)
    assert a == b and a != c
    assert all(small_scene.free.is_free(np.array([[p.x, p.z]]))[0] for p in a)
    # start k does not depend on how many are asked for: nbp evaluate can add start poses to a folder
    assert small_scene.start_poses(2, seed=3) == a[:2]
    assert small_scene.start_poses(7, seed=3, recorded=False)[:3] == small_scene.start_poses(3, seed=3, recorded=False)


def test_recorded_start_just_inside_the_body_margin_is_moved_onto_the_free_space():
    from nbp.scenes.scene import START_SNAP

    agent = AgentConfig(grid_cell=0.05)
    r = agent.body_radius
    meta = {"start": [3, 0, 2], "start_poses": [[3.0, 2.0, 1], [r - 0.05, 2.0, 2], [-2.0, 2.0, 3]]}
    scene = build_scene(box_room(), agent, CoverageConfig(gt_spacing=0.5), meta=meta)
    (x0, z0, h0), (x1, z1, h1), (x2, z2, h2) = scene.recorded_starts
    assert (x0, z0, h0) == (3.0, 2.0, 1)  # a free start is kept exactly
    assert scene.free.is_free(np.array([[x1, z1]]))[0] and h1 == 2
    assert 0.05 <= np.hypot(x1 - (r - 0.05), z1 - 2.0) <= START_SNAP
    assert (x2, z2, h2) == (-2.0, 2.0, 3)  # far outside: kept, and refused when an episode starts there
    assert scene.free.nearest_free(np.array([-2.0, 2.0]), START_SNAP) is None


def test_a_recorded_start_with_no_room_to_move_is_skipped(monkeypatch):
    """A closet start (free, but no 1.5 m move fits) gives way to a sampled start; the others keep
    their order."""
    from nbp.scenes.scene import Scene

    closet = build_scene(box_room(1.6, 1.6), AgentConfig(grid_cell=0.05), CoverageConfig(gt_spacing=0.5))
    assert closet.free.is_free(np.array([[0.8, 0.8]]))[0] and not closet.has_room(np.array([0.8, 0.8]))
    meta = {"start": [3, 0, 2], "start_poses": [[3.0, 2.0, 1], [1.0, 1.0, 2], [5.0, 3.0, 3]]}
    scene = build_scene(box_room(), AgentConfig(grid_cell=0.05), CoverageConfig(gt_spacing=0.5), meta=meta)
    assert [(p.x, p.z) for p in scene.start_poses(3, seed=0)] == [(3.0, 2.0), (1.0, 1.0), (5.0, 3.0)]
    real = Scene.has_room
    monkeypatch.setattr(Scene, "has_room", lambda self, xz, step=1.5: not np.allclose(xz, [1.0, 1.0]) and real(self, xz, step))
    poses = scene.start_poses(3, seed=0)
    assert [(p.x, p.z) for p in poses[:2]] == [(3.0, 2.0), (5.0, 3.0)]
    assert (poses[2].x, poses[2].z) != (1.0, 1.0) and scene.free.is_free(np.array([[poses[2].x, poses[2].z]]))[0]
