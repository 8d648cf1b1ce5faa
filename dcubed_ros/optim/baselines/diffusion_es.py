"""Diffusion-ES (Yang et al. 2024) with the skills' LDM: evolutionary search whose mutation is a truncated
forward-then-reverse diffusion.

    population z^1..P: full reverse diffusion from N(0, I) (strided to `init_steps` of the N trained steps)
    roll out the decoded population                                             (P rollouts)
    for generation g = 1..G  (G = budget // P - 1):
        select: resample P members with replacement, p_j = softmin(S_j; temperature)
        mutate: n_g = linspace(max_truncation, min_truncation, G)[g];
                z <- q(z_{n_g - 1} | z_0 = z) (forward jump), then the last n_g reverse steps n_g-1 .. 0
        roll out the mutated population                                         (P rollouts)
    return the best trajectory found over all generations

With `screen` (base.ScreenSettings, D-Cubed's option given alike) the initial population is drawn
screened_count() large and rolled out on the screening simulator; generation 1 selects its P members from all
of them by those costs, and the screen_keep best are rolled out for real.

With `first_second_ldm` (and a `second_ldm`: the same VAE, other play) the last that many members of the
initial population are the second LDM's samples, and every member's later mutations are carried by the LDM
that drew its first ancestor: the two LDMs are one mixture prior, as D-Cubed's first_second_ldm with
follow_best_prior makes them. Each member is held in its own LDM's normalised units (both share one noise
schedule, so a diffusion step is the same formula in either) and read in the LDM's units to be decoded.

Returning the best so far rather than the last population's best follows the D-Cubed paper's appendix. The
truncation 10 -> 1 of 200 steps is the original's 5 -> 1 of 100. Deviation: the original diffuses raw
action trajectories; no raw-action diffusion model is trained here, so this runs over the same skill LDM
as D-Cubed (one skill trajectory per hand), which can only help it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ...skills.pretrained import ReframedLDM
from ..dcubed import SECOND_LDM_STREAM, stream_seed, strided_schedule
from ..latents import coupled_indices, latents_to_actions, mirrors_second_hand
from .base import Budget, ScreenSettings, check_screen_problem, softmin_weights
from .rounds import SecondPriorRounds


@dataclass
class DiffusionESConfig(ScreenSettings, SecondPriorRounds):
    samples: int = 8  # population P (one batched rollout per generation)
    init_steps: int = 20  # reverse steps of the initial full diffusion (strided)
    max_truncation: int = 10  # diffusion steps renoised/denoised in the first generation ...
    min_truncation: int = 1  # ... down to this in the last
    temperature: float = 0.1  # selection softmin, relative to the population's cost spread
    clip_x0: float | None = 3.0
    budget: int = 90
    run_budget: int = 0  # a budget of several of these runs in independent rounds, the best kept (rounds.py)
    seed: int = 0
    coupled_hands: float = 0.0  # two-hand tasks: share of the population whose hands share one mirrored trajectory
    # of the initial population (drawn, or screened), this many (the last ones) are the second LDM's samples;
    # each member's mutations are carried by the LDM its first ancestor came from (module doc)
    first_second_ldm: int = 0

    def __post_init__(self):
        if self.first_second_ldm < 0:
            raise ValueError(f"diffusion_es: first_second_ldm must be >= 0 (got {self.first_second_ldm})")
        if self.first_second_ldm and self.second_ldm_rounds:
            raise ValueError("diffusion_es: first_second_ldm (a share of every run's population) and "
                             "second_ldm_rounds (whole rounds of the second LDM) are two ways to use it: choose one")

    def uses_second_ldm(self) -> bool:
        return bool(self.first_second_ldm or self.second_ldm_rounds)


class DiffusionES:
    def __init__(self, problem, cfg: DiffusionESConfig | None = None, skills=None, screen_problem=None,
                 second_ldm=None):
        if skills is None:
            raise ValueError("Diffusion-ES needs the skills (LDM and VAE)")
        self.problem, self.cfg, self.skills = problem, cfg or DiffusionESConfig(), skills
        if self.cfg.first_second_ldm and second_ldm is None:
            raise ValueError("diffusion_es: first_second_ldm draws from a second LDM; none was given (second_ldm)")
        # the second LDM (Skills over the same VAE), read in the LDM's units; None without a share
        self.second = ReframedLDM(second_ldm.ldm, skills.ldm) if self.cfg.first_second_ldm else None
        if problem.n_envs != self.cfg.samples:
            raise ValueError(f"problem simulates {problem.n_envs} candidates, Diffusion-ES samples {self.cfg.samples}")
        if problem.horizon != skills.horizon:
            raise ValueError(f"task horizon {problem.horizon} != skill trajectory length {skills.horizon}")
        check_screen_problem(self.cfg, screen_problem)
        self.screen_problem = screen_problem
        self.n_hands, self.fixed_base = problem.spec.n_hands, problem.spec.fixed_base
        self.mirror = mirrors_second_hand(self.cfg.coupled_hands, self.n_hands, self.fixed_base)

    def _couple(self, z):
        """The coupled members' second hand takes the first hand's latents (z flat: (P * hands, 15, Z))."""
        if self.mirror:
            zz = self._members(z)
            idx = coupled_indices(len(zz), self.cfg.coupled_hands)
            zz[idx, 1] = zz[idx, 0]
        return z

    def _shape(self, members: int | None = None):
        return ((members or self.cfg.samples) * self.n_hands, self.skills.n_latents, self.skills.latent_dim)

    def _members(self, z):
        return z.reshape(-1, self.n_hands, *z.shape[1:])

    def _denoise(self, z, steps, gen, second=None):
        """Ancestral reverse steps over (P * hands, 15, Z): `steps` is [(tau, (c_x0, c_xt, var)), ...]. The
        members flagged in `second` (P,) are in the second LDM's own units and step with it."""
        ldm = self.skills.ldm
        rows = None if second is None or not bool(second.any()) else second.repeat_interleave(self.n_hands)
        for tau, (c_x0, c_xt, var) in steps:
            if rows is None:
                x0 = ldm.predict_x0(z, tau, self.cfg.clip_x0)
            else:
                x0 = torch.empty_like(z)
                x0[~rows] = ldm.predict_x0(z[~rows], tau, self.cfg.clip_x0)
                x0[rows] = self.second.ldm.predict_x0(z[rows], tau, self.cfg.clip_x0)
            z = c_x0 * x0 + c_xt * z
            if var > 1e-12:
                z = z + var ** 0.5 * torch.randn(z.shape, generator=gen, device=z.device)
            z = self._couple(z)
        return z

    def _in_ldm_units(self, z, second):
        """The population z in the LDM's normalised units: the second LDM's members (second, (P,)) moved there."""
        if second is None or not bool(second.any()):
            return z
        zz = self._members(z).clone()
        zz[second] = self.second.to_frame(zz[second])
        return zz.reshape(z.shape)

    def _actions(self, z, second=None):
        return latents_to_actions(self.skills, self._members(self._in_ldm_units(z, second)), self.fixed_base,
                                  self.mirror)

    def _evaluate(self, budget, z, second=None):
        return budget.evaluate(self._actions(z, second))

    def _screened_start(self, budget, z, second):
        """The screened initial population z (screened_count() members): its screening costs select
        generation 1's parents; the screen_keep lowest are rolled out for real (their costs are recorded)."""
        cfg = self.cfg
        screened, keep = budget.screen(self.screen_problem, self._actions(z, second), cfg.screen_cost, cfg.screen_keep)
        keep = torch.as_tensor(keep)
        return screened, self._evaluate(budget, self._members(z)[keep].reshape(-1, *z.shape[1:]), second[keep])

    def _second_samples(self, z, second, taus, coefs):
        """The initial population z with its members flagged in `second` replaced by the second LDM's samples
        (the same strided reverse process, from a generator of their own), in that LDM's own units."""
        n = int(second.sum())
        gen = torch.Generator(device=self.skills.device).manual_seed(stream_seed(self.cfg.seed, SECOND_LDM_STREAM))
        noise = torch.randn((n * self.n_hands, *z.shape[1:]), generator=gen, device=z.device)
        zz = self._members(z).clone()
        zz[second] = self._members(noise)
        z = self._couple(zz.reshape(z.shape))
        only_second = torch.ones(len(second), dtype=torch.bool)
        drawn = self._members(self._denoise(z, list(zip(taus, coefs)), gen, only_second))
        zz = self._members(z).clone()
        zz[second] = drawn[second]
        return self._couple(zz.reshape(z.shape))

    @torch.no_grad()
    def run(self, progress=None, should_stop=None):
        cfg, ldm = self.cfg, self.skills.ldm
        gen = torch.Generator(device=self.skills.device).manual_seed(cfg.seed)
        rng = np.random.default_rng(cfg.seed)
        budget = Budget(self.problem, cfg.budget)
        generations = budget.batches_left - 1
        taus, coefs = strided_schedule(ldm.alphas_cumprod, cfg.init_steps)
        first = cfg.screened_count() or cfg.samples
        z = self._denoise(self._couple(torch.randn(self._shape(first), generator=gen, device=self.skills.device)),
                          list(zip(taus, coefs)), gen)
        second = torch.zeros(first, dtype=torch.bool)  # which members the second LDM drew (its units)
        if self.second is not None:
            second[first - min(cfg.first_second_ldm, first):] = True
            z = self._second_samples(z, second, taus, coefs)
        if first == cfg.samples:
            costs = real = self._evaluate(budget, z, second)
        else:
            costs, real = self._screened_start(budget, z, second)
            generations = budget.batches_left  # what the screen left (it costs less than a whole batch)
        total = generations + 1
        if budget.record(1, total, float(np.mean(real)), real.min(), progress, should_stop, diffusion_step=taus[0]):
            return budget.result(cancelled=total > 1)
        full = strided_schedule(ldm.alphas_cumprod, ldm.n_steps)  # every trained step, descending
        truncations = np.linspace(cfg.max_truncation, cfg.min_truncation, max(generations, 1)).astype(int)
        for g in range(generations):
            n = int(np.clip(truncations[g], 1, ldm.n_steps))
            idx = torch.as_tensor(rng.choice(len(costs), cfg.samples, p=softmin_weights(costs, cfg.temperature)))
            z, second = self._members(z)[idx].reshape(self._shape()), second[idx]
            noise = torch.randn(z.shape, generator=gen, device=z.device)
            z = self._couple(ldm.q_sample(z, n - 1, noise))  # one schedule: the same jump in either LDM's units
            # the last n steps of the full schedule: n-1 .. 0, each the one-step posterior
            z = self._denoise(z, list(zip(full[0][-n:], full[1][-n:])), gen, second)
            costs = self._evaluate(budget, z, second)
            if budget.record(g + 2, total, float(np.mean(costs)), costs.min(), progress, should_stop, n):
                return budget.result(cancelled=g + 2 < total)
        return budget.result()
