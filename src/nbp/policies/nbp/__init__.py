"""The learned next-best-path policy (section 4.3, inference), composed of named parts.

At a decision the policy encodes what it observed (:mod:`nbp.mapping.projection`), runs the model
once, and plans on the pose lattice of its window. The parts (:mod:`nbp.policies.nbp.config`):

- **value**: the model's value map, or (oracle) the scene's true one (:mod:`nbp.oracle.value`);
- **traversability** (:func:`nbp.policies.nbp.maps.planning_graph`): the predicted obstacle map
  thresholded, merged with what the agent knows; or (oracles) the true free space, or the
  predicted map with one kind of its errors corrected;
- **goal**: the reachable point and heading of highest value (minus the observed penalty, never a
  point already stood on while another is reachable), or of highest value per move, or of highest
  value among the points a few moves away (``neighbour``, the ``macarons`` policy's);
- **headings** along the path: the value map's best at each point, or uniform, or the view of most
  information gain in the agent's own voxel map when the point is reached
  (:class:`nbp.policies.nbv.ViewGains`, ``nbv-ig``'s with its default settings);
- **fallback**: none, or FBE's nearest frontier of the whole map when the best goal is worth
  less than ``fallback_gain`` (or its best view would see fewer than ``fallback_min_unknown``
  unknown voxels of the agent's own voxel map);
- **replan**: at the end of the path (a refused move halts it), or after every move.

Every built-in NBP policy is one config of parts (:data:`POLICY_CONFIGS`); :func:`named_policy`
makes its class. ``NBPPolicy(checkpoint, goal="rate", ...)`` swaps parts of any of them. A policy's
``checkpoint_family`` names the shipped checkpoints it runs with by default
(:data:`nbp.model.checkpoint.FAMILIES`) and ``value_labels`` the labels they should be trained
on (``None``: any).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch

from nbp.errors import NbpError, NbpWarning
from nbp.model.checkpoint import load_checkpoint, policy_checkpoint
from nbp.model.planning import node_values, observed_penalty_map, plan_greedy, window_frame, window_lattice
from nbp.policies.base import EpisodeContext, Policy
from nbp.policies.nbp.config import POLICY_CONFIGS, NBPConfig
from nbp.policies.nbp.maps import Knowledge, planning_graph, true_free_window
from nbp.policies.options import with_options
from nbp.sim.motion import MOVES, move_between


class NBPPolicy(Policy):
    """``checkpoint``: path of a model checkpoint (default: the shipped Simple one); ``preset``:
    refuse a checkpoint of another preset; ``device``: torch device (default CUDA when present);
    ``model``: a model object instead of a checkpoint; ``config``: an :class:`NBPConfig`; further
    keywords set single fields of it (``goal="rate"``, ``fallback_gain=0.2``). A checkpoint whose
    training config (``meta["config"]``) names other value labels than the policy's ``value_labels``
    is used with a warning (the decision rule can be run on any model; what it learned is another
    thing); one that records none (e.g. a hand-made one) is used as it is.

    ``stats`` counts, per episode: ``decisions``, ``no_path`` (decisions with no reachable point),
    ``path_moves`` (moves of the plans followed, summed), ``visited_goal`` (goals on visited points),
    ``fallbacks`` (frontier legs started), ``fallback_moves``."""

    name = "nbp"
    oracle = False
    needs_checkpoint = True
    reusable = True  # reset() makes all that an episode changes; the model is loaded once
    config = POLICY_CONFIGS["nbp"]
    options_config = NBPConfig
    extra_options = ("device", "preset")
    checkpoint_family = "nbp"  # the shipped checkpoints taken without one given (nbp.model.checkpoint.FAMILIES)
    value_labels: str | None = None  # the TrainConfig.value_labels its checkpoint should have (None: any)

    def __init__(self, checkpoint: str | Path | None = None, preset: str | None = None, device: str | None = None,
                 model=None, config: NBPConfig | None = None, **parts):
        self.nbp = with_options(config or type(self).config, parts, self.name)
        if self.nbp.oracle != self.oracle:
            raise NbpError(f"policy {self.name!r}: value={self.nbp.value}, traversability={self.nbp.traversability} "
                           f"need{'s' if self.nbp.oracle else ' no'} ground truth; the {'oracle ' if self.nbp.oracle else ''}"
                           "policies with those parts are named nbp-oracle-...")
        meta: dict = {}
        if model is None:
            path = policy_checkpoint(checkpoint, type(self).checkpoint_family)
            model, payload = load_checkpoint(path, preset=preset, device=device)
            meta = payload.get("meta") or {}
            self._check_labels(path, meta)
        if model.cfg.surface_slices > 0:
            raise NbpError(f"policy {self.name!r} needs a model whose value head is a coverage-gain map; "
                           f"{checkpoint or 'this model'} predicts a surface-occupancy field (preset "
                           f"{model.cfg.preset!r}), the scone policy's")
        self.model = model.eval()
        self.cfg = model.cfg
        self.device = next(model.parameters()).device
        n = self.nbp
        self.penalty = self.cfg.observed_penalty if n.observed_penalty is None else float(n.observed_penalty)
        if n.obstacle_threshold is not None:
            self.threshold = float(n.obstacle_threshold)
        elif isinstance(meta.get("obstacle_threshold"), (int, float)):
            self.threshold = float(meta["obstacle_threshold"])
        else:
            self.threshold = self.cfg.obstacle_threshold
        #: label units below which a decision falls back (fallback="frontier"); None: never
        self.fallback_below = n.fallback_gain * self.cfg.value_scale if n.fallback == "frontier" else None
        self.timings: dict[str, float] = {"decisions": 0}
        self.stats: dict[str, int] = {}

    def _check_labels(self, path: Path, meta: dict) -> None:
        """Warn when the checkpoint says it was trained on other value labels than the policy's."""
        want = type(self).value_labels
        trained = meta.get("config", {}).get("value_labels") if isinstance(meta.get("config"), dict) else None
        if want is not None and trained is not None and trained != want:
            warnings.warn(f"policy {self.name!r} expects a model of value_labels={want!r}; {path} was trained on "
                          f"{trained!r} labels, so this runs the {self.name} decision rule on another model",
                          NbpWarning, stacklevel=3)

    # -- episode ------------------------------------------------------------------------------
    def check_config(self, config) -> None:
        if config.agent.n_headings != self.cfg.n_headings:  # the value map has one channel per heading
            raise NbpError(f"the NBP model plans over {self.cfg.n_headings} headings, the agent has "
                           f"{config.agent.n_headings} (agent.n_headings)")

    def reset(self, context: EpisodeContext) -> None:
        super().reset(context)
        n = self.nbp
        if n.oracle and context.scene is None:
            raise NbpError(f"{self.name} needs the scene (it is an oracle policy)")
        self.agent = context.config.agent
        self.step = self.agent.move_step
        self.known = Knowledge(self.cfg, context, n.observed_free, n.max_frame_points)
        self.plan = None
        self.k = 0
        self.expected: np.ndarray | None = None  # where the last move should have taken us
        self.last_value = self.last_obstacle = None
        self.stats = {"decisions": 0, "no_path": 0, "path_moves": 0, "visited_goal": 0, "fallbacks": 0,
                      "fallback_moves": 0}
        self.rng = np.random.default_rng(context.seed)  # headings="uniform" only
        self.frontier = None
        self.leg_goal: int | None = None  # the frontier goal (FBE lattice node) being walked to
        if n.fallback == "frontier":
            from nbp.policies.fbe import FrontierPolicy

            self.frontier = FrontierPolicy()
            self.frontier.reset(context)
        self.truth = _TrueValues(context, n.truth_stride) if n.value == "truth" else None
        self.views = None
        if n.headings == "gain" or (n.fallback == "frontier" and n.fallback_min_unknown > 0):
            from nbp.policies.nbv import NBVConfig, ViewGains

            self.views = ViewGains(NBVConfig(), context)

    def act(self, obs: dict, info: dict) -> tuple[int, int]:
        pose = obs["pose"]
        here = np.array([pose.x, pose.z])
        allowed = self.known.observe(obs, info, self.nbp.remember_allowed)
        if self.truth is not None:
            self.truth.observe(obs)
        if self.views is not None:
            self.views.observe(obs["frames"])
        if info.get("blocked") and self.expected is not None:
            self.known.blocked.append((here.copy(), self.expected.copy()))
            self.plan = None
        if self.frontier is not None:
            self.frontier.observe(obs, info)
            if self.leg_goal is not None:
                action = self._frontier_move(pose, here, allowed, keep_goal=True)
                if action is not None:
                    return action
        if self.plan is not None and (self.k >= len(self.plan.positions) or self.nbp.replan == "step"
                                      or not np.allclose(self.plan.positions[self.k - 1], here, atol=1e-3)):
            self.plan = None
        for attempt in range(2):
            if self.plan is None:
                self.plan = self._decide(pose, allowed)
                self.k = 1
                if self.frontier is not None and self._goal_not_worth_it(pose):
                    dropped = self.plan
                    action = self._frontier_move(pose, here, allowed, keep_goal=False)
                    if action is not None:
                        self.stats["fallbacks"] += 1
                        self.stats["path_moves"] -= int(dropped.reachable > 0) * (len(dropped.positions) - 1)
                        return action
            target = self.plan.positions[self.k]
            move = move_between(here, target, self.step)
            if allowed[move]:
                break
            # The bump sensor already says no: remember it and decide again.
            self.known.blocked.append((here.copy(), target.copy()))
            self.plan = None
        else:
            move = 0
        heading = int(self.plan.headings[self.k]) if self.plan is not None else pose.heading
        if self.nbp.headings == "gain" and self.plan is not None and self.k < len(self.plan.positions) - 1:
            # on the way (the goal keeps its own): the view of most gain from what is known now
            heading = int(np.argmax(self._view_gains(self.plan.positions[self.k], pose)))
        self.expected = here + MOVES[move] * self.step
        self.k += 1
        if self.frontier is not None:
            self.frontier.moved_to(self.expected if move else None)
        return int(move), heading

    def _goal_not_worth_it(self, pose) -> bool:
        """The fallback's test of the decision just taken: no reachable goal, a goal predicted below
        ``fallback_gain``, or (``fallback_min_unknown``) one whose best view sees too few unknown voxels."""
        plan, least = self.plan, self.nbp.fallback_min_unknown
        return (plan.reachable == 0 or plan.goal_value < self.fallback_below
                or (least > 0 and self._view_gains(plan.positions[-1], pose).max() < least))

    def _view_gains(self, xz: np.ndarray, pose) -> np.ndarray:
        """``(n_headings,)`` unknown voxels of the agent's voxel map that each view from lattice point
        ``xz`` (at the camera's height) would cross."""
        return self.views.gains(np.array([[xz[0], pose.y, xz[1]]]))[0]

    def planned_path(self) -> np.ndarray:
        if self.leg_goal is not None:
            return self.frontier.planned_path()
        if self.plan is None or self.k > len(self.plan.positions):
            return np.zeros((0, 2))
        return np.asarray(self.plan.positions[self.k - 1:], dtype=np.float64).reshape(-1, 2)

    def _frontier_move(self, pose, here: np.ndarray, allowed: np.ndarray, keep_goal: bool) -> tuple[int, int] | None:
        """The frontier policy's next move (starting a leg, or continuing the one towards
        ``leg_goal`` when ``keep_goal``), or ``None`` when it has no move to give: no reachable
        frontier, the leg's goal reached or given up, or a move the bump sensor refuses."""
        move, heading = self.frontier.choose(pose)
        goal = self.frontier.goal
        if move == 0 or not allowed[move] or (keep_goal and goal != self.leg_goal):
            self.leg_goal = None
            self.frontier.moved_to(None)
            if move and not allowed[move]:
                self.known.blocked.append((here.copy(), here + MOVES[move] * self.step))
                self.frontier.refuse(here, here + MOVES[move] * self.step)
            return None
        self.leg_goal = goal
        self.plan = None
        self.stats["fallback_moves"] += 1
        self.expected = here + MOVES[move] * self.step
        return int(move), int(heading)

    # -- one decision -------------------------------------------------------------------------
    def _inputs(self, pose) -> np.ndarray:
        """The encoder input ``(K+1, S, S)``."""
        return self.known.encode(pose)

    def predict(self, pose) -> tuple[np.ndarray, np.ndarray]:
        """``(value (N_c, V, V), obstacle probability (O, O))`` for the current observations."""
        x = torch.from_numpy(self._inputs(pose)[None]).to(self.device)
        v, o = self.model.predict(x)
        self.last_value, self.last_obstacle = v[0].float().cpu().numpy(), o[0].float().cpu().numpy()
        return self.last_value, self.last_obstacle

    def _graph(self, lat, pose, here: np.ndarray, prob: np.ndarray, allowed: np.ndarray):
        """The decision's planning graph on the window lattice ``lat`` (the traversability part);
        the diagnostics in ``bench/`` record what it sees by overriding it."""
        return planning_graph(self.nbp.traversability, self.known, lat, pose, here, prob, allowed, self.threshold,
                              self.nbp.remember_allowed, self.context.scene)

    def _decide(self, pose, allowed: np.ndarray):
        n, known = self.nbp, self.known
        here = np.array([pose.x, pose.z])
        value, prob = self.predict(pose)
        if self.truth is not None:
            value = self.truth.value_map(here, self.cfg)
        lat = window_lattice(here, self.step, self.cfg.extent)
        graph = self._graph(lat, pose, here, prob, allowed)
        self.timings["decisions"] += 1
        exclude = None
        if n.avoid_visited:
            exclude = np.fromiter((known.key(p) in known.visited for p in lat.xz), dtype=bool, count=len(lat.xz))
        penalty = None
        if self.penalty > 0:  # before gathering the observed points, which costs
            penalty = observed_penalty_map(known.observed_points(), here, self.cfg.extent, self.cfg.value_size,
                                           self.penalty)
        plan = plan_greedy(lat, graph, value, self.cfg.extent, pose.heading, penalty, exclude,
                           rate_offset=n.rate_offset if n.goal == "rate" else None,
                           max_moves=n.neighbour_moves if n.goal == "neighbour" else None)
        if n.headings == "uniform":  # the path's headings, not the goal's
            for i in range(1, len(plan.headings) - 1):
                if self.rng.random() < 1.0:  # kept: the episodes' random stream is that of a share of 1
                    plan.headings[i] = self.rng.integers(self.cfg.n_headings)
        st = self.stats
        st["decisions"] += 1
        st["no_path"] += int(plan.reachable == 0)
        st["path_moves"] += int(plan.reachable > 0) * (len(plan.positions) - 1)
        st["visited_goal"] += int(plan.reachable > 0 and known.key(plan.positions[-1]) in known.visited)
        return plan


