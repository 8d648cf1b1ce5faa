"""What every node's `main` does around its class.

Nodes handle SIGINT/SIGTERM themselves (rclpy's handler would tear the context down first), so a node can
finish its work -- the driver holds the hand, the recorder closes its log, the planner stops its
optimisation -- before ROS goes; then the executor, the node and the context go, in that order.
"""
import signal
import threading
import time


def init(name: str, ros_args: list) -> threading.Event:
    """Start rclpy for node `name` with our own signal handling; the returned event is set on SIGINT/SIGTERM."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    rclpy.init(args=[name] + list(ros_args), signal_handler_options=SignalHandlerOptions.NO)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def spin(node, stop: threading.Event, executor, finish, until=None, drain_s: float = 0.0):
    """Spin until `stop` (or `until()` returns true), then spin `drain_s` more (to take messages already
    delivered), call `finish()` and tear everything down."""
    import rclpy

    executor.add_node(node)
    try:
        while not stop.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
            if until is not None and until():
                break
    finally:
        deadline = time.monotonic() + drain_s
        while drain_s and rclpy.ok() and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.02)
        finish()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
