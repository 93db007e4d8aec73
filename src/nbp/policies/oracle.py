"""The ``oracle`` policy: planning with the scene's ground truth, the upper reference for every policy.

At each decision it knows, for every lattice point it can reach on the true free space and every
heading, the true coverage gain of walking there (the views along the shortest path looking where
they gain most, the goal along that heading: :func:`nbp.oracle.value.path_gains`), and takes the
path of largest gain per move, ``gain / (moves + rate_offset)``. With ``lookahead`` = B > 0 the B
best such paths are ranked again by the gain per move of two legs, each followed by its best
second path from where it ends. Coverage is tracked on the same ground-truth subsample as the view
sets, from the frames the agent renders (the simulator's rule), so every decision starts from what
the walk really covered.

It is a declared oracle (``oracle = True``): the runner hands it the scene. Not a method of the
paper: a ceiling to measure the others against (docs/oracle.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nbp.errors import NbpError
from nbp.lattice import Lattice
from nbp.mapping.coverage import CoverageTracker
from nbp.oracle.value import path_gains
from nbp.oracle.views import LatticeViews, pack_ids
from nbp.policies.base import EpisodeContext, Policy
from nbp.policies.options import with_options
from nbp.sim.motion import move_between


@dataclass(frozen=True)
class OracleConfig:
    """``stride``, ``max_points``: of the view sets (:class:`nbp.oracle.views.LatticeViews`);
    ``rate_offset``: moves added to a path's length when ranking by gain per move; ``lookahead``:
    candidates ranked again by two legs (0 = greedy); ``replan_every_step``: decide again after
    every move (else the path is followed to its end)."""

    stride: int = 4
    max_points: int = 50_000
    rate_offset: float = 1.0
    lookahead: int = 0
    replan_every_step: bool = True

    def __post_init__(self):
        if self.stride < 1 or self.max_points < 1 or self.lookahead < 0:
            raise NbpError("oracle: stride and max_points must be >= 1, lookahead >= 0")
        if not self.rate_offset >= 0:
            raise NbpError(f"oracle: rate_offset must be >= 0, got {self.rate_offset}")


#: The view sets of the last scene a process planned in: episodes of one scene on one lattice
#: (every recorded start of a generated map) share them. (scene identity, config) -> LatticeViews.
_VIEWS: dict = {}


def scene_views(scene, config, anchor_xz: np.ndarray, stride: int, max_points: int) -> LatticeViews:
    """The view sets of ``scene``'s lattice through ``anchor_xz``, reused from the last call when it
    was for the same scene, settings and lattice."""
    key = (id(scene), scene.name, stride, max_points, config.camera, config.coverage.epsilon,
           config.agent.move_step, config.agent.n_headings)
    views = _VIEWS.get(key)
    if views is not None:
        off = (np.asarray(anchor_xz, dtype=np.float64) - views.anchor) / views.step
        if np.allclose(off, np.round(off), atol=1e-6):
            return views
    _VIEWS.clear()  # one scene at a time keeps a worker's memory flat
    views = LatticeViews(scene, config, anchor_xz, stride=stride, max_points=max_points)
    _VIEWS[key] = views
    return views


def map_lattice(free, center_xz: np.ndarray, step: float) -> Lattice:
    """A lattice through ``center_xz`` that covers the whole free-space grid ``free``."""
    x0, x1, z0, z1 = free.frame.extent()
    reach = max(abs(x0 - center_xz[0]), abs(x1 - center_xz[0]), abs(z0 - center_xz[1]), abs(z1 - center_xz[1]))
    return Lattice(center_xz, step, int(np.ceil(reach / step)) + 1)


class OraclePolicy(Policy):
    """Options: the fields of :class:`OracleConfig`, as keywords or as ``config``."""

    name = "oracle"
    oracle = True
    reusable = True
    options_config = OracleConfig

    def __init__(self, config: OracleConfig | None = None, **options):
        self.cfg = with_options(config or OracleConfig(), options, self.name)

    def reset(self, context: EpisodeContext) -> None:
        super().reset(context)
        scene = context.scene
        if scene is None:
            raise NbpError("oracle needs the scene (it is an oracle policy)")
        cfg, sim = self.cfg, context.config
        start = np.array([context.start.x, context.start.z])
        self.step = sim.agent.move_step
        self.views = scene_views(scene, sim, start, cfg.stride, cfg.max_points)
        self.lattice = map_lattice(scene.free, start, self.step)
        self.graph = self.lattice.graph(scene.free.reachable, scene.free.frame)
        self.tracker = CoverageTracker(scene.gt_points[self.views.gt_ids], sim.coverage.epsilon, parallel=False)
        self.covered = np.zeros(self.views.n_points, dtype=bool)
        self.plan: list[tuple[np.ndarray, int]] = []  # (lattice point, heading) still to visit
        self.expected: np.ndarray | None = None
        self.stats = {"decisions": 0, "rendered_views": 0}

    def act(self, obs: dict, info: dict) -> tuple[int, int]:
        for f in obs["frames"]:
            self.covered[self.tracker.update(f.points)] = True
        pose = obs["pose"]
        here = np.array([pose.x, pose.z])
        if info.get("blocked") and self.expected is not None:  # the true graph and the simulator disagree
            self._remove_edge(here, self.expected)
        if self.cfg.replan_every_step or not self.plan:
            self.plan = self._decide(here, pose.heading)
        target, heading = self.plan.pop(0)
        move = move_between(here, target, self.step)
        if not info.get("allowed_moves", np.ones(5, bool))[move]:
            self._remove_edge(here, target)
            move, heading = 0, pose.heading
        self.expected = here + (target - here) * (move != 0)
        return int(move), int(heading)

    def _remove_edge(self, a_xz: np.ndarray, b_xz: np.ndarray) -> None:
        """Forget the move ``a -> b`` (both ways) and the plan through it: the bump sensor refused it."""
        a, b = self.lattice.node_of(a_xz), self.lattice.node_of(b_xz)
        g = self.graph.tolil()
        g[a, b] = g[b, a] = 0
        self.graph = g.tocsr()
        self.graph.eliminate_zeros()
        self.plan = []

    def planned_path(self) -> np.ndarray:
        return np.array([p for p, _ in self.plan], dtype=np.float64).reshape(-1, 2)

    def _decide(self, here: np.ndarray, heading: int) -> list[tuple[np.ndarray, int]]:
        """The next path, as (lattice point, heading) pairs after the current point."""
        views, lat, cfg = self.views, self.lattice, self.cfg
        before = views.rendered
        covered = pack_ids(np.flatnonzero(self.covered), views.n_points)
        source = lat.node_of(here)
        graph = self.graph
        pg = path_gains(views, lat, graph, covered, source)
        rate = self._rates(pg)
        goal, goal_h = np.unravel_index(int(np.nanargmax(rate)), rate.shape) if np.isfinite(rate).any() else (source, heading)
        if cfg.lookahead > 0 and np.isfinite(rate).any():
            order = np.argsort(-np.nan_to_num(rate, nan=-np.inf), axis=None)[:cfg.lookahead]
            best = -np.inf
            for flat in order:
                j, h = np.unravel_index(int(flat), rate.shape)
                if not np.isfinite(rate[j, h]):
                    continue
                seen = covered | pg.walk_bits(j, h, views)
                second = path_gains(views, lat, graph, seen, j)
                g2, m2 = self._best_leg(second)
                score = (pg.gains[j, h] + g2) / (max(pg.moves[j], 1.0) + m2 + cfg.rate_offset)
                if score > best:
                    best, goal, goal_h = score, j, h
        self.stats["decisions"] += 1
        self.stats["rendered_views"] += views.rendered - before
        nodes = pg.path(goal)
        if len(nodes) <= 1:  # the best is to turn on the spot
            return [(here.copy(), int(goal_h))]
        return [(lat.xz[n], int(pg.headings[n])) for n in nodes[1:-1]] + [(lat.xz[nodes[-1]], int(goal_h))]

    def _rates(self, pg) -> np.ndarray:
        """``(n_nodes, n_headings)`` gain per move of every path (NaN where unreachable); turning
        on the spot costs a step like a move."""
        moves = np.maximum(pg.moves, 1.0)[:, None]
        return pg.gains / (moves + self.cfg.rate_offset)

    def _best_leg(self, pg) -> tuple[float, float]:
        """(gain, moves) of the path of best gain per move in ``pg``."""
        rate = self._rates(pg)
        if not np.isfinite(rate).any():
            return 0.0, 0.0
        j, h = np.unravel_index(int(np.nanargmax(rate)), rate.shape)
        return float(pg.gains[j, h]), float(max(pg.moves[j], 1.0))
