"""Trajectory validation and interpolation, and the control loop streaming to the simulated hand: a
trajectory at 100 Hz ends within tolerance, bad trajectories send nothing, each fault stops the
trajectory, holds the others and recovers."""
import uuid

import numpy as np
import pytest

from dcubed_ros.bus import control_table as ct
from dcubed_ros.bus import streamer
from dcubed_ros.bus.leap_client import HandConfig, LeapHandClient
from dcubed_ros.bus.sim_bus import SimBus, register_bus, unregister_bus
from dcubed_ros.bus.streamer import TrajectoryRejected, interpolate, validate_trajectory
from dcubed_ros.hand import JOINT_NAMES, LOWER, UPPER, conversions, joint_names

NAMES = list(JOINT_NAMES)


def q_of(value):
    return np.clip(np.full(16, float(value)), LOWER, UPPER)


# --- validation -------------------------------------------------------------------------------------------

def test_result_codes_match_the_action():
    from dcubed_msgs.action import ExecuteTrajectory

    R = ExecuteTrajectory.Result
    assert (streamer.SUCCESSFUL, streamer.INVALID_GOAL, streamer.INVALID_JOINTS, streamer.OLD_HEADER_TIMESTAMP,
            streamer.PATH_TOLERANCE_VIOLATED, streamer.GOAL_TOLERANCE_VIOLATED, streamer.HARDWARE_FAULT,
            streamer.CANCELLED) == (R.SUCCESSFUL, R.INVALID_GOAL, R.INVALID_JOINTS, R.OLD_HEADER_TIMESTAMP,
                                    R.PATH_TOLERANCE_VIOLATED, R.GOAL_TOLERANCE_VIOLATED, R.HARDWARE_FAULT,
                                    R.CANCELLED)


@pytest.mark.parametrize("names, times, positions, code, text", [
    (NAMES, [], [], streamer.INVALID_GOAL, "no points"),
    ([], [1.0], [[]], streamer.INVALID_JOINTS, "no joint names"),
    (NAMES[:-1] + ["pinky"], [1.0], [[0.0] * 16], streamer.INVALID_JOINTS, "pinky"),
    (NAMES[:-1], [1.0], [[0.0] * 15], streamer.INVALID_JOINTS, "thumb_ipl"),
    (NAMES + [NAMES[0]], [1.0], [[0.0] * 17], streamer.INVALID_JOINTS, "repeated"),
    (NAMES, [1.0], [[0.0] * 15], streamer.INVALID_JOINTS, "point 0 has 15"),
    (NAMES, [1.0, 1.0], [[0.0] * 16] * 2, streamer.INVALID_GOAL, "strictly increasing"),
    (NAMES, [1.0, 0.5], [[0.0] * 16] * 2, streamer.INVALID_GOAL, "strictly increasing"),
    (NAMES, [float("nan")], [[0.0] * 16], streamer.INVALID_GOAL, "not finite"),
    (NAMES, [-0.5], [[0.0] * 16], streamer.INVALID_GOAL, "negative"),
    (NAMES, [1.0], [[0.0] * 5 + [float("nan")] + [0.0] * 10], streamer.INVALID_GOAL, "middle_mcp_forward is nan"),
    (NAMES, [1.0], [[0.0] * 14 + [2.5, 0.0]], streamer.INVALID_GOAL, "thumb_mcp (motor 14)"),
])
def test_bad_trajectories_are_rejected(names, times, positions, code, text):
    with pytest.raises(TrajectoryRejected) as info:
        validate_trajectory(names, times, positions)
    assert info.value.code == code and text in info.value.message


def test_out_of_limits_clamped_with_a_warning_naming_the_joint():
    plan = validate_trajectory(NAMES, [1.0], [[0.0] * 14 + [2.5, 0.0]], clamp=True)
    assert plan.positions[0, 14] == UPPER[14]
    assert any("thumb_mcp" in w and "clamped" in w for w in plan.warnings)


def test_base_joints_are_left_out_with_a_warning_and_order_is_by_motor():
    base = ["base_x", "base_y", "base_z", "base_rx", "base_ry", "base_rz"]
    names = base[:3] + NAMES[::-1] + base[3:]
    row = [9.0] * 3 + [0.01 * k for k in range(16)][::-1] + [9.0] * 3
    plan = validate_trajectory(names, [0.5], [row])
    assert plan.ignored_joints == base
    assert np.allclose(plan.positions[0], 0.01 * np.arange(16))
    assert any("fingers only" in w and "base_x" in w for w in plan.warnings)
    # A dual-hand trajectory: the right driver takes its joints, leaves the left hand's.
    both = NAMES + joint_names("left") + ["left_base_x"]
    plan = validate_trajectory(both, [0.5], [[0.1] * 33])
    assert len(plan.ignored_joints) == 17


