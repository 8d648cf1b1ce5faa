"""The dcubed_msgs interfaces, built from msg_defs/ by `make setup`: their fields, and real traffic
between two processes over DDS (a publisher and an action server in a child process)."""
import uuid

import pytest

from builtin_interfaces.msg import Duration
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from dcubed_msgs.action import ExecuteTrajectory, Plan
from dcubed_msgs.msg import OptimisationProgress
from dcubed_ros.nodes.discovery import ServersSettled

from action_goals import send_goal_until_answered, settled_or_exited

PROGRESS_FIELDS = {
    "header": "std_msgs/Header",
    "task": "string",
    "method": "string",
    "step": "int32",
    "total_steps": "int32",
    "evaluations": "int64",
    "best_cost": "double",
    "current_cost": "double",
    "normalised_improvement": "double",
    "elapsed_s": "double",
}


def _unique(prefix):
    return f"{prefix}_{uuid.uuid4().hex[:8]}"


# --- types -----------------------------------------------------------------------------------------------

def test_optimisation_progress_fields():
    assert OptimisationProgress.get_fields_and_field_types() == PROGRESS_FIELDS


def test_plan_action_types_construct():
    from rclpy.serialization import deserialize_message, serialize_message

    assert Plan.Goal.get_fields_and_field_types() == {
        "task": "string", "goal_index": "int32", "goal_name": "string", "goal_cloud": "sensor_msgs/PointCloud2",
        "method": "string", "profile": "string", "seed": "int64", "budget": "int64", "base": "string"}
    assert Plan.Result.get_fields_and_field_types() == {
        "trajectory": "trajectory_msgs/JointTrajectory", "final_cost": "double",
        "normalised_improvement": "double", "success": "boolean", "message": "string"}
    assert Plan.Feedback.get_fields_and_field_types() == {"progress": "dcubed_msgs/OptimisationProgress"}

    goal = Plan.Goal(task="folding", goal_index=2, method="dcubed", profile="quick", seed=7)
    assert goal.budget == 0  # 0 = the profile's default
    trajectory = JointTrajectory(joint_names=["a", "b"], points=[
        JointTrajectoryPoint(positions=[0.0, 0.1], time_from_start=Duration(sec=0, nanosec=50_000_000)),
        JointTrajectoryPoint(positions=[0.2, 0.3], time_from_start=Duration(sec=0, nanosec=100_000_000)),
    ])
    result = Plan.Result(trajectory=trajectory, final_cost=0.5, normalised_improvement=0.25, success=True,
                         message="ok")
    feedback = Plan.Feedback(progress=OptimisationProgress(task="folding", step=3, total_steps=10))
    # Through the C type support and back: the generated libraries load and agree with the Python types.
    for msg in (goal, result, feedback):
        assert deserialize_message(serialize_message(msg), type(msg)) == msg
    # The action's own services and feedback message exist, as rclpy.action needs them.
    assert Plan.Impl.SendGoalService.Request.get_fields_and_field_types()["goal"] == "dcubed_msgs/Plan_Goal"
    assert Plan.Impl.FeedbackMessage.get_fields_and_field_types()["feedback"] == "dcubed_msgs/Plan_Feedback"


def test_execute_trajectory_types():
    assert ExecuteTrajectory.Goal.get_fields_and_field_types() == {
        "trajectory": "trajectory_msgs/JointTrajectory", "path_tolerance": "double",
        "goal_tolerance": "double", "goal_time_tolerance": "builtin_interfaces/Duration"}
    assert ExecuteTrajectory.Result.get_fields_and_field_types() == {
        "error_code": "int32", "error_string": "string"}
    assert ExecuteTrajectory.Feedback.get_fields_and_field_types() == {
        "header": "std_msgs/Header", "joint_names": "sequence<string>", "desired": "sequence<double>",
        "actual": "sequence<double>", "error": "sequence<double>", "progress": "double"}
    R = ExecuteTrajectory.Result
    assert (R.SUCCESSFUL, R.INVALID_GOAL, R.INVALID_JOINTS, R.OLD_HEADER_TIMESTAMP, R.PATH_TOLERANCE_VIOLATED,
            R.GOAL_TOLERANCE_VIOLATED, R.HARDWARE_FAULT, R.CANCELLED) == (0, -1, -2, -3, -4, -5, -6, -7)


