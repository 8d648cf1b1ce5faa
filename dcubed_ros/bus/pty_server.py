"""Serve the simulated LEAP hand on a pseudo-terminal, so that any Dynamixel client (our driver in
another process, ROBOTIS tools, other hand APIs) talks to it as to a U2D2 adapter.

    python -m dcubed_ros.bus.pty_server            # prints /dev/pts/N, serves until Ctrl-C
    leap_driver --port /dev/pts/N

The server holds the pty's device end open itself, so clients may open and close it any number of times.
The answer to each instruction is written when its last byte would have arrived at the configured
baud (the wire timing of the simulated bus); the host's baud setting on the pty is not inspected.

With ``link`` the server also keeps a symlink to the pty, as udev keeps /dev/serial/by-id/... to a USB
adapter. ``unplug()`` is the adapter pulled out: the pty is closed (a client's open port fails with EIO
on its next call) and the link removed (opening it fails); ``replug()`` brings a new pty under the same
link, as a re-plugged adapter comes back as a new ttyUSB behind the same by-id path.
"""
from __future__ import annotations

import argparse
import os
import pty
import select
import signal
import sys
import threading
import time
import tty

from .sim_bus import SimBus


class PtyServer:
    def __init__(self, bus: SimBus | None = None, baud_rate: int = 4_000_000, link: str | None = None):
        self.bus = bus if bus is not None else SimBus(baud_rate=baud_rate)
        self.baud_rate = baud_rate
        self.link = link
        self._fds_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.master = self.slave = None
        self._open_pty()

    def _open_pty(self) -> None:
        master, slave = pty.openpty()
        tty.setraw(master)
        tty.setraw(slave)
        with self._fds_lock:
            self.master, self.slave = master, slave
            self.path = os.ttyname(slave)
        if self.link:
            tmp = f"{self.link}.{os.getpid()}.tmp"
            os.symlink(self.path, tmp)
            os.replace(tmp, self.link)  # atomic: the link is never half made

    def _close_pty(self) -> None:
        with self._fds_lock:
            fds, self.master, self.slave = (self.master, self.slave), None, None
        for fd in fds:
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass

    @property
    def plugged(self) -> bool:
        return self.master is not None

    def unplug(self) -> None:
        """The USB adapter pulled out: link removed, pty closed."""
        if self.link and os.path.islink(self.link):
            os.unlink(self.link)
        self._close_pty()

    def replug(self) -> None:
        """The adapter plugged back: a new pty, under the same link."""
        if not self.plugged:
            self._open_pty()

    def start(self) -> "PtyServer":
        self._thread = threading.Thread(target=self.serve, name="leap_pty_server", daemon=True)
        self._thread.start()
        return self

    def serve(self) -> None:
        while not self._stop.is_set():
            master = self.master
            if master is None:
                time.sleep(0.02)
                continue
            try:
                ready, _, _ = select.select([master], [], [], 0.1)
                if not ready:
                    continue
                data = os.read(master, 4096)
            except (OSError, ValueError):
                time.sleep(0.01)
                continue
            if not data:
                continue
            if not self.bus.connected:
                continue  # a disconnected bus: the bytes go nowhere
            replies = self.bus.transact(data, time.monotonic(), self.baud_rate)
            if not replies:
                continue
            # One wait for the whole answer (e.g. the 16 status packets of a sync read): a sleep per
            # packet would cost a GIL hand-over each when the host runs in this process.
            wait = replies[-1].end - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            with self._fds_lock:
                if self.master != master:
                    continue  # unplugged meanwhile: the answer goes nowhere
                try:
                    os.write(master, b"".join(r.data for r in replies))
                except OSError:
                    pass

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.unplug()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m dcubed_ros.bus.pty_server",
                                     description="Serve a simulated LEAP hand (16 XC330 motors, IDs 0-15, "
                                                 "Protocol 2.0) on a pseudo-terminal and print its path.")
    parser.add_argument("--baudrate", type=int, default=4_000_000, help="the motors' baud rate (default 4000000)")
    parser.add_argument("--no-wire-timing", action="store_true", help="answer instantly instead of at wire speed")
    parser.add_argument("--link", help="also make a symlink with this name to the pty (e.g. /tmp/leap_hand)")
    parser.add_argument("--heat-time-scale", type=float, default=1.0,
                        help="the motors heat and cool this many times faster than real time (default 1)")
    args = parser.parse_args(argv)
    bus = SimBus(baud_rate=args.baudrate, wire_timing=not args.no_wire_timing, heat_time_scale=args.heat_time_scale)
    server = PtyServer(bus, args.baudrate, link=args.link)
    print(server.path, flush=True)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    server.start()
    try:
        stop.wait()
    finally:
        server.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
