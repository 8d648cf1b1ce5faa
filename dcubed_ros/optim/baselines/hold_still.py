"""The reference every optimiser has to beat: the hand holds still (zero actions) and the dough does what it
does by itself, settling under gravity onto the floor. That alone brings the dough closer to some goals (on
Wrap most of what the optimisers reach), so the table shows it as a floor. One rollout; not a competitor.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .base import Budget


@dataclass
class HoldStillConfig:
    samples: int = 1  # the one trajectory: no motion
    budget: int = 1  # it spends one rollout of whatever budget it is given
    seed: int = 0  # unused: nothing is random

    def batch_size(self) -> int:
        """One trajectory, whatever sample count an evaluation asks of every method (--samples)."""
        return 1


class HoldStill:
    def __init__(self, problem, cfg: HoldStillConfig | None = None, skills=None):
        self.problem, self.cfg = problem, cfg or HoldStillConfig()
        if problem.n_envs != 1:
            raise ValueError(f"holding still is one trajectory, the problem simulates {problem.n_envs}")

    def run(self, progress=None, should_stop=None):
        budget = Budget(self.problem, self.cfg.budget)
        cost = float(budget.evaluate(np.zeros((1, self.problem.horizon, self.problem.action_dim)))[0])
        budget.record(1, 1, cost, cost, progress)
        return budget.result()
