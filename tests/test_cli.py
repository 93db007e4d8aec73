import json
import subprocess
import sys

import pytest

from nbp.cli import main

TINY = ["--sim-preset", "tiny", "--steps", "6"]


def test_version_and_help(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert "nbp" in capsys.readouterr().out
    for cmd in (["explore", "--help"], ["evaluate", "--help"], ["dataset", "--help"], ["demo", "--help"]):
        with pytest.raises(SystemExit):
            main(cmd)
        assert "usage" in capsys.readouterr().out


def test_explore_writes_its_outputs(small_scene_dir, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["explore", "--scene", str(small_scene_dir), "--policy", "fbe", "--out", str(out)] + TINY) == 0
    for name in ("trajectory.json", "coverage.csv", "reconstruction.ply", "topdown.png", "config.json"):
        assert (out / name).exists(), name
    traj = json.loads((out / "trajectory.json").read_text())
    assert len(traj["poses"]) == 7
    lines = (out / "coverage.csv").read_text().splitlines()
    assert lines[0] == "step,coverage" and len(lines) == 8
    assert (out / "reconstruction.ply").read_bytes().startswith(b"ply\n")
    assert "final coverage" in capsys.readouterr().out


def test_evaluate_tables_and_resume(small_scene_dir, tmp_path):
    out = tmp_path / "res"
    args = ["evaluate", "--scenes", str(small_scene_dir.parent), "--policies", "random,fbe", "--starts", "2",
            "--out", str(out), "--workers", "1"] + TINY
    assert main(args) == 0
    rows = json.loads((out / "episodes.json").read_text())
    assert len(rows) == 4 and {r["policy"] for r in rows} == {"random", "fbe"}
    md = (out / "summary.md").read_text()
    assert "epsilon = 0.5 m" in md and "± " in md and "| fbe |" in md
    assert (out / "coverage.png").exists() and (out / "summary.csv").exists()
    # Resume: a deleted episode is the only one run again; the others are kept untouched.
    files = sorted((out / "episodes").rglob("*.json"))
    assert len(files) == 4
    mtimes = {f: f.stat().st_mtime_ns for f in files}
    files[0].unlink()
    assert main(args) == 0
    assert files[0].exists()
    assert all(f.stat().st_mtime_ns == t for f, t in mtimes.items() if f != files[0])
    again = json.loads((out / "episodes.json").read_text())
    assert sorted(r["final_coverage"] for r in again) == sorted(r["final_coverage"] for r in rows)


def test_evaluate_refuses_a_different_config_in_the_same_folder(small_scene_dir, tmp_path, capsys):
    out = tmp_path / "res"
    base = ["evaluate", "--scenes", str(small_scene_dir), "--policies", "random", "--starts", "1",
            "--out", str(out), "--workers", "1", "--sim-preset", "tiny"]
    assert main(base + ["--steps", "3"]) == 0
    assert main(base + ["--steps", "4"]) == 2
    assert "different configuration (sim.max_steps: 3 -> 4)" in capsys.readouterr().err
    # the same folder of scenes written another way is the same configuration
    moved = base[:2] + [str(small_scene_dir) + "/"] + base[3:]
    assert main(moved + ["--steps", "3"]) == 0
    # a folder written before coverage.gt_visible existed (whole-mesh ground truth) goes on with
    # this scene, whose "auto" is the whole mesh too; asking for the visible surface is another config
    config = json.loads((out / "config.json").read_text())
    config["sim"]["coverage"] = {k: v for k, v in config["sim"]["coverage"].items() if not k.startswith("gt_visible")}
    (out / "config.json").write_text(json.dumps(config))
    assert main(base + ["--steps", "3"]) == 0
    assert main(base + ["--steps", "3", "--set", "coverage.gt_visible=on"]) == 2
    assert 'sim.coverage.gt_visible: "off" -> "on"' in capsys.readouterr().err


def test_evaluate_tables_cover_every_policy_of_the_folder(small_scene_dir, tmp_path, capsys):
    out = tmp_path / "res"
    base = ["evaluate", "--scenes", str(small_scene_dir), "--starts", "1", "--out", str(out),
            "--workers", "1", "--no-progress"] + TINY
    assert main(base + ["--policies", "random,fbe"]) == 0
    assert (out / "paired.csv").exists()
    # a later run with fewer policies keeps the folder's tables whole (no episode is run again)
    assert main(base + ["--policies", "fbe"]) == 0
    rows = json.loads((out / "episodes.json").read_text())
    assert {r["policy"] for r in rows} == {"random", "fbe"}
    summary = json.loads((out / "summary.json").read_text())
    assert [p["policy"] for p in summary["policies"]] == ["random", "fbe"] and summary["paired"]
    assert "random,fbe" in (out / "paired.csv").read_text()
    # more start poses: only the new episodes are run, the first ones are kept as they were
    first = {f: f.stat().st_mtime_ns for f in (out / "episodes").rglob("*.json")}
    more = base[:base.index("--starts") + 1] + ["2"] + base[base.index("--starts") + 2:]
    assert main(more + ["--policies", "fbe"]) == 0
    rows = json.loads((out / "episodes.json").read_text())
    assert sorted((r["policy"], r["trajectory_index"]) for r in rows) == [("fbe", 0), ("fbe", 1), ("random", 0),
                                                                        ("random", 1)]
    assert all(f.stat().st_mtime_ns == t for f, t in first.items())
    assert json.loads((out / "config.json").read_text())["trajectories"] == 2
    # fewer start poses asked for (the default of a later command): the folder keeps its 2, no table shrinks
    capsys.readouterr()
    assert main(base + ["--policies", "fbe"]) == 0
    assert "holds 2 start poses a scene" in capsys.readouterr().out
    assert len(json.loads((out / "episodes.json").read_text())) == 4
    assert json.loads((out / "config.json").read_text())["trajectories"] == 2


def test_a_policy_whose_first_run_finished_nothing_is_forgotten(small_scene_dir, tmp_path, monkeypatch):
    import nbp.eval.benchmark as benchmark

    out = tmp_path / "res"
    base = ["evaluate", "--scenes", str(small_scene_dir), "--starts", "1", "--out", str(out),
            "--workers", "1", "--no-progress"] + TINY
    assert main(base + ["--policies", "random"]) == 0
    real = benchmark.evaluate

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(benchmark, "evaluate", interrupted)
    assert main(base + ["--policies", "fbe"]) == 130  # stopped before fbe finished an episode
    assert "fbe" in json.loads((out / "config.json").read_text())["policies"]
    monkeypatch.setattr(benchmark, "evaluate", real)
    assert main(base + ["--policies", "random"]) == 0
    assert json.loads((out / "config.json").read_text())["policies"] == ["random"]
    assert {r["policy"] for r in json.loads((out / "episodes.json").read_text())} == {"random"}
    # nor does its --starts stay: the folder's start poses are those of its finished episodes
    monkeypatch.setattr(benchmark, "evaluate", interrupted)
    more = [a if a != "1" else "3" for a in base]
    assert main(more + ["--policies", "fbe"]) == 130
    monkeypatch.setattr(benchmark, "evaluate", real)
    assert main(base + ["--policies", "random"]) == 0
    assert json.loads((out / "config.json").read_text())["trajectories"] == 1


def test_evaluate_damaged_folder_files_are_one_line_or_redone(small_scene_dir, tmp_path, capsys):
    out = tmp_path / "res"
    args = ["evaluate", "--scenes", str(small_scene_dir), "--policies", "random", "--starts", "1",
            "--out", str(out), "--workers", "1", "--no-progress"] + TINY
    assert main(args) == 0
    episode = next((out / "episodes").rglob("*.json"))
    good = json.loads(episode.read_text())
    for text in ("{}", "[1, 2]", json.dumps({**good, "policy": "fbe"})):
        episode.write_text(text)  # not this task's episode: redone, never reported
        assert main(args) == 0
        again = json.loads(episode.read_text())
        assert {**again, "seconds": 0} == {**good, "seconds": 0}
    (out / "policies.json").write_text("[]")
    assert main(args) == 0
    capsys.readouterr()  # its warning (the episodes are run again), printed where pytest does not take warnings
    config = (out / "config.json").read_text()
    for text in ('{"sim": ', "[1, 2]"):
        (out / "config.json").write_text(text)
        assert main(args) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and "\n" not in err
    (out / "config.json").write_text(config)
    assert main(args) == 0


@pytest.mark.parametrize("extra, message", [
    (["--scene", "/nonexistent/mesh.obj"], "not found"),
    (["--policy", "teleport"], "unknown policy"),
    (["--steps", "0"], "--steps must be positive"),
    (["--sim-preset", "huge"], "unknown simulator preset"),
    (["--set", "camera.nope=3"], "unknown setting"),
    (["--set", "max_step=3"], "did you mean max_steps?"),
    (["--seed", "-1"], "--seed must be non-negative"),
    (["--start-index", "-1"], "--start-index must be >= 0"),
    (["--set", "camera.width=64.5"], "camera.width must be an integer"),
    (["--set", "coverage.completeness=maybe"], "must be true or false"),
    (["--set", "camera.max_range=-1"], "max_range must be positive"),
    (["--scale", "0"], "--scale must be a positive number"),
    (["--checkpoint", "model.pt"], "none is run"),
    (["--policy", "nbp", "--policy-option", "device=nowhere"], "unknown torch device"),
    (["--policy", "nbp", "--policy-option", "obstacle_threshold=3"], "probability in [0, 1]"),
    (["--out", "/proc/nbp-cannot-write-here"], "cannot create folder"),
])
def test_explore_bad_input_is_one_line(small_scene_dir, tmp_path, capsys, extra, message):
    args = ["explore", "--scene", str(small_scene_dir), "--out", str(tmp_path / "x"), "--sim-preset", "tiny"]
    # later options win in argparse, so the bad value replaces the good one
    assert main(args + extra) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and message in err and "\n" not in err
    assert not (tmp_path / "x").exists()  # nothing written: no empty --out left behind


def test_evaluate_checks_its_arguments_before_writing_anything(small_scene_dir, tmp_path, capsys):
    out = tmp_path / "res"
    base = ["evaluate", "--scenes", str(small_scene_dir), "--out", str(out), "--workers", "1", "--sim-preset", "tiny"]
    for extra, message in ((["--starts", "0"], "--starts must be positive"),
                           (["--policies", "fbe,fbe"], "more than once"),
                           (["--policies", "fbe,teleport"], "unknown policy"),
                           (["--workers", "-2"], "--workers must be >= 0")):
        assert main(base + extra) == 2
        assert message in capsys.readouterr().err
        assert not out.exists()  # a typo does not lock the folder to a configuration
    (tmp_path / "file").write_text("")
    assert main(base[:3] + ["--out", str(tmp_path / "file"), "--sim-preset", "tiny"]) == 2
    assert "not a folder" in capsys.readouterr().err


def test_explore_replays_an_evaluate_episode_and_set_max_steps_is_the_budget(small_scene_dir, tmp_path):
    res = tmp_path / "res"
    assert main(["evaluate", "--scenes", str(small_scene_dir), "--policies", "random", "--starts", "2",
                 "--seed", "3", "--out", str(res), "--workers", "1", "--no-progress", "--sim-preset", "tiny",
                 "--set", "max_steps=5"]) == 0
    episode = next(json.loads(f.read_text()) for f in (res / "episodes").rglob("*.json")
                   if json.loads(f.read_text())["trajectory_index"] == 1)
    assert episode["steps"] == 5
    out = tmp_path / "x"
    assert main(["explore", "--scene", str(small_scene_dir), "--policy", "random", "--seed", "3",
                 "--start-index", "1", "--out", str(out), "--sim-preset", "tiny", "--set", "max_steps=5"]) == 0
    replay = json.loads((out / "trajectory.json").read_text())
    assert replay["poses"] == episode["trajectory"]
    assert replay["final_coverage"] == pytest.approx(episode["final_coverage"])


def test_evaluate_reads_z_up_meshes_in_centimetres(tmp_path):
    from nbp.scenes.builtin import rooms_mesh

    mesh, _ = rooms_mesh("small")
    scan = mesh.copy()
    scan.vertices = scan.vertices[:, [0, 2, 1]] * [100.0, -100.0, 100.0]  # (x, y, z) -> (x, -z, y), in cm
    folder = tmp_path / "scans"
    folder.mkdir()
    scan.export(folder / "room.ply")
    out = tmp_path / "res"
    base = ["evaluate", "--scenes", str(folder), "--policies", "fbe", "--starts", "1", "--workers", "1",
            "--no-progress", "--out", str(out)] + TINY
    from nbp.errors import NbpWarning

    with pytest.warns(NbpWarning, match="a Z-up mesh read as Y up"):
        assert main(base) == 2  # read as Y-up metres it is no scene
    assert main(base + ["--up", "z", "--scale", "0.01"]) == 0
    assert json.loads((out / "config.json").read_text())["up"] == "z"


def test_bad_mesh_and_start_inside_geometry(tmp_path, capsys):
    d = tmp_path / "nan"
    d.mkdir()
    (d / "mesh.obj").write_text("v 0 0 0\nv 1 0 nan\nv 0 1 0\nf 1 2 3\n")
    assert main(["explore", "--scene", str(d), "--out", str(tmp_path / "o")] + TINY) == 2
    assert "NaN" in capsys.readouterr().err
    from nbp.scenes.builtin import rooms_mesh

    mesh, _ = rooms_mesh("small")
    d = tmp_path / "inside"
    d.mkdir()
    mesh.export(d / "mesh.obj")
    (d / "meta.json").write_text(json.dumps({"start": [2.8, 0.0, 5.8]}))
    assert main(["explore", "--scene", str(d), "--out", str(tmp_path / "o2")] + TINY) == 2
    assert "inside geometry" in capsys.readouterr().err


def test_no_traceback_from_the_console_script(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "nbp.cli", "explore", "--scene", str(tmp_path / "missing.obj"),
                           "--out", str(tmp_path / "o")], capture_output=True, text=True)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and proc.stderr.startswith("error: ")


