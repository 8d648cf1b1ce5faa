"""The recorder node end to end: this process publishes JointTrajectory (latched, before the recorder
exists), JointState, OptimisationProgress and a best-effort command topic over DDS; the recorder runs in a
child process; the files it leaves are read back by rosbags' AnyReader and by mcap + mcap_ros2 (and our
reader), field by field. Stopping: SIGINT finishes the file; SIGKILL leaves it readable up to its last
chunk; rotation by size gives several readable files."""
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
import yaml

from dcubed_ros.logs import LogError, LogReader

sys.path.insert(0, str(Path(__file__).parent))
from test_logs_mcap import mcap_ros2_messages, rosbags_messages  # noqa: E402

JT, JS, OP = "trajectory_msgs/msg/JointTrajectory", "sensor_msgs/msg/JointState", "dcubed_msgs/msg/OptimisationProgress"


@pytest.fixture(scope="module")
def ros():
    import rclpy
    from rclpy.context import Context
    from rclpy.node import Node

    context = Context()
    rclpy.init(context=context)
    node = Node("recorder_test_" + uuid.uuid4().hex[:6], context=context)
    yield node
    node.destroy_node()
    rclpy.shutdown(context=context)


class Graph:
    """Publishers of one test (topics under a namespace of their own) and the recorder child."""

    def __init__(self, node, folder: Path, cmd_best_effort=True, **params):
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState
        from trajectory_msgs.msg import JointTrajectory

        from dcubed_msgs.msg import OptimisationProgress

        self.node, self.folder = node, folder
        ns = "/rec" + uuid.uuid4().hex[:8]
        self.topics = {"traj": ns + "/trajectory", "progress": ns + "/progress", "js": ns + "/joint_states",
                       "cmd": ns + "/cmd"}
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.pubs = {"traj": node.create_publisher(JointTrajectory, self.topics["traj"], latched),
                     "progress": node.create_publisher(OptimisationProgress, self.topics["progress"], 10),
                     # deep history: a reliable writer re-sends what the recorder missed before it matched
                     "js": node.create_publisher(JointState, self.topics["js"], 1000),
                     "cmd": node.create_publisher(JointState, self.topics["cmd"], QoSProfile(
                         depth=10, reliability=ReliabilityPolicy.BEST_EFFORT if cmd_best_effort
                         else ReliabilityPolicy.RELIABLE))}
        self.params = {"topics": [self.topics[k] for k in ("traj", "progress", "js", "cmd")],
                       # the command topic's type (and best-effort QoS) are found on the graph
                       "types": [JT, OP, JS, ""], "latched_topics": [self.topics["traj"]],
                       "run_dir": str(folder), "task": "folding", "goal": "2", "method": "dcubed",
                       "flush_interval_s": 0.2, "discovery_period_s": 0.2}
        self.params.update(params)
        self.proc = None
        self.log = tempfile.TemporaryFile(mode="w+")

    def start(self):
        path = self.folder.parent / (self.folder.name + "_params.yaml")
        path.write_text(yaml.safe_dump({"recorder": {"ros__parameters": self.params}}))
        self.proc = subprocess.Popen([sys.executable, "-m", "dcubed_ros.nodes.recorder", "--ros-args",
                                      "--params-file", str(path)], stdout=self.log, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, text=True)

    def output(self):
        self.log.seek(0)
        return self.log.read()

    def wait(self, predicate, timeout=20.0, what="condition"):
        deadline = time.monotonic() + timeout
        while not predicate():
            if self.proc.poll() is not None:
                raise AssertionError(f"recorder exited {self.proc.returncode}:\n{self.output()}")
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out waiting for {what}:\n{self.output()}")
            time.sleep(0.05)

    def wait_subscribed(self):
        self.wait(lambda: all(p.get_subscription_count() > 0 for p in self.pubs.values()), what="subscriptions")

    def on_disk(self, topic_key):
        """Messages of a topic readable in the recorder's current file (salvaging: it is still open)."""
        files = sorted(self.folder.glob("*.mcap"))
        if not files:
            return 0
        try:
            return sum(1 for _ in LogReader(files[-1], salvage=True).messages([self.topics[topic_key]]))
        except LogError:
            return 0

    def stop(self, sig=signal.SIGINT, timeout=15):
        self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise AssertionError(f"recorder did not stop on {sig!r}:\n{self.output()}") from None

    def close(self):
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        for p in self.pubs.values():
            self.node.destroy_publisher(p)
        self.log.close()


