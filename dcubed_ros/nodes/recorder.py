"""recorder node: logs ROS 2 topics to an MCAP file.

A thin shell over ``dcubed_ros.logs``: parameters -> ``RunWriter``; one ``raw=True`` subscription per
topic (the CDR bytes as they came off the wire go into the file unchanged), with a QoS that matches the
topic's publishers (transient local where they all offer it, so a recorder started after the planner
still gets the latched /dcubed/trajectory; best effort if any publisher is best effort).
"""
import argparse
import sys
import threading

DESCRIPTION = (
    "Record ROS 2 topics (by default the planner's /dcubed/trajectory and /dcubed/progress and the "
    "hand's /leap_hand/joint_states and /leap_hand/cmd) to an MCAP file in the ROS 2 profile "
    "(ros2msg schemas, CDR messages as received), readable by rosbag2, mcap and rosbags. "
    "Files go to <output_dir>/<run_name>/<file_stem>_<n>.mcap and rotate by size or duration. "
    "SIGINT/SIGTERM finish the file; a crash leaves it readable up to its last chunk. "
    "Parameters: config/recorder.yaml (pass with --ros-args --params-file)."
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="recorder", description=DESCRIPTION)
    parser.add_argument("--output-dir", help="folder for the run folders (parameter 'output_dir')")
    parser.add_argument("--run-dir", help="record into this folder exactly (parameter 'run_dir')")
    parser.add_argument("topics", nargs="*", help="topics to record, each TOPIC or TOPIC=pkg/msg/Type "
                                                  "(parameters 'topics' and 'types')")
    return parser


def _defaults() -> dict:
    from dcubed_ros.config import load_yaml

    return load_yaml("recorder.yaml")["recorder"]["ros__parameters"]


