"""Exceptions of the hand bus. Each names the motors (ID and joint) it is about."""
from __future__ import annotations

from ..hand import JOINT_NAMES


def motor_label(dxl_id: int) -> str:
    name = JOINT_NAMES[dxl_id] if 0 <= dxl_id < len(JOINT_NAMES) else "?"
    return f"motor {dxl_id} ({name})"


def motors_label(ids) -> str:
    """The motors by ID and joint; the whole hand as 'all 16 motors' (a line of 16 names reads badly)."""
    ids = list(ids)
    if sorted(ids) == list(range(len(JOINT_NAMES))):
        return f"all {len(JOINT_NAMES)} motors"
    return ", ".join(motor_label(i) for i in ids)


class BusError(RuntimeError):
    """A problem on the Dynamixel bus; ``motor_ids`` lists the motors concerned (empty: the whole bus)."""

    def __init__(self, message: str, motor_ids=()):
        super().__init__(message)
        self.motor_ids = tuple(motor_ids)


class BusDisconnected(BusError):
    """The serial port failed or went away (USB adapter unplugged, port closed)."""


class MotorNotResponding(BusError):
    """One or more motors did not answer (timeout), e.g. a broken cable or a motor without power."""

    def __init__(self, motor_ids, detail: str = ""):
        msg = f"no answer from {motors_label(motor_ids)}" + (f": {detail}" if detail else "")
        super().__init__(msg, motor_ids)


class CommunicationError(BusError):
    """A corrupt or unexpected status packet (CRC error, wrong length) that a retry did not cure."""


class HardwareFault(BusError):
    """A motor reports Hardware Error Status bits (overload, overheating, ...); ``bits`` maps ID -> bits."""

    def __init__(self, bits: dict[int, int]):
        from .control_table import describe_hardware_error

        self.bits = dict(bits)
        parts = [f"{motor_label(i)}: {describe_hardware_error(b)} (0x{b:02X})" for i, b in sorted(bits.items())]
        super().__init__("hardware error on " + "; ".join(parts), sorted(bits))


class MotorConfigError(BusError):
    """A register did not take the value written (status error, or a read-back that differs)."""
