"""The main job: the whole node graph, for real, in separate processes.

    planner (D-Cubed, quick profile) --/dcubed/trajectory--> this job --ExecuteTrajectory--> leap_driver
                                                                            (simulated Dynamixel bus)
    recorder <-- /dcubed/trajectory, /dcubed/progress, /leap_hand/joint_states, /leap_hand/cmd

The job waits for the plan, has the driver execute it (its action result says whether the hand reached
it), stops the nodes cleanly, and leaves everything under one run folder: the MCAP log, the planner's files
(rollout video, optimisation curve, actions, trajectory) and a summary.json. With a system ROS the nodes
start through `ros2 run`, otherwise from this Python environment.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

NODES = ("recorder", "leap_driver", "planner")


def node_command(name: str) -> list[str]:
    if shutil.which("ros2") and os.environ.get("AMENT_PREFIX_PATH") and not os.environ.get("DCUBED_NO_ROS2_RUN"):
        return ["ros2", "run", "dcubed_ros", name]
    return [sys.executable, "-m", f"dcubed_ros.nodes.{name}"]


class Graph:
    """The node processes of one run, each logging to <run>/logs/<node>.log."""

    def __init__(self, run_dir: Path):
        self.run_dir, self.procs, self.logs = run_dir, {}, {}
        (run_dir / "logs").mkdir(parents=True, exist_ok=True)

    def start(self, name: str, args: list[str]):
        log = open(self.run_dir / "logs" / f"{name}.log", "w")
        self.logs[name] = log
        self.procs[name] = subprocess.Popen(node_command(name) + args, stdout=log, stderr=subprocess.STDOUT,
                                            stdin=subprocess.DEVNULL)

    def check_alive(self):
        for name, p in self.procs.items():
            if p.poll() is not None:
                raise RuntimeError(f"{name} exited with status {p.returncode}; see {self.run_dir}/logs/{name}.log:\n"
                                   + (self.run_dir / "logs" / f"{name}.log").read_text()[-2000:])

    def stop(self, name: str, timeout: float = 20.0) -> int | None:
        p = self.procs.get(name)
        if p is None or p.poll() is not None:
            return None if p is None else p.returncode
        p.send_signal(signal.SIGINT)
        try:
            return p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            return p.wait()

    def stop_all(self):
        for name in reversed(list(self.procs)):
            self.stop(name)
        for log in self.logs.values():
            log.close()


def run_demo(task="folding", goal_index=0, profile="quick", budget=0, samples=0, out="runs", arch="",
             timeout_s=3600.0, log=print) -> dict:
    import rclpy
    from rclpy.action import ActionClient
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from trajectory_msgs.msg import JointTrajectory

    from dcubed_msgs.action import ExecuteTrajectory
    from dcubed_msgs.msg import OptimisationProgress

    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    run_dir = Path(out) / time.strftime(f"demo-%Y%m%d-%H%M%S-{task}-{goal_index}")
    graph = Graph(run_dir)
    log(f"run folder: {run_dir}")
    graph.start("recorder", ["--ros-args", "-p", f"run_dir:={run_dir / 'log'}", "-p", f"task:={task}",
                             "-p", f"goal:='{goal_index}'", "-p", "method:=dcubed"])
    graph.start("leap_driver", ["--port", "sim:", "--ros-args", "-p", "execute_topic_trajectories:=false"])
    graph.start("planner", ["--task", task, "--goal-index", str(goal_index), "--profile", profile,
                            "--budget", str(budget), "--samples", str(samples), "--output-dir", str(run_dir)]
                + (["--ros-args", "-p", f"arch:={arch}"] if arch else []))  # rcl refuses an empty "arch:="
    rclpy.init()
    node = rclpy.create_node("dcubed_demo")
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    trajectories, progress = [], []
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    node.create_subscription(JointTrajectory, "/dcubed/trajectory", trajectories.append, latched)

    def on_progress(msg):
        progress.append(msg)
        log(f"  step {msg.step}/{msg.total_steps}: {msg.evaluations} rollouts, best cost {msg.best_cost:.4f}, "
            f"{msg.elapsed_s:.0f} s")

    node.create_subscription(OptimisationProgress, "/dcubed/progress", on_progress, 10)
    summary = {"task": task, "goal_index": goal_index, "profile": profile, "run_dir": str(run_dir)}
    try:
        log(f"planning {task} goal {goal_index} ({profile} profile) ...")
        deadline = time.monotonic() + timeout_s
        while not trajectories:
            executor.spin_once(timeout_sec=0.2)
            graph.check_alive()
            if time.monotonic() > deadline:
                raise TimeoutError(f"no plan after {timeout_s:.0f} s")
        traj = trajectories[0]
        log(f"plan received: {len(traj.points)} points; executing on the simulated LEAP hand")
        client = ActionClient(node, ExecuteTrajectory, "/leap_hand/execute_trajectory")
        if not client.wait_for_server(timeout_sec=30):
            raise RuntimeError("the leap_driver's ExecuteTrajectory action did not come up")
        future = client.send_goal_async(ExecuteTrajectory.Goal(trajectory=traj))
        while not future.done():
            executor.spin_once(timeout_sec=0.1)
        handle = future.result()
        if not handle.accepted:
            raise RuntimeError("the driver rejected the plan")
        result_future = handle.get_result_async()
        while not result_future.done():
            executor.spin_once(timeout_sec=0.1)
            graph.check_alive()
        result = result_future.result().result
        summary["execution"] = {"error_code": int(result.error_code), "error_string": result.error_string}
        log(f"executed: error_code {result.error_code} ({result.error_string or 'ok'})")
        time.sleep(0.5)  # let the recorder take the last joint states
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
        graph.stop_all()
    plans = sorted(run_dir.glob("*/summary.json"))
    if plans:
        plan = json.loads(plans[-1].read_text())
        summary["plan"] = {k: plan[k] for k in ("normalised_improvement", "d0", "final_distance", "evaluations",
                                                "elapsed_s", "files")}
    summary["mcap"] = [str(p) for p in sorted(run_dir.rglob("*.mcap"))]
    summary["exit_codes"] = {n: p.returncode for n, p in graph.procs.items()}
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=1))
    log(f"summary: {run_dir / 'summary.json'}")
    return summary
