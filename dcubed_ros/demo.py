"""The main job: the whole node graph, for real, in separate processes.

    planner (D-Cubed, quick profile) <--Plan-- this job --ExecuteTrajectory--> leap_driver (simulated bus)
    recorder <-- /dcubed/trajectory, /dcubed/progress, /leap_hand/joint_states, /leap_hand/cmd

The job checks its request before any node starts (InvalidRequest), asks the planner for the plan (the Plan
action), has the driver execute it (its action result says whether the hand followed it), stops the nodes
cleanly, and leaves everything under one run folder: the MCAP log, the planner's files (rollout video,
optimisation curve, actions, trajectory), each node's log and a summary.json. With a system ROS the nodes
start through `ros2 run`, otherwise from this Python environment.

It fails fast and says why: while it waits it watches every stage, and a node that exits, a plan that
fails, a plan later than its deadline (`plan_deadline_s`), an execution that ends with an error code or a
SIGINT/SIGTERM stops the other nodes (each cleans up: the planner drops its plan, the driver holds, the
recorder closes its file) and ends the job with summary["failure"] saying what failed and where its log is.
"""
from __future__ import annotations

import ctypes
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

NODES = ("recorder", "leap_driver", "planner")
EXIT_FAILED, EXIT_INTERRUPTED = 1, 130
RESULT_CODES = ("INVALID_GOAL", "INVALID_JOINTS", "OLD_HEADER_TIMESTAMP", "PATH_TOLERANCE_VIOLATED",
                "GOAL_TOLERANCE_VIOLATED", "HARDWARE_FAULT", "CANCELLED")  # ExecuteTrajectory's error codes


class Failure(Exception):
    """A stage of the job failed: which stage, what happened, the log that says more, the exit status."""

    def __init__(self, stage: str, message: str, log: Path | None = None, exit_code: int = EXIT_FAILED,
                 detail: str = ""):
        super().__init__(message)
        self.stage, self.message, self.log, self.exit_code, self.detail = stage, message, log, exit_code, detail

    def as_dict(self) -> dict:
        return {"stage": self.stage, "message": self.message, "log": None if self.log is None else str(self.log),
                "exit_code": self.exit_code, "detail": self.detail}


def plan_deadline_s(req) -> float:
    """How long the job waits for the trajectory, from its start: the planner's `deadline_base_s` (start-up)
    plus `deadline_per_rollout_s` for every rollout the request may spend (config/planner.yaml)."""
    from .config import load_yaml
    from .optim.planning import rollout_budget

    p = load_yaml("planner.yaml")["planner"]["ros__parameters"]
    return float(p["deadline_base_s"]) + float(p["deadline_per_rollout_s"]) * rollout_budget(req)


def node_command(name: str) -> list[str]:
    if shutil.which("ros2") and os.environ.get("AMENT_PREFIX_PATH") and not os.environ.get("DCUBED_NO_ROS2_RUN"):
        return ["ros2", "run", "dcubed_ros", name]
    return [sys.executable, "-m", f"dcubed_ros.nodes.{name}"]


def _end_with_parent():
    """In a node's process before exec: SIGTERM it when the job dies, however (Linux; a node cleans up on
    SIGTERM as on SIGINT), so a killed job leaves no node behind."""
    try:
        ctypes.CDLL(None).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def how_it_ended(returncode: int) -> str:
    if returncode < 0:
        try:
            return f"was killed by {signal.Signals(-returncode).name}"
        except ValueError:
            return f"was killed by signal {-returncode}"
    return f"exited with status {returncode}"


