"""The oracle's cost per level: rendering a scene's view sets once, then a decision.

    .venv/bin/python bench/oracle_decision.py [--levels simple,normal,hard,insane] [--seed 3]
        [--steps 30] [--stride 4] [--lookahead 0] [--compare-strides 1,2,4,8]

For each level a generated map (seed ``--seed``, the generator's own: never a benchmark map) is
explored by the oracle from its first recorded start with the aimdoom simulator for ``--steps``
steps. Prints the views rendered and the time they took, the median decision time afterwards
(path gains over the whole map's lattice, the gain-per-move choice), and the episode's coverage.
``--compare-strides``: on the Simple map, how often a decision at each stride picks the same
(goal, heading) as stride 1 does, over the states of a stride-1 episode (the reduced resolution's
agreement with the full one).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from nbp.config import sim_preset, STEP_BUDGETS
from nbp.eval.episode import run_episode
from nbp.policies.oracle import OracleConfig, OraclePolicy, _VIEWS
from nbp.scenes.generator.level import generate_map
from nbp.scenes.scene import build_scene
from nbp.sim.env import ExplorationEnv


class _Timed(OraclePolicy):
    def reset(self, context):
        t0 = time.perf_counter()
        super().reset(context)
        self.reset_seconds = time.perf_counter() - t0
        self.decision_seconds, self.decision_views, self.choices = [], [], []

    def _decide(self, here, heading):
        before = self.views.rendered
        t0 = time.perf_counter()
        plan = super()._decide(here, heading)
        self.decision_seconds.append(time.perf_counter() - t0)
        self.decision_views.append(self.views.rendered - before)
        return plan


def scene_of(level: str, seed: int, sim):
    m = generate_map(level, seed, {})
    import trimesh

    return build_scene(trimesh.Trimesh(m.vertices, m.faces, process=False), sim.agent, sim.coverage, meta=m.meta,
                       name=f"{level}_{seed}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--levels", default="simple,normal,hard,insane")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--stride", type=int, default=4)
    ap.add_argument("--lookahead", type=int, default=0)
    ap.add_argument("--compare-strides", default="")
    a = ap.parse_args(argv)
    for level in [lv for lv in a.levels.split(",") if lv]:
        sim = sim_preset("aimdoom").replace(max_steps=min(a.steps, STEP_BUDGETS[level]))
        scene = scene_of(level, a.seed, sim)
        _VIEWS.clear()
        policy = _Timed(OracleConfig(stride=a.stride, lookahead=a.lookahead))
        env = ExplorationEnv(scene, sim)
        result = run_episode(env, policy, scene.start_poses(1, 0)[0], seed=0)
        first_views = policy.decision_views[0] + 0
        render_s = policy.decision_seconds[0]
        later = policy.decision_seconds[1:] or [float("nan")]
        print(f"{level}: {len(scene.gt_points):,} GT points, {policy.views.rendered} views rendered "
              f"({first_views} at the first decision, {render_s:.1f} s with it); decision median "
              f"{1000 * float(np.median(later)):.0f} ms after, {result.steps} steps, coverage "
              f"{result.final_coverage:.3f} ({result.seconds:.1f} s the episode)", flush=True)
    if a.compare_strides:
        strides = [int(s) for s in a.compare_strides.split(",")]
        agreement(strides, a.seed, a.steps)
    return 0


def agreement(strides: list[int], seed: int, steps: int) -> None:
    """Share of decisions at which each stride picks stride 1's (goal, heading), on one episode's states."""
    from nbp.oracle.value import path_gains
    from nbp.oracle.views import LatticeViews, pack_ids

    sim = sim_preset("aimdoom").replace(max_steps=steps)
    scene = scene_of("simple", seed, sim)
    env = ExplorationEnv(scene, sim)
    policy = OraclePolicy(OracleConfig(stride=1))
    _VIEWS.clear()
    states = []
    obs, info = env.reset(start=scene.start_poses(1, 0)[0])
    from nbp.policies.base import EpisodeContext

    policy.reset(EpisodeContext(config=sim, start=env.pose, seed=0, reconstruction=env.reconstruction, scene=scene))
    for _ in range(steps):
        action = policy.act(obs, info)
        states.append((env.pose.xz.copy(), policy.covered.copy()))
        obs, _, _, _, info = env.step(action)
    views = {s: LatticeViews(scene, sim, states[0][0], stride=s, max_points=policy.views.n_points) for s in strides}
    lat, graph = policy.lattice, policy.graph
    picks = {s: [] for s in strides}
    for here, covered in states:
        for s, v in views.items():
            pg = path_gains(v, lat, graph, pack_ids(np.flatnonzero(covered), v.n_points), lat.node_of(here))
            rate = pg.gains / (np.maximum(pg.moves, 1.0)[:, None] + 1.0)
            picks[s].append(np.unravel_index(int(np.nanargmax(rate)), rate.shape))
    ref = picks[min(strides)]
    for s in strides:
        same = np.mean([a == b for a, b in zip(picks[s], ref)])
        print(f"stride {s}: the same (goal, heading) as stride {min(strides)} at {same:.2f} of {len(ref)} decisions")


if __name__ == "__main__":
    from common import run_main

    run_main(main)
