"""The LEAP hand client: 16 XC330 motors on one Dynamixel bus, through dynamixel-sdk.

Start-up follows the official LEAP hand API (../shared/reference/leap.md, section 2): Operating Mode 5
(current-based position) by sync write with torque off, torque on, Position P/I/D gains (the side joints
0, 4, 8 at 0.75 of P and D), Goal Current as the current cap, then the home pose. Added here, because the
official API lacks them:

* every EEPROM/RAM setting is read back and a motor that did not take it is named in the exception;
  Goal Position is set to the present position before torque comes on (no jump), and the current cap
  must not exceed the motor's Current Limit(38);
* positions are clamped to the joint limits in software (mode 5 ignores the motors' position limits)
  and rate-limited to a joint speed; NaN never reaches the bus;
* one fast sync read (0x8A) of present current + velocity + position for all motors, with the classic
  sync read as a fallback; the status error byte of every motor is kept (dynamixel-sdk's group readers
  drop it), so a hardware alert is seen on the next read, and Hardware Error Status(70) is polled too;
* a failed read raises (naming the silent motors); a stale reading is never returned as new. The classic
  sync read collects every status packet that arrives in one transfer, so a whole bus gone quiet is
  named in two timeouts, not a ping per motor;
* a real lock around the port (the SDK's ``is_using`` is a flag, not a lock), so the flag is cleared after
  every transfer, failed or not: the SDK sets it in ``txPacket`` and clears it only at the end of a
  receive, so a sync read that never received (no motor asked, an exception, an early return) would
  leave every later call answering "Port is in use!". A vanished USB adapter (EIO from termios too)
  is ``BusDisconnected``, and the port can be opened again;
* after a fault, ``recover`` finds the motors that lost their settings (a power cycle resets RAM; a spare
  motor has factory EEPROM) and configures them again, holding where they are; the others kept holding;
* a current cap per motor (``set_current_cap``, used to derate a hot motor) that ``configure`` keeps, and
  Present Temperature(146) and Temperature Limit(31) read as group reads.

Positions are in sim radians (hand convention: 0 = flat open hand), velocities in rad/s, currents in mA.
"""
from __future__ import annotations

import logging
import termios
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from ..hand import JOINT_NAMES, LOWER, MOTOR_IDS, NUM_JOINTS, UPPER, conversions
from . import control_table as ct
from .errors import (BusDisconnected, BusError, CommunicationError, HardwareFault, MotorConfigError,
                     MotorNotResponding, motor_label, motors_label)

log = logging.getLogger("dcubed_ros.bus.leap_client")

SIDE_JOINT_IDS = (0, 4, 8)  # index/middle/ring MCP side: the official API runs them at 0.75 of P and D
FAST_READ_FAILURES_BEFORE_FALLBACK = 3


@dataclass
class HandConfig:
    port: str = "sim:"
    baudrate: int = 4_000_000
    kp: int = 600
    ki: int = 0
    kd: int = 200
    side_gain_scale: float = 0.75
    current_limit_ma: int = 350       # Goal Current(102): the current cap in mode 5
    max_joint_speed: float = 3.0      # rad/s; 0 = no limit
    speed_limit_max_dt: float = 0.05  # s; the step allowed after a pause in writing is speed x this at most
    return_delay_us: int = 0          # Return Delay Time(9) written at start-up (EEPROM, only if different)
    bus_watchdog_ms: int = 0          # Bus Watchdog(98), 20 ms units; 0 = off
    latency_timer_ms: float = 16.0    # dynamixel-sdk's LATENCY_TIMER (its read timeouts); 1 with a 1 ms FTDI timer
    ping_retries: int = 3
    retries: int = 2                  # single reads/writes repeated on a lost or corrupt status packet
    reboot_on_start_error: bool = True  # a motor in hardware-error shutdown at start-up is rebooted
    ids: tuple = MOTOR_IDS

    @classmethod
    def from_dict(cls, d: dict) -> "HandConfig":
        known = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        return cls(**known)


@dataclass
class HandState:
    """One reading of the motors in ``ids`` (motor order), taken at ``stamp`` (time.monotonic)."""
    stamp: float
    ids: tuple
    position: np.ndarray   # sim rad
    velocity: np.ndarray   # rad/s
    current: np.ndarray    # mA
    errors: dict = field(default_factory=dict)  # motor id -> status error byte, where non-zero

    @property
    def names(self) -> list[str]:
        return [JOINT_NAMES[i] for i in self.ids]


