"""The replay node end to end: a log (written by the library from byte-clean CDR) is republished by
`replay` in a child process and received here over DDS: same content, same order, about the recorded
timing; topic filter, salvage of a truncated log, loop; damaged logs are clear errors with an exit code."""
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from dcubed_ros.logs import LogWriter
from dcubed_ros.logs import qos as qos_mod

sys.path.insert(0, str(Path(__file__).parent))
from test_logs_mcap import _chunk_offsets, encoder, joint_state, progress, trajectory  # noqa: E402

JT, JS, OP = "trajectory_msgs/msg/JointTrajectory", "sensor_msgs/msg/JointState", "dcubed_msgs/msg/OptimisationProgress"
N_JS, JS_PERIOD = 30, 0.02
REPLAY = Path(sys.executable).parent / "replay"


def replay_cmd(*args):
    # The console script where it is installed (.venv/bin/replay), else the module.
    if REPLAY.exists():
        return [str(REPLAY), *map(str, args)]
    return [sys.executable, "-m", "dcubed_ros.nodes.replay", *map(str, args)]


@pytest.fixture
def log(tmp_path):
    ns = "/rep" + uuid.uuid4().hex[:8]
    topics = {"traj": ns + "/trajectory", "js": ns + "/joint_states", "progress": ns + "/progress"}
    path = tmp_path / "log.mcap"
    t0 = 2_000_000_000
    with LogWriter(path, chunk_size=1024) as w:
        w.add_channel(topics["traj"], JT, offered_qos=[qos_mod.profile("reliable", "transient_local", 1)])
        w.add_channel(topics["js"], JS, offered_qos=[qos_mod.profile("reliable", "volatile", 100)])
        w.add_channel(topics["progress"], OP)
        w.write(topics["traj"], encoder(JT)(trajectory(n=4, stamp=(9, 9))), t0)
        for i in range(N_JS):
            w.write(topics["js"], encoder(JS)(joint_state(i)), t0 + int(i * JS_PERIOD * 1e9))
            if i % 10 == 5:
                w.write(topics["progress"], encoder(OP)(progress(i // 10)), t0 + int((i + 0.5) * JS_PERIOD * 1e9))
    return path, topics


class Receiver:
    def __init__(self, make_node, topics):
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState
        from trajectory_msgs.msg import JointTrajectory

        from dcubed_msgs.msg import OptimisationProgress

        node = make_node("replay_test_" + uuid.uuid4().hex[:6])
        self.got = []  # (topic, monotonic time, message)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        for key, cls, qos in (("traj", JointTrajectory, latched), ("js", JointState, 100),
                              ("progress", OptimisationProgress, 10)):
            node.create_subscription(cls, topics[key], lambda m, k=key: self.got.append((k, time.monotonic(), m)), qos)

    def of(self, key):
        return [m for k, _, m in self.got if k == key]


def start(*args):
    return subprocess.Popen(replay_cmd(*args), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL, text=True)


def spin_while_running(spin_until, proc, until=lambda: False, timeout=30.0):
    spin_until(lambda: proc.poll() is not None or until(), timeout)
    return proc


def test_replay_republishes_content_in_order_at_recorded_timing(log, make_node, spin_until):
    path, topics = log
    rx = Receiver(make_node, topics)
    proc = start(path, "--ros-args", "-p", "linger_s:=0.5")
    spin_while_running(spin_until, proc)
    out = proc.communicate(timeout=10)[0]
    assert proc.returncode == 0, out
    spin_until(lambda: len(rx.of("js")) == N_JS, 5.0)
    assert "Traceback" not in out

    js = rx.of("js")
    assert [m.header.stamp.sec for m in js] == [100 + i for i in range(N_JS)]
    for i, m in enumerate(js):
        want = joint_state(i)
        assert list(m.name) == want["name"] and list(m.position) == pytest.approx(want["position"])
        assert (m.header.stamp.nanosec, m.header.frame_id) == (7 * i, f"f{i}")
    assert [p.step for p in rx.of("progress")] == [0, 1, 2]
    (traj,) = rx.of("traj")
    assert (traj.header.stamp.sec, len(traj.points), traj.points[3].time_from_start.sec) == (9, 4, 3)
    # across topics (separate DDS readers: no strict order guarantee) progress interleaves with the joint
    # states as recorded (after the 6th), not all at the end
    order = [k for k, _, _ in rx.got if k != "traj"]
    assert 3 <= order.index("progress") <= 9 and order.count("progress") == 3
    # about the recorded timing: spread over the recorded 0.58 s, not dumped at once
    times = [t for k, t, _ in rx.got if k == "js"]
    assert times[-1] - times[0] > 0.25


def test_topic_filter_and_salvage_of_a_truncated_log(log, make_node, spin_until, tmp_path):
    path, topics = log
    pos, length = _chunk_offsets(path)[2]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:pos + length // 2])
    rx = Receiver(make_node, topics)
    proc = start(cut, "--salvage", "--topics", topics["js"], "--rate", "5", "--ros-args", "-p", "linger_s:=0.3",
                 "-p", "wait_for_subscribers_s:=3.0")
    spin_while_running(spin_until, proc)
    out = proc.communicate(timeout=10)[0]
    assert proc.returncode == 0, out
    assert "truncated MCAP log" in out and "replaying what is readable" in out
    spin_until(lambda: False, 0.3)
    js = rx.of("js")
    assert 0 < len(js) < N_JS and [m.header.stamp.sec for m in js] == [100 + i for i in range(len(js))]
    assert rx.of("traj") == [] and rx.of("progress") == []


def test_a_bag_folder_replays_its_files_in_order(log, make_node, spin_until, tmp_path):
    """`replay FOLDER`: a rosbag2 bag folder (here the recorder's own: rotated files + metadata.yaml) is
    republished file after file, as one log."""
    from dcubed_ros.logs import LogReader, RunWriter

    path, topics = log
    w = RunWriter(tmp_path / "bag", max_bytes=1500, chunk_size=700)
    for topic, info in LogReader(path).topics().items():
        w.add_topic(topic, info.type, info.definition, info.offered_qos or None)
    for m in LogReader(path).messages():
        w.write(m.topic, m.data, m.log_time, m.publish_time)
    w.close()
    assert len(w.paths) >= 2 and (tmp_path / "bag" / "metadata.yaml").is_file()
    rx = Receiver(make_node, topics)
    proc = start(tmp_path / "bag", "--rate", "4", "--ros-args", "-p", "linger_s:=0.3")
    spin_while_running(spin_until, proc)
    out = proc.communicate(timeout=10)[0]
    assert proc.returncode == 0, out
    spin_until(lambda: len(rx.of("js")) == N_JS, 5.0)
    assert [m.header.stamp.sec for m in rx.of("js")] == [100 + i for i in range(N_JS)]
    assert [p.step for p in rx.of("progress")] == [0, 1, 2] and len(rx.of("traj")) == 1


def test_loop_until_sigint(log, make_node, spin_until):
    path, topics = log
    rx = Receiver(make_node, topics)
    proc = start(path, "--loop", "--rate", "10", "--topics", topics["js"], topics["progress"])
    spin_while_running(spin_until, proc, lambda: len(rx.of("js")) >= 2 * N_JS + 5, 30.0)
    assert proc.poll() is None, proc.communicate()[0]
    proc.send_signal(signal.SIGINT)
    out = proc.communicate(timeout=10)[0]
    assert proc.returncode == 0, out
    stamps = [m.header.stamp.sec for m in rx.of("js")]
    assert stamps[:2 * N_JS] == [100 + i for i in range(N_JS)] * 2


def test_damaged_logs_are_clear_errors_without_traceback(log, tmp_path):
    path, _ = log
    data = path.read_bytes()
    pos, length = _chunk_offsets(path)[1]
    bad = bytearray(data)
    bad[pos + length - 4] ^= 0xFF
    cases = {"cut.mcap": (data[:len(data) // 3], "truncated MCAP log"), "bad.mcap": (bytes(bad), "corrupt MCAP log"),
             "text.mcap": (b"not an mcap at all\n" * 4, "not an MCAP log")}
    for name, (content, text) in cases.items():
        (tmp_path / name).write_bytes(content)
    started = time.monotonic()
    for name, (_, text) in list(cases.items()) + [("missing.mcap", (None, "no such MCAP log"))]:
        proc = subprocess.run(replay_cmd(tmp_path / name), capture_output=True, text=True, timeout=60)
        assert proc.returncode == 1, (name, proc.stdout, proc.stderr)
        assert proc.stderr.startswith(f"replay: {tmp_path / name}: {text}"), proc.stderr
        assert "Traceback" not in proc.stderr + proc.stdout
    proc = subprocess.run(replay_cmd(), capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "no log given" in proc.stderr and "Traceback" not in proc.stderr
    assert time.monotonic() - started < 40
