"""nbv-ig speed: one decision (candidates on the plan graph, the gains of their views by ray casting
through the voxel map, the score) and one map update (a step's frames into the voxel map and FBE's
grid), over an episode on a Simple map.

    .venv/bin/python bench/nbv_decision.py [--scene data/aimdoom-val9/simple/test/simple_000900]
        [--start-index 0] [--steps 100] [--sim-preset aimdoom] [--policy-option KEY=VALUE ...] [--json out.json]

Prints the median and 90th-percentile wall and CPU milliseconds of a decision (``choose``) and of
a step's map update (``observe``), the views scored per decision and the episode's coverage. The
first decision is left out (numba compiles on the first call when its cache is cold).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from nbp.cli_options import alias
from nbp.config import sim_preset
from nbp.errors import NbpError
from nbp.eval.episode import run_episode
from nbp.policies.registry import make_policy
from nbp.scenes.scene import load_scene
from nbp.sim.env import ExplorationEnv


def timed(policy, method: str, log: list) -> None:
    """Wrap ``policy.<method>`` to append ``(wall s, cpu s)`` of each call to ``log``."""
    inner = getattr(policy, method)

    def wrapper(*args):
        w, c = time.perf_counter(), time.process_time()
        out = inner(*args)
        log.append((time.perf_counter() - w, time.process_time() - c))
        return out

    setattr(policy, method, wrapper)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default="data/aimdoom-val9/simple/test/simple_000900")
    ap.add_argument("--start-index", type=int, default=0, help="the scene's recorded start pose [default: 0]")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--sim-preset", dest="sim_preset", default="aimdoom", metavar="NAME", help="simulator preset")
    alias(ap, "--preset", "--sim-preset", "sim_preset")  # the spelling before nbp's one grammar
    ap.add_argument("--policy-option", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args(argv)
    try:
        sim = sim_preset(args.sim_preset).replace(max_steps=args.steps)
        scene = load_scene(args.scene, sim.agent, sim.coverage)
        options = dict(kv.split("=", 1) for kv in args.policy_option)
        policy = make_policy("nbv-ig", **options)
    except (NbpError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    decisions, updates, views = [], [], []
    timed(policy, "choose", decisions)
    timed(policy, "observe", updates)
    choose = policy.choose

    def counted(pose):
        out = choose(pose)
        views.append(len(policy.last_gains) * policy.n_headings)  # the candidate views scored
        return out

    policy.choose = counted
    env = ExplorationEnv(scene, sim)
    start = scene.start_poses(args.start_index + 1, seed=0)[args.start_index]
    result = run_episode(env, policy, start, seed=0, completeness_metrics=False)
    d, u = np.array(decisions[1:]) * 1000, np.array(updates[1:]) * 1000
    figures = {
        "scene": args.scene, "start_index": args.start_index, "steps": args.steps, "preset": args.sim_preset,
        "decision_wall_ms_median": float(np.median(d[:, 0])), "decision_wall_ms_p90": float(np.percentile(d[:, 0], 90)),
        "decision_cpu_ms_median": float(np.median(d[:, 1])), "decision_cpu_ms_p90": float(np.percentile(d[:, 1], 90)),
        "update_wall_ms_median": float(np.median(u[:, 0])), "update_cpu_ms_median": float(np.median(u[:, 1])),
        "views_per_decision_median": float(np.median(views)), "fallbacks": result.policy_stats.get("fallbacks"),
        "final_coverage": result.final_coverage, "auc": result.auc,
    }
    print(f"nbv-ig on {args.scene} (start {args.start_index}, {args.steps} steps, {args.sim_preset}): decision "
          f"{figures['decision_wall_ms_median']:.1f} ms wall / {figures['decision_cpu_ms_median']:.1f} ms CPU median "
          f"(90th percentile {figures['decision_wall_ms_p90']:.1f} / {figures['decision_cpu_ms_p90']:.1f}), "
          f"{figures['views_per_decision_median']:.0f} views; map update a step "
          f"{figures['update_wall_ms_median']:.1f} ms wall / {figures['update_cpu_ms_median']:.1f} ms CPU; "
          f"{figures['fallbacks']} fallbacks to the frontier; coverage {result.final_coverage:.3f}, "
          f"AUC {result.auc:.3f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(figures, f, indent=1)
    return 0


if __name__ == "__main__":
    from common import run_main

    run_main(main)