# --- a message from another process ----------------------------------------------------------------------

PROGRESS_PUBLISHER = r"""
import sys, time
import rclpy
from rclpy.node import Node
from dcubed_msgs.msg import OptimisationProgress

topic = sys.argv[1]
rclpy.init()
node = Node("progress_publisher")
pub = node.create_publisher(OptimisationProgress, topic, 10)
msg = OptimisationProgress(task="folding", method="dcubed", step=7, total_steps=50,
                           evaluations=1234567890123, best_cost=0.125, current_cost=0.25,
                           normalised_improvement=0.5, elapsed_s=12.75)
msg.header.frame_id = "planner"
msg.header.stamp.sec = 42
msg.header.stamp.nanosec = 7
deadline = time.monotonic() + 30.0          # never outlive a test that died
try:
    while rclpy.ok() and time.monotonic() < deadline:
        if pub.get_subscription_count() > 0:
            pub.publish(msg)
        time.sleep(0.05)
except Exception:                           # publishing after SIGTERM shut the context down
    pass
"""


def test_progress_message_between_processes(make_node, spin_until, python_child):
    topic = "/" + _unique("dcubed_test_progress")
    received = []
    node = make_node(_unique("progress_listener"))
    node.create_subscription(OptimisationProgress, topic, received.append, 10)

    child = python_child(PROGRESS_PUBLISHER, topic)
    assert spin_until(lambda: received or child.poll() is not None, timeout=20.0)
    assert received, f"no message; publisher exited {child.poll()}:\n{child.output()}"
    assert "XMLPARSER" not in child.output(), "conftest's Fast DDS profile did not load"

    msg = received[0]
    assert (msg.header.frame_id, msg.header.stamp.sec, msg.header.stamp.nanosec) == ("planner", 42, 7)
    assert (msg.task, msg.method) == ("folding", "dcubed")
    assert (msg.step, msg.total_steps, msg.evaluations) == (7, 50, 1234567890123)
    assert (msg.best_cost, msg.current_cost, msg.normalised_improvement, msg.elapsed_s) == (
        0.125, 0.25, 0.5, 12.75)


# --- an ExecuteTrajectory action served by another process ------------------------------------------------

EXECUTE_SERVER = r"""
import sys, time
import rclpy
from rclpy.action import ActionServer
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from dcubed_msgs.action import ExecuteTrajectory

action_name = sys.argv[1]
R = ExecuteTrajectory.Result
rclpy.init()
node = Node("fake_leap_driver")


def execute(goal_handle):
    traj = goal_handle.request.trajectory
    if not traj.points:
        goal_handle.abort()
        return R(error_code=R.INVALID_GOAL, error_string="trajectory has no points")
    if not traj.joint_names or any(len(p.positions) != len(traj.joint_names) for p in traj.points):
        goal_handle.abort()
        return R(error_code=R.INVALID_JOINTS, error_string="positions do not match joint_names")
    # Feedback is a plain topic: wait (bounded) until the client's feedback subscription is matched.
    deadline = time.monotonic() + 5.0
    while node.count_subscribers(action_name + "/_action/feedback") == 0 and time.monotonic() < deadline:
        time.sleep(0.01)
    for i, point in enumerate(traj.points):
        fb = ExecuteTrajectory.Feedback()
        fb.header.stamp = node.get_clock().now().to_msg()
        fb.joint_names = list(traj.joint_names)
        fb.desired = list(point.positions)
        fb.actual = [q - 0.001 for q in point.positions]
        fb.error = [d - a for d, a in zip(fb.desired, fb.actual)]
        fb.progress = (i + 1) / len(traj.points)
        goal_handle.publish_feedback(fb)
        time.sleep(0.05)
    goal_handle.succeed()
    return R(error_code=R.SUCCESSFUL, error_string="")


server = ActionServer(node, ExecuteTrajectory, action_name, execute)
executor = MultiThreadedExecutor()
executor.add_node(node)
deadline = time.monotonic() + 60.0          # never outlive a test that died
try:
    while rclpy.ok() and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.1)
except (KeyboardInterrupt, ExternalShutdownException):
    pass
"""


