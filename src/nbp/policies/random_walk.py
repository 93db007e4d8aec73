"""Random walk: uniformly among the allowed moves and all headings."""

from __future__ import annotations

import numpy as np

from nbp.policies.base import EpisodeContext, Policy


class RandomPolicy(Policy):
    name = "random"
    reusable = True

    def reset(self, context: EpisodeContext) -> None:
        super().reset(context)
        self.rng = np.random.default_rng(context.seed)

    def act(self, obs: dict, info: dict) -> tuple[int, int]:
        moves = np.flatnonzero(info["allowed_moves"])
        return int(self.rng.choice(moves)), int(self.rng.integers(self.context.config.agent.n_headings))