class _TrueValues:
    """The ``truth`` value part: the scene's true value map in the model's window, from view sets
    of the episode's lattice and the coverage the agent's own frames made (on the views' subsample)."""

    def __init__(self, context: EpisodeContext, stride: int):
        from nbp.mapping.coverage import CoverageTracker
        from nbp.policies.oracle import scene_views

        scene, sim = context.scene, context.config
        self.scene, self.step = scene, sim.agent.move_step
        self.views = scene_views(scene, sim, np.array([context.start.x, context.start.z]), stride, 50_000)
        self.tracker = CoverageTracker(scene.gt_points[self.views.gt_ids], sim.coverage.epsilon, parallel=False)
        self.covered = np.zeros(self.views.n_points, dtype=bool)

    def observe(self, obs: dict) -> None:
        for f in obs["frames"]:
            self.covered[self.tracker.update(f.points)] = True

    def value_map(self, here: np.ndarray, cfg) -> np.ndarray:
        """``(N_c, V, V)`` float32 label units; 0 where no point is truly reachable."""
        from nbp.model.planning import freespace_graph
        from nbp.oracle.value import path_gains, value_window
        from nbp.oracle.views import pack_ids

        lat = window_lattice(here, self.step, cfg.extent)
        covered = pack_ids(np.flatnonzero(self.covered), self.views.n_points)
        flat, val = value_window(path_gains(self.views, lat, freespace_graph(lat, self.scene.free), covered),
                                 cfg.extent, cfg.value_size, cfg.value_scale)
        value = np.zeros(cfg.n_headings * cfg.value_size ** 2, dtype=np.float32)
        value[flat] = val
        return value.reshape(cfg.n_headings, cfg.value_size, cfg.value_size)


