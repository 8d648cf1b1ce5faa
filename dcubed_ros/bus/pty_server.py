"""Serve the simulated LEAP hand on a pseudo-terminal, so that any Dynamixel client (our driver in
another process, ROBOTIS tools, other hand APIs) talks to it as to a U2D2 adapter.

    python -m dcubed_ros.bus.pty_server            # prints /dev/pts/N, serves until Ctrl-C
    leap_driver --port /dev/pts/N

The server holds the pty's device end open itself, so clients may open and close it any number of times.
The answer to each instruction is written when its last byte would have arrived at the configured
baud (the wire timing of the simulated bus); the host's baud setting on the pty is not inspected.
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
    def __init__(self, bus: SimBus | None = None, baud_rate: int = 4_000_000):
        self.bus = bus if bus is not None else SimBus(baud_rate=baud_rate)
        self.baud_rate = baud_rate
        self.master, self.slave = pty.openpty()
        tty.setraw(self.master)
        tty.setraw(self.slave)
        self.path = os.ttyname(self.slave)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> "PtyServer":
        self._thread = threading.Thread(target=self.serve, name="leap_pty_server", daemon=True)
        self._thread.start()
        return self

    def serve(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.master], [], [], 0.1)
            if not ready:
                continue
            try:
                data = os.read(self.master, 4096)
            except OSError:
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
            try:
                os.write(self.master, b"".join(r.data for r in replies))
            except OSError:
                pass

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass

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
    args = parser.parse_args(argv)
    bus = SimBus(baud_rate=args.baudrate, wire_timing=not args.no_wire_timing)
    server = PtyServer(bus, args.baudrate)
    if args.link:
        if os.path.islink(args.link):
            os.unlink(args.link)
        os.symlink(server.path, args.link)
    print(server.path, flush=True)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    server.start()
    try:
        stop.wait()
    finally:
        server.stop()
        if args.link and os.path.islink(args.link):
            os.unlink(args.link)
    return 0


if __name__ == "__main__":
    sys.exit(main())
