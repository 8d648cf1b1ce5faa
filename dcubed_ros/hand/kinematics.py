"""Forward kinematics of the LEAP hand from its URDF joint origins, batched, in numpy or torch.

Each joint is revolute about its own local axis (0, 0, -1). A link's pose in the palm frame is
    T_child = T_parent @ Origin(xyz, rpy) @ Rot_z(-q)
with URDF's fixed-axis roll-pitch-yaw: R = Rz(yaw) Ry(pitch) Rx(roll).

The same function takes numpy arrays or torch tensors (for gradients through the hand pose), any
leading batch shape, and returns (..., n_links, 4, 4) transforms in the palm_lower frame (metres).
A left hand is the right hand mirrored through the palm's x-z plane (y -> -y).
"""
from __future__ import annotations

import numpy as np

from .joints import NUM_JOINTS, check_joint_count

# motor ID -> (parent link, child link, origin xyz, origin rpy); from the public LEAP hand URDF.
JOINT_ORIGINS: dict[int, tuple[str, str, tuple[float, float, float], tuple[float, float, float]]] = {
    0: ("mcp_joint", "pip", (-0.0122, 0.0381, 0.0145), (-1.570796, 0.0, 1.570796)),
    1: ("palm_lower", "mcp_joint", (-0.007095, 0.023058, -0.018722), (1.570796, 1.570796, 0.0)),
    2: ("pip", "dip", (0.015, 0.0143, -0.013), (1.570796, -1.570796, 0.0)),
    3: ("dip", "fingertip", (0.0, -0.0361, 0.0002), (0.0, 0.0, 0.0)),
    4: ("mcp_joint_2", "pip_2", (-0.0122, 0.0381, 0.0145), (-1.570796, 0.0, 1.570796)),
    5: ("palm_lower", "mcp_joint_2", (-0.007095, -0.022392, -0.018722), (1.570796, 1.570796, 0.0)),
    6: ("pip_2", "dip_2", (0.015, 0.0143, -0.013), (1.570796, -1.570796, 0.0)),
    7: ("dip_2", "fingertip_2", (0.0, -0.0361, 0.0002), (0.0, 0.0, 0.0)),
    8: ("mcp_joint_3", "pip_3", (-0.0122, 0.0381, 0.0145), (-1.570796, 0.0, 1.570796)),
    9: ("palm_lower", "mcp_joint_3", (-0.007095, -0.067842, -0.018722), (1.570796, 1.570796, 0.0)),
    10: ("pip_3", "dip_3", (0.015, 0.0143, -0.013), (1.570796, -1.570796, 0.0)),
    11: ("dip_3", "fingertip_3", (0.0, -0.0361, 0.0002), (0.0, 0.0, 0.0)),
    12: ("palm_lower", "pip_4", (-0.069395, -0.001242, -0.021622), (0.0, 1.570796, 0.0)),
    13: ("pip_4", "thumb_pip", (0.0, 0.0143, -0.013), (1.570796, -1.570796, 0.0)),
    14: ("thumb_pip", "thumb_dip", (0.0, 0.0145, -0.017), (-1.570796, 0.0, 0.0)),
    15: ("thumb_dip", "thumb_fingertip", (0.0, 0.0466, 0.0002), (0.0, 0.0, 3.141593)),
}

ROOT_LINK = "palm_lower"
# Parents before children: a tree walk meets the MCP forward joint before the MCP side joint.
JOINT_ORDER = (1, 0, 2, 3, 5, 4, 6, 7, 9, 8, 10, 11, 12, 13, 14, 15)
LINK_NAMES: tuple[str, ...] = (ROOT_LINK,) + tuple(JOINT_ORIGINS[j][1] for j in JOINT_ORDER)
LINK_INDEX = {name: i for i, name in enumerate(LINK_NAMES)}
FINGERTIP_LINKS = {"index": "fingertip", "middle": "fingertip_2", "ring": "fingertip_3", "thumb": "thumb_fingertip"}

MIRROR = np.diag([1.0, -1.0, 1.0])


def rpy_to_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def _origin_transform(xyz, rpy) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = rpy_to_matrix(*rpy)
    t[:3, 3] = xyz
    return t


ORIGINS = {j: _origin_transform(xyz, rpy) for j, (_, _, xyz, rpy) in JOINT_ORIGINS.items()}


def _backend(q):
    try:
        import torch

        if isinstance(q, torch.Tensor):
            return torch
    except ImportError:  # pragma: no cover - torch is a hard dependency, this only keeps FK importable
        pass
    return np


def _joint_rotation(xp, angle):
    """Rotation by `angle` about -z (== by -angle about z) as (..., 4, 4) transforms. numpy fills a zero array
    (the plan's hot path: five times fewer calls than stacking rows); torch stacks, for autograd."""
    c, s = xp.cos(angle), xp.sin(angle)
    if xp is np:
        rot = np.zeros(angle.shape + (4, 4))
        rot[..., 0, 0], rot[..., 0, 1], rot[..., 1, 0], rot[..., 1, 1] = c, s, -s, c
        rot[..., 2, 2] = rot[..., 3, 3] = 1.0
        return rot
    zero, one = xp.zeros_like(c), xp.ones_like(c)
    return xp.stack([
        xp.stack([c, s, zero, zero], -1),
        xp.stack([-s, c, zero, zero], -1),
        xp.stack([zero, zero, one, zero], -1),
        xp.stack([zero, zero, zero, one], -1),
    ], -2)


def forward_kinematics(q, side: str = "right"):
    """Link poses (..., 17, 4, 4) in the palm frame for joint angles q (..., 16), sim convention.

    Link order is LINK_NAMES. Works on numpy arrays and torch tensors (differentiable).
    """
    xp = _backend(q)
    check_joint_count(q, "forward_kinematics")
    batch = tuple(q.shape[:-1])
    if xp is np:
        q = np.asarray(q, dtype=np.float64)
        const = lambda a: a  # noqa: E731
        eye = np.broadcast_to(np.eye(4), batch + (4, 4))
    else:
        const = lambda a: xp.as_tensor(a, dtype=q.dtype, device=q.device)  # noqa: E731
        eye = const(np.eye(4)).expand(batch + (4, 4))
    poses = {ROOT_LINK: eye}
    for j in JOINT_ORDER:
        parent, child, _, _ = JOINT_ORIGINS[j]
        poses[child] = poses[parent] @ const(ORIGINS[j]) @ _joint_rotation(xp, q[..., j])
    out = xp.stack([poses[name] for name in LINK_NAMES], -3)
    if side == "left":
        m = np.eye(4)
        m[:3, :3] = MIRROR
        out = const(m) @ out @ const(m)
    elif side != "right":
        raise ValueError(f"hand side must be 'right' or 'left', got {side!r}")
    return out


def transform_points(poses, points):
    """Apply poses (..., 4, 4) to points (..., 3) given in each pose's local frame."""
    return (poses[..., :3, :3] @ points[..., None])[..., 0] + poses[..., :3, 3]


def joint_positions(q, side: str = "right"):
    """Origins of every link frame (..., 17, 3): the joint centres along each finger."""
    return forward_kinematics(q, side)[..., :3, 3]


assert len(LINK_NAMES) == NUM_JOINTS + 1
