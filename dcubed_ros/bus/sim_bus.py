"""The simulated LEAP hand bus: 16 simulated XC330 motors on one half-duplex Protocol 2.0 line.

``SimBus.transact(data, t, baud)`` takes the bytes a host wrote at time ``t`` and returns the status
packets the motors send back, each with the time its first byte arrives and the time per byte, so a
serial front end (``fake_serial.FakeSerial`` or ``pty_server``) can hand them out as a real adapter
would. Wire time is 10 bits per byte at the port's baud; a motor starts answering after the instruction
has been received plus its Return Delay Time; in a (classic) sync or bulk read each motor answers after
the previous one. A motor only hears a host talking at its own Baud Rate(8).

Instructions answered: PING (also broadcast), READ, WRITE, REG_WRITE/ACTION, REBOOT, SYNC_READ,
FAST_SYNC_READ, SYNC_WRITE, BULK_READ, FAST_BULK_READ, BULK_WRITE. Others get an instruction error.

Every instruction packet received is recorded (``record``) with its time, so tests can assert what was
sent: ``writes(address)`` lists every write that touched an address, whatever instruction carried it.

Fault injection: ``silence(id)`` (the motor stops answering), ``corrupt_crc(n)`` (the next n status
packets carry a wrong CRC; ``seconds=`` every packet for that long), ``raise_hardware_error(id, bits)``
(e.g. overload), ``power_off()``/``power_on()`` (the hand's power lead pulled and plugged back: the motors
go quiet, then boot with RAM defaults and torque off), ``factory_reset(id)`` (a spare motor: every field
but ID and Baud Rate at its factory value), ``disconnect()`` (the USB adapter is gone: the serial port
raises on every call and cannot be reopened until ``reconnect()``), ``fast_sync_read_supported = False``
(old firmware: no answer to 0x8A). For heat: ``obstruct(id, ticks)`` (an object in the grasp: the finger
presses on it with its whole current cap) and ``heat_time_scale`` (thermal time runs this much faster than
the wall clock; see ``sim_thermal``).

Named buses live in a registry, so that every ``serial.Serial("sim:NAME")`` (dynamixel-sdk constructs it
twice when the baud changes) reaches the same motors.
"""
from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass

from . import protocol as p
from .sim_motor import SimMotor

DEFAULT_IDS = tuple(range(16))


@dataclass(frozen=True)
class Reply:
    """Bytes a device sends: the first arrives at ``start``+``byte_time``, each next one ``byte_time`` later."""
    start: float
    byte_time: float
    data: bytes

    @property
    def end(self) -> float:
        return self.start + self.byte_time * len(self.data)


@dataclass(frozen=True)
class Recorded:
    time: float
    packet: p.Packet
    baud: int


@dataclass(frozen=True)
class RecordedWrite:
    time: float
    motor_id: int
    address: int
    data: bytes
    instruction: str

    def value(self, address: int | None = None, size: int = 4, signed: bool = True) -> int:
        """The integer written at ``address`` (default: the first) of ``size`` bytes."""
        off = 0 if address is None else address - self.address
        return int.from_bytes(self.data[off:off + size], "little", signed=signed)