class Graph:
    """The node processes of one run, each logging to <run>/logs/<node>.log, each in a process group of its
    own so that a Ctrl-C in the terminal reaches the job alone and the job stops the nodes in its own way."""

    def __init__(self, run_dir: Path):
        self.run_dir, self.procs, self.logs = run_dir, {}, {}
        (run_dir / "logs").mkdir(parents=True, exist_ok=True)

    def log_path(self, name: str) -> Path:
        return self.run_dir / "logs" / f"{name}.log"

    def start(self, name: str, args: list[str]):
        log = open(self.log_path(name), "w")
        self.logs[name] = log
        self.procs[name] = subprocess.Popen(node_command(name) + args, stdout=log, stderr=subprocess.STDOUT,
                                            stdin=subprocess.DEVNULL, start_new_session=True,
                                            preexec_fn=_end_with_parent if sys.platform == "linux" else None)

    def check_alive(self, stage: str):
        """Raise Failure when a node has ended: none of them ends by itself while the job runs."""
        for name, p in self.procs.items():
            if p.poll() is not None:
                tail = "".join(self.log_path(name).read_text(errors="replace").splitlines(True)[-12:])
                raise Failure(stage, f"{name} {how_it_ended(p.returncode)}", self.log_path(name), detail=tail)

    def stop_all(self, timeout: float = 10.0):
        """SIGINT every node at once (its whole process group: `ros2 run` and the node alike), so each does its
        own clean-up in parallel; a node still running after `timeout` is killed."""
        for p in self.procs.values():
            if p.poll() is None:
                _signal_group(p, signal.SIGINT)
        deadline = time.monotonic() + timeout
        for p in self.procs.values():
            try:
                p.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                _signal_group(p, signal.SIGKILL)
                p.wait()
        for log in self.logs.values():
            log.close()


