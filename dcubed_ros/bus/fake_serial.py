"""A pyserial-compatible port onto a simulated bus, used by dynamixel-sdk's unmodified ``PortHandler``.

``install()`` replaces the ``serial`` module *as seen by* ``dynamixel_sdk.port_handler`` with a thin proxy
whose ``Serial(...)`` returns a ``FakeSerial`` for port names starting with ``sim:`` and a real
``serial.Serial`` for anything else; nothing else in the process is touched. The SDK builds its
``serial.Serial(port=..., baudrate=..., bytesize=..., timeout=0)`` in ``setupPort``, once per
``openPort``/``setBaudRate``, so the bus state lives in the ``SimBus`` (found by name in the registry),
never in the port object.

What the SDK needs of a port, and ``FakeSerial`` gives: ``write(list of int | bytes) -> int``,
``read(n) -> bytes`` (with ``timeout=0`` it never waits for bytes that are not on the wire),
``in_waiting``, ``reset_input_buffer()``, ``flush()``, ``close()``, ``is_open``, ``baudrate``. When the bus
is disconnected every call raises ``serial.SerialException`` as an unplugged USB adapter does.
"""
from __future__ import annotations

import threading
import time
import types

import serial

from .sim_bus import SimBus, get_bus, is_sim_port

# With nothing due, a non-blocking read sleeps this long before returning b'', so that the SDK's busy
# wait for a status packet does not starve other threads of the GIL and the two CPUs.
IDLE_READ_SLEEP_S = 0.0002


class FakeSerial:
    def __init__(self, port=None, baudrate=9600, bytesize=serial.EIGHTBITS, parity=serial.PARITY_NONE,
                 stopbits=serial.STOPBITS_ONE, timeout=None, bus: SimBus | None = None, **_ignored):
        self.port = port
        self._baudrate = int(baudrate)
        self.bytesize = bytesize
        self.parity = parity
        self.stopbits = stopbits
        self.timeout = timeout
        self.bus = bus if bus is not None else get_bus(port)
        self.clock = self.bus.clock
        self._lock = threading.Lock()
        self._pending: list[list] = []  # [start, byte_time, data, consumed]
        self.is_open = False
        if port is not None:
            self.open()

    # --- pyserial surface ---------------------------------------------------------------------------------

    def open(self):
        if not self.bus.connected:
            raise serial.SerialException(f"could not open port {self.port}: [Errno 2] No such file or directory "
                                         "(simulated bus disconnected)")
        self.is_open = True

    def close(self):
        self.is_open = False
        with self._lock:
            self._pending.clear()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    @property
    def baudrate(self):
        return self._baudrate

    @baudrate.setter
    def baudrate(self, value):
        self._baudrate = int(value)

    def _check(self):
        if not self.is_open:
            raise serial.PortNotOpenError()
        if not self.bus.connected:
            self.is_open = False
            raise serial.SerialException("write failed: [Errno 5] Input/output error (simulated bus disconnected)")

    def write(self, data) -> int:
        self._check()
        data = bytes(data)
        replies = self.bus.transact(data, self.clock(), self._baudrate)
        if replies:
            with self._lock:
                for r in replies:
                    self._pending.append([r.start, r.byte_time, r.data, 0])
        return len(data)

    def _due(self, now: float) -> int:
        n = 0
        for start, bt, data, used in self._pending:
            avail = len(data) if bt <= 0.0 else min(len(data), int((now - start) / bt))
            n += max(0, avail - used)
            if avail < len(data):
                break
        return n

    @property
    def in_waiting(self) -> int:
        self._check()
        with self._lock:
            return self._due(self.clock())

    def _take(self, size: int, now: float) -> bytes:
        out = bytearray()
        with self._lock:
            while self._pending and len(out) < size:
                item = self._pending[0]
                start, bt, data, used = item
                avail = len(data) if bt <= 0.0 else min(len(data), int((now - start) / bt))
                k = min(avail - used, size - len(out))
                if k > 0:
                    out += data[used:used + k]
                    item[3] = used = used + k
                if used >= len(data):
                    self._pending.pop(0)
                    continue
                break
        return bytes(out)

    def _wait_time(self, size: int, now: float) -> float | None:
        """When the bytes still wanted from the reply now arriving (at most ``size``, within one status
        packet) will all be here; None if nothing is on the wire."""
        with self._lock:
            if not self._pending:
                return None
            start, bt, data, used = self._pending[0]
            last = min(len(data), used + size)
            return start + bt * last

    def read(self, size: int = 1) -> bytes:
        """Up to ``size`` bytes. With ``timeout=0`` (as dynamixel-sdk opens it) this never waits for bytes
        that are not coming; bytes already on the wire (a status packet being received) are waited for,
        up to ``size``, so a busy host thread that gets descheduled cannot miss a reply that did arrive."""
        self._check()
        now = self.clock()
        out = self._take(size, now)
        if self.timeout == 0:
            if len(out) < size:
                ready_at = self._wait_time(size - len(out), now)
                if ready_at is None:
                    if not out:
                        time.sleep(IDLE_READ_SLEEP_S)
                elif ready_at - now < 0.05:
                    if ready_at > now:
                        time.sleep(ready_at - now)
                    out += self._take(size - len(out), self.clock())
            return out
        deadline = None if self.timeout is None else now + self.timeout
        buf = bytearray(out)
        while len(buf) < size:
            self._check()
            now = self.clock()
            if deadline is not None and now >= deadline:
                break
            buf += self._take(size - len(buf), now)
            if len(buf) < size:
                time.sleep(IDLE_READ_SLEEP_S)
        return bytes(buf)

    def reset_input_buffer(self):
        """Discard what has arrived; bytes still on the wire keep coming, as on a real adapter."""
        self._check()
        now = self.clock()
        with self._lock:
            keep = []
            for item in self._pending:
                start, bt, data, used = item
                avail = len(data) if bt <= 0.0 else min(len(data), int((now - start) / bt))
                if avail < len(data):
                    item[3] = max(used, avail)
                    keep.append(item)
            self._pending = keep

    flushInput = reset_input_buffer

    def reset_output_buffer(self):
        self._check()

    def flush(self):
        self._check()

    def fileno(self):
        raise OSError("a simulated serial port has no file descriptor")


# --- plug-in point for dynamixel-sdk ------------------------------------------------------------------------

class _SerialModuleProxy(types.ModuleType):
    """The ``serial`` module, except that ``Serial`` opens ``sim:`` ports on the simulated bus."""

    def __init__(self, real):
        super().__init__(real.__name__)
        self._real = real

    def __getattr__(self, name):
        return getattr(self._real, name)

    def Serial(self, *args, **kwargs):  # noqa: N802 (pyserial's name)
        port = kwargs.get("port", args[0] if args else None)
        if is_sim_port(port):
            return FakeSerial(*args, **kwargs)
        return self._real.Serial(*args, **kwargs)


def install() -> None:
    """Make dynamixel-sdk's ``PortHandler`` open ``sim:`` ports on the simulated bus (idempotent)."""
    import dynamixel_sdk.port_handler as port_handler

    if not isinstance(port_handler.serial, _SerialModuleProxy):
        port_handler.serial = _SerialModuleProxy(port_handler.serial)


def installed() -> bool:
    import dynamixel_sdk.port_handler as port_handler

    return isinstance(port_handler.serial, _SerialModuleProxy)
