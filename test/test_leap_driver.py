"""The leap_driver node end to end: the driver runs in a child process on a pseudo-terminal served by the
simulated hand in this process (as on a U2D2), so this test sees every packet on the bus and injects the
faults, and talks to the driver over DDS: the latched trajectory topic, the ExecuteTrajectory action,
/leap_hand/cmd, joint states, diagnostics, the services, and shutdown."""
import signal

import numpy as np
import pytest

from dcubed_ros.bus import control_table as ct
from dcubed_ros.hand import JOINT_NAMES, LOWER, UPPER, conversions
from dcubed_ros.nodes.discovery import ServersSettled

from driver_rig import Driver, q_of, trajectory


LATCHED_GOAL = np.clip(np.linspace(0.0, 0.6, 16), LOWER, UPPER)


@pytest.fixture(scope="module")
def driver():
    d = Driver()
    try:
        # Published before the driver exists: the transient-local topic hands it over when it starts.
        d.trajectory_pub.publish(trajectory([(0.3, LATCHED_GOAL)]))
        d.start()
        assert d.spin_until(ServersSettled(d.action), 30.0), d.output()
        yield d
    finally:
        d.close()


def test_late_driver_gets_the_latched_trajectory_and_publishes_joint_states(driver):
    assert driver.spin_until(lambda: driver.at(LATCHED_GOAL), 10.0), driver.output()
    s = driver.states[-1]
    assert list(s.name) == list(JOINT_NAMES) and len(s.velocity) == 16 and len(s.effort) == 16
    truth = conversions.ticks_to_sim(driver.bus.values("present_position"))
    assert np.max(np.abs(np.array(s.position) - truth)) < 0.05
    # The start-up sequence reached the motors through the pty.
    assert driver.bus.values("operating_mode") == [ct.MODE_CURRENT_BASED_POSITION] * 16
    assert driver.bus.values("goal_current") == [350] * 16
    assert driver.bus.values("torque_enable") == [1] * 16


def test_action_round_trip(driver):
    from action_msgs.msg import GoalStatus
    from dcubed_msgs.action import ExecuteTrajectory

    target = q_of(0.25)
    goal = ExecuteTrajectory.Goal(trajectory=trajectory([(0.2, q_of(0.1)), (0.5, target)]), goal_tolerance=0.03)
    driver.bus.clear_record()
    status, result, feedback = driver.execute(goal)
    assert status == GoalStatus.STATUS_SUCCEEDED, result.error_string
    assert (result.error_code, result.error_string) == (ExecuteTrajectory.Result.SUCCESSFUL, "")
    assert len(feedback) >= 2 and list(feedback[-1].joint_names) == list(JOINT_NAMES)
    assert feedback[-1].progress <= 1.0 and len(feedback[-1].error) == 16
    assert driver.spin_until(lambda: driver.at(target, 0.03))

    def motor_0_goals():
        return [w.value() for w in driver.bus.writes(ct.GOAL_POSITION.address) if w.motor_id == 0]

    # The result can come a control cycle before the write of the last point's exact ticks.
    final = conversions.sim_to_ticks(target)[0]
    assert driver.spin_until(lambda: motor_0_goals()[-1:] == [final], 2.0), motor_0_goals()[-5:]
    assert len(motor_0_goals()) >= 10


@pytest.mark.parametrize("names, positions, code, text", [
    (list(JOINT_NAMES[:15]) + ["pinky_dip"], [0.0] * 16, "INVALID_JOINTS", "pinky_dip"),
    (list(JOINT_NAMES), [0.0] * 15 + [3.0], "INVALID_GOAL", "thumb_ipl"),
])
def test_bad_trajectory_is_rejected_and_nothing_moves(driver, names, positions, code, text):
    from action_msgs.msg import GoalStatus
    from dcubed_msgs.action import ExecuteTrajectory

    driver.spin_until(lambda: len(driver.states) > 0)
    driver.settle()
    driver.bus.clear_record()
    goal = ExecuteTrajectory.Goal(trajectory=trajectory([(0.5, positions)], names))
    status, result, feedback = driver.execute(goal)
    assert status == GoalStatus.STATUS_ABORTED
    assert result.error_code == getattr(ExecuteTrajectory.Result, code) and text in result.error_string
    assert feedback == []
    n = len(driver.bus.packets())
    assert driver.spin_until(lambda: len(driver.bus.packets()) > n + 5)  # the driver is still reading
    assert driver.bus.writes(ct.GOAL_POSITION.address) == []


