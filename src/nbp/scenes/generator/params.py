"""Level presets (``levels.json``) and parameter overrides."""

from __future__ import annotations

import json
import math
from functools import lru_cache
from pathlib import Path

from nbp.errors import NbpError

LEVELS = ("simple", "normal", "hard", "insane")
_CONFIG = Path(__file__).with_name("levels.json")


@lru_cache(maxsize=1)
def _config() -> dict:
    return json.loads(_CONFIG.read_text())


def param_specs() -> dict:
    """Name -> {default, min, max, type, doc}, in file order."""
    return _config()["params"]


def level_params(level: str, overrides: dict | None = None) -> dict:
    """The full, validated parameter dict of ``level`` with ``overrides`` applied (sorted by name)."""
    cfg = _config()
    if level not in cfg["levels"]:
        raise NbpError(f"unknown level {level!r} (choose from {', '.join(LEVELS)})")
    specs = cfg["params"]
    params = {k: v["default"] for k, v in specs.items()}
    params.update(cfg["levels"][level])
    for key, value in (overrides or {}).items():
        if key not in specs:
            raise NbpError(f"unknown generator parameter {key!r} (see levels.json or `nbp dataset generate --help`)")
        params[key] = value
    return {k: _check(k, params[k], specs[k]) for k in sorted(params)}


def _check(key: str, value, spec: dict):
    kind = spec["type"]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise NbpError(f"generator parameter {key} must be a finite number, got {value!r}")
    if kind == "int":
        if float(value) != int(value):
            raise NbpError(f"generator parameter {key} must be an integer, got {value!r}")
        value = int(value)
    else:
        value = float(value)
    if not spec["min"] <= value <= spec["max"]:
        raise NbpError(f"generator parameter {key}={value} is out of range [{spec['min']}, {spec['max']}]")
    return value


def parse_param_overrides(items: list[str] | None) -> dict:
    """``["key=value", ...]`` -> dict with numeric values."""
    out: dict = {}
    for item in items or []:
        if "=" not in item:
            raise NbpError(f"--param {item!r} is not of the form key=value")
        key, raw = (s.strip() for s in item.split("=", 1))
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            raise NbpError(f"--param {key}: {raw!r} is not a number") from None
        if key not in param_specs():
            raise NbpError(f"unknown generator parameter {key!r} (see `nbp dataset generate --help`)")
        out[key] = value
    return out
