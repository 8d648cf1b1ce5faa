"""Skill latents -> actions in a task's action contract, shared by every optimiser over skill latents."""
from __future__ import annotations

import numpy as np
import torch

from ..hand import NUM_JOINTS


def latents_to_actions(skills, z: torch.Tensor, fixed_base: bool) -> np.ndarray:
    """Normalised latents (B, hands, 15, Z) -> actions (B, T, hands * A): one skill trajectory decoded per
    hand, the hands' actions concatenated; a fixed-base task keeps only the 16 joint actions of each hand."""
    with torch.no_grad():
        a = latents_to_actions_torch(skills, z, fixed_base)
    return a.cpu().numpy().astype(np.float64)


def latents_to_actions_torch(skills, z: torch.Tensor, fixed_base: bool) -> torch.Tensor:
    """`latents_to_actions` as a torch function of z (differentiable when gradients are enabled)."""
    n_hands = z.shape[1]
    a = skills.decode_differentiable(z.reshape(-1, *z.shape[2:]))  # (B * hands, T, 22)
    if fixed_base:
        a = a[..., :NUM_JOINTS]
    a = a.reshape(z.shape[0], n_hands, a.shape[1], a.shape[2]).permute(0, 2, 1, 3)
    return a.reshape(z.shape[0], a.shape[1], -1)
