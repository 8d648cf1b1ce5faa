"""Trained skills as the planner uses them: a VAE and an LDM loaded together and checked to belong together.

    skills = load_skills("quick")                      # the package's shipped checkpoints
    z = skills.prior(B)                                # z_N ~ N(0, I): (B, 15, Z), normalised latents
    mean, var, z0 = skills.posterior(z, i)             # the paper's mu_theta(z_i, i), Sigma_theta (i = N-1..0)
    actions = skills.decode(z)                         # (B, 150, 22) in [-1, 1]

Latents passed around are *normalised* (the LDM's units); `decode` unnormalises them before the VAE
decoder. A dual-hand task draws one skill trajectory per hand and concatenates the decoded actions.

`TrajectoryDiffusion` is the part a sampler uses of any diffusion model over 15-token trajectories; `Skills`
(tokens = skill latents) and `raw_diffusion.RawActions` (tokens = 10 raw actions, the "without skills"
ablation) both are one.
"""
from __future__ import annotations

from pathlib import Path

import torch

from . import checkpoint as ckpt
from .ldm import LatentDiffusion, LDMConfig
from .settings import shipped_dir
from .vae import SkillVAE, VAEConfig


class TrajectoryDiffusion:
    """What a sampler (D-Cubed, the baselines over latents) uses of a trained diffusion model over 15-token
    trajectories, whatever the tokens are: `ldm` (its schedule and denoiser), prior, posterior, sample, and
    the sizes. Subclasses say what a token is: `decode` / `encode` and `horizon`."""

    def __init__(self, ldm: LatentDiffusion, profile: str, files: tuple = ()):
        self.ldm, self.profile, self.files = ldm.eval(), profile, files
        for m in self._models():
            m.eval()
            for p in m.parameters():
                p.requires_grad_(False)

    def _models(self) -> list:
        return [self.ldm]

    @property
    def device(self):
        return self.ldm.latent_mean.device

    @property
    def n_latents(self) -> int:
        return self.ldm.cfg.n_tokens

    @property
    def latent_dim(self) -> int:
        return self.ldm.cfg.latent_dim

    @property
    def horizon(self) -> int:
        raise NotImplementedError

    @property
    def n_steps(self) -> int:
        """Diffusion steps N; the reverse process runs i = N-1 .. 0."""
        return self.ldm.n_steps

    def to(self, device):
        for m in self._models():
            m.to(device)
        return self

    def prior(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        return torch.randn((n, self.n_latents, self.latent_dim), device=self.device, generator=generator)

    @torch.no_grad()
    def posterior(self, z_i: torch.Tensor, i, clip: float | None = None):
        """(mean, variance, predicted z_0) of p(z_{i-1} | z_i); see LatentDiffusion.posterior."""
        return self.ldm.posterior(z_i, i, clip)

    @torch.no_grad()
    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Normalised trajectories (B, 15, Z) -> actions (B, 150, 22) in [-1, 1]."""
        return self.decode_differentiable(z)

    def decode_differentiable(self, z: torch.Tensor) -> torch.Tensor:
        """`decode` with gradients flowing back to z (the gradient-guided baselines need them)."""
        raise NotImplementedError

    def encode(self, actions: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    @torch.no_grad()
    def sample(self, n: int, generator: torch.Generator | None = None, clip: float | None = None) -> torch.Tensor:
        """Unguided samples: normalised trajectories (n, 15, Z) by ancestral DDPM sampling."""
        return self.ldm.sample(n, generator, clip)


class Skills(TrajectoryDiffusion):
    def __init__(self, vae: SkillVAE, ldm: LatentDiffusion, profile: str, files: tuple = ()):
        self.vae = vae
        super().__init__(ldm, profile, files)

    def _models(self) -> list:
        return [self.vae, self.ldm]

    @property
    def horizon(self) -> int:
        """Env steps of one skill trajectory (15 x 10 = 150)."""
        return self.n_latents * self.vae.cfg.horizon

    def decode_differentiable(self, z: torch.Tensor) -> torch.Tensor:
        """Normalised skill trajectories (B, 15, Z) -> actions (B, 150, 22) in [-1, 1]."""
        return self.vae.decode_trajectory(self.ldm.unnormalise(z))

    @torch.no_grad()
    def encode(self, actions: torch.Tensor) -> torch.Tensor:
        """Actions (B, 150, 22) -> normalised skill trajectories (B, 15, Z) (latent means)."""
        return self.ldm.normalise(self.vae.encode_trajectory(actions))


def vae_from_checkpoint(data: dict, device="cpu") -> SkillVAE:
    """The VAE of a checkpoint's contents (checkpoint.load), in eval mode."""
    model = SkillVAE(VAEConfig(**data["model_config"]))
    model.load_state_dict(data["model"])
    return model.to(device).eval()


def ldm_from_checkpoint(data: dict, device="cpu") -> LatentDiffusion:
    """The LDM of a checkpoint's contents (checkpoint.load), in eval mode."""
    model = LatentDiffusion(LDMConfig(**data["model_config"]))
    model.load_state_dict(data["model"])
    return model.to(device).eval()


def load_vae(path, profile: str = "quick", device="cpu") -> SkillVAE:
    """A VAE checkpoint on its own, without an LDM (what coverage measures). Raises CheckpointError naming the
    file when it is missing, corrupt or of another profile."""
    return vae_from_checkpoint(ckpt.load(path, "vae", profile=profile), device)


def check_ldm_of_vae(ldm_data: dict, vae_state: dict, ldm_path, vae_path):
    """Raise CheckpointError naming both files unless the LDM checkpoint's contents were trained on the latents of
    the VAE whose state dict is given (the hash train.py records)."""
    if ldm_data.get("vae_hash") != ckpt.state_hash(vae_state):
        raise ckpt.CheckpointError(f"{ldm_path} was trained on the latents of another VAE than {vae_path}; "
                                   f"retrain the LDM (dcubed train ldm --vae {vae_path}) or use its VAE")


def load_skills(profile: str = "quick", directory=None, device="cpu") -> Skills:
    """Load <directory>/vae.pt and <directory>/ldm.pt (default: the package's shipped checkpoints of the
    profile). Raises CheckpointError naming the file when one is missing, corrupt, of another profile, or
    when the LDM was trained on another VAE's latents."""
    directory = Path(directory) if directory is not None else shipped_dir(profile)
    vpath, lpath = directory / "vae.pt", directory / "ldm.pt"
    vdata = ckpt.load(vpath, "vae", profile=profile)
    ldata = ckpt.load(lpath, "ldm", profile=profile)
    check_ldm_of_vae(ldata, vdata["model"], lpath, vpath)
    return Skills(vae_from_checkpoint(vdata), ldm_from_checkpoint(ldata), profile, (vpath, lpath)).to(device)


def load_second_ldm(path, skills: Skills, device=None) -> Skills:
    """A second LDM over `skills`' VAE (trained on other play: `dcubed train ldm --vae <its vae.pt>`), as Skills
    sharing that VAE: what D-Cubed's first_second_ldm draws from. Raises CheckpointError naming the file when it
    is missing, corrupt, of another profile, or trained on another VAE's latents."""
    data = ckpt.load(path, "ldm", profile=skills.profile)
    check_ldm_of_vae(data, skills.vae.state_dict(), path, skills.files[0] if skills.files else "the skills' VAE")
    ldm = ldm_from_checkpoint(data)
    own, theirs = ldm.alphas_cumprod, skills.ldm.alphas_cumprod.cpu()
    if own.shape != theirs.shape or not torch.allclose(own, theirs):
        raise ckpt.CheckpointError(f"{path} has another noise schedule than the skills' LDM ({ldm.n_steps} steps "
                                   f"against {skills.n_steps}); the sampler steps both through one schedule")
    return Skills(skills.vae, ldm, skills.profile, (*skills.files[:1], Path(path))).to(device or skills.device)


class ReframedLDM:
    """A second LDM over the same VAE's latents, read in the first LDM's normalised units (`frame`). Each LDM
    normalises the VAE's latents by its own play data's statistics, so the same latent has two coordinates:
    z_frame = scale * z_own + shift, per latent dimension. posterior and predict_x0 take and return frame units
    (the variance scaled per dimension), so a sampler working in the first LDM's units can step with this one."""

    def __init__(self, ldm: LatentDiffusion, frame: LatentDiffusion):
        self.ldm, self.alphas_cumprod = ldm, ldm.alphas_cumprod
        self.scale = ldm.latent_std / frame.latent_std
        self.shift = (ldm.latent_mean - frame.latent_mean) / frame.latent_std

    def to_own(self, z: torch.Tensor) -> torch.Tensor:
        return (z - self.shift) / self.scale

    def to_frame(self, z: torch.Tensor) -> torch.Tensor:
        return self.scale * z + self.shift

    def predict_x0(self, z_i: torch.Tensor, i, clip: float | None = None) -> torch.Tensor:
        return self.to_frame(self.ldm.predict_x0(self.to_own(z_i), i, clip))

    def posterior(self, z_i: torch.Tensor, i, clip: float | None = None):
        """(mean, variance (B, 1, Z), predicted z_0) of p(z_{i-1} | z_i), all in frame units."""
        mean, var, x0 = self.ldm.posterior(self.to_own(z_i), i, clip)
        return self.to_frame(mean), var * self.scale ** 2, self.to_frame(x0)

    def sample(self, n: int, generator: torch.Generator | None = None, clip: float | None = None) -> torch.Tensor:
        """Clean samples (n, 15, Z) of this LDM, in frame units."""
        return self.to_frame(self.ldm.sample(n, generator, clip))
