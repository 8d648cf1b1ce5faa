"""The skill LDM with classifier guidance: ancestral sampling whose latents are pushed down the gradient
of the task cost in the second half of the reverse process (the paper's "LDM w/ classifier guidance").

Diffuser's guided sampling, with the simulator as the classifier: before each reverse step of the guided
part, z <- z - gamma * d cost(decode(z)) / dz, the gradient flowing through the skill decoder and the
differentiable simulator (gamma = 1e-4 in the paper). B samples are guided side by side; the lowest-cost
trajectory evaluated is returned. Each guided step costs B gradient rollouts (forward + backward, charged
`gradient_cost` plain rollouts each), the final samples B plain ones. Several runs of a task can share one batch (`run_lanes`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..dcubed import strided_schedule
from ..latents import latents_to_actions_torch
from .base import charge_lanes, lane_budgets
from .resume import GroupState, fingerprint


@dataclass
class LDMGuidanceConfig:
    samples: int = 0  # B; 0 = as many as the budget allows
    reverse_steps: int = 10  # strided schedule over the LDM's trained steps
    guidance_scale: float = 1e-4  # gamma
    guide_fraction: float = 0.5  # the last half of the reverse steps is guided
    clip_x0: float | None = 3.0
    budget: int = 90
    seed: int = 0
    gradient_cost: float = 1.0  # plain rollouts per gradient rollout (optim.gradient_rollout_cost)

    def guided_steps(self) -> int:
        """The last guide_fraction of the reverse steps, or as many as the budget pays for with one sample
        (each costs gradient_cost, the final evaluation 1)."""
        wanted = int(round(self.reverse_steps * self.guide_fraction))
        return max(0, min(wanted, int((int(self.budget) - 1) / self.gradient_cost + 1e-9)))

    def rollouts_per_sample(self) -> float:
        """Every guided step costs one gradient rollout per sample, the final evaluation one plain rollout."""
        return self.guided_steps() * self.gradient_cost + 1

    def batch_size(self) -> int:
        """B for this budget (samples: 0): as many as pay for every guided step and the final evaluation."""
        return int(self.samples) or max(1, int(int(self.budget) / self.rollouts_per_sample() + 1e-9))


class LDMGuidance:
    differentiable = True  # make_plan gives it a DifferentiableProblem

    def __init__(self, problem, cfg: LDMGuidanceConfig | None = None, skills=None):
        if skills is None:
            raise ValueError("the guided LDM needs the skills (LDM and decoder)")
        self.problem, self.cfg, self.skills = problem, cfg or LDMGuidanceConfig(), skills
        self.B = self.cfg.batch_size()
        if problem.n_envs != self.B:
            raise ValueError(f"problem simulates {problem.n_envs} samples, the guided LDM draws {self.B}")
        if self.B * self.cfg.rollouts_per_sample() > self.cfg.budget + 1e-9:
            raise ValueError(f"{self.B} samples x ({self.cfg.guided_steps()} guided steps x {self.cfg.gradient_cost:g} "
                             f"+ 1) exceed the budget of {self.cfg.budget} rollouts")
        self.n_hands, self.fixed_base = problem.spec.n_hands, problem.spec.fixed_base

    def _actions(self, z):
        return latents_to_actions_torch(self.skills, z, self.fixed_base)

    def run(self, progress=None, should_stop=None):
        return self.run_lanes([self.cfg.seed], progress, should_stop)[0]

    def run_lanes(self, seeds, progress=None, should_stop=None, state_path=None) -> list:
        """One guided sampling per lane of the problem (DifferentiableProblem(lane_goals=...)), lane l from seed
        seeds[l] with a budget of its own, all lanes' samples in one batch: each lane draws its noise from its
        own generator and the lanes' rollouts and costs do not mix, so each run is the one it gives alone.
        `state_path`: saved after every reverse step and carried on from if it is there (GroupState)."""
        cfg, sk, prob = self.cfg, self.skills, self.problem
        budgets = lane_budgets(prob, cfg.budget, seeds, cfg.gradient_cost)
        gens = [torch.Generator(device=sk.device).manual_seed(int(seed)) for seed in seeds]
        shape = (self.B, self.n_hands, sk.n_latents, sk.latent_dim)  # per lane

        def noise():
            return torch.cat([torch.randn(shape, generator=g, device=sk.device) for g in gens])

        taus, coefs = strided_schedule(sk.ldm.alphas_cumprod, cfg.reverse_steps)
        z = noise()
        first_guided = len(taus) - cfg.guided_steps()
        total = cfg.guided_steps() + 1
        it, start_at = 0, 0
        group = GroupState(state_path, fingerprint(self, seeds))
        saved = group.load()
        if saved is not None:  # the reverse steps before saved["next_step"] are done; z and the noise carry on
            start_at, it, z = saved["next_step"], saved["iteration"], saved["z"].to(sk.device)
            for g, state in zip(gens, saved["generators"]):
                g.set_state(state)
            for budget, state in zip(budgets, saved["budgets"]):
                budget.restore(state)
        for k, (tau, (c_x0, c_xt, var)) in enumerate(zip(taus, coefs)):
            if k < start_at:
                continue
            stop = False
            if k >= first_guided:  # guidance: one gradient step on the cost of the decoded latents
                for budget in budgets:
                    budget.check(self.B, gradient=True)
                z = z.detach().requires_grad_(True)
                actions = self._actions(z)
                costs = prob.costs(actions)
                grad, = torch.autograd.grad(costs.sum(), z)
                z = (z - cfg.guidance_scale * grad).detach()
                it += 1
                stop = charge_lanes(budgets, actions.detach().double().numpy(), costs.detach().double().numpy(), it,
                                    total, progress, should_stop, tau, gradient=True)
            with torch.no_grad():
                flat = z.reshape(-1, *shape[2:])
                x0 = sk.ldm.predict_x0(flat, tau, cfg.clip_x0)
                z = (c_x0 * x0 + c_xt * flat).reshape(z.shape)
                if k + 1 < len(taus):
                    z = z + (var ** 0.5) * noise()
            group.save({"next_step": k + 1, "iteration": it, "z": z.detach().cpu(),
                        "generators": [g.get_state() for g in gens], "budgets": [b.state() for b in budgets]})
            if stop:
                return [b.result(cancelled=True) for b in budgets]
        for budget in budgets:
            budget.check(self.B)
        with torch.no_grad():
            actions = np.clip(self._actions(z).double().numpy(), -1.0, 1.0)
        charge_lanes(budgets, actions, prob.evaluate(actions), total, total, progress, None, 0)
        return [b.result() for b in budgets]
