"""One simulated XC330-M288-T: its control table with the access rules, and first-order position
dynamics under the current cap.

What is modelled (facts in ../shared/reference/leap.md, section 2):

* memory: every field of ``control_table.FIELDS`` at its address, little-endian; reserved bytes read 0;
* writes: whole fields only; read-only fields and EEPROM fields while Torque Enable = 1 give an access
  error (0x07); values outside a field's range a data range error (0x04); Goal Current beyond Current
  Limit (and Goal PWM/Velocity beyond theirs), or Goal Position outside the position limits in position
  mode (3), a data limit error (0x06). A refused write changes nothing, even the fields that were valid;
* switching Operating Mode resets the gains and profiles to their defaults and Goal Current to Current
  Limit; Min/Max Position Limit are enforced in mode 3 only (modes 4 and 5 ignore them);
* Hardware Error Status with the alert bit (0x80) in every status packet while it is non-zero; an error
  whose bit is in Shutdown(63) clears Torque Enable, and the motor stays limp until a reboot;
* reboot: RAM back to defaults, EEPROM kept, hardware error cleared, Goal Position := Present Position;
* the bus watchdog (98): with torque on, no instruction for ``value x 20 ms`` stops the motor, the
  register reads 255 and goal writes give a data range error until 0 is written to it;
* dynamics, in modes 3/4/5 with torque on: the position approaches Goal Position with a time constant
  set by the P gain, at a speed capped by the current cap (Goal Current in mode 5, Current Limit
  otherwise): zero current, no motion. Present Current is the share of the cap the motion needs; a finger
  stopped by an object (``obstruct``) presses with the whole cap;
* heat (``sim_thermal``): the current warms the motor, Present Temperature(146) reads it, and at its
  Temperature Limit(31) the motor raises the overheating bit and, as that bit is in Shutdown(63) by
  default, turns its torque off;
* power (``power_off``/``power_on``): an unpowered motor hears nothing and cannot move; power back is a
  boot (RAM to defaults: torque off, gains and Goal Current reset); ``factory_reset`` puts every field but
  ID and Baud Rate back to the factory value, as a spare motor out of the box or Dynamixel Wizard's reset.

Time comes from ``clock`` (monotonic seconds); the motor advances lazily whenever it is addressed.
"""
from __future__ import annotations

import math
import time

from . import control_table as ct
from .sim_thermal import ThermalModel
from .protocol import ERR_ACCESS, ERR_ALERT, ERR_DATA_LENGTH, ERR_DATA_LIMIT, ERR_DATA_RANGE, ERR_NONE

TICKS_PER_REV = 4096
# No-load speed 81 rev/min at 5 V, in ticks per second.
NO_LOAD_SPEED = 81.0 / 60.0 * TICKS_PER_REV
# The current cap at which the simulated motor reaches its no-load speed (mA).
FULL_SPEED_CURRENT = 600.0
# Position time constant at the reference P gain; it scales as 1/P.
TAU_AT_REFERENCE_P = 0.03
REFERENCE_P = 600.0
MAX_SUBSTEP = 0.005
VELOCITY_UNIT_RPM = 0.229
GAIN_FIELDS = ("velocity_i_gain", "velocity_p_gain", "position_d_gain", "position_i_gain", "position_p_gain",
               "feedforward_2nd_gain", "feedforward_1st_gain", "profile_acceleration", "profile_velocity")
GOAL_FIELDS = ("goal_pwm", "goal_current", "goal_velocity", "goal_position")