def test_left_hand_names():
    left = joint_names("left")
    plan = validate_trajectory(left, [0.5], [[0.1] * 16], side="left")
    assert np.allclose(plan.positions, 0.1)
    with pytest.raises(TrajectoryRejected, match="lacks hand joints: left_index_mcp_side"):
        validate_trajectory(NAMES, [0.5], [[0.1] * 16], side="left")


def test_speed_warning():
    plan = validate_trajectory(NAMES, [0.1], [[0.0] * 5 + [2.0] + [0.0] * 10], max_joint_speed=3.0)
    assert plan.warnings == []  # from t = 0 the start is unknown here: only point-to-point speeds count
    plan = validate_trajectory(NAMES, [0.1, 0.2], [[0.0] * 16, [0.0] * 5 + [2.0] + [0.0] * 10], max_joint_speed=3.0)
    assert "middle_mcp_forward needs 20.00 rad/s" in plan.warnings[0]


def test_interpolation_by_time_from_start():
    plan = validate_trajectory(NAMES, [1.0, 2.0], [q_of(0.2), q_of(0.6)])
    start = q_of(0.0)
    assert np.allclose(interpolate(plan, 0.0, start), start)
    assert np.allclose(interpolate(plan, 0.5, start), q_of(0.1))
    assert np.allclose(interpolate(plan, 1.5, start), q_of(0.4))
    assert np.allclose(interpolate(plan, 5.0, start), q_of(0.6))
    assert np.allclose(interpolate(plan, 0.5), q_of(0.2))  # no start: hold the first point


# --- the control loop on the simulated hand -----------------------------------------------------------

@pytest.fixture
def rig():
    bus = SimBus()
    name = "stream_" + uuid.uuid4().hex[:8]
    port = register_bus(name, bus)
    client = LeapHandClient(HandConfig(port=port, latency_timer_ms=1, max_joint_speed=3.0))
    client.start()
    states, statuses, done = [], [], []
    ctl = streamer.HandController(client, rate_hz=100.0, reconnect_period_s=0.1, on_state=states.append,
                                  on_status=statuses.append, on_done=done.append)
    ctl.start()
    ctl.bus, ctl.states, ctl.statuses, ctl.finished = bus, states, statuses, done
    yield ctl
    ctl.stop()
    unregister_bus(name)


def wait_for(predicate, timeout=5.0):
    import time

    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


def test_trajectory_streamed_at_100hz_ends_within_tolerance(rig):
    q1, q2 = q_of(0.3), np.clip(np.linspace(-0.2, 0.8, 16), LOWER, UPPER)
    plan = validate_trajectory(NAMES, [0.25, 0.5], [q1, q2])
    rig.bus.clear_record()
    exe = rig.execute(plan, goal_tolerance=0.02)
    assert exe.wait(5.0)
    assert (exe.code, exe.message) == (streamer.SUCCESSFUL, "")
    final = conversions.ticks_to_sim(rig.bus.values("present_position"))
    assert np.max(np.abs(final - q2)) < 0.02
    # The goals went out as a stream of sync writes (about one per 10 ms), ending at the last point.
    goals = rig.bus.writes(ct.GOAL_POSITION.address)
    per_motor = [w for w in goals if w.motor_id == 5]
    assert len(per_motor) >= 20 and {w.instruction for w in goals} == {"SYNC_WRITE"}
    assert per_motor[-1].value() == conversions.sim_to_ticks(q2)[5]
    assert exe.progress == 1.0 and rig.finished[-1] is exe


def test_joint_states_follow_the_motors(rig):
    rig.command(q_of(0.5))
    assert wait_for(lambda: rig.states and np.max(np.abs(rig.states[-1].position - q_of(0.5))) < 0.01)
    truth = conversions.ticks_to_sim(rig.bus.values("present_position"))
    assert np.max(np.abs(rig.states[-1].position - truth)) < 0.01
    n = len(rig.states)
    assert wait_for(lambda: len(rig.states) > n + 3)  # published every cycle, fresh stamps
    stamps = [s.stamp for s in rig.states[-4:]]
    assert stamps == sorted(stamps) and len(set(stamps)) == 4


def test_holding_sends_no_goals(rig):
    assert wait_for(lambda: len(rig.states) > 3)
    rig.bus.clear_record()
    assert wait_for(lambda: len(rig.bus.packets()) > 10)
    assert rig.bus.writes(ct.GOAL_POSITION.address) == []


def test_path_tolerance_violation(rig):
    plan = validate_trajectory(NAMES, [0.05], [q_of(1.0)])  # far faster than the 3 rad/s limit
    exe = rig.execute(plan, path_tolerance=0.05)
    assert exe.wait(5.0)
    assert exe.code == streamer.PATH_TOLERANCE_VIOLATED and "rad from the trajectory" in exe.message


