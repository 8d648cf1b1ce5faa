"""Issue 23: the driver comes back after the bus goes away, and says so in a few lines. Through the real
path: the driver is its own process on a pty (behind a udev-like symlink) served by the simulated hand in
this process, which injects each fault while a trajectory executes:

* the hand's power lead pulled for 0.5 s and for 5 s (every motor quiet, then booting with torque off),
* the USB adapter gone and back under the same path (the open fails until it is there),
* corrupt CRCs on every status packet for a second,
* one motor that goes quiet and comes back with factory settings.

Each asserts: the trajectory in progress ends with HARDWARE_FAULT naming the motors, nothing moves while
faulted, the driver is streaming again within 2 s of the bus answering (reconfiguring motors that lost
their settings), its log has a few lines for the fault (never "Port is in use"), and a new trajectory
then executes. The figures of each fault are printed (``-s``) for the issue's note.
"""
import time

import numpy as np
import pytest

from dcubed_ros.bus import control_table as ct
from dcubed_ros.hand import conversions

from driver_rig import Driver, q_of, serving, trajectory

RECOVERY_BOUND_S = 2.0    # the bound, from the bus answering again to streaming
MAX_LOG_LINES = 6         # per fault, whatever its length
STILL_RAD = 0.01          # "nothing moves": every motor within this of where it was when the fault hit


@pytest.fixture(scope="module")
def driver(tmp_path_factory):
    link = str(tmp_path_factory.mktemp("udev") / "leap_hand")
    yield from serving(Driver(link=link))


def bus_status(d):
    """The driver's latest 'leap_hand: bus' diagnostics (state, message), or None."""
    for arr in reversed(d.diagnostics):
        for s in arr.status:
            if s.name == "leap_hand: bus" and s.hardware_id == d.port:
                return {kv.key: kv.value for kv in s.values}["state"], s.message
    return None


def present(d):
    return conversions.ticks_to_sim(d.bus.values("present_position"))


def run_fault(d, inject, restore, hold_s, named, target):
    """A trajectory towards ``target``; ``inject()`` while it runs; ``restore()`` after ``hold_s`` (it
    returns when the bus answers again, as a time.monotonic stamp); then the checks of the issue."""
    from action_msgs.msg import GoalStatus
    from dcubed_msgs.action import ExecuteTrajectory

    assert d.spin_until(lambda: (bus_status(d) or ("",))[0] == "streaming", 10.0), d.output()
    log_start = len(d.output())
    feedback = []
    goal = ExecuteTrajectory.Goal(trajectory=trajectory([(2.5, target)]))
    sent = d.action.send_goal_async(goal, feedback_callback=lambda m: feedback.append(m))
    assert d.spin_until(sent.done) and sent.result().accepted
    done = sent.result().get_result_async()
    assert d.spin_until(lambda: len(feedback) > 20)  # well under way, the fingers moving
    t_fault = time.monotonic()
    inject()
    assert d.spin_until(done.done, 10.0), d.output()[log_start:]
    result = done.result().result
    assert done.result().status == GoalStatus.STATUS_ABORTED
    assert result.error_code == ExecuteTrajectory.Result.HARDWARE_FAULT, result.error_string
    assert all(n in result.error_string for n in named), result.error_string
    t_detected = time.monotonic()
    # Faulted: nothing moves, no goal is written (the motors hold, or are off).
    d.spin_until(lambda: False, 0.3)
    still, t_still = present(d), time.monotonic()
    moved = [0.0]

    def watch():
        moved[0] = max(moved[0], float(np.max(np.abs(present(d) - still))))
        return False

    d.spin_until(watch, max(0.0, t_fault + hold_s - time.monotonic()))
    assert d.bus.writes(ct.GOAL_POSITION.address, since=t_still) == []
    assert (bus_status(d) or ("",))[0] in ("fault", "retrying"), bus_status(d)
    t_back = restore()
    assert d.spin_until(lambda: (bus_status(d) or ("",))[0] == "streaming", 10.0), d.output()[log_start:]
    t_streaming = time.monotonic()
    watch()
    assert moved[0] < STILL_RAD, f"moved {moved[0]:.4f} rad while faulted"
    # What recovery wrote holds the fingers where they are (goal := present position): no jump.
    for w in d.bus.writes(ct.GOAL_POSITION.address, since=t_still):
        assert abs(w.value() - d.bus.value(w.motor_id, "present_position")) <= 2, w
    assert d.bus.values("torque_enable") == [1] * 16
    assert d.bus.values("operating_mode") == [ct.MODE_CURRENT_BASED_POSITION] * 16
    assert d.bus.values("goal_current") == [350] * 16
    lines = [ln for ln in d.output()[log_start:].splitlines() if ln.strip()]
    text = "\n".join(lines)
    assert "Port is in use" not in text
    assert len(lines) <= MAX_LOG_LINES, text
    # A new trajectory executes.
    back = ExecuteTrajectory.Goal(trajectory=trajectory([(0.6, q_of(0.2))]), goal_tolerance=0.03)
    status, res, _ = d.execute(back)
    assert status == GoalStatus.STATUS_SUCCEEDED, (res.error_string, d.output()[log_start:])
    recovery = t_streaming - t_back
    print(f"\n[fault] detected {t_detected - t_fault:.2f} s after injection; bus back -> streaming "
          f"{recovery:.2f} s; moved {moved[0]:.4f} rad; {len(lines)} log lines:\n" + text)
    assert recovery < RECOVERY_BOUND_S, text
    return lines


