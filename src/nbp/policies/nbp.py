"""The learned next-best-path policy (section 4.3, inference) and its obstacle oracle (Table 4).

At a decision the policy encodes what it observed (:mod:`nbp.mapping.projection`), runs the
model once, and plans on the pose lattice around it:

- goal = the reachable lattice point and heading of maximum predicted value (optionally minus a
  penalty where the goal cell already holds observed points: ``observed_penalty``), not counting
  the lattice points already visited (``avoid_visited``, unless every reachable point was visited);
- traversability = the predicted obstacle map thresholded (``obstacle_threshold``; by default the
  checkpoint's calibrated ``meta["obstacle_threshold"]`` if it has one, else the config's; or
  calibrated on the validation samples of a replay memory: ``calibration_memory``), merged with
  what the agent knows: cells holding observed points in the body's height band (dilated by the
  body radius) block, the segments it has travelled and the moves its bump sensor allowed at any
  point it stood on (``info["allowed_moves"]``) are free, moves found blocked stay blocked;
- path = scipy Dijkstra on that lattice graph, each point's heading the best of the value map.

The path is followed to its end (the paper's original strategy) or, with ``redecide_every_step``,
only its first move is taken (Table 10). A move that turns out blocked halts the path and a new
decision is taken.

``nbp-oracle-obstacles`` plans on the ground-truth free space instead of the predicted map (it is
a declared oracle: the runner hands it the scene). Two diagnostic oracles split what the predicted
map costs: ``nbp-oracle-no-false-free`` removes the cells it wrongly calls clear,
``nbp-oracle-no-missed-free`` adds the truly free cells it misses.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from scipy import ndimage

from nbp.errors import NbpError
from nbp.mapping.occupancy import FREE, OccupancyGrid
from nbp.mapping.projection import SubVoxels, encode_state, window_index
from nbp.model.checkpoint import load_checkpoint, shipped_checkpoint
from nbp.model.planning import (calibrate_threshold, clear_segments, freespace_graph, map_graph, node_values,
                                observed_penalty_map, path_is_clear, plan_approach, plan_greedy, window_frame,
                                window_lattice)
from nbp.policies.base import EpisodeContext, Policy
from nbp.sim.motion import MOVES, move_between
from nbp.train.augment import N_TRANSFORMS, heading_permutation, transform_points, undo_map, value_gather

#: Thresholds already calibrated in this process: (memory, its index stamp, checkpoint) -> threshold.
_CALIBRATED: dict = {}


def _flag(name: str, value) -> bool:
    """A yes/no option as given in code (bool, 0/1) or on the command line (true/false, yes/no, on/off)."""
    if isinstance(value, (bool, int)) and value in (0, 1):
        return bool(value)
    words = {"true": True, "yes": True, "on": True, "1": True, "false": False, "no": False, "off": False, "0": False}
    if isinstance(value, str) and value.strip().lower() in words:
        return words[value.strip().lower()]
    raise NbpError(f"option {name} must be true or false, got {value!r}")


class NBPPolicy(Policy):
    """``checkpoint``: path of a model checkpoint (default: the shipped one); ``preset``: refuse a
    checkpoint of another preset; ``redecide_every_step``: take only the first move of each plan;
    ``observed_penalty`` / ``obstacle_threshold``: override the checkpoint's config values;
    ``device``: torch device (default CUDA when present); ``observed_free``: also trust the cells
    that the camera's rays crossed at body height (:class:`nbp.mapping.occupancy.OccupancyGrid`);
    ``max_frame_points``: the encoder's sub-voxels take at most about this many points of a frame
    (an evenly strided subset: neighbouring pixels mostly fall in the same 15 cm sub-voxel);
    ``avoid_visited``: never take an already visited lattice point as the goal (while another
    reachable one exists); ``calibration_memory``: a replay-memory folder (``<run>/memory``) whose
    validation samples set the obstacle threshold (:func:`validation_threshold`, max IoU of the
    clear cells), unless ``obstacle_threshold`` is given. ``reach_weighting``: plan on the
    predicted probabilities instead of a thresholded map: every cell of probability <=
    ``risk_threshold`` may be crossed, an edge costs ``-log(1 - its largest probability)`` (0 on
    cells known to be free), and a goal's value is weighted by its probability of being reached
    (:func:`nbp.model.planning.plan_greedy`). ``replan_on_sight``: decide again as soon as the
    observations show the rest of the current path blocked (not only when a move is refused).
    ``approach_unreachable``: when the best goal is out of reach on the planning map, walk to the
    reachable point nearest to it and face it (:func:`nbp.model.planning.plan_approach`; only goals
    of predicted obstacle probability <= ``approach_max_obstacle``, at most ``approach_max_gap``
    metres past that point with no seen obstacle between, each point approached from once).
    These three are off by default: none explored better on validation maps (docs/nbp.md).
    ``frontier_fallback``: when the best goal's score (label units, coverage gain x ``value_scale``,
    after the observed penalty) is below this, walk to the nearest frontier of the agent's whole map
    instead (FBE's goal rule, :class:`nbp.policies.fbe.FrontierPolicy`), then decide again: the
    model sees only its ``extent``-metre window, the frontier list has no such limit. ``None``
    (default): off, the paper's policy.

    ``remember_allowed`` (default on): the moves the bump sensor allowed at every point the agent
    stood on stay known free for the episode, as the moves it refused stay blocked (without it only
    the current point's count, and a doorway the model calls a wall closes again once the agent
    has walked past it). ``rate_offset`` (moves; ``None``, the paper's rule, by default; 3 in
    ``nbp-rate``): rank the goals by score per move, ``score / (moves to the goal + rate_offset)``
    (:func:`nbp.model.planning.plan_greedy`), so that a near goal can beat a better one far away.
    ``tta`` (test-time augmentation, off by default): run the model on the 8 quarter turns and
    mirrors of the scene about the agent (:mod:`nbp.train.augment`) and plan on the means of the
    value and obstacle maps mapped back: 8 forward passes a decision. ``prefer_new_points`` (off by
    default): of the equally short paths to the goal, take one through points not stood on yet
    (:func:`nbp.lattice.shortest_paths` with ``avoid``); the goal rule is unchanged.
    ``random_headings`` (share in [0, 1], 0 by default, 1 in ``nbp-rate-random-headings``): each
    heading along a plan's path, not the goal's, is drawn uniformly with this probability (seeded by
    the episode's seed), as the training collection draws them (``TrainConfig.heading_random``).

    ``stats`` counts, per episode: ``decisions``, ``no_path`` (decisions with no reachable point),
    ``path_moves`` (moves of the plans followed, summed), ``visited_goal`` (goals on visited points),
    ``replans_on_sight``, ``approaches``, ``fallbacks`` (frontier legs started), ``fallback_moves``."""

    name = "nbp"
    oracle = False
    needs_checkpoint = True
    default_fallback_gain: float | None = None  # default frontier_fallback, as a coverage gain (fraction)
    default_rate_offset: float | None = None  # default rate_offset (moves)
    default_random_headings: float = 0.0  # default random_headings (share of the path's headings)

    def __init__(self, checkpoint: str | Path | None = None, preset: str | None = None,
                 redecide_every_step: bool = False, observed_penalty: float | None = None,
                 obstacle_threshold: float | None = None, device: str | None = None, model=None,
                 observed_free: bool = True, max_frame_points: int = 16000, avoid_visited: bool = True,
                 calibration_memory: str | Path | None = None, reach_weighting: bool = False,
                 risk_threshold: float = 0.9, replan_on_sight: bool = False, approach_unreachable: bool = False,
                 approach_max_obstacle: float = 0.9, approach_max_gap: float = 3.0,
                 frontier_fallback: float | None = None, remember_allowed: bool = True,
                 rate_offset: float | None = None, tta: bool = False, prefer_new_points: bool = False,
                 random_headings: float | None = None):
        meta: dict = {}
        model_given = model is not None
        if model is None:
            path = Path(checkpoint) if checkpoint else shipped_checkpoint(None)  # the Simple one
            if checkpoint is None and not path.exists():
                raise NbpError(f"no checkpoint given and no shipped checkpoint at {path}: pass --checkpoint")
            model, payload = load_checkpoint(path, preset=preset, device=device)
            meta = payload.get("meta") or {}
        self.model = model.eval()
        self.cfg = model.cfg
        self.device = next(model.parameters()).device
        self.redecide = _flag("redecide_every_step", redecide_every_step)
        self.observed_free = _flag("observed_free", observed_free)
        self.max_frame_points = int(max_frame_points)
        self.penalty = self.cfg.observed_penalty if observed_penalty is None else float(observed_penalty)
        self.avoid_visited = _flag("avoid_visited", avoid_visited)
        self.reach_weighting = _flag("reach_weighting", reach_weighting)
        self.risk_threshold = float(risk_threshold)
        self.replan_on_sight = _flag("replan_on_sight", replan_on_sight)
        self.approach_unreachable = _flag("approach_unreachable", approach_unreachable)
        self.approach_max_obstacle = float(approach_max_obstacle)
        self.approach_max_gap = float(approach_max_gap)
        if frontier_fallback is None and self.default_fallback_gain is not None:
            frontier_fallback = self.default_fallback_gain * self.cfg.value_scale
        self.frontier_fallback = None if frontier_fallback is None else float(frontier_fallback)
        self.remember_allowed = _flag("remember_allowed", remember_allowed)
        if rate_offset is None:
            rate_offset = self.default_rate_offset
        self.rate_offset = None if rate_offset is None else float(rate_offset)
        self.tta = _flag("tta", tta)
        self.prefer_new_points = _flag("prefer_new_points", prefer_new_points)
        self.random_headings = float(self.default_random_headings if random_headings is None else random_headings)
        if not 0.0 <= self.random_headings <= 1.0:
            raise NbpError(f"random_headings is a share in [0, 1], got {random_headings}")
        for name, value in (("obstacle_threshold", obstacle_threshold), ("risk_threshold", self.risk_threshold),
                            ("approach_max_obstacle", self.approach_max_obstacle)):
            if value is not None and not 0.0 <= float(value) <= 1.0:
                raise NbpError(f"{name} is a probability in [0, 1], got {value}")
        for name, value in (("rate_offset", self.rate_offset), ("approach_max_gap", self.approach_max_gap)):
            if value is not None and not value >= 0:
                raise NbpError(f"{name} must be >= 0, got {value}")
        if self.max_frame_points < 1:
            raise NbpError(f"max_frame_points must be >= 1, got {self.max_frame_points}")
        if obstacle_threshold is not None:
            self.threshold = float(obstacle_threshold)
        elif calibration_memory is not None:
            # evaluate builds one policy per episode: calibrate once per (memory, checkpoint)
            mem = Path(calibration_memory).resolve()
            stamp = (mem / "index.json").stat().st_mtime_ns if (mem / "index.json").exists() else None
            if model_given:  # no stable identity for a model object: no cache
                self.threshold = validation_threshold(self.model, mem)[0]
            else:
                key = (str(mem), stamp, str(path.resolve()), path.stat().st_mtime_ns)
                if key not in _CALIBRATED:
                    _CALIBRATED[key] = validation_threshold(self.model, mem)[0]
                self.threshold = _CALIBRATED[key]
        elif isinstance(meta.get("obstacle_threshold"), (int, float)):
            self.threshold = float(meta["obstacle_threshold"])
        else:
            self.threshold = self.cfg.obstacle_threshold
        self.timings: dict[str, float] = {"decisions": 0}
        self.stats: dict[str, int] = {}

    # -- episode ------------------------------------------------------------------------------
    def check_config(self, config) -> None:
        if config.agent.n_headings != self.cfg.n_headings:  # the value map has one channel per heading
            raise NbpError(f"the NBP model plans over {self.cfg.n_headings} headings, the agent has "
                           f"{config.agent.n_headings} (agent.n_headings)")

    def reset(self, context: EpisodeContext) -> None:
        super().reset(context)
        agent = context.config.agent
        self.step = agent.move_step
        self.agent = agent
        self.voxels = SubVoxels(self.cfg) if self.cfg.density_sub > 0 else None
        self.trajectory: list[np.ndarray] = []
        self.blocked: list[tuple[np.ndarray, np.ndarray]] = []  # moves found blocked (world a -> b)
        self.plan = None
        self.k = 0
        self.expected: np.ndarray | None = None  # where the last move should have taken us
        self.last_value = self.last_obstacle = None
        self.visited: set[tuple[int, int]] = set()  # lattice points stood on, in move_step units
        self.allowed_from: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}  # point -> (xz, allowed moves)
        self.stats = {"decisions": 0, "no_path": 0, "path_moves": 0, "visited_goal": 0, "replans_on_sight": 0,
                      "approaches": 0, "fallbacks": 0, "fallback_moves": 0}
        self.approached_from: set[tuple[int, int]] = set()  # approach_unreachable targets already used
        self.occupancy = OccupancyGrid(np.array([context.start.x, context.start.z]), context.start.y,
                                       below=agent.body_below, above=agent.body_above) if self.observed_free else None
        self.frontier = None
        self._tta_reads = None  # per transform: (heading permutation, value rows, value cols)
        self.leg_goal: int | None = None  # the frontier goal (FBE lattice node) being walked to
        self.rng = np.random.default_rng(context.seed)  # random_headings only
        if self.frontier_fallback is not None:
            from nbp.policies.fbe import FrontierPolicy

            self.frontier = FrontierPolicy()
            self.frontier.reset(context)


    def act(self, obs: dict, info: dict) -> tuple[int, int]:
        pose = obs["pose"]
        here = np.array([pose.x, pose.z])
        for f in obs["frames"]:
            if self.voxels is not None:
                self.voxels.add(f.points[:: max(1, len(f.points) // max(1, self.max_frame_points))])
            if self.occupancy is not None:
                self.occupancy.integrate(f.cam_to_world[:3, 3], f.points)
        if not self.trajectory or not np.allclose(self.trajectory[-1], here):
            self.trajectory.append(here)
        self.visited.add(self._key(here))
        if info.get("blocked") and self.expected is not None:
            self.blocked.append((here.copy(), self.expected.copy()))
            self.plan = None
        allowed = np.asarray(info.get("allowed_moves", np.ones(len(MOVES), dtype=bool)), dtype=bool)
        if self.remember_allowed and "allowed_moves" in info:
            self.allowed_from[self._key(here)] = (here.copy(), allowed.copy())
        if self.frontier is not None:
            self.frontier.observe(obs, info)
            if self.leg_goal is not None:
                action = self._frontier_move(pose, here, allowed, keep_goal=True)
                if action is not None:
                    return action
        if self.plan is not None and (self.k >= len(self.plan.positions) or self.redecide
                                      or not np.allclose(self.plan.positions[self.k - 1], here, atol=1e-3)):
            self.plan = None
        if self.plan is not None and self.replan_on_sight:
            # What the camera saw since the decision blocks the rest of the path: decide again now
            # rather than walk up to the wall.
            if not path_is_clear(self._seen_clear(pose, here, allowed), here, self.cfg.extent,
                                 self.plan.positions[self.k - 1:]):
                self.plan = None
                self.stats["replans_on_sight"] += 1
        for attempt in range(2):
            if self.plan is None:
                self.plan = self._decide(pose, allowed)
                self.k = 1
                if self.frontier is not None and (self.plan.reachable == 0
                                                  or self.plan.goal_value < self.frontier_fallback):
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
            self.blocked.append((here.copy(), target.copy()))
            self.plan = None
        else:
            move = 0
        heading = int(self.plan.headings[self.k]) if self.plan is not None else pose.heading
        self.expected = here + MOVES[move] * self.step
        self.k += 1
        if self.frontier is not None:
            self.frontier.moved_to(self.expected if move else None)
        return int(move), heading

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
                self.blocked.append((here.copy(), here + MOVES[move] * self.step))
                self.frontier.refuse(here, here + MOVES[move] * self.step)
            return None
        self.leg_goal = goal
        self.plan = None
        self.stats["fallback_moves"] += 1
        self.expected = here + MOVES[move] * self.step
        return int(move), int(heading)

    def _key(self, xz: np.ndarray) -> tuple[int, int]:
        s = self.context.start
        return (int(np.round((xz[0] - s.x) / self.step)), int(np.round((xz[1] - s.z) / self.step)))

    # -- one decision -------------------------------------------------------------------------
    def _inputs(self, pose, transforms: tuple[int, ...] | None = None) -> np.ndarray:
        """The encoder input ``(K+1, S, S)``, or with ``transforms`` a stack ``(len, K+1, S, S)``, one
        per scene turned by those transforms about the agent (:mod:`nbp.train.augment`)."""
        traj = np.array(self.trajectory)
        raw = self.voxels is not None
        points = self.voxels.points() if raw else self.context.reconstruction.points
        if transforms is None:
            return encode_state(points, traj, pose.y, self.agent.camera_height, self.cfg, raw=raw)
        here = np.array([pose.x, pose.z])
        return np.stack([encode_state(transform_points(t, points, here), transform_points(t, traj, here), pose.y,
                                      self.agent.camera_height, self.cfg, raw=raw) for t in transforms])

    def predict(self, pose) -> tuple[np.ndarray, np.ndarray]:
        """``(value (N_c, V, V), obstacle probability (O, O))`` for the current observations; with
        ``tta``, the means over the 8 turned and mirrored scenes, mapped back."""
        if not self.tta:
            x = torch.from_numpy(self._inputs(pose)[None]).to(self.device)
            v, o = self.model.predict(x)
            self.last_value, self.last_obstacle = v[0].float().cpu().numpy(), o[0].float().cpu().numpy()
            return self.last_value, self.last_obstacle
        x = self._inputs(pose, tuple(range(N_TRANSFORMS)))
        v, o = self.model.predict(torch.from_numpy(x).to(self.device))
        v, o = v.float().cpu(), o.float().cpu()
        if self._tta_reads is None:  # fixed by the model's sizes and the move step
            self._tta_reads = [(heading_permutation(t, v.shape[1]),
                                *value_gather(t, self.cfg.value_size, self.cfg.extent, self.step))
                               for t in range(N_TRANSFORMS)]
        value = np.zeros(v.shape[1:], dtype=np.float64)
        prob = np.zeros(o.shape[1:], dtype=np.float64)
        for t, (perm, rows, cols) in enumerate(self._tta_reads):
            value += v[t].numpy()[perm][:, rows, cols]
            prob += undo_map(o[t], t).numpy()
        self.last_value = (value / N_TRANSFORMS).astype(np.float32)
        self.last_obstacle = (prob / N_TRANSFORMS).astype(np.float32)
        return self.last_value, self.last_obstacle

    def _clear_map(self, pose, here: np.ndarray, prob: np.ndarray, allowed: np.ndarray,
                   threshold: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(clear, known)`` ``(O, O)`` bool: where planning may go (predicted probability <=
        ``threshold``, default the policy's, or known free), and where the agent knows the floor is
        free (rays crossed the cell at body height, it walked there, the bump sensor allows it)."""
        cfg, size = self.cfg, prob.shape[0]
        clear = prob <= (self.threshold if threshold is None else threshold)
        known = np.zeros((size, size), dtype=bool)
        if self.occupancy is not None:  # cells the rays crossed at body height
            from nbp.mapping.projection import window_centres

            occ = self.occupancy
            idx = occ.frame.to_index(window_centres(here, cfg.extent, size))
            inside = occ.frame.inside(idx)
            known[inside] = occ.state[idx[inside][:, 0], idx[inside][:, 1]] == FREE
        clear |= known
        pts = self._observed_points()
        if len(pts):
            band = (pts[:, 1] >= pose.y - self.agent.body_below) & (pts[:, 1] <= pose.y + self.agent.body_above)
            idx = window_index(pts[band][:, [0, 2]], here, cfg.extent, size)
            idx = idx[(idx >= 0).all(axis=1) & (idx < size).all(axis=1)]
            hit = np.zeros((size, size), dtype=bool)
            hit[idx[:, 0], idx[:, 1]] = True
            r = int(np.ceil(self.agent.body_radius / (cfg.extent / size)))
            if r > 0:
                yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
                hit = ndimage.binary_dilation(hit, structure=(yy**2 + xx**2) <= r * r)
            clear &= ~hit
            known &= ~hit
        traj = np.array(self.trajectory)
        if len(traj) > 1:
            clear_segments(known, here, cfg.extent, traj[:-1], traj[1:])
        # The moves the bump sensor allows here, and (remember_allowed) those it allowed wherever the
        # agent stood: a doorway the model calls a wall stays open once the agent stood next to it.
        starts, ends = [here], [here]
        sensed = list(self.allowed_from.values()) if self.remember_allowed else []
        for xz, ok in [(here, allowed)] + sensed:
            for m in range(1, len(MOVES)):
                if ok[m]:
                    starts.append(xz)
                    ends.append(xz + MOVES[m] * self.step)
        clear_segments(known, here, cfg.extent, np.array(starts), np.array(ends))
        return clear | known, known

    def _seen_clear(self, pose, here: np.ndarray, allowed: np.ndarray) -> np.ndarray:
        """``(O, O)`` bool: False only where the agent has seen an obstacle (no prediction used)."""
        size = self.cfg.obstacle_size
        return self._clear_map(pose, here, np.zeros((size, size), np.float32), allowed)[0]

    def _observed_points(self) -> np.ndarray:
        if self.voxels is not None:
            return self.voxels.points()
        rec = self.context.reconstruction
        return rec.points if rec is not None else np.zeros((0, 3), np.float32)

    def _blocked_edges(self, lat, allowed: np.ndarray, here: np.ndarray) -> set:
        out = set()
        for a, b in self.blocked:
            i, j = lat.node_of(a), lat.node_of(b)
            if np.allclose(lat.xz[i], a, atol=1e-3) and np.allclose(lat.xz[j], b, atol=1e-3):
                out.add((i, j))
        src = lat.node_of(here)
        for m in range(1, len(MOVES)):
            if not allowed[m]:
                out.add((src, lat.node_of(here + MOVES[m] * self.step)))
        return out

    def _graph(self, lat, pose, here, prob, allowed):
        blocked = self._blocked_edges(lat, allowed, here)
        if not self.reach_weighting:
            clear, _ = self._clear_map(pose, here, prob, allowed)
            return map_graph(lat, clear, self.cfg.extent, blocked)
        clear, known = self._clear_map(pose, here, prob, allowed, self.risk_threshold)
        return map_graph(lat, clear, self.cfg.extent, blocked, risk=np.where(known, 0.0, prob))

    def _penalty(self, here: np.ndarray) -> np.ndarray | None:
        if self.penalty <= 0:  # before gathering the observed points, which costs
            return None
        return observed_penalty_map(self._observed_points(), here, self.cfg.extent, self.cfg.value_size, self.penalty)

    def _decide(self, pose, allowed: np.ndarray):
        here = np.array([pose.x, pose.z])
        value, prob = self.predict(pose)
        lat = window_lattice(here, self.step, self.cfg.extent)
        graph = self._graph(lat, pose, here, prob, allowed)
        self.timings["decisions"] += 1
        visited = None
        if self.avoid_visited or self.prefer_new_points:
            visited = np.fromiter((self._key(p) in self.visited for p in lat.xz), dtype=bool, count=len(lat.xz))
        exclude = visited if self.avoid_visited else None
        avoid = visited if self.prefer_new_points else None
        penalty = self._penalty(here)
        plan = None
        if self.approach_unreachable:
            cand = ~exclude if exclude is not None else np.ones(len(lat.xz), dtype=bool)
            # Only where the model does not call the floor surely blocked: the value head is not
            # trained on cells without a label (walls, outside the map).
            cand &= node_values(lat, prob[None], self.cfg.extent)[:, 0] <= self.approach_max_obstacle
            used = np.fromiter((self._key(p) in self.approached_from for p in lat.xz), dtype=bool, count=len(lat.xz))
            found = plan_approach(lat, graph, value, self.cfg.extent, pose.heading, penalty, cand, used,
                                  max_gap=self.approach_max_gap, seen_clear=self._seen_clear(pose, here, allowed),
                                  avoid=avoid)
            if found is not None:
                plan = found[0]
                self.approached_from.add(self._key(plan.positions[-1]))
                self.stats["approaches"] += 1
        if plan is None:
            plan = plan_greedy(lat, graph, value, self.cfg.extent, pose.heading, penalty, exclude,
                               reach_weighted=self.reach_weighting and not self.oracle, rate_offset=self.rate_offset,
                               avoid=avoid)
        if self.random_headings > 0:  # the path's headings, not the goal's
            for i in range(1, len(plan.headings) - 1):
                if self.rng.random() < self.random_headings:
                    plan.headings[i] = self.rng.integers(self.cfg.n_headings)
        st = self.stats
        st["decisions"] += 1
        st["no_path"] += int(plan.reachable == 0)
        st["path_moves"] += int(plan.reachable > 0) * (len(plan.positions) - 1)
        st["visited_goal"] += int(plan.reachable > 0 and self._key(plan.positions[-1]) in self.visited)
        return plan


class NBPFrontierPolicy(NBPPolicy):
    """NBP with the frontier fallback on (``frontier_fallback`` = a predicted coverage gain of 0.10,
    10 label units at ``value_scale`` 100, unless given): the model's goals while it expects a gain
    of at least that in its window, FBE's nearest frontier otherwise. Not the paper's policy: our
    addition for the episode's late phase, when what is left lies beyond the model's window
    (docs/nbp.md, "Frontier fallback"; the threshold was chosen on validation maps)."""

    name = "nbp-frontier"
    default_fallback_gain = 0.10


class NBPRatePolicy(NBPPolicy):
    """NBP that ranks the goals by predicted gain per move, ``value / (moves to the goal +
    rate_offset)`` with ``rate_offset`` = 3 moves unless given, instead of by the value alone: the
    same model and planning, a goal a few moves away wins over a slightly better one across the map.
    Not the paper's rule (the maximum): our addition for a fixed step budget (docs/nbp.md, "Gain per
    move"; the offset was chosen on validation maps)."""

    name = "nbp-rate"
    default_rate_offset = 3.0


class NBPRateRandomHeadingsPolicy(NBPRatePolicy):
    """``nbp-rate`` whose headings along a path are drawn uniformly (``random_headings`` = 1 unless
    given; the goal's heading stays the model's): the model's goals, the camera looks round on
    the way. Our addition: on validation maps the value map's best heading at each point of the
    path explored worse than uniform headings, which the paper's training collection draws 60 % of
    the time (docs/nbp.md, "Headings along the path"; the share was chosen on validation maps)."""

    name = "nbp-rate-random-headings"
    default_random_headings = 1.0


class NBPOracleObstaclesPolicy(NBPPolicy):
    """NBP with the ground-truth obstacle map: predicted value map, planning on the scene's free
    space (an oracle: it needs the scene in its context)."""

    name = "nbp-oracle-obstacles"
    oracle = True

    def _graph(self, lat, pose, here, prob, allowed):
        return freespace_graph(lat, self._scene().free)

    def _scene(self):
        scene = getattr(self.context, "scene", None)
        if scene is None:
            raise NbpError(f"{self.name} needs the scene (it is an oracle policy)")
        return scene

    def _true_free(self, here: np.ndarray, size: int) -> np.ndarray:
        return true_free_window(self._scene().free, here, self.cfg.extent, size)


class _OwnMapOracle(NBPOracleObstaclesPolicy):
    """Diagnostic oracle: the policy's own traversability map, one kind of its errors corrected
    with the ground truth by ``_correct(clear, truly_free)``."""

    def _correct(self, clear: np.ndarray, truly_free: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _graph(self, lat, pose, here, prob, allowed):
        clear, _ = self._clear_map(pose, here, prob, allowed)
        clear = self._correct(clear, self._true_free(here, clear.shape[0]))
        return map_graph(lat, clear, self.cfg.extent, self._blocked_edges(lat, allowed, here))


class NBPOracleNoFalseFreePolicy(_OwnMapOracle):
    """NBP's map minus the cells it wrongly calls clear: what its false free cells cost."""

    name = "nbp-oracle-no-false-free"

    def _correct(self, clear, truly_free):
        return clear & truly_free


class NBPOracleNoMissedFreePolicy(_OwnMapOracle):
    """NBP's map plus every truly free cell it calls blocked: what its missed free cells cost."""

    name = "nbp-oracle-no-missed-free"

    def _correct(self, clear, truly_free):
        return clear | truly_free


def true_free_window(free, center_xz: np.ndarray, extent: float, size: int) -> np.ndarray:
    """``(size, size)`` bool: the cells of the ``extent``-metre window around ``center_xz`` that lie in
    a scene's ground-truth reachable free space ``free`` (outside its grid: not free)."""
    from nbp.mapping.projection import window_centres

    return free.is_free(window_centres(center_xz, extent, size))


def validation_threshold(model, memory_root: str | Path, max_samples: int = 600, metric: str = "iou",
                         batch: int = 32) -> tuple[float, list[dict]]:
    """Calibrate the obstacle threshold of ``model`` on the validation samples of the replay memory
    at ``memory_root`` (``<run>/memory``, read only): the threshold of best ``metric`` (IoU or F1
    of the predicted clear cells against the free cells of the labels), with the table of
    :func:`nbp.model.planning.calibrate_threshold`. Uses at most ``max_samples`` samples."""
    import json

    root = Path(memory_root)
    try:
        index = json.loads((root / "index.json").read_text())
    except (OSError, ValueError) as exc:
        raise NbpError(f"no readable replay memory at {root}: {exc}") from None
    rows = [(k, int(r)) for k, v in sorted(index.get("val", {}).items()) for r in v][:max_samples]
    if not rows:
        raise NbpError(f"replay memory {root} holds no validation samples")
    size = model.cfg.obstacle_size
    device = next(model.parameters()).device
    probs, labels = [], []
    by_shard: dict[str, list[int]] = {}
    for name, r in rows:
        by_shard.setdefault(name, []).append(r)
    for name, rs in by_shard.items():
        try:
            with np.load(root / "shards" / f"{name}.npz") as d:
                x, ob = d["inputs"][rs], d["obstacle"][rs]
        except Exception as exc:
            raise NbpError(f"replay shard {name} is unreadable: {exc}") from None
        if x.shape[1:] != (model.cfg.in_channels, model.cfg.input_size, model.cfg.input_size):
            raise NbpError(f"replay memory {root} holds samples of another model size {x.shape[1:]}")
        labels.append(np.unpackbits(ob, axis=1, count=size * size).reshape(-1, size, size).astype(bool))
        for i in range(0, len(x), batch):
            with torch.no_grad():
                _, p = model.predict(torch.from_numpy(x[i:i + batch].astype(np.float32)).to(device))
            probs.append(p.float().cpu().numpy())
    return calibrate_threshold(np.concatenate(probs), np.concatenate(labels), metric=metric)


__all__ = ["NBPPolicy", "NBPFrontierPolicy", "NBPRatePolicy", "NBPOracleObstaclesPolicy", "NBPOracleNoFalseFreePolicy",
           "NBPOracleNoMissedFreePolicy", "true_free_window", "validation_threshold", "window_frame"]
