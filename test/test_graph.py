"""The node graph end to end (the main job on a tiny budget): planner -> trajectory -> leap_driver on the
simulated bus, all recorded by the recorder; the MCAP log read back by two independent readers holds the
trajectory, the progress and joint states that follow the plan."""
import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from dcubed_ros.demo import run_demo
from dcubed_ros.hand import JOINT_NAMES


@pytest.mark.slow
def test_main_job_plans_executes_and_records(tmp_path, monkeypatch):
    monkeypatch.setenv("DCUBED_NO_ROS2_RUN", "1")
    summary = run_demo(task="folding", goal_index=3, profile="quick", budget=2, samples=2, out=str(tmp_path),
                       arch="cpu", timeout_s=600, log=lambda *a: None, base="fixed")
    assert summary["execution"]["error_code"] == 0, summary
    # base fixed: the plan names the hand's 16 joints only, so the hand executes all of it, and the recorded
    # joint states replayed in the simulator score what the plan scored
    executed, planned = summary["execution"]["executed_improvement"], summary["plan"]["normalised_improvement"]
    assert abs(executed - planned) <= 0.05, (executed, planned)
    gap = summary["execution"]["executed_final_distance"] - summary["plan"]["final_distance"]
    assert abs(gap) <= 0.05 * summary["plan"]["d0"], summary  # (not only where both improvements are 0)
    assert summary["exit_codes"] == {"recorder": 0, "leap_driver": 0, "planner": 0}
    run = Path(summary["run_dir"])
    plan = json.loads(next(run.glob("*/trajectory.json")).read_text())
    assert summary["plan"]["evaluations"] == 2 and Path(summary["plan"]["files"]["curve"]).is_file()
    assert Path(summary["plan"]["files"]["video"]).stat().st_size > 10_000
    (log,) = summary["mcap"]

    # independent reader 1: mcap_ros2
    with open(log, "rb") as f:
        msgs = {}
        for _, channel, _, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            msgs.setdefault(channel.topic, []).append(msg)
    assert set(msgs) >= {"/dcubed/trajectory", "/dcubed/progress", "/leap_hand/joint_states"}
    traj = msgs["/dcubed/trajectory"][-1]
    assert list(traj.joint_names) == plan["joint_names"] == list(JOINT_NAMES)
    assert "/dcubed/wrist_path" not in msgs  # nothing for an arm to do
    np.testing.assert_allclose([p.positions for p in traj.points], plan["positions"], atol=1e-6)
    assert msgs["/dcubed/progress"][0].evaluations == 2
    # the simulated hand followed the fingers of the plan: the last joint states sit at the final point
    final = np.array(plan["positions"][-1])
    state = msgs["/leap_hand/joint_states"][-1]
    assert list(state.name) == list(JOINT_NAMES)
    np.testing.assert_allclose(np.array(state.position), final, atol=0.06)

    # independent reader 2: rosbags, from the schemas embedded in the file
    with AnyReader([Path(log)], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        counts = {}
        for conn, _, raw in reader.messages():
            m = reader.deserialize(raw, conn.msgtype)
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            if conn.topic == "/dcubed/trajectory":
                assert list(m.joint_names) == plan["joint_names"] and len(m.points) == len(plan["positions"])
    assert counts["/leap_hand/joint_states"] == len(msgs["/leap_hand/joint_states"]) > 50
    # the run's log folder is a rosbag2 bag (metadata.yaml): rosbags opens the folder itself
    with AnyReader([Path(log).parent], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        assert sum(1 for _ in reader.messages()) == sum(counts.values())

    # the recorded run replays in the simulator, rendered beside the tracking plot
    from dcubed_ros import cli

    out = tmp_path / "replay.mp4"
    assert cli.main(["replay", log, "--render", str(out), "--arch", "cpu", "--every", "30"]) == 0
    assert out.stat().st_size > 10_000 and out.with_suffix(".tracking.png").is_file()
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(Path(log).read_bytes()[:200])
    assert cli.main(["replay", str(broken), "--render", str(tmp_path / "x.mp4"), "--arch", "cpu"]) == 2
    assert not (tmp_path / "x.mp4").exists()