class SimBus:
    def __init__(self, ids=DEFAULT_IDS, baud_rate: int = 4_000_000, wire_timing: bool = True,
                 positions=None, model: int | None = None, return_delay_us: int = 500,
                 clock=time.monotonic, record_limit: int = 200_000, heat_time_scale: float = 1.0):
        self.clock = clock
        self.wire_timing = wire_timing
        kwargs = {} if model is None else {"model": model}
        self.motors: dict[int, SimMotor] = {}
        for k, i in enumerate(ids):
            pos = 2048.0 if positions is None else float(positions[k])
            self.motors[i] = SimMotor(i, baud_rate=baud_rate, position_ticks=pos, return_delay_us=return_delay_us,
                                      clock=clock, **kwargs)
        self.lock = threading.RLock()
        self.record: collections.deque[Recorded] = collections.deque(maxlen=record_limit)
        self._parser = p.StreamParser()
        self._free_at = 0.0
        self.connected = True
        self.fast_sync_read_supported = True
        self._crc_faults = 0
        self._crc_until: float | None = None
        self._crc_fault_ids: set[int] | None = None
        self.heat_time_scale = heat_time_scale

    @property
    def heat_time_scale(self) -> float:
        return self._heat_time_scale

    @heat_time_scale.setter
    def heat_time_scale(self, scale: float) -> None:
        with self.lock:
            self._heat_time_scale = float(scale)
            for m in self.motors.values():
                m.update()
                m.thermal.time_scale = float(scale)

    # --- faults -------------------------------------------------------------------------------------------

    def silence(self, dxl_id: int, silent: bool = True) -> None:
        with self.lock:
            self.motors[dxl_id].silent = silent

    def corrupt_crc(self, count: int = 1, ids=None, seconds: float | None = None) -> None:
        """Corrupt the CRC of the next ``count`` status packets (from ``ids`` only, if given), or of every
        status packet for the next ``seconds``."""
        with self.lock:
            self._crc_faults = 0 if seconds is not None else count
            self._crc_until = None if seconds is None else self.clock() + seconds
            self._crc_fault_ids = None if ids is None else set(ids)

    def power_off(self, ids=None) -> None:
        """The motors (all by default) lose power: they go quiet and limp."""
        with self.lock:
            for i in (self.motors if ids is None else ids):
                self.motors[i].power_off()

    def power_on(self, ids=None) -> None:
        """Power back: each motor boots with its RAM at defaults (torque off) and its EEPROM kept."""
        with self.lock:
            for i in (self.motors if ids is None else ids):
                self.motors[i].power_on()

    def factory_reset(self, dxl_id: int) -> None:
        with self.lock:
            self.motors[dxl_id].factory_reset()

    def obstruct(self, dxl_id: int, ticks: float | None) -> None:
        with self.lock:
            self.motors[dxl_id].obstruct(ticks)

    def temperatures(self) -> list[float]:
        """Every motor's temperature (degC, unrounded), brought up to now."""
        with self.lock:
            for m in self.motors.values():
                m.update()
            return [m.thermal.temperature_c for m in self.motors.values()]

    def raise_hardware_error(self, dxl_id: int, bits: int) -> None:
        with self.lock:
            self.motors[dxl_id].raise_hardware_error(bits)

    def disconnect(self) -> None:
        with self.lock:
            self.connected = False

    def reconnect(self) -> None:
        with self.lock:
            self.connected = True
            self._parser.reset()

    # --- inspection ---------------------------------------------------------------------------------------

    def packets(self, instruction: int | None = None) -> list[p.Packet]:
        with self.lock:
            return [r.packet for r in self.record if instruction is None or r.packet.instruction == instruction]

    def clear_record(self) -> None:
        with self.lock:
            self.record.clear()

    def writes(self, address: int | None = None, since: float | None = None) -> list[RecordedWrite]:
        """Every write in the record (WRITE, REG_WRITE, SYNC_WRITE, BULK_WRITE, broadcast or not), per
        motor, that covers ``address`` (any address if None)."""
        with self.lock:
            recs = list(self.record)
        out = []
        for r in recs:
            if since is not None and r.time < since:
                continue
            for w in _expand_writes(r):
                if address is None or w.address <= address < w.address + len(w.data):
                    out.append(w)
        return out

    def last_write_time(self, address: int) -> float | None:
        """Time of the latest recorded write covering ``address`` (None if none); scans from the end."""
        with self.lock:
            for r in reversed(self.record):
                for w in _expand_writes(r):
                    if w.address <= address < w.address + len(w.data):
                        return w.time
        return None

    def value(self, dxl_id: int, name: str) -> int:
        with self.lock:
            return self.motors[dxl_id].get(name)

    def values(self, name: str) -> list[int]:
        with self.lock:
            return [m.get(name) for m in self.motors.values()]

    # --- the wire -----------------------------------------------------------------------------------------

    def byte_time(self, baud: int) -> float:
        return 10.0 / baud if self.wire_timing else 0.0

    def transact(self, data: bytes, t: float | None = None, baud: int = 4_000_000) -> list[Reply]:
        """The host wrote ``data`` at ``t`` at ``baud``; return the replies, in order of arrival."""
        t = self.clock() if t is None else t
        bt = self.byte_time(baud)
        with self.lock:
            start = max(t, self._free_at)
            tx_end = start + bt * len(data)
            self._free_at = tx_end
            replies: list[Reply] = []
            for pkt in self._parser.feed(data):
                self.record.append(Recorded(tx_end, pkt, baud))
                replies += self._handle(pkt, max(tx_end, self._free_at), baud, bt)
            if replies:
                self._free_at = max(self._free_at, replies[-1].end)
            return replies

    def _listening(self, dxl_id: int, baud: int) -> SimMotor | None:
        m = self.motors.get(dxl_id)
        if m is None or not m.listening or m.baud_rate != baud:
            return None
        return m

    def _status(self, m: SimMotor, err: int, params: bytes, at: float, bt: float) -> Reply:
        pkt = p.status_packet(m.id, err, params)
        pkt = self._maybe_corrupt(m.id, pkt)
        return Reply(at + m.return_delay_s, bt, pkt)

    def _maybe_corrupt(self, dxl_id: int, pkt: bytes) -> bytes:
        timed = self._crc_until is not None and self.clock() < self._crc_until
        if (self._crc_faults or timed) and (self._crc_fault_ids is None or dxl_id in self._crc_fault_ids):
            if not timed:
                self._crc_faults -= 1
            pkt = pkt[:-1] + bytes(((pkt[-1] ^ 0x5A) & 0xFF,))
        return pkt

    def _handle(self, pkt: p.Packet, now: float, baud: int, bt: float) -> list[Reply]:
        broadcast = pkt.id == p.BROADCAST_ID
        targets = [m for m in self.motors.values() if self._listening(m.id, baud)] if broadcast else \
            [m for m in (self._listening(pkt.id, baud),) if m is not None]
        for m in targets:
            m.touch(now)
        if not pkt.crc_ok:
            if not broadcast and targets:
                return [self._status(targets[0], p.ERR_CRC | targets[0].alert(), b"", now, bt)]
            return []
        inst, prm = pkt.instruction, pkt.params
        if inst == p.PING:
            out, at = [], now
            for m in targets:
                r = self._status(m, m.alert(), p.u16(m.model) + bytes((m.get("firmware_version"),)), at, bt)
                out.append(r)
                at = r.end
            return out
        if inst in (p.SYNC_WRITE, p.BULK_WRITE):
            if broadcast:
                self._multi_write(inst, prm, baud, now)
            return []
        if inst in (p.SYNC_READ, p.FAST_SYNC_READ, p.BULK_READ, p.FAST_BULK_READ):
            return self._multi_read(inst, prm, baud, now, bt) if broadcast else []
        replies = []
        for m in targets:
            reply_ok = not broadcast and m.status_return_level >= (1 if inst == p.READ else 2)
            if inst == p.READ:
                if len(prm) != 4:
                    err, data = p.ERR_DATA_LENGTH | m.alert(), b""
                else:
                    err, data = m.read(prm[0] | prm[1] << 8, prm[2] | prm[3] << 8, now)
                if reply_ok:
                    replies.append(self._status(m, err, data, now, bt))
            elif inst in (p.WRITE, p.REG_WRITE):
                if len(prm) < 3:
                    err = p.ERR_DATA_LENGTH | m.alert()
                elif inst == p.WRITE:
                    err = m.write(prm[0] | prm[1] << 8, prm[2:], now)
                else:
                    err, _ = m.check_write(prm[0] | prm[1] << 8, prm[2:])
                    if not err:
                        m.registered = (prm[0] | prm[1] << 8, bytes(prm[2:]))
                    err |= m.alert()
                if reply_ok:
                    replies.append(self._status(m, err, b"", now, bt))
            elif inst == p.ACTION:
                if m.registered is not None:
                    addr, data = m.registered
                    m.registered = None
                    m.write(addr, data, now)
                if reply_ok:
                    replies.append(self._status(m, m.alert(), b"", now, bt))
            elif inst == p.REBOOT:
                if reply_ok:
                    replies.append(self._status(m, m.alert(), b"", now, bt))
                m.reboot(now)
            elif reply_ok:
                replies.append(self._status(m, p.ERR_INSTRUCTION | m.alert(), b"", now, bt))
        return replies

    def _multi_write(self, inst: int, prm: bytes, baud: int, now: float) -> None:
        if inst == p.SYNC_WRITE:
            if len(prm) < 4:
                return
            addr, size = prm[0] | prm[1] << 8, prm[2] | prm[3] << 8
            i = 4
            while i + 1 + size <= len(prm):
                m = self._listening(prm[i], baud)
                if m is not None:
                    m.touch(now)
                    m.write(addr, prm[i + 1:i + 1 + size], now)
                i += 1 + size
        else:
            i = 0
            while i + 5 <= len(prm):
                dxl_id, addr, size = prm[i], prm[i + 1] | prm[i + 2] << 8, prm[i + 3] | prm[i + 4] << 8
                m = self._listening(dxl_id, baud)
                if m is not None:
                    m.touch(now)
                    m.write(addr, prm[i + 5:i + 5 + size], now)
                i += 5 + size

    def _multi_read(self, inst: int, prm: bytes, baud: int, now: float, bt: float) -> list[Reply]:
        if inst in (p.SYNC_READ, p.FAST_SYNC_READ):
            if len(prm) < 5:
                return []
            addr, size = prm[0] | prm[1] << 8, prm[2] | prm[3] << 8
            requests = [(i, addr, size) for i in prm[4:]]
        else:
            requests = [(prm[i], prm[i + 1] | prm[i + 2] << 8, prm[i + 3] | prm[i + 4] << 8)
                        for i in range(0, len(prm) - 4, 5)]
        fast = inst in (p.FAST_SYNC_READ, p.FAST_BULK_READ)
        if fast:
            if not self.fast_sync_read_supported:
                return []
            blocks = []
            for dxl_id, addr, size in requests:
                m = self._listening(dxl_id, baud)
                if m is None:
                    break  # the chain breaks: later devices never get their turn
                m.touch(now)
                err, data = m.read(addr, size, now)
                blocks.append((err, dxl_id, data if len(data) == size else bytes(size)))
            if not blocks:
                return []
            first = self.motors[blocks[0][1]]
            pkt = p.fast_sync_read_reply(blocks)
            if len(blocks) < len(requests):  # truncated: the length field promises more than arrives
                total = 1 + sum(size + 4 for _, _, size in requests)
                pkt = pkt[:5] + p.u16(total) + pkt[7:]
            pkt = self._maybe_corrupt(first.id, pkt)
            return [Reply(now + first.return_delay_s, bt, pkt)]
        out, at = [], now
        for dxl_id, addr, size in requests:
            m = self._listening(dxl_id, baud)
            if m is None:
                continue
            m.touch(now)
            err, data = m.read(addr, size, now)
            r = self._status(m, err, data, at, bt)
            out.append(r)
            at = r.end
        return out


