"""The MCAP log library without a ROS graph: schema text like rosbag2's, writing raw CDR, reading back
with our reader and two independent ones (rosbags AnyReader, mcap + mcap_ros2), metadata, truncated and
corrupt files, rotation, flushing, the playback schedule and the joint-tracking plot."""
import struct
from pathlib import Path

import numpy as np
import pytest

from dcubed_ros.logs import LogError, LogReader, LogWriter, RunWriter, full_text
from dcubed_ros.logs import msgdefs
from dcubed_ros.logs import qos as qos_mod
from dcubed_ros.logs.replay import Player

JS, JT, OP = "sensor_msgs/msg/JointState", "trajectory_msgs/msg/JointTrajectory", "dcubed_msgs/msg/OptimisationProgress"
SEP = "\n" + "=" * 80 + "\n"


def encoder(msg_type):
    """CDR bytes from dicts, by mcap_ros2 (byte-clean, unlike rclpy's serialize_message)."""
    from mcap_ros2._dynamic import serialize_dynamic

    return serialize_dynamic(msg_type, full_text(msg_type))[msg_type]


def joint_state(i, names=("a", "b", "c")):
    return {"header": {"stamp": {"sec": 100 + i, "nanosec": 7 * i}, "frame_id": f"f{i}"}, "name": list(names),
            "position": [0.1 * i + k for k in range(len(names))], "velocity": [float(i)] * len(names), "effort": []}


def trajectory(names=("a", "b"), n=3, stamp=(0, 0)):
    return {"header": {"stamp": {"sec": stamp[0], "nanosec": stamp[1]}, "frame_id": ""}, "joint_names": list(names),
            "points": [{"positions": [0.1 * k + j for j in range(len(names))], "velocities": [], "accelerations": [],
                        "effort": [], "time_from_start": {"sec": k, "nanosec": 500_000_000}} for k in range(n)]}


def progress(i):
    return {"header": {"stamp": {"sec": i, "nanosec": 0}, "frame_id": ""}, "task": "folding", "method": "dcubed",
            "step": i, "total_steps": 10, "evaluations": 64 * i, "best_cost": 1.0 / (i + 1), "current_cost": 2.0,
            "normalised_improvement": 0.1 * i, "elapsed_s": 0.5 * i}


