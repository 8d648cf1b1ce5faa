"""planner node: runs a D-Cubed optimisation and publishes the open-loop trajectory.

A thin shell over ``dcubed_ros.optim.planning``: one worker thread runs every plan (the one at start-up
when ``plan_on_start`` is set, and each ``dcubed_msgs/Plan`` action goal), each in a fresh process of its
own (``optim.plan_process``: the simulator's native library does not survive many plans in one process,
and a crash there must not take the node down); progress goes to /dcubed/progress and the action
feedback, the result to /dcubed/trajectory (transient local, so a driver started later still receives it)
and to the action result, and the run's files to ``output_dir``.
"""
import argparse
import queue
import sys
import threading
import time
from pathlib import Path

DESCRIPTION = (
    "Run a D-Cubed trajectory optimisation (latent diffusion skills + cross-entropy selection against "
    "the batched MPM simulator) for a task and goal, then publish the open-loop "
    "trajectory_msgs/JointTrajectory on /dcubed/trajectory (transient local, so a driver that starts "
    "later still receives it) and optimisation progress on /dcubed/progress; serves the dcubed_msgs/Plan "
    "action on /dcubed/plan (cancel stops the optimisation after the current diffusion step). "
    "Parameters: config/planner.yaml (pass with --ros-args --params-file); the options below override them."
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="planner", description=DESCRIPTION)
    parser.add_argument("--task", help="task name, e.g. folding (parameter 'task')")
    parser.add_argument("--goal-index", type=int, help="index of the goal shape (parameter 'goal_index')")
    parser.add_argument("--method", help="dcubed, an ablation (dcubed_raw, dcubed_grad, dcubed_strided), a baseline (mppi, skill_mppi, diffusion_es, ldm_guidance, grad_opt) or hold_still (no motion) (parameter 'method')")
    parser.add_argument("--profile", help="quick (CPU) or paper (GPU) (parameter 'profile')")
    parser.add_argument("--budget", type=int, help="simulator rollouts, 0 = profile default (parameter 'budget')")
    parser.add_argument("--samples", type=int, help="D-Cubed candidates per step, 0 = profile default")
    parser.add_argument("--coupled-hands", type=float,
                        help="two-hand tasks (Bun, Rope, Dumpling): the share in [0, 1] of candidates whose hands "
                             "move by one mirrored skill trajectory; -1 = the profile's (quick: 0.5 for D-Cubed, "
                             "Diffusion-ES and MPPI, 0 for skill-MPPI) (parameter 'coupled_hands')")
    parser.add_argument("--base", choices=["free", "fixed"],
                        help="free: the task's action space, the wrist's path on /dcubed/wrist_path; fixed: the "
                             "wrist held, fingers only, what a LEAP hand without an arm executes (parameter 'base')")
    parser.add_argument("--output-dir", help="folder for the run files (parameter 'output_dir')")
    parser.add_argument("--no-plan-on-start", action="store_true", help="wait for a Plan action goal instead")
    parser.add_argument("--exit-after-plan", action="store_true",
                        help="exit once the start-up plan is published and `linger_s` has passed")
    return parser


def _defaults() -> dict:
    from dcubed_ros.config import load_yaml

    return load_yaml("planner.yaml")["planner"]["ros__parameters"]


