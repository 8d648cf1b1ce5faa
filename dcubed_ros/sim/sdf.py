"""Signed distances to the hand primitives in numpy (the kernels have their own Taichi copy): used by
tests, the renderer's checks and observations."""
from __future__ import annotations

import numpy as np

from ..hand.collision import BOX, CAPSULE


def primitive_sdf(points, R, t, kind: int, size) -> np.ndarray:
    """Signed distance (M,) of world points (M, 3) to one primitive with pose (R, t); negative inside."""
    q = (np.asarray(points, float) - t) @ np.asarray(R, float)  # R^T (x - t), row-vector form
    if kind == CAPSULE:
        c = np.zeros_like(q)
        c[:, 1] = np.clip(q[:, 1], -size[1], size[1])
        return np.linalg.norm(q - c, axis=1) - size[0]
    if kind == BOX:
        d = np.abs(q) - np.asarray(size)[:3]
        outside = np.linalg.norm(np.maximum(d, 0.0), axis=1)
        return outside + np.minimum(d.max(axis=1), 0.0)
    raise ValueError(f"unknown primitive kind {kind}")


def min_sdf(points, R, t, kinds, sizes) -> np.ndarray:
    """Distance of each point to the nearest of several primitives (P poses)."""
    d = np.full(len(points), np.inf)
    for Ri, ti, k, s in zip(R, t, kinds, sizes):
        d = np.minimum(d, primitive_sdf(points, Ri, ti, int(k), s))
    return d
