"""The leap_driver node end to end: the driver runs in a child process on a pseudo-terminal served by the
simulated hand in this process (as on a U2D2), so this test sees every packet on the bus and injects the
faults, and talks to the driver over DDS: the latched trajectory topic, the ExecuteTrajectory action,
/leap_hand/cmd, joint states, diagnostics, the services, and shutdown."""
import os
import signal
import subprocess
import sys
import tempfile
import time
import uuid

import numpy as np
import pytest

from builtin_interfaces.msg import Duration
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from dcubed_ros.bus import control_table as ct
from dcubed_ros.hand import JOINT_NAMES, LOWER, UPPER, conversions

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PARAMS = os.path.join(ROOT, "config", "leap_driver.yaml")


def q_of(value):
    return np.clip(np.full(16, float(value)), LOWER, UPPER)


def trajectory(points, names=JOINT_NAMES):
    """points: [(time_s, positions)]"""
    return JointTrajectory(joint_names=list(names), points=[
        JointTrajectoryPoint(positions=[float(v) for v in q],
                             time_from_start=Duration(sec=int(t), nanosec=int(round((t % 1) * 1e9))))
        for t, q in points])


class Driver:
    """The child process, the simulated hand it drives, and a ROS node of ours that talks to it."""

    def __init__(self):
        import rclpy
        from rclpy.action import ActionClient
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import JointState
        from std_srvs.srv import SetBool, Trigger

        from dcubed_msgs.action import ExecuteTrajectory
        from dcubed_ros.bus.pty_server import PtyServer

        self.ns = "/t" + uuid.uuid4().hex[:8]
        self.server = PtyServer().start()
        self.bus = self.server.bus
        self.context = Context()
        rclpy.init(context=self.context)
        self.node = Node("leap_driver_test_" + uuid.uuid4().hex[:6], context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.states, self.diagnostics = [], []
        self.node.create_subscription(JointState, self.ns + "/joint_states", self.states.append, 50)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self.diagnostics.append, 50)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.trajectory_pub = self.node.create_publisher(JointTrajectory, self.ns + "/trajectory", latched)
        self.cmd_pub = self.node.create_publisher(JointState, self.ns + "/cmd", 10)
        self.action = ActionClient(self.node, ExecuteTrajectory, self.ns + "/execute_trajectory")
        self.torque = self.node.create_client(SetBool, self.ns + "/torque")
        self.hold = self.node.create_client(Trigger, self.ns + "/hold")
        self.log = tempfile.TemporaryFile(mode="w+")
        self.proc = None

    def start(self):
        ns = self.ns
        args = [sys.executable, "-m", "dcubed_ros.nodes.leap_driver", "--port", self.server.path,
                "--ros-args", "--params-file", PARAMS,
                "-p", f"trajectory_topic:={ns}/trajectory", "-p", f"joint_states_topic:={ns}/joint_states",
                "-p", f"cmd_topic:={ns}/cmd", "-p", f"action_name:={ns}/execute_trajectory",
                "-p", f"service_prefix:={ns}", "-p", "reconnect_period_s:=0.2",
                # The simulated hand answers from this process: on a loaded 2-CPU machine the scheduler
                # may delay it past the SDK's default 34 ms timeout; allow ~100 ms (timing is not tested).
                "-p", "latency_timer_ms:=50.0"]
        self.proc = subprocess.Popen(args, stdout=self.log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     text=True)

    def output(self):
        self.log.seek(0)
        return self.log.read()

    def spin_until(self, predicate, timeout=10.0):
        deadline = time.monotonic() + timeout
        while True:
            value = predicate()
            if value or time.monotonic() > deadline:
                return value
            if self.proc is not None and self.proc.poll() is not None:
                raise AssertionError(f"driver exited {self.proc.returncode}:\n{self.output()}")
            self.executor.spin_once(timeout_sec=0.01)

    def at(self, q, tol=0.02):
        if not self.states or len(self.states[-1].name) != 16:
            return False
        s = self.states[-1]
        pos = np.array([s.position[list(s.name).index(n)] for n in JOINT_NAMES])
        return float(np.max(np.abs(pos - q))) < tol

    def settle(self, quiet=0.3, timeout=10.0):
        """Wait until no goal position has been written for ``quiet`` s (the hand is holding)."""
        def quiet_enough():
            last = self.bus.last_write_time(ct.GOAL_POSITION.address)
            return last is None or time.monotonic() - last > quiet
        assert self.spin_until(quiet_enough, timeout), "the driver keeps writing goals"

    def execute(self, goal, timeout=15.0):
        feedback = []
        sent = self.action.send_goal_async(goal, feedback_callback=lambda m: feedback.append(m.feedback))
        assert self.spin_until(sent.done, 10.0), "goal not answered"
        handle = sent.result()
        assert handle.accepted
        done = handle.get_result_async()
        assert self.spin_until(done.done, timeout), "no result"
        return done.result().status, done.result().result, feedback

    def close(self):
        import rclpy

        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.action.destroy()
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)
        self.server.stop()
        self.log.close()


LATCHED_GOAL = np.clip(np.linspace(0.0, 0.6, 16), LOWER, UPPER)


@pytest.fixture(scope="module")
def driver():
    d = Driver()
    try:
        # Published before the driver exists: the transient-local topic hands it over when it starts.
        d.trajectory_pub.publish(trajectory([(0.3, LATCHED_GOAL)]))
        d.start()
        assert d.spin_until(lambda: d.action.server_is_ready(), 30.0), d.output()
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
    goals = [w for w in driver.bus.writes(ct.GOAL_POSITION.address) if w.motor_id == 0]
    assert len(goals) >= 10 and goals[-1].value() == conversions.sim_to_ticks(target)[0]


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
