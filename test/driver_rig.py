"""The leap_driver node as its own process on a pseudo-terminal served by the simulated hand in the test's
process (as on a U2D2), and a ROS node of ours that talks to it: the rig of test_leap_driver and
test_leap_driver_faults. The test sees every packet on the bus and injects the faults in the server."""
import os
import subprocess
import sys
import tempfile
import time
import uuid

import numpy as np

from builtin_interfaces.msg import Duration
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from dcubed_ros.bus import control_table as ct
from dcubed_ros.hand import JOINT_NAMES, LOWER, UPPER
from dcubed_ros.nodes.discovery import ServersSettled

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

    def __init__(self, link=None, params=(), bus=None):
        """``link``: serve the pty behind this symlink and give the driver the link (a udev-like path);
        ``params``: extra ``name:=value`` parameters for the driver; ``bus``: the SimBus to serve."""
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
        self.server = PtyServer(bus, link=link).start()
        self.port = link or self.server.path
        self.params = list(params)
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
        args = [sys.executable, "-m", "dcubed_ros.nodes.leap_driver", "--port", self.port,
                "--ros-args", "--params-file", PARAMS,
                "-p", f"trajectory_topic:={ns}/trajectory", "-p", f"joint_states_topic:={ns}/joint_states",
                "-p", f"cmd_topic:={ns}/cmd", "-p", f"action_name:={ns}/execute_trajectory",
                "-p", f"service_prefix:={ns}", "-p", "reconnect_period_s:=0.2",
                # The simulated hand answers from this process: on a loaded 2-CPU machine the scheduler
                # may delay it past the SDK's default 34 ms timeout; allow ~100 ms (timing is not tested).
                "-p", "latency_timer_ms:=50.0"]
        for p in self.params:
            args += ["-p", p]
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




def serving(d: Driver):
    """A fixture body: start the driver, wait for its action server, hand it over, close it whatever happens."""
    try:
        d.start()
        assert d.spin_until(ServersSettled(d.action), 30.0), d.output()
        yield d
    finally:
        d.close()
