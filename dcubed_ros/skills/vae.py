"""The skill VAE: H-step action chunks <-> one skill latent z.

Encoder q(z | a^{t:t+H}): a linear embedding of each action, a stacked LSTM over the H steps, and from the
last step's output a linear layer to the mean and log-variance of a diagonal Gaussian. Decoder
p(a^{t:t+H} | z): z is embedded, added to a learned per-step embedding (so the decoder knows where in the
chunk it is) and fed at every step to a second stacked LSTM; a linear layer and tanh give the H actions,
so decoded actions always lie in [-1, 1] as the action contract demands. A tanh reaches the action limit only
at an infinite pre-activation, so a decoder trained on held full-limit commands (the demonstrations' -1 for 16
steps) stops short of them step after step; with `output_scale` s > 1 the output is s * tanh, trained as it is
and clamped to [-1, 1] when decoding, so the limit is reached at tanh = 1 / s. The paper's sizes are 4-layer
LSTMs of width 256 with H = 10 (profile `paper`); `quick` uses smaller ones.

Loss (the negative ELBO, per chunk): sum over the H x 22 numbers of the squared error (a unit-variance
Gaussian log-likelihood up to a factor 2 and a constant) + beta * KL(q(z|a) || N(0, I)), plus, with
`displacement_weight` w > 0, w / H times the summed squared error of the actions' running sums over the chunk.
Actions are velocities (joint-target and wrist steps): a small error that keeps its sign through a chunk
moves the hand by H times as much, and chunk after chunk the wrist drifts -- reconstructed task
demonstrations lost most of their effect that way (docs/skills.md). The running-sum term weighs such an
error ~4x more than the plain one and zero-mean jitter ~half as much.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn as nn


@dataclass
class VAEConfig:
    action_dim: int = 22
    horizon: int = 10         # H
    latent_dim: int = 16
    hidden: int = 128
    layers: int = 2
    kl_weight: float = 1e-3   # beta
    displacement_weight: float = 0.0  # w: weight of the running-sum (displacement) error, see the module doc
    output_scale: float = 1.0  # s: the decoder's output is s * tanh (clamped to [-1, 1] when decoding), see the module doc

    def to_dict(self) -> dict:
        return asdict(self)


def _init_lstm(lstm: nn.LSTM):
    # PyTorch orders the gates (input, forget, cell, output); a forget-gate bias of 1 helps early training
    for name, p in lstm.named_parameters():
        if name.startswith("bias"):
            nn.init.zeros_(p)
            n = p.shape[0] // 4
            if name.startswith("bias_ih"):
                p.data[n:2 * n] = 1.0


class SkillVAE(nn.Module):
    def __init__(self, cfg: VAEConfig):
        super().__init__()
        self.cfg = cfg
        A, W, L, Z, H = cfg.action_dim, cfg.hidden, cfg.layers, cfg.latent_dim, cfg.horizon
        self.enc_in = nn.Linear(A, W)
        self.enc_lstm = nn.LSTM(W, W, L, batch_first=True)
        self.enc_out = nn.Linear(W, 2 * Z)
        self.dec_in = nn.Linear(Z, W)
        self.dec_pos = nn.Parameter(torch.randn(H, W) * 0.02)
        self.dec_lstm = nn.LSTM(W, W, L, batch_first=True)
        self.dec_out = nn.Linear(W, A)
        _init_lstm(self.enc_lstm)
        _init_lstm(self.dec_lstm)

    def n_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def encode(self, actions: torch.Tensor):
        """(B, H, A) -> mean (B, Z), log-variance (B, Z) of q(z | a)."""
        h, _ = self.enc_lstm(torch.tanh(self.enc_in(actions)))
        mu, logvar = self.enc_out(h[:, -1]).chunk(2, dim=-1)
        return mu, logvar.clamp(-12.0, 4.0)

    def _decode_unclamped(self, z: torch.Tensor) -> torch.Tensor:
        """(..., Z) -> s * tanh outputs (..., H, A): what training fits (a clamp would stop the gradient)."""
        lead = z.shape[:-1]
        z = z.reshape(-1, z.shape[-1])
        x = self.dec_in(z)[:, None, :] + self.dec_pos[None]
        h, _ = self.dec_lstm(x)
        a = torch.tanh(self.dec_out(h))
        if self.cfg.output_scale != 1.0:
            a = self.cfg.output_scale * a
        return a.reshape(*lead, self.cfg.horizon, self.cfg.action_dim)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """(..., Z) -> actions (..., H, A) in [-1, 1]."""
        a = self._decode_unclamped(z)
        return a.clamp(-1.0, 1.0) if self.cfg.output_scale > 1.0 else a

    def decode_trajectory(self, z: torch.Tensor) -> torch.Tensor:
        """Skill trajectories (B, T/H, Z) -> action trajectories (B, T, A)."""
        a = self.decode(z)
        return a.reshape(z.shape[0], -1, self.cfg.action_dim)

    def encode_trajectory(self, actions: torch.Tensor) -> torch.Tensor:
        """Action trajectories (B, T, A), T a multiple of H -> latent means (B, T/H, Z)."""
        B, T, A = actions.shape
        mu, _ = self.encode(actions.reshape(B * (T // self.cfg.horizon), self.cfg.horizon, A))
        return mu.reshape(B, T // self.cfg.horizon, -1)

    def forward(self, actions: torch.Tensor, sample: bool = True, clamp: bool = True):
        mu, logvar = self.encode(actions)
        z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar) if sample else mu
        return (self.decode(z) if clamp else self._decode_unclamped(z)), mu, logvar

    def loss(self, actions: torch.Tensor) -> dict:
        recon, mu, logvar = self(actions, clamp=False)
        err = recon - actions
        rec = (err ** 2).sum(dim=(1, 2)).mean()
        kl = 0.5 * (mu ** 2 + logvar.exp() - 1.0 - logvar).sum(dim=1).mean()
        loss = rec + self.cfg.kl_weight * kl
        out = {"recon": rec, "kl": kl}
        if self.cfg.displacement_weight > 0:
            disp = (err.cumsum(dim=1) ** 2).sum(dim=(1, 2)).mean() / self.cfg.horizon
            loss = loss + self.cfg.displacement_weight * disp
            out["displacement"] = disp
        return {"loss": loss, **out}
