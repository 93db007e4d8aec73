"""Tables over several results folders: policies of different runs paired on the same starts.

One results folder refuses a changed checkpoint or option (its tables would mix runs), so two
checkpoints, two option values or two versions of a policy are evaluated into two folders;
:func:`merge_folders` puts their episodes side by side, checked to be comparable (the same
simulator settings, the same start pose for every episode they pair), and :func:`run_compare`
(``nbp compare``) writes the usual tables (:func:`nbp.eval.report.write_reports`) for them.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

from nbp.errors import NbpError, NbpWarning
from nbp.eval.benchmark import config_as_run_on, folder_scene_metas, read_episodes
from nbp.io import read_json_object, setting_changes


def _episodes(folder: Path) -> list[dict]:
    """The finished episodes of a results folder; a damaged file is left out, with a warning (a
    later ``nbp evaluate`` on the folder runs it again)."""
    rows, damaged = read_episodes(folder)
    if damaged:
        warnings.warn(f"{folder}: {damaged} damaged episode file(s) left out (nbp evaluate on the folder runs them "
                      "again)", NbpWarning, stacklevel=2)
    return rows


def _labels(folders: list[Path], policies: list[list[str]]) -> list[dict[str, str]]:
    """Per folder, policy -> its name in the merged tables: the name itself when only one folder
    has it, else ``name@folder`` (the folder's name, or its position when two have the same name)."""
    count: dict[str, int] = {}
    for names in policies:
        for n in set(names):
            count[n] = count.get(n, 0) + 1
    tags = [f.resolve().name for f in folders]
    if len(set(tags)) < len(tags):
        tags = [f"{t}{i + 1}" for i, t in enumerate(tags)]
    return [{n: (n if count[n] == 1 else f"{n}@{tag}") for n in names} for names, tag in zip(policies, tags)]


def merge_folders(folders: list[str | Path]) -> tuple[list[dict], list[str], dict, list[str]]:
    """The finished episodes of ``folders`` (results folders of ``nbp evaluate``) with their
    policies renamed by :func:`_labels`; returns ``(results, policy labels in order, sim settings,
    the labels of oracle policies)``.

    ``NbpError`` when they cannot be compared: other simulator settings (named), or an episode of
    one folder starting elsewhere than the episode of the same scene and start index of another
    (another ``--seed``). Scenes are matched by their name in the folders (their path below
    ``--scenes``), or, when no name is shared, by the scene's own folder name."""
    folders = [Path(f) for f in folders]
    if len(folders) < 2:
        raise NbpError("compare needs two results folders or more")
    resolved = [f.resolve() for f in folders]
    if len(set(resolved)) < len(resolved):
        raise NbpError("a results folder is given twice")
    configs = [read_json_object(f / "config.json", "is it a results folder of nbp evaluate?") for f in folders]
    for f, c in zip(folders, configs):
        if not isinstance(c.get("sim"), dict):
            raise NbpError(f"{f / 'config.json'} holds no simulator settings: is it a results folder of nbp evaluate?")
    sims = [config_as_run_on(c, folder_scene_metas(c))["sim"] for c in configs]
    for f, c, sim in zip(folders[1:], configs[1:], sims[1:]):
        changes = setting_changes("sim", sims[0], sim) if sim != sims[0] else []
        changes += [change for key in ("up", "scale") if c.get(key) != configs[0].get(key)
                    for change in setting_changes(key, configs[0].get(key), c.get(key))]
        if changes:
            raise NbpError(f"{f} ran other settings than {folders[0]} ({'; '.join(changes[:4])}): its episodes do not "
                           "compare")
    episodes = [_episodes(f) for f in folders]
    for f, rows in zip(folders, episodes):
        if not rows:
            raise NbpError(f"{f} holds no finished episode")
    keys = [{r["scene"] for r in rows} for rows in episodes]
    if not set.intersection(*keys):  # other --scenes roots: match by the scene's own folder name
        for f, scenes in zip(folders, keys):
            names: dict[str, str] = {}
            for key in sorted(scenes):
                other = names.setdefault(key.split("__")[-1], key)
                if other != key:
                    raise NbpError(f"the folders share no scene key, and {f} holds two scenes named "
                                   f"{key.split('__')[-1]} ({other}, {key}): they cannot be matched by name")
        for rows in episodes:
            for r in rows:
                r["scene"] = r["scene"].split("__")[-1]
    policies = []  # per folder, in the order of its own tables
    for c, rows in zip(configs, episodes):
        present = list(dict.fromkeys(r["policy"] for r in rows))
        listed = [p for p in c.get("policies") or [] if p in present]
        policies.append(list(dict.fromkeys(listed + present)))
    labels = _labels(folders, policies)
    starts: dict[tuple, tuple] = {}
    merged = []
    for f, rows, names in zip(folders, episodes, labels):
        for r in rows:
            key = (r["scene"], r["trajectory_index"])
            start = tuple((r.get("start") or {}).get(k) for k in ("x", "z", "heading"))
            first = starts.setdefault(key, (start, f))
            if first[0] != start:
                raise NbpError(f"{r['scene']} start {r['trajectory_index']} begins at {first[0]} in {first[1]} and at "
                               f"{start} in {f} (another --seed?): their episodes do not pair")
            merged.append({**r, "policy": names[r["policy"]]})
    order = [names[p] for names, ps in zip(labels, policies) for p in ps]
    oracles = [names[p] for f, names, ps in zip(folders, labels, policies) for p in _oracles(f, ps)]
    versions = {r.get("nbp_source") or "unrecorded" for r in merged}
    if len(versions) > 1:
        warnings.warn(f"the episodes compared were made by {len(versions)} versions of nbp's source code "
                      f"({', '.join(sorted(versions))}; unrecorded: files older than the record): a difference may "
                      "come from the code as well as from the policies", NbpWarning, stacklevel=2)
    return merged, order, sims[0], oracles


def _oracles(folder: Path, policies: list[str]) -> list[str]:
    """Those of ``policies`` of ``folder`` that were given the scene's ground truth: built-in
    oracles, and those the folder's own tables mark (``--policy-module`` classes declaring
    ``oracle = True``, which compare does not load)."""
    from nbp.policies.registry import POLICIES, is_oracle

    try:
        rows = json.loads((folder / "summary.json").read_text()).get("policies") or []
    except (OSError, ValueError, AttributeError):
        rows = []
    marked = {r.get("policy") for r in rows if isinstance(r, dict) and r.get("oracle") is True}
    return [p for p in policies if (is_oracle(p) if p in POLICIES else p in marked)]


def run_compare(folders: list[str | Path], out: str | Path, reference: str | None = None) -> Path:
    """``nbp compare``: the tables of the merged episodes of ``folders`` (:func:`merge_folders`)
    written into the new folder ``out`` (summary.md/csv/json, paired.csv, episodes.csv/json,
    coverage.png/pdf, config.json naming the folders compared); ``reference``: the policy label the
    others are paired against. Returns ``out``."""
    from nbp.eval.report import write_coverage_plot, write_reports
    from nbp.io import output_folder, write_json
    from nbp.provenance import code_record

    out = Path(out)
    if any(Path(f).resolve() == out.resolve() for f in folders):
        raise NbpError("--out must be a new folder, not one of the results folders compared")
    if (out / "episodes").exists() or ((out / "config.json").is_file()
                                       and "compared" not in read_json_object(out / "config.json", "choose another --out")):
        raise NbpError(f"{out} is a results folder of nbp evaluate: its tables would be replaced; choose another --out")
    results, policies, sim, oracles = merge_folders(folders)
    if reference is not None and reference not in policies:
        raise NbpError(f"--reference {reference} is not one of the policies ({', '.join(policies)})")
    out = output_folder(out)
    epsilon, budget = sim["coverage"]["epsilon"], sim["max_steps"]
    table = write_reports(out, results, policies, epsilon, budget, reference=reference, oracles=oracles)
    write_coverage_plot(out, results, policies, budget,
                        title=f"{len({r['scene'] for r in results})} scene(s), {budget} steps, epsilon {epsilon:g} m")
    write_json(out / "config.json", {"compared": [str(Path(f).resolve()) for f in folders],
                                     "policies": policies, "sim": sim, "nbp": code_record()})
    print(table)
    print(f"results in {out}/ (summary.md/csv/json, paired.csv, episodes.csv/json, coverage.png/pdf)")
    return out
