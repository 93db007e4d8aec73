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

TINY = ["--sim-preset", "tiny", "--steps", "3", "--no-progress"]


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


# -- 2. training on a full disk -------------------------------------------------------------------
def test_train_on_a_full_disk_is_one_line_leaves_no_temporary_and_resumes(tmp_path, small_disk, capsys):
    scene = _write_small_scene(tmp_path / "scenes" / "small")
    # a tiny run writes about 110 KB before its first training state (240 KB): that save meets the full disk
    disk = small_disk(tmp_path / "disk", size="256k")
    run = disk / "run"
    base = ["train", "--scenes", str(scene), "--model-preset", "tiny", "--sim-preset", "tiny", "--no-progress",
            "--iterations", "1", "--out", str(run)]
    assert main(base) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert "No space left on device" in line and str(run) in line, line
    assert not _temporaries(run)
    subprocess.run(["mount", "-o", "remount,size=8m", str(disk)], check=True)
    assert main(base + ["--resume"]) == 0
    assert (run / "final.pt").exists() and not _temporaries(run)


# -- 3. a results folder whose records are gone or damaged ----------------------------------------
def test_evaluate_fails_closed_without_config_json_or_with_a_damaged_policies_json(small_scene_dir, tmp_path, capsys):
    base = ["evaluate", "--scenes", str(small_scene_dir), "--policies", "random", "--starts", "1",
            "--workers", "1", "--sim-preset", "tiny", "--no-progress"]
    out = tmp_path / "res"
    assert main(base + ["--out", str(out), "--steps", "3"]) == 0
    (out / "config.json").unlink()
    assert main(base + ["--out", str(out), "--steps", "4"]) == 2
    assert "holds episodes but no config.json" in _one_error_line(capsys.readouterr().err)
    assert json.loads(next((out / "episodes").rglob("*.json")).read_text())["steps"] == 3  # kept, not mixed
    assert not (out / "config.json").exists()
    # a damaged policies.json vouches for nothing: its episodes are run again, never mixed with this run's
    other = tmp_path / "res2"
    assert main(base + ["--out", str(other), "--steps", "3"]) == 0
    episode = next((other / "episodes").rglob("*.json"))
    episode.write_text(json.dumps({**json.loads(episode.read_text()), "final_coverage": 0.999}))  # another run's
    (other / "policies.json").write_text("{damaged")
    with pytest.warns(NbpWarning, match="policies.json is damaged.*run again"):
        assert main(base + ["--out", str(other), "--steps", "3"]) == 0
    assert json.loads(episode.read_text())["final_coverage"] != 0.999
    assert json.loads((other / "policies.json").read_text())["random"] == {}


# -- 4. Infinity is no setting ---------------------------------------------------------------------
@pytest.mark.parametrize("key", ["agent.move_step", "agent.camera_height", "agent.body_radius", "agent.body_above",
                                 "agent.grid_cell", "coverage.gt_spacing", "camera.max_range"])
def test_infinite_settings_are_refused_in_one_line(small_scene_dir, tmp_path, capsys, key):
    args = ["explore", "--scene", str(small_scene_dir), "--policy", "random", "--out", str(tmp_path / "x")] + TINY
    for value in ("Infinity", "-Infinity", "NaN"):
        assert main(args + ["--set", f"{key}={value}"]) == 2
        assert f"{key} must be a finite number" in _one_error_line(capsys.readouterr().err)
    assert not (tmp_path / "x").exists()


# -- 5. absurd start counts -----------------------------------------------------------------------
def test_an_absurd_number_of_start_poses_is_refused_before_any_work(small_scene_dir, tmp_path, capsys):
    out = tmp_path / "res"
    assert main(["evaluate", "--scenes", str(small_scene_dir), "--policies", "random", "--starts",
                 "1000000000000", "--out", str(out), "--workers", "1"] + TINY) == 2
    assert "at most 10000" in _one_error_line(capsys.readouterr().err)
    assert not out.exists()


# -- 7. a broken scene among good ones -------------------------------------------------------------
def test_a_broken_scene_is_refused_before_the_run_skipped_on_request_and_the_good_ones_get_tables(tmp_path, capsys):
    root = tmp_path / "scenes"
    _write_small_scene(root / "good")
    (root / "bad").mkdir()
    (root / "bad" / "mesh.obj").write_text("not a mesh\n")
    out = tmp_path / "res"

    def evaluate(out):
        return ["evaluate", "--scenes", str(root), "--policies", "random", "--starts", "1", "--out", str(out),
                "--workers", "1"] + TINY

    base = evaluate(out)
    assert main(base) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert "1 of the 2 scene(s) cannot be loaded" in line and "--skip-broken" in line and "bad" in line
    assert not (out / "episodes").exists()
    with pytest.warns(NbpWarning, match="scene left out: mesh .*bad.* has no triangles"):
        assert main(base + ["--skip-broken"]) == 0
    assert [r["scene"] for r in json.loads((out / "episodes.json").read_text())] == ["good"]
    # a scene that loads but has no room for the agent fails its episodes in the workers: the others get tables
    (root / "bad" / "mesh.obj").unlink()
    trimesh.creation.box(extents=[12.0, 0.2, 12.0]).export(root / "bad" / "mesh.obj")  # a floor, no walls
    out2 = tmp_path / "res2"
    assert main(evaluate(out2)) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert "episode(s) failed" in line and "the tables hold the 1 finished episode(s)" in line
    assert [r["scene"] for r in json.loads((out2 / "episodes.json").read_text())] == ["good"]
    assert (out2 / "summary.md").exists()


