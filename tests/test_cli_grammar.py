"""One grammar for the command line's settings (issue 28, point 6): --sim-preset / --model-preset,
scoped --set, --starts, the old spellings as warning aliases, `nbp config keys`; dataset stats and
show on meshes of one's own; the line when a policy has nothing left to explore."""

import json
import shutil
import subprocess
import sys
import warnings

import pytest

from nbp.cli import _sim_options, build_parser, main
from nbp.errors import NbpWarning


def _parse(argv, deprecated=None):
    """``argv`` parsed; with ``deprecated``, the warning it must give, else none at all."""
    if deprecated:
        with pytest.warns(NbpWarning, match=deprecated):
            return build_parser().parse_args(argv)
    with warnings.catch_warnings():
        warnings.simplefilter("error", NbpWarning)
        return build_parser().parse_args(argv)


def test_explore_and_evaluate_aliases_warn_and_give_the_same_config():
    base = ["explore", "--scene", "s", "--out", "o"]
    new = _parse(base + ["--sim-preset", "tiny", "--set", "sim.coverage.epsilon=0.1", "--set", "max_steps=7"])
    old = _parse(base + ["--preset", "tiny", "--set", "coverage.epsilon=0.1", "--set", "sim.max_steps=7"],
                 r"--preset is deprecated: use --sim-preset")
    cfg = _sim_options(new, "nbp explore").config()
    assert cfg == _sim_options(old, "nbp explore").config()
    assert cfg.name == "tiny" and cfg.coverage.epsilon == 0.1 and cfg.max_steps == 7
    base = ["evaluate", "--scenes", "s", "--out", "o"]
    assert _parse(base + ["--starts", "3"]).starts == 3
    assert _parse(base + ["--trajectories", "3"], r"--trajectories is deprecated: use --starts").starts == 3
    assert _parse(base).starts == 5


def test_reproduce_table2_aliases(tmp_path, monkeypatch):
    import nbp.eval.table2 as table2

    seen = []

    def fake(out, data, levels, policies, starts, seen_, seen_starts, workers, checkpoints, **kw):
        seen.append((starts, seen_starts, kw["preset"], list(kw["sets"])))
        (tmp_path / "table2.md").write_text("table")
        return tmp_path

    monkeypatch.setattr(table2, "reproduce", fake)
    base = ["reproduce", "table2", "--out", str(tmp_path), "--levels", "simple", "--policies", "fbe"]
    assert main(base + ["--starts", "2", "--seen-starts", "3", "--sim-preset", "tiny", "--set", "sim.max_steps=4"]) == 0
    with pytest.warns(NbpWarning, match="--seen-trajectories is deprecated: use --seen-starts"):
        assert main(base + ["--trajectories", "2", "--seen-trajectories", "3", "--preset", "tiny",
                            "--set", "max_steps=4"]) == 0
    assert seen[0] == seen[1] == (2, 3, "tiny", ["max_steps=4"])


def test_train_aliases_warn_and_give_the_same_configs(small_scene_dir, tmp_path, monkeypatch, capsys):
    import nbp.train.loop as loop

    shutil.copytree(small_scene_dir, tmp_path / "ds" / "simple" / "train" / "small")
    seen = []
    monkeypatch.setattr(loop, "train", lambda scenes, out, mcfg, tcfg, sim, **kw: seen.append((mcfg, tcfg, sim)) or
                        {"iteration": 1, "best_val": None})
    base = ["train", "--scenes", str(tmp_path / "ds"), "--sim-preset", "tiny"]
    new = ["--model-preset", "tiny", "--set", "train.lr=0.01", "--set", "model.norm=group", "--select-starts", "2"]
    old = ["--preset", "tiny", "--train-set", "lr=0.01", "--model-set", "norm=group", "--select-trajectories", "2"]
    with warnings.catch_warnings():
        warnings.simplefilter("error", NbpWarning)
        assert main(base + new + ["--out", str(tmp_path / "a")]) == 0
    with pytest.warns(NbpWarning) as caught:
        assert main(base + old + ["--out", str(tmp_path / "b")]) == 0
    messages = {str(w.message) for w in caught}
    assert {"--preset is deprecated: use --model-preset", "--train-set is deprecated: use --set train.KEY=VALUE",
            "--model-set is deprecated: use --set model.KEY=VALUE",
            "--select-trajectories is deprecated: use --select-starts"} <= messages
    assert seen[0] == seen[1]
    mcfg, tcfg, sim = seen[0]
    assert mcfg.preset == "tiny" and mcfg.norm == "group" and tcfg.lr == 0.01 and tcfg.select_trajectories == 2
    assert sim.name == "tiny"
    # scopes a command does not take, and keys without =, are one line each
    for argv, message in ((base + ["--set", "lr=0.01"], "did you mean train.lr?"),
                          (base + ["--set", "sim.camera.width=64"], "nbp train takes train.KEY=VALUE and model.KEY"),
                          (base + ["--set", "train.lr"], "is not KEY=VALUE"),
                          (base + ["--set", "train.lrr=1"], "unknown training setting 'lrr'"),
                          (base + ["--set", "model.norm=3"], "--set model.norm must be a string")):
        assert main(argv + ["--out", str(tmp_path / "c")]) == 2, argv
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and message in err and "\n" not in err, err


def test_a_scope_explore_does_not_take_is_one_line(small_scene_dir, tmp_path, capsys):
    assert main(["explore", "--scene", str(small_scene_dir), "--out", str(tmp_path / "x"), "--sim-preset", "tiny",
                 "--set", "train.lr=0.1"]) == 2
    err = capsys.readouterr().err.strip()
    assert "nbp explore takes sim.KEY=VALUE only" in err and "\n" not in err
    assert not (tmp_path / "x").exists()


