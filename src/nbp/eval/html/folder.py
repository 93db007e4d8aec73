"""A results folder as the HTML report reads it: its config, its finished episodes, and its tables
(from summary.json, or computed from the episodes when that file is missing or damaged)."""

from __future__ import annotations

import json
import os
from pathlib import Path

from nbp.errors import NbpError


class ResultsFolder:
    """What the page shows of one results folder (read by :func:`read_folder`)."""

    def __init__(self, path: Path, config: dict, episodes: list[dict], summary: dict, damaged: int):
        self.path = path
        self.config = config
        self.episodes = episodes  # finished episodes with their curves and poses ([] for a compare folder)
        self.summary = summary  # as summary.json: epsilon, step_budget, policies, paired, per_scene
        self.damaged = damaged  # episode files left out (unreadable or not an episode)

    @property
    def policies(self) -> list[str]:
        return [r["policy"] for r in self.summary["policies"]]


def read_folder(path: Path) -> ResultsFolder:
    """Read a results folder of ``nbp evaluate`` or ``nbp compare``; a one-line ``NbpError`` when it
    is none (missing, a file, no config.json, no finished episode) or cannot be read."""
    from nbp.eval.benchmark import read_episodes
    from nbp.io import read_json_object

    if not path.exists():
        raise NbpError(f"{path}: no such folder")
    if not path.is_dir():
        raise NbpError(f"{path} is a file, not a results folder of nbp evaluate")
    if not os.access(path, os.R_OK | os.X_OK):
        raise NbpError(f"cannot read {path}: permission denied")
    config = read_json_object(path / "config.json", "is it a results folder of nbp evaluate?")
    if not isinstance(config.get("sim"), dict) or not isinstance(config["sim"].get("max_steps"), int):
        raise NbpError(f"{path / 'config.json'} holds no simulator settings: is it a results folder of nbp evaluate?")
    episodes, damaged = read_episodes(path)
    summary = _summary(path, config, episodes)
    if not summary["policies"]:
        raise NbpError(f"{path} holds no finished episode")
    return ResultsFolder(path, config, episodes, summary, damaged)


def _summary(path: Path, config: dict, episodes: list[dict]) -> dict:
    """The folder's summary.json when it is readable and whole (it holds the run's choice of
    reference and its oracle marks); else the same tables computed from its episode files (a run
    stopped before it wrote them, a damaged file)."""
    from nbp.eval.report import default_reference, paired_differences, summarize
    from nbp.policies.registry import is_oracle

    epsilon = (config["sim"].get("coverage") or {}).get("epsilon")
    try:
        summary = json.loads((path / "summary.json").read_text())
    except (OSError, ValueError):
        summary = None
    if isinstance(summary, dict):
        summary.setdefault("epsilon", epsilon)
        summary.setdefault("step_budget", config["sim"]["max_steps"])
        summary.setdefault("paired", [])
        summary.setdefault("per_scene", {})
        if _renders(summary):
            return summary
    listed = [p for p in config.get("policies") or [] if isinstance(p, str)]
    policies = list(dict.fromkeys(listed + [r["policy"] for r in episodes]))
    oracles = [p for p in policies if is_oracle(p)]
    reference = default_reference(policies)
    return {"epsilon": epsilon, "step_budget": config["sim"]["max_steps"],
            "policies": summarize(episodes, policies, oracles),
            "paired": paired_differences(episodes, policies, reference, oracles) if reference else [],
            "per_scene": {s: summarize([r for r in episodes if r["scene"] == s], policies, oracles)
                          for s in sorted({r["scene"] for r in episodes})}}


def _renders(summary: dict) -> bool:
    """Whether the tables of ``summary`` (as summary.json) can be written: a file edited by hand or
    cut short is no summary (the tables are computed from the episodes instead)."""
    from nbp.eval.report import markdown_table, paired_markdown

    try:
        if not summary["policies"] or not all(isinstance(r["policy"], str) for r in summary["policies"]):
            return False
        markdown_table(summary["policies"], float(summary["epsilon"]), int(summary["step_budget"]))
        paired_markdown(summary["paired"])
        for rows in summary["per_scene"].values():
            markdown_table(rows, float(summary["epsilon"]), int(summary["step_budget"]))
    except (KeyError, TypeError, ValueError, AttributeError, IndexError):
        return False
    return True
