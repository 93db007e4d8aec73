"""Record, or check against a record, the episodes of every built-in policy on a few scenes: the
proof that a refactoring changed no decision.

    .venv/bin/python scripts/same_episodes.py --record before.json [--scenes A,B] [--steps 100]
    .venv/bin/python scripts/same_episodes.py --check before.json [--reuse]

Each policy runs from the first recorded start of each scene (seed 0) with the shipped checkpoint
and the aimdoom simulator; the record holds every pose and the coverage curve. --check runs the
policies of the record again and exits 1 naming the first episode that differs. Each episode has
a policy object of its own, unless --reuse: then a policy that declares itself ``reusable`` is made
once and runs every scene in turn, reset per episode, as a benchmark worker runs it (checked
against a record made without --reuse, this shows that reusing changes no episode).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

DEFAULT_SCENES = "data/aimdoom/simple/test/simple_000070,data/aimdoom/simple/test/simple_000071"
POLICIES = ("random", "fbe", "nbp", "nbp-frontier", "nbp-rate", "nbp-rate-random-headings", "nbp-oracle-obstacles",
            "nbp-oracle-no-false-free", "nbp-oracle-no-missed-free")


def run(scenes: list[str], policies, steps: int, reuse: bool = False) -> dict:
    from nbp.config import sim_preset
    from nbp.eval.episode import run_episode
    from nbp.policies.registry import make_policy
    from nbp.scenes.scene import load_scene
    from nbp.sim.env import ExplorationEnv

    sim = sim_preset("aimdoom").replace(max_steps=steps)
    out, made = {}, {}
    for path in scenes:
        scene = load_scene(path, sim.agent, sim.coverage)
        env = ExplorationEnv(scene, sim)
        start = scene.start_poses(1, 0, sim.agent.n_headings, sim.agent.move_step)[0]
        for name in policies:
            policy = made[name] if name in made else make_policy(name)
            if reuse and policy.reusable:
                made[name] = policy
            r = run_episode(env, policy, start, seed=0)
            out[f"{scene.name}/{name}"] = {"poses": [[round(float(v), 6) for v in p] for p in r.trajectory],
                                           "coverage": [round(c, 9) for c in r.coverage_curve]}
            print(f"{scene.name} {name}: {r.final_coverage:.4f}", flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--record", default=None)
    ap.add_argument("--check", default=None)
    ap.add_argument("--scenes", default=DEFAULT_SCENES)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--reuse", action="store_true", help="one object per reusable policy for all episodes")
    a = ap.parse_args(argv)
    if bool(a.record) == bool(a.check):
        ap.error("give exactly one of --record and --check")
    if a.record:
        episodes = run(a.scenes.split(","), POLICIES, a.steps, a.reuse)
        Path(a.record).write_text(json.dumps({"scenes": a.scenes.split(","), "steps": a.steps, "episodes": episodes}))
        return 0
    record = json.loads(Path(a.check).read_text())
    policies = list(dict.fromkeys(k.split("/", 1)[1] for k in record["episodes"]))
    now = run(record["scenes"], policies, record["steps"], a.reuse)
    for key, old in record["episodes"].items():
        if now.get(key) != old:
            first = next((i for i, (p, q) in enumerate(zip(old["poses"], now[key]["poses"])) if p != q), None)
            print(f"DIFFERENT: {key} (first differing pose: {first})")
            return 1
    print(f"the same {len(record['episodes'])} episodes, pose for pose")
    return 0


if __name__ == "__main__":
    sys.exit(main())
