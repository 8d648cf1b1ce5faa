"""Rotation helpers shared by the hand rig, the play data and the planner (batched numpy)."""
from __future__ import annotations

import numpy as np


def axis_angle_to_matrix(aa) -> np.ndarray:
    """Rodrigues' formula: rotation vectors (..., 3) -> matrices (..., 3, 3)."""
    aa = np.asarray(aa, dtype=np.float64)
    theta = np.linalg.norm(aa, axis=-1, keepdims=True)
    axis = np.where(theta > 1e-12, aa / np.maximum(theta, 1e-12), 0.0)
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    zero = np.zeros_like(x)
    K = np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1), np.stack([-y, x, zero], -1)], -2)
    th = theta[..., None]
    return np.eye(3) + np.sin(th) * K + (1.0 - np.cos(th)) * (K @ K)


def matrix_to_axis_angle(R) -> np.ndarray:
    """Matrices (..., 3, 3) -> rotation vectors (..., 3), for rotations below pi (exact there)."""
    R = np.asarray(R, dtype=np.float64)
    c = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)
    th = np.arccos(c)
    w = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    s = np.where(th > 1e-9, th / np.maximum(2 * np.sin(th), 1e-12), 0.5)
    return w * s[..., None]


def axis_angle_to_quaternion(aa) -> np.ndarray:
    """Axis-angle vectors (..., 3) -> unit quaternions (..., 4) as (x, y, z, w), ROS's order."""
    aa = np.asarray(aa, dtype=np.float64)
    angle = np.linalg.norm(aa, axis=-1, keepdims=True)
    scale = np.where(angle > 1e-12, np.sin(angle / 2) / np.maximum(angle, 1e-12), 0.5)
    return np.concatenate([aa * scale, np.cos(angle / 2)], axis=-1)


def euler_to_matrix(rx: float, ry: float, rz: float) -> np.ndarray:
    """Static-axis x-y-z Euler angles (transforms3d's default 'sxyz') to a rotation matrix."""
    return (axis_angle_to_matrix(np.array([0, 0, rz])) @ axis_angle_to_matrix(np.array([0, ry, 0]))
            @ axis_angle_to_matrix(np.array([rx, 0, 0])))


def axis_angle_to_matrix_torch(aa):
    """Rodrigues' formula in torch, differentiable everywhere including at the zero rotation (where the
    textbook form divides by the angle): sin(t)/t and (1 - cos t)/t^2 switch to their series near 0."""
    import torch

    theta2 = (aa * aa).sum(-1, keepdim=True)[..., None]  # (..., 1, 1)
    small = theta2 < 1e-8
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta2), theta2))
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / (theta * theta))
    x, y, z = aa[..., 0], aa[..., 1], aa[..., 2]
    zero = torch.zeros_like(x)
    K = torch.stack([torch.stack([zero, -z, y], -1), torch.stack([z, zero, -x], -1),
                     torch.stack([-y, x, zero], -1)], -2)
    eye = torch.eye(3, dtype=aa.dtype, device=aa.device)
    return eye + a * K + b * (K @ K)