def test_results_folder_notices_a_checkpoint_replaced_in_place(tmp_path):
    from nbp.errors import NbpError
    from nbp.eval.benchmark import _check_fingerprints

    ckpt = tmp_path / "model.pt"
    ckpt.write_bytes(b"weights A")
    out = tmp_path / "res"
    episode = out / "episodes" / "scene" / "nbp__0.json"
    episode.parent.mkdir(parents=True)
    episode.write_text("{}")
    kwargs = {"nbp": {"checkpoint": str(ckpt)}}
    _check_fingerprints(out, ["random", "nbp"], kwargs, "error")
    _check_fingerprints(out, ["random", "nbp"], kwargs, "error")  # unchanged: fine, episode kept
    moved = tmp_path / "moved.pt"
    ckpt.rename(moved)
    _check_fingerprints(out, ["nbp"], {"nbp": {"checkpoint": str(moved)}}, "error")  # same content, new path
    moved.write_bytes(b"weights B")
    with pytest.raises(NbpError, match="another checkpoint"):
        _check_fingerprints(out, ["nbp"], {"nbp": {"checkpoint": str(moved)}}, "error")
    with pytest.raises(NbpError, match="other options"):
        _check_fingerprints(out, ["nbp"], {"nbp": {"checkpoint": str(moved), "observed_penalty": "0"}}, "error")
    assert episode.exists()
    _check_fingerprints(out, ["nbp"], {"nbp": {"checkpoint": str(moved)}}, "redo")
    assert not episode.exists()


