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
