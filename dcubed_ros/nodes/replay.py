"""replay node: republishes an MCAP log.

A thin shell over ``dcubed_ros.logs``: the log is checked first (a truncated or corrupt file is a clear
error and exit code 1, before any ROS set-up), then ``Player`` publishes the recorded CDR bytes as they
are (``Publisher.publish(bytes)``) on publishers with the recorded QoS (transient local where the
recording's publishers offered it, so a hand driver started later still gets /dcubed/trajectory).
"""
import argparse
import signal
import sys
import threading
import time

DESCRIPTION = (
    "Replay an MCAP log written by the recorder (or rosbag2): republish its messages on their original "
    "topics with their original types and timing, scaled by --rate, optionally looping and limited to "
    "some topics. Parameters: config/replay.yaml (pass with --ros-args --params-file)."
)
EXIT_BAD_LOG = 1
EXIT_USAGE = 2


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="replay", description=DESCRIPTION)
    parser.add_argument("log", nargs="?", help="the .mcap file to replay (parameter 'file')")
    parser.add_argument("--rate", type=float, help="playback speed factor (parameter 'rate')")
    parser.add_argument("--loop", action="store_true", help="start again at the end (parameter 'loop')")
    parser.add_argument("--topics", nargs="+", metavar="TOPIC",
                        help="republish only these topics (parameter 'topics')")
    parser.add_argument("--salvage", action="store_true",
                        help="replay what is readable of a truncated or corrupt log (parameter 'salvage')")
    return parser


def _defaults() -> dict:
    from dcubed_ros.config import load_yaml

    return load_yaml("replay.yaml")["replay"]["ros__parameters"]


def make_node(overrides=None, context=None):
    """The replay node (parameters declared); ``node.open(reader)`` makes one publisher per replayed topic
    of ``reader`` (a ``LogReader``)."""
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from dcubed_ros.logs import message_class
    from dcubed_ros.logs import qos as qos_mod
    from dcubed_ros.nodes import parameters

    class Replay(Node):
        def __init__(self):
            super().__init__("replay", context=context,
                             parameter_overrides=[Parameter(k, value=v) for k, v in (overrides or {}).items()])
            self.p = parameters.declare(self, _defaults())
            self.publishers_ = {}

        def open(self, reader, topics):
            latched = set(self.p["latched_topics"] or [])
            infos = reader.topics()
            for topic in topics:
                info = infos[topic]
                default = qos_mod.profile("reliable", "transient_local" if topic in latched else "volatile", 100)
                chosen = qos_mod.merged(qos_mod.load(info.offered_qos), default)
                if chosen["durability"] == "volatile":
                    chosen["depth"] = max(chosen["depth"], 100)
                self.publishers_[topic] = self.create_publisher(message_class(info.type), topic,
                                                                qos_mod.to_rclpy(chosen))

        def wait_for_subscribers(self, timeout: float, stop) -> bool:
            deadline = time.monotonic() + timeout
            while not stop.is_set() and time.monotonic() < deadline:
                if all(p.get_subscription_count() > 0 for p in self.publishers_.values()):
                    return True
                stop.wait(0.02)
            return False

        def publish(self, msg):
            self.publishers_[msg.topic].publish(msg.data)

    return Replay()


def _open(path, salvage):
    """The checked log (every record read once, CRCs included); LogError if it is damaged."""
    from dcubed_ros.logs import open_log

    reader = open_log(path, salvage=salvage)  # a file, or a bag / run folder of files
    reader.check()
    if reader.problem:
        print(f"replay: {reader.path}: {reader.problem}; replaying what is readable", file=sys.stderr)
    return reader


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    # ROS arguments (--ros-args ...) are not ours: split them off before argparse sees them.
    cut = argv.index("--ros-args") if "--ros-args" in argv else len(argv)
    args, rest = build_parser().parse_known_args(argv[:cut])
    rest += argv[cut:]
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())

    from dcubed_ros.logs import LogError, MessageDefinitionError
    from dcubed_ros.logs.replay import Player

    overrides = {}
    if args.log:
        overrides["file"] = args.log
    if args.rate is not None:
        overrides["rate"] = float(args.rate)
    if args.loop:
        overrides["loop"] = True
    if args.topics:
        overrides["topics"] = list(args.topics)
    if args.salvage:
        overrides["salvage"] = True
    reader = None
    if args.log:  # a bad log is reported before any ROS set-up
        try:
            reader = _open(args.log, args.salvage)
        except LogError as e:
            print(f"replay: {e}", file=sys.stderr)
            return EXIT_BAD_LOG

    import rclpy
    from rclpy.signals import SignalHandlerOptions

    rclpy.init(args=["replay"] + rest, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    try:
        node = make_node(overrides)
        p = node.p
        if reader is None:
            if not p["file"]:
                print("replay: no log given (replay <file.mcap>, or parameter 'file')", file=sys.stderr)
                return EXIT_USAGE
            reader = _open(p["file"], bool(p["salvage"]))
        player = Player(reader, [t for t in (p["topics"] or []) if t], rate=float(p["rate"]), loop=bool(p["loop"]))
        node.open(reader, player.topics)
    except (LogError, MessageDefinitionError) as e:
        print(f"replay: {e}", file=sys.stderr)
        return EXIT_BAD_LOG
    except ValueError as e:
        print(f"replay: {e}", file=sys.stderr)
        return EXIT_USAGE
    try:
        log = node.get_logger()
        counts = {t: i.message_count for t, i in reader.topics().items() if t in player.topics}
        log.info(f"replaying {reader.path} at rate {player.rate:g}{' (looping)' if player.loop else ''}: "
                 + ", ".join(f"{t} ({n})" for t, n in counts.items()))
        if not node.wait_for_subscribers(float(p["wait_for_subscribers_s"]), stop) and not stop.is_set():
            idle = [t for t, pub in node.publishers_.items() if pub.get_subscription_count() == 0]
            log.info("no subscriber yet on " + ", ".join(idle) + "; replaying anyway")
        try:
            player.run(node.publish, stop)
        except LogError as e:
            print(f"replay: {e}", file=sys.stderr)
            return EXIT_BAD_LOG
        log.info(f"published {player.published} messages")
        # Keep the publishers a moment: reliable and transient-local deliveries finish.
        stop.wait(float(p["linger_s"]))
        return 0
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