# -- 10. the small ones -----------------------------------------------------------------------------
def test_a_checkpoint_with_a_pickled_payload_is_refused_in_plain_text_and_never_run(small_scene_dir, tmp_path, capsys):
    import torch

    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    torch.save({"format": "nbp-checkpoint", "version": 1, "x": Payload()}, tmp_path / "evil.pt")
    assert not marker.exists()  # saving does not run it; loading must not either
    assert main(["explore", "--scene", str(small_scene_dir), "--policy", "nbp", "--checkpoint",
                 str(tmp_path / "evil.pt"), "--out", str(tmp_path / "x")] + TINY) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert "evil.pt" in line and "\x1b" not in line and "never unpickled" in line, repr(line)
    assert not marker.exists()


def test_a_full_disk_is_one_line_naming_the_file_and_leaves_no_temporary(small_scene_dir, tmp_path, small_disk, capsys):
    from nbp.io import atomic_write_bytes

    disk = small_disk(tmp_path / "disk")
    filler = _fill(disk)
    with pytest.raises(NbpError, match=f"cannot write {disk / 'a.bin'}: No space left on device"):
        atomic_write_bytes(disk / "a.bin", b"x" * 100_000)
    assert not _temporaries(disk)
    out = disk / "run"
    assert main(["explore", "--scene", str(small_scene_dir), "--policy", "random", "--out", str(out)] + TINY) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert "No space left on device" in line and str(out) in line, line
    assert not _temporaries(disk)
    # a map being generated: its hidden temporary folder goes too
    assert main(["dataset", "generate", "--level", "simple", "--count", "1", "--out", str(disk / "ds"),
                 "--workers", "1", "--no-progress"]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert "No space left on device" in line and "simple_000000" in line, line
    assert not [p for p in disk.rglob("*") if ".tmp" in p.name]
    filler.unlink()


def test_progress_in_a_log_is_a_line_now_and_then(small_scene_dir, tmp_path, capsys):
    import io

    from nbp.progress import progress_bar

    log = io.StringIO()  # not a terminal
    bar = progress_bar(total=1000, desc="steps", file=log)
    for _ in range(1000):
        bar.update(1)
        bar.set_postfix(coverage="0.5")
    bar.close()
    lines = log.getvalue().splitlines()
    assert "\r" not in log.getvalue() and len(lines) == 2, lines  # the start and the end
    assert "1000/1000" in lines[-1]
    # an episode's bar written into a log (pytest's captured stderr is no terminal)
    assert main(["explore", "--scene", str(small_scene_dir), "--policy", "random", "--out", str(tmp_path / "x"),
                 "--sim-preset", "tiny", "--steps", "40"]) == 0
    err = capsys.readouterr().err
    assert "\r" not in err and len(err.splitlines()) <= 3, err


# -- every --set key, any value: a result or one error line ----------------------------------------
def _setting_keys() -> list[str]:
    d = sim_preset("tiny").to_dict()
    return [f"{k}.{sub}" if isinstance(v, dict) else k for k, v in d.items()
            for sub in (v if isinstance(v, dict) else [None])]


#: Values tried with every key besides the drawn ones: JSON's infinities and NaN, empty and non-numbers,
#: numbers beyond any float or 64-bit integer, signs, zero, the extremes of floats.
_SPECIAL = ["Infinity", "-Infinity", "NaN", "", "null", "true", "abc", "[1]", "{}", "1e400", "9" * 25, "-1", "0",
            "-0.0", "1e300", "1e-300"]


def _values():
    from hypothesis import strategies as st

    return st.one_of(
        st.sampled_from(_SPECIAL),
        st.floats(allow_nan=True, allow_infinity=True).map(json.dumps),  # JSON's Infinity / NaN too
        st.floats(min_value=0.01, max_value=100.0).map(json.dumps),  # plausible values, which run an episode
        st.integers(min_value=-(10**30), max_value=10**30).map(str),
        st.integers(min_value=0, max_value=100).map(str),
        st.text(max_size=6),
    )


@pytest.fixture(scope="module")
def property_scene(tmp_path_factory):
    return _write_small_scene(tmp_path_factory.mktemp("property") / "small")


@pytest.mark.parametrize("key", _setting_keys())
def test_every_setting_with_any_value_gives_a_result_or_one_error_line(key, property_scene, tmp_path, monkeypatch):
    """``nbp explore --set KEY=VALUE`` (the random policy, one step): exit status 0, or 2 with one
    ``error:`` line. The top-down picture, nine tenths of a run's time and no reader of settings
    beyond the episode's own arrays, is left out."""
    import contextlib
    import io

    from hypothesis import HealthCheck, example, given, settings

    monkeypatch.setattr("nbp.viz.topdown.episode_picture", lambda *a, **k: None)

    @settings(max_examples=12, deadline=None, derandomize=True, database=None,
              suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
    @given(value=_values())
    def check(value):
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            rc = main(["explore", "--scene", str(property_scene), "--policy", "random", "--out", str(tmp_path / "x"),
                       "--sim-preset", "tiny", "--steps", "1", "--no-progress", "--set", f"{key}={value}"])
        assert rc in (0, 2), (value, rc, err.getvalue())
        if rc == 2:
            line = _one_error_line(err.getvalue())
            assert "\n" not in line and len(line) < 600, line

    for value in _SPECIAL:  # every key meets each of these, whatever hypothesis draws
        check = example(value=value)(check)
    check()
