"""scripts/ship_checkpoint.py: a shipped checkpoint's config names its scenes relative to the repository."""

import importlib.util
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _ship_module():
    spec = importlib.util.spec_from_file_location("ship_checkpoint", ROOT / "scripts" / "ship_checkpoint.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_repo_relative_strips_the_root_only(tmp_path):
    ship = _ship_module()
    config = {"scenes": [f"{tmp_path}/data/a", "/elsewhere/b"], "train": {"init_checkpoint": f"{tmp_path}/x.pt",
                                                                          "lr": 0.5, "select_scenes": None},
              "name": str(tmp_path) + "-other/c"}
    assert ship.repo_relative(config, tmp_path) == {
        "scenes": ["data/a", "/elsewhere/b"], "train": {"init_checkpoint": "x.pt", "lr": 0.5, "select_scenes": None},
        "name": str(tmp_path) + "-other/c"}


def _strings(value):
    if isinstance(value, dict):
        for v in value.values():
            yield from _strings(v)
    elif isinstance(value, list):
        for v in value:
            yield from _strings(v)
    elif isinstance(value, str):
        yield value


def test_shipped_configs_name_no_absolute_path():
    configs = sorted((ROOT / "src" / "nbp" / "checkpoints").glob("*.config.json"))
    assert configs
    for path in configs:
        absolute = [s for s in _strings(json.loads(path.read_text())) if s.startswith("/")]
        assert not absolute, f"{path.name}: {absolute[:3]}"


def _fake_run(folder: Path, timing: dict, select_seconds: list, init: str | None, init_record: dict | None = None):
    import torch

    folder.mkdir()
    (folder / "state.json").write_text(json.dumps({"timing": timing, **({"init": init_record} if init_record else {})}))
    lines = ["iteration,select_seconds"] + [f"{i + 1},{s}" for i, s in enumerate(select_seconds)]
    (folder / "log.csv").write_text("\n".join(lines) + "\n")
    (folder / "config.json").write_text(json.dumps({"train": {"init_checkpoint": init}}))
    for i in range(len(select_seconds)):
        torch.save({"meta": {}}, folder / f"model_iter{i + 1}.pt")


def test_compute_follows_an_init_that_is_another_runs_iteration(tmp_path):
    import torch

    ship = _ship_module()
    torch.save({"meta": {"wall_hours": 2.0, "selection": "shipped"}}, tmp_path / "shipped.pt")
    _fake_run(tmp_path / "a", {"collect_1": 1800, "train_1": 1800, "collect_2": 3600, "train_2": 3600}, [0, 0],
              str(tmp_path / "shipped.pt"))
    _fake_run(tmp_path / "b", {"collect_1": 3600, "train_1": 0, "collect_2": 7200}, [1800, 0],
              str(tmp_path / "a" / "model_iter1.pt"))
    hours, before = ship.run_wall_hours(tmp_path / "b", 1)
    # b's iteration 1 (1 h + 0.5 h of selection) + a's iteration 1 only (1 h) + the shipped weights a began from (2 h)
    assert hours == 4.5
    assert before["init_checkpoint"] == "a/model_iter1.pt" and before["init_wall_hours"] == 3.0
    assert before["init_selection"] == "iteration 1 of run a; that run started from shipped.pt"
    hours, before = ship.run_wall_hours(tmp_path / "a", 2)
    assert hours == 5.0 and before["init_checkpoint"] == "shipped.pt"


def test_a_replaced_threshold_keeps_the_calibrated_one():
    ship = _ship_module()
    meta = {"obstacle_threshold": 0.6, "obstacle_threshold_source": "best IoU on the run's validation samples"}
    ship.set_obstacle_threshold(meta, 0.85, "chosen on val14")
    ship.set_obstacle_threshold(meta, 0.9, "chosen again")
    assert meta == {"obstacle_threshold": 0.9, "obstacle_threshold_source": "chosen again",
                    "calibrated_obstacle_threshold": 0.6}


def test_compute_of_a_run_whose_init_file_it_overwrote(tmp_path):
    import torch

    ship = _ship_module()
    # run a started from shipped.pt (2 h, recorded when it began), then its iteration 1 was shipped under that name
    torch.save({"meta": {"wall_hours": 3.0, "selection": "a's iteration 1"}}, tmp_path / "shipped.pt")
    _fake_run(tmp_path / "a", {"collect_1": 1800, "train_1": 1800, "collect_2": 3600}, [0, 0],
              str(tmp_path / "shipped.pt"),
              {"checkpoint": "shipped.pt", "wall_hours": 2.0, "selection": "the first one"})
    hours, before = ship.run_wall_hours(tmp_path / "a", 2)
    assert hours == 4.0 and before["init_wall_hours"] == 2.0 and before["init_selection"] == "the first one"