@pytest.fixture
def graph(ros, tmp_path):
    made = []

    def make(**kwargs):
        g = Graph(ros, tmp_path / "run", **kwargs)
        made.append(g)
        return g

    yield make
    for g in made:
        g.close()


def joint_trajectory(n=4):
    from builtin_interfaces.msg import Duration
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    from dcubed_ros.hand import JOINT_NAMES

    msg = JointTrajectory(joint_names=list(JOINT_NAMES))
    msg.header.stamp.sec, msg.header.stamp.nanosec = 1234, 5678
    msg.points = [JointTrajectoryPoint(positions=[0.01 * k + 0.1 * j for j in range(16)],
                                       velocities=[0.5] * 16 if k == 1 else [],
                                       time_from_start=Duration(sec=k, nanosec=250_000_000)) for k in range(n)]
    return msg


def joint_state(i, n=16):
    from sensor_msgs.msg import JointState

    from dcubed_ros.hand import JOINT_NAMES

    msg = JointState(name=list(JOINT_NAMES[:n]), position=[0.001 * i + j for j in range(n)],
                     velocity=[float(i)] * n, effort=[])
    msg.header.stamp.sec, msg.header.stamp.nanosec = 1000 + i, 17 * i
    msg.header.frame_id = "hand"
    return msg


def progress(i):
    from dcubed_msgs.msg import OptimisationProgress

    msg = OptimisationProgress(task="folding", method="dcubed", step=i, total_steps=5, evaluations=32 * i,
                               best_cost=1.0 / (i + 1), current_cost=1.5, normalised_improvement=0.2 * i,
                               elapsed_s=0.25 * i)
    msg.header.stamp.sec = 77 + i
    return msg


def same(a, b, fields):
    for f in fields:
        x, y = getattr(a, f), getattr(b, f)
        if isinstance(x, (list, tuple, np.ndarray)) or isinstance(y, (list, tuple, np.ndarray)):
            assert list(x) == pytest.approx(list(y)), f
        else:
            assert x == y, f


def check_trajectory(got, sent):
    assert (got.header.stamp.sec, got.header.stamp.nanosec) == (sent.header.stamp.sec, sent.header.stamp.nanosec)
    assert list(got.joint_names) == list(sent.joint_names) and len(got.points) == len(sent.points)
    for g, s in zip(got.points, sent.points):
        same(g, s, ["positions", "velocities", "accelerations", "effort"])
        assert (g.time_from_start.sec, g.time_from_start.nanosec) == (s.time_from_start.sec, s.time_from_start.nanosec)


def check_joint_state(got, sent):
    assert (got.header.stamp.sec, got.header.stamp.nanosec, got.header.frame_id) == (
        sent.header.stamp.sec, sent.header.stamp.nanosec, sent.header.frame_id)
    same(got, sent, ["name", "position", "velocity", "effort"])


def check_progress(got, sent):
    assert got.header.stamp.sec == sent.header.stamp.sec
    same(got, sent, ["task", "method", "step", "total_steps", "evaluations", "best_cost", "current_cost",
                     "normalised_improvement", "elapsed_s"])