def test_train_model_set_changes_the_model_of_a_new_run_only(small_scene_dir, tmp_path, monkeypatch, capsys):
    import shutil

    import nbp.train.loop as loop

    shutil.copytree(small_scene_dir, tmp_path / "ds" / "simple" / "train" / "small")
    seen = []
    monkeypatch.setattr(loop, "train", lambda scenes, out, mcfg, tcfg, sim, **kw: seen.append(mcfg) or
                        {"iteration": 1, "best_val": None})
    base = ["train", "--model-preset", "tiny", "--scenes", str(tmp_path / "ds"), "--out", str(tmp_path / "run")]
    assert main(base + ["--set", "model.channels=4,8,8", "--set", "model.norm=group"]) == 0
    assert seen[-1].channels == (4, 8, 8) and seen[-1].norm == "group" and seen[-1].preset == "tiny"
    assert main(base + ["--set", "model.channels=[4,8,16]"]) == 0 and seen[-1].channels == (4, 8, 16)
    for bad, message in ((["--set", "model.chanels=4"], "unknown model setting 'chanels'"),
                         (["--set", "model.channels"], "is not KEY=VALUE"),
                         (["--set", "model.input_size=33"], "input_size 33")):
        assert main(base + bad) != 0
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1
    # A resumed run keeps the model it was started with.
    (tmp_path / "run").mkdir(exist_ok=True)
    (tmp_path / "run" / "state.json").write_text("{}")
    (tmp_path / "run" / "config.json").write_text(json.dumps({"model": dict(seen[0].to_dict())}))
    assert main(base + ["--resume"]) == 0 and seen[-1].channels == (4, 8, 8)
    assert main(base + ["--resume", "--set", "model.channels=4,8,16"]) != 0
    assert "cannot change the model" in capsys.readouterr().err