def named_policy(name: str, doc: str, **attrs) -> type:
    """The class of the built-in NBP policy ``name``: :class:`NBPPolicy` with the parts of
    :data:`POLICY_CONFIGS` ``[name]`` (its ``oracle`` flag follows from them); ``attrs`` set other
    class attributes (``checkpoint_family``, ``value_labels``)."""
    config = POLICY_CONFIGS[name]
    cls_name = "".join("NBP" if w == "nbp" else w.capitalize() for w in name.split("-")) + "Policy"
    return type(cls_name, (NBPPolicy,), {"name": name, "config": config, "oracle": config.oracle,
                                         "__doc__": doc, "__module__": __name__, "__qualname__": cls_name, **attrs})


NBPRatePolicy = named_policy("nbp-rate", "NBP ranking goals by predicted gain per move (goal=rate; our addition).")
NBPRateRandomHeadingsPolicy = named_policy(
    "nbp-rate-random-headings", "nbp-rate with uniform headings along its paths (headings=uniform; our addition).")
NBPRateGainHeadingsPolicy = named_policy(
    "nbp-rate-gain-headings", "nbp-rate facing, on the way, the view of most unknown voxels in the agent's own "
    "voxel map (headings=gain, nbv-ig's information gain; our addition).")
NBPRateGainHeadingsFrontierPolicy = named_policy(
    "nbp-rate-gain-headings-frontier", "nbp-rate-gain-headings walking to FBE's nearest frontier when the best goal "
    "is worth less than 0.02 coverage, which is how it leaves rooms whose exits the obstacle map closes "
    "(fallback=frontier, fallback_gain=0.02; our addition).")
