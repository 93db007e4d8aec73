"""Results folders written by earlier versions, before a setting existed, still resume and compare."""

import json
import shutil

from nbp.cli import main

TINY = ["--sim-preset", "tiny", "--steps", "6"]


def _strip_gt_visible(folder):
    config = json.loads((folder / "config.json").read_text())
    config["sim"]["coverage"] = {k: v for k, v in config["sim"]["coverage"].items() if not k.startswith("gt_visible")}
    (folder / "config.json").write_text(json.dumps(config))


def test_a_folder_of_before_gt_visible_compares_with_a_new_one(small_scene_dir, tmp_path, capsys):
    base = ["evaluate", "--scenes", str(small_scene_dir), "--starts", "1", "--workers", "1",
            "--no-progress", "--policies", "fbe"] + TINY
    assert main(base + ["--out", str(tmp_path / "new")]) == 0
    shutil.copytree(tmp_path / "new", tmp_path / "old")
    _strip_gt_visible(tmp_path / "old")  # whole-mesh ground truth, as this generated scene's "auto"
    assert main(["compare", str(tmp_path / "old"), str(tmp_path / "new"), "--out", str(tmp_path / "both")]) == 0
    assert main(base + ["--out", str(tmp_path / "on"), "--set", "coverage.gt_visible=on"]) == 0
    capsys.readouterr()
    assert main(["compare", str(tmp_path / "old"), str(tmp_path / "on"), "--out", str(tmp_path / "no")]) == 2
    assert 'sim.coverage.gt_visible: "off" -> "on"' in capsys.readouterr().err
