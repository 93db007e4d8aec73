"""Running one episode of a policy in a scene, and what it returns."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import numpy as np

from nbp.errors import NbpError
from nbp.eval.metrics import coverage_auc, final_coverage
from nbp.mapping.coverage import completeness
from nbp.policies.base import EpisodeContext, Policy
from nbp.progress import progress_bar
from nbp.pose import Pose
from nbp.sim.env import ExplorationEnv


@dataclass
class EpisodeResult:
    """One row of a benchmark. Coverage values are fractions of ground-truth points."""

    scene: str
    policy: str
    trajectory_index: int
    seed: int
    epsilon: float
    steps: int
    final_coverage: float
    auc: float
    comp_ratio: float | None  # share of GT points within 5 cm of the reconstruction (MP3D Comp.%)
    comp_distance_m: float | None  # mean GT -> reconstruction distance (MP3D Comp.cm, in metres)
    blocked_moves: int
    seconds: float
    start: dict
    coverage_curve: list = field(default_factory=list)
    trajectory: list = field(default_factory=list)
    policy_stats: dict = field(default_factory=dict)  # the policy's own counters (e.g. NBP's decisions)

    def to_dict(self) -> dict:
        return asdict(self)

    def row(self) -> dict:
        """The flat columns of the per-episode table (no curve, no trajectory)."""
        d = self.to_dict()
        d.pop("coverage_curve")
        d.pop("trajectory")
        d.pop("start")
        d.pop("policy_stats")
        return d


def run_episode(env: ExplorationEnv, policy: Policy, start: Pose, seed: int, trajectory_index: int = 0,
                progress: bool = False, completeness_metrics: bool | None = None) -> EpisodeResult:
    """Run ``policy`` from ``start`` for ``env.config.max_steps`` steps."""
    t0 = time.perf_counter()
    obs, info = env.reset(start=start)
    policy.reset(EpisodeContext(config=env.config, start=env.pose, seed=seed, reconstruction=env.reconstruction,
                                scene=env.scene if policy.oracle else None))
    blocked = 0
    bar = progress_bar(total=env.config.max_steps, desc=f"{policy.name} {env.scene.name}", disable=not progress,
               unit="step", leave=False)
    truncated = False
    still_from = None  # the step from which the policy, done, has only stayed
    while not truncated:
        action = policy.act(obs, info)
        try:
            move, heading = env.decode_action(action)
        except ValueError as exc:  # a policy's bug, reported with where it happened
            raise NbpError(f"policy {policy.name!r} returned {action!r} at step {env.step_count}: {exc}") from None
        if move == 0 and policy.done:
            still_from = env.step_count if still_from is None else still_from
        else:
            still_from = None
        obs, _, _, truncated, info = env.step((move, heading))
        blocked += int(info["blocked"])
        bar.update(1)
        bar.set_postfix(coverage=f"{info['coverage']:.3f}")
    bar.close()
    budget = env.config.max_steps
    stats = {k: v.item() if hasattr(v, "item") else v for k, v in (getattr(policy, "stats", None) or {}).items()}
    if still_from is not None:  # only then: a folder's mean of it counts the other episodes as 0
        stats[STANDING_STILL] = env.step_count - still_from
    comp_ratio = comp_dist = None
    if completeness_metrics is None:
        completeness_metrics = env.config.coverage.completeness
    if completeness_metrics:
        comp_ratio, comp_dist = completeness(env.scene.gt_points, env.reconstruction.points, 0.05)
        comp_ratio, comp_dist = float(comp_ratio), float(comp_dist)
    return EpisodeResult(
        scene=env.scene.name, policy=policy.name, trajectory_index=trajectory_index, seed=seed,
        epsilon=env.config.coverage.epsilon, steps=env.step_count,
        final_coverage=final_coverage(env.coverage_curve, budget), auc=coverage_auc(env.coverage_curve, budget),
        comp_ratio=comp_ratio, comp_distance_m=comp_dist, blocked_moves=blocked,
        seconds=time.perf_counter() - t0, start=start.to_dict(),
        coverage_curve=[float(c) for c in env.coverage_curve],
        trajectory=[[p.x, p.z, p.heading] for p in env.trajectory],
        policy_stats=stats,
    )


#: The ``policy_stats`` key of the steps at the end of an episode that the policy spent standing
#: still with nothing left to explore (``Policy.done``, e.g. FBE with no frontier left).
STANDING_STILL = "standing_still_steps"


def standing_still_line(result: EpisodeResult) -> str | None:
    """``"fbe: nothing left to explore at step 38 of 100; standing still"`` when the policy of
    ``result`` ended its episode so, else ``None``."""
    still = result.policy_stats.get(STANDING_STILL)
    if not still:
        return None
    return f"{result.policy}: nothing left to explore at step {result.steps - still} of {result.steps}; standing still"
