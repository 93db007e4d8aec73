"""The parts a next-best-path policy is composed of, and the named policies as configs of them.

Each decision of NBP (section 4.3) takes a *value map* (per reachable lattice point and heading,
the coverage gain of going there), a *traversability* (which moves planning may take), a *goal
rule* over the values, a *heading rule* for the points along the path, and optionally a
*fallback* when no goal is worth it. :class:`NBPConfig` names one choice per part; every built-in
NBP policy is one frozen config (:data:`POLICY_CONFIGS`), and ``--policy-option PART=CHOICE``
swaps a part of any of them.
"""

from __future__ import annotations

from dataclasses import dataclass

from nbp.errors import NbpError

#: value: where the value map comes from.
VALUES = {"model": "the checkpoint's predicted value map (the paper)",
          "truth": "the true value map of the scene (nbp.oracle.value; an oracle)"}
#: traversability: which moves planning may take.
TRAVERSABILITY = {"predicted": "the predicted obstacle map thresholded, merged with what the agent knows (the paper)",
                  "true": "the scene's ground-truth free space (an oracle)",
                  "no-false-free": "the predicted map minus the cells it wrongly calls clear (a diagnostic oracle)",
                  "no-missed-free": "the predicted map plus the truly free cells it calls blocked (a diagnostic oracle)"}
#: goal: which reachable point and heading the path goes to.
GOALS = {"max": "the highest value (the paper)",
         "rate": "the highest value per move, value / (moves + rate_offset) (our addition)",
         "neighbour": "the highest value among the points within neighbour_moves moves (MACARONS' greedy rule)"}
#: headings: where the camera looks at the points along the path (the goal keeps its own).
HEADINGS = {"value": "each point's best heading of the value map (the paper)",
            "uniform": "drawn uniformly, seeded by the episode (our addition)",
            "gain": "on reaching each point, the heading whose view crosses most voxels still unknown in the agent's "
                    "own 3D voxel map, nbv-ig's information gain (our addition)"}
#: fallback: what a decision does when the best goal is worth less than fallback_gain (or, with
#: fallback_min_unknown, when its view would see fewer unknown voxels than that).
FALLBACKS = {"none": "nothing: the best goal is taken (the paper)",
             "frontier": "walk to the nearest frontier of the agent's whole map, FBE's rule (our addition)"}
#: replan: when a new decision is taken.
REPLANS = {"path": "when the path is walked or a move is refused (the paper's original strategy)",
           "step": "after every move (Table 10's alternative)"}


@dataclass(frozen=True)
class NBPConfig:
    """One choice per part (see the tables above) and the settings they take.

    ``rate_offset`` (moves) of ``goal="rate"``; ``neighbour_moves`` (moves on the planning graph,
    >= 1) of ``goal="neighbour"``; ``fallback_gain`` (coverage gain, a fraction; in
    label units it is x the model's ``value_scale``) of ``fallback="frontier"``, and
    ``fallback_min_unknown`` (voxels; 0: off): it also falls back when the goal point's best view
    crosses fewer unknown voxels of the agent's own voxel map (``headings="gain"``'s
    :class:`nbp.policies.nbv.ViewGains`) than this, a test measured on what the agent saw rather
    than predicted as a share of the scene;
    ``observed_penalty`` (label units) and ``obstacle_threshold`` (probability): ``None`` = the
    checkpoint's (its config's penalty; its calibrated ``meta["obstacle_threshold"]``, else its
    config's threshold); ``avoid_visited``: no goal on a point already stood on while another is
    reachable; ``remember_allowed``: the moves the bump sensor allowed anywhere stay known free;
    ``observed_free``: the cells the camera's rays crossed at body height are known free;
    ``max_frame_points``: the encoder's sub-voxels take about this many points of a frame;
    ``truth_stride``: pixel stride of the view sets of ``value="truth"``.
    """

    value: str = "model"
    traversability: str = "predicted"
    goal: str = "max"
    rate_offset: float = 3.0
    neighbour_moves: int = 1
    headings: str = "value"
    fallback: str = "none"
    fallback_gain: float = 0.10
    fallback_min_unknown: int = 0
    replan: str = "path"
    observed_penalty: float | None = None
    obstacle_threshold: float | None = None
    avoid_visited: bool = True
    remember_allowed: bool = True
    observed_free: bool = True
    max_frame_points: int = 16000
    truth_stride: int = 4

    def __post_init__(self):
        for part, choices in (("value", VALUES), ("traversability", TRAVERSABILITY), ("goal", GOALS),
                              ("headings", HEADINGS), ("fallback", FALLBACKS), ("replan", REPLANS)):
            if getattr(self, part) not in choices:
                raise NbpError(f"NBP {part} must be one of {', '.join(choices)}, got {getattr(self, part)!r}")
        if not self.rate_offset >= 0:
            raise NbpError(f"rate_offset must be >= 0, got {self.rate_offset}")
        moves = self.neighbour_moves
        if isinstance(moves, bool) or not isinstance(moves, int) or moves < 1:
            raise NbpError(f"neighbour_moves must be an integer >= 1, got {self.neighbour_moves!r}")
        if self.obstacle_threshold is not None and not 0.0 <= self.obstacle_threshold <= 1.0:
            raise NbpError(f"obstacle_threshold is a probability in [0, 1], got {self.obstacle_threshold}")
        if isinstance(self.fallback_min_unknown, bool) or not isinstance(self.fallback_min_unknown, int) \
                or self.fallback_min_unknown < 0:
            raise NbpError(f"fallback_min_unknown is a number of voxels >= 0, got {self.fallback_min_unknown!r}")
        if self.max_frame_points < 1 or self.truth_stride < 1:
            raise NbpError("max_frame_points and truth_stride must be >= 1")

    @property
    def oracle(self) -> bool:
        """Whether a part needs the scene's ground truth."""
        return self.value == "truth" or self.traversability != "predicted"


#: The built-in NBP policies. Only ``nbp`` is the paper's; the others swap one or two parts.
#: ``macarons`` (docs/baselines.md) is MACARONS' greedy rule over the neighbouring poses, with a
#: model of its own self-supervised labels (its checkpoint family).
POLICY_CONFIGS = {
    "nbp": NBPConfig(),
    "nbp-rate": NBPConfig(goal="rate"),
    "nbp-rate-random-headings": NBPConfig(goal="rate", headings="uniform"),
    "nbp-rate-gain-headings": NBPConfig(goal="rate", headings="gain"),
    "nbp-rate-gain-headings-frontier": NBPConfig(goal="rate", headings="gain", fallback="frontier", fallback_gain=0.02),
    "nbp-frontier": NBPConfig(fallback="frontier"),
    "nbp-oracle-obstacles": NBPConfig(traversability="true"),
    "nbp-oracle-no-false-free": NBPConfig(traversability="no-false-free"),
    "nbp-oracle-no-missed-free": NBPConfig(traversability="no-missed-free"),
    "nbp-oracle-value": NBPConfig(value="truth"),
    "macarons": NBPConfig(goal="neighbour"),
}
