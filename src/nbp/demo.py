"""``nbp demo`` / ``make demo``: the main job on an embedded default, in a few minutes on 2 cores.

It generates the first two maps of the Simple *test* split of the standard dataset
(``nbp dataset generate --level simple --count 100 --seed 0``: maps ``simple_000070`` and
``simple_000071``, which the shipped model never trained on), then benchmarks ``random``, ``fbe``
and, when the shipped checkpoint is present, ``nbp`` (the paper's rule), ``nbp-rate-gain-headings``
(goals ranked by gain per move, facing the view of most unknown voxels on the way) and
``nbp-rate-gain-headings-frontier`` (the same, walking to FBE's nearest frontier when no goal is
worth it) on them from the same start poses (100 steps, the paper's Simple budget), and writes the
table, the coverage curves, one top-down picture per policy and the HTML report of them all
(``report/index.html``, :mod:`nbp.eval.html`).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from nbp.config import sim_preset
from nbp.errors import NbpError

DEMO_MAPS = 2
DEMO_TRAJECTORIES = 2


def shipped_checkpoint() -> Path | None:
    from nbp.model import checkpoint

    path = checkpoint.shipped_checkpoint("simple")
    return path if path.exists() else None


def run_demo(out: Path, workers: int | None = None) -> int:
    from nbp.eval.benchmark import discover_scenes, evaluate, scene_key
    from nbp.eval.metrics import padded_curve
    from nbp.eval.report import write_reports
    from nbp.provenance import code_record
    from nbp.io import write_json
    from nbp.scenes.generator.dataset import generate_dataset, plan_dataset
    from nbp.eval.html import picture_name, section_name, write_report
    from nbp.viz.topdown import coverage_plot

    out.mkdir(parents=True, exist_ok=True)
    scenes_root = out / "scenes"
    jobs = [j for j in plan_dataset("simple", 100, 0, scenes_root) if j.split == "test"][:DEMO_MAPS]
    print(f"demo: generating {len(jobs)} Simple test maps into {scenes_root}/")
    generate_dataset(jobs, workers=workers, progress=True)
    sim = sim_preset("aimdoom", max_steps=100)
    policies = ["random", "fbe"]
    policy_kwargs = {}
    ckpt = shipped_checkpoint()
    if ckpt is not None:
        for name in ("nbp", "nbp-rate-gain-headings", "nbp-rate-gain-headings-frontier"):
            policies.append(name)
            policy_kwargs[name] = {"checkpoint": str(ckpt)}
    else:
        print("demo: no shipped NBP checkpoint found; running the baselines only")
    scenes = discover_scenes(scenes_root, "test")
    write_json(out / "config.json", {"sim": sim.to_dict(), "scenes": str(scenes_root), "split": "test",
                                     "policies": policies, "maps": [j.folder for j in jobs],
                                     "trajectories": DEMO_TRAJECTORIES, "seed": 0,
                                     "checkpoint": None if ckpt is None else str(ckpt), "nbp": code_record()})
    print(f"demo: {len(scenes)} maps x {DEMO_TRAJECTORIES} start poses x {len(policies)} policies, 100 steps")
    results = evaluate(scenes, scenes_root, policies, DEMO_TRAJECTORIES, 0, out, sim, workers=workers,
                       policy_kwargs=policy_kwargs, on_change="redo")  # a new checkpoint: rerun its episodes
    table = write_reports(out, results, policies, sim.coverage.epsilon, sim.max_steps)
    coverage_plot({p: [padded_curve(r["coverage_curve"], sim.max_steps) for r in results if r["policy"] == p]
                   for p in policies}, out / "coverage.png", title="Simple test maps (demo)")
    # The HTML report draws each policy's episode from the first start pose of each map (replayed
    # from its poses); those of the first map are also the folder's own pictures.
    print("demo: writing the HTML report")
    index = write_report([out], out / "report", picture_scenes=DEMO_MAPS)
    first = scene_key(scenes[0], scenes_root)
    for name in policies:
        shutil.copyfile(index.parent / section_name(0, out) / picture_name(first, name, 0), out / f"topdown_{name}.png")
    print()
    print(table)
    by = {r["policy"]: r for r in json.loads((out / "summary.json").read_text())["policies"]}
    if by["fbe"]["final_coverage_mean"] <= by["random"]["final_coverage_mean"]:
        raise NbpError("demo: FBE did not beat random on the demo maps; something is wrong")
    print(f"demo: results in {out}/ (summary.md, episodes.csv, coverage.png, topdown_*.png); the HTML report: "
          f"{index}")
    return 0