def test_sigint_leaves_a_complete_log_that_two_independent_readers_decode(graph):
    g = graph()
    traj = joint_trajectory()
    g.pubs["traj"].publish(traj)  # before the recorder exists: transient local hands it over
    g.start()
    g.wait_subscribed()
    sent_js = [joint_state(i) for i in range(40)]
    sent_progress = [progress(i) for i in range(5)]
    sent_cmd = [joint_state(500 + i) for i in range(3)]
    for i, msg in enumerate(sent_js):
        g.pubs["js"].publish(msg)
        if i % 8 == 0:
            g.pubs["progress"].publish(sent_progress[i // 8])
        if i % 15 == 0:
            g.pubs["cmd"].publish(sent_cmd[i // 15])
        time.sleep(0.005)
    g.wait(lambda: g.on_disk("js") == 40 and g.on_disk("progress") == 5 and g.on_disk("cmd") == 3
           and g.on_disk("traj") == 1, what="all messages on disk")
    assert g.stop(signal.SIGINT) == 0, g.output()

    files = sorted(g.folder.glob("*.mcap"))
    assert [f.name for f in files] == ["log_0.mcap"]
    path = files[0]
    reader = LogReader(path)  # complete: no salvage needed
    topics = reader.topics()
    assert {t: (i.type, i.message_count) for t, i in topics.items()} == {
        g.topics["traj"]: (JT, 1), g.topics["progress"]: (OP, 5), g.topics["js"]: (JS, 40), g.topics["cmd"]: (JS, 3)}
    assert "transient_local" in topics[g.topics["traj"]].offered_qos
    assert "best_effort" in topics[g.topics["cmd"]].offered_qos
    meta = reader.metadata()["dcubed_run"]
    assert (meta["task"], meta["goal"], meta["method"], meta["run_name"]) == ("folding", "2", "dcubed", "run")
    assert meta["package_version"] and meta["package_version"] != "unknown"

    for messages in (rosbags_messages(path), mcap_ros2_messages(path)):
        by_topic = {}
        for topic, msg_type, _, msg in messages:
            by_topic.setdefault(topic, []).append((msg_type, msg))
        assert {t: {m[0] for m in v} for t, v in by_topic.items()} == {
            g.topics["traj"]: {JT}, g.topics["progress"]: {OP}, g.topics["js"]: {JS}, g.topics["cmd"]: {JS}}
        check_trajectory(by_topic[g.topics["traj"]][0][1], traj)
        for (_, got), sent in zip(by_topic[g.topics["js"]], sent_js, strict=True):
            check_joint_state(got, sent)
        for (_, got), sent in zip(by_topic[g.topics["progress"]], sent_progress, strict=True):
            check_progress(got, sent)
        for (_, got), sent in zip(by_topic[g.topics["cmd"]], sent_cmd, strict=True):
            check_joint_state(got, sent)
    # log times are the recorder's receive times: increasing, in this run's wall-clock range
    times = [m.log_time for m in reader.messages([g.topics["js"]])]
    assert times == sorted(times) and abs(times[-1] / 1e9 - time.time()) < 120


def test_sigkill_leaves_a_log_readable_up_to_its_last_chunk(graph):
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    g = graph(cmd_best_effort=False)
    # A latched topic with no publisher yet: subscribed transient local (reliable) at start...
    late = g.topics["traj"] + "_late"
    g.params["topics"].append(late)
    g.params["types"].append(JS)
    g.params["latched_topics"].append(late)
    g.pubs["traj"].destroy()
    del g.pubs["traj"]
    g.start()
    g.wait_subscribed()
    # ...then its publisher turns out volatile and best effort: the recorder subscribes again to match.
    g.pubs["late"] = g.node.create_publisher(JointState, late, QoSProfile(
        depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
    g.topics["late"] = late
    g.wait_subscribed()
    g.pubs["late"].publish(joint_state(900))
    g.wait(lambda: g.on_disk("late") == 1, what="the late best-effort topic")
    # (on a loaded machine the recorder may discover the publisher before its guessed subscription is up,
    # and then subscribes with the publisher's QoS straight away)
    out = g.output()
    assert "subscribing again to match" in out or f"subscribed to {late} (sensor_msgs/msg/JointState, best_effort" in out
    sent = [joint_state(i) for i in range(30)]
    for msg in sent:
        g.pubs["js"].publish(msg)
        time.sleep(0.003)
    # flush_interval_s = 0.2: the chunk with these messages reaches the disk while the recorder runs
    g.wait(lambda: g.on_disk("js") == 30, what="the flushed chunk")
    for i in range(30, 40):
        g.pubs["js"].publish(joint_state(i))
    g.proc.send_signal(signal.SIGKILL)
    g.proc.wait(timeout=10)
    path = g.folder / "log_0.mcap"
    with pytest.raises(LogError, match=r"log_0\.mcap: truncated MCAP log"):
        LogReader(path)
    reader = LogReader(path, salvage=True)
    got = [d for _, d in reader.decoded([g.topics["js"]])]
    assert 30 <= len(got) <= 40
    for msg, want in zip(got, [joint_state(i) for i in range(40)]):
        check_joint_state(msg, want)
    assert reader.metadata()["dcubed_run"]["task"] == "folding"
    # An independent sequential reader (mcap's StreamReader) gets the same messages before the cut.
    from mcap.exceptions import McapError
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    count = 0
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f).records:
                count += isinstance(record, Message)
        except (McapError, ValueError, EOFError):
            pass
    assert count == len(list(reader.messages())) == len(got) + 1
    # The next recorder says which log was cut off and the command that mends it ...
    g.params.update(run_dir=str(g.folder.parent / "run2"), output_dir=str(g.folder.parent))
    g.start()
    g.wait(lambda: f"dcubed log recover {path}" in g.output(), what="the cut-off log reported")
    assert g.stop() == 0
    # ... which rewrites it into a complete log that rosbags (which refuses the cut-off one) reads in full
    from dcubed_ros.cli import main
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    assert main(["log", "recover", str(path)]) == 0
    fixed = path.with_name("log_0.recovered.mcap")
    with AnyReader([fixed], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as bag:
        theirs = [(c.topic, t) for c, t, _ in bag.messages()]
    assert theirs == [(m.topic, m.log_time) for m in reader.messages()]
    assert LogReader(fixed).metadata()["dcubed_run"]["task"] == "folding"  # complete: no salvage needed


def test_rotation_by_size_gives_several_files_each_readable(graph):
    g = graph(cmd_best_effort=False, max_bytes=8000, chunk_size=2000, flush_interval_s=0.5)
    g.pubs["traj"].publish(joint_trajectory())
    g.start()
    g.wait_subscribed()
    n = 150
    for i in range(n):
        g.pubs["js"].publish(joint_state(i))
        time.sleep(0.002)

    def total():
        count = 0
        for f in g.folder.glob("*.mcap"):
            try:
                count += sum(1 for _ in LogReader(f, salvage=True).messages([g.topics["js"]]))
            except LogError:
                pass
        return count
    g.wait(lambda: total() == n, what="all joint states on disk")
    assert g.stop(signal.SIGTERM) == 0, g.output()
    from dcubed_ros.logs import log_files

    files = log_files(g.folder)
    assert len(files) >= 3, [f.name for f in files]
    assert [f.name for f in files] == [f"log_{k}.mcap" for k in range(len(files))]
    stamps = []
    for k, f in enumerate(files):
        reader = LogReader(f)
        assert reader.metadata()["dcubed_run"]["file_index"] == str(k)
        assert set(reader.topics()) == set(g.topics.values())  # every file carries every channel
        ours = [d.header.stamp.sec for _, d in reader.decoded([g.topics["js"]])]
        assert ours == [m.header.stamp.sec for t, _, _, m in rosbags_messages(f) if t == g.topics["js"]]
        assert ours == [m.header.stamp.sec for t, _, _, m in mcap_ros2_messages(f) if t == g.topics["js"]]
        stamps += ours
    assert stamps == [1000 + i for i in range(n)]
    # the latched trajectory is recorded exactly once; on a loaded machine it may arrive after the first
    # rotation, so which file holds it is not fixed
    assert sum(LogReader(f).topics()[g.topics["traj"]].message_count for f in files) == 1
