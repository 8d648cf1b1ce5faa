"""A scripted demonstration scene: a palm-up LEAP hand folds a disc of dough and presses it with the thumb.

This is the simulator's own showcase (and the scene `dcubed render` uses by default); the benchmark tasks
with their goals live in the tasks module.
"""
from __future__ import annotations

import numpy as np

from ..hand import NUM_JOINTS
from . import shapes
from .hand_rig import HandPlacement
from .simulator import Scene

# palm -z (the side the fingers close towards) -> world +y, fingers (palm +x) -> world +z
PALM_UP = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
PALM_DOWN = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
HAND_SCALE = 2.0
MCP_FORWARD = [1, 5, 9]
PIP = [2, 6, 10]
THUMB = [12, 13, 14, 15]


def fold_disc_scene(n_particles: int = 2000) -> Scene:
    """A 0.32-wide, 0.02-thick disc lying on a palm-up hand held above the floor."""
    base = np.array([0.456, 0.12, 0.35])
    palm_surface = base[1] + 0.061  # the palm and finger pads face up at this height (scale 2)
    disc = shapes.cylinder(n_particles, (0.5, palm_surface + 0.012, 0.37), 0.16, 0.01, seed=0)
    return Scene(particles=disc, hands=[HandPlacement("right", tuple(base), PALM_UP)], hand_scale=HAND_SCALE,
                 youngs_modulus=4000.0, poisson_ratio=0.2, yield_stress=250.0, name="fold-demo")


def fold_disc_actions(horizon: int = 150, action_dim: int = NUM_JOINTS + 6) -> np.ndarray:
    """Keyframed actions (T, A): let the disc settle, curl the fingers to fold it, press with the thumb."""
    a = np.zeros((horizon, action_dim))
    settle, fold = int(0.07 * horizon), int(0.57 * horizon)
    a[settle:fold, MCP_FORWARD] = 1.0
    a[settle:fold, PIP] = 0.5
    a[fold:, THUMB[:2]] = 1.0
    a[fold:, THUMB[2:]] = 0.5
    return a


SCENES = {"fold-demo": (fold_disc_scene, fold_disc_actions)}
