"""Sending an action goal from a test whose server has only just been discovered."""
from dcubed_ros.nodes.discovery import ServersSettled


def settled_or_exited(client, child):
    """A spin_until predicate: `client`'s server has settled (ServersSettled), or `child`, the process that
    serves it, has exited (so a test fails at once with the child's output instead of waiting its timeout)."""
    settled = ServersSettled(client)
    return lambda: settled() or child.poll() is not None


def send_goal_until_answered(spin_until, client, goal, feedback_callback=None, tries=3, timeout=10.0):
    """Send ``goal`` until its goal response comes, up to ``tries`` times; return the answered future (its
    result() is the goal handle), None if none came.

    Even after `ServersSettled` a response can be lost on a loaded machine (dcubed_ros/nodes/discovery.py).
    Only for goals whose repeat does no harm: a rejected goal, or a server that may run both."""
    for _ in range(tries):
        sent = client.send_goal_async(goal, feedback_callback=feedback_callback)
        if spin_until(sent.done, timeout=timeout):
            return sent
    return None
