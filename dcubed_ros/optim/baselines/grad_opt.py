"""Gradient-based trajectory optimisation through the differentiable simulator (the paper's Grad TrajOpt).

PlasticineLab's solver: the action sequence itself is the parameter, initialised near zero
(U(-1e-4, 1e-4)), optimised by Adam with learning rate 0.1 on the task cost, clipped to [-1, 1] after every
step, and the lowest-cost sequence seen is returned. Each iteration is one forward and one backward pass of
every trajectory, charged `gradient_cost` plain rollouts per trajectory (the profile's
optim.gradient_rollout_cost, measured by bench/bench_gradients.py), so its budget is the same simulator compute
as a gradient-free method's.

A step that leaves every action where it was (the gradient exactly zero and Adam without momentum, as when
the hand never touches the dough: no contact, no gradient) is a fixed point: every later iteration would
roll out the same sequence again, so the run stops there with what the whole budget would have given (its
row counts the rollouts it did spend).
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import torch

from .base import charge_lanes, lane_budgets
from .resume import GroupState, fingerprint


@dataclass
class GradOptConfig:
    samples: int = 1  # trajectories optimised side by side (independent Adam runs from different inits)
    lr: float = 0.1
    init_scale: float = 1e-4
    budget: int = 90  # plain rollouts; one iteration costs samples x gradient_cost
    seed: int = 0
    gradient_cost: float = 1.0  # plain rollouts per gradient rollout (optim.gradient_rollout_cost)


class GradOpt:
    differentiable = True  # make_plan gives it a DifferentiableProblem

    def __init__(self, problem, cfg: GradOptConfig | None = None, skills=None):
        self.problem, self.cfg = problem, cfg or GradOptConfig()
        if problem.n_envs != self.cfg.samples:
            raise ValueError(f"problem simulates {problem.n_envs} trajectories, the optimiser has {self.cfg.samples}")

    def run(self, progress=None, should_stop=None):
        return self.run_lanes([self.cfg.seed], progress, should_stop)[0]

    def run_lanes(self, seeds, progress=None, should_stop=None, state_path=None) -> list:
        """One optimisation per lane of the problem (DifferentiableProblem(lane_goals=...)), lane l from seed
        seeds[l], each with a budget of its own, all in one batched simulation: the same runs as one at a time
        (Adam is elementwise and the lanes' rollouts and costs do not mix), for the price of a larger batch.
        `state_path`: saved after every iteration and carried on from if it is there (GroupState)."""
        cfg, prob = self.cfg, self.problem
        S = cfg.samples
        budgets = lane_budgets(prob, cfg.budget, seeds, cfg.gradient_cost)
        init = [torch.rand((S, prob.horizon, prob.action_dim), generator=torch.Generator().manual_seed(int(seed)),
                           dtype=torch.float64) * 2 - 1 for seed in seeds]
        actions = (torch.cat(init) * cfg.init_scale).requires_grad_(True)
        opt = torch.optim.Adam([actions], lr=cfg.lr)
        total = budgets[0].gradient_batches_left
        if total < 1:
            raise ValueError(f"grad_opt: a budget of {cfg.budget} rollouts does not pay for one iteration of {S} "
                             f"gradient rollouts at {cfg.gradient_cost:g} each")
        group = GroupState(state_path, fingerprint(self, seeds))
        saved, done = group.load(), 0
        if saved is not None:
            done = saved["iteration"]
            with torch.no_grad():
                actions.copy_(saved["actions"])
            opt.load_state_dict(saved["adam"])
            for budget, state in zip(budgets, saved["budgets"]):
                budget.restore(state)
        for it in range(done + 1, total + 1):
            for budget in budgets:
                budget.check(S, gradient=True)
            costs = prob.costs(actions)
            opt.zero_grad()
            costs.sum().backward()
            current = actions.detach().numpy().copy()
            c = costs.detach().double().numpy()
            opt.step()
            with torch.no_grad():
                actions.clamp_(-1.0, 1.0)
            fixed_point = np.array_equal(actions.detach().numpy(), current)
            stop = charge_lanes(budgets, current, c, it, total, progress, should_stop, gradient=True)
            group.save({"iteration": it, "actions": actions.detach().clone(), "adam": opt.state_dict(),
                        "budgets": [b.state() for b in budgets]})
            if fixed_point and it < total:
                warnings.warn(f"grad_opt stopped at iteration {it}/{total}: the gradient is zero and the actions "
                              f"no longer change, so the rest of the budget would repeat the same rollout")
                return [b.result() for b in budgets]
            if stop:
                return [b.result(cancelled=it < total) for b in budgets]
        return [b.result() for b in budgets]
