"""Unit conversions between the simulator, the motor convention and Dynamixel register values.

Three conventions meet at the hand:
  * sim radians: 0 is the flat, open hand (the URDF's zero);
  * motor radians: sim + pi, so the open hand sits at the middle of the encoder's turn (2048 ticks);
  * ticks: the XC330's Present/Goal Position registers, 4096 per turn.

Going towards the motor we clamp to the joint limits (in current-based position mode the motors ignore
their own position limits, so software is the only guard) and round to the nearest tick (the official
API truncates, which turns pi - eps into 2047).
"""
from __future__ import annotations

import numpy as np

from .joints import LOWER, UPPER, check_joint_count

TICKS_PER_TURN = 4096
RAD_PER_TICK = 2.0 * np.pi / TICKS_PER_TURN
MOTOR_OFFSET = np.pi  # motor radians = sim radians + pi
# Present Velocity is in units of 0.229 rev/min.
RAD_PER_S_PER_VELOCITY_UNIT = 0.229 * 2.0 * np.pi / 60.0
# XC330/XL330 Present Current and Goal Current are in units of 1 mA (not 1.34 mA as for XH motors).
MA_PER_CURRENT_UNIT = 1.0


def sim_to_motor(q_sim):
    return np.asarray(q_sim, dtype=np.float64) + MOTOR_OFFSET


def motor_to_sim(q_motor):
    return np.asarray(q_motor, dtype=np.float64) - MOTOR_OFFSET


def motor_to_ticks(q_motor) -> np.ndarray:
    """Motor radians -> integer ticks, rounded to nearest (never truncated)."""
    return np.rint(np.asarray(q_motor, dtype=np.float64) / RAD_PER_TICK).astype(np.int64)


def ticks_to_motor(ticks) -> np.ndarray:
    return np.asarray(ticks, dtype=np.float64) * RAD_PER_TICK


def sim_to_ticks(q_sim, clamp: bool = True) -> np.ndarray:
    """Sim radians (..., 16) -> goal-position ticks, clamped to the joint limits by default.

    Non-finite input is refused: a NaN must never reach a motor.
    """
    q = np.asarray(q_sim, dtype=np.float64)
    check_joint_count(q, "sim_to_ticks")
    if not np.all(np.isfinite(q)):
        bad = np.argwhere(~np.isfinite(q))
        raise ValueError(f"sim_to_ticks: non-finite joint value(s) at index {bad[:, -1].tolist()}")
    if clamp:
        q = np.clip(q, LOWER, UPPER)
    return motor_to_ticks(sim_to_motor(q))


def ticks_to_sim(ticks) -> np.ndarray:
    return motor_to_sim(ticks_to_motor(ticks))


def limit_ticks() -> tuple[np.ndarray, np.ndarray]:
    """The joint limits as tick values (lower, upper) per motor; rounded inwards so they stay inside."""
    lo = np.ceil(sim_to_motor(LOWER) / RAD_PER_TICK).astype(np.int64)
    hi = np.floor(sim_to_motor(UPPER) / RAD_PER_TICK).astype(np.int64)
    return lo, hi


def to_unit_range(q_sim) -> np.ndarray:
    """Sim radians -> [-1, 1] over each joint's range (the LEAP API's `ones` convention)."""
    q = np.asarray(q_sim, dtype=np.float64)
    return (2.0 * q - UPPER - LOWER) / (UPPER - LOWER)


def from_unit_range(x) -> np.ndarray:
    """[-1, 1] per joint -> sim radians; inputs outside [-1, 1] are clipped first."""
    x = np.clip(np.asarray(x, dtype=np.float64), -1.0, 1.0)
    return 0.5 * (x + 1.0) * (UPPER - LOWER) + LOWER


def velocity_units_to_rad_s(v) -> np.ndarray:
    return np.asarray(v, dtype=np.float64) * RAD_PER_S_PER_VELOCITY_UNIT


def rad_s_to_velocity_units(w) -> np.ndarray:
    return np.rint(np.asarray(w, dtype=np.float64) / RAD_PER_S_PER_VELOCITY_UNIT).astype(np.int64)


def to_signed(value: int, bits: int) -> int:
    """Two's-complement interpretation of an unsigned register value of `bits` bits."""
    value &= (1 << bits) - 1
    return value - (1 << bits) if value >= 1 << (bits - 1) else value


def to_unsigned(value: int, bits: int) -> int:
    """A signed integer as the unsigned register value of `bits` bits (correct two's complement)."""
    lo, hi = -(1 << (bits - 1)), (1 << (bits - 1)) - 1
    if not lo <= value <= hi:
        raise ValueError(f"{value} does not fit in a signed {bits}-bit register")
    return value & ((1 << bits) - 1)
