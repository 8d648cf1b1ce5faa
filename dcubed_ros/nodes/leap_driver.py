"""leap_driver node: streams joint trajectories to the LEAP hand's Dynamixel bus.

A thin shell over ``dcubed_ros.bus``: parameters -> ``HandConfig``, messages -> ``validate_trajectory``,
``HandController`` callbacks -> topics, the action and diagnostics.
"""
import argparse
import logging
import sys

DESCRIPTION = (
    "Drive a LEAP hand: execute trajectory_msgs/JointTrajectory from /dcubed/trajectory (and the "
    "ExecuteTrajectory action) by streaming position goals to the hand's 16 Dynamixel motors "
    "(Protocol 2.0), take direct commands on /leap_hand/cmd and publish /leap_hand/joint_states. "
    "The bus is a real serial port (--port /dev/ttyUSB0) or the simulated bus (--port sim:). "
    "Parameters: config/leap_driver.yaml (pass with --ros-args --params-file)."
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="leap_driver", description=DESCRIPTION)
    parser.add_argument("--port", help="serial port such as /dev/ttyUSB0, or sim: for the simulated bus "
                                       "(parameter 'port')")
    parser.add_argument("--baudrate", type=int, help="bus baud rate (parameter 'baudrate')")
    return parser


def _defaults() -> dict:
    from dcubed_ros.config import load_yaml

    return load_yaml("leap_driver.yaml")["leap_driver"]["ros__parameters"]


class _RosLogHandler(logging.Handler):
    """Library log records (dcubed_ros.bus) to the node's ROS logger."""

    def __init__(self, logger):
        super().__init__()
        self.logger = logger

    def emit(self, record):
        msg = record.getMessage()
        if record.levelno >= logging.ERROR:
            self.logger.error(msg)
        elif record.levelno >= logging.WARNING:
            self.logger.warning(msg)
        else:
            self.logger.info(msg)