def test_the_deprecation_is_one_warning_line_from_the_console_script(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "nbp.cli", "explore", "--scene", str(tmp_path / "missing.obj"),
                           "--out", str(tmp_path / "o"), "--preset", "tiny"], capture_output=True, text=True)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.splitlines()[0] == "warning: --preset is deprecated: use --sim-preset"
    assert proc.stderr.splitlines()[1].startswith("error: ")


def test_config_keys_lists_every_key_with_its_default(capsys):
    assert main(["config", "keys"]) == 0
    out = capsys.readouterr().out
    rows = {line.split()[0]: line.split()[1] for line in out.splitlines() if line.startswith("  ")}
    assert rows["sim.coverage.epsilon"] == "0.5"
    assert rows["train.heading_contrast"] == "0.0" and rows["model.channels"].startswith("[8,")
    line = next(l for l in out.splitlines() if l.split()[:1] == ["sim.agent.move_step"])
    assert "lattice spacing" in line  # the field's comment
    # every listed key is one that --set takes, with the value shown
    from nbp.config import parse_overrides, sim_preset
    from nbp.model.config import preset
    from nbp.train.cli import _parse_settings

    sim = sim_preset("aimdoom")
    mcfg, tcfg = preset("cpu")
    for key, value in rows.items():
        scope, name = key.split(".", 1)
        if scope == "sim":
            assert parse_overrides(sim, [f"{name}={value}"]) == sim, key
        else:
            cfg = tcfg if scope == "train" else mcfg
            assert getattr(cfg, name) == _parse_settings(cfg, [f"{name}={value}"], scope)[name], key
    leaves = [k for k, v in sim.to_dict().items() if not isinstance(v, dict)]
    leaves += [f"{k}.{s}" for k, v in sim.to_dict().items() if isinstance(v, dict) for s in v]
    assert {f"sim.{k}" for k in leaves} <= set(rows)
    # another preset's values; one scope
    assert main(["config", "keys", "--sim-preset", "mp3d", "--scope", "sim"]) == 0
    out = capsys.readouterr().out
    assert "simulator preset mp3d" in out and "train." not in out
    assert next(l for l in out.splitlines() if "sim.coverage.epsilon" in l).split()[1] == "0.05"
    assert main(["config", "keys", "--model-preset", "nope"]) == 2
    assert "unknown model preset 'nope'" in capsys.readouterr().err


def test_set_help_lists_the_keys_of_the_command(capsys):
    with pytest.raises(SystemExit) as e:
        main(["evaluate", "--set", "help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "sim.coverage.epsilon" in out and "train." not in out
    with pytest.raises(SystemExit):
        main(["train", "--set", "help"])
    out = capsys.readouterr().out
    assert "train.heading_contrast" in out and "model.channels" in out and "sim." not in out


def test_dataset_stats_on_a_folder_of_meshes_and_show_with_up(tmp_path, capsys):
    from nbp.scenes.builtin import rooms_mesh

    mesh, _ = rooms_mesh("small")
    folder = tmp_path / "meshes"
    folder.mkdir()
    mesh.export(folder / "room.obj")
    assert main(["dataset", "stats", str(folder), "--json", str(tmp_path / "s.json")]) == 0
    assert "| - | all | 1 |" in capsys.readouterr().out
    (row,) = json.loads((tmp_path / "s.json").read_text())["maps"]
    assert row["map"] == "room" and row["floor_space"] > 50 and row["triangles"] == len(mesh.faces)
    scan = mesh.copy()
    scan.vertices = scan.vertices[:, [0, 2, 1]] * [100.0, -100.0, 100.0]  # Z up, centimetres
    scan.export(tmp_path / "scan.ply")
    assert main(["dataset", "stats", str(tmp_path / "scan.ply"), "--up", "z", "--scale", "0.01",
                 "--json", str(tmp_path / "z.json")]) == 0
    (zrow,) = json.loads((tmp_path / "z.json").read_text())["maps"]
    assert zrow["floor_space"] == pytest.approx(row["floor_space"], rel=0.05)
    assert main(["dataset", "show", str(tmp_path / "scan.ply"), "--up", "z", "--scale", "0.01",
                 "--out", str(tmp_path / "scan.png")]) == 0
    assert (tmp_path / "scan.png").read_bytes().startswith(b"\x89PNG")


@pytest.mark.slow
def test_a_policy_with_nothing_left_to_explore_says_so(small_scene_dir, tmp_path, capsys):
    tiny = ["--sim-preset", "tiny", "--steps", "60", "--no-progress"]
    res = tmp_path / "res"
    assert main(["evaluate", "--scenes", str(small_scene_dir), "--policies", "fbe", "--starts", "1", "--workers", "1",
                 "--out", str(res)] + tiny) == 0
    assert "nothing left" not in capsys.readouterr().out  # evaluate records it, per episode
    (episode,) = [json.loads(f.read_text()) for f in (res / "episodes").rglob("*.json")]
    still = episode["policy_stats"]["standing_still_steps"]
    assert 0 < still < 60
    poses = episode["trajectory"]
    assert all(p == poses[60 - still] for p in poses[60 - still:])  # it did stand still from there on
    summary = json.loads((res / "summary.json").read_text())
    assert summary["policies"][0]["policy_stats_mean"]["standing_still_steps"] == still
    # explore replays that episode and says when it stopped
    assert main(["explore", "--scene", str(small_scene_dir), "--policy", "fbe", "--out", str(tmp_path / "x")]
                + tiny) == 0
    assert (f"fbe: nothing left to explore at step {60 - still} of 60; standing still"
            in capsys.readouterr().out)