def test_a_results_folder_in_use_is_refused(small_scene_dir, tmp_path, capsys):
    from nbp.io import folder_lock

    out = tmp_path / "res"
    out.mkdir()
    args = ["evaluate", "--scenes", str(small_scene_dir), "--policies", "random", "--starts", "1",
            "--out", str(out), "--workers", "1", "--no-progress"] + TINY
    with folder_lock(out, "nbp evaluate"):  # as another process running on it would
        assert main(args) == 2
        assert "another nbp evaluate is using" in capsys.readouterr().err
    assert main(args) == 0


def test_sigterm_stops_a_command_as_ctrl_c_does(tmp_path, monkeypatch, capsys):
    """`kill PID` (or a job scheduler's stop) ends the work through the same path as Ctrl-C: the
    one-line resume message, exit status 143, and the previous SIGTERM handler back afterwards."""
    import os
    import signal
    import time

    import nbp.cli as cli

    def killed_midway(args):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)  # the handler interrupts this
        return 0

    monkeypatch.setattr(cli, "cmd_demo", killed_midway)
    before = signal.getsignal(signal.SIGTERM)
    started = time.monotonic()
    assert main(["demo", "--out", str(tmp_path / "demo")]) == 143
    assert time.monotonic() - started < 4
    assert "interrupted: finished episodes are kept" in capsys.readouterr().err
    assert signal.getsignal(signal.SIGTERM) is before


