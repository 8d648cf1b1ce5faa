"""Heat in a simulated XC330: a first-order thermal model, so that a held grasp warms a motor until it
shuts itself down at its Temperature Limit(31), as real ones do.

    C dT/dt = R I^2 - (T - T_ambient) / R_th      i.e.   dT/dt = (T_ambient + R_th R I^2 - T) / tau

with I the motor's present current, integrated exactly over each interval (I constant within it). The
constants, stated here because no datasheet gives a thermal model:

* ``WINDING_RESISTANCE_OHM`` 2.8: 5 V over the XC330-M288-T's 1.8 A stall current (e-manual, in
  ../shared/reference/leap.md section 1);
* ``THERMAL_RESISTANCE_C_PER_W`` 100 and ``THERMAL_TIME_CONSTANT_S`` 300: assumed, of the order of a
  small geared motor in a plastic case. Together they give 280 degC per A^2 of steady rise: a motor holding
  at the default cap of 350 mA settles near 59 degC (below the limit, as LEAP's advice of 300-350 mA
  suggests), at 550 mA near 110 degC, so it shuts down after a few minutes of holding.

``time_scale`` multiplies the thermal time only (the bus and the motion stay real-time), so a test can
watch minutes of heating in seconds.
"""
from __future__ import annotations

import math

AMBIENT_C = 25.0
WINDING_RESISTANCE_OHM = 2.8
THERMAL_RESISTANCE_C_PER_W = 100.0
THERMAL_TIME_CONSTANT_S = 300.0


class ThermalModel:
    def __init__(self, ambient_c: float = AMBIENT_C, time_scale: float = 1.0):
        self.ambient_c = float(ambient_c)
        self.time_scale = float(time_scale)
        self.temperature_c = float(ambient_c)
        self.elapsed_s = 0.0  # thermal (scaled) seconds simulated so far

    def steady_state(self, current_ma: float) -> float:
        amps = current_ma / 1000.0
        return self.ambient_c + THERMAL_RESISTANCE_C_PER_W * WINDING_RESISTANCE_OHM * amps * amps

    def step(self, dt: float, current_ma: float) -> float:
        """Advance ``dt`` wall seconds at ``current_ma``; returns the new temperature (degC)."""
        if dt <= 0.0:
            return self.temperature_c
        h = dt * self.time_scale
        self.elapsed_s += h
        target = self.steady_state(current_ma)
        self.temperature_c = target + (self.temperature_c - target) * math.exp(-h / THERMAL_TIME_CONSTANT_S)
        return self.temperature_c
