"""Gradient-based trajectory optimisation through the differentiable simulator (the paper's Grad TrajOpt).

PlasticineLab's solver: the action sequence itself is the parameter, initialised near zero
(U(-1e-4, 1e-4)), optimised by Adam with learning rate 0.1 on the task cost, clipped to [-1, 1] after every
step, and the lowest-cost sequence seen is returned. Each iteration is one forward and one backward pass of
every trajectory; it is charged as one rollout per trajectory (the backward pass costs about two forward
passes more on top: bench/bench_gradients.py measures it).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .base import Budget


@dataclass
class GradOptConfig:
    samples: int = 1  # trajectories optimised side by side (independent Adam runs from different inits)
    lr: float = 0.1
    init_scale: float = 1e-4
    budget: int = 90  # rollouts; one iteration costs `samples`
    seed: int = 0


class GradOpt:
    differentiable = True  # make_plan gives it a DifferentiableProblem

    def __init__(self, problem, cfg: GradOptConfig | None = None, skills=None):
        self.problem, self.cfg = problem, cfg or GradOptConfig()
        if problem.n_envs != self.cfg.samples:
            raise ValueError(f"problem simulates {problem.n_envs} trajectories, the optimiser has {self.cfg.samples}")

    def run(self, progress=None, should_stop=None):
        cfg, prob = self.cfg, self.problem
        budget = Budget(prob, cfg.budget)
        gen = torch.Generator().manual_seed(cfg.seed)
        init = (torch.rand((cfg.samples, prob.horizon, prob.action_dim), generator=gen, dtype=torch.float64) * 2 - 1)
        actions = (init * cfg.init_scale).requires_grad_(True)
        opt = torch.optim.Adam([actions], lr=cfg.lr)
        total = budget.batches_left
        for it in range(1, total + 1):
            budget.check(cfg.samples)
            costs = prob.costs(actions)
            opt.zero_grad()
            costs.sum().backward()
            current = actions.detach().numpy().copy()
            c = costs.detach().double().numpy()
            budget.charge(current, c)
            opt.step()
            with torch.no_grad():
                actions.clamp_(-1.0, 1.0)
            if budget.record(it, total, float(c.mean()), float(c.min()), progress, should_stop):
                return budget.result(cancelled=it < total)
        return budget.result()