def _install_sim_port(port: str) -> None:
    from .sim_bus import is_sim_port

    if is_sim_port(port):
        from . import fake_serial

        fake_serial.install()


class LeapHandClient:
    def __init__(self, config: HandConfig | None = None, **overrides):
        import dynamixel_sdk as sdk

        self.sdk = sdk
        cfg = config or HandConfig()
        for k, v in overrides.items():
            setattr(cfg, k, v)
        self.config = cfg
        self.ids = tuple(int(i) for i in cfg.ids)
        if sorted(self.ids) != list(range(NUM_JOINTS)):
            raise ValueError(f"a LEAP hand has motors 0..{NUM_JOINTS - 1}, got {self.ids}")
        self.lock = threading.RLock()
        self.port = None
        self.ph = sdk.PacketHandler(2.0)
        self.fast_read = True
        self._fast_failures = 0
        self.connected = False
        self.commanded: np.ndarray | None = None  # sim rad, last goal written
        self._last_write_time: float | None = None
        self._writer = None
        self.caps = {i: int(cfg.current_limit_ma) for i in self.ids}  # Goal Current per motor (mA)
        self.temperature_limits: dict[int, int] = {}  # Temperature Limit(31) per motor, read by configure
        self.stats = {"fast_reads": 0, "classic_reads": 0, "fast_read_failures": 0, "writes": 0}

    # --- low-level helpers --------------------------------------------------------------------------------

    def _sdk_call(self, fn, *args, rx_follows: bool = False):
        """Run one SDK call; a serial exception (vanished adapter) becomes BusDisconnected. The port's
        ``is_using`` is cleared afterwards, unless ``rx_follows`` (a sync read's Tx that succeeded: its
        receive comes next and clears it)."""
        ok = False
        try:
            out = fn(*args)
            ok = True
            return out
        except (OSError, termios.error, self._serial_exception()) as e:
            self.connected = False
            if isinstance(e, termios.error) and len(e.args) == 2:  # tcflush on a vanished tty: (5, 'Input/...')
                e = OSError(*e.args)
            raise BusDisconnected(f"serial port {self.config.port}: {e}") from e
        except Exception as e:  # noqa: BLE001 (an SDK parsing slip on a garbled packet)
            raise CommunicationError(f"dynamixel-sdk {getattr(fn, '__name__', 'call')}: {e!r}") from e
        finally:
            if self.port is not None and not (rx_follows and ok and out == self.sdk.COMM_SUCCESS):
                self.port.is_using = False  # else every later call is COMM_PORT_BUSY

    @staticmethod
    def _serial_exception():
        import serial

        return serial.SerialException

    def _check(self, dxl_id: int, result: int, error: int, what: str) -> None:
        if result != self.sdk.COMM_SUCCESS:
            if result == self.sdk.COMM_RX_TIMEOUT:
                raise MotorNotResponding([dxl_id], what)
            raise CommunicationError(f"{motor_label(dxl_id)}: {what}: {self.ph.getTxRxResult(result)}", [dxl_id])
        if error & 0x7F:
            raise MotorConfigError(f"{motor_label(dxl_id)}: {what}: {self.ph.getRxPacketError(error)}", [dxl_id])

    def _retrying(self, fn, *args):
        """An SDK TxRx call, repeated (``retries`` times at most) while no good status packet comes back:
        a lost or corrupt packet is retried, a status error is not."""
        for _attempt in range(self.config.retries + 1):
            out = self._sdk_call(fn, *args)
            if out[-2] == self.sdk.COMM_SUCCESS:
                break
        return out

    def _write(self, dxl_id: int, f: ct.Field, value: int) -> int:
        """Write one field with a status reply; returns the status error byte (alert bit included)."""
        fn = {1: self.ph.write1ByteTxRx, 2: self.ph.write2ByteTxRx, 4: self.ph.write4ByteTxRx}[f.size]
        raw = conversions.to_unsigned(int(value), 8 * f.size) if f.signed else int(value)
        result, error = self._retrying(fn, self.port, dxl_id, f.address, raw)
        self._check(dxl_id, result, error, f"write {f.name}={value}")
        return error

    def _read(self, dxl_id: int, f: ct.Field) -> int:
        fn = {1: self.ph.read1ByteTxRx, 2: self.ph.read2ByteTxRx, 4: self.ph.read4ByteTxRx}[f.size]
        value, result, error = self._retrying(fn, self.port, dxl_id, f.address)
        self._check(dxl_id, result, error, f"read {f.name}")
        return conversions.to_signed(value, 8 * f.size) if f.signed else value

    def _read_many(self, ids, f: ct.Field) -> dict[int, int]:
        """One field of ``ids`` by one group read."""
        blocks, _ = self._group_read(tuple(ids), f.address, f.size)
        return {i: int.from_bytes(blocks[i], "little", signed=f.signed) for i in ids}

    def _sync_write(self, f: ct.Field, values: dict[int, int]) -> None:
        group = self.sdk.GroupSyncWrite(self.port, self.ph, f.address, f.size)
        for dxl_id, value in values.items():
            raw = conversions.to_unsigned(int(value), 8 * f.size) if f.signed else int(value)
            group.addParam(dxl_id, list(raw.to_bytes(f.size, "little")))
        result = self._sdk_call(group.txPacket)
        if result != self.sdk.COMM_SUCCESS:
            raise CommunicationError(f"sync write {f.name}: {self.ph.getTxRxResult(result)}")

    # --- connection and start-up --------------------------------------------------------------------------

    def open(self) -> None:
        """Open the serial port as the official API does (openPort, then setBaudRate)."""
        import dynamixel_sdk.port_handler as port_handler

        with self.lock:
            _install_sim_port(self.config.port)
            port_handler.LATENCY_TIMER = self.config.latency_timer_ms
            self.close()
            port = self.sdk.PortHandler(self.config.port)
            self.port = port
            try:
                ok = port.openPort() and port.setBaudRate(self.config.baudrate)
            except (OSError, self._serial_exception()) as e:
                self.port = None
                raise BusDisconnected(f"cannot open serial port {self.config.port}: {e}") from e
            if not ok:
                self.port = None
                raise BusDisconnected(f"cannot open serial port {self.config.port} at {self.config.baudrate} baud")
            self._writer = self.sdk.GroupSyncWrite(port, self.ph, ct.GOAL_POSITION.address, ct.GOAL_POSITION.size)
            self.connected = True

    def close(self) -> None:
        with self.lock:
            if self.port is not None:
                try:
                    self.port.closePort()
                except Exception:  # noqa: BLE001 (closing a dead port)
                    pass
            self.port = None
            self.connected = False

    def ping_all(self) -> dict[int, int]:
        """Model number of every motor; raises MotorNotResponding naming all that stay silent."""
        models, silent = {}, []
        with self.lock:
            for dxl_id in self.ids:
                for _ in range(max(1, self.config.ping_retries)):
                    model, result, _err = self._sdk_call(self.ph.ping, self.port, dxl_id)
                    if result == self.sdk.COMM_SUCCESS:
                        models[dxl_id] = model
                        break
                else:
                    silent.append(dxl_id)
        if silent:
            raise MotorNotResponding(silent, "ping")
        wrong = {i: m for i, m in models.items() if m not in ct.SUPPORTED_MODELS}
        if wrong:
            raise MotorConfigError("not an XC330/XL330-M288: " + ", ".join(
                f"{motor_label(i)} is model {m}" for i, m in wrong.items()), sorted(wrong))
        return models

    def start(self, home: bool = False) -> None:
        """Open, find all 16 motors and configure them; hold the present position (or go home)."""
        with self.lock:
            self.open()
            self.ping_all()
            self.configure()
        if home:
            self.move_to(np.zeros(NUM_JOINTS))

    def configure(self, ids=None) -> None:
        """The start-up sequence on ``ids`` (all motors by default); the motors end holding their present
        position with torque on. Registers are read by group reads (a handful of transfers for 16 motors,
        so a recovery after a power cut takes a fraction of a second)."""
        cfg = self.config
        ids = tuple(self.ids if ids is None else ids)
        with self.lock:
            # Motors left in hardware-error shutdown are limp; a reboot clears the error.
            errors = {i: b for i, b in self._read_many(ids, ct.HARDWARE_ERROR_STATUS).items() if b}
            if errors:
                if not cfg.reboot_on_start_error:
                    raise HardwareFault(errors)
                log.warning("rebooting motors in hardware error: %s", HardwareFault(errors))
                for i in errors:
                    self._reboot_one(i)
            caps = {i: self.caps[i] for i in ids}
            limits = self._read_many(ids, ct.CURRENT_LIMIT)
            low = [i for i, lim in limits.items() if caps[i] > lim]
            if low:
                raise MotorConfigError(
                    "current cap exceeds Current Limit(38) of " + ", ".join(
                        f"{motor_label(i)} ({caps[i]} > {limits[i]} mA)" for i in low), low)
            self.temperature_limits.update(self._read_many(ids, ct.TEMPERATURE_LIMIT))
            # EEPROM writes need torque off: Operating Mode 5 and Return Delay Time.
            modes = self._read_many(ids, ct.OPERATING_MODE)
            delays = self._read_many(ids, ct.RETURN_DELAY_TIME)
            rdt = int(round(cfg.return_delay_us / 2))
            need_eeprom = [i for i in ids if modes[i] != ct.MODE_CURRENT_BASED_POSITION or delays[i] != rdt]
            if need_eeprom:
                torque = self._read_many(need_eeprom, ct.TORQUE_ENABLE)
                for i in need_eeprom:
                    if torque[i]:
                        log.warning("%s: torque off to change Operating Mode/Return Delay Time", motor_label(i))
                        self._write(i, ct.TORQUE_ENABLE, 0)
                self._sync_write(ct.OPERATING_MODE, {i: ct.MODE_CURRENT_BASED_POSITION for i in need_eeprom})
                for i in need_eeprom:
                    if delays[i] != rdt:
                        self._write(i, ct.RETURN_DELAY_TIME, rdt)
            self._verify(ids, ct.OPERATING_MODE, {i: ct.MODE_CURRENT_BASED_POSITION for i in ids})
            # Gains, the current cap, the watchdog (RAM).
            gains = self._gains(ids)
            for f, values in gains.items():
                self._sync_write(f, values)
            self._sync_write(ct.GOAL_CURRENT, caps)
            wd = int(round(cfg.bus_watchdog_ms / 20.0))
            if wd or any(self._read_many(ids, ct.BUS_WATCHDOG).values()):
                for i in ids:
                    self._write(i, ct.BUS_WATCHDOG, 0)  # clears a tripped watchdog too
                    if wd:
                        self._write(i, ct.BUS_WATCHDOG, wd)
            # Hold where the fingers are (inside the limits): no jump when torque comes on.
            present = self._read_many(ids, ct.PRESENT_POSITION)
            lo, hi = conversions.limit_ticks()
            hold = {i: int(np.clip(present[i], lo[i], hi[i])) for i in ids}
            self._sync_write(ct.GOAL_POSITION, hold)
            for i in ids:
                self._write(i, ct.TORQUE_ENABLE, 1)
            # Read everything back: sync writes have no status reply.
            for f, values in gains.items():
                self._verify(ids, f, values)
            self._verify(ids, ct.GOAL_CURRENT, caps)
            self._verify(ids, ct.GOAL_POSITION, hold)
            self._verify(ids, ct.TORQUE_ENABLE, {i: 1 for i in ids})
            commanded = self.commanded.copy() if self.commanded is not None else np.zeros(NUM_JOINTS)
            for i in ids:
                commanded[i] = conversions.ticks_to_sim(hold[i])
            self.commanded = commanded
            self._last_write_time = time.monotonic()

    def settings_kept(self, ids) -> list[int]:
        """Those of ``ids`` that still hold what ``configure`` set (torque on in mode 5 with our gains,
        Return Delay Time and current cap) and report no hardware error: after a bus outage they kept
        holding their goal. The others lost power (a boot resets RAM) or are another motor."""
        ids = tuple(ids)
        with self.lock:
            got = {f: self._read_many(ids, f) for f in (ct.TORQUE_ENABLE, ct.OPERATING_MODE, ct.RETURN_DELAY_TIME,
                                                         ct.GOAL_CURRENT, ct.HARDWARE_ERROR_STATUS)}
            gains = self._gains(ids)
            got_gains = {f: self._read_many(ids, f) for f in gains}
        rdt = int(round(self.config.return_delay_us / 2))
        return [i for i in ids if got[ct.TORQUE_ENABLE][i] == 1 and got[ct.HARDWARE_ERROR_STATUS][i] == 0
                and got[ct.OPERATING_MODE][i] == ct.MODE_CURRENT_BASED_POSITION
                and got[ct.RETURN_DELAY_TIME][i] == rdt and got[ct.GOAL_CURRENT][i] == self.caps[i]
                and all(got_gains[f][i] == v[i] for f, v in gains.items())]

    def recover(self, ids) -> tuple[list[int], dict[int, int]]:
        """Motors answering again after a fault: configure again those that lost their settings (goal :=
        present position before torque, so nothing jumps); the others kept holding their goal. A motor
        reporting a hardware error is left as it is (a reboot is the operator's call). Returns the motors
        configured and the hardware error bits of those left alone."""
        ids = tuple(ids)
        with self.lock:
            errors = {i: b for i, b in self._read_many(ids, ct.HARDWARE_ERROR_STATUS).items() if b}
            healthy = [i for i in ids if i not in errors]
            kept = set(self.settings_kept(healthy)) if healthy else set()
            lost = [i for i in healthy if i not in kept]
            if lost:
                self.configure(lost)
            return lost, errors

    def _gains(self, ids) -> dict[ct.Field, dict[int, int]]:
        cfg = self.config

        def scaled(value, i):
            return int(round(value * cfg.side_gain_scale)) if i in SIDE_JOINT_IDS else int(value)

        return {ct.POSITION_P_GAIN: {i: scaled(cfg.kp, i) for i in ids},
                ct.POSITION_I_GAIN: {i: int(cfg.ki) for i in ids},
                ct.POSITION_D_GAIN: {i: scaled(cfg.kd, i) for i in ids}}

    def _verify(self, ids, f: ct.Field, expected: dict[int, int]) -> None:
        got = self._read_many(ids, f)
        wrong = {i: v for i, v in got.items() if v != expected[i]}
        if wrong:
            raise MotorConfigError(f"{f.name} did not take: " + ", ".join(
                f"{motor_label(i)} reads {v}, wrote {expected[i]}" for i, v in wrong.items()), sorted(wrong))

    def _reboot_one(self, dxl_id: int, timeout: float = 2.0) -> None:
        result, error = self._sdk_call(self.ph.reboot, self.port, dxl_id)
        self._check(dxl_id, result, error, "reboot")
        deadline = time.monotonic() + timeout
        while True:
            _model, result, _ = self._sdk_call(self.ph.ping, self.port, dxl_id)
            if result == self.sdk.COMM_SUCCESS:
                return
            if time.monotonic() > deadline:
                raise MotorNotResponding([dxl_id], "after reboot")
            time.sleep(0.05)

    def reboot(self, ids) -> None:
        """Reboot motors (clears a hardware-error shutdown) and configure them again, holding position."""
        with self.lock:
            for i in ids:
                self._reboot_one(i)
            self.configure(ids)

    def reconnect(self) -> list[int]:
        """Reopen the port after a disconnect; motors that kept their settings keep holding their goal,
        the others are configured again (returned)."""
        with self.lock:
            self.open()
            self.ping_all()
            return self.recover(self.ids)

    def set_current_cap(self, ids, milliamps: int | None) -> None:
        """Goal Current(102) of ``ids`` (RAM, written with torque on): the current cap in mode 5; None
        puts back the configured ``current_limit_ma``. ``configure`` keeps it."""
        value = int(self.config.current_limit_ma if milliamps is None else milliamps)
        with self.lock:
            for i in ids:
                self._write(i, ct.GOAL_CURRENT, value)
                self.caps[i] = value

    def read_temperatures(self, ids=None) -> dict[int, int]:
        """Present Temperature(146) of ``ids`` (default all), degC, by one group read."""
        ids = tuple(self.ids if ids is None else ids)
        with self.lock:
            return self._read_many(ids, ct.PRESENT_TEMPERATURE)

    def set_torque(self, enabled: bool, ids=None) -> None:
        """Torque on (holding the present position) or off (limp) for ``ids`` (default all)."""
        ids = tuple(self.ids if ids is None else ids)
        with self.lock:
            if enabled:
                self.check_hardware(ids)
                present = {i: self._read(i, ct.PRESENT_POSITION) for i in ids}
                lo, hi = conversions.limit_ticks()
                hold = {i: int(np.clip(present[i], lo[i], hi[i])) for i in ids}
                self._sync_write(ct.GOAL_POSITION, hold)
                if self.commanded is not None:
                    for i in ids:
                        self.commanded[i] = conversions.ticks_to_sim(hold[i])
            for i in ids:
                err = self._write(i, ct.TORQUE_ENABLE, int(bool(enabled)))
                if enabled and err & 0x80:
                    raise HardwareFault({i: self._read(i, ct.HARDWARE_ERROR_STATUS)})
            self._verify(ids, ct.TORQUE_ENABLE, {i: int(bool(enabled)) for i in ids})

    def torque_enabled(self) -> dict[int, bool]:
        with self.lock:
            return {i: bool(self._read(i, ct.TORQUE_ENABLE)) for i in self.ids}

    # --- streaming ----------------------------------------------------------------------------------------

    def limit(self, q, now: float | None = None) -> np.ndarray:
        """``q`` (sim rad, 16) clamped to the joint limits and rate-limited from the last command."""
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (NUM_JOINTS,):
            raise ValueError(f"expected {NUM_JOINTS} joint positions, got shape {q.shape}")
        if not np.all(np.isfinite(q)):
            bad = [JOINT_NAMES[i] for i in np.flatnonzero(~np.isfinite(q))]
            raise ValueError(f"non-finite joint position for {', '.join(bad)}")
        q = np.clip(q, LOWER, UPPER)
        speed = self.config.max_joint_speed
        if speed and speed > 0 and self.commanded is not None and self._last_write_time is not None:
            now = time.monotonic() if now is None else now
            dt = min(max(now - self._last_write_time, 0.0), self.config.speed_limit_max_dt)
            step = speed * dt
            q = np.clip(q, self.commanded - step, self.commanded + step)
        return q

    def write_positions(self, q) -> np.ndarray:
        """Command sim-radian positions (clamped, speed-limited) with one sync write; returns what was sent."""
        with self.lock:
            if not self.connected:
                raise BusDisconnected(f"serial port {self.config.port} is not open")
            now = time.monotonic()
            q = self.limit(q, now)
            ticks = conversions.sim_to_ticks(q, clamp=True)
            w = self._writer
            w.clearParam()
            for i in self.ids:
                w.addParam(i, list(conversions.to_unsigned(int(ticks[i]), 32).to_bytes(4, "little")))
            result = self._sdk_call(w.txPacket)
            if result != self.sdk.COMM_SUCCESS:
                raise CommunicationError(f"sync write goal positions: {self.ph.getTxRxResult(result)}")
            self.commanded = q
            self._last_write_time = now
            self.stats["writes"] += 1
            return q

    def hold(self) -> np.ndarray | None:
        """Re-send the last commanded positions (keeps the bus watchdog fed)."""
        if self.commanded is None:
            return None
        return self.write_positions(self.commanded)

    def _decode(self, stamp, ids, blocks: dict[int, bytes], errors: dict[int, int]) -> HandState:
        n = len(ids)
        pos, vel, cur = np.empty(n), np.empty(n), np.empty(n)
        for k, i in enumerate(ids):
            d = blocks[i]
            cur[k] = conversions.to_signed(d[0] | d[1] << 8, 16) * conversions.MA_PER_CURRENT_UNIT
            vel[k] = conversions.to_signed(int.from_bytes(d[2:6], "little"), 32)
            pos[k] = conversions.to_signed(int.from_bytes(d[6:10], "little"), 32)
        state = HandState(stamp, tuple(ids), conversions.ticks_to_sim(pos), conversions.velocity_units_to_rad_s(vel),
                          cur, {i: e for i, e in errors.items() if e})
        alerts = [i for i, e in state.errors.items() if e & 0x80]
        if alerts:
            bits = self.hardware_errors(alerts)
            if any(bits.values()):
                fault = HardwareFault({i: b for i, b in bits.items() if b})
                fault.state = state  # the reading itself is good: callers may still publish it
                raise fault
        return state

    def _fast_read(self, ids, address, length):
        """Fast sync read; returns ({id: data}, {id: error}) or None on failure."""
        n = len(ids)
        result = self._sdk_call(self.ph.syncReadTx, self.port, address, length, list(ids), n, True, rx_follows=True)
        if result != self.sdk.COMM_SUCCESS:
            return None
        data, result, _ = self._sdk_call(self.ph.fastSyncReadRx, self.port, self.sdk.BROADCAST_ID, n * (length + 4))
        if result != self.sdk.COMM_SUCCESS or len(data) != n * (length + 4):
            return None
        blocks, errors = {}, {}
        for k in range(n):
            off = k * (length + 4)
            dxl_id = data[off + 1]
            if dxl_id not in ids or dxl_id in blocks:
                return None
            errors[dxl_id] = data[off]
            blocks[dxl_id] = bytes(data[off + 2:off + 2 + length])
        return blocks, errors

    def _collect(self, ids, address, length):
        """One classic sync read: every good status packet that arrives before the SDK's timeout, by motor.
        Returns ({id: data}, {id: error}, number of corrupt packets); a silent motor is missing. (The SDK's
        ``readRx`` would drop the packets of the motors after a silent one while looking for it.)"""
        result = self._sdk_call(self.ph.syncReadTx, self.port, address, length, list(ids), len(ids), False,
                                rx_follows=True)
        if result != self.sdk.COMM_SUCCESS:
            raise CommunicationError(f"sync read: {self.ph.getTxRxResult(result)}")
        blocks, errors, corrupt = {}, {}, 0
        for _ in range(2 * len(ids) + 1):  # after the timeout each call returns at once: bounded anyway
            if len(blocks) + corrupt >= len(ids):
                break  # every motor asked has been heard from, well or not
            pkt, result = self._sdk_call(self.ph.rxPacket, self.port, False)
            if result == self.sdk.COMM_RX_TIMEOUT:
                break
            data = bytes(pkt[9:9 + length]) if result == self.sdk.COMM_SUCCESS else b""
            if result != self.sdk.COMM_SUCCESS or pkt[4] not in ids or len(data) != length:
                corrupt += 1
                continue
            blocks[pkt[4]], errors[pkt[4]] = data, pkt[8]
        return blocks, errors, corrupt

    def _classic_read(self, ids, address, length):
        """Classic sync read; returns ({id: data}, {id: error}) or raises naming the silent motors. The
        motors missing from the first transfer are asked again, ``retries`` times at most (a packet lost
        to noise, or a host descheduled past the timeout, is not a silent motor)."""
        blocks, errors, corrupt = self._collect(ids, address, length)
        missing = [i for i in ids if i not in blocks]
        for _ in range(self.config.retries):
            if not missing:
                break
            more, more_errors, more_corrupt = self._collect(missing, address, length)
            blocks.update(more)
            errors.update(more_errors)
            corrupt += more_corrupt
            missing = [i for i in ids if i not in blocks]
        if missing and corrupt:
            raise CommunicationError(f"sync read: {corrupt} corrupt status packets; no good one from "
                                     f"{motors_label(missing)}", missing)
        if missing:
            raise MotorNotResponding(missing, "sync read")
        return blocks, errors

    def census(self, ids) -> list[int]:
        """Which of ``ids`` answer now with a good status packet: one classic sync read of a byte (a
        silent motor costs one timeout, however many there are)."""
        ids = tuple(ids)
        if not ids:
            return []
        with self.lock:
            if not self.connected:
                raise BusDisconnected(f"serial port {self.config.port} is not open")
            blocks, _, _ = self._collect(ids, ct.HARDWARE_ERROR_STATUS.address, 1)
        return [i for i in ids if i in blocks]

    def _answers(self, dxl_id: int, tries: int | None = None) -> bool:
        """Whether the motor answers a ping (``tries`` pings at most; default 1 + ``retries``)."""
        with self.lock:
            for _ in range(self.config.retries + 1 if tries is None else max(1, tries)):
                _model, result, _ = self._sdk_call(self.ph.ping, self.port, dxl_id)
                if result == self.sdk.COMM_SUCCESS:
                    return True
            return False

    def answers(self, dxl_id: int) -> bool:
        """One ping: does the motor answer now?"""
        return self._answers(dxl_id, tries=1)

    def _group_read(self, ids, address, length):
        """({id: data}, {id: error}) of ``ids`` by the fast sync read, else the classic one. No motor
        asked, no transfer: a sync read of nobody would never receive, and so never free the port."""
        if not ids:
            return {}, {}
        try:
            if self.fast_read:
                try:
                    got = self._fast_read(ids, address, length)
                except CommunicationError as e:
                    log.debug("fast sync read: %s", e)
                    got = None
                if got is not None:
                    self._fast_failures = 0
                    self.stats["fast_reads"] += 1
                    return got
                self.stats["fast_read_failures"] += 1
            got = self._classic_read(ids, address, length)
        finally:
            if self.port is not None:
                self.port.is_using = False
        self.stats["classic_reads"] += 1
        if self.fast_read:
            self._fast_failures += 1  # counted only when the classic read works where the fast one failed
            if self._fast_failures >= FAST_READ_FAILURES_BEFORE_FALLBACK:
                log.warning("fast sync read failed %d times while the classic sync read works: using the classic "
                            "sync read from now on (motor firmware without fast sync read?)", self._fast_failures)
                self.fast_read = False
        return got

    def read_state(self, ids=None) -> HandState:
        """Present position, velocity and current of ``ids`` (default all), read now. Raises on any failure;
        never returns an earlier reading."""
        ids = tuple(self.ids if ids is None else ids)
        with self.lock:
            if not self.connected:
                raise BusDisconnected(f"serial port {self.config.port} is not open")
            blocks, errors = self._group_read(ids, ct.STATE_ADDRESS, ct.STATE_LENGTH)
            stamp = time.monotonic()
            return self._decode(stamp, ids, blocks, errors)

    def hardware_errors(self, ids=None) -> dict[int, int]:
        """Hardware Error Status(70) of ``ids`` (default all), by one group read."""
        ids = tuple(self.ids if ids is None else ids)
        with self.lock:
            blocks, _ = self._group_read(ids, ct.HARDWARE_ERROR_STATUS.address, 1)
            return {i: blocks[i][0] for i in ids}

    def check_hardware(self, ids=None) -> None:
        """Raise HardwareFault if any motor reports a hardware error; re-arm a tripped bus watchdog."""
        bits = {i: b for i, b in self.hardware_errors(ids).items() if b}
        if bits:
            raise HardwareFault(bits)
        if self.config.bus_watchdog_ms:
            self._rearm_watchdog(tuple(self.ids if ids is None else ids))

    def _rearm_watchdog(self, ids) -> None:
        """A motor whose Bus Watchdog(98) tripped (it reads 255) has stopped and refuses goals: clear it,
        arm it again and re-send the last command."""
        with self.lock:
            blocks, _ = self._group_read(ids, ct.BUS_WATCHDOG.address, 1)
            tripped = [i for i in ids if blocks[i][0] == 0xFF]
            if not tripped:
                return
            log.warning("bus watchdog tripped (the bus was quiet for %d ms) on %s: re-arming",
                        self.config.bus_watchdog_ms, ", ".join(map(motor_label, tripped)))
            wd = max(1, int(round(self.config.bus_watchdog_ms / 20.0)))
            for i in tripped:
                self._write(i, ct.BUS_WATCHDOG, 0)
                self._write(i, ct.BUS_WATCHDOG, wd)
            if self.commanded is not None:
                self._last_write_time = time.monotonic()
                self.write_positions(self.commanded)

    def move_to(self, q, speed: float | None = None, rate_hz: float = 100.0, timeout: float = 10.0) -> None:
        """Blocking: ramp the commanded positions to ``q`` at the joint-speed limit."""
        target = np.clip(np.asarray(q, dtype=np.float64), LOWER, UPPER)
        saved = self.config.max_joint_speed
        if speed is not None:
            self.config.max_joint_speed = speed
        try:
            deadline = time.monotonic() + timeout
            period = 1.0 / rate_hz
            while True:
                sent = self.write_positions(target)
                if np.max(np.abs(sent - target)) < 1e-9 or time.monotonic() > deadline:
                    return
                time.sleep(period)
        finally:
            self.config.max_joint_speed = saved

    def shutdown(self, release: bool = False) -> None:
        """Leave the hand holding its last command (default) or limp (``release``), and close the port."""
        with self.lock:
            try:
                if self.connected and release:
                    for i in self.ids:
                        try:
                            self._write(i, ct.TORQUE_ENABLE, 0)
                        except BusError as e:
                            log.warning("torque off: %s", e)
                elif self.connected and self.commanded is not None:
                    self.write_positions(self.commanded)
            finally:
                self.close()
