"""Shape cost and metric: the Sinkhorn divergence between the dough's particles and a goal point cloud.

The paper's metric is geomloss' debiased Sinkhorn divergence with p = 1 (a Wasserstein-1 / Earth-mover
proxy) and blur 1e-4 over all particles. It is slow on a CPU (seconds for 2000 points), so an optimiser
may score candidates with a cheaper in-loop cost -- the same divergence on a fixed random subset of points
with a coarser blur -- whose gap to the metric bench/bench_cost.py measures. Both come from `config/
profiles.yaml` (section `cost`).

The normalised improvement of a final state is max(0, (d0 - dT) / d0), d0 being the initial state's
distance to the goal.
"""
from __future__ import annotations

import numpy as np
import torch
from geomloss import SamplesLoss

from .. import config


def check_cloud(points, what: str = "goal") -> np.ndarray:
    """A point cloud as float32 (N, 3); anything else (NaN, wrong shape, empty) is refused with a clear error."""
    a = np.asarray(points)
    if a.ndim != 2 or a.shape[-1] != 3:
        raise ValueError(f"{what} must be a point cloud shaped (N, 3), got shape {a.shape}")
    if len(a) == 0:
        raise ValueError(f"{what} is empty (0 points)")
    if not np.all(np.isfinite(a)):
        bad = int(np.sum(~np.all(np.isfinite(a), axis=1)))
        raise ValueError(f"{what} has {bad} point(s) with NaN or infinite coordinates")
    return a.astype(np.float32)


def sinkhorn(x, y, blur: float = 1e-4, scaling: float = 0.5) -> np.ndarray:
    """Debiased Sinkhorn divergence (p = 1) between clouds x (B, N, 3) and y (B, M, 3) or (M, 3); returns (B,)."""
    with torch.no_grad():
        d = sinkhorn_torch(torch.as_tensor(np.asarray(x, dtype=np.float32)),
                           torch.as_tensor(np.asarray(y, dtype=np.float32)), blur, scaling)
    return d.numpy().astype(np.float64)


def sinkhorn_torch(x: torch.Tensor, y: torch.Tensor, blur: float = 1e-4, scaling: float = 0.5) -> torch.Tensor:
    """`sinkhorn` on torch tensors, differentiable in x (float32 inside, as the metric)."""
    xt, yt = x.to(torch.float32), y.to(torch.float32)
    if xt.ndim == 2:
        xt = xt[None]
    if yt.ndim == 2:
        yt = yt[None].expand(xt.shape[0], -1, -1)
    loss = SamplesLoss("sinkhorn", p=1, blur=blur, scaling=scaling, backend="tensorized")
    return loss(xt.contiguous(), yt.contiguous())


def normalised_improvement(d0, dT) -> np.ndarray:
    d0, dT = np.asarray(d0, dtype=np.float64), np.asarray(dT, dtype=np.float64)
    return np.maximum(0.0, (d0 - dT) / np.maximum(d0, 1e-12))


class ShapeCost:
    """Distances of batches of particle sets (B, N, 3) to one goal: the paper metric and the in-loop cost."""

    def __init__(self, goal, n_particles: int, profile: str = "quick", seed: int = 0):
        self.goal = check_cloud(goal)
        cfg = config.profile(profile)["cost"]
        self.metric_blur = float(cfg["metric_blur"])
        self.loop_blur = float(cfg["in_loop_blur"])
        rng = np.random.default_rng(seed)
        k = int(cfg["in_loop_points"])
        # fixed subsets: the same particles are compared every time, so costs of candidates are comparable
        self.particle_subset = np.sort(rng.permutation(n_particles)[:min(k, n_particles)])
        self.goal_subset = self.goal[np.sort(rng.permutation(len(self.goal))[:min(k, len(self.goal))])]

    def metric(self, particles) -> np.ndarray:
        """The paper's metric over all particles, (B,) for particles (B, N, 3) (or a scalar array for (N, 3))."""
        p = np.asarray(particles, dtype=np.float32)
        return sinkhorn(p, self.goal, self.metric_blur) if p.ndim == 3 else sinkhorn(p[None], self.goal,
                                                                                       self.metric_blur)[0]

    def in_loop(self, particles) -> np.ndarray:
        """The optimisers' cost: the divergence on fixed point subsets with a coarser blur, (B,)."""
        p = np.asarray(particles, dtype=np.float32)
        if p.ndim == 2:
            p = p[None]
        return sinkhorn(p[:, self.particle_subset], self.goal_subset, self.loop_blur)

    def in_loop_torch(self, particles: torch.Tensor) -> torch.Tensor:
        """`in_loop` of particles (B, N, 3) as a differentiable torch function (the gradient methods' loss)."""
        return sinkhorn_torch(particles[:, torch.as_tensor(self.particle_subset)], torch.as_tensor(self.goal_subset),
                              self.loop_blur)
