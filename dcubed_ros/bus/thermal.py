"""Watching the motors' heat: the first thing LEAP hand users meet. An XC330 holding a grasp warms up and,
at its Temperature Limit(31) (70 degC by default), shuts itself down mid-task (overheating bit in Hardware
Error Status, torque off). The guard sees it coming from Present Temperature(146), read at a low rate:

* ``warn_margin_c`` below the motor's limit: one warning for that motor (again only after it has cooled
  ``hysteresis_c`` below that threshold);
* ``derate_margin_c`` below the limit: that motor's current cap (Goal Current) is lowered to
  ``derate_current_ma``, which lowers its heating (heat goes as the current squared) at the price of grip;
  the full cap comes back once it has cooled ``hysteresis_c`` below the derating threshold.

Nothing here touches the bus: ``update`` takes a reading and returns the events, which the controller
applies (``set_current_cap``) and logs.
"""
from __future__ import annotations

from dataclasses import dataclass, field

WARN = "warn"
DERATE = "derate"
RESTORE = "restore"


@dataclass
class ThermalConfig:
    poll_hz: float = 1.0            # Present Temperature read this often (0 = never)
    warn_margin_c: float = 10.0     # warn this far below the motor's Temperature Limit
    derate_margin_c: float = 5.0    # lower the current cap this far below it
    derate_current_ma: int = 200    # the lowered cap
    hysteresis_c: float = 3.0       # cool this far below a threshold before it applies again

    @classmethod
    def from_dict(cls, d: dict) -> "ThermalConfig":
        return cls(**{k: type(getattr(cls, k))(v) for k, v in d.items() if k in cls.__dataclass_fields__})


@dataclass(frozen=True)
class ThermalEvent:
    kind: str          # WARN, DERATE or RESTORE
    motor: int
    temperature: int   # degC
    threshold: float   # degC: the threshold crossed
    limit: int         # the motor's Temperature Limit, degC


@dataclass
class ThermalGuard:
    config: ThermalConfig
    temperatures: dict = field(default_factory=dict)  # motor -> last reading, degC
    limits: dict = field(default_factory=dict)        # motor -> Temperature Limit, degC
    warned: set = field(default_factory=set)
    derated: set = field(default_factory=set)

    def thresholds(self, motor: int) -> tuple[float, float]:
        limit = self.limits.get(motor, 70)
        return limit - self.config.warn_margin_c, limit - self.config.derate_margin_c

    def update(self, temperatures: dict[int, int], limits: dict[int, int]) -> list[ThermalEvent]:
        cfg = self.config
        self.limits.update(limits)
        self.temperatures.update(temperatures)
        events = []
        for i, t in sorted(temperatures.items()):
            warn_at, derate_at = self.thresholds(i)
            limit = self.limits.get(i, 70)
            if i not in self.warned and t >= warn_at:
                self.warned.add(i)
                events.append(ThermalEvent(WARN, i, t, warn_at, limit))
            elif i in self.warned and t < warn_at - cfg.hysteresis_c:
                self.warned.discard(i)
            if i not in self.derated and t >= derate_at:
                self.derated.add(i)
                events.append(ThermalEvent(DERATE, i, t, derate_at, limit))
            elif i in self.derated and t < derate_at - cfg.hysteresis_c:
                self.derated.discard(i)
                events.append(ThermalEvent(RESTORE, i, t, derate_at - cfg.hysteresis_c, limit))
        return events

    def level(self) -> str:
        """ok, warn (a motor at or past its warning) or error (a motor derated)."""
        return "error" if self.derated else "warn" if self.warned else "ok"
