"""The XC330-M288-T control table (XL330-M288-T has the same addresses): one table for the client and
the simulated motors.

Addresses, sizes, access and defaults from the ROBOTIS e-manual (see ../shared/reference/leap.md, section
2). EEPROM fields (address < 64) can only be written while Torque Enable is 0. Value ranges are the
e-manual's where it states them; a ``limit`` names the field that bounds a value at run time (Goal Current
by Current Limit, and so on).
"""
from __future__ import annotations

from dataclasses import dataclass

EEPROM_END = 64  # addresses below are EEPROM

MODEL_XC330_M288 = 1240
MODEL_XL330_M288 = 1200
SUPPORTED_MODELS = {MODEL_XC330_M288: "XC330-M288-T", MODEL_XL330_M288: "XL330-M288-T"}

# Operating Mode(11)
MODE_CURRENT = 0
MODE_VELOCITY = 1
MODE_POSITION = 3
MODE_EXTENDED_POSITION = 4
MODE_CURRENT_BASED_POSITION = 5
MODE_PWM = 16
OPERATING_MODES = (MODE_CURRENT, MODE_VELOCITY, MODE_POSITION, MODE_EXTENDED_POSITION,
                   MODE_CURRENT_BASED_POSITION, MODE_PWM)

# Baud Rate(8) register values
BAUD_RATES = {0: 9600, 1: 57600, 2: 115200, 3: 1_000_000, 4: 2_000_000, 5: 3_000_000, 6: 4_000_000}
BAUD_INDEX = {v: k for k, v in BAUD_RATES.items()}

# Hardware Error Status(70) bits
HW_INPUT_VOLTAGE = 0x01
HW_OVERHEATING = 0x04
HW_ENCODER = 0x08
HW_ELECTRICAL_SHOCK = 0x10
HW_OVERLOAD = 0x20
HW_ERROR_NAMES = {HW_INPUT_VOLTAGE: "input voltage", HW_OVERHEATING: "overheating", HW_ENCODER: "motor encoder",
                  HW_ELECTRICAL_SHOCK: "electrical shock", HW_OVERLOAD: "overload"}


def describe_hardware_error(bits: int) -> str:
    names = [name for bit, name in HW_ERROR_NAMES.items() if bits & bit]
    return ", ".join(names) if names else ("none" if not bits else f"0x{bits:02X}")


@dataclass(frozen=True)
class Field:
    name: str
    address: int
    size: int
    access: str          # "R" or "RW"
    default: int
    lo: int | None = None  # smallest accepted value (None: any)
    hi: int | None = None
    signed: bool = False
    limit: str | None = None  # field whose value bounds |value| at run time

    @property
    def eeprom(self) -> bool:
        return self.address < EEPROM_END

    @property
    def writable(self) -> bool:
        return "W" in self.access