def _expand_writes(r: Recorded) -> list[RecordedWrite]:
    pkt = r.packet
    prm = pkt.params
    if not pkt.crc_ok:
        return []
    out = []
    if pkt.instruction in (p.WRITE, p.REG_WRITE) and len(prm) >= 3:
        ids = [pkt.id] if pkt.id != p.BROADCAST_ID else [-1]
        for i in ids:
            out.append(RecordedWrite(r.time, i, prm[0] | prm[1] << 8, bytes(prm[2:]), pkt.name))
    elif pkt.instruction == p.SYNC_WRITE and len(prm) >= 4:
        addr, size = prm[0] | prm[1] << 8, prm[2] | prm[3] << 8
        for i in range(4, len(prm) - size, 1 + size):
            out.append(RecordedWrite(r.time, prm[i], addr, bytes(prm[i + 1:i + 1 + size]), pkt.name))
    elif pkt.instruction == p.BULK_WRITE:
        i = 0
        while i + 5 <= len(prm):
            addr, size = prm[i + 1] | prm[i + 2] << 8, prm[i + 3] | prm[i + 4] << 8
            out.append(RecordedWrite(r.time, prm[i], addr, bytes(prm[i + 5:i + 5 + size]), pkt.name))
            i += 5 + size
    return out


# --- registry of named buses ------------------------------------------------------------------------------

SIM_PREFIX = "sim:"
_REGISTRY: dict[str, SimBus] = {}
_REGISTRY_LOCK = threading.Lock()


def is_sim_port(port_name) -> bool:
    return isinstance(port_name, str) and port_name.startswith(SIM_PREFIX)


def bus_name(port_name: str) -> str:
    return port_name[len(SIM_PREFIX):] or "default"


def get_bus(port_name: str = SIM_PREFIX, **kwargs) -> SimBus:
    """The simulated bus behind a ``sim:NAME`` port (``sim:`` alone is ``sim:default``), created on first use."""
    name = bus_name(port_name) if is_sim_port(port_name) else port_name
    with _REGISTRY_LOCK:
        bus = _REGISTRY.get(name)
        if bus is None:
            bus = _REGISTRY[name] = SimBus(**kwargs)
        return bus


def register_bus(name: str, bus: SimBus) -> str:
    """Put ``bus`` behind ``sim:name``; returns the port name."""
    with _REGISTRY_LOCK:
        _REGISTRY[name] = bus
    return SIM_PREFIX + name


def unregister_bus(name: str) -> None:
    with _REGISTRY_LOCK:
        _REGISTRY.pop(name, None)
