"""The planner node over DDS: a start-up plan reaches a late subscriber on the latched topic with progress
on the way, a Plan action goal is optimised and can be cancelled, and the run's files are written.

The child planner runs the real optimisation (flip task, quick profile) with a tiny budget: 2 samples.
"""
import json
import signal

import pytest
from rclpy.action import ActionClient
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from trajectory_msgs.msg import JointTrajectory

from dcubed_msgs.action import Plan
from dcubed_msgs.msg import OptimisationProgress
from dcubed_ros.hand import JOINT_NAMES

CHILD = "import sys; from dcubed_ros.nodes.planner import main; sys.exit(main(sys.argv[1:]))"


@pytest.mark.slow
def test_planner_plans_on_start_publishes_latched_and_serves_cancellable_plans(python_child, make_node,
                                                                               spin_until, tmp_path):
    child = python_child(CHILD, "--task", "flip", "--goal-index", "2", "--samples", "2", "--budget", "3",
                         "--output-dir", str(tmp_path), "--ros-args", "-p", "render_video:=false",
                         "-p", "arch:=cpu")
    node = make_node("planner_test")
    progress, trajectories, feedback = [], [], []
    node.create_subscription(OptimisationProgress, "/dcubed/progress", progress.append, 10)
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    assert spin_until(lambda: progress or child.poll() is not None, timeout=240), child.output()
    # subscribe to the trajectory only now: the latched topic still delivers the plan
    assert spin_until(lambda: node.count_publishers("/dcubed/trajectory") > 0, timeout=30)
    node.create_subscription(JointTrajectory, "/dcubed/trajectory", trajectories.append, latched)
    assert spin_until(lambda: trajectories, timeout=240), child.output()
    traj = trajectories[0]
    assert progress[0].task == "flip" and progress[0].method == "dcubed" and progress[0].evaluations == 3
    assert list(traj.joint_names[:16]) == list(JOINT_NAMES) and traj.joint_names[16] == "base_x"
    assert len(traj.points) == 151 and all(len(p.positions) == 22 for p in traj.points)
    times = [p.time_from_start.sec + 1e-9 * p.time_from_start.nanosec for p in traj.points]
    assert times[0] == 0 and all(b > a for a, b in zip(times, times[1:])) and times[-1] == pytest.approx(7.5)
    runs = list(tmp_path.iterdir())
    assert len(runs) == 1
    summary = json.loads((runs[0] / "summary.json").read_text())
    assert summary["evaluations"] == 3 and 0.0 <= summary["normalised_improvement"] <= 1.0
    assert (runs[0] / "actions.npy").is_file() and (runs[0] / "curve.png").is_file()

    # a Plan goal of 3 reverse steps, cancelled after its first feedback
    client = ActionClient(node, Plan, "/dcubed/plan")
    assert client.wait_for_server(timeout_sec=20)
    goal = Plan.Goal(task="flip", goal_index=1, method="dcubed", profile="quick", seed=3, budget=9)
    future = client.send_goal_async(goal, feedback_callback=lambda f: feedback.append(f.feedback.progress))
    assert spin_until(lambda: future.done(), timeout=30)
    handle = future.result()
    assert handle.accepted
    assert spin_until(lambda: feedback, timeout=240), child.output()
    handle.cancel_goal_async()
    result_future = handle.get_result_async()
    assert spin_until(lambda: result_future.done(), timeout=240), child.output()
    result = result_future.result().result
    assert not result.success and "cancelled" in result.message
    assert feedback[0].step == 1 and feedback[0].total_steps == 3
    assert len(feedback) < 3, "cancel stops within one diffusion step"
    child.send_signal(signal.SIGINT)
    assert child.wait(timeout=30) == 0, child.output()