def make_node(overrides=None, context=None):
    """Build the recorder node (opens the first file). The class is defined here so that rclpy is
    imported only where it is needed."""
    from pathlib import Path

    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.event_handler import SubscriptionEventCallbacks

    from dcubed_ros.logs import RunWriter, default_run_name, message_class, normalize_type
    from dcubed_ros.logs import qos as qos_mod
    from dcubed_ros.nodes import parameters

    class Recorder(Node):
        def __init__(self):
            super().__init__("recorder", context=context,
                             parameter_overrides=[Parameter(k, value=v) for k, v in (overrides or {}).items()])
            p = parameters.declare(self, _defaults())  # a ParameterError before any file is opened
            self.p = p
            topics = [str(t) for t in (p["topics"] or []) if str(t)]
            types = [str(t) for t in (p["types"] or [])]
            d = _defaults()
            if len(types) != len(topics):
                if types != [str(t) for t in d["types"]]:
                    raise ValueError(f"parameter 'types' has {len(types)} entries for {len(topics)} topics "
                                     "(one per topic, '' = found on the graph)")
                types = [""] * len(topics)  # topics overridden, types left at their defaults
            # The default topics' types are known even when not given (subscribed before any publisher).
            known = dict(zip(d["topics"], d["types"]))
            types = [ty or known.get(t, "") for t, ty in zip(topics, types)]
            self.wanted = {t: (normalize_type(ty) if ty else "") for t, ty in zip(topics, types)}
            self.latched = set(p["latched_topics"] or [])
            if p["run_dir"]:
                folder = Path(p["run_dir"])
            else:
                folder = Path(p["output_dir"]) / (p["run_name"] or default_run_name())
            self._report_cut_off_logs([Path(p["output_dir"])] + ([folder.parent] if p["run_dir"] else []))
            meta = {k: p[k] for k in ("task", "goal", "method") if str(p[k])}
            meta["topics"] = " ".join(topics)
            self.writer = RunWriter(folder, stem=p["file_stem"], run_metadata=meta, max_bytes=int(p["max_bytes"]),
                                    max_duration_s=float(p["max_duration_s"]),
                                    flush_interval_s=float(p["flush_interval_s"]), chunk_size=int(p["chunk_size"]),
                                    compression=str(p["compression"]))
            self.subs = {}
            self.guessed = {}
            self.counts = {}
            self._files_logged = 1
            self.lock = threading.Lock()
            self.get_logger().info(f"recording {', '.join(topics) or 'nothing'} to {self.writer.paths[0]}")
            self._discover()
            self.create_timer(float(p["discovery_period_s"]), self._discover)
            self.create_timer(0.1, self._tick)

        def _report_cut_off_logs(self, folders):
            """Say which earlier logs a killed recorder left without their footer, and the command that
            rewrites them complete (the readers a user opens them with refuse them as they are)."""
            from dcubed_ros.logs.recover import cut_off_logs

            found = sorted({f for folder in folders if folder.is_dir() for f in cut_off_logs(folder)})
            for path in found[:5]:
                self.get_logger().warning(f"{path} was cut off (a recorder killed while writing it): "
                                          f"`dcubed log recover {path}` rewrites what is readable into a complete log")
            if len(found) > 5:
                self.get_logger().warning(f"... and {len(found) - 5} more cut-off logs under "
                                          f"{', '.join(str(f) for f in folders)}")

        def _discover(self):
            """Subscribe to each wanted topic as soon as its type is known (parameter, or the graph)."""
            for topic in [t for t in self.guessed if self.subs.get(t) is not None]:
                self._check_guess(topic)
            pending = [t for t in self.wanted if t not in self.subs]
            if not pending:
                return
            graph = dict(self.get_topic_names_and_types())
            for topic in pending:
                msg_type = self.wanted[topic]
                seen = graph.get(topic, [])
                if not msg_type:
                    if not seen:
                        continue
                    if len(seen) > 1:
                        self.get_logger().warning(f"{topic} has several types {seen}; recording {seen[0]}")
                    msg_type = normalize_type(seen[0])
                offered = [qos_mod.from_rclpy(i.qos_profile) for i in self.get_publishers_info_by_topic(topic)]
                default = qos_mod.profile("reliable", "transient_local" if topic in self.latched else "volatile",
                                          int(self.p["depth"]))
                chosen = qos_mod.merged(offered, default)
                if offered:
                    chosen["depth"] = max(chosen["depth"], int(self.p["depth"]))
                else:
                    self.guessed[topic] = (msg_type, chosen)  # no publisher yet: checked when one comes
                self._subscribe(topic, msg_type, chosen, offered or [default])

        def _check_guess(self, topic):
            """A topic subscribed before it had publishers: once they come, subscribe again if the QoS
            guessed does not match theirs (best effort publisher, or a volatile one on a latched topic)."""
            offered = [qos_mod.from_rclpy(i.qos_profile) for i in self.get_publishers_info_by_topic(topic)]
            if not offered:
                return
            msg_type, guess = self.guessed.pop(topic)
            if not qos_mod.incompatible(guess, offered):
                return
            fits = qos_mod.merged(offered, guess)
            fits["depth"] = max(fits["depth"], int(self.p["depth"]))
            self.destroy_subscription(self.subs.pop(topic))
            self.get_logger().info(f"{topic}: its publishers offer {fits['reliability']}, {fits['durability']}; "
                                   "subscribing again to match")
            self._subscribe(topic, msg_type, fits, offered)

        def _subscribe(self, topic, msg_type, chosen, offered):
            try:
                cls = message_class(msg_type)
                self.writer.add_topic(topic, msg_type, offered_qos=offered)
            except Exception as e:  # noqa: BLE001 (unknown type: say so, keep recording the others)
                self.get_logger().error(f"cannot record {topic} ({msg_type}): {e}")
                self.subs[topic] = None
                return

            def on_message(data, info, topic=topic):
                now = self.get_clock().now().nanoseconds
                with self.lock:
                    self.writer.write(topic, data, now, info.get("source_timestamp") or now)
                self.counts[topic] = self.counts.get(topic, 0) + 1

            def on_incompatible(event, topic=topic):
                self.get_logger().warning(f"{topic}: a publisher offers a QoS incompatible with the recorder's "
                                          f"({chosen['reliability']}, {chosen['durability']}); its messages are "
                                          "not recorded", throttle_duration_sec=5.0)

            self.subs[topic] = self.create_subscription(
                cls, topic, on_message, qos_mod.to_rclpy(chosen), raw=True,
                event_callbacks=SubscriptionEventCallbacks(incompatible_qos=on_incompatible))
            self.get_logger().info(f"subscribed to {topic} ({msg_type}, {chosen['reliability']}, "
                                   f"{chosen['durability']})")

        def _tick(self):
            with self.lock:
                self.writer.tick()
            if len(self.writer.paths) != self._files_logged:
                self._files_logged = len(self.writer.paths)
                self.get_logger().info(f"now recording to {self.writer.paths[-1]}")

        def close(self):
            with self.lock:
                self.writer.close()
            total = sum(self.counts.values())
            self.get_logger().info(f"closed {', '.join(str(p) for p in self.writer.paths)}: {total} messages ("
                                   + ", ".join(f"{t} {n}" for t, n in sorted(self.counts.items())) + ")")

    return Recorder()


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    # ROS arguments (--ros-args ...) are not ours: split them off before argparse sees them (its
    # positional topics would swallow "name:=value").
    cut = argv.index("--ros-args") if "--ros-args" in argv else len(argv)
    args, rest = build_parser().parse_known_args(argv[:cut])
    rest += argv[cut:]
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from dcubed_ros.nodes import lifecycle

    overrides = {}
    if args.output_dir:
        overrides["output_dir"] = args.output_dir
    if args.run_dir:
        overrides["run_dir"] = args.run_dir
    if args.topics:
        overrides["topics"] = [t.split("=", 1)[0] for t in args.topics]
        overrides["types"] = [t.split("=", 1)[1] if "=" in t else "" for t in args.topics]
    stop = lifecycle.init("recorder", rest)  # the file is finished before the ROS context goes
    try:
        node = make_node(overrides)
    except (ValueError, OSError) as e:
        print(f"recorder: {e}", file=sys.stderr)
        rclpy.try_shutdown()
        return 1
    # messages already delivered to the subscriptions are taken (drain) before the file is closed
    lifecycle.spin(node, stop, SingleThreadedExecutor(), finish=node.close, drain_s=0.2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
