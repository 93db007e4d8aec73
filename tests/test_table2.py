"""nbp reproduce table2 end to end on tiny scenes, and the per-level checkpoint lookup."""

import json
import shutil

import numpy as np
import pytest

from nbp.cli import main
from nbp.eval.table2 import PAPER, reproduce, write_docs
from nbp.model import checkpoint as ckpt_module
from nbp.model.checkpoint import shipped_checkpoint
from nbp.scenes.builtin import rooms_mesh


def _dataset(root):
    """Two levels of one tiny map each (the built-in small scene), in the layout of a generated dataset."""
    mesh, meta = rooms_mesh("small")
    for level in ("simple", "normal"):
        d = root / level / "test" / f"{level}_000000"
        d.mkdir(parents=True)
        mesh.export(d / "mesh.obj")
        (d / "meta.json").write_text(json.dumps({**meta, "level": level}))
    return root


@pytest.mark.slow
def test_reproduce_two_levels_then_resume(tmp_path, capsys):
    data, out = _dataset(tmp_path / "data"), tmp_path / "table"
    args = dict(levels=("simple", "normal"), policies=("random", "fbe"), trajectories=1, workers=1, progress=False,
                preset="tiny", steps=4)
    reproduce(out, data, **args)
    commands = [line for line in capsys.readouterr().out.splitlines() if line.startswith("== ")]
    assert len(commands) == 2 and all(" --starts 1 " in c and " --sim-preset tiny" in c for c in commands), commands
    md = (out / "table2.md").read_text()
    assert "## simple, test split" in md and "## normal, test split" in md
    rows = json.loads((out / "table2.json").read_text())["rows"]
    assert {(r["level"], r["policy"]) for r in rows} == {(lv, p) for lv in ("simple", "normal") for p in ("random", "fbe")}
    fbe = next(r for r in rows if r["level"] == "normal" and r["policy"] == "fbe")
    assert fbe["paper_final"] == PAPER["fbe"]["normal"]["test"][0] and fbe["ratio_to_fbe"] == pytest.approx(1.0)
    assert all(0.0 <= r["final_mean"] <= 1.0 for r in rows)
    doc = write_docs(out, tmp_path / "docs" / "results.md", ("simple", "normal"), "How the runs were made.")
    text = doc.read_text()
    assert text.startswith("# Results") and "How the runs were made." in text and "## normal, test split" in text
    assert "![simple test](figures/table2-simple-test.png)" in text
    assert (tmp_path / "docs" / "figures" / "table2-normal-test.png").is_file()
    # killed after part of the work: the finished episodes stay, only the missing one runs again
    episodes = sorted((out / "normal-test" / "episodes").rglob("*.json"))
    kept = {p: p.stat().st_mtime_ns for p in episodes[1:]}
    episodes[0].unlink()
    (out / "table2.md").unlink()
    reproduce(out, data, **args)
    assert episodes[0].exists() and all(p.stat().st_mtime_ns == t for p, t in kept.items())
    assert (out / "table2.md").read_text() == md
    # one level run again: the table keeps the other level's rows
    reproduce(out, data, **{**args, "levels": ("normal",)})
    assert (out / "table2.md").read_text() == md


def test_reproduce_refuses_a_level_without_a_model(tmp_path, monkeypatch):
    monkeypatch.setattr(ckpt_module, "CHECKPOINTS", tmp_path)
    assert main(["reproduce", "table2", "--out", str(tmp_path / "o"), "--data", str(tmp_path / "d"),
                 "--levels", "hard", "--policies", "nbp"]) == 2
    assert main(["reproduce", "table2", "--out", str(tmp_path / "o"), "--levels", "nightmare"]) == 2


def test_shipped_checkpoint_per_level(tmp_path, monkeypatch):
    assert shipped_checkpoint("simple").is_file()
    monkeypatch.setattr(ckpt_module, "CHECKPOINTS", tmp_path)
    shutil.copy(ckpt_module.Path(__file__).parents[1] / "src/nbp/checkpoints/nbp_cpu_simple.pt",
                tmp_path / "nbp_cpu_simple.pt")
    assert shipped_checkpoint("hard", fallback=False) is None
    assert shipped_checkpoint("hard") == tmp_path / "nbp_cpu_simple.pt"
    (tmp_path / "nbp_cpu_hard.pt").write_bytes((tmp_path / "nbp_cpu_simple.pt").read_bytes())
    assert shipped_checkpoint("hard") == tmp_path / "nbp_cpu_hard.pt"
    assert shipped_checkpoint("insane") == tmp_path / "nbp_cpu_hard.pt"  # the nearest easier level's
    assert shipped_checkpoint("insane", fallback=False) is None
    assert shipped_checkpoint(None) == tmp_path / "nbp_cpu_simple.pt"


def test_every_shipped_checkpoint_is_complete():
    """Each shipped model: at most 20 MB, loads with weights_only, says what it cost and how it was
    chosen, plans with a threshold that is a probability, and has its config, log and curve beside it."""
    import torch

    shipped = sorted(ckpt_module.CHECKPOINTS.glob("*.pt"))
    assert {p.stem for p in shipped} >= {"nbp_cpu_simple", "nbp_cpu_normal", "nbp_cpu_hard"}
    for path in shipped:
        assert path.stat().st_size <= 20 * 2**20, path.name
        meta = torch.load(path, map_location="cpu", weights_only=True)["meta"]
        assert meta["cpu_hours"] > 0 and meta["selection"], path.name
        assert 0.0 <= meta.get("obstacle_threshold", 0.5) <= 1.0, path.name
        for suffix in (".config.json", ".log.csv", ".training.png"):
            assert path.with_suffix(suffix).is_file(), path.name + suffix


