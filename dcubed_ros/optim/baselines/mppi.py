"""MPPI (Williams et al. 2017) as a trajectory optimiser whose cost exists only after a full rollout.

The nominal action sequence U (T, A) starts at zero (no motion). Iteration k of K = budget // samples
optimises a window of `horizon` steps starting at s_k, the K windows receding evenly over the task horizon
(s_k = round(k (T - horizon) / (K - 1))); steps before the window keep what earlier windows made of them,
steps after it their nominal value. Each iteration:

    eps_j ~ N(0, noise_sigma^2 I) over the window, j = 1..samples-1;  eps_0 = 0 (the nominal itself)
    candidates U + eps_j, clipped to [-1, 1] (eps_j recomputed after clipping), rolled out in one batch
    w_j = softmin(S_j; temperature relative to the batch's cost spread)
    U[window] += sum_j w_j eps_j

With `coupled_hands` (two-hand tasks) that share of the perturbed candidates drive the second hand as the
mirror image of the first (D-Cubed's option of the same name, given to every method alike). With `screen`
(base.ScreenSettings, D-Cubed's option given alike) the first iteration draws screened_count() candidates,
its update weighs their screening costs, and its screen_keep best are rolled out for real.
The result is the lowest-cost sequence ever rolled out (its cost is known exactly). No control-cost term
(lambda u^T Sigma^-1 eps) is added: the task cost is the only objective, as for every method here.
`SkillMPPI` runs the same update over skill latents.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..latents import MIRROR_X, coupled_indices, mirrors_second_hand
from .base import Budget, ScreenSettings, check_screen_problem, softmin_weights


@dataclass
class MPPIConfig(ScreenSettings):
    samples: int = 30  # candidates per iteration (one batched rollout)
    horizon: int = 15  # window length in env steps
    noise_sigma: float = 0.5  # std of the action perturbations (actions are in [-1, 1])
    temperature: float = 0.1  # lambda, relative to the batch's cost spread
    budget: int = 90  # simulator rollouts
    run_budget: int = 0  # a budget of several of these runs in independent rounds, the best kept (rounds.py)
    seed: int = 0
    coupled_hands: float = 0.0  # two-hand tasks: share of the perturbed candidates whose hands mirror each other


class MPPI:
    bound = 1.0  # parameters are clipped to [-bound, bound]

    def __init__(self, problem, cfg: MPPIConfig | None = None, skills=None, screen_problem=None):
        self.problem, self.cfg, self.skills = problem, cfg or MPPIConfig(), skills
        if problem.n_envs != self.cfg.samples:
            raise ValueError(f"problem simulates {problem.n_envs} candidates, MPPI samples {self.cfg.samples}")
        check_screen_problem(self.cfg, screen_problem)
        self.screen_problem = screen_problem
        spec = problem.spec
        self.mirror = mirrors_second_hand(self.cfg.coupled_hands, spec.n_hands, spec.fixed_base)

    def coupled(self, n: int) -> list[int]:
        """Which of a batch of n candidates couple the hands: that share of the perturbed ones (0 is the nominal)."""
        return [b + 1 for b in coupled_indices(n - 1, self.cfg.coupled_hands)]

    # the parameter sequence (L, ...) that MPPI perturbs, and how it becomes actions (B, T, A)
    def nominal(self) -> np.ndarray:
        return np.zeros((self.problem.horizon, self.problem.action_dim))

    def decode(self, theta: np.ndarray) -> np.ndarray:
        return theta

    def couple(self, cand: np.ndarray) -> np.ndarray:
        """The coupled candidates' second hand does the mirror image of the first's (raw actions)."""
        if self.mirror:
            A = cand.shape[-1] // 2
            idx = self.coupled(len(cand))
            cand[idx, :, A:] = cand[idx, :, :A] * MIRROR_X.numpy()
        return cand

    def windows(self, iterations: int, length: int) -> list[int]:
        h = min(self.cfg.horizon, length)
        if iterations <= 1:
            return [0] * iterations
        return [int(round(k * (length - h) / (iterations - 1))) for k in range(iterations)]

    def run(self, progress=None, should_stop=None):
        cfg = self.cfg
        rng = np.random.default_rng(cfg.seed)
        budget = Budget(self.problem, cfg.budget)
        U = self.nominal()
        h = min(cfg.horizon, len(U))
        starts = self.windows(budget.batches_left, len(U))
        cancelled = False
        for k, s in enumerate(starts, start=1):
            n = (cfg.screened_count() if k == 1 else 0) or cfg.samples
            eps = np.zeros((n, len(U)) + U.shape[1:])
            eps[1:, s:s + h] = rng.normal(0.0, cfg.noise_sigma, (n - 1, h) + U.shape[1:])
            cand = self.couple(np.clip(U[None] + eps, -self.bound, self.bound))
            eps = cand - U[None]
            if n == cfg.samples:
                costs = weighed = budget.evaluate(self.decode(cand))
            else:  # the screened first iteration: the update weighs the screening costs, the best go on for real
                weighed, keep = budget.screen(self.screen_problem, self.decode(cand), cfg.screen_cost, cfg.screen_keep)
                costs = budget.evaluate(self.decode(cand[keep]))
            U = U + np.tensordot(softmin_weights(weighed, cfg.temperature), eps, axes=1)
            # costs[0]: the nominal's cost (screened: the best screened one's, the nominal is not rolled out for real)
            if budget.record(k, len(starts), costs[0], costs.min(), progress, should_stop, diffusion_step=s):
                cancelled = k < len(starts)
                break
        return budget.result(cancelled)