@pytest.mark.parametrize("outage_s", [0.5, 5.0])
def test_whole_bus_outage_power_cut(driver, outage_s):
    def restore():
        driver.bus.power_on()
        return time.monotonic()

    lines = run_fault(driver, driver.bus.power_off, restore, outage_s, ["no answer from all 16 motors"], q_of(0.6))
    assert "configured again (they had lost their settings): all 16 motors" in "\n".join(lines)


def test_usb_adapter_gone_and_back_under_the_same_path(driver):
    def restore():
        driver.server.replug()
        return time.monotonic()

    lines = run_fault(driver, driver.server.unplug, restore, 1.5, ["disconnected"], q_of(0.6))
    text = "\n".join(lines)
    assert "kept their settings: all 16 motors" in text  # the hand kept power: nothing to configure


def test_corrupt_crc_on_every_packet_for_a_second(driver):
    start = []

    def inject():
        start.append(time.monotonic())
        driver.bus.corrupt_crc(seconds=1.0)

    def restore():
        return start[0] + 1.0  # it ends by itself

    lines = run_fault(driver, inject, restore, 1.0, ["corrupt"], q_of(0.6))
    assert "kept their settings" in "\n".join(lines)


def test_a_motor_comes_back_with_factory_settings(driver):
    def inject():
        driver.bus.power_off([5])

    def restore():
        driver.bus.factory_reset(5)
        driver.bus.power_on([5])
        return time.monotonic()

    n_states = len(driver.states)
    lines = run_fault(driver, inject, restore, 1.0, ["motor 5 (middle_mcp_forward)"], q_of(0.6))
    assert "configured again (they had lost their settings): motor 5 (middle_mcp_forward)" in "\n".join(lines)
    assert driver.bus.value(5, "return_delay_time") == 0
    assert driver.bus.value(5, "position_p_gain") == 600
    # The other 15 kept streaming while motor 5 was away.
    assert any(len(s.name) == 15 and "middle_mcp_forward" not in s.name for s in driver.states[n_states:])


def test_shutdown_after_the_faults_holds_position(driver):
    import signal

    assert driver.spin_until(lambda: (bus_status(driver) or ("",))[0] == "streaming", 10.0)
    driver.proc.send_signal(signal.SIGINT)
    assert driver.proc.wait(timeout=15) == 0, driver.output()
    assert driver.bus.values("torque_enable") == [1] * 16
    out = driver.output()
    assert "holding position" in out and "Port is in use" not in out and "shutdown:" not in out
