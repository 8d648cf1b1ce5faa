"""The skill LDM with classifier guidance: ancestral sampling whose latents are pushed down the gradient
of the task cost in the second half of the reverse process (the paper's "LDM w/ classifier guidance").

Diffuser's guided sampling, with the simulator as the classifier: before each reverse step of the guided
part, z <- z - gamma * d cost(decode(z)) / dz, the gradient flowing through the skill decoder and the
differentiable simulator (gamma = 1e-4 in the paper). B samples are guided side by side; the lowest-cost
trajectory evaluated is returned. Each guided step costs B rollouts (forward + backward), the final
samples B more.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..dcubed import strided_schedule
from ..latents import latents_to_actions_torch
from .base import Budget


@dataclass
class LDMGuidanceConfig:
    samples: int = 0  # B; 0 = as many as the budget allows
    reverse_steps: int = 10  # strided schedule over the LDM's trained steps
    guidance_scale: float = 1e-4  # gamma
    guide_fraction: float = 0.5  # the last half of the reverse steps is guided
    clip_x0: float | None = 3.0
    budget: int = 90
    seed: int = 0

    def guided_steps(self) -> int:
        return int(round(self.reverse_steps * self.guide_fraction))

    def batch_size(self) -> int:
        """B for this budget: every guided step and the final evaluation cost B rollouts each."""
        return int(self.samples) or max(1, int(self.budget) // (self.guided_steps() + 1))


class LDMGuidance:
    differentiable = True  # make_plan gives it a DifferentiableProblem

    def __init__(self, problem, cfg: LDMGuidanceConfig | None = None, skills=None):
        if skills is None:
            raise ValueError("the guided LDM needs the skills (LDM and decoder)")
        self.problem, self.cfg, self.skills = problem, cfg or LDMGuidanceConfig(), skills
        self.B = self.cfg.batch_size()
        if problem.n_envs != self.B:
            raise ValueError(f"problem simulates {problem.n_envs} samples, the guided LDM draws {self.B}")
        if self.B * (self.cfg.guided_steps() + 1) > self.cfg.budget:
            raise ValueError(f"{self.B} samples x ({self.cfg.guided_steps()} guided steps + 1) exceed the budget "
                             f"of {self.cfg.budget} rollouts")
        self.n_hands, self.fixed_base = problem.spec.n_hands, problem.spec.fixed_base

    def _actions(self, z):
        return latents_to_actions_torch(self.skills, z, self.fixed_base)

    def run(self, progress=None, should_stop=None):
        cfg, sk, prob = self.cfg, self.skills, self.problem
        budget = Budget(prob, cfg.budget)
        gen = torch.Generator(device=sk.device).manual_seed(cfg.seed)
        taus, coefs = strided_schedule(sk.ldm.alphas_cumprod, cfg.reverse_steps)
        shape = (self.B, self.n_hands, sk.n_latents, sk.latent_dim)
        z = torch.randn(shape, generator=gen, device=sk.device)
        first_guided = len(taus) - cfg.guided_steps()
        total = cfg.guided_steps() + 1
        it = 0
        for k, (tau, (c_x0, c_xt, var)) in enumerate(zip(taus, coefs)):
            if k >= first_guided:  # guidance: one gradient step on the cost of the decoded latents
                z = z.detach().requires_grad_(True)
                actions = self._actions(z)
                costs = prob.costs(actions)
                grad, = torch.autograd.grad(costs.sum(), z)
                costs = costs.detach()
                budget.charge(actions.detach().double().numpy(), costs.double().numpy())
                z = (z - cfg.guidance_scale * grad).detach()
                it += 1
                if budget.record(it, total, float(costs.mean()), float(costs.min()), progress, should_stop, tau):
                    return budget.result(cancelled=True)
            with torch.no_grad():
                flat = z.reshape(-1, *shape[2:])
                x0 = sk.ldm.predict_x0(flat, tau, cfg.clip_x0)
                z = (c_x0 * x0 + c_xt * flat).reshape(shape)
                if k + 1 < len(taus):
                    z = z + (var ** 0.5) * torch.randn(shape, generator=gen, device=sk.device)
        with torch.no_grad():
            actions = self._actions(z).double().numpy()
        costs = budget.evaluate(actions)
        budget.record(total, total, float(costs.mean()), float(costs.min()), progress, None, 0)
        return budget.result()
