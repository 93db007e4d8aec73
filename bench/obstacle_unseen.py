r"""How well checkpoints predict the obstacle map where planning depends on the prediction.

    .venv/bin/python bench/obstacle_unseen.py --scenes data/aimdoom-val/simple --split test \
        --checkpoints src/nbp/checkpoints/nbp_cpu_simple.pt,runs/train-simple/model_iter10.pt [--steps N] [--json out.json]

Runs one NBP episode per scene (start 0, the scene's level budget) with the reference checkpoint
(``--reference``, default the shipped one) and records, at every decision, the encoder input and
the cells that planning takes from the predicted map: neither seen free nor seen blocked, within
``--radius`` metres of the agent. Every checkpoint is then scored on the same states: the AUC of
its obstacle probability against the ground truth (blocked = not in the scene's reachable free
space), and precision / recall / IoU of the cells it calls clear at its own calibrated threshold.
A fast proxy for ranking obstacle heads (seconds per checkpoint once recorded) that does not depend
on each checkpoint's own trajectories; use validation maps, never the test split, to choose.

Prints, per scene, the episode's coverage and decisions, then a Markdown table with a row per
checkpoint: unseen cells scored, the share of them that is blocked, AUC, threshold, precision,
recall and IoU.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch
from scipy.stats import rankdata

from nbp.config import STEP_BUDGETS, sim_preset
from nbp.eval.benchmark import discover_scenes
from nbp.eval.episode import run_episode
from nbp.mapping.projection import window_centres
from nbp.model.checkpoint import load_checkpoint
from nbp.policies.nbp import NBPPolicy, true_free_window
from nbp.scenes.scene import load_scene
from nbp.sim.env import ExplorationEnv


class RecordingPolicy(NBPPolicy):
    """NBP that keeps, at each decision, its input and the unseen cells near it with their truth."""

    def __init__(self, radius: float, **kwargs):
        super().__init__(**kwargs)
        self.oracle = True  # the episode hands it the scene, for the labels only; its decisions are NBP's
        self.radius = radius
        self.states: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def _graph(self, lat, pose, here, prob, allowed):
        clear, known = self.known.clear_map(pose, here, prob, allowed, np.inf,  # clear = not seen blocked
                                            self.nbp.remember_allowed)
        size = prob.shape[0]
        centres = window_centres(here, self.cfg.extent, size)
        truly_free = true_free_window(self.context.scene.free, here, self.cfg.extent, size)
        unseen = clear & ~known & (np.linalg.norm(centres - here, axis=-1) < self.radius)
        self.states.append((self._inputs(pose).astype(np.uint16), unseen, ~truly_free))
        return super()._graph(lat, pose, here, prob, allowed)


def auc(score: np.ndarray, positive: np.ndarray) -> float:
    """Probability that a random positive scores above a random negative (ties count half)."""
    r = rankdata(score)
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    return float((r[positive].sum() - n_pos * (n_pos + 1) / 2) / max(n_pos * n_neg, 1))


def score_checkpoint(path: str, x: np.ndarray, mask: np.ndarray, blocked: np.ndarray) -> dict:
    model, payload = load_checkpoint(path, device="cpu")
    t = (payload.get("meta") or {}).get("obstacle_threshold", model.cfg.obstacle_threshold)
    probs = []
    with torch.no_grad():
        for i in range(0, len(x), 32):
            probs.append(model.predict(torch.from_numpy(x[i:i + 32].astype(np.float32)))[1].float().numpy())
    p, b = np.concatenate(probs)[mask], blocked[mask]
    clear, free = p <= t, ~b
    tp = int((clear & free).sum())
    return {"checkpoint": path, "cells": int(mask.sum()), "blocked_share": float(b.mean()), "auc": auc(p, b),
            "threshold": float(t), "precision": tp / max(int(clear.sum()), 1), "recall": tp / max(int(free.sum()), 1),
            "iou": tp / max(int((clear | free).sum()), 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", required=True, help="folder of generated scenes (a level folder), required")
    ap.add_argument("--split", default="test", help="split subfolder [default: test]")
    ap.add_argument("--checkpoints", required=True, help="comma-separated checkpoints to score, required")
    ap.add_argument("--reference", default=None, help="checkpoint that drives the episodes [default: shipped]")
    ap.add_argument("--radius", type=float, default=12.0, help="metres around the agent [default: 12]")
    ap.add_argument("--steps", type=int, default=None, help="episode steps [default: the level's budget]")
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file [default: none]")
    args = ap.parse_args()
    if args.steps is not None and args.steps < 1:
        ap.error(f"--steps must be >= 1, got {args.steps}")
    if not args.radius > 0:
        ap.error(f"--radius must be > 0, got {args.radius}")
    if not [c for c in args.checkpoints.split(",") if c.strip()]:
        ap.error("--checkpoints: no checkpoint given")
    torch.set_num_threads(1)
    sim = sim_preset("aimdoom")
    xs, masks, labels = [], [], []
    for path in discover_scenes(args.scenes, args.split):
        scene = load_scene(path, sim.agent, sim.coverage)
        level_sim = sim.replace(max_steps=args.steps or STEP_BUDGETS.get(scene.meta.get("level"), sim.max_steps))
        start = scene.start_poses(1, 0, sim.agent.n_headings, sim.agent.move_step)[0]
        policy = RecordingPolicy(args.radius, checkpoint=args.reference, device="cpu")
        result = run_episode(ExplorationEnv(scene, level_sim), policy, start, seed=0, completeness_metrics=False)
        for x, m, b in policy.states:
            xs.append(x), masks.append(m), labels.append(b)
        print(f"{scene.name}: coverage {result.final_coverage:.3f}, {len(policy.states)} decisions", flush=True)
    x, mask, blocked = np.stack(xs), np.stack(masks), np.stack(labels)
    rows = [score_checkpoint(c.strip(), x, mask, blocked) for c in args.checkpoints.split(",") if c.strip()]
    print("| checkpoint | cells | blocked share | AUC | threshold | precision | recall | IoU |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['checkpoint']} | {r['cells']} | {r['blocked_share']:.3f} | {r['auc']:.3f} | {r['threshold']:.2f} "
              f"| {r['precision']:.3f} | {r['recall']:.3f} | {r['iou']:.3f} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"decisions": len(x), "rows": rows}, f, indent=2)


if __name__ == "__main__":
    from common import run_main

    run_main(main)