def make_node(overrides=None, context=None):
    """Build the driver node (connects to the hand). Kept as a function so the class is defined only
    where rclpy is importable."""
    import numpy as np
    from rclpy.action import ActionServer, CancelResponse, GoalResponse
    from rclpy.callback_groups import ReentrantCallbackGroup
    from rclpy.duration import Duration as _Duration
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from sensor_msgs.msg import JointState
    from std_srvs.srv import SetBool, Trigger
    from trajectory_msgs.msg import JointTrajectory

    from dcubed_msgs.action import ExecuteTrajectory
    from dcubed_ros.bus import streamer
    from dcubed_ros.bus.errors import BusError
    from dcubed_ros.bus.leap_client import HandConfig, LeapHandClient
    from dcubed_ros.bus.thermal import ThermalConfig
    from dcubed_ros.hand import JOINT_NAMES, NUM_JOINTS, joint_names
    from dcubed_ros.nodes import parameters

    Result = ExecuteTrajectory.Result
    LEVELS = {"ok": DiagnosticStatus.OK, "warn": DiagnosticStatus.WARN, "error": DiagnosticStatus.ERROR}

    class LeapDriver(Node):
        def __init__(self):
            super().__init__("leap_driver", context=context,
                             parameter_overrides=[Parameter(k, value=v) for k, v in (overrides or {}).items()])
            p = parameters.declare(self, _defaults())  # a ParameterError before the bus is opened
            self.p = p
            self.side = str(p["side"])
            self.names = joint_names(self.side)
            self._handler = _RosLogHandler(self.get_logger())
            logging.getLogger("dcubed_ros.bus").addHandler(self._handler)
            logging.getLogger("dcubed_ros.bus").setLevel(logging.INFO)

            config = HandConfig(port=str(p["port"]), baudrate=int(p["baudrate"]), kp=int(p["kp"]), ki=int(p["ki"]),
                                kd=int(p["kd"]), side_gain_scale=float(p["side_gain_scale"]),
                                current_limit_ma=int(p["current_limit_ma"]),
                                max_joint_speed=float(p["max_joint_speed_rad_s"]),
                                return_delay_us=int(p["return_delay_us"]), bus_watchdog_ms=int(p["bus_watchdog_ms"]),
                                latency_timer_ms=float(p["latency_timer_ms"]))
            self.client = LeapHandClient(config)
            self.get_logger().info(f"connecting to the LEAP hand on {config.port} at {config.baudrate} baud")
            self.client.start()
            self.controller = streamer.HandController(
                self.client, rate_hz=float(p["control_rate_hz"]), error_poll_hz=float(p["error_poll_hz"]),
                reconnect_period_s=float(p["reconnect_period_s"]),
                default_goal_tolerance=float(p["goal_tolerance_rad"]),
                default_goal_time_tolerance=float(p["goal_time_tolerance_s"]),
                summary_period_s=float(p["log_summary_period_s"]),
                thermal=ThermalConfig(poll_hz=float(p["temperature_poll_hz"]),
                                      warn_margin_c=float(p["temperature_warn_margin_c"]),
                                      derate_margin_c=float(p["temperature_derate_margin_c"]),
                                      derate_current_ma=int(p["temperature_derate_current_ma"]),
                                      hysteresis_c=float(p["temperature_hysteresis_c"])),
                on_state=self._on_state, on_status=self._on_status, on_done=self._on_done)

            group = ReentrantCallbackGroup()
            self.joint_pub = self.create_publisher(JointState, p["joint_states_topic"], 10)
            self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
            latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                 durability=DurabilityPolicy.TRANSIENT_LOCAL)
            self.create_subscription(JointTrajectory, p["trajectory_topic"], self._on_trajectory, latched,
                                     callback_group=group)
            self.create_subscription(JointState, p["cmd_topic"], self._on_cmd, 10, callback_group=group)
            prefix = str(p["service_prefix"]).rstrip("/")
            self.create_service(SetBool, prefix + "/torque", self._srv_torque, callback_group=group)
            self.create_service(Trigger, prefix + "/hold", self._srv_hold, callback_group=group)
            self.create_service(Trigger, prefix + "/reboot", self._srv_reboot, callback_group=group)
            self.action = ActionServer(self, ExecuteTrajectory, p["action_name"], self._execute,
                                       goal_callback=lambda goal: GoalResponse.ACCEPT,
                                       cancel_callback=lambda handle: CancelResponse.ACCEPT, callback_group=group)
            self.create_timer(1.0, self._publish_diagnostics, callback_group=group)
            self.controller.start()
            if p["move_home_on_start"]:
                self.controller.command(np.zeros(NUM_JOINTS))
            self.get_logger().info(f"streaming at {p['control_rate_hz']} Hz; joint states on {p['joint_states_topic']}")

        # --- messages -> library ----------------------------------------------------------------------

        def _plan(self, msg):
            times = [pt.time_from_start.sec + pt.time_from_start.nanosec * 1e-9 for pt in msg.points]
            positions = [list(pt.positions) for pt in msg.points]
            plan = streamer.validate_trajectory(list(msg.joint_names), times, positions, side=self.side,
                                                clamp=bool(self.p["clamp_out_of_limits"]),
                                                max_joint_speed=float(self.p["max_joint_speed_rad_s"]))
            for w in plan.warnings:
                self.get_logger().warning(w)
            return plan

        def _start_delay(self, msg) -> float:
            stamp = msg.header.stamp
            if stamp.sec == 0 and stamp.nanosec == 0:
                return 0.0
            now = self.get_clock().now().nanoseconds * 1e-9
            return stamp.sec + stamp.nanosec * 1e-9 - now

        def _on_trajectory(self, msg):
            if not self.p["execute_topic_trajectories"]:
                return
            try:
                plan = self._plan(msg)
            except streamer.TrajectoryRejected as e:
                self.get_logger().error(f"trajectory on {self.p['trajectory_topic']} rejected: {e.message}")
                return
            self.get_logger().info(f"executing a {plan.duration:.2f} s trajectory of {len(plan.times)} points "
                                   f"from {self.p['trajectory_topic']}")
            self.controller.execute(plan, start_delay=max(0.0, self._start_delay(msg)), source="topic")

        def _on_cmd(self, msg):
            names = list(msg.name) or list(self.names)
            if len(msg.position) != len(names):
                self.get_logger().error(f"{self.p['cmd_topic']}: {len(msg.position)} positions for {len(names)} names")
                return
            if sorted(n for n in names if n in self.names) != sorted(self.names):
                self.get_logger().error(f"{self.p['cmd_topic']}: needs all 16 joints of the hand ({self.side})")
                return
            q = np.array([msg.position[names.index(n)] for n in self.names])
            if not np.all(np.isfinite(q)):
                self.get_logger().error(f"{self.p['cmd_topic']}: non-finite position")
                return
            from dcubed_ros.hand import limit_violations

            bad = limit_violations(q)
            if bad:
                self.get_logger().warning(f"{self.p['cmd_topic']}: clamped to the joint limits: " + "; ".join(bad),
                                          throttle_duration_sec=1.0)
            self.controller.command(q)

        def _execute(self, goal_handle):
            req = goal_handle.request
            try:
                plan = self._plan(req.trajectory)
            except streamer.TrajectoryRejected as e:
                self.get_logger().error(f"trajectory goal rejected: {e.message}")
                goal_handle.abort()
                return Result(error_code=e.code, error_string=e.message)
            delay = self._start_delay(req.trajectory)
            if delay < -float(self.p["stale_stamp_tolerance_s"]):
                goal_handle.abort()
                return Result(error_code=Result.OLD_HEADER_TIMESTAMP,
                              error_string=f"header stamp is {-delay:.3f} s in the past")
            gtt = req.goal_time_tolerance.sec + req.goal_time_tolerance.nanosec * 1e-9
            exe = self.controller.execute(plan, req.path_tolerance, req.goal_tolerance, gtt, max(0.0, delay))
            seq = -1
            while not exe.wait(0.02):
                if goal_handle.is_cancel_requested:
                    self.controller.cancel(exe, "cancelled by the client")
                    break
                if exe.feedback_seq != seq and exe.desired is not None:
                    seq = exe.feedback_seq
                    fb = ExecuteTrajectory.Feedback()
                    fb.header.stamp = self.get_clock().now().to_msg()
                    fb.joint_names = list(self.names)
                    fb.desired = [float(v) for v in exe.desired]
                    fb.actual = [float(v) for v in exe.actual]
                    fb.error = [float(d - a) for d, a in zip(exe.desired, exe.actual)]
                    fb.progress = float(exe.progress)
                    goal_handle.publish_feedback(fb)
            exe.wait()
            if exe.code == streamer.SUCCESSFUL:
                goal_handle.succeed()
            elif exe.code == streamer.CANCELLED and goal_handle.is_cancel_requested:
                goal_handle.canceled()
            else:
                goal_handle.abort()
            return Result(error_code=int(exe.code), error_string=exe.message)

        # --- library -> messages ----------------------------------------------------------------------

        def _on_state(self, state):
            import time as _time

            msg = JointState()
            age_ns = int((_time.monotonic() - state.stamp) * 1e9)
            msg.header.stamp = (self.get_clock().now() - _Duration(nanoseconds=max(0, age_ns))).to_msg()
            msg.name = [self.names[i] for i in state.ids]
            msg.position = [float(v) for v in state.position]
            msg.velocity = [float(v) for v in state.velocity]
            msg.effort = [float(v) / 1000.0 for v in state.current]  # Present Current in A (no torque model)
            self.joint_pub.publish(msg)

        def _on_status(self, status):
            # The controller has logged the change in one line; diagnostics tell it at once too.
            self._publish_diagnostics()

        def _on_done(self, exe):
            if exe.source == "topic":
                text = "succeeded" if exe.code == streamer.SUCCESSFUL else f"ended with code {exe.code}: {exe.message}"
                (self.get_logger().info if exe.code == streamer.SUCCESSFUL else self.get_logger().warning)(
                    f"topic trajectory {text}")

        def _publish_diagnostics(self):
            import time as _time

            status = self.controller.status
            d = DiagnosticStatus(level=LEVELS.get(status.level, DiagnosticStatus.ERROR), name="leap_hand: bus",
                                 message=status.message, hardware_id=str(self.p["port"]))
            since = f"{_time.monotonic() - status.since:.1f}" if status.state in ("fault", "retrying") else ""
            d.values = [KeyValue(key="state", value=status.state),
                        KeyValue(key="fault_motors", value=" ".join(
                            f"{i}:{JOINT_NAMES[i]}" for i in status.fault_motors)),
                        KeyValue(key="fault_age_s", value=since),
                        KeyValue(key="recovery_tries", value=str(status.tries)),
                        KeyValue(key="fast_sync_read", value=str(self.client.fast_read))]
            arr = DiagnosticArray(status=[d, self._temperature_status()])
            arr.header.stamp = self.get_clock().now().to_msg()
            try:
                self.diag_pub.publish(arr)
            except Exception:  # noqa: BLE001 (context going down)
                pass

        def _temperature_status(self):
            guard = self.controller.thermal
            temps, limits = dict(guard.temperatures), self.client.temperature_limits
            if temps:
                hot = max(temps, key=temps.get)
                message = (f"hottest {JOINT_NAMES[hot]} (motor {hot}) {temps[hot]} degC, limit "
                           f"{limits.get(hot, '?')} degC")
                if guard.derated:
                    message += "; current cap lowered on motors " + ", ".join(map(str, sorted(guard.derated)))
            else:
                message = "no reading yet"
            d = DiagnosticStatus(level=LEVELS[guard.level()], name="leap_hand: temperature", message=message,
                                 hardware_id=str(self.p["port"]))
            d.values = [KeyValue(key=f"{i}:{JOINT_NAMES[i]}", value=f"{t} degC (limit {limits.get(i, '?')})"
                                 + (" derated" if i in guard.derated else ""))
                        for i, t in sorted(temps.items())]
            return d

        # --- services ---------------------------------------------------------------------------------

        def _srv_torque(self, request, response):
            try:
                self.controller.set_torque(bool(request.data))
                response.success, response.message = True, "torque " + ("on" if request.data else "off")
            except BusError as e:
                response.success, response.message = False, str(e)
            return response

        def _srv_hold(self, request, response):
            self.controller.hold()
            response.success, response.message = True, "holding position"
            return response

        def _srv_reboot(self, request, response):
            try:
                ids = self.controller.reboot_faulted()
                response.success = True
                response.message = ("rebooted motors " + ", ".join(map(str, ids))) if ids else "no motor in error"
            except BusError as e:
                response.success, response.message = False, str(e)
            return response

        def shutdown(self):
            release = bool(self.p["release_on_shutdown"])
            self.controller.stop(release=release)
            self.get_logger().info("stopped: " + ("torque off" if release else "holding position"))
            logging.getLogger("dcubed_ros.bus").removeHandler(self._handler)

    return LeapDriver()


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    # parse_known_args: ROS arguments (--ros-args ...) are not ours to reject.
    args, rest = build_parser().parse_known_args(argv)
    import rclpy
    from rclpy.executors import MultiThreadedExecutor

    from dcubed_ros.bus.errors import BusError
    from dcubed_ros.nodes import lifecycle
    from dcubed_ros.nodes.parameters import ParameterError

    overrides = {}
    if args.port:
        overrides["port"] = args.port
    if args.baudrate:
        overrides["baudrate"] = args.baudrate
    stop = lifecycle.init("leap_driver", rest)  # the control loop stops (the hand holds) before ROS goes
    try:
        node = make_node(overrides)
    except (BusError, ParameterError) as e:
        print(f"leap_driver: {e}", file=sys.stderr)
        rclpy.try_shutdown()
        return 2 if isinstance(e, ParameterError) else 1
    lifecycle.spin(node, stop, MultiThreadedExecutor(num_threads=4), finish=node.shutdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
