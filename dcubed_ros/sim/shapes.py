"""Particle samplers for the initial dough shapes (uniform, seeded), in the unit-cube domain."""
from __future__ import annotations

import numpy as np


def box(n: int, centre, size, seed: int = 0) -> np.ndarray:
    """n points uniform in an axis-aligned box of full `size` around `centre`."""
    rng = np.random.default_rng(seed)
    return (np.asarray(centre) + (rng.random((n, 3)) - 0.5) * np.asarray(size)).astype(np.float32)


def sphere(n: int, centre, radius: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = radius * rng.random(n) ** (1.0 / 3.0)
    return (np.asarray(centre) + d * r[:, None]).astype(np.float32)


def cylinder(n: int, centre, radius: float, half_height: float, seed: int = 0) -> np.ndarray:
    """n points uniform in a vertical (y-axis) cylinder: a disc of dough when half_height is small."""
    rng = np.random.default_rng(seed)
    r = radius * np.sqrt(rng.random(n))
    phi = rng.random(n) * 2 * np.pi
    y = (rng.random(n) * 2 - 1) * half_height
    pts = np.stack([r * np.cos(phi), y, r * np.sin(phi)], 1)
    return (np.asarray(centre) + pts).astype(np.float32)