def test_goal_tolerance_violation(rig):
    rig.bus.motors[3].poke("goal_current", 0)  # a finger that cannot move
    plan = validate_trajectory(NAMES, [0.2], [q_of(0.5)])
    exe = rig.execute(plan, goal_tolerance=0.02, goal_time_tolerance=0.2)
    assert exe.wait(5.0)
    assert exe.code == streamer.GOAL_TOLERANCE_VIOLATED and "index_dip (motor 3)" in exe.message


def test_cancel_holds(rig):
    plan = validate_trajectory(NAMES, [2.0], [q_of(1.0)])
    exe = rig.execute(plan)
    assert wait_for(lambda: exe.progress > 0.05)
    rig.cancel(exe)
    assert exe.code == streamer.CANCELLED
    held = rig.client.commanded.copy()
    assert wait_for(lambda: np.max(np.abs(rig.states[-1].position - held)) < 0.01)
    assert np.all(held < 0.9)


def test_silent_motor_stops_holds_others_and_recovers(rig):
    plan = validate_trajectory(NAMES, [1.0], [q_of(0.8)])
    exe = rig.execute(plan)
    assert wait_for(lambda: exe.progress > 0.2)
    rig.bus.silence(5)
    assert exe.wait(5.0)
    assert exe.code == streamer.HARDWARE_FAULT and "motor 5 (middle_mcp_forward)" in exe.message
    assert rig.status.state in ("fault", "retrying") and rig.status.fault_motors == (5,)
    held = conversions.sim_to_ticks(rig.client.commanded)
    assert wait_for(lambda: rig.states and 5 not in rig.states[-1].ids and len(rig.states[-1].ids) == 15)
    others = [i for i in range(16) if i != 5]
    assert [rig.bus.value(i, "goal_position") for i in others] == [held[i] for i in others]
    # A new trajectory is refused while the motor is silent; nothing is sent for it.
    rig.bus.clear_record()
    again = rig.execute(plan)
    assert again.wait(1.0) and again.code == streamer.HARDWARE_FAULT and "motor 5" in again.message
    assert rig.bus.writes(ct.GOAL_POSITION.address) == []
    rig.bus.silence(5, False)
    assert wait_for(lambda: rig.status.state == "streaming")
    assert wait_for(lambda: len(rig.states[-1].ids) == 16)
    assert any(s.level == "error" for s in rig.statuses)


def test_disconnect_stops_and_reconnects(rig):
    plan = validate_trajectory(NAMES, [1.0], [q_of(0.8)])
    exe = rig.execute(plan)
    assert wait_for(lambda: exe.progress > 0.2)
    rig.bus.disconnect()
    assert exe.wait(5.0)
    assert exe.code == streamer.HARDWARE_FAULT and "disconnected" in exe.message
    assert rig.status.state in ("fault", "retrying") and "disconnected" in rig.status.message
    held = conversions.sim_to_ticks(rig.client.commanded)
    assert rig.bus.values("goal_position") == list(held)  # the motors keep holding on their own
    rig.bus.reconnect()
    assert wait_for(lambda: rig.status.state == "streaming")
    exe = rig.execute(validate_trajectory(NAMES, [0.3], [q_of(0.2)]))
    assert exe.wait(5.0) and exe.code == streamer.SUCCESSFUL


def test_overload_stops_and_reboot_recovers(rig):
    plan = validate_trajectory(NAMES, [1.0], [q_of(0.8)])
    exe = rig.execute(plan)
    assert wait_for(lambda: exe.progress > 0.2)
    rig.bus.raise_hardware_error(12, ct.HW_OVERLOAD)
    assert exe.wait(5.0)
    assert exe.code == streamer.HARDWARE_FAULT and "motor 12 (thumb_cmc): overload" in exe.message
    assert rig.status.fault_motors == (12,)
    assert rig.bus.value(12, "torque_enable") == 0  # the motor shut itself down
    assert rig.bus.value(0, "torque_enable") == 1
    assert rig.reboot_faulted() == [12]
    assert rig.bus.value(12, "torque_enable") == 1 and rig.status.state == "streaming"


def test_one_crc_error_does_not_stop_a_trajectory_but_persistent_ones_do(rig):
    exe = rig.execute(validate_trajectory(NAMES, [0.3], [q_of(0.3)]))
    rig.bus.corrupt_crc(1)
    assert exe.wait(5.0) and exe.code == streamer.SUCCESSFUL
    exe = rig.execute(validate_trajectory(NAMES, [1.0], [q_of(0.0)]))
    assert wait_for(lambda: exe.progress > 0.1)
    rig.bus.corrupt_crc(10_000)
    assert exe.wait(5.0) and exe.code == streamer.HARDWARE_FAULT
    rig.bus.corrupt_crc(0)