def make_node(overrides=None):
    from builtin_interfaces.msg import Duration
    from rclpy.action import ActionServer, CancelResponse, GoalResponse
    from rclpy.callback_groups import ReentrantCallbackGroup
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from geometry_msgs.msg import Transform
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint, MultiDOFJointTrajectory, \
        MultiDOFJointTrajectoryPoint

    from dcubed_msgs.action import Plan as PlanAction
    from dcubed_msgs.msg import OptimisationProgress
    from dcubed_ros.nodes import parameters
    from dcubed_ros.optim.plan_process import plan_in_subprocess
    from dcubed_ros.optim.planning import InvalidRequest, PlanRequest, check_request, wrist_paths
    from dcubed_ros.sim.user_goals import GoalError, cloud_from_pointcloud2

    class Job:
        """One optimisation for the worker: its request, how to report, and how to cancel it."""

        def __init__(self, request, on_progress=None):
            self.request, self.on_progress = request, on_progress
            self.cancel = threading.Event()
            self.done = threading.Event()
            self.plan, self.error, self.message, self.trajectory = None, None, None, None

    class Planner(Node):
        def __init__(self):
            super().__init__("planner")
            defaults = _defaults()
            defaults.update(overrides or {})
            self.p = parameters.declare(self, defaults)  # a ParameterError before anything starts
            latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                 durability=DurabilityPolicy.TRANSIENT_LOCAL)
            self.traj_pub = self.create_publisher(JointTrajectory, self.p["trajectory_topic"], latched)
            self.progress_pub = self.create_publisher(OptimisationProgress, self.p["progress_topic"], 10)
            self.wrist_pub = self.create_publisher(MultiDOFJointTrajectory, self.p["wrist_path_topic"], latched)
            self.jobs: "queue.Queue[Job]" = queue.Queue()
            self.current: Job | None = None
            self.published = threading.Event()
            self.stopping = threading.Event()
            self.worker = threading.Thread(target=self._work, name="planner-worker", daemon=True)
            self.worker.start()
            self.action = ActionServer(self, PlanAction, self.p["action_name"], execute_callback=self._execute,
                                       goal_callback=self._on_goal,
                                       cancel_callback=self._on_cancel, callback_group=ReentrantCallbackGroup())
            self.startup = Job(self._request_from(None)) if self.p["plan_on_start"] else None
            if self.startup is not None:
                self.jobs.put(self.startup)
            self.get_logger().info(f"planner up: task {self.p['task']} goal {self.p['goal_index']} "
                                   f"({self.p['method']}, {self.p['profile']} profile)")

        # ------------------------------------------------------------------ requests
        def _request_from(self, goal):
            p = self.p
            coupled = None if float(p["coupled_hands"]) == -1.0 else float(p["coupled_hands"])  # -1: the profile's
            if goal is None:
                return PlanRequest(p["task"], int(p["goal_index"]), p["method"], p["profile"], int(p["seed"]),
                                   int(p["budget"]), p["arch"] or None, int(p["samples"]) or None, p["base"],
                                   coupled_hands=coupled)
            return PlanRequest(goal.task or p["task"], int(goal.goal_index), goal.method or p["method"],
                               goal.profile or p["profile"], int(goal.seed), int(goal.budget) or int(p["budget"]),
                               p["arch"] or None, int(p["samples"]) or None, goal.base or p["base"],
                               goal.goal_name, cloud_from_pointcloud2(goal.goal_cloud), coupled)

        # ------------------------------------------------------------------ worker (one plan at a time)
        def _work(self):
            while True:
                job = self.jobs.get()
                if job is None:
                    return
                self.current = job
                try:
                    self._run(job)
                except Exception as e:  # a bad request or a failed optimisation must not kill the node
                    job.error = f"{type(e).__name__}: {e}"
                    self.get_logger().error(f"plan failed: {job.error}")
                finally:
                    self.current = None
                    job.done.set()

        def _run(self, job):
            req, t0 = check_request(job.request), time.perf_counter()  # a bad start-up request fails here
            self.get_logger().info(f"planning {req.task} goal {req.goal_index} with {req.method}")

            def progress(rec):
                msg = OptimisationProgress()
                msg.header.stamp = self.get_clock().now().to_msg()
                msg.task, msg.method = req.task, req.method
                msg.step, msg.total_steps = int(rec.step), int(rec.total_steps)
                # rollouts charged, to the nearest whole one (a screening rollout is charged a fraction)
                msg.evaluations, msg.best_cost, msg.current_cost = round(rec.evaluations), rec.best_cost, rec.current_cost
                msg.normalised_improvement = float(rec.improvement)  # in-loop estimate; the result has the metric
                msg.elapsed_s = time.perf_counter() - t0
                self.progress_pub.publish(msg)
                if job.on_progress:
                    job.on_progress(msg)

            out = Path(self.p["output_dir"]) / time.strftime(f"%Y%m%d-%H%M%S-{req.task}-{req.goal_name or req.goal_index}")
            plan, files = plan_in_subprocess(
                req, out, float(self.p["step_duration_s"]), bool(self.p["render_video"]), progress=progress,
                should_stop=job.cancel.is_set, on_start=lambda pid: self.get_logger().info(f"planning in process {pid}"))
            job.plan, job.message = plan, (f"{'cancelled' if plan.cancelled else 'done'}: normalised improvement "
                                           f"{plan.improvement:.3f} after {plan.evaluations:g} rollouts; files in {out}")
            job.trajectory = self._trajectory_msg(plan)
            if not plan.cancelled:
                wrist = self._wrist_msg(plan, job.trajectory.header.stamp)
                if wrist is not None:  # base free: the wrist's path first, for an arm to follow beside the hand
                    self.wrist_pub.publish(wrist)
                self.traj_pub.publish(job.trajectory)
                self.published.set()
            self.get_logger().info(job.message + f" ({', '.join(p.name for p in files.values())})")

        def _trajectory_msg(self, plan):
            msg = JointTrajectory()
            msg.header.stamp = self.get_clock().now().to_msg()
            msg.joint_names = list(plan.joint_names)
            dt = float(self.p["step_duration_s"])
            for i, row in enumerate(plan.positions):
                t = i * dt
                point = JointTrajectoryPoint(positions=[float(v) for v in row])
                point.time_from_start = Duration(sec=int(t), nanosec=int(round((t - int(t)) * 1e9)))
                msg.points.append(point)
            return msg

        def _wrist_msg(self, plan, stamp):
            """The wrists' timed paths (planning.wrist_paths) as one MultiDOFJointTrajectory in the task
            frame, a transform per wrist per env step; None when the base was fixed."""
            paths = wrist_paths(plan.joint_names, plan.positions)
            if not paths:
                return None
            msg = MultiDOFJointTrajectory()
            msg.header.stamp, msg.header.frame_id = stamp, "task"
            msg.joint_names = list(paths)
            dt = float(self.p["step_duration_s"])
            for i in range(len(plan.positions)):
                point = MultiDOFJointTrajectoryPoint()
                for translation, rotation in paths.values():
                    tf = Transform()
                    tf.translation.x, tf.translation.y, tf.translation.z = (float(v) for v in translation[i])
                    tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = (float(v) for v in rotation[i])
                    point.transforms.append(tf)
                t = i * dt
                point.time_from_start = Duration(sec=int(t), nanosec=int(round((t - int(t)) * 1e9)))
                msg.points.append(point)
            return msg

        # ------------------------------------------------------------------ the Plan action
        def _on_goal(self, goal):
            """Reject a goal that cannot run (check_request) before it is queued. rclpy's goal response
            carries no text, so the reason goes to the log (and /rosout), worded as `dcubed demo` words it."""
            try:
                check_request(self._request_from(goal))
            except (InvalidRequest, GoalError) as e:
                self.get_logger().error(f"Plan goal rejected: {e}")
                return GoalResponse.REJECT
            return GoalResponse.ACCEPT

        def _on_cancel(self, goal_handle):
            return CancelResponse.ACCEPT

        def _execute(self, goal_handle):
            job = Job(self._request_from(goal_handle.request),
                      on_progress=lambda m: goal_handle.publish_feedback(PlanAction.Feedback(progress=m)))
            self.jobs.put(job)
            while not job.done.wait(0.1):
                if goal_handle.is_cancel_requested:
                    job.cancel.set()
                if self.stopping.is_set():  # the executor's shutdown waits for this callback: do not keep it
                    job.error = job.error or "the planner was stopped during the plan"
                    break
            result = PlanAction.Result()
            if job.error or job.plan is None:
                result.success, result.message = False, job.error or "the planner stopped before the plan ended"
                goal_handle.abort()
                return result
            result.trajectory = job.trajectory
            result.final_cost = job.plan.final_distance
            result.normalised_improvement = job.plan.improvement
            result.message = job.message
            if job.plan.cancelled or goal_handle.is_cancel_requested:
                result.success = False
                goal_handle.canceled()
            else:
                result.success = True
                goal_handle.succeed()
            return result

        def shutdown(self):
            """Stop at once: the plan is cancelled, a goal waiting for it is aborted, and the plan process,
            a child of this one, ends with it (plan_process)."""
            self.stopping.set()
            if self.current is not None:
                self.current.cancel.set()
            self.jobs.put(None)

    return Planner()


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    # parse_known_args: ROS arguments (--ros-args ...) are not ours to reject.
    args, rest = build_parser().parse_known_args(argv)
    import rclpy
    from rclpy.executors import MultiThreadedExecutor

    from dcubed_ros.nodes import lifecycle
    from dcubed_ros.nodes.parameters import ParameterError

    overrides = {k: v for k, v in {"task": args.task, "goal_index": args.goal_index, "method": args.method,
                                   "profile": args.profile, "budget": args.budget, "samples": args.samples,
                                   "coupled_hands": args.coupled_hands, "base": args.base,
                                   "output_dir": args.output_dir}.items() if v is not None}
    if args.no_plan_on_start:
        overrides["plan_on_start"] = False
    stop = lifecycle.init("planner", rest)  # a running optimisation is cancelled before ROS goes
    try:
        node = make_node(overrides)
    except ParameterError as e:
        print(f"planner: {e}", file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    published_at, failed = None, None

    def done():  # --exit-after-plan: leave once the plan has been up (latched) for linger_s, or has failed
        nonlocal published_at, failed
        if not args.exit_after_plan:
            return False
        startup = node.startup
        if startup is not None and startup.done.is_set() and not node.published.is_set():
            failed = startup.error or "the start-up plan was cancelled"
            return True  # nothing will be published: waiting would hang whoever runs us
        if not node.published.is_set():
            return False
        published_at = published_at or time.monotonic()
        return time.monotonic() - published_at > float(node.p["linger_s"])

    lifecycle.spin(node, stop, MultiThreadedExecutor(num_threads=4), finish=node.shutdown, until=done)
    if failed:
        print(f"planner: no plan to publish ({failed}); exiting (--exit-after-plan)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