@pytest.fixture
def execute_client(make_node, spin_until, python_child):
    """An ActionClient in this process for an ExecuteTrajectory server running in a child process."""
    from rclpy.action import ActionClient

    action_name = "/" + _unique("dcubed_test") + "/execute_trajectory"
    node = make_node(_unique("execute_client"))
    client = ActionClient(node, ExecuteTrajectory, action_name)
    child = python_child(EXECUTE_SERVER, action_name)
    assert spin_until(settled_or_exited(client, child), timeout=20.0)
    assert client.server_is_ready(), f"no action server; child exited {child.poll()}:\n{child.output()}"
    yield client
    client.destroy()


def test_a_client_sends_only_once_the_server_has_been_ready_a_while(make_node, spin_until, python_child):
    """ServersSettled (what the demo waits on before its first goal) is false without a server, and turns
    true only its settle time after the server is first seen."""
    import time

    from rclpy.action import ActionClient

    action_name = "/" + _unique("dcubed_test") + "/execute_trajectory"
    client = ActionClient(make_node(_unique("settle_client")), ExecuteTrajectory, action_name)
    settled = ServersSettled(client, settle_s=0.5)
    assert not spin_until(settled, timeout=0.5)
    child = python_child(EXECUTE_SERVER, action_name)
    assert spin_until(lambda: client.server_is_ready() or child.poll() is not None, timeout=20.0), child.output()
    seen = time.monotonic()
    assert not settled()
    assert spin_until(settled, timeout=5.0)
    assert time.monotonic() - seen >= 0.5  # the wait began at the call after `seen`
    client.destroy()


def _execute(client, spin_until, goal):
    """Send ``goal``; return (goal accepted, final status, result, the goal's feedback list). A goal whose
    response was lost (nodes/discovery.py) is sent again: the fake server runs both, harmlessly."""
    messages = []
    sent = send_goal_until_answered(spin_until, client, goal, feedback_callback=messages.append)
    assert sent is not None, "goal was not answered in 3 tries"
    handle = sent.result()

    def feedback():
        return [m.feedback for m in messages if bytes(m.goal_id.uuid) == bytes(handle.goal_id.uuid)]

    if not handle.accepted:
        return False, None, None, feedback()
    done = handle.get_result_async()
    assert spin_until(done.done, timeout=15.0), "no result"
    return True, done.result().status, done.result().result, feedback()


def test_execute_trajectory_round_trip(execute_client, spin_until):
    from action_msgs.msg import GoalStatus

    names = ["if_mcp", "if_rot", "if_pip", "if_dip"]
    positions = [[0.1 * i + 0.01 * j for j in range(4)] for i in range(1, 5)]
    goal = ExecuteTrajectory.Goal(goal_tolerance=0.05, trajectory=JointTrajectory(joint_names=names, points=[
        JointTrajectoryPoint(positions=p, time_from_start=Duration(sec=0, nanosec=50_000_000 * (i + 1)))
        for i, p in enumerate(positions)]))

    accepted, status, result, feedback = _execute(execute_client, spin_until, goal)

    assert accepted
    assert status == GoalStatus.STATUS_SUCCEEDED
    assert result.error_code == ExecuteTrajectory.Result.SUCCESSFUL
    assert result.error_string == ""
    # Feedback messages are not guaranteed to all arrive before the result; the server waits for the
    # subscription to be matched, so in practice all 4 do. Two are required.
    assert len(feedback) >= 2
    for fb in feedback:
        assert list(fb.joint_names) == names
        assert list(fb.desired) in positions
        assert fb.actual.tolist() == pytest.approx([q - 0.001 for q in fb.desired])
        assert fb.error.tolist() == pytest.approx([0.001] * 4)
    progress = [fb.progress for fb in feedback]
    assert progress == sorted(progress) and 0.0 < progress[0] and progress[-1] <= 1.0
    if len(feedback) == len(positions):
        assert progress == [0.25, 0.5, 0.75, 1.0]
        assert [list(fb.desired) for fb in feedback] == positions


def test_execute_trajectory_rejects_empty_trajectory(execute_client, spin_until):
    from action_msgs.msg import GoalStatus

    goal = ExecuteTrajectory.Goal(trajectory=JointTrajectory(joint_names=["if_mcp"], points=[]))

    accepted, status, result, feedback = _execute(execute_client, spin_until, goal)

    assert accepted
    assert status == GoalStatus.STATUS_ABORTED
    assert result.error_code == ExecuteTrajectory.Result.INVALID_GOAL
    assert "no points" in result.error_string
    assert feedback == []