def test_rejected_trajectory_sends_nothing(rig):
    assert wait_for(lambda: len(rig.states) > 2)
    rig.bus.clear_record()
    with pytest.raises(TrajectoryRejected):
        validate_trajectory(NAMES, [0.5, 1.0], [q_of(0.2), [0.0] * 15 + [9.0]])
    assert wait_for(lambda: len(rig.bus.packets()) > 10)  # the loop keeps reading
    assert rig.bus.writes(ct.GOAL_POSITION.address) == []


def test_speed_limit_holds_after_a_pause(rig):
    assert wait_for(lambda: len(rig.states) > 10)  # holding: no writes for a while
    rig.bus.clear_record()
    rig.command(q_of(1.0))
    assert wait_for(lambda: len([w for w in rig.bus.writes(ct.GOAL_POSITION.address) if w.motor_id == 1]) > 5)
    goals = [w.value() for w in rig.bus.writes(ct.GOAL_POSITION.address) if w.motor_id == 1]
    steps = np.abs(np.diff([conversions.sim_to_ticks(np.zeros(16))[1]] + goals)) * conversions.RAD_PER_TICK
    assert steps.max() <= 3.0 * 0.02 + conversions.RAD_PER_TICK


def test_whole_bus_power_cut_recovers_in_a_few_lines(rig, caplog):
    """Issue 23 in process: every motor quiet, then booting with torque off. The trajectory stops, the
    port never stays 'in use', the motors are configured again where they are, streaming resumes, and
    the log has one line per change of state."""
    import logging
    import time

    rig.summary_period = 0.5  # a fault that lasts is summed up this often (5 s in the driver)
    plan = validate_trajectory(NAMES, [1.0], [q_of(0.8)])
    exe = rig.execute(plan)
    assert wait_for(lambda: exe.progress > 0.2)
    with caplog.at_level(logging.INFO, logger="dcubed_ros.bus"):
        rig.bus.power_off()
        assert exe.wait(5.0) and exe.code == streamer.HARDWARE_FAULT and "all 16 motors" in exe.message
        time.sleep(1.2)
        assert not rig.client.port.is_using and rig.status.state == "retrying"
        rig.bus.power_on()
        assert rig.bus.values("torque_enable") == [0] * 16
        assert wait_for(lambda: rig.status.state == "streaming", 2.0)
    assert rig.bus.values("torque_enable") == [1] * 16 and rig.bus.values("goal_current") == [350] * 16
    lines = [r.getMessage() for r in caplog.records]
    assert "fault" in lines[0] and "retrying every" in lines[1] and "configured again" in lines[-1], lines
    summaries = lines[2:-1]  # 'still retrying' at most every 0.5 s of the ~1.2 s outage, nothing else
    assert 1 <= len(summaries) <= 3 and all("still retrying" in ln for ln in summaries), lines
    exe = rig.execute(validate_trajectory(NAMES, [0.3], [q_of(0.2)]))
    assert exe.wait(5.0) and exe.code == streamer.SUCCESSFUL


def test_a_derated_grasp_stays_below_the_temperature_limit(bus, caplog):
    """A grasp pressing with 550 mA would reach ~110 degC; derated to 250 mA near the limit (~42 degC
    steady state) the motor never shuts down: it cycles between the derating and restoring thresholds."""
    import logging
    import time

    from dcubed_ros.bus.thermal import ThermalConfig

    client = LeapHandClient(HandConfig(port=bus.port_name, latency_timer_ms=1, current_limit_ma=550))
    client.start()
    ctl = streamer.HandController(client, rate_hz=100.0, thermal=ThermalConfig(poll_hz=20.0, derate_current_ma=250))
    ctl.start()
    try:
        bus.obstruct(3, conversions.sim_to_ticks(q_of(0.3))[3])
        q = np.zeros(16)
        q[3] = 1.0
        ctl.command(q)
        assert wait_for(lambda: abs(bus.motors[3].current) > 549)
        with caplog.at_level(logging.INFO, logger="dcubed_ros.bus"):
            bus.heat_time_scale = 100.0  # 100 s of heat per wall second
            peak, deadline = 0.0, time.monotonic() + 4.0
            while time.monotonic() < deadline:
                peak = max(peak, bus.temperatures()[3])
                time.sleep(0.01)
        assert bus.motors[3].thermal.elapsed_s > 300.0
        assert 64.0 < peak < 70.0 and bus.value(3, "hardware_error_status") == 0
        assert bus.value(3, "torque_enable") == 1
        text = "\n".join(r.getMessage() for r in caplog.records)
        assert "current cap lowered from 550 to 250 mA" in text and "current cap back to 550 mA" in text
    finally:
        ctl.stop()
