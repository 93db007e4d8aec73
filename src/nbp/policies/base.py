"""The policy interface: given what the agent observed, choose the next action.

A policy sees the observations and ``info`` of :class:`nbp.sim.env.ExplorationEnv` (depth frames
with their poses and world points, the allowed moves around the agent as a local bump sensor,
and the reconstruction built from its own observations). It never sees the mesh, the ground
truth or the free-space grid unless it declares ``oracle = True``; then the context carries the
scene.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from nbp.config import SimConfig
from nbp.pose import Pose


@dataclass
class EpisodeContext:
    """What a policy is told when an episode starts."""

    config: SimConfig
    start: Pose
    seed: int
    reconstruction: object = None  # the env's VoxelReconstruction (observations only; read-only)
    scene: object = None  # the Scene, for oracle policies only


class Policy:
    """Base class. Subclasses set ``name`` and implement :meth:`act`."""

    name = "base"
    oracle = False
    #: Whether the policy runs a learned model, so that it takes a ``checkpoint`` (``--checkpoint``).
    needs_checkpoint = False
    #: Whether :meth:`reset` starts every episode afresh (all that an episode changes is set there),
    #: so that one object runs episode after episode with the same results as a new object each time:
    #: a benchmark worker then makes the policy once (a learned one loads its checkpoint once) and
    #: resets it per episode. ``False`` (a new object per episode) suits a policy that keeps, from
    #: its constructor, state that its episodes change.
    reusable = False
    #: The frozen dataclass whose fields are the policy's options (its constructor's keywords,
    #: ``--policy-option KEY=VALUE`` on the command line), and other constructor keywords that are
    #: options too (``device``); a policy without them takes no unscoped ``--policy-option``.
    options_config: type | None = None
    extra_options: tuple[str, ...] = ()

    @classmethod
    def option_names(cls) -> frozenset:
        """The names :meth:`__init__` takes as options."""
        fields = dataclasses.fields(cls.options_config) if cls.options_config is not None else ()
        return frozenset(f.name for f in fields) | frozenset(cls.extra_options)

    def check_config(self, config: SimConfig) -> None:
        """Raise ``NbpError`` when the policy cannot run with ``config`` (called before any episode
        of a benchmark, and by :meth:`reset`); the default accepts every config."""

    def reset(self, context: EpisodeContext) -> None:
        self.check_config(context.config)
        self.context = context

    def act(self, obs: dict, info: dict) -> tuple[int, int]:
        """Return ``(move, heading)``: move in 0..4 (stay, +X, -X, +Z, -Z), heading in 0..n-1."""
        raise NotImplementedError

    def planned_path(self) -> np.ndarray:
        """``(P, 2)`` float64 world x, z (metres) of the lattice points the policy means to pass
        after its last :meth:`act`, the target of that action first and its goal last; ``(0, 2)``
        when it follows no plan (the default: a policy that decides one step at a time)."""
        return np.zeros((0, 2))

    @property
    def done(self) -> bool:
        """``True`` once the policy finds nothing left to explore from what it has seen (FBE: no
        reachable frontier after turning round on the spot). A benchmark runs its whole step
        budget regardless; a robot may stop here. The default: never."""
        return False

