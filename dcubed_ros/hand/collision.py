"""Collision primitives of the LEAP hand: one capsule per finger link and a box for the palm.

The LEAP hand's meshes are not needed for manipulating dough; the simulator (like DexDeform with the
Shadow hand) collides against a few analytic shapes. Each primitive is rigidly attached to one link:
  * a capsule lies along its local y axis, from -half_length to +half_length, with a radius;
  * a box has half extents along its local x, y, z.
Sizes are in metres; the simulator scales them into its unit-cube domain.

Capsules run between consecutive joint centres (so they follow the chain exactly) and, for the
distal links, out to an estimated fingertip point. Radii follow the XC330 motor bodies (about 20 mm
wide) that form the LEAP fingers.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .kinematics import JOINT_ORIGINS, LINK_INDEX, forward_kinematics

CAPSULE, BOX = 0, 1

FINGER_RADIUS = 0.011  # m
THUMB_RADIUS = 0.011
# Fingertip end points in the distal link frames (the finger continues along local -y there).
TIP_POINTS = {
    "fingertip": (0.0, -0.036, 0.0),
    "fingertip_2": (0.0, -0.036, 0.0),
    "fingertip_3": (0.0, -0.036, 0.0),
    "thumb_fingertip": (0.0, -0.044, 0.0),
}
# The palm: a slab behind the MCP joints (fingers point along palm +x, the palm faces -z).
PALM_CENTRE = (-0.047, -0.022, -0.016)
PALM_HALF_EXTENTS = (0.042, 0.058, 0.014)


@dataclass(frozen=True)
class Primitive:
    name: str
    link: str
    kind: int  # CAPSULE or BOX
    local: np.ndarray  # (4, 4): primitive frame in the link frame
    size: tuple[float, float, float]  # capsule: (radius, half_length, 0); box: half extents


def _segment_frame(a, b) -> tuple[np.ndarray, float]:
    """A frame at the midpoint of segment a-b with its y axis along b - a; returns it and half the length."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = b - a
    length = float(np.linalg.norm(d))
    y = d / length
    helper = np.array([1.0, 0.0, 0.0]) if abs(y[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    x = np.cross(y, helper)
    x /= np.linalg.norm(x)
    z = np.cross(x, y)
    t = np.eye(4)
    t[:3, 0], t[:3, 1], t[:3, 2], t[:3, 3] = x, y, z, 0.5 * (a + b)
    return t, 0.5 * length


def _build_primitives() -> tuple[Primitive, ...]:
    prims = []
    palm = np.eye(4)
    palm[:3, 3] = PALM_CENTRE
    prims.append(Primitive("palm", "palm_lower", BOX, palm, PALM_HALF_EXTENTS))
    for motor_id in sorted(JOINT_ORIGINS):
        parent, child, xyz, _ = JOINT_ORIGINS[motor_id]
        if parent == "palm_lower":
            continue  # these segments lie inside the palm box
        radius = THUMB_RADIUS if child.startswith("thumb") else FINGER_RADIUS
        frame, half = _segment_frame((0.0, 0.0, 0.0), xyz)
        prims.append(Primitive(f"{parent}->{child}", parent, CAPSULE, frame, (radius, half, 0.0)))
    for link, tip in TIP_POINTS.items():
        radius = THUMB_RADIUS if link.startswith("thumb") else FINGER_RADIUS
        frame, half = _segment_frame((0.0, 0.0, 0.0), tip)
        prims.append(Primitive(f"{link}->tip", link, CAPSULE, frame, (radius, half, 0.0)))
    return tuple(prims)


PRIMITIVES: tuple[Primitive, ...] = _build_primitives()
PRIMITIVE_LINKS = np.array([LINK_INDEX[p.link] for p in PRIMITIVES])
PRIMITIVE_LOCAL = np.stack([p.local for p in PRIMITIVES])  # (P, 4, 4)
PRIMITIVE_KIND = np.array([p.kind for p in PRIMITIVES], dtype=np.int32)
PRIMITIVE_SIZE = np.array([p.size for p in PRIMITIVES], dtype=np.float64)  # (P, 3)


def primitive_poses(q, side: str = "right"):
    """Poses (..., P, 4, 4) of every collision primitive in the palm frame, for joints q (..., 16)."""
    links = forward_kinematics(q, side)
    local = PRIMITIVE_LOCAL
    if side == "left":  # mirror the attachment too, so the primitive frame stays right-handed
        m = np.diag([1.0, -1.0, 1.0, 1.0])
        local = m @ local @ m
    try:
        import torch

        if isinstance(links, torch.Tensor):
            local = torch.as_tensor(local, dtype=links.dtype, device=links.device)
    except ImportError:  # pragma: no cover
        pass
    return links[..., PRIMITIVE_LINKS, :, :] @ local


def capsule_endpoints(poses: np.ndarray) -> np.ndarray:
    """End points (..., P, 2, 3) of each primitive's axis (boxes give their local y extent)."""
    half = PRIMITIVE_SIZE[:, 1]
    y = poses[..., :3, 1]
    c = poses[..., :3, 3]
    return np.stack([c - half[:, None] * y, c + half[:, None] * y], -2)
