"""A diffusion model over raw action trajectories: the paper's "D-Cubed without skills" ablation.

The same LatentDiffusion network (ldm.py: transformer, cosine schedule of N = 200 steps, x0 prediction,
`posterior`) as the skill LDM, but its 15 tokens are raw actions instead of skill latents: the 150 x 22
action trajectory of one hand is cut into 15 chunks of `chunk` = 10 consecutive steps, each flattened
step-major to a token of 10 x 22 = 220 numbers (token k = actions[10k:10k + 10].reshape(220)). Actions are
normalised per action dimension with the mean and std of the training play data (the 22 statistics
repeated over the 10 steps of a token, stored in the model's latent_mean / latent_std buffers), so
everything diffusion-related is in normalised units, as for the skill LDM.

    raw = load_raw_actions("quick")            # dcubed_ros/data/checkpoints/quick/raw_ldm.pt
    z = raw.prior(B)                           # (B, 15, 220), normalised
    mean, var, z0 = raw.posterior(z, i)
    actions = raw.decode(z)                    # (B, 150, 22), clipped to [-1, 1]
    DCubed(raw, problem, mean_problem, cfg)    # the optimiser, unchanged, over raw actions

`RawActions` has the interface of `Skills` that samplers use (pretrained.TrajectoryDiffusion), so
D-Cubed and the latent-space baselines run over it as they are.

Settings (config/skills.yaml): `raw_ldm` overrides the skill LDM's `ldm` section, everything not named
there (the diffusion schedule, the network sizes) is the skill LDM's, so the ablation differs in the space
and in what that forces. One thing it forces in the quick profile: with tokens (220) wider than the
embedding (64) the skip connection of ldm.py (G = sqrt(abar) z_i + sqrt(1 - abar) F) cannot denoise the
156 directions of a token outside the range of the linear head, and samples keep unit-variance white noise
there (measured: a 1000-step run's samples change 54x as much from step to step as play data). Play chunks
lie in a much smaller subspace (the top 64 principal components of the normalised 220-number chunks hold
all but 1e-5 of their variance), so the quick raw model predicts x0 directly (`skip: false`) with the
paper's plain x0 loss (`loss_weight: uniform`; the SNR+1 weighting belongs to the skip form). The price is
accuracy at the smallest noise levels (see COMMANDS.md of the checkpoints). The paper profile's embedding
(312) is wider than a token, so it keeps the skill LDM's skip form; `build_raw_ldm` refuses the skip form
with a narrower embedding.

Trained by `dcubed train raw-ldm` (train.py); checkpoint kind "raw_ldm".
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from . import checkpoint as ckpt
from .ldm import LatentDiffusion, LDMConfig
from .play_data import ACTION_DIM, PlayData
from .pretrained import TrajectoryDiffusion, ldm_from_checkpoint
from .settings import shipped_dir

FILENAME = "raw_ldm.pt"


def raw_settings(cfg: dict) -> dict:
    """The raw-action model's settings: the skill LDM's `ldm` section overlaid with `raw_ldm`."""
    return {**cfg["ldm"], **cfg.get("raw_ldm", {})}


def build_raw_ldm(cfg: dict) -> LatentDiffusion:
    """The untrained network of a profile (cfg from settings.skills_profile)."""
    m = raw_settings(cfg)
    chunk, T = int(m["chunk"]), int(cfg["trajectory_steps"])
    if T % chunk:
        raise ValueError(f"raw_ldm.chunk {chunk} does not divide the trajectory length {T}")
    if m.get("skip", True) and m["n_embd"] < chunk * cfg["action_dim"]:
        raise ValueError(f"raw_ldm: skip: true needs an embedding at least as wide as a token ({chunk} x "
                         f"{cfg['action_dim']} = {chunk * cfg['action_dim']}), got n_embd {m['n_embd']}; "
                         "set skip: false (and loss_weight: uniform) or a wider network (see raw_diffusion.py)")
    return LatentDiffusion(LDMConfig(latent_dim=chunk * cfg["action_dim"], n_tokens=T // chunk,
                                     n_layer=m["n_layer"], n_head=m["n_head"], n_embd=m["n_embd"],
                                     dropout=m["dropout"], diffusion_steps=m["diffusion_steps"],
                                     cosine_s=m["cosine_s"], max_beta=m["max_beta"], skip=m.get("skip", True),
                                     loss_weight=m.get("loss_weight", "snr+1")))


def action_stats(data: PlayData) -> tuple[torch.Tensor, torch.Tensor]:
    """Per action dimension mean and std (22,) of a play dataset's actions."""
    a = torch.from_numpy(np.asarray(data.actions, dtype=np.float64))
    return a.mean(0).float(), a.std(0).float()


