"""The planner node over DDS: a start-up plan reaches a late subscriber on the latched topic with progress
on the way, a Plan action goal is optimised and can be cancelled, and the run's files are written.

The child planner runs the real optimisation (quick profile) with a tiny budget: 2 samples.
"""
import json
import re
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from rclpy.action import ActionClient
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from trajectory_msgs.msg import JointTrajectory, MultiDOFJointTrajectory

from dcubed_msgs.action import Plan
from dcubed_msgs.msg import OptimisationProgress
from dcubed_ros.hand import JOINT_NAMES
from dcubed_ros.nodes.discovery import ServersSettled

from action_goals import send_goal_until_answered, settled_or_exited

CHILD = "import sys; from dcubed_ros.nodes.planner import main; sys.exit(main(sys.argv[1:]))"


@pytest.mark.slow
def test_planner_plans_on_start_publishes_latched_and_serves_cancellable_plans(python_child, make_node,
                                                                               spin_until, tmp_path):
    child = python_child(CHILD, "--task", "folding", "--goal-index", "2", "--samples", "2", "--budget", "2",
                         "--output-dir", str(tmp_path), "--ros-args", "-p", "render_video:=false",
                         "-p", "arch:=cpu")
    node = make_node("planner_test")
    progress, trajectories, feedback, wrist = [], [], [], []
    node.create_subscription(OptimisationProgress, "/dcubed/progress", progress.append, 10)
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    assert spin_until(lambda: progress or child.poll() is not None, timeout=240), child.output()
    # subscribe to the trajectory only now: the latched topic still delivers the plan
    assert spin_until(lambda: node.count_publishers("/dcubed/trajectory") > 0, timeout=30)
    node.create_subscription(JointTrajectory, "/dcubed/trajectory", trajectories.append, latched)
    node.create_subscription(MultiDOFJointTrajectory, "/dcubed/wrist_path", wrist.append, latched)
    assert spin_until(lambda: trajectories and wrist, timeout=240), child.output()
    traj = trajectories[0]
    assert progress[0].task == "folding" and progress[0].method == "dcubed" and progress[0].evaluations == 2
    assert list(traj.joint_names[:16]) == list(JOINT_NAMES) and traj.joint_names[16] == "base_x"
    assert len(traj.points) == 151 and all(len(p.positions) == 22 for p in traj.points)
    # the base is free: the wrist's timed path, for an arm under the hand, is the trajectory's base columns
    (path,) = wrist
    assert list(path.joint_names) == ["wrist"] and path.header.frame_id == "task" and len(path.points) == 151
    for p, q in zip(path.points, traj.points):
        tf = p.transforms[0]
        assert [tf.translation.x, tf.translation.y, tf.translation.z] == pytest.approx(list(q.positions[16:19]))
        assert p.time_from_start == q.time_from_start
    quat = np.array([[t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w] for t in
                     (p.transforms[0] for p in path.points)])
    assert np.allclose(np.linalg.norm(quat, axis=1), 1.0)
    angle = 2 * np.arctan2(np.linalg.norm(quat[:, :3], axis=1), quat[:, 3])
    assert angle == pytest.approx(np.linalg.norm([q.positions[19:22] for q in traj.points], axis=1), abs=1e-6)
    times = [p.time_from_start.sec + 1e-9 * p.time_from_start.nanosec for p in traj.points]
    assert times[0] == 0 and all(b > a for a, b in zip(times, times[1:])) and times[-1] == pytest.approx(7.5)
    runs = list(tmp_path.iterdir())
    assert len(runs) == 1
    summary = json.loads((runs[0] / "summary.json").read_text())
    assert summary["evaluations"] == 2 and 0.0 <= summary["normalised_improvement"] <= 1.0
    assert (runs[0] / "actions.npy").is_file() and (runs[0] / "curve.png").is_file()

    # a Plan goal of 3 reverse steps, cancelled after its first feedback
    client = ActionClient(node, Plan, "/dcubed/plan")
    assert spin_until(ServersSettled(client), timeout=20)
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