def test_every_shipped_checkpoints_run_config_reads_back():
    """A shipped model's run config (beside it and in its meta) is one this code reads: its run can be
    resumed and the model used as ``--init``, also when it was trained with a setting removed since."""
    import torch

    from nbp.model.config import ModelConfig, TrainConfig

    for path in sorted(ckpt_module.CHECKPOINTS.glob("*.pt")):
        saved = json.loads(path.with_suffix(".config.json").read_text())
        TrainConfig.from_dict(saved["train"])
        ModelConfig.from_dict(saved["model"])
        TrainConfig.from_dict(torch.load(path, map_location="cpu", weights_only=True)["meta"]["config"])


def test_the_baselines_shipped_simple_checkpoints_fit_their_policies(recwarn):
    """``scone`` and ``macarons`` load their own family's shipped Simple model, of the head and labels
    their rule needs (no warning of another model's labels)."""
    from nbp.policies.registry import make_policy

    scone, macarons = make_policy("scone"), make_policy("macarons")
    assert scone.model.cfg.surface_slices > 0
    assert macarons.model.cfg.surface_slices == 0 and macarons.model.cfg.value_channels == macarons.model.cfg.n_headings
    assert not [w for w in recwarn if "expects a model" in str(w.message)]


def test_evaluate_picks_the_scene_levels_checkpoint(tmp_path, monkeypatch):
    data = _dataset(tmp_path / "data")
    monkeypatch.setattr(ckpt_module, "CHECKPOINTS", tmp_path / "ck")
    (tmp_path / "ck").mkdir()
    shutil.copy(ckpt_module.Path(__file__).parents[1] / "src/nbp/checkpoints/nbp_cpu_simple.pt",
                tmp_path / "ck" / "nbp_cpu_normal.pt")
    out = tmp_path / "ev"
    assert main(["evaluate", "--scenes", str(data / "normal"), "--policies", "nbp", "--starts", "1",
                 "--sim-preset", "tiny", "--steps", "2", "--workers", "1", "--no-progress", "--out", str(out)]) == 0
    assert json.loads((out / "config.json").read_text())["checkpoint"] == str(tmp_path / "ck" / "nbp_cpu_normal.pt")


@pytest.mark.slow
def test_shipped_simple_checkpoint_beats_random_on_a_fixed_scene():
    from nbp.config import sim_preset
    from nbp.eval.episode import run_episode
    from nbp.policies.registry import make_policy
    from nbp.scenes.scene import build_scene
    from nbp.sim.env import ExplorationEnv

    sim = sim_preset("aimdoom").replace(max_steps=30, camera=sim_preset("tiny").camera)
    mesh, meta = rooms_mesh("demo")
    scene = build_scene(mesh, sim.agent, sim.coverage, meta=meta, name="demo")
    # the policy chosen for the shipped model: its value map's heading channels carry no information
    # (docs/nbp.md), so its paths look uniformly around; `nbp` itself is about random here
    cov = {}
    for name in ("random", "nbp-rate-random-headings"):
        runs = [run_episode(ExplorationEnv(scene, sim), make_policy(name), start, seed=k).final_coverage
                for k, start in enumerate(scene.start_poses(2, 0))]
        cov[name] = float(np.mean(runs))
    assert cov["nbp-rate-random-headings"] > cov["random"] + 0.1


def _fake_level(out, level, final):
    summary = {"step_budget": 4, "paired": [], "policies": [
        {"policy": "fbe", "episodes": 1, "scenes": 1, "final_coverage_mean": final, "final_coverage_std": None,
         "auc_mean": final / 2, "auc_std": None}]}
    (out / f"{level}-test").mkdir(parents=True)
    (out / f"{level}-test" / "summary.json").write_text(json.dumps(summary))


def test_docs_keep_the_levels_the_folder_lacks(tmp_path):
    """A results page grows one level at a time: a level the folder has no results of keeps its
    section of the page (marked as kept), a level the folder has is written from it."""
    first, second, doc = tmp_path / "a", tmp_path / "b", tmp_path / "docs" / "results.md"
    _fake_level(first, "simple", 0.61)
    _fake_level(first, "hard", 0.31)
    write_docs(first, doc, ("simple", "hard"))
    _fake_level(second, "normal", 0.52)
    _fake_level(second, "hard", 0.33)
    for _ in range(2):  # written twice: the kept note is not repeated
        text = write_docs(second, doc, ("normal", "hard"), "Preamble.").read_text()
        heads = [line for line in text.splitlines() if line.startswith("## ")]
        assert [h.split(",")[0] for h in heads] == ["## simple", "## normal", "## hard"], heads
        simple, normal, hard = text.split("\n## ")[1:]
        assert "0.610" in simple and text.count("Kept from the earlier version") == 1 and "Kept" in simple
        assert "0.520" in normal and "Kept" not in normal
        assert "0.330" in hard and "0.310" not in hard and "Kept" not in hard
        assert text.startswith("# Results\n\nPreamble.") and text.count("Ours: mean") == 1
