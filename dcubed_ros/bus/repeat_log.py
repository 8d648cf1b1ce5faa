"""Logging a person can read when something repeats every control cycle: the first occurrence of a kind
of message is logged at once, the repeats are counted and summed up in one line at most every
``period_s``; once a kind has been quiet for a whole period, its next occurrence is logged at once again.
(At 100 Hz an unthrottled per-cycle message is 6000 lines a minute, which hides the one that matters.)
"""
from __future__ import annotations

import logging
from dataclasses import dataclass


@dataclass
class _Window:
    start: float
    level: int
    count: int = 0
    last: str = ""


class RepeatLog:
    def __init__(self, logger: logging.Logger, period_s: float = 5.0):
        self.logger = logger
        self.period_s = float(period_s)
        self._windows: dict[str, _Window] = {}

    def note(self, key: str, level: int, text: str, now: float) -> None:
        w = self._windows.get(key)
        if w is None:
            self.logger.log(level, "%s", text)
            self._windows[key] = _Window(now, level)
        else:
            w.count += 1
            w.last = text

    def flush(self, now: float) -> None:
        """Sum up each kind whose period has run out (call often, e.g. every control cycle)."""
        for key, w in list(self._windows.items()):
            if now - w.start < self.period_s:
                continue
            if w.count:
                self.logger.log(w.level, "%s (repeated %d times in the last %.0f s)", w.last, w.count,
                                now - w.start)
                self._windows[key] = _Window(now, w.level)
            else:
                del self._windows[key]
