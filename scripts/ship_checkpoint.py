"""Ship one iteration of a training run as the package's checkpoint of a level.

    python scripts/ship_checkpoint.py RUN ITERATION LEVEL --selection "why this iteration" [--cores 2] [--family nbp]

Copies ``RUN/model_iter<ITERATION>.pt`` to ``src/nbp/checkpoints/<prefix>_<LEVEL>.pt`` (the prefix of the
checkpoint ``--family``: ``nbp_cpu``, ``macarons_cpu``, ``scone_cpu``; ``nbp.model.checkpoint.FAMILIES``) with, in its
meta, the selection note and the compute it took (wall seconds of collection, training and
selection up to that iteration, from the run's ``state.json`` and ``log.csv``; CPU-hours = wall
hours x ``--cores``, an upper bound: the run's processes shared that many cores; a run started with
``--init`` adds the compute in its starting checkpoint's meta (as ``state.json`` recorded it when the run began), or, for an unshipped ``OTHER_RUN/model_iter<K>.pt``,
that run's up to iteration K, followed the same way), and writes the
run's settings, log and curve beside it (``.config.json``, ``.log.csv``, ``.steps.csv``,
``.training.png``; the config's paths under the repository written relative to it, as in the
meta's copy). ``--obstacle-threshold T --threshold-source TEXT`` replaces the obstacle
threshold the run calibrated (best IoU on its validation samples) by one chosen by exploring
validation maps, and says how in the meta. The checkpoint is refused above 20 MB.
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import shutil
import sys
from pathlib import Path

import torch

from nbp.model.checkpoint import CHECKPOINTS, FAMILIES

ROOT = Path(__file__).resolve().parents[1]
LIMIT = 20 * 2**20


def set_obstacle_threshold(meta: dict, threshold: float, source: str) -> None:
    """Make ``threshold`` the one a checkpoint's policies plan with, ``source`` saying how it was chosen; the
    run's calibrated one stays in ``meta["calibrated_obstacle_threshold"]`` (kept from a first replacement)."""
    meta.setdefault("calibrated_obstacle_threshold", meta.get("obstacle_threshold"))
    meta["obstacle_threshold"] = threshold
    meta["obstacle_threshold_source"] = source


def repo_relative(value, root: Path = ROOT):
    """``value`` (a JSON-like tree) with every string path under ``root`` made relative to it: a shipped
    config names ``data/aimdoom/simple/train/...``, which means the same in any clone, not the
    absolute path of the machine that trained it."""
    if isinstance(value, dict):
        return {k: repo_relative(v, root) for k, v in value.items()}
    if isinstance(value, list):
        return [repo_relative(v, root) for v in value]
    prefix = str(root).rstrip("/") + "/"
    return value[len(prefix):] if isinstance(value, str) and value.startswith(prefix) else value


