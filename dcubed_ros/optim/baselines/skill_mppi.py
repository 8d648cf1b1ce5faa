"""Skill-based MPPI: the MPPI update of `mppi.py` over the skill trajectory instead of raw actions.

The parameters are one skill trajectory per hand, 15 normalised latents (the LDM's units; the VAE prior is
about N(0, I) there), starting at the prior mean 0. The horizon is 15 skills -- the whole 150-step task, so
every iteration perturbs every latent (the window cannot recede further). Candidates are decoded by the
skill VAE as D-Cubed decodes its samples; there is no diffusion prior, the latents are only clipped to
+-latent_clip. `coupled_hands` couples a share of the candidates' two hands as MPPI's does, in latent space.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..latents import latents_to_actions
from .base import ScreenSettings
from .mppi import MPPI
from .rounds import SecondPriorRounds


@dataclass
class SkillMPPIConfig(ScreenSettings, SecondPriorRounds):
    samples: int = 30
    horizon: int = 15  # skills (15 x 10 = 150 env steps)
    noise_sigma: float = 1.0  # in normalised latent units
    temperature: float = 0.1
    budget: int = 90
    run_budget: int = 0  # a budget of several of these runs in independent rounds, the best kept (rounds.py)
    seed: int = 0
    latent_clip: float = 3.0
    coupled_hands: float = 0.0


class SkillMPPI(MPPI):
    def __init__(self, problem, cfg: SkillMPPIConfig | None = None, skills=None, screen_problem=None):
        if skills is None:
            raise ValueError("skill-based MPPI needs the skills (VAE) to decode latents")
        super().__init__(problem, cfg or SkillMPPIConfig(), skills, screen_problem)
        self.bound = self.cfg.latent_clip
        self.n_hands, self.fixed_base = problem.spec.n_hands, problem.spec.fixed_base
        if problem.horizon != skills.horizon:
            raise ValueError(f"task horizon {problem.horizon} != skill trajectory length {skills.horizon}")

    def nominal(self) -> np.ndarray:  # (15, hands, Z): the sequence axis first, for the windows
        return np.zeros((self.skills.n_latents, self.n_hands, self.skills.latent_dim))

    def decode(self, theta: np.ndarray) -> np.ndarray:
        z = torch.as_tensor(theta.transpose(0, 2, 1, 3), dtype=torch.float32, device=self.skills.device)
        return latents_to_actions(self.skills, z, self.fixed_base, self.mirror)

    def couple(self, cand: np.ndarray) -> np.ndarray:
        """The coupled candidates' second hand follows the first hand's skill latents (decoded mirrored)."""
        if self.mirror:
            idx = self.coupled(len(cand))
            cand[idx, :, 1] = cand[idx, :, 0]
        return cand
