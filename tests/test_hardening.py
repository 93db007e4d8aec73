"""Bad input, full disks and logs: each case gives a result or one ``error:`` line, never a traceback
or a silently wrong result (issue 25). The disk-full cases run on a small tmpfs where the test can
mount one (root, a ``mount`` that allows it) and are skipped with the reason where it cannot."""

import json
import os
import shutil
import subprocess
import warnings
from pathlib import Path

import numpy as np
import pytest
import trimesh

from nbp.cli import main
from nbp.config import sim_preset
from nbp.errors import NbpError, NbpWarning
from nbp.scenes.builtin import rooms_mesh

TINY = ["--preset", "tiny", "--steps", "3", "--no-progress"]


def _write_small_scene(folder: Path) -> Path:
    mesh, meta = rooms_mesh("small")
    folder.mkdir(parents=True)
    mesh.export(folder / "mesh.obj")
    (folder / "meta.json").write_text(json.dumps(meta))
    return folder


@pytest.fixture()
def small_disk():
    """A function mounting a tmpfs of ``size`` on a new folder (skips the test where that is not
    allowed); every disk is unmounted at the end of the test."""
    mounted = []

    def mount(folder: Path, size: str = "2m") -> Path:
        if shutil.which("mount") is None or os.geteuid() != 0:
            pytest.skip("a full disk needs a small tmpfs: mounting one needs root and mount(8)")
        folder.mkdir(parents=True, exist_ok=True)
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)],
                           capture_output=True, text=True)
        if r.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip() or f'mount exit status {r.returncode}'})")
        mounted.append(folder)
        return folder

    yield mount
    for folder in reversed(mounted):
        subprocess.run(["umount", "-l", str(folder)], capture_output=True)


def _fill(folder: Path) -> Path:
    """Fill the disk of ``folder`` to the last byte with one file (deleted to free the space)."""
    filler = folder / "filler"
    block = b"\0" * 4096
    with open(filler, "wb", buffering=0) as f:
        try:
            while True:
                f.write(block)
        except OSError:
            pass
    for size in (1024, 256, 64, 16, 1):  # the last partial block
        with open(filler, "ab", buffering=0) as f:
            try:
                while True:
                    f.write(b"\0" * size)
            except OSError:
                pass
    return filler


def _temporaries(folder: Path) -> list[Path]:
    return [p for p in folder.rglob("*") if ".tmp" in p.name]


def _one_error_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert lines and lines[-1].startswith("error: "), err
    assert not any("Traceback" in line for line in lines), err
    return lines[-1]


# -- 1. symbolic links -------------------------------------------------------------------------
def test_a_link_loop_in_a_scenes_folder_is_one_scene(tmp_path):
    from nbp.eval.benchmark import discover_scenes

    root = tmp_path / "L"
    _write_small_scene(root / "a")
    (root / "self").symlink_to(root)  # a loop: L/self/self/... is L
    (root / "b").symlink_to(root / "a")  # a second name of the same folder
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        found = discover_scenes(root)
    assert found == [root / "a"]
    assert any("counted once" in str(w.message) for w in caught if issubclass(w.category, NbpWarning))
    # a linked-in scene of its own is still found
    _write_small_scene(tmp_path / "elsewhere" / "c")
    (root / "c").symlink_to(tmp_path / "elsewhere" / "c")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert discover_scenes(root) == [root / "a", root / "c"]


# -- 6. the optional scene cache on a full disk --------------------------------------------------
def test_a_scene_cache_that_cannot_be_written_falls_back_to_the_user_cache_or_none(tmp_path, small_disk, monkeypatch):
    from nbp.scenes.scene import load_scene

    sim = sim_preset("tiny")
    disk = small_disk(tmp_path / "disk")
    scene = _write_small_scene(disk / "small")
    (scene / ".nbpcache").mkdir()
    filler = _fill(disk)
    user = tmp_path / "user-cache"
    monkeypatch.setenv("NBP_CACHE", str(user))
    loaded = load_scene(scene, sim.agent, sim.coverage)
    assert len(loaded.gt_points) > 0
    assert not _temporaries(disk) and len(list(user.glob("*.npz"))) == 1
    again = load_scene(scene, sim.agent, sim.coverage)  # read back from the user's cache
    assert np.array_equal(again.gt_points, loaded.gt_points)
    # no cache anywhere: the scene still loads, with a warning, and leaves nothing behind
    monkeypatch.setenv("NBP_CACHE", str(disk / "user-cache"))
    shutil.rmtree(user)
    with pytest.warns(NbpWarning, match="scene cache could not be written"):
        assert len(load_scene(scene, sim.agent, sim.coverage).gt_points) == len(loaded.gt_points)
    assert not _temporaries(disk)
    filler.unlink()


# -- 8. mesh files beside scene folders -----------------------------------------------------------
def test_mesh_files_beside_scene_folders_are_named_in_a_warning(tmp_path):
    from nbp.eval.benchmark import discover_scenes

    root = tmp_path / "scenes"
    _write_small_scene(root / "a")
    shutil.copy(root / "a" / "mesh.obj", root / "scan.obj")
    with pytest.warns(NbpWarning, match=r"1 mesh file\(s\) beside the scene folders are left out \(e.g. scan.obj\)"):
        assert discover_scenes(root) == [root / "a"]
    # a folder of loose mesh files only: each is a scene, as before
    loose = tmp_path / "loose"
    loose.mkdir()
    shutil.copy(root / "scan.obj", loose / "one.obj")
    with warnings.catch_warnings():
        warnings.simplefilter("error", NbpWarning)
        assert discover_scenes(loose) == [loose / "one.obj"]


# -- 9. a mesh too large, not misplaced -----------------------------------------------------------
def test_a_centred_mesh_too_large_is_told_about_its_size_not_its_place():
    from nbp.config import CoverageConfig
    from nbp.scenes.scene import check_size

    coverage = CoverageConfig()
    huge = trimesh.creation.box(extents=[1e6, 3.0, 1e6])  # centred on the origin, a million metres across
    with pytest.raises(NbpError, match=r"1e\+06 m across.*--scale 0.001 or 0.01") as e:
        check_size(huge, coverage, "huge")
    assert "near the origin" not in str(e.value)
    far = trimesh.creation.box(extents=[10.0, 3.0, 10.0])
    far.apply_translation([1e6, 0, 0])  # small, but far from the origin: moving it is the remedy
    with pytest.raises(NbpError, match="near the origin"):
        check_size(far, coverage, "far")