def test_evaluate_says_when_the_seed_cannot_change_the_starts(small_scene_dir, tmp_path, capsys):
    meta = json.loads((small_scene_dir / "meta.json").read_text())
    meta["start_poses"] = [[1.5, 1.5, 0], [3.0, 1.5, 2]]
    (small_scene_dir / "meta.json").write_text(json.dumps(meta))
    base = ["evaluate", "--scenes", str(small_scene_dir), "--policies", "random", "--workers", "1",
            "--no-progress"] + TINY
    assert main(base + ["--starts", "2", "--seed", "3", "--out", str(tmp_path / "a")]) == 0
    assert "--seed 3 does not change them" in capsys.readouterr().out
    assert main(base + ["--starts", "3", "--seed", "3", "--out", str(tmp_path / "b")]) == 0
    assert "does not change" not in capsys.readouterr().out  # the third start is drawn with the seed


def test_episodes_record_their_code_and_a_mixed_folder_is_warned_about(small_scene_dir, tmp_path):
    from nbp.errors import NbpWarning
    from nbp.provenance import source_sha256, source_tag

    out = tmp_path / "res"
    args = ["evaluate", "--scenes", str(small_scene_dir), "--policies", "random", "--starts", "2",
            "--workers", "1", "--no-progress", "--out", str(out)] + TINY
    assert main(args) == 0
    assert json.loads((out / "config.json").read_text())["nbp"]["source_sha256"] == source_sha256()
    files = sorted((out / "episodes").rglob("*.json"))
    assert [json.loads(f.read_text())["nbp_source"] for f in files] == [source_tag()] * 2
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", NbpWarning)
        assert main(args) == 0  # the same code: nothing to say
    older = json.loads(files[0].read_text())
    older["nbp_source"] = "0123456789abcdef"  # as if made before a `git pull`
    files[0].write_text(json.dumps(older))
    with pytest.warns(NbpWarning, match="1 of the 2 episodes were made by another version"):
        assert main(args) == 0


