"""The LEAP hand: joint table, forward kinematics, collision primitives and unit conversions.

This package is the single source of truth used by the simulator, the planner and the driver.
"""
from .joints import (JOINT_NAMES, JOINTS, LOWER, MOTOR_IDS, NUM_JOINTS, UPPER, Joint, check_joint_count,
                     clamp_to_limits, joint_names, limit_violations)
from .kinematics import FINGERTIP_LINKS, LINK_INDEX, LINK_NAMES, forward_kinematics, joint_positions, transform_points
from .collision import BOX, CAPSULE, PRIMITIVES, primitive_poses
from . import conversions

__all__ = [
    "JOINT_NAMES", "JOINTS", "LOWER", "MOTOR_IDS", "NUM_JOINTS", "UPPER", "Joint", "check_joint_count",
    "clamp_to_limits", "joint_names", "limit_violations", "FINGERTIP_LINKS", "LINK_INDEX", "LINK_NAMES",
    "forward_kinematics", "joint_positions", "transform_points", "BOX", "CAPSULE", "PRIMITIVES",
    "primitive_poses", "conversions", "fingertip_positions",
]


def fingertip_positions(q, side: str = "right"):
    """Fingertip points (..., 4, 3) in the palm frame, in FINGERS order (index, middle, ring, thumb).

    Each is the centre of the fingertip capsule's rounded end; the surface lies FINGER_RADIUS beyond it.
    """
    import numpy as np

    from .collision import TIP_POINTS

    poses = forward_kinematics(q, side)
    tips = []
    for finger in ("index", "middle", "ring", "thumb"):
        link = FINGERTIP_LINKS[finger]
        local = np.array(TIP_POINTS[link], dtype=np.float64)
        if side == "left":
            local = local * np.array([1.0, -1.0, 1.0])
        p = poses[..., LINK_INDEX[link], :, :]
        tips.append(transform_points(p, local if isinstance(q, np.ndarray) else p.new_tensor(local)))
    stack = np.stack if isinstance(q, np.ndarray) else __import__("torch").stack
    return stack(tips, -2)
