"""D-Cubed: gradient-free guided sampling -- the cross-entropy method inside the LDM's reverse process.

Algorithm 1 of the paper, over normalised skill latents (one 15-latent trajectory per hand):

    z^b ~ N(0, I), b = 1..B;  C_best = inf
    for each reverse step i (N .. 1, or a strided subsequence of it):
        z_best  = the lowest-cost z^b (B rollouts, decoded by the VAE, one batched simulation)
        mu_i    = mu_theta(z_best, i)                     the LDM's posterior mean
        if cost(mu_i) < C_best: mu_best, C_best = mu_i, cost(mu_i)     (1 more rollout)
        z^b ~ N(mu_best, sigma_{i-1}^2 I)
    return decode(mu_best)

Every reverse step costs B + 1 rollouts. A strided schedule (K of the N trained steps, as in DDPM
respacing: the posterior of jumping from step tau_k to tau_{k-1}) keeps the number of rollouts small; it
is a parameter and is reported.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from .latents import latents_to_actions, latents_to_actions_torch


@dataclass
class DCubedConfig:
    samples: int = 8  # B: candidates per reverse step
    reverse_steps: int = 10  # K <= N: strided schedule (N = all trained steps)
    clip_x0: float | None = 3.0  # clamp predicted clean latents (normalised units)
    seed: int = 0
    # Algorithm 1 returns decode(mu_best); a candidate sample evaluated on the way can be better (its cost is
    # known, it is a rolled-out trajectory), so by default the lowest-cost trajectory evaluated is returned.
    # False = exactly the paper's return value.
    return_best_evaluated: bool = True
    # The ablation "with extra gradient guidance" (dcubed_grad): in the last `guide_fraction` of the reverse
    # steps the centre of the next samples is mu_best - guidance_scale * d cost / d mu_best, through the
    # decoder and the differentiable simulator (one gradient rollout per guided step). 0 = off (the paper).
    # False: mu_best is always the latest predicted mean, whatever its cost (no selection); with B = 1 the
    # sampler is then plain ancestral sampling of the LDM (a test checks it sample for sample).
    select: bool = True
    guidance_scale: float = 0.0
    guide_fraction: float = 0.5

    def guided(self, k: int, total: int) -> bool:
        """Whether reverse step k of `total` (1-based) guides the samples of the next step."""
        return self.guidance_scale > 0 and k < total and k > total - round(total * self.guide_fraction)

    def rollouts(self, total: int) -> int:
        """Rollouts of a run of `total` reverse steps: B + 1 each, plus one per guided step."""
        return total * (self.samples + 1) + sum(self.guided(k, total) for k in range(1, total + 1))

    def steps_for_budget(self, budget: int) -> int:
        """The most reverse steps whose rollouts fit the budget (at least 1)."""
        k = 1
        while self.rollouts(k + 1) <= budget:
            k += 1
        return k


@dataclass
class StepRecord:
    step: int  # 1..K
    diffusion_step: int  # tau_k
    evaluations: int  # rollouts so far
    best_cost: float  # cost of what would be returned now (C_best, or the best evaluated: see the config)
    current_cost: float  # cost of this step's predicted mean mu_i
    batch_best: float  # lowest cost among this step's B candidates
    elapsed_s: float
    total_steps: int = 0  # K
    improvement: float = 0.0  # max(0, 1 - best_cost / initial in-loop cost): a progress estimate


@dataclass
class Result:
    actions: np.ndarray  # (T, A) in [-1, 1]
    cost: float  # in-loop cost of `actions`
    evaluations: int
    history: list[StepRecord] = field(default_factory=list)
    cancelled: bool = False


def strided_schedule(alphas_cumprod: torch.Tensor, k: int):
    """The K diffusion steps to visit (descending) and, per step, the respaced posterior coefficients
    (coef_x0, coef_xt, variance) of p(z_{tau_{k-1}} | z_{tau_k})."""
    n = len(alphas_cumprod)
    k = max(1, min(int(k), n))
    taus = np.unique(np.round(np.linspace(0, n - 1, k)).astype(int))[::-1]
    abar = alphas_cumprod.double()
    coefs = []
    for j, t in enumerate(taus):
        a_t = abar[t]
        a_prev = abar[taus[j + 1]] if j + 1 < len(taus) else torch.tensor(1.0, dtype=torch.float64)
        beta = 1 - a_t / a_prev
        coefs.append(((a_prev.sqrt() * beta / (1 - a_t)).item(),
                      ((1 - a_prev) * (a_t / a_prev).sqrt() / (1 - a_t)).item(),
                      (beta * (1 - a_prev) / (1 - a_t)).item()))
    return [int(t) for t in taus], coefs


class DCubed:
    """Optimise one task problem with the skills' LDM; `problem` scores B candidates at once and
    `mean_problem` (one environment) scores the predicted means."""

    def __init__(self, skills, problem, mean_problem, cfg: DCubedConfig | None = None, grad_problem=None):
        self.skills, self.problem, self.mean_problem = skills, problem, mean_problem
        self.cfg = cfg or DCubedConfig()
        self.grad_problem = grad_problem  # a one-environment DifferentiableProblem, for the guided ablation
        if self.cfg.guidance_scale > 0 and grad_problem is None:
            raise ValueError("gradient guidance (guidance_scale > 0) needs a differentiable problem")
        if problem.n_envs != self.cfg.samples:
            raise ValueError(f"problem simulates {problem.n_envs} candidates, D-Cubed samples {self.cfg.samples}")
        self.n_hands = problem.spec.n_hands
        self.fixed_base = problem.spec.fixed_base
        if problem.horizon != skills.horizon:
            raise ValueError(f"task horizon {problem.horizon} != skill trajectory length {skills.horizon}")

    # latents are (B, hands, 15, Z); the LDM sees each hand's trajectory separately
    def _flat(self, z):
        return z.reshape(-1, *z.shape[2:])

    def _unflat(self, z):
        return z.reshape(-1, self.n_hands, *z.shape[1:])

    def actions(self, z: torch.Tensor) -> np.ndarray:
        """Latents (B, hands, 15, Z) -> actions (B, T, hands * A) for the problem's action contract."""
        return latents_to_actions(self.skills, z, self.fixed_base)

    @torch.no_grad()
    def run(self, progress=None, should_stop=None) -> Result:
        """Run the optimisation. `progress(record)` is called after every reverse step; `should_stop()`
        returning True ends it after the current step (the best so far is returned)."""
        cfg, sk = self.cfg, self.skills
        gen = torch.Generator(device=sk.device).manual_seed(cfg.seed)
        taus, coefs = strided_schedule(sk.ldm.alphas_cumprod, cfg.reverse_steps)
        shape = (cfg.samples, self.n_hands, sk.n_latents, sk.latent_dim)
        z = torch.randn(shape, generator=gen, device=sk.device)
        mu_best, c_best, evaluations = None, np.inf, 0
        best_z, best_evaluated = None, np.inf  # the lowest-cost latents evaluated, sample or mean
        history, start, cancelled = [], time.perf_counter(), False
        for k, (tau, (c_x0, c_xt, var)) in enumerate(zip(taus, coefs), start=1):
            costs = self.problem.evaluate(self.actions(z))
            evaluations += len(costs)
            z_best = z[int(np.argmin(costs))][None]
            x0 = sk.ldm.predict_x0(self._flat(z_best), tau, cfg.clip_x0)
            mu = self._unflat(c_x0 * x0 + c_xt * self._flat(z_best))
            cost_mu = float(self.mean_problem.evaluate(self.actions(mu))[0])
            evaluations += 1
            if cost_mu < c_best or not cfg.select:
                mu_best, c_best = mu, cost_mu
            for cand, c in ((z_best, float(np.min(costs))), (mu, cost_mu)):
                if c < best_evaluated:
                    best_z, best_evaluated = cand, c
            reported = best_evaluated if cfg.return_best_evaluated else c_best
            record = StepRecord(k, tau, evaluations, reported, cost_mu, float(np.min(costs)),
                                time.perf_counter() - start, len(taus),
                                max(0.0, 1.0 - reported / max(self.problem.d0_in_loop, 1e-12)))
            history.append(record)
            if progress is not None:
                progress(record)
            if should_stop is not None and should_stop():
                cancelled = k < len(taus)
                break
            noise = torch.randn(shape, generator=gen, device=sk.device)
            centre = mu_best
            if cfg.guided(k, len(taus)):
                centre = self._guided(mu_best)
                evaluations += 1
            z = centre + (var ** 0.5) * noise
        if cfg.return_best_evaluated:
            return Result(self.actions(best_z)[0], best_evaluated, evaluations, history, cancelled)
        return Result(self.actions(mu_best)[0], c_best, evaluations, history, cancelled)

    def _guided(self, mu: torch.Tensor) -> torch.Tensor:
        """mu - gamma * d cost(decode(mu)) / d mu, through the decoder and the differentiable simulator."""
        with torch.enable_grad():
            zg = mu.detach().requires_grad_(True)
            cost = self.grad_problem.costs(latents_to_actions_torch(self.skills, zg, self.fixed_base))
            grad, = torch.autograd.grad(cost.sum(), zg)
        return (zg - self.cfg.guidance_scale * grad).detach()