class SimMotor:
    def __init__(self, dxl_id: int, model: int = ct.MODEL_XC330_M288, baud_rate: int = 4_000_000,
                 position_ticks: float = 2048.0, return_delay_us: int = 500, clock=time.monotonic):
        self.clock = clock
        self.model = model
        self._defaults = {f.name: f.default for f in ct.FIELDS}
        if model == ct.MODEL_XL330_M288:
            self._defaults.update(ct.XL330_DEFAULTS)
        self.mem = bytearray(ct.TABLE_SIZE)
        for f in ct.FIELDS:
            self._put(f, self._defaults[f.name])
        self._put(ct.ID, dxl_id)
        self._put(ct.BAUD_RATE, ct.BAUD_INDEX[baud_rate])
        self._put(ct.RETURN_DELAY_TIME, int(return_delay_us) // 2)
        self.q = float(position_ticks)  # ticks
        self.v = 0.0                    # ticks/s
        self.current = 0.0              # mA
        self._put(ct.GOAL_POSITION, int(round(self.q)))
        self.t: float | None = None
        self.boot_time = clock()
        self.last_instruction_time = self.boot_time
        self.watchdog_tripped = False
        self.registered: tuple[int, bytes] | None = None
        # Fault injection: a silent motor neither hears nor answers anything; nor does an unpowered one.
        self.silent = False
        self.powered = True
        self.obstacle: tuple[float, int] | None = None  # (ticks, side): the finger cannot pass it
        self.thermal = ThermalModel()

    # --- raw memory ---------------------------------------------------------------------------------------

    def _put(self, f: ct.Field, value: int) -> None:
        self.mem[f.address:f.address + f.size] = (int(value) & ((1 << (8 * f.size)) - 1)).to_bytes(f.size, "little")

    def _get(self, f: ct.Field) -> int:
        return int.from_bytes(self.mem[f.address:f.address + f.size], "little", signed=f.signed)

    def get(self, name: str) -> int:
        """A field's value as the motor holds it (present values refreshed first)."""
        self.update()
        self._refresh_present()
        return self._get(ct.BY_NAME[name])

    def poke(self, name: str, value: int) -> None:
        """Set a field with no access rules (test and fault set-up only)."""
        self._put(ct.BY_NAME[name], value)
        if name == "present_position":
            self.q = float(value)

    @property
    def id(self) -> int:
        return self._get(ct.ID)

    @property
    def baud_rate(self) -> int:
        return ct.BAUD_RATES.get(self._get(ct.BAUD_RATE), 0)

    @property
    def return_delay_s(self) -> float:
        return self._get(ct.RETURN_DELAY_TIME) * 2e-6

    @property
    def status_return_level(self) -> int:
        return self._get(ct.BY_NAME["status_return_level"])

    @property
    def hardware_error(self) -> int:
        return self._get(ct.HARDWARE_ERROR_STATUS)

    @property
    def torque_enabled(self) -> bool:
        return bool(self._get(ct.TORQUE_ENABLE))

    def alert(self) -> int:
        return ERR_ALERT if self.hardware_error else 0

    # --- faults -------------------------------------------------------------------------------------------

    def raise_hardware_error(self, bits: int) -> None:
        """Set Hardware Error Status bits (e.g. HW_OVERLOAD); a shutdown bit clears Torque Enable."""
        self.update()
        self._set_error(bits)

    def _set_error(self, bits: int) -> None:
        self._put(ct.HARDWARE_ERROR_STATUS, self.hardware_error | bits)
        if bits & self._get(ct.SHUTDOWN):
            self._put(ct.TORQUE_ENABLE, 0)

    @property
    def listening(self) -> bool:
        return self.powered and not self.silent

    def obstruct(self, ticks: float | None) -> None:
        """An object at ``ticks`` (None: taken away): the finger cannot move past it from where it is now."""
        self.update()
        self.obstacle = None if ticks is None else (float(ticks), 1 if ticks >= self.q else -1)

    def power_off(self, now: float | None = None) -> None:
        self.update(now)
        self.powered = False
        self.v = self.current = 0.0

    def power_on(self, now: float | None = None) -> None:
        """Power back: the motor boots (RAM to defaults, torque off), EEPROM kept."""
        now = self.clock() if now is None else now
        self.update(now)
        self.powered = True
        self.reboot(now)

    def factory_reset(self) -> None:
        """Every field but ID and Baud Rate to its factory value (Protocol 2.0 factory reset option 0x02)."""
        self.update()
        for f in ct.FIELDS:
            if f.name not in ("id", "baud_rate"):
                self._put(f, self._defaults[f.name])
        self._put(ct.GOAL_POSITION, int(round(self.q)))

    # --- instructions -------------------------------------------------------------------------------------

    def touch(self, now: float | None = None) -> None:
        """An instruction packet reached this motor (feeds the bus watchdog)."""
        now = self.clock() if now is None else now
        self.update(now)
        self.last_instruction_time = now

    def read(self, address: int, length: int, now: float | None = None) -> tuple[int, bytes]:
        self.update(now)
        if length < 1 or address < 0 or address + length > ct.TABLE_SIZE:
            return ERR_DATA_LENGTH | self.alert(), b""
        self._refresh_present()
        return self.alert(), bytes(self.mem[address:address + length])

    def check_write(self, address: int, data: bytes) -> tuple[int, list[tuple[ct.Field, int]]]:
        items = []
        pos, end = address, address + len(data)
        torque = self.torque_enabled
        if not data:
            return ERR_DATA_LENGTH, []
        while pos < end:
            f = ct.BY_ADDRESS.get(pos)
            if f is None or not f.writable:
                return ERR_ACCESS, []
            if pos + f.size > end:
                return ERR_DATA_LENGTH, []
            if f.eeprom and torque:
                return ERR_ACCESS, []
            value = int.from_bytes(data[pos - address:pos - address + f.size], "little", signed=f.signed)
            if (f.lo is not None and value < f.lo) or (f.hi is not None and value > f.hi):
                return ERR_DATA_RANGE, []
            if f.name == "operating_mode" and value not in ct.OPERATING_MODES:
                return ERR_DATA_RANGE, []
            if f.limit is not None and abs(value) > self._get(ct.BY_NAME[f.limit]):
                return ERR_DATA_LIMIT, []
            if f.name in GOAL_FIELDS and self.watchdog_tripped:
                return ERR_DATA_RANGE, []
            if f.name == "goal_position" and self._get(ct.OPERATING_MODE) == ct.MODE_POSITION:
                lo, hi = self._get(ct.BY_NAME["min_position_limit"]), self._get(ct.BY_NAME["max_position_limit"])
                if not lo <= value <= hi:
                    return ERR_DATA_LIMIT, []
            if f.name == "torque_enable" and value and self.hardware_error & self._get(ct.SHUTDOWN):
                return ERR_ACCESS, []  # in shutdown: only a reboot brings torque back
            items.append((f, value))
            pos += f.size
        return ERR_NONE, items

    def write(self, address: int, data: bytes, now: float | None = None) -> int:
        """Write ``data`` at ``address``; returns the status error byte (0 = written)."""
        self.update(now)
        err, items = self.check_write(address, bytes(data))
        if err:
            return err | self.alert()
        for f, value in items:
            self._apply(f, value)
        return self.alert()

    def _apply(self, f: ct.Field, value: int) -> None:
        old = self._get(f)
        if f.name == "bus_watchdog" and self.watchdog_tripped:
            if value == 0:
                self.watchdog_tripped = False
            else:
                return
        self._put(f, value)
        if f.name == "operating_mode" and value != old:
            for name in GAIN_FIELDS:
                self._put(ct.BY_NAME[name], self._defaults[name])
            self._put(ct.GOAL_CURRENT, self._get(ct.CURRENT_LIMIT))
            self._put(ct.GOAL_POSITION, int(round(self.q)))
        elif f.name == "current_limit" and abs(self._get(ct.GOAL_CURRENT)) > value:
            self._put(ct.GOAL_CURRENT, value)
        elif f.name == "torque_enable" and value and not old:
            self.last_instruction_time = self.clock() if self.t is None else self.t

    def reboot(self, now: float | None = None) -> None:
        now = self.clock() if now is None else now
        self.update(now)
        for f in ct.FIELDS:
            if not f.eeprom and not f.name.startswith("present_"):
                self._put(f, self._defaults[f.name])
        self._put(ct.GOAL_CURRENT, self._get(ct.CURRENT_LIMIT))
        self._put(ct.GOAL_POSITION, int(round(self.q)))
        self.v = 0.0
        self.current = 0.0
        self.watchdog_tripped = False
        self.registered = None
        self.boot_time = now
        self.last_instruction_time = now

    # --- dynamics -----------------------------------------------------------------------------------------

    def current_cap(self) -> float:
        limit = float(self._get(ct.CURRENT_LIMIT))
        if self._get(ct.OPERATING_MODE) == ct.MODE_CURRENT_BASED_POSITION:
            return min(abs(float(self._get(ct.GOAL_CURRENT))), limit)
        return limit

    def update(self, now: float | None = None) -> None:
        now = self.clock() if now is None else now
        if self.t is None:
            self.t = now
            return
        dt = now - self.t
        if dt <= 0.0:
            return
        self.t = now
        self._heat(dt)
        wd = self._get(ct.BUS_WATCHDOG)
        if (wd and not self.watchdog_tripped and self.torque_enabled
                and now - self.last_instruction_time > wd * 0.020):
            self.watchdog_tripped = True
            self._put(ct.GOAL_POSITION, int(round(self.q)))
            self._put(ct.BUS_WATCHDOG, 0xFF)
        mode = self._get(ct.OPERATING_MODE)
        if not self.powered or not self.torque_enabled or mode not in (ct.MODE_POSITION, ct.MODE_EXTENDED_POSITION,
                                                   ct.MODE_CURRENT_BASED_POSITION):
            self.v = 0.0
            self.current = 0.0
            return
        target = float(self._get(ct.GOAL_POSITION))
        cap = self.current_cap()
        tau = TAU_AT_REFERENCE_P * REFERENCE_P / max(float(self._get(ct.POSITION_P_GAIN)), 1.0)
        vmax = NO_LOAD_SPEED * min(1.0, cap / FULL_SPEED_CURRENT)
        dt = min(dt, 5.0)  # long idle gaps: the motor has long settled
        step = 0.0
        h = 0.0
        while dt > 1e-12:
            h = min(dt, MAX_SUBSTEP)
            step = (target - self.q) * (1.0 - math.exp(-h / tau))
            lim = vmax * h
            step = max(-lim, min(lim, step))
            before = self.q
            self.q += step
            if self.obstacle is not None:
                at, side = self.obstacle
                self.q = min(self.q, max(at, before)) if side > 0 else max(self.q, min(at, before))
                step = self.q - before
            dt -= h
        self.v = step / h if h > 0 else 0.0
        demand = abs(target - self.q) / tau
        share = 1.0 if vmax <= 0 else min(1.0, demand / vmax)
        self.current = math.copysign(cap * share, target - self.q) if share > 1e-9 else 0.0

    def _heat(self, dt: float) -> None:
        """The current of the interval just ended warms the motor; at the Temperature Limit it overheats."""
        t = self.thermal.step(dt, abs(self.current) if self.powered else 0.0)
        if t >= self._get(ct.BY_NAME["temperature_limit"]) and not self.hardware_error & ct.HW_OVERHEATING:
            self._set_error(ct.HW_OVERHEATING)

    def _refresh_present(self) -> None:
        now = self.t if self.t is not None else self.clock()
        self._put(ct.PRESENT_POSITION, int(round(self.q)))
        rad_s = self.v * 2.0 * math.pi / TICKS_PER_REV
        units = rad_s / (VELOCITY_UNIT_RPM * 2.0 * math.pi / 60.0)
        self._put(ct.PRESENT_VELOCITY, int(round(units)))
        self._put(ct.PRESENT_CURRENT, int(round(self.current)))
        self._put(ct.BY_NAME["present_temperature"], int(round(self.thermal.temperature_c)))
        pwm_limit = self._get(ct.BY_NAME["pwm_limit"])
        cap = max(self.current_cap(), 1.0)
        self._put(ct.BY_NAME["present_pwm"], int(round(pwm_limit * max(-1.0, min(1.0, self.current / cap)))))
        moving = abs(units) > self._get(ct.BY_NAME["moving_threshold"])
        self._put(ct.BY_NAME["moving"], int(moving))
        self._put(ct.BY_NAME["realtime_tick"], int((now - self.boot_time) * 1000.0) % 32768)
        self._put(ct.BY_NAME["position_trajectory"], self._get(ct.GOAL_POSITION))
        self._put(ct.BY_NAME["registered_instruction"], int(self.registered is not None))
