"""The LEAP hand's joint table: the one place that says which joint is which.

Everything that names or limits a joint -- the simulator, the planner's trajectories, the driver and the
bus -- reads this table. Joints are listed in Dynamixel motor-ID order 0..15 (index, middle, ring, thumb;
for each finger MCP side, MCP forward, PIP, DIP as the official LEAP API orders them).

Limits are in the *sim convention* (0 = the open, flat hand; positive closes), taken from the public LEAP
hand URDF (see ../shared/reference/leap_hand_kinematics.md). The motor convention adds pi.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

NUM_JOINTS = 16
LEFT_PREFIX = "left_"


@dataclass(frozen=True)
class Joint:
    motor_id: int
    name: str
    finger: str
    lower: float  # rad, sim convention
    upper: float  # rad, sim convention


JOINTS: tuple[Joint, ...] = (
    Joint(0, "index_mcp_side", "index", -1.047, 1.047),
    Joint(1, "index_mcp_forward", "index", -0.314, 2.23),
    Joint(2, "index_pip", "index", -0.506, 1.885),
    Joint(3, "index_dip", "index", -0.366, 2.042),
    Joint(4, "middle_mcp_side", "middle", -1.047, 1.047),
    Joint(5, "middle_mcp_forward", "middle", -0.314, 2.23),
    Joint(6, "middle_pip", "middle", -0.506, 1.885),
    Joint(7, "middle_dip", "middle", -0.366, 2.042),
    Joint(8, "ring_mcp_side", "ring", -1.047, 1.047),
    Joint(9, "ring_mcp_forward", "ring", -0.314, 2.23),
    Joint(10, "ring_pip", "ring", -0.506, 1.885),
    Joint(11, "ring_dip", "ring", -0.366, 2.042),
    Joint(12, "thumb_cmc", "thumb", -0.349, 2.094),
    Joint(13, "thumb_axl", "thumb", -0.47, 2.443),
    Joint(14, "thumb_mcp", "thumb", -1.20, 1.90),
    Joint(15, "thumb_ipl", "thumb", -1.34, 1.88),
)

FINGERS = ("index", "middle", "ring", "thumb")
JOINT_NAMES: tuple[str, ...] = tuple(j.name for j in JOINTS)
MOTOR_IDS: tuple[int, ...] = tuple(j.motor_id for j in JOINTS)
LOWER = np.array([j.lower for j in JOINTS], dtype=np.float64)
UPPER = np.array([j.upper for j in JOINTS], dtype=np.float64)

# Joint speed limit from the URDF (rad/s); the driver applies a stricter configurable one.
URDF_VELOCITY_LIMIT = 8.48
URDF_EFFORT_LIMIT = 0.95  # N m


def joint_names(side: str = "right") -> list[str]:
    """Joint names for one hand in motor-ID order; the left hand's carry the `left_` prefix."""
    if side == "right":
        return list(JOINT_NAMES)
    if side == "left":
        return [LEFT_PREFIX + n for n in JOINT_NAMES]
    raise ValueError(f"hand side must be 'right' or 'left', got {side!r}")


def clamp_to_limits(q: np.ndarray) -> np.ndarray:
    """Clamp sim-convention joint angles (..., 16) into the joint limits."""
    q = np.asarray(q, dtype=np.float64)
    check_joint_count(q)
    return np.clip(q, LOWER, UPPER)


def check_joint_count(q: np.ndarray, where: str = "joint vector") -> None:
    if q.shape[-1:] != (NUM_JOINTS,):
        raise ValueError(f"{where}: expected {NUM_JOINTS} LEAP hand joints in the last axis, got shape {q.shape}")


def limit_violations(q: np.ndarray, tol: float = 1e-9) -> list[str]:
    """Human-readable list of joints of a single configuration (16,) that are outside their limits."""
    q = np.asarray(q, dtype=np.float64).reshape(NUM_JOINTS)
    out = []
    for j, v in zip(JOINTS, q):
        if not np.isfinite(v):
            out.append(f"{j.name} (motor {j.motor_id}) is {v}")
        elif v < j.lower - tol or v > j.upper + tol:
            out.append(f"{j.name} (motor {j.motor_id}) = {v:.4f} rad outside [{j.lower}, {j.upper}]")
    return out