NBPFrontierPolicy = named_policy("nbp-frontier", "NBP with FBE's nearest frontier when the best goal is worth less "
                                 "than 0.10 coverage (fallback=frontier; our addition).")
NBPOracleObstaclesPolicy = named_policy("nbp-oracle-obstacles", "NBP planning on the true free space (an oracle).")
NBPOracleNoFalseFreePolicy = named_policy("nbp-oracle-no-false-free", "NBP's map minus the cells it wrongly calls "
                                          "clear: what its false free cells cost (a diagnostic oracle).")
NBPOracleNoMissedFreePolicy = named_policy("nbp-oracle-no-missed-free", "NBP's map plus the truly free cells it calls "
                                           "blocked: what its missed free cells cost (a diagnostic oracle).")
NBPOracleValuePolicy = named_policy("nbp-oracle-value", "NBP with the scene's true value map in place of the "
                                    "model's, its own traversability: what the value head costs (an oracle).")
MacaronsPolicy = named_policy(
    "macarons", "In the spirit of MACARONS (Guedon et al. 2023): the neighbouring pose of highest predicted gain "
    "(goal=neighbour), a model of self-supervised labels (value_labels=self; docs/baselines.md).",
    checkpoint_family="macarons", value_labels="self")

__all__ = ["MacaronsPolicy", "NBPConfig", "NBPPolicy", "POLICY_CONFIGS", "named_policy", "true_free_window", "window_frame",
           "node_values"]
