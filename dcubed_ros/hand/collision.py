"""Collision primitives of the LEAP hand: capsules along the finger phalanges and a box for the palm.

The LEAP hand's meshes are not needed for manipulating dough; the simulator (like DexDeform with the
Shadow hand) collides against a few analytic shapes. Each primitive is rigidly attached to one link:
  * a capsule lies along its local y axis, from -half_length to +half_length, with a radius;
  * a box has half extents along its local x, y, z.
Sizes are in metres; the simulator scales them into its unit-cube domain.

The URDF's joint origins sit on the joint axes, which are offset from the finger's centre line (the MCP
side joint is beside the finger). So the capsules are laid out on the centre line of the open hand (the
line through the DIP joint and the fingertip frame), between the stations where each phalanx starts and
ends, and attached to the link that carries that phalanx. Radii follow the XC330 motor bodies (about
20 mm wide) that form the LEAP fingers.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .kinematics import LINK_INDEX, forward_kinematics

CAPSULE, BOX = 0, 1

CAPSULE, BOX = 0, 1
FINGER_RADIUS = 0.011  # m
# Fingertip end points in the distal link frames (the finger continues along local -y there).
TIP_POINTS = {
    "fingertip": (0.0, -0.036, 0.0),
    "fingertip_2": (0.0, -0.036, 0.0),
    "fingertip_3": (0.0, -0.036, 0.0),
    "thumb_fingertip": (0.0, -0.044, 0.0),
}
# Phalanges per finger: (link that carries it, link frame where it starts, link frame or tip where it ends).
PHALANGES = {
    "index": (("pip", "mcp_joint", "dip"), ("dip", "dip", "fingertip"), ("fingertip", "fingertip", "tip")),
    "middle": (("pip_2", "mcp_joint_2", "dip_2"), ("dip_2", "dip_2", "fingertip_2"),
               ("fingertip_2", "fingertip_2", "tip")),
    "ring": (("pip_3", "mcp_joint_3", "dip_3"), ("dip_3", "dip_3", "fingertip_3"), ("fingertip_3", "fingertip_3", "tip")),
    "thumb": (("thumb_pip", "thumb_pip", "thumb_dip"), ("thumb_dip", "thumb_dip", "thumb_fingertip"),
              ("thumb_fingertip", "thumb_fingertip", "tip")),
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
    zero = forward_kinematics(np.zeros(16))  # link poses of the open hand
    for finger, phalanges in PHALANGES.items():
        tip_link = phalanges[-1][0]
        # the finger's centre line: through the distal link's origin, along the finger's direction
        tip = zero[LINK_INDEX[tip_link]] @ np.array([*TIP_POINTS[tip_link], 1.0])
        origin = zero[LINK_INDEX[tip_link], :3, 3]
        direction = (tip[:3] - origin) / np.linalg.norm(tip[:3] - origin)

        def on_centre_line(p):
            return origin + np.dot(p - origin, direction) * direction

        for link, start, end in phalanges:
            a = on_centre_line(zero[LINK_INDEX[start], :3, 3])
            b = tip[:3] if end == "tip" else on_centre_line(zero[LINK_INDEX[end], :3, 3])
            to_link = np.linalg.inv(zero[LINK_INDEX[link]])
            a_l, b_l = (to_link @ np.append(a, 1.0))[:3], (to_link @ np.append(b, 1.0))[:3]
            frame, half = _segment_frame(a_l, b_l)
            prims.append(Primitive(f"{finger}:{link}", link, CAPSULE, frame, (FINGER_RADIUS, half, 0.0)))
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