def test_base_joints_are_ignored_with_the_fingers_executed(driver):
    from action_msgs.msg import GoalStatus
    from dcubed_msgs.action import ExecuteTrajectory

    target = q_of(0.15)
    names = list(JOINT_NAMES) + ["base_x", "base_rz"]
    goal = ExecuteTrajectory.Goal(trajectory=trajectory([(0.3, list(target) + [0.4, 0.1])], names))
    status, result, _ = driver.execute(goal)
    assert status == GoalStatus.STATUS_SUCCEEDED, result.error_string
    assert driver.spin_until(lambda: "fingers only" in driver.output() and "base_x" in driver.output())


def test_direct_command(driver):
    from sensor_msgs.msg import JointState

    target = q_of(0.4)
    msg = JointState(name=list(JOINT_NAMES), position=[float(v) for v in target])
    driver.cmd_pub.publish(msg)
    assert driver.spin_until(lambda: driver.at(target, 0.03), 10.0)


def test_silent_motor_aborts_with_the_motor_named_and_recovers(driver):
    from action_msgs.msg import GoalStatus
    from diagnostic_msgs.msg import DiagnosticStatus
    from dcubed_msgs.action import ExecuteTrajectory

    goal = ExecuteTrajectory.Goal(trajectory=trajectory([(1.5, q_of(0.0))]))
    feedback = []
    sent = driver.action.send_goal_async(goal, feedback_callback=lambda m: feedback.append(m.feedback))
    assert driver.spin_until(sent.done)
    done = sent.result().get_result_async()
    assert driver.spin_until(lambda: len(feedback) > 3)
    driver.bus.silence(7)
    assert driver.spin_until(done.done, 10.0)
    assert done.result().status == GoalStatus.STATUS_ABORTED
    result = done.result().result
    assert result.error_code == ExecuteTrajectory.Result.HARDWARE_FAULT
    assert "motor 7 (middle_dip)" in result.error_string
    assert driver.spin_until(lambda: any(s.level == DiagnosticStatus.ERROR and "motor 7" in s.message
                                         for d in driver.diagnostics for s in d.status))
    assert driver.spin_until(lambda: driver.states and len(driver.states[-1].name) == 15)
    driver.bus.silence(7, False)
    assert driver.spin_until(lambda: driver.states and len(driver.states[-1].name) == 16, 10.0)
    assert driver.spin_until(lambda: driver.diagnostics[-1].status[0].level == DiagnosticStatus.OK, 5.0)


def test_torque_and_hold_services(driver):
    from std_srvs.srv import SetBool, Trigger

    assert driver.spin_until(lambda: driver.torque.service_is_ready() and driver.hold.service_is_ready())
    for on in (False, True):
        future = driver.torque.call_async(SetBool.Request(data=on))
        assert driver.spin_until(future.done)
        assert future.result().success, future.result().message
        assert driver.bus.values("torque_enable") == [int(on)] * 16
    future = driver.hold.call_async(Trigger.Request())
    assert driver.spin_until(future.done) and future.result().success


def test_shutdown_holds_position(driver):
    driver.spin_until(lambda: driver.states)
    driver.proc.send_signal(signal.SIGINT)
    assert driver.proc.wait(timeout=15) == 0, driver.output()
    assert driver.bus.values("torque_enable") == [1] * 16
    assert "holding position" in driver.output()