def set_action_stats(ldm: LatentDiffusion, mean: torch.Tensor, std: torch.Tensor):
    """Store per-action-dimension statistics (A,) in the model, repeated over the steps of a token."""
    chunk = ldm.cfg.latent_dim // len(mean)
    ldm.set_latent_stats(mean.repeat(chunk), std.repeat(chunk))


def to_tokens(actions: torch.Tensor, chunk: int) -> torch.Tensor:
    """Actions (B, T, A) -> tokens (B, T / chunk, chunk * A), unnormalised."""
    B, T, A = actions.shape
    if T % chunk:
        raise ValueError(f"{T} steps do not split into tokens of {chunk}")
    return actions.reshape(B, T // chunk, chunk * A)


def from_tokens(tokens: torch.Tensor, action_dim: int = ACTION_DIM) -> torch.Tensor:
    """Tokens (B, n, chunk * A) -> actions (B, n * chunk, A), unnormalised."""
    B, n, D = tokens.shape
    return tokens.reshape(B, n * (D // action_dim), action_dim)


class RawActions(TrajectoryDiffusion):
    """A trained diffusion model over raw action trajectories, with the sampler interface of `Skills`:
    "latents" are normalised action tokens (B, 15, chunk * 22)."""

    def __init__(self, ldm: LatentDiffusion, profile: str, files: tuple = (), action_dim: int = ACTION_DIM):
        if ldm.cfg.latent_dim % action_dim:
            raise ValueError(f"token size {ldm.cfg.latent_dim} is not a multiple of the action size {action_dim}")
        self.action_dim = action_dim
        super().__init__(ldm, profile, files)

    @property
    def chunk(self) -> int:
        """Env steps per token (10)."""
        return self.latent_dim // self.action_dim

    @property
    def horizon(self) -> int:
        """Env steps of one trajectory (15 x 10 = 150)."""
        return self.n_latents * self.chunk

    def decode_differentiable(self, z: torch.Tensor) -> torch.Tensor:
        """Normalised tokens (B, 15, 220) -> actions (B, 150, 22), clipped to [-1, 1]."""
        return from_tokens(self.ldm.unnormalise(z), self.action_dim).clamp(-1.0, 1.0)

    @torch.no_grad()
    def encode(self, actions: torch.Tensor) -> torch.Tensor:
        """Actions (B, 150, 22) -> normalised tokens (B, 15, 220) (exact: decode(encode(a)) == a in [-1, 1])."""
        return self.ldm.normalise(to_tokens(actions.to(self.device, torch.float32), self.chunk))


def load_raw_actions(profile: str = "quick", directory=None, device="cpu") -> RawActions:
    """Load <directory>/raw_ldm.pt (default: the package's shipped checkpoint of the profile). Raises
    CheckpointError naming the file when it is missing (with the command that trains one), corrupt, or of
    another profile."""
    directory = Path(directory) if directory is not None else shipped_dir(profile)
    path = directory / FILENAME
    data = ckpt.load(path, "raw_ldm", profile=profile)
    action_dim = int(data.get("action_dim", ACTION_DIM))
    ldm = ldm_from_checkpoint(data)
    if "chunk" in data and ldm.cfg.latent_dim != int(data["chunk"]) * action_dim:
        raise ckpt.CheckpointError(f"{path}: tokens of {ldm.cfg.latent_dim} numbers, but chunk {data['chunk']} x "
                                   f"{action_dim} actions recorded")
    return RawActions(ldm, profile, (path,), action_dim).to(device)
