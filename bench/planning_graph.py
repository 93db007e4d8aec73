r"""Where NBP's planning graph (the predicted traversability) differs from the true one, and why.

    .venv/bin/python bench/planning_graph.py --scenes data/aimdoom-val16/hard --split test \
        [--checkpoint PATH] [--threshold T] [--steps 200] [--json out.json]

Runs one NBP episode per scene (start 0) and, at every decision, compares the lattice graph that
planning used with the graph of the scene's true free space, both restricted to the model's window:

- *reachable*: lattice points reachable from the agent on the true graph, on the planning graph,
  on both, and on the planning graph only (paths the agent will find blocked);
- *closing edges*: true moves from a point planning can reach to one it cannot, the moves whose
  opening would let planning see further. Each is put down to what closed it: a cell within the
  body radius of an observed point in the body's height band (``seen``), or only the predicted
  obstacle probability above the threshold (``predicted``). (A move found blocked is no true move.)
  For the last,
  the highest probability along the move says which threshold would have opened it;
- *goals truly reachable*: the share of decisions whose goal is reachable on the true graph.

Prints per scene the episode's coverage and decisions, then the means over decisions and the
quantiles of the closing probabilities.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
from scipy.sparse.csgraph import breadth_first_order

from nbp.config import STEP_BUDGETS, sim_preset
from nbp.errors import NbpError
from nbp.eval.benchmark import discover_scenes
from nbp.eval.episode import run_episode
from nbp.mapping.projection import window_centres, window_index
from nbp.model.checkpoint import shipped_checkpoint
from nbp.model.planning import freespace_graph, window_frame
from nbp.policies.nbp import NBPPolicy
from nbp.scenes.scene import load_scene
from nbp.sim.env import ExplorationEnv


def reachable(graph, source: int) -> np.ndarray:
    """``(n,)`` bool: the nodes connected to ``source``."""
    out = np.zeros(graph.shape[0], dtype=bool)
    out[breadth_first_order(graph, source, directed=False, return_predecessors=False)] = True
    return out


class GraphRecordingPolicy(NBPPolicy):
    """NBP that compares, at each decision, its planning graph with the true free space's."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.oracle = True  # the episode hands it the scene, for the comparison only; its decisions are NBP's

    def reset(self, context):
        super().reset(context)
        self.records: list[dict] = []

    def _graph(self, lat, pose, here, prob, allowed):
        graph = super()._graph(lat, pose, here, prob, allowed)
        truth = freespace_graph(lat, self.context.scene.free)
        src = lat.node_of(here)
        r_pred, r_true = reachable(graph, src), reachable(truth, src)
        # Closing edges: true moves out of the planning graph's reachable set.
        t = truth.tocoo()
        close = r_pred[t.row] & ~r_pred[t.col]
        i, j = t.row[close], t.col[close]
        size = prob.shape[0]
        frame = window_frame(lat.origin, self.cfg.extent, size)
        seen_clear, _ = self.known.clear_map(pose, here, prob, allowed, 1.0, self.nbp.remember_allowed)
        idx, inside = lat.move_cells(i, j, frame)
        causes = {"seen": 0, "predicted": 0}
        closing_prob = []
        for m in range(len(i)):
            cells = idx[m][inside[m]]
            if not seen_clear[cells[:, 0], cells[:, 1]].all():
                causes["seen"] += 1
            else:
                causes["predicted"] += 1
                closing_prob.append(float(prob[cells[:, 0], cells[:, 1]].max()))
        self.records.append({"true": int(r_true.sum()), "planning": int(r_pred.sum()),
                             "both": int((r_pred & r_true).sum()), "planning_only": int((r_pred & ~r_true).sum()),
                             **causes, "closing_prob": closing_prob})
        self._lat, self._truth = lat, r_true
        return graph

    def _decide(self, pose, allowed):
        plan = super()._decide(pose, allowed)
        if plan.reachable:
            goal = np.asarray(plan.positions[-1], dtype=np.float64)
            rec = self.records[-1]
            rec["goal_reachable"] = bool(self._truth[self._lat.node_of(goal)])
            rec["goal_free"] = bool(self.context.scene.free.is_free(goal[None])[0])
            rec["goal_cell_blocked"] = bool(not self.context.scene.free.is_free(self._cell_points(goal, pose)).any())
        return plan

    def _cell_points(self, goal: np.ndarray, pose) -> np.ndarray:
        """``(16, 2)``: a 4 x 4 grid of points over the value-map cell that holds ``goal``."""
        size, extent = self.cfg.value_size, self.cfg.extent
        here = np.array([pose.x, pose.z])
        iz, ix = window_index(goal, here, extent, size)
        fine = window_centres(here, extent, 4 * size)  # 4 x 4 sub-cells per value-map cell
        return fine[4 * iz:4 * iz + 4, 4 * ix:4 * ix + 4].reshape(-1, 2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", required=True, help="folder of generated scenes (a level folder), required")
    ap.add_argument("--split", default="test", help="split subfolder [default: test]")
    ap.add_argument("--checkpoint", default=None, help="the model [default: the shipped one of the scene's level]")
    ap.add_argument("--threshold", type=float, default=None,
                    help="obstacle threshold [default: the checkpoint's]")
    ap.add_argument("--steps", type=int, default=None, help="episode steps [default: the level's budget]")
    ap.add_argument("--json", default=None, help="also write the records to this JSON file [default: none]")
    args = ap.parse_args()
    if args.steps is not None and args.steps < 1:
        ap.error(f"--steps must be >= 1, got {args.steps}")
    sim = sim_preset("aimdoom")
    records, per_scene = [], []
    for path in discover_scenes(args.scenes, args.split):
        scene = load_scene(path, sim.agent, sim.coverage)
        level = scene.meta.get("level")
        level_sim = sim.replace(max_steps=args.steps or STEP_BUDGETS.get(level, sim.max_steps))
        checkpoint = args.checkpoint or shipped_checkpoint(level)
        policy = GraphRecordingPolicy(checkpoint=checkpoint, device="cpu", obstacle_threshold=args.threshold)
        start = scene.start_poses(1, 0, sim.agent.n_headings, sim.agent.move_step)[0]
        result = run_episode(ExplorationEnv(scene, level_sim), policy, start, seed=0, completeness_metrics=False)
        records += policy.records
        per_scene.append({"scene": scene.name, "coverage": result.final_coverage, "decisions": len(policy.records)})
        print(f"{scene.name}: coverage {result.final_coverage:.3f}, {len(policy.records)} decisions", flush=True)
    if not records:
        raise NbpError("no decision was recorded")
    keys = ("true", "planning", "both", "planning_only", "seen", "predicted")
    means = {k: float(np.mean([r[k] for r in records])) for k in keys}
    probs = np.array([p for r in records for p in r["closing_prob"]])
    print(f"\n{len(records)} decisions; means per decision:")
    print("| reachable: true | planning | both | planning only | closing edges: seen | predicted |")
    print("|---|---|---|---|---|---|")
    print("| " + " | ".join(f"{means[k]:.1f}" for k in keys) + " |")
    goals = [r["goal_reachable"] for r in records if "goal_reachable" in r]
    if goals:
        print(f"goals truly reachable: {np.mean(goals):.2f} of {len(goals)} decisions with a goal")
        out = [r for r in records if "goal_reachable" in r and not r["goal_reachable"]]
        if out:
            print(f"of the goals not truly reachable ({len(out)}): in the scene's reachable free space (reached "
                  f"from outside the window) {np.mean([r['goal_free'] for r in out]):.2f}; value-map cell wholly "
                  f"blocked {np.mean([r['goal_cell_blocked'] for r in out]):.2f}")
    if len(probs):
        q = np.quantile(probs, [0.1, 0.25, 0.5, 0.75, 0.9])
        print(f"highest obstacle probability along the predicted closing edges ({len(probs)}): quantiles "
              f"10/25/50/75/90 % = {' / '.join(f'{v:.2f}' for v in q)}; opened at 0.95: {np.mean(probs <= 0.95):.2f}, "
              f"at 0.99: {np.mean(probs <= 0.99):.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"scenes": per_scene, "means": means, "records": records}, f)


if __name__ == "__main__":
    from common import run_main

    run_main(main)