def test_compare_pairs_the_policies_of_several_folders(small_scene_dir, tmp_path, capsys):
    base = ["evaluate", "--scenes", str(small_scene_dir), "--starts", "2", "--workers", "1",
            "--no-progress"] + TINY
    assert main(base + ["--policies", "random,fbe", "--out", str(tmp_path / "a")]) == 0
    assert main(base + ["--policies", "fbe", "--out", str(tmp_path / "b")]) == 0
    capsys.readouterr()
    out = tmp_path / "both"
    assert main(["compare", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert [p["policy"] for p in summary["policies"]] == ["random", "fbe@a", "fbe@b"]
    paired = {p["policy"]: p for p in summary["paired"]}  # against the first, random: fbe is in both folders
    assert paired["fbe@a"]["pairs"] == 2
    assert paired["fbe@a"]["final_coverage_diff_mean"] == paired["fbe@b"]["final_coverage_diff_mean"]
    assert main(["compare", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "c"),
                 "--reference", "fbe@b"]) == 0
    assert "Paired against fbe@b" in (tmp_path / "c" / "summary.md").read_text()
    again = {p["policy"]: p for p in json.loads((tmp_path / "c" / "summary.json").read_text())["paired"]}
    assert again["fbe@a"]["final_coverage_diff_mean"] == 0.0  # FBE is deterministic: the same episodes
    # what does not compare is refused in one line
    assert main(base + ["--policies", "fbe", "--steps", "5", "--out", str(tmp_path / "short")]) == 0
    assert main(base + ["--policies", "fbe", "--seed", "4", "--out", str(tmp_path / "seed4")]) == 0
    capsys.readouterr()
    for other, message in (("short", "sim.max_steps: 6 -> 5"), ("seed4", "another --seed")):
        assert main(["compare", str(tmp_path / "a"), str(tmp_path / other), "--out", str(tmp_path / "x")]) == 2
        err = capsys.readouterr().err
        assert message in err and "\n" not in err.strip()
    assert main(["compare", str(tmp_path / "a"), "--out", str(tmp_path / "x")]) == 2
    assert main(["compare", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "a")]) == 2
    assert main(["compare", str(tmp_path / "a"), str(tmp_path / "a") + "/", "--out", str(tmp_path / "x")]) == 2
    capsys.readouterr()
    assert main(["compare", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "short")]) == 2
    assert "is a results folder of nbp evaluate" in capsys.readouterr().err  # its tables are not replaced
    assert main(["compare", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(out)]) == 0  # a compare's: fine
    from nbp.errors import NbpWarning

    damaged = sorted((tmp_path / "b" / "episodes").rglob("*.json"))[0]
    record = json.loads(damaged.read_text())
    damaged.write_text(json.dumps({**record, "final_coverage": None}))
    with pytest.warns(NbpWarning, match="1 damaged episode file"):
        assert main(["compare", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(out)]) == 0
    assert main(base + ["--policies", "fbe", "--out", str(tmp_path / "b")]) == 0  # evaluate redoes it
    assert json.loads(damaged.read_text())["final_coverage"] == record["final_coverage"]
