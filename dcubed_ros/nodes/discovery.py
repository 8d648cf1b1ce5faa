"""When an action client may send its first goal.

A client sees a server's endpoints before the server has matched the client's response reader. A goal sent
in that window is answered into the void: rmw_fastrtps waits only 100 ms for the match, and on a loaded
machine discovery lags longer than that, so rclpy's future never completes. The client cannot see the
server's side of discovery, so it waits a while after it sees the server (ROS 2's own tests do the same).
"""
import time

DISCOVERY_SETTLE_S = 1.0


class ServersSettled:
    """A predicate for a spin loop: every client's server has been ready for ``settle_s`` seconds.

    Call it repeatedly (it keeps the time it first saw them all ready); a server lost in between starts
    the wait again."""

    def __init__(self, *clients, settle_s: float = DISCOVERY_SETTLE_S):
        self.clients = clients
        self.settle_s = settle_s
        self.ready_since = None

    def __call__(self) -> bool:
        if not all(client.server_is_ready() for client in self.clients):
            self.ready_since = None
            return False
        if self.ready_since is None:
            self.ready_since = time.monotonic()
        return time.monotonic() - self.ready_since >= self.settle_s
