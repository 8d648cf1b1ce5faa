"""Skill latents -> actions in a task's action contract, shared by every optimiser over skill latents."""
from __future__ import annotations

import numpy as np
import torch

from ..hand import NUM_JOINTS


# A reflection across a plane x = const, in the action contract: the wrist's x translation and the y and z
# components of its rotation vector (a pseudovector) change sign; the finger joints move as they are.
MIRROR_X = torch.ones(NUM_JOINTS + 6)
MIRROR_X[[NUM_JOINTS, NUM_JOINTS + 4, NUM_JOINTS + 5]] = -1.0


def coupled_indices(n: int, share: float) -> list[int]:
    """Which of n candidates drive both hands by one trajectory (the second hand mirrored): `share` of them,
    spread evenly (every optimiser's `coupled_hands`)."""
    return [b for b in range(n) if int((b + 1) * share + 1e-9) > int(b * share + 1e-9)]


def mirrors_second_hand(share: float, n_hands: int, fixed_base: bool) -> bool:
    """Whether a run reads the second hand's motion mirrored: some candidates couple two free-base hands."""
    return share > 0 and n_hands == 2 and not fixed_base


def latents_to_actions(skills, z: torch.Tensor, fixed_base: bool, mirror_second: bool = False) -> np.ndarray:
    """Normalised latents (B, hands, 15, Z) -> actions (B, T, hands * A): one skill trajectory decoded per
    hand, the hands' actions concatenated; a fixed-base task keeps only the 16 joint actions of each hand.
    `mirror_second`: the second hand's skills are read in the mirror image of the first hand's frame (across
    the plane x = const the two-hand tasks place their hands symmetrically about), so the same latents make
    both hands move towards each other, or both away."""
    with torch.no_grad():
        a = latents_to_actions_torch(skills, z, fixed_base, mirror_second)
    return a.cpu().numpy().astype(np.float64)


def latents_to_actions_torch(skills, z: torch.Tensor, fixed_base: bool, mirror_second: bool = False) -> torch.Tensor:
    """`latents_to_actions` as a torch function of z (differentiable when gradients are enabled)."""
    n_hands = z.shape[1]
    a = skills.decode_differentiable(z.reshape(-1, *z.shape[2:]))  # (B * hands, T, 22)
    a = a.reshape(z.shape[0], n_hands, a.shape[1], a.shape[2])
    if mirror_second and n_hands == 2:
        a = torch.stack([a[:, 0], a[:, 1] * MIRROR_X.to(a)], dim=1)
    if fixed_base:
        a = a[..., :NUM_JOINTS]
    a = a.permute(0, 2, 1, 3)
    return a.reshape(z.shape[0], a.shape[1], -1)