def rosbags_messages(path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    with AnyReader([Path(path)], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        return [(c.topic, c.msgtype, t, reader.deserialize(raw, c.msgtype)) for c, t, raw in reader.messages()]


def mcap_ros2_messages(path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(path, "rb") as f:
        return [(ch.topic, s.name, m.log_time, d) for s, ch, m, d in
                make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages()]


# --- message definitions -----------------------------------------------------------------------------

def test_full_text_is_built_like_rosbag2():
    text = full_text(JS)
    assert text.startswith(msgdefs.definition_text(JS))
    assert len(text) == 1956  # rosbag2 Jazzy's get_full_text for the installed common_interfaces 5.3.6
    assert [s.split("\n", 1)[0] for s in text.split(SEP)[1:]] == ["MSG: std_msgs/Header", "MSG: builtin_interfaces/Time"]
    jt = full_text(JT)
    # depth first, each once, sorted per type; same-package types get their package
    assert [s.split("\n", 1)[0] for s in jt.split(SEP)[1:]] == [
        "MSG: std_msgs/Header", "MSG: builtin_interfaces/Time", "MSG: trajectory_msgs/JointTrajectoryPoint",
        "MSG: builtin_interfaces/Duration"]
    assert len(jt) == 3335
    op = full_text("dcubed_msgs/OptimisationProgress")
    assert "float64 best_cost" in op and op.count("MSG: ") == 2
    for line in (text + jt + op).splitlines():
        assert not line.startswith("==") or line == "=" * 80


def test_dependencies_parser():
    text = ("# c\nuint8 KIND=3  # constant\nstring<=10 s\nint32[<=5] b\nfloat64[3] v\nPoint[] pts\n"
            "geometry_msgs/Pose pose 0\nstd_msgs/msg/Header h\nbuiltin_interfaces/Time[2] t\n")
    assert msgdefs.dependencies(text, "pkg") == ["builtin_interfaces/Time", "geometry_msgs/Pose", "pkg/Point",
                                                 "std_msgs/Header"]
    with pytest.raises(msgdefs.MessageDefinitionError, match="no_such_pkg/msg/Foo"):
        full_text("no_such_pkg/msg/Foo")
    assert msgdefs.normalize_type("sensor_msgs/JointState") == JS


# --- writing and reading -----------------------------------------------------------------------------

@pytest.fixture
def sample_log(tmp_path):
    path = tmp_path / "run" / "log.mcap"
    enc = {t: encoder(t) for t in (JS, JT, OP)}
    with LogWriter(path, {"dcubed_run": {"task": "folding", "goal": "3", "method": "dcubed"}}, chunk_size=2048) as w:
        w.add_channel("/dcubed/trajectory", JT, offered_qos=[qos_mod.profile("reliable", "transient_local", 1)])
        w.add_channel("/leap_hand/joint_states", JS)
        w.add_channel("/dcubed/progress", OP)
        w.write("/dcubed/trajectory", enc[JT](trajectory()), 1_000_000_000)
        for i in range(60):
            w.write("/leap_hand/joint_states", enc[JS](joint_state(i)), 1_000_000_000 + 10_000_000 * i)
            if i % 10 == 0:
                w.write("/dcubed/progress", enc[OP](progress(i // 10)), 1_000_000_001 + 10_000_000 * i)
    return path


def test_written_log_reads_back_with_three_readers(sample_log):
    reader = LogReader(sample_log)
    topics = reader.topics()
    assert {t: (i.type, i.message_count) for t, i in topics.items()} == {
        "/dcubed/trajectory": (JT, 1), "/leap_hand/joint_states": (JS, 60), "/dcubed/progress": (OP, 6)}
    assert qos_mod.load(topics["/dcubed/trajectory"].offered_qos)[0]["durability"] == "transient_local"
    meta = reader.metadata()["dcubed_run"]
    assert (meta["task"], meta["goal"], meta["method"]) == ("folding", "3", "dcubed")

    ours = [(m.topic, m.log_time, d) for m, d in reader.decoded()]
    theirs = rosbags_messages(sample_log)
    mcap2 = mcap_ros2_messages(sample_log)
    assert len(ours) == len(theirs) == len(mcap2) == 67
    assert [o[:2] for o in ours] == [(t[0], t[2]) for t in theirs] == [(m[0], m[2]) for m in mcap2]
    js = [(o[2], t[3], m[3]) for o, t, m in zip(ours, theirs, mcap2) if o[0] == "/leap_hand/joint_states"]
    for i, (a, b, c) in enumerate(js):
        want = joint_state(i)
        for msg in (a, b, c):
            assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id) == (100 + i, 7 * i, f"f{i}")
            assert list(msg.name) == want["name"]
            assert np.allclose(msg.position, want["position"]) and np.allclose(msg.velocity, want["velocity"])
            assert len(msg.effort) == 0
    traj = [t[3] for t in theirs if t[0] == "/dcubed/trajectory"][0]
    assert [p.time_from_start.sec for p in traj.points] == [0, 1, 2]
    assert np.allclose(traj.points[2].positions, [0.2, 1.2])
    prog = [t[3] for t in theirs if t[0] == "/dcubed/progress"]
    assert [p.evaluations for p in prog] == [64 * i for i in range(6)] and prog[3].task == "folding"
    # raw bytes are what was written
    first = next(reader.messages(["/leap_hand/joint_states"]))
    assert first.data == encoder(JS)(joint_state(0)) and first.type == JS


def test_truncated_log_is_a_clear_error_and_salvage_keeps_complete_chunks(sample_log, tmp_path):
    data = sample_log.read_bytes()
    cut = tmp_path / "cut.mcap"
    pos, length = _chunk_offsets(sample_log)[1]
    cut.write_bytes(data[:pos + length // 2])  # the file ends inside the second chunk
    with pytest.raises(LogError, match=r"cut\.mcap: truncated MCAP log.*salvage") as err:
        LogReader(cut)
    assert err.value.path == cut
    salvaged = LogReader(cut, salvage=True)
    msgs = list(salvaged.messages())
    assert salvaged.problem.startswith("truncated")
    full = list(LogReader(sample_log).messages())
    # exactly the messages of the first chunk survive
    with open(sample_log, "rb") as f:
        from mcap.reader import make_reader

        in_first = make_reader(f).get_summary().chunk_indexes[0]
    assert 0 < len(msgs) < 67 and msgs == full[:len(msgs)]
    assert msgs[-1].log_time == in_first.message_end_time


def test_a_cut_off_log_is_recovered_into_a_complete_one(sample_log, tmp_path, capsys):
    """`dcubed log recover` rewrites what is readable of a log cut off inside its second chunk into a complete
    MCAP: rosbags and mcap's seeking reader (which refuse the cut file) read the same messages, bytes, times,
    QoS and metadata; the input is untouched, a complete log is left alone, and `log info` says which is which."""
    from mcap.reader import make_reader

    from dcubed_ros.cli import main
    from dcubed_ros.logs.recover import cut_off_logs, recover

    pos, length = _chunk_offsets(sample_log)[1]
    cut = tmp_path / "logs" / "cut.mcap"
    cut.parent.mkdir()
    cut.write_bytes(sample_log.read_bytes()[:pos + length // 2])
    before = cut.read_bytes()
    with pytest.raises(Exception):
        rosbags_messages(cut)
    assert cut_off_logs(tmp_path / "logs") == [cut]
    assert main(["log", "info", str(tmp_path / "logs")]) == 0
    assert "CUT OFF" in capsys.readouterr().out
    assert main(["log", "recover", str(cut)]) == 0
    fixed = tmp_path / "logs" / "cut.recovered.mcap"
    assert cut.read_bytes() == before and cut_off_logs(tmp_path / "logs") == []  # mended beside it
    salvaged = list(LogReader(cut, salvage=True).messages())
    ours = list(LogReader(fixed).messages())
    assert 0 < len(ours) < 67 and ours == salvaged
    theirs = rosbags_messages(fixed)
    assert [(t[0], t[2]) for t in theirs] == [(m.topic, m.log_time) for m in ours]
    with open(fixed, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count == len(ours)
    reader = LogReader(fixed)
    assert qos_mod.load(reader.topics()["/dcubed/trajectory"].offered_qos)[0]["durability"] == "transient_local"
    assert reader.metadata()["dcubed_run"]["goal"] == "3"
    assert main(["log", "info", str(fixed)]) == 0 and "complete" in capsys.readouterr().out
    # nothing to do for a complete log; a file that is not a log, or writing over the input, is refused
    assert recover(sample_log).output is None and not (sample_log.parent / "log.recovered.mcap").exists()
    (tmp_path / "notes.mcap").write_text("not a log")
    assert main(["log", "recover", str(tmp_path / "notes.mcap")]) == 1
    assert "not an MCAP log" in capsys.readouterr().err
    with pytest.raises(LogError, match="another file"):
        recover(cut, cut)


def _chunk_offsets(path):
    data = path.read_bytes()
    pos, out = 8, []
    while pos < len(data) - 8:
        opcode, length = struct.unpack_from("<BQ", data, pos)
        if opcode == 0x06:
            out.append((pos, length))
        if opcode == 0x0F:
            break
        pos += 9 + length
    return out


def test_corrupt_log_is_a_clear_error(sample_log, tmp_path):
    chunks = _chunk_offsets(sample_log)
    assert len(chunks) >= 3
    pos, length = chunks[1]
    bad = bytearray(sample_log.read_bytes())
    bad[pos + length - 5] ^= 0xFF  # inside the compressed data of the second chunk
    path = tmp_path / "bad.mcap"
    path.write_bytes(bytes(bad))
    with pytest.raises(LogError, match=rf"bad\.mcap: corrupt MCAP log: chunk .* at byte {pos}"):
        LogReader(path).check()
    salvaged = LogReader(path, salvage=True)
    n = len(list(salvaged.messages()))
    assert n == len(list(LogReader(sample_log).messages())[:n]) and n > 0 and "corrupt" in salvaged.problem

    for name, content, text in [("empty.mcap", b"", "empty file"), ("text.mcap", b"hello world" * 10, "not an MCAP")]:
        (tmp_path / name).write_bytes(content)
        with pytest.raises(LogError, match=text):
            LogReader(tmp_path / name)
    with pytest.raises(LogError, match="no such MCAP log"):
        LogReader(tmp_path / "missing.mcap")


def test_rotation_by_size_gives_several_readable_files(tmp_path):
    enc = encoder(JS)
    w = RunWriter(tmp_path / "r1", run_metadata={"task": "flip"}, max_bytes=3000, chunk_size=1500)
    w.add_topic("/js", JS)
    for i in range(200):
        w.write("/js", enc(joint_state(i, names=[f"joint_{k}" for k in range(16)])), 10**9 + i * 10**7)
    w.close()
    assert len(w.paths) >= 3 and [p.name for p in w.paths[:2]] == ["log_0.mcap", "log_1.mcap"]
    stamps = []
    for k, path in enumerate(w.paths):
        meta = LogReader(path).metadata()["dcubed_run"]
        assert meta["file_index"] == str(k) and meta["task"] == "flip" and meta["run_name"] == "r1"
        ours = [d.header.stamp.sec for _, d in LogReader(path).decoded()]
        assert ours == [t[3].header.stamp.sec for t in rosbags_messages(path)]
        assert ours == [m[3].header.stamp.sec for m in mcap_ros2_messages(path)]
        stamps += ours
    assert stamps == [100 + i for i in range(200)]


def test_a_run_folder_is_a_rosbag2_bag_and_any_bag_folder_reads_as_one_log(tmp_path):
    """A closed RunWriter leaves metadata.yaml in rosbag2's format, so rosbags opens the run folder as a bag
    (every file, in order, with counts, QoS and duration); and a bag folder rosbags wrote reads, and plays,
    as one log through open_log."""
    import yaml
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import Reader, StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from dcubed_ros.logs import open_log
    from dcubed_ros.logs.bag import LogSet

    enc = encoder(JS)
    w = RunWriter(tmp_path / "run", run_metadata={"task": "wrap"}, max_bytes=3000, chunk_size=1500)
    w.add_topic("/js", JS)
    w.add_topic("/traj", JT, offered_qos=[qos_mod.profile("reliable", "transient_local", 1)])
    w.write("/traj", encoder(JT)(trajectory()), 10**9 - 5)
    for i in range(120):
        w.write("/js", enc(joint_state(i, names=[f"joint_{k}" for k in range(16)])), 10**9 + i * 10**7)
    w.close()
    assert len(w.paths) >= 3
    info = yaml.safe_load((tmp_path / "run" / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["relative_file_paths"] == [p.name for p in w.paths] and info["message_count"] == 121
    assert info["storage_identifier"] == "mcap" and info["custom_data"]["task"] == "wrap"
    with Reader(tmp_path / "run") as bag:
        assert bag.message_count == 121 and bag.duration == 119 * 10**7 + 5 + 1
        assert {c.topic: c.msgcount for c in bag.connections} == {"/js": 120, "/traj": 1}
        assert "transient_local" in {c.topic: str(c.ext.offered_qos_profiles) for c in bag.connections}["/traj"].lower()
    with AnyReader([tmp_path / "run"], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as bag:
        stamps = [bag.deserialize(raw, c.msgtype).header.stamp.sec for c, _, raw in bag.messages() if c.topic == "/js"]
    assert stamps == [100 + i for i in range(120)]
    ours = open_log(tmp_path / "run")
    assert isinstance(ours, LogSet) and ours.topics()["/js"].message_count == 120
    assert [d.header.stamp.sec for _, d in ours.decoded(["/js"])] == stamps
    # a bag rosbags wrote (MCAP storage): read and played as one log
    store = get_typestore(Stores.ROS2_JAZZY)
    with Writer(tmp_path / "theirs", version=8, storage_plugin=StoragePlugin.MCAP) as bag:
        conn = bag.add_connection("/hand", JS, typestore=store)
        for i in range(5):
            msg = store.types[JS](header=store.types["std_msgs/msg/Header"](
                stamp=store.types["builtin_interfaces/msg/Time"](sec=i, nanosec=0), frame_id="h"),
                name=["a"], position=np.array([0.5 * i]), velocity=np.array([]), effort=np.array([]))
            bag.write(conn, 10**9 + i * 10**6, store.serialize_cdr(msg, JS))
    theirs = open_log(tmp_path / "theirs")
    assert [list(d.position) for _, d in theirs.decoded()] == [[0.5 * i] for i in range(5)]
    played = []
    Player(theirs, rate=100.0).run(played.append)
    assert [m.log_time for m in played] == [10**9 + i * 10**6 for i in range(5)]
    (tmp_path / "theirs" / "metadata.yaml").write_text((tmp_path / "theirs" / "metadata.yaml").read_text()
                                                        .replace("theirs.mcap", "gone.mcap"))
    with pytest.raises(LogError, match="gone.mcap, which the folder does not have"):
        open_log(tmp_path / "theirs")


def test_rotation_by_duration_and_periodic_flush(tmp_path):
    enc = encoder(JS)
    now = [0.0]
    w = RunWriter(tmp_path / "r2", max_duration_s=1.0, flush_interval_s=0.5, clock=lambda: now[0])
    w.add_topic("/js", JS)
    for i in range(25):  # 0.1 s apart in log time: a new file each second
        w.write("/js", enc(joint_state(i)), 5 * 10**9 + i * 10**8)
    assert len(w.paths) == 3
    # Nothing of the open file's chunk is on disk yet; a flush puts it there (a crash now keeps it).
    assert list(LogReader(w.paths[-1], salvage=True).messages()) == []
    now[0] = 1.0
    w.tick()
    assert len(list(LogReader(w.paths[-1], salvage=True).messages())) == 5
    w.close()
    assert [LogReader(p).topics()["/js"].message_count for p in w.paths] == [10, 10, 5]


# --- playback schedule -------------------------------------------------------------------------------

class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_player_keeps_recorded_timing_rate_and_filter(sample_log):
    import threading

    clock = FakeClock()

    class Stop(threading.Event):
        def wait(self, timeout=None):  # time passes only when the player waits
            clock.t += timeout
            return self.is_set()

    got = []
    Player(LogReader(sample_log), rate=2.0, clock=clock).run(lambda m: got.append((clock.t, m)), Stop())
    assert len(got) == 67
    t0 = got[0][1].log_time
    for t, m in got:
        assert t == pytest.approx((m.log_time - t0) / 1e9 / 2.0, abs=0.051)
    assert [m.log_time for _, m in got] == sorted(m.log_time for _, m in got)

    got.clear()
    clock.t = 0.0
    Player(LogReader(sample_log), ["/dcubed/progress"], rate=10.0, clock=clock).run(lambda m: got.append(m), Stop())
    assert [m.topic for m in got] == ["/dcubed/progress"] * 6
    with pytest.raises(LogError, match="no topic /nope in this log"):
        Player(LogReader(sample_log), ["/nope"])
    with pytest.raises(ValueError, match="rate"):
        Player(LogReader(sample_log), rate=0)

    stop, seen = Stop(), []

    def publish(m):
        seen.append(m)
        if len(seen) == 150:
            stop.set()
    Player(LogReader(sample_log), loop=True, rate=100.0, clock=clock).run(publish, stop)
    assert len(seen) == 150 and seen[67].log_time == seen[0].log_time


# --- the recorded trajectory and the tracking plot ---------------------------------------------------

def test_recorded_trajectory_and_tracking_plot(tmp_path):
    from dcubed_ros.hand import JOINT_NAMES
    from dcubed_ros.logs.replay_sim import plot_joint_tracking, recorded_trajectory

    names = list(JOINT_NAMES)
    times = np.arange(6) * 0.2
    q = np.stack([np.linspace(0.0, 0.5, 6) * (1 + k / 16) for k in range(16)], axis=1)
    traj = {"header": {"stamp": {"sec": 50, "nanosec": 0}, "frame_id": ""}, "joint_names": names,
            "points": [{"positions": list(q[i]), "velocities": [], "accelerations": [], "effort": [],
                        "time_from_start": {"sec": 0, "nanosec": int(round(t * 1e9))}} for i, t in enumerate(times)]}
    path = tmp_path / "track.mcap"
    with LogWriter(path, {"dcubed_run": {"task": "folding", "method": "dcubed"}}) as w:
        w.add_channel("/dcubed/trajectory", JT)
        w.add_channel("/leap_hand/joint_states", JS)
        w.write("/dcubed/trajectory", encoder(JT)(traj), 49 * 10**9)
        for k in range(100):  # 45 s of the hand at rest while the plan was made: outside the window
            msg = {"header": {"stamp": {"sec": 1 + (45 * k) // 100, "nanosec": 0}, "frame_id": ""},
                   "name": names, "position": [0.0] * 16, "velocity": [], "effort": []}
            w.write("/leap_hand/joint_states", encoder(JS)(msg), (1 + (45 * k) // 100) * 10**9)
        for k in range(0, 121):  # 100 Hz measurements that track the commanded path exactly, in reverse name order
            t = k * 0.01
            pos = [float(np.interp(t, times, q[:, j])) for j in range(16)]
            msg = {"header": {"stamp": {"sec": 50, "nanosec": int(round(t * 1e9))}, "frame_id": ""},
                   "name": names[::-1], "position": pos[::-1], "velocity": [], "effort": []}
            w.write("/leap_hand/joint_states", encoder(JS)(msg), 50 * 10**9 + int(t * 1e9))
    jn, t, positions = recorded_trajectory(path)
    assert jn == names and np.allclose(t, times) and np.allclose(positions, q)
    summary = plot_joint_tracking(path, tmp_path / "plot" / "tracking.png")
    png = tmp_path / "plot" / "tracking.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    assert summary["commanded_points"] == 6 and summary["measured_messages"] == 221
    # the plot spans the execution (0.5 s before it to the 1 s settling time after its 1.0 s), not the log
    assert summary["window_s"] == (-0.5, 2.0) and summary["measured_in_window"] == 121
    assert max(summary["rms_error"].values()) < 1e-6
    with pytest.raises(LogError, match="no /dcubed/trajectory message"):
        recorded_trajectory(_empty_log(tmp_path))


def _empty_log(tmp_path):
    path = tmp_path / "empty_log.mcap"
    with LogWriter(path) as w:
        w.add_channel("/leap_hand/joint_states", JS)
    return path


def test_tracking_plot_of_a_rotated_run_folder(tmp_path):
    from dcubed_ros.logs.replay_sim import plot_joint_tracking, recorded_joint_states, recorded_trajectory

    names = ["a", "b", "c"]
    w = RunWriter(tmp_path / "run", run_metadata={"task": "flip"}, max_bytes=2500, chunk_size=800)
    w.add_topic("/dcubed/trajectory", JT)
    w.add_topic("/leap_hand/joint_states", JS)
    w.write("/dcubed/trajectory", encoder(JT)(trajectory(names, n=5)), 99 * 10**9)  # stamp 0: starts on receipt
    for i in range(120):
        w.write("/leap_hand/joint_states", encoder(JS)(joint_state(i, names) | {"header": {
            "stamp": {"sec": 0, "nanosec": 0}, "frame_id": ""}}), 99 * 10**9 + i * 5 * 10**7)
    w.close()
    assert len(w.paths) >= 3
    jn, t, q = recorded_trajectory(tmp_path / "run")
    assert jn == names and np.allclose(t, [0.5, 1.5, 2.5, 3.5, 4.5]) and q.shape == (5, 3)
    _, times, positions = recorded_joint_states(tmp_path / "run")
    assert len(times) == 120 and times[1] - times[0] == 5 * 10**7  # log times where stamps are zero
    summary = plot_joint_tracking(tmp_path / "run", tmp_path / "t.png")
    assert summary["measured_messages"] == 120 and (tmp_path / "t.png").stat().st_size > 10_000
