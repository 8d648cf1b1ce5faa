"""Hand bus figures over the simulated LEAP hand at 4 Mbps wire timing.

Prints, in one run:
  * the achievable loop rate of one control cycle (sync write of 16 goal positions + read of position,
    velocity and current of 16 motors) through dynamixel-sdk: with the fast sync read, with the classic
    sync read (Return Delay Time 0 and the motors' default 500 us), in process (fake serial) and over a
    pseudo-terminal (real pyserial/termios path, `python -m dcubed_ros.bus.pty_server` in a second process);
  * the wire time of those packets at the baud (the floor a real bus cannot beat);
  * the period jitter of the 100 Hz stream (HandController streaming a trajectory): median and p99 of
    |period - 10 ms|, and the largest.
Figures, not pass/fail.

    .venv/bin/python bench/bench_bus.py [--seconds 3] [--stream-seconds 5] [--rate 100] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
import uuid

import numpy as np

from dcubed_ros.bus import control_table as ct
from dcubed_ros.bus import streamer
from dcubed_ros.bus.errors import BusError
from dcubed_ros.bus.leap_client import HandConfig, LeapHandClient
from dcubed_ros.bus.sim_bus import SimBus, register_bus, unregister_bus
from dcubed_ros.hand import JOINT_NAMES, LOWER, UPPER

BAUD = 4_000_000


def wire_ms(baud: int, fast: bool) -> float:
    """Bytes on the wire for one cycle (no return delay), in ms at 10 bits per byte."""
    n, length = 16, ct.STATE_LENGTH
    write = 14 + n * 5                          # sync write of 4-byte goals
    read_tx = 14 + n                            # (fast) sync read instruction
    read_rx = (11 + n * (length + 4)) if fast else n * (11 + length)
    return (write + read_tx + read_rx) * 10.0 / baud * 1e3


def loop_rate(client: LeapHandClient, seconds: float) -> tuple[float, float, int]:
    """Control cycles per second, p99 cycle time (ms) and failed cycles (read timeouts) for ``seconds``."""
    q = np.clip(np.zeros(16), LOWER, UPPER)
    client.config.max_joint_speed = 0.0
    times = []
    failures = 0
    end = time.perf_counter() + seconds
    k = 0
    while time.perf_counter() < end:
        t0 = time.perf_counter()
        q = np.clip(q + (0.001 if k % 200 < 100 else -0.001), LOWER, UPPER)
        try:
            client.write_positions(q)
            client.read_state()
        except BusError:
            failures += 1
        times.append(time.perf_counter() - t0)
        k += 1
    t = np.asarray(times)
    return len(t) / t.sum(), float(np.percentile(t, 99) * 1e3), failures


def start_client(port: str, return_delay_us: int, latency_ms: float, fast: bool) -> LeapHandClient:
    client = LeapHandClient(HandConfig(port=port, return_delay_us=return_delay_us, latency_timer_ms=latency_ms))
    client.start()
    client.fast_read = fast
    return client


def bench_loops(seconds: float) -> list[dict]:
    rows = []
    for transport in ("fake serial", "pty"):
        for fast in (True, False):
            for rdt in ((0, 500) if not fast else (0,)):
                if transport == "pty":
                    # The simulated hand in its own process, as a real adapter would be.
                    server = subprocess.Popen([sys.executable, "-m", "dcubed_ros.bus.pty_server"],
                                              stdout=subprocess.PIPE, text=True)
                    port = server.stdout.readline().strip()
                    cleanup = (lambda s=server: (s.terminate(), s.wait()))
                else:
                    name = "bench_" + uuid.uuid4().hex[:6]
                    port = register_bus(name, SimBus(baud_rate=BAUD))
                    cleanup = (lambda n=name: unregister_bus(n))
                try:
                    client = start_client(port, rdt, 16.0, fast)
                    rate, p99, failures = loop_rate(client, seconds)
                    client.close()
                finally:
                    cleanup()
                rows.append({"transport": transport, "read": "fast sync read" if fast else "sync read",
                             "return_delay_us": rdt, "loops_per_s": rate, "p99_cycle_ms": p99, "failed": failures,
                             "wire_ms": wire_ms(BAUD, fast) + (0 if fast else 16 * rdt * 1e-3)})
    return rows


def bench_stream(seconds: float, rate_hz: float) -> dict:
    bus = SimBus(baud_rate=BAUD)
    name = "bench_" + uuid.uuid4().hex[:6]
    port = register_bus(name, bus)
    client = LeapHandClient(HandConfig(port=port, max_joint_speed=3.0))
    client.start()
    n = int(seconds * rate_hz) + 10
    ctl = streamer.HandController(client, rate_hz=rate_hz, period_log=n)
    ctl.start()
    # A back-and-forth trajectory over the whole window, so every cycle writes and reads.
    times = np.arange(1, int(seconds * 2) + 1) * 0.5
    q = np.array([np.clip(np.full(16, 0.6 if k % 2 == 0 else 0.0), LOWER, UPPER) for k in range(len(times))])
    plan = streamer.validate_trajectory(JOINT_NAMES, times, q)
    ctl.tick_times.clear()
    exe = ctl.execute(plan, goal_time_tolerance=1.0)
    exe.wait(seconds + 5.0)
    ticks = list(ctl.tick_times)
    ctl.stop()
    unregister_bus(name)
    err = streamer.period_errors(ticks, 1.0 / rate_hz) * 1e3
    return {"rate_hz": rate_hz, "cycles": len(ticks), "result": exe.code, "median_period_error_ms": float(np.median(err)),
            "p99_period_error_ms": float(np.percentile(err, 99)), "max_period_error_ms": float(err.max()),
            "mean_rate_hz": (len(ticks) - 1) / (ticks[-1] - ticks[0])}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="per loop-rate configuration")
    ap.add_argument("--stream-seconds", type=float, default=5.0)
    ap.add_argument("--rate", type=float, default=100.0, help="control rate of the stream (Hz)")
    ap.add_argument("--json", help="also write the figures to this JSON file")
    args = ap.parse_args()

    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.2f}; simulated bus at {BAUD} baud (10 bits/byte)")
    loops = bench_loops(args.seconds)
    print("\ncontrol cycle = sync write of 16 goal positions + read of pos/vel/cur of 16 motors")
    print(f"{'transport':12} {'read':15} {'RDT us':>6} {'loops/s':>9} {'p99 ms':>8} {'wire ms':>8} {'failed':>6}")
    for r in loops:
        print(f"{r['transport']:12} {r['read']:15} {r['return_delay_us']:6d} {r['loops_per_s']:9.0f} "
              f"{r['p99_cycle_ms']:8.2f} {r['wire_ms']:8.2f} {r['failed']:6d}")
    stream = bench_stream(args.stream_seconds, args.rate)
    print(f"\n{args.rate:.0f} Hz stream ({stream['cycles']} cycles, trajectory result {stream['result']}): "
          f"mean rate {stream['mean_rate_hz']:.2f} Hz, period error median {stream['median_period_error_ms']:.3f} ms, "
          f"p99 {stream['p99_period_error_ms']:.3f} ms, max {stream['max_period_error_ms']:.3f} ms")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"loops": loops, "stream": stream}, f, indent=2)


if __name__ == "__main__":
    main()