def _gone(pid: int) -> bool:
    """The process has ended (a zombie nobody reaps counts as ended)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except FileNotFoundError:
        return True


def _wait_output(child, pattern, timeout):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if m := re.search(pattern, child.output()):
            return m
        assert child.poll() is None, child.output()
        time.sleep(0.05)
    raise AssertionError(f"no {pattern!r} in {timeout} s:\n{child.output()}")


def test_plan_goals_that_cannot_run_are_rejected_at_goal_time_with_the_demo_message(python_child, make_node,
                                                                                  spin_until, tmp_path):
    from dcubed_ros.optim.planning import InvalidRequest, PlanRequest, check_request

    # samples comes from the planner's parameter: -1 makes an otherwise good goal invalid
    child = python_child(CHILD, "--no-plan-on-start", "--samples", "-1", "--output-dir", str(tmp_path))
    node = make_node("planner_goal_test")
    client = ActionClient(node, Plan, "/dcubed/plan")
    assert spin_until(settled_or_exited(client, child), timeout=60), child.output()
    goals = [Plan.Goal(task="nope"), Plan.Goal(task="flip", goal_index=99), Plan.Goal(task="flip", goal_index=-1),
             Plan.Goal(task="flip", method="nope"), Plan.Goal(task="flip", profile="nope"),
             Plan.Goal(task="flip", budget=-1), Plan.Goal(task="rope", base="fixed"),
             Plan.Goal(task="flip", base="tilted"), Plan.Goal(task="flip", goal_index=2)]
    for goal in goals:
        req = PlanRequest(goal.task, goal.goal_index, goal.method or "dcubed", goal.profile or "quick",
                          budget=goal.budget, samples=-1, base=goal.base or "free")
        with pytest.raises(InvalidRequest) as e:
            check_request(req)
        # a rejected goal is idempotent: sent again if its response was lost (send_goal_until_answered)
        future = send_goal_until_answered(spin_until, client, goal)
        assert future is not None, f"no goal response to {goal} in 3 tries:\n{child.output()}"
        assert not future.result().accepted
        # rclpy's goal response has no text: the planner's log has the message `dcubed demo` prints
        _wait_output(child, re.escape(f"Plan goal rejected: {e.value}"), timeout=5)
    assert "planning in process" not in child.output()
    assert child.poll() is None, "the planner goes on serving"


def test_a_start_up_plan_that_cannot_run_ends_an_exit_after_plan_planner_with_the_reason(python_child, tmp_path):
    """--exit-after-plan with a typo (or an out-of-range coupled_hands) exits non-zero at once, saying why:
    a script waiting for the planner to finish must not wait for a plan that will never come."""
    for args, reason in ((["--task", "nope"], "unknown task 'nope'"),
                         (["--task", "bun", "--coupled-hands", "1.5"], "coupled_hands is a share")):
        child = python_child(CHILD, *args, "--exit-after-plan", "--output-dir", str(tmp_path))
        assert child.wait(timeout=60) == 1, child.output()
        assert "no plan to publish" in child.output() and reason in child.output()
    assert not list(tmp_path.iterdir()), "nothing was planned, nothing written"


def test_a_plan_process_ends_with_its_planner_when_the_planner_is_killed(python_child, tmp_path):
    child = python_child(CHILD, "--task", "flip", "--goal-index", "2", "--samples", "2", "--budget", "30",
                         "--output-dir", str(tmp_path), "--ros-args", "-p", "arch:=cpu")
    pid = int(_wait_output(child, r"planning in process (\d+)", timeout=120).group(1))
    time.sleep(3.0)  # into its start-up: loading the skills, compiling the simulator
    assert not _gone(pid)
    child.send_signal(signal.SIGKILL)
    killed = time.monotonic()
    while not _gone(pid) and time.monotonic() - killed < 10:
        time.sleep(0.05)
    assert _gone(pid), "the plan process outlived its planner"
    print(f"plan process gone {time.monotonic() - killed:.2f} s after its planner's SIGKILL")
    assert not list(tmp_path.rglob("summary.json"))


def test_a_planner_stopped_during_a_plan_goal_exits_at_once_and_its_plan_process_with_it(python_child, make_node,
                                                                                        spin_until, tmp_path):
    child = python_child(CHILD, "--no-plan-on-start", "--samples", "2", "--output-dir", str(tmp_path),
                         "--ros-args", "-p", "arch:=cpu")
    node = make_node("planner_stop_test")
    client = ActionClient(node, Plan, "/dcubed/plan")
    assert spin_until(settled_or_exited(client, child), timeout=60), child.output()
    future = client.send_goal_async(Plan.Goal(task="flip", goal_index=2, budget=30))
    assert spin_until(future.done, timeout=10) and future.result().accepted
    pid = int(_wait_output(child, r"planning in process (\d+)", timeout=60).group(1))
    child.send_signal(signal.SIGTERM)  # the planner alone, as a launcher stops it: not its process group
    stopped = time.monotonic()
    assert child.wait(timeout=30) == 0, child.output()
    took = time.monotonic() - stopped
    while not _gone(pid) and time.monotonic() - stopped < 10:
        time.sleep(0.05)
    assert took < 10 and _gone(pid), f"planner exited after {took:.1f} s; plan process gone: {_gone(pid)}"
    print(f"planner exited {took:.2f} s after SIGTERM, its plan process with it")


def test_a_goal_imported_from_a_mesh_is_planned_through_the_plan_action(python_child, make_node, spin_until,
                                                                        tmp_path, monkeypatch):
    """`dcubed goals import` a mesh, then a Plan goal names it: the plan is optimised against that shape. A goal
    cloud with NaN, or a name and a cloud at once, is rejected at goal time with the reason in the log."""
    import trimesh
    from sensor_msgs.msg import PointCloud2, PointField

    from dcubed_ros import cli

    monkeypatch.setenv("DCUBED_DATA_DIR", str(tmp_path / "data"))
    trimesh.creation.icosphere(subdivisions=2, radius=40.0).export(tmp_path / "ball.stl")  # mm
    assert cli.main(["goals", "import", str(tmp_path / "ball.stl"), "--task", "folding", "--name", "ball",
                     "--scale", "0.001"]) == 0
    child = python_child(CHILD, "--no-plan-on-start", "--samples", "2", "--output-dir", str(tmp_path / "runs"),
                         "--ros-args", "-p", "render_video:=false", "-p", "arch:=cpu")
    node = make_node("planner_user_goal_test")
    client = ActionClient(node, Plan, "/dcubed/plan")
    assert spin_until(settled_or_exited(client, child), timeout=60), child.output()
    nan = np.full((200, 3), np.nan, np.float32)
    fields = [PointField(name=n, offset=4 * i, datatype=PointField.FLOAT32, count=1) for i, n in enumerate("xyz")]
    cloud = PointCloud2(height=1, width=200, fields=fields, point_step=12, row_step=2400, data=nan.tobytes())
    for goal, reason in ((Plan.Goal(task="folding", goal_cloud=cloud), "NaN"),
                         (Plan.Goal(task="folding", goal_name="ball", goal_cloud=cloud), "not both")):
        future = send_goal_until_answered(spin_until, client, goal)
        assert future is not None and not future.result().accepted
        _wait_output(child, f"Plan goal rejected: .*{reason}", timeout=5)
    future = client.send_goal_async(Plan.Goal(task="folding", goal_name="ball", budget=2))
    assert spin_until(future.done, timeout=30) and future.result().accepted
    result_future = future.result().get_result_async()
    assert spin_until(result_future.done, timeout=300), child.output()
    result = result_future.result().result
    assert result.success, result.message
    (run,) = (tmp_path / "runs").iterdir()
    assert run.name.endswith("-folding-ball")
    summary = json.loads((run / "summary.json").read_text())
    assert summary["request"]["goal_name"] == "ball" and summary["evaluations"] == 2
    # the plan was scored against the ball, not against a stored goal of the task
    from dcubed_ros.optim.cost import ShapeCost
    from dcubed_ros.sim import user_goals
    from dcubed_ros.sim.tasks import build_scene, get_task

    start = build_scene(get_task("folding"), "quick").particles
    d0 = float(ShapeCost(user_goals.load_named_goal("folding", "ball"), len(start)).metric(start))
    assert summary["d0"] == pytest.approx(d0, rel=1e-4)
    child.send_signal(signal.SIGINT)
    assert child.wait(timeout=30) == 0, child.output()
