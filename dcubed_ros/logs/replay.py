"""Playback of a log at its recorded timing, without ROS: ``Player`` calls ``publish(message)`` for each
recorded message when it is due (log-time offsets from the first message, divided by ``rate``), from
the start again when ``loop`` is set, until the end or until ``stop`` is set. The replay node gives it
publishers; tests give it a list."""
from __future__ import annotations

import threading
import time
from typing import Callable, Iterable

from .reader import LogError, LogMessage, LogReader


class Player:
    def __init__(self, reader: LogReader, topics: Iterable[str] | None = None, rate: float = 1.0,
                 loop: bool = False, clock: Callable[[], float] = time.monotonic):
        if not rate or rate <= 0:
            raise ValueError(f"rate must be > 0, not {rate}")
        self.reader = reader
        available = reader.topics()
        self.topics = list(topics) if topics else list(available)
        missing = [t for t in self.topics if t not in available]
        if missing:
            raise LogError(reader.path, f"no topic {', '.join(missing)} in this log (it has "
                                        f"{', '.join(available) or 'no topics'})")
        self.rate = float(rate)
        self.loop = loop
        self.clock = clock
        self.published = 0
        self.passes = 0

    def run(self, publish: Callable[[LogMessage], None], stop: threading.Event | None = None) -> int:
        """Publish everything (once, or until ``stop`` when looping); returns the number published."""
        stop = stop or threading.Event()
        while not stop.is_set():
            start, first = self.clock(), None
            count = 0
            for msg in self.reader.messages(self.topics):
                if first is None:
                    first = msg.log_time
                due = start + max(0, msg.log_time - first) / 1e9 / self.rate
                while not stop.is_set():
                    wait = due - self.clock()
                    if wait <= 0:
                        break
                    stop.wait(min(wait, 0.05))
                if stop.is_set():
                    break
                publish(msg)
                count += 1
                self.published += 1
            self.passes += 1
            if not self.loop or count == 0:
                break
        return self.published
