"""Issue 23, heat: a held grasp warms the motors until the driver warns, lowers their current cap, and
(the lowered cap here still too high) the motors shut themselves down at their Temperature Limit, as
real XC330s do; then the hand lets go, the operator reboots them, and they get their full cap back once
cool. Through the real path: the driver is its own process on a pty served by the simulated hand, whose
thermal time runs ``HEAT_TIME_SCALE`` times faster than the wall clock (constants in sim_thermal.py).

The grasp: an object stops the index, middle and ring MCP joints at 0.3 rad while they are commanded to
0.9 rad, so each presses with its whole cap of 550 mA (steady state ~110 degC: above the 70 degC limit).
Derated to 450 mA (steady state ~82 degC) it still overheats, later. The temperatures over time are
printed (``-s``) for the issue's note.
"""

import numpy as np
import pytest

from dcubed_ros.bus import control_table as ct
from dcubed_ros.bus.sim_bus import SimBus
from dcubed_ros.hand import JOINT_NAMES, conversions

from driver_rig import Driver, serving

HEAT_TIME_SCALE = 30.0
GRASP = (1, 5, 9)        # index, middle, ring MCP forward
CAP, DERATED = 550, 450  # mA


@pytest.fixture(scope="module")
def driver():
    yield from serving(Driver(bus=SimBus(), params=[f"current_limit_ma:={CAP}",
                                                    f"temperature_derate_current_ma:={DERATED}",
                                                    "temperature_poll_hz:=5.0"]))


def temperature_diag(d):
    for arr in reversed(d.diagnostics):
        for s in arr.status:
            if s.name == "leap_hand: temperature":
                return s
    return None


def command(d, q):
    from sensor_msgs.msg import JointState

    d.cmd_pub.publish(JointState(name=list(JOINT_NAMES), position=[float(v) for v in q]))


def test_a_held_grasp_warns_derates_then_overheats_and_recovers_after_a_reboot(driver):
    from std_srvs.srv import Trigger

    bus = driver.bus
    m = bus.motors[1]
    assert driver.spin_until(lambda: temperature_diag(driver) is not None, 10.0), driver.output()
    assert bus.values("goal_current") == [CAP] * 16
    obstacle = conversions.sim_to_ticks(np.full(16, 0.3))
    for i in GRASP:
        bus.obstruct(i, obstacle[i])
    grasp = np.zeros(16)
    grasp[list(GRASP)] = 0.9
    command(driver, grasp)
    assert driver.spin_until(lambda: abs(bus.motors[1].current) > CAP - 1, 5.0)
    log_start = len(driver.output())
    t0_thermal = m.thermal.elapsed_s
    bus.heat_time_scale = HEAT_TIME_SCALE
    samples = []  # (thermal s, motor 1 degC, its Goal Current, its torque)

    def sample():
        samples.append((m.thermal.elapsed_s - t0_thermal, bus.temperatures()[1], bus.value(1, "goal_current"),
                        bus.value(1, "torque_enable")))
        return False

    events = []  # (what, thermal s)

    def until(predicate, timeout, what=""):
        ok = driver.spin_until(lambda: sample() or predicate(), timeout)
        if what:
            events.append((what, m.thermal.elapsed_s - t0_thermal, bus.temperatures()[1]))
        return ok

    # Warning, then derating, per motor, at 60 and 65 degC (limit 70, margins 10 and 5).
    assert until(lambda: "below its Temperature Limit" in driver.output()[log_start:], 30.0, "warned")
    assert until(lambda: "current cap lowered" in driver.output()[log_start:], 30.0, "derated"), \
        driver.output()[log_start:]
    assert until(lambda: bus.values("goal_current")[1] == DERATED, 5.0)
    assert bus.values("torque_enable") == [1] * 16
    # Still too hot for 450 mA: the motors shut themselves down at 70 degC; the driver names them.
    assert until(lambda: all(bus.value(i, "hardware_error_status") & ct.HW_OVERHEATING for i in GRASP), 40.0,
                 "shut down (all three)")
    assert until(lambda: "overheating" in driver.output()[log_start:], 5.0)
    assert [bus.value(i, "torque_enable") for i in GRASP] == [0, 0, 0]
    assert [bus.value(i, "torque_enable") for i in range(16) if i not in GRASP] == [1] * 13  # the rest hold
    log = driver.output()[log_start:]
    for i in GRASP:
        name = f"motor {i} ({JOINT_NAMES[i]})"
        assert f"{name} is at 6" in log and "below its Temperature Limit of 70 degC" in log
        assert f"{name} is at 6" in log and f"current cap lowered from {CAP} to {DERATED} mA" in log
    warned = [ln for ln in log.splitlines() if "below its Temperature Limit" in ln]
    assert len(warned) == 3  # once per motor
    diag = temperature_diag(driver)
    assert diag.level == diag.ERROR and "current cap lowered" in diag.message
    # Let go, wait until they cooled below the limit, reboot: torque back, and the full cap once cool.
    for i in GRASP:
        bus.obstruct(i, None)
    command(driver, np.zeros(16))
    assert until(lambda: max(bus.temperatures()[i] for i in GRASP) < 68.0, 20.0, "cooled below 68 degC")
    reboot = driver.node.create_client(Trigger, driver.ns + "/reboot")
    assert driver.spin_until(reboot.service_is_ready, 5.0)
    future = reboot.call_async(Trigger.Request())
    assert driver.spin_until(future.done, 10.0) and future.result().success, future.result()
    assert future.result().message == "rebooted motors 1, 5, 9"
    assert bus.values("torque_enable") == [1] * 16
    assert until(lambda: bus.values("goal_current") == [CAP] * 16, 30.0, "full cap back"), driver.output()[log_start:]
    assert "cooled to" in driver.output()[log_start:]
    lines = [ln for ln in driver.output()[log_start:].splitlines() if ln.strip()]
    print("\n[heat] motor 1 (index_mcp_forward), thermal time x%.0f:" % HEAT_TIME_SCALE)
    next_t = 0.0
    for t, temp, cap, torque in samples:
        if t >= next_t:
            print(f"  t = {t:6.1f} s  {temp:5.1f} degC  cap {cap} mA  torque {torque}")
            next_t = t + 20.0
    for what, t, temp in events:
        print(f"  {what}: t = {t:.1f} s, motor 1 at {temp:.1f} degC (seen by the test)")
    print(f"  {len(lines)} log lines:\n" + "\n".join(lines))
    assert len(lines) <= 16, "\n".join(lines)
