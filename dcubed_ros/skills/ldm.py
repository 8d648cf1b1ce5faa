"""The latent diffusion model: a nanoGPT-style transformer that denoises whole skill trajectories.

A skill trajectory is T / H = 15 skill latents (150 env steps of one hand). The denoiser G(z_i, i) sees all
15 noisy latents at once (non-causal self-attention: every latent attends to the whole trajectory) and
predicts the clean latents z_0 (x0-prediction; loss ||z_0 - G(z_i, i)||^2, the paper's L_ldm).

Architecture (nanoGPT, adapted for continuous tokens): a linear embedding of each latent plus a learned
position embedding plus a timestep embedding (sinusoidal features of i through a 2-layer GELU MLP) added to
every token; pre-LayerNorm blocks x + attn(ln(x)), x + mlp(ln(x)) with a 4x GELU MLP; a final LayerNorm and
a linear head back to the latent size. N(0, 0.02) initialisation with the residual projections scaled by
1 / sqrt(2 n_layer), as nanoGPT. Paper sizes: 6 layers, 4 heads, embedding 312.

Diffusion: N = 200 steps, the cosine schedule of Nichol & Dhariwal with s = 0.008 (betas capped at 0.999).
Indices are 0-based: z_i ~ q(z_i | z_0) = N(sqrt(abar_i) z_0, (1 - abar_i) I) for i = 0..N-1, and the
reverse step from z_i goes to z_{i-1} (z_{-1} being the clean trajectory). `posterior(z_i, i)` is the one
function a sampler needs: the mean and variance of the paper's equations,

    mu(z_i, i)    = sqrt(abar_{i-1}) beta_i / (1 - abar_i) * G(z_i, i) + sqrt(alpha_i) (1 - abar_{i-1}) / (1 - abar_i) * z_i
    Sigma(z_i, i) = beta~_i I,  beta~_i = (1 - abar_{i-1}) / (1 - abar_i) * beta_i        (abar_{-1} = 1)

so beta~_0 = 0: the last step returns the prediction itself.

G is parameterised with a skip connection (the preconditioning of Karras et al. 2022 for unit-variance data,
in variance-preserving form): G(z_i, i) = sqrt(abar_i) z_i + sqrt(1 - abar_i) F(z_i, i), F the transformer.
G still predicts z_0 and is trained on the x0 loss; the skip only spares the network learning the identity
at small noise, where plain x0-prediction of a small network is least accurate (`skip: false` turns it off).
With the skip the x0 error at step i is (1 - abar_i) times F's error, so the paper's uniform x0 loss would
all but ignore the small-noise steps; the default weights step i by 1 / (1 - abar_i) ("SNR + 1", which
makes F's error count equally at every step; `loss_weight: uniform` is the paper's plain x0 loss).

The model works on *normalised* latents: the VAE's latent means minus their per-dimension mean, divided by
their per-dimension std, both computed on the training set and stored in the model (buffers, saved in the
checkpoint). `normalise` / `unnormalise` convert; everything diffusion-related is in normalised units.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass
class LDMConfig:
    latent_dim: int = 16
    n_tokens: int = 15        # T / H
    n_layer: int = 4
    n_head: int = 4
    n_embd: int = 128
    dropout: float = 0.0
    bias: bool = True
    diffusion_steps: int = 200
    cosine_s: float = 0.008
    max_beta: float = 0.999
    skip: bool = True         # G(z_i, i) = sqrt(abar_i) z_i + sqrt(1 - abar_i) F(z_i, i) (see the module doc)
    loss_weight: str = "snr+1"  # per-step weight of the x0 loss: "uniform" (the paper's) or "snr+1" = 1 / (1 - abar_i)

    def to_dict(self) -> dict:
        return asdict(self)


# ---------------------------------------------------------------------------------------------- schedule
def cosine_betas(n: int, s: float = 0.008, max_beta: float = 0.999) -> torch.Tensor:
    """beta_i = min(1 - abar((i+1)/n) / abar(i/n), max_beta), abar(t) = cos^2(((t + s) / (1 + s)) pi / 2)."""
    t = torch.arange(n + 1, dtype=torch.float64) / n
    abar = torch.cos((t + s) / (1 + s) * math.pi / 2) ** 2
    return torch.clamp(1 - abar[1:] / abar[:-1], max=max_beta)


# ---------------------------------------------------------------------------------------------- network
class SelfAttention(nn.Module):
    def __init__(self, cfg: LDMConfig):
        super().__init__()
        assert cfg.n_embd % cfg.n_head == 0, "n_embd must be a multiple of n_head"
        self.n_head, self.dropout = cfg.n_head, cfg.dropout
        self.c_attn = nn.Linear(cfg.n_embd, 3 * cfg.n_embd, bias=cfg.bias)
        self.c_proj = nn.Linear(cfg.n_embd, cfg.n_embd, bias=cfg.bias)
        self.resid_dropout = nn.Dropout(cfg.dropout)

    def forward(self, x):
        B, T, C = x.shape
        q, k, v = self.c_attn(x).split(C, dim=2)
        q, k, v = (u.view(B, T, self.n_head, C // self.n_head).transpose(1, 2) for u in (q, k, v))
        y = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0,
                                           is_causal=False)
        y = y.transpose(1, 2).contiguous().view(B, T, C)
        return self.resid_dropout(self.c_proj(y))


class MLP(nn.Module):
    def __init__(self, cfg: LDMConfig):
        super().__init__()
        self.c_fc = nn.Linear(cfg.n_embd, 4 * cfg.n_embd, bias=cfg.bias)
        self.c_proj = nn.Linear(4 * cfg.n_embd, cfg.n_embd, bias=cfg.bias)
        self.dropout = nn.Dropout(cfg.dropout)

    def forward(self, x):
        return self.dropout(self.c_proj(F.gelu(self.c_fc(x))))


class Block(nn.Module):
    def __init__(self, cfg: LDMConfig):
        super().__init__()
        self.ln_1 = nn.LayerNorm(cfg.n_embd, bias=cfg.bias)
        self.attn = SelfAttention(cfg)
        self.ln_2 = nn.LayerNorm(cfg.n_embd, bias=cfg.bias)
        self.mlp = MLP(cfg)

    def forward(self, x):
        x = x + self.attn(self.ln_1(x))
        return x + self.mlp(self.ln_2(x))


def timestep_features(i: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal features (B, dim) of integer steps i (B,)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=i.device, dtype=torch.float32) / max(half - 1, 1))
    arg = i.float()[:, None] * freqs[None]
    emb = torch.cat([torch.sin(arg), torch.cos(arg)], dim=-1)
    return F.pad(emb, (0, dim - 2 * half))


class Denoiser(nn.Module):
    """G(z_i, i): noisy normalised latents (B, 15, Z) and steps (B,) -> predicted clean latents (B, 15, Z)."""

    def __init__(self, cfg: LDMConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.n_embd
        self.wte = nn.Linear(cfg.latent_dim, d)
        self.wpe = nn.Embedding(cfg.n_tokens, d)
        self.time_mlp = nn.Sequential(nn.Linear(d, 4 * d), nn.GELU(), nn.Linear(4 * d, d))
        self.drop = nn.Dropout(cfg.dropout)
        self.blocks = nn.ModuleList([Block(cfg) for _ in range(cfg.n_layer)])
        self.ln_f = nn.LayerNorm(d, bias=cfg.bias)
        self.head = nn.Linear(d, cfg.latent_dim)
        self.apply(self._init_weights)
        for name, p in self.named_parameters():
            if name.endswith("c_proj.weight"):
                nn.init.normal_(p, mean=0.0, std=0.02 / math.sqrt(2 * cfg.n_layer))

    @staticmethod
    def _init_weights(m):
        if isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, mean=0.0, std=0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Embedding):
            nn.init.normal_(m.weight, mean=0.0, std=0.02)

    def forward(self, z: torch.Tensor, i: torch.Tensor) -> torch.Tensor:
        B, T, _ = z.shape
        if T > self.cfg.n_tokens:
            raise ValueError(f"denoiser: {T} latents, the model was built for at most {self.cfg.n_tokens}")
        pos = torch.arange(T, device=z.device)
        t = self.time_mlp(timestep_features(i, self.cfg.n_embd))
        x = self.drop(self.wte(z) + self.wpe(pos)[None] + t[:, None, :])
        for block in self.blocks:
            x = block(x)
        return self.head(self.ln_f(x))


# ---------------------------------------------------------------------------------------------- diffusion
class LatentDiffusion(nn.Module):
    def __init__(self, cfg: LDMConfig):
        super().__init__()
        self.cfg = cfg
        self.denoiser = Denoiser(cfg)
        N = cfg.diffusion_steps
        betas = cosine_betas(N, cfg.cosine_s, cfg.max_beta)
        alphas = 1 - betas
        abar = torch.cumprod(alphas, 0)
        abar_prev = torch.cat([torch.ones(1, dtype=torch.float64), abar[:-1]])
        sched = {
            "betas": betas, "alphas": alphas, "alphas_cumprod": abar, "alphas_cumprod_prev": abar_prev,
            "sqrt_abar": abar.sqrt(), "sqrt_one_minus_abar": (1 - abar).sqrt(),
            "coef_x0": betas * abar_prev.sqrt() / (1 - abar),                 # multiplies G(z_i, i)
            "coef_xt": (1 - abar_prev) * alphas.sqrt() / (1 - abar),          # multiplies z_i
            "posterior_variance": betas * (1 - abar_prev) / (1 - abar),
        }
        for k, v in sched.items():  # recomputed from the config, so not stored in checkpoints
            self.register_buffer(k, v.float(), persistent=False)
        self.register_buffer("latent_mean", torch.zeros(cfg.latent_dim))
        self.register_buffer("latent_std", torch.ones(cfg.latent_dim))

    def n_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    @property
    def n_steps(self) -> int:
        return self.cfg.diffusion_steps

    # -- latent normalisation
    def set_latent_stats(self, mean: torch.Tensor, std: torch.Tensor):
        self.latent_mean.copy_(mean)
        self.latent_std.copy_(torch.clamp(std, min=1e-3))

    def normalise(self, z: torch.Tensor) -> torch.Tensor:
        return (z - self.latent_mean) / self.latent_std

    def unnormalise(self, z: torch.Tensor) -> torch.Tensor:
        return z * self.latent_std + self.latent_mean

    # -- forward process and training
    def _steps(self, i, z: torch.Tensor) -> torch.Tensor:
        i = torch.as_tensor(i, device=z.device, dtype=torch.long)
        if i.ndim == 0:
            i = i.expand(z.shape[0])
        if torch.any((i < 0) | (i >= self.n_steps)):
            raise ValueError(f"diffusion step out of range 0..{self.n_steps - 1}: {i.min().item()}..{i.max().item()}")
        return i

    def _at(self, buf: torch.Tensor, i: torch.Tensor) -> torch.Tensor:
        return buf[i][:, None, None]

    def q_sample(self, z0: torch.Tensor, i, noise: torch.Tensor | None = None) -> torch.Tensor:
        """z_i = sqrt(abar_i) z_0 + sqrt(1 - abar_i) eps."""
        i = self._steps(i, z0)
        noise = torch.randn_like(z0) if noise is None else noise
        return self._at(self.sqrt_abar, i) * z0 + self._at(self.sqrt_one_minus_abar, i) * noise

    def loss(self, z0: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Squared error of the x0 prediction at uniformly drawn steps (normalised latents (B, 15, Z)),
        weighted per step by `loss_weight`."""
        i = torch.randint(0, self.n_steps, (z0.shape[0],), device=z0.device, generator=generator)
        noise = torch.randn(z0.shape, device=z0.device, generator=generator)
        err = ((self.predict_x0(self.q_sample(z0, i, noise), i) - z0) ** 2).mean(dim=(1, 2))
        if self.cfg.loss_weight == "snr+1":
            err = err / self.sqrt_one_minus_abar[i] ** 2
        elif self.cfg.loss_weight != "uniform":
            raise ValueError(f"unknown loss_weight {self.cfg.loss_weight!r}")
        return err.mean()

    # -- reverse process
    def predict_x0(self, z_i: torch.Tensor, i, clip: float | None = None) -> torch.Tensor:
        i = self._steps(i, z_i)
        x0 = self.denoiser(z_i, i)
        if self.cfg.skip:
            x0 = self._at(self.sqrt_abar, i) * z_i + self._at(self.sqrt_one_minus_abar, i) * x0
        return x0.clamp(-clip, clip) if clip is not None else x0

    def posterior(self, z_i: torch.Tensor, i, clip: float | None = None):
        """The sampler's function: for noisy normalised latents z_i (B, 15, Z) at step i (int or (B,)),
        return (mean (B, 15, Z), variance (B, 1, 1), predicted z_0 (B, 15, Z)) of p(z_{i-1} | z_i) -- the
        paper's mu_theta and Sigma_theta = beta~_i I. `clip` optionally clamps the predicted z_0 first."""
        i = self._steps(i, z_i)
        x0 = self.predict_x0(z_i, i, clip)
        mean = self._at(self.coef_x0, i) * x0 + self._at(self.coef_xt, i) * z_i
        return mean, self._at(self.posterior_variance, i), x0

    @torch.no_grad()
    def sample(self, n: int, generator: torch.Generator | None = None, clip: float | None = None,
               device=None) -> torch.Tensor:
        """Plain ancestral DDPM sampling: n normalised skill trajectories (n, 15, Z)."""
        device = device or self.latent_mean.device
        shape = (n, self.cfg.n_tokens, self.cfg.latent_dim)
        z = torch.randn(shape, device=device, generator=generator)
        for i in reversed(range(self.n_steps)):
            mean, var, _ = self.posterior(z, i, clip)
            z = mean + (var.sqrt() * torch.randn(shape, device=device, generator=generator) if i > 0 else 0.0)
        return z