def run_wall_hours(run: Path, n: int, seen: frozenset = frozenset()) -> tuple[float, dict]:
    """Wall hours of run ``run`` up to its iteration ``n`` (collection, training and selection), with those of the
    weights it started from (``--init``): the ``wall_hours`` of a shipped checkpoint's meta, or, for an iteration
    ``model_iter<K>.pt`` of another run folder, that run's hours up to ``K``. Also the meta entries that say so."""
    state = json.loads((run / "state.json").read_text())
    timing = state.get("timing", {})
    rows = [r for r in csv.DictReader((run / "log.csv").open()) if int(r["iteration"]) <= n]
    select = sum(float(r.get("select_seconds") or 0.0) for r in rows)
    work = sum(v for k, v in timing.items() if int(k.rsplit("_", 1)[1]) <= n)
    hours = (work + select) / 3600
    init = json.loads((run / "config.json").read_text()).get("train", {}).get("init_checkpoint")
    if not init:
        return hours, {}
    init = Path(init)
    # what the init file's meta said when the run began (state.json; runs begun before that record read the file)
    start = state.get("init") or torch.load(init, map_location="cpu", weights_only=True).get("meta", {})
    before = {"init_checkpoint": init.name, "init_selection": start.get("selection")}
    match = re.fullmatch(r"model_iter(\d+)\.pt", init.name)
    if start.get("wall_hours") is None and match and (init.parent / "state.json").exists():
        if init.parent.resolve() in seen:
            sys.exit(f"error: the runs' --init checkpoints go round in a circle at {init.parent}")
        init_hours, init_before = run_wall_hours(init.parent, int(match.group(1)), seen | {run.resolve()})
        before.update({"init_checkpoint": f"{init.parent.name}/{init.name}",
                       "init_selection": f"iteration {match.group(1)} of run {init.parent.name}; that "
                                         f"run started from {init_before.get('init_checkpoint', 'scratch')}"})
    else:
        init_hours = float(start.get("wall_hours") or 0.0)
    before["init_wall_hours"] = round(init_hours, 2)
    return hours + init_hours, before


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path)
    p.add_argument("iteration", type=int)
    p.add_argument("level")
    p.add_argument("--selection", required=True, help="how the iteration was chosen (stored in the meta)")
    p.add_argument("--cores", type=int, default=2, help="cores the run had (CPU-hours = wall hours x cores)")
    p.add_argument("--family", default="nbp", choices=sorted(FAMILIES),
                   help="the checkpoint family, whose file prefix the shipped name takes [default: nbp]")
    p.add_argument("--machine", default="", help="the machine, in words (stored in the meta)")
    p.add_argument("--obstacle-threshold", type=float, default=None,
                   help="the obstacle threshold the policies plan with (meta['obstacle_threshold']) [default: the run's]")
    p.add_argument("--threshold-source", default=None, help="how --obstacle-threshold was chosen (required with it)")
    args = p.parse_args(argv)
    if (args.obstacle_threshold is None) != (args.threshold_source is None):
        p.error("--obstacle-threshold and --threshold-source go together")
    if args.obstacle_threshold is not None and not 0.0 <= args.obstacle_threshold <= 1.0:
        p.error("--obstacle-threshold is a probability in [0, 1]")
    run, n = args.run, args.iteration
    payload = torch.load(run / f"model_iter{n}.pt", map_location="cpu", weights_only=True)
    rows = list(csv.DictReader((run / "log.csv").open()))
    kept = [r for r in rows if int(r["iteration"]) <= n]
    run_config = json.loads((run / "config.json").read_text())
    hours, before = run_wall_hours(run, n)  # a fine-tune costs what its starting weights cost too
    if before:
        before["init_cpu_hours"] = round(before["init_wall_hours"] * args.cores, 2)
    if isinstance(payload["meta"].get("config"), dict):
        payload["meta"]["config"] = repo_relative(payload["meta"]["config"])
    payload["meta"].update({
        **before,
        "selection": args.selection,
        "wall_hours": round(hours, 2),
        "cpu_hours": round(hours * args.cores, 2),
        "gpu_hours": 0.0,
        "machine": args.machine or f"{args.cores} CPU cores",
        "run_iterations": len(rows),
    })
    if args.obstacle_threshold is not None:
        set_obstacle_threshold(payload["meta"], args.obstacle_threshold, args.threshold_source)
    dest = CHECKPOINTS / f"{FAMILIES[args.family][0]}_{args.level}.pt"
    torch.save(payload, dest)
    size = dest.stat().st_size
    if size > LIMIT:
        dest.unlink()
        sys.exit(f"error: {dest.name} is {size / 2**20:.1f} MB, above the 20 MB of a shipped checkpoint")
    stem = dest.with_suffix("")
    Path(f"{stem}.config.json").write_text(json.dumps(repo_relative(run_config), indent=1))
    with open(f"{stem}.log.csv", "w", newline="") as f:  # the iterations up to the shipped one
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(kept)
    with open(run / "steps.csv") as src, open(f"{stem}.steps.csv", "w") as out:
        lines = src.readlines()
        out.write(lines[0])
        out.writelines(line for line in lines[1:] if int(line.split(",", 1)[0]) <= n)
    shutil.copyfile(run / "training.png", f"{stem}.training.png")
    print(f"{dest.relative_to(ROOT)}: iteration {n} of {run}, {size / 2**20:.1f} MB, "
          f"{hours:.2f} h wall, {hours * args.cores:.2f} CPU-hours")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