FIELDS: tuple[Field, ...] = (
    # EEPROM
    Field("model_number", 0, 2, "R", MODEL_XC330_M288),
    Field("model_information", 2, 4, "R", 0),
    Field("firmware_version", 6, 1, "R", 52),
    Field("id", 7, 1, "RW", 1, 0, 252),
    Field("baud_rate", 8, 1, "RW", 1, 0, 6),
    Field("return_delay_time", 9, 1, "RW", 250, 0, 254),
    Field("drive_mode", 10, 1, "RW", 0, 0, 13),
    Field("operating_mode", 11, 1, "RW", MODE_POSITION, 0, 16),
    Field("secondary_id", 12, 1, "RW", 255, 0, 255),
    Field("protocol_type", 13, 1, "RW", 2, 1, 2),
    Field("homing_offset", 20, 4, "RW", 0, -1_044_479, 1_044_479, signed=True),
    Field("moving_threshold", 24, 4, "RW", 10, 0, 1023),
    Field("temperature_limit", 31, 1, "RW", 70, 0, 100),
    Field("max_voltage_limit", 32, 2, "RW", 70, 31, 70),
    Field("min_voltage_limit", 34, 2, "RW", 35, 31, 70),
    Field("pwm_limit", 36, 2, "RW", 885, 0, 885),
    Field("current_limit", 38, 2, "RW", 2352, 0, 2352),
    Field("velocity_limit", 44, 4, "RW", 350, 0, 2047),
    Field("max_position_limit", 48, 4, "RW", 4095, 0, 4095),
    Field("min_position_limit", 52, 4, "RW", 0, 0, 4095),
    Field("shutdown", 63, 1, "RW", 0x34, 0, 0x3F),
    # RAM
    Field("torque_enable", 64, 1, "RW", 0, 0, 1),
    Field("led", 65, 1, "RW", 0, 0, 1),
    Field("status_return_level", 68, 1, "RW", 2, 0, 2),
    Field("registered_instruction", 69, 1, "R", 0),
    Field("hardware_error_status", 70, 1, "R", 0),
    Field("velocity_i_gain", 76, 2, "RW", 1600, 0, 16383),
    Field("velocity_p_gain", 78, 2, "RW", 50, 0, 16383),
    Field("position_d_gain", 80, 2, "RW", 500, 0, 16383),
    Field("position_i_gain", 82, 2, "RW", 0, 0, 16383),
    Field("position_p_gain", 84, 2, "RW", 1100, 0, 16383),
    Field("feedforward_2nd_gain", 88, 2, "RW", 0, 0, 16383),
    Field("feedforward_1st_gain", 90, 2, "RW", 0, 0, 16383),
    Field("bus_watchdog", 98, 1, "RW", 0, 0, 127),
    Field("goal_pwm", 100, 2, "RW", 0, signed=True, limit="pwm_limit"),
    Field("goal_current", 102, 2, "RW", 2352, signed=True, limit="current_limit"),
    Field("goal_velocity", 104, 4, "RW", 0, signed=True, limit="velocity_limit"),
    Field("profile_acceleration", 108, 4, "RW", 0, 0, 32767),
    Field("profile_velocity", 112, 4, "RW", 0, 0, 32767),
    Field("goal_position", 116, 4, "RW", 0, -1_048_575, 1_048_575, signed=True),
    Field("realtime_tick", 120, 2, "R", 0),
    Field("moving", 122, 1, "R", 0),
    Field("moving_status", 123, 1, "R", 0),
    Field("present_pwm", 124, 2, "R", 0, signed=True),
    Field("present_current", 126, 2, "R", 0, signed=True),
    Field("present_velocity", 128, 4, "R", 0, signed=True),
    Field("present_position", 132, 4, "R", 0, signed=True),
    Field("velocity_trajectory", 136, 4, "R", 0, signed=True),
    Field("position_trajectory", 140, 4, "R", 0, signed=True),
    Field("present_input_voltage", 144, 2, "R", 50),
    Field("present_temperature", 146, 1, "R", 30),
)

BY_NAME: dict[str, Field] = {f.name: f for f in FIELDS}
BY_ADDRESS: dict[int, Field] = {f.address: f for f in FIELDS}
TABLE_SIZE = 256  # bytes of the simulated memory (indirect address/data regions are not modelled)

# XL330-M288-T differs only in some defaults.
XL330_DEFAULTS = {"model_number": MODEL_XL330_M288, "current_limit": 1750, "velocity_limit": 445,
                  "velocity_p_gain": 180, "position_d_gain": 0, "position_p_gain": 400, "shutdown": 0x35,
                  "goal_current": 1750}


def field(name: str) -> Field:
    return BY_NAME[name]


# Short names for the addresses the hand client uses.
MODEL_NUMBER = BY_NAME["model_number"]
ID = BY_NAME["id"]
BAUD_RATE = BY_NAME["baud_rate"]
RETURN_DELAY_TIME = BY_NAME["return_delay_time"]
OPERATING_MODE = BY_NAME["operating_mode"]
CURRENT_LIMIT = BY_NAME["current_limit"]
SHUTDOWN = BY_NAME["shutdown"]
TORQUE_ENABLE = BY_NAME["torque_enable"]
HARDWARE_ERROR_STATUS = BY_NAME["hardware_error_status"]
POSITION_D_GAIN = BY_NAME["position_d_gain"]
POSITION_I_GAIN = BY_NAME["position_i_gain"]
POSITION_P_GAIN = BY_NAME["position_p_gain"]
BUS_WATCHDOG = BY_NAME["bus_watchdog"]
GOAL_CURRENT = BY_NAME["goal_current"]
GOAL_POSITION = BY_NAME["goal_position"]
PRESENT_CURRENT = BY_NAME["present_current"]
PRESENT_VELOCITY = BY_NAME["present_velocity"]
PRESENT_POSITION = BY_NAME["present_position"]
PRESENT_TEMPERATURE = BY_NAME["present_temperature"]
TEMPERATURE_LIMIT = BY_NAME["temperature_limit"]

# Present Current(126, 2) + Present Velocity(128, 4) + Present Position(132, 4): one 10-byte block.
STATE_ADDRESS = PRESENT_CURRENT.address
STATE_LENGTH = PRESENT_POSITION.address + PRESENT_POSITION.size - PRESENT_CURRENT.address  # 10