def _signal_group(p: subprocess.Popen, sig):
    try:
        os.killpg(p.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


class _Signals:
    """SIGINT/SIGTERM set a flag the job's loops check (instead of rclpy's handler, which tears the context
    down under them and ends in an ExternalShutdownException), for the whole job, its summary included; the
    previous handlers come back at exit."""

    def __init__(self):
        self.received = None
        self.previous = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self.previous[sig] = signal.signal(sig, self._on_signal)
        return self

    def _on_signal(self, signum, frame):
        self.received = self.received or signal.Signals(signum).name

    def __exit__(self, *exc):
        for sig, handler in self.previous.items():
            signal.signal(sig, handler)


def score_execution(req, log_dir, started_ns: int) -> dict:
    """The execution as the simulator scores it: the recorded joint states at the plan's points
    (replay_sim.executed_trajectory), turned back into actions and rolled out in the plan's task and base."""
    from .logs.replay_sim import executed_trajectory
    from .optim.planning import actions_from_trajectory, resolve_goal
    from .optim.problem import Problem

    names, _, positions = executed_trajectory(log_dir, started_ns)
    actions = actions_from_trajectory(req.task, req.profile, names, positions, req.base)
    prob = Problem(req.task, req.goal_index, req.profile, n_envs=1, arch=req.arch, base=req.base,
                   goal=resolve_goal(req))
    try:
        final = prob.rollout(actions[None])[0]
        return {"executed_improvement": float(prob.improvement(final)), "executed_final_distance": float(prob.metric(final))}
    finally:
        prob.close()


def run_demo(task="folding", goal_index=0, profile="quick", budget=0, samples=0, out="runs", arch="",
             timeout_s=0.0, log=print, method="dcubed", path_tolerance=0.0, base="free") -> dict:
    """Run the job; returns its summary (also written to <run>/summary.json), with "failure" when it failed.

    Raises InvalidRequest, before anything starts, for a request the planner could not run. `timeout_s`
    replaces the plan's deadline (0: plan_deadline_s); `path_tolerance` (rad, 0 = none) is the execution's;
    `base` "fixed" plans with the wrist held (what the LEAP hand executes is then all of the plan).
    """
    from .optim.planning import PlanRequest, check_request

    req = check_request(PlanRequest(task, goal_index, method, profile, 0, budget, arch or None, samples or None,
                                    base))
    deadline_s = float(timeout_s) or plan_deadline_s(req)
    with _Signals() as signals:
        t0 = time.monotonic()
        run_dir = Path(out) / time.strftime(f"demo-%Y%m%d-%H%M%S-{task}-{goal_index}")
        graph = Graph(run_dir)
        summary = {"task": task, "goal_index": goal_index, "method": method, "profile": profile,
                   "run_dir": str(run_dir), "plan_deadline_s": deadline_s}
        log(f"run folder: {run_dir}")
        try:
            graph.start("recorder", ["--ros-args", "-p", f"run_dir:={run_dir / 'log'}", "-p", f"task:={task}",
                                     "-p", f"goal:='{goal_index}'", "-p", f"method:={method}"])
            graph.start("leap_driver", ["--port", "sim:", "--ros-args", "-p", "execute_topic_trajectories:=false"])
            graph.start("planner", ["--no-plan-on-start", "--task", task, "--goal-index", str(goal_index),
                                    "--method", method, "--profile", profile, "--budget", str(budget),
                                    "--samples", str(samples), "--output-dir", str(run_dir)]
                        + (["--ros-args", "-p", f"arch:={arch}"] if arch else []))  # rcl refuses "arch:="
            summary["pids"] = {n: p.pid for n, p in graph.procs.items()}
            log("nodes: " + ", ".join(f"{n} (pid {p.pid})" for n, p in graph.procs.items())
                + f"; their logs in {run_dir / 'logs'}")
            summary.update(_drive(graph, req, t0, deadline_s, path_tolerance, signals, log))
        except Failure as f:
            summary["failure"] = f.as_dict() | {"after_s": round(time.monotonic() - t0, 2)}
        finally:
            graph.stop_all()
        plans = sorted(p for p in run_dir.glob("*/summary.json") if p.parent.name != "log"
                       and not p.parent.name.endswith(".partial"))
        if plans:
            plan = json.loads(plans[-1].read_text())
            summary["plan"] = {k: plan[k] for k in ("normalised_improvement", "d0", "final_distance", "evaluations",
                                                    "elapsed_s", "files")}
        summary["mcap"] = [str(p) for p in sorted(run_dir.rglob("*.mcap"))]
        if "failure" not in summary and "execution" in summary:
            summary["execution"].update(score_execution(req, run_dir / "log", summary["execution"]["started_ns"]))
            log(f"executed: normalised improvement {summary['execution']['executed_improvement']:.3f} of the "
                f"recorded joint states replayed in the simulator (the plan: "
                f"{summary.get('plan', {}).get('normalised_improvement', float('nan')):.3f})")
        summary["exit_codes"] = {n: p.returncode for n, p in graph.procs.items()}
        (run_dir / "summary.json").write_text(json.dumps(summary, indent=1))
        log(f"summary: {run_dir / 'summary.json'}")
        return summary


def _progress_bar(req):
    """A terminal progress bar over the plan's rollout budget (None when stdout is not a terminal: the
    feedback is logged as lines then, which read well in a log file)."""
    import sys

    if not sys.stdout.isatty():
        return None
    from tqdm import tqdm

    from .optim.planning import rollout_budget

    return tqdm(total=rollout_budget(req), desc="planning", unit="rollout", dynamic_ncols=True)


def _drive(graph: Graph, req, t0: float, deadline_s: float, path_tolerance: float, signals, log) -> dict:
    """Plan, then execute, watching the nodes, the deadline and the signals all along; raises Failure."""
    import rclpy
    from rclpy.action import ActionClient
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    from dcubed_msgs.action import ExecuteTrajectory, Plan

    from .nodes.discovery import ServersSettled

    context = Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("dcubed_demo", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    stage = "start"

    def wait(done, until: float, late: str, late_log: Path):
        while not done():
            executor.spin_once(timeout_sec=0.1)
            if signals.received:
                raise Failure(stage, f"interrupted by {signals.received}", exit_code=EXIT_INTERRUPTED)
            graph.check_alive(stage)
            if time.monotonic() > until:
                raise Failure(stage, late, late_log)

    def call(client, goal, until: float, late: str, late_log: Path, refused: str, feedback=None):
        """Send an action goal and wait, watching everything, for its result; raises Failure if it is refused."""
        sent = client.send_goal_async(goal, feedback_callback=feedback)
        wait(sent.done, until, late, late_log)
        if not sent.result().accepted:
            raise Failure(stage, refused, late_log)
        result = sent.result().get_result_async()
        wait(result.done, until, late, late_log)
        return result.result().result

    plan_until = t0 + deadline_s
    late_plan = (f"no trajectory within {deadline_s:.0f} s of the start (the deadline for {req.method} on "
                 f"{req.task} goal {req.goal_index}; dcubed demo --plan-timeout sets another)")
    planner_log, driver_log = graph.log_path("planner"), graph.log_path("leap_driver")
    try:
        planner = ActionClient(node, Plan, "/dcubed/plan")
        driver = ActionClient(node, ExecuteTrajectory, "/leap_hand/execute_trajectory")
        wait(ServersSettled(planner, driver), plan_until, late_plan, planner_log)  # (nodes/discovery.py: why)

        stage = "plan"
        log(f"planning {req.task} goal {req.goal_index} ({req.method}, {req.profile} profile; deadline "
            f"{deadline_s:.0f} s) ...")

        bar = _progress_bar(req)

        def on_feedback(fb):
            m = fb.feedback.progress
            if bar is None:
                log(f"  step {m.step}/{m.total_steps}: {m.evaluations} rollouts, best cost {m.best_cost:.4f}, "
                    f"{m.elapsed_s:.0f} s")
            else:
                bar.update(m.evaluations - bar.n)
                bar.set_postfix_str(f"step {m.step}/{m.total_steps}, best cost {m.best_cost:.4f}")

        goal = Plan.Goal(task=req.task, goal_index=req.goal_index, method=req.method, profile=req.profile,
                         seed=req.seed, budget=req.budget, base=req.base)
        try:
            plan = call(planner, goal, plan_until, late_plan, planner_log,
                        "the planner rejected the goal (its log says why)", on_feedback)
        finally:
            if bar is not None:
                bar.close()
        if not plan.success:
            raise Failure(stage, f"the plan failed: {plan.message}", planner_log)
        traj = plan.trajectory
        log(f"plan received: {len(traj.points)} points, normalised improvement {plan.normalised_improvement:.3f}; "
            "executing on the simulated LEAP hand")

        stage = "execute"
        traj.header.stamp.sec, traj.header.stamp.nanosec = 0, 0  # start now, however long the plan took
        end = traj.points[-1].time_from_start if traj.points else None
        duration = end.sec + 1e-9 * end.nanosec if end else 0.0
        until = time.monotonic() + duration + 60.0
        late = f"the execution of a {duration:.1f} s trajectory did not end within {duration + 60:.0f} s"
        started_ns = time.time_ns()  # the driver's joint states are stamped on this clock
        res = call(driver, ExecuteTrajectory.Goal(trajectory=traj, path_tolerance=float(path_tolerance)), until,
                   late, driver_log, "the driver rejected the trajectory (its log says why)")
        execution = {"error_code": int(res.error_code), "error_string": res.error_string, "started_ns": started_ns}
        if res.error_code != 0:
            name = next((n for n in RESULT_CODES if getattr(ExecuteTrajectory.Result, n) == res.error_code), "?")
            raise Failure(stage, f"the execution ended with error code {res.error_code} ({name}): "
                                 f"{res.error_string}", driver_log)
        log("executed: the hand followed the plan (error_code 0)")
        settle = time.monotonic() + 0.5  # let the recorder take the last joint states
        wait(lambda: time.monotonic() > settle, settle + 5.0, "", driver_log)
        return {"execution": execution}
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
