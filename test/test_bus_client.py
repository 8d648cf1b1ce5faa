"""The LEAP hand client on dynamixel-sdk against the simulated bus: start-up lands in the control table,
clamping and speed limit, fresh readings, and each fault gives a clear exception naming the motor."""

import numpy as np
import pytest

from dcubed_ros.bus import control_table as ct
from dcubed_ros.bus import protocol as p
from dcubed_ros.bus.errors import (BusDisconnected, HardwareFault, MotorConfigError, MotorNotResponding)
from dcubed_ros.bus.leap_client import HandConfig, LeapHandClient
from dcubed_ros.hand import LOWER, UPPER, conversions




def make_client(bus, **kw):
    kw.setdefault("latency_timer_ms", 1)
    return LeapHandClient(HandConfig(port=bus.port_name, **kw))


@pytest.fixture
def client(bus):
    c = make_client(bus)
    c.start()
    yield c
    c.close()


def test_startup_sequence_lands_in_the_control_table(bus):
    c = make_client(bus, kp=600, ki=0, kd=200, current_limit_ma=350)
    c.start()
    assert bus.values("operating_mode") == [ct.MODE_CURRENT_BASED_POSITION] * 16
    side = {0, 4, 8}
    assert bus.values("position_p_gain") == [450 if i in side else 600 for i in range(16)]
    assert bus.values("position_i_gain") == [0] * 16
    assert bus.values("position_d_gain") == [150 if i in side else 200 for i in range(16)]
    assert bus.values("goal_current") == [350] * 16
    assert bus.values("torque_enable") == [1] * 16
    assert bus.values("return_delay_time") == [0] * 16
    assert bus.values("goal_position") == [2048] * 16  # holding where the fingers were
    # Order on the wire: Operating Mode by sync write before any torque enable; Goal Position set
    # before torque comes on (no jump); torque enabled motor by motor with a status reply.
    sent = bus.packets()
    mode_at = next(k for k, pkt in enumerate(sent) if pkt.instruction == p.SYNC_WRITE
                   and pkt.params[:2] == p.u16(ct.OPERATING_MODE.address))
    torque = [k for k, pkt in enumerate(sent) if pkt.instruction == p.WRITE
              and pkt.params[:2] == p.u16(ct.TORQUE_ENABLE.address) and pkt.params[2] == 1]
    goal_at = next(k for k, pkt in enumerate(sent) if pkt.instruction == p.SYNC_WRITE
                   and pkt.params[:2] == p.u16(ct.GOAL_POSITION.address))
    assert len(torque) == 16 and sorted(pkt.id for pkt in (sent[k] for k in torque)) == list(range(16))
    assert mode_at < goal_at < min(torque)
    c.close()


def test_start_goes_home_within_the_speed_limit(bus):
    bus.motors[2].poke("present_position", 2600)
    c = make_client(bus, max_joint_speed=20.0)
    c.start(home=True)
    assert bus.value(2, "goal_position") == 2048
    goals = [w.value() for w in bus.writes(ct.GOAL_POSITION.address) if w.motor_id == 2]
    assert goals[0] == 2600 and goals[-1] == 2048 and len(goals) > 3  # ramped, not one jump
    c.close()


def test_startup_names_a_missing_motor(bus):
    bus.silence(9)
    c = make_client(bus, ping_retries=2)
    with pytest.raises(MotorNotResponding) as info:
        c.start()
    assert info.value.motor_ids == (9,) and "motor 9 (ring_mcp_forward)" in str(info.value)
    assert bus.values("torque_enable") == [0] * 16


def test_current_cap_above_current_limit_is_refused(bus):
    c = make_client(bus, current_limit_ma=3000)
    with pytest.raises(MotorConfigError, match="exceeds Current Limit"):
        c.start()
    assert bus.values("torque_enable") == [0] * 16


def test_motor_in_shutdown_at_start_is_rebooted(bus):
    bus.raise_hardware_error(6, ct.HW_OVERLOAD)
    c = make_client(bus)
    c.start()
    assert bus.value(6, "hardware_error_status") == 0 and bus.value(6, "torque_enable") == 1
    assert any(pkt.instruction == p.REBOOT and pkt.id == 6 for pkt in bus.packets())
    c.close()
    bus.raise_hardware_error(6, ct.HW_OVERLOAD)
    with pytest.raises(HardwareFault, match="motor 6 .*overload"):
        make_client(bus, reboot_on_start_error=False).start()


def test_positions_are_clamped_and_rate_limited(client, bus):
    lo, hi = conversions.limit_ticks()
    bus.clear_record()
    for _ in range(40):
        client.write_positions(UPPER + 1.0)
    ticks = np.array([[w.value() for w in bus.writes(ct.GOAL_POSITION.address) if w.motor_id == i]
                      for i in range(16)])
    assert np.all(ticks <= hi[:, None]) and np.all(ticks >= lo[:, None])
    steps = np.abs(np.diff(ticks, axis=1)) * conversions.RAD_PER_TICK
    assert steps.max() <= client.config.max_joint_speed * 0.05 + conversions.RAD_PER_TICK
    with pytest.raises(ValueError, match="index_pip"):
        client.write_positions(np.where(np.arange(16) == 2, np.nan, 0.0))
    assert np.all(np.isfinite(client.commanded))


def test_no_goal_written_for_nan(client, bus):
    bus.clear_record()
    with pytest.raises(ValueError):
        client.write_positions(np.full(16, np.inf))
    assert bus.writes(ct.GOAL_POSITION.address) == []


def test_state_follows_the_motors(client, bus):
    client.config.max_joint_speed = 0.0
    q = np.clip(np.linspace(-0.3, 0.9, 16), LOWER, UPPER)
    client.write_positions(q)
    import time

    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline:
        state = client.read_state()
        if np.max(np.abs(state.position - q)) < 2 * conversions.RAD_PER_TICK:
            break
    truth = conversions.ticks_to_sim(bus.values("present_position"))
    assert np.max(np.abs(state.position - q)) < 2 * conversions.RAD_PER_TICK
    assert np.max(np.abs(client.read_state().position - truth)) <= 2 * conversions.RAD_PER_TICK
    assert state.ids == tuple(range(16)) and state.names[0] == "index_mcp_side"
    assert client.stats["fast_reads"] > 0 and client.stats["classic_reads"] == 0


def test_silent_motor_is_named_and_never_stale(client, bus):
    before = client.read_state()
    bus.silence(13)
    with pytest.raises(MotorNotResponding) as info:
        client.read_state()
    assert info.value.motor_ids == (13,) and "thumb_axl" in str(info.value)
    # The others can still be read, fresh.
    others = tuple(i for i in range(16) if i != 13)
    state = client.read_state(others)
    assert state.ids == others and state.stamp > before.stamp


def test_single_crc_error_is_retried_by_the_classic_read(client, bus):
    bus.corrupt_crc(1)
    state = client.read_state()
    assert len(state.ids) == 16
    assert client.stats["fast_read_failures"] == 1 and client.stats["classic_reads"] == 1
    assert client.fast_read  # one failure does not switch the fast read off


def test_falls_back_to_classic_sync_read_without_fast_read(client, bus):
    bus.fast_sync_read_supported = False
    for _ in range(4):
        assert len(client.read_state().ids) == 16
    assert not client.fast_read
    assert any(pkt.instruction == p.SYNC_READ for pkt in bus.packets())


def test_overload_is_seen_on_the_next_read(client, bus):
    client.read_state()
    bus.raise_hardware_error(10, ct.HW_OVERLOAD)
    with pytest.raises(HardwareFault) as info:
        client.read_state()
    assert info.value.bits == {10: ct.HW_OVERLOAD} and "motor 10 (ring_pip): overload" in str(info.value)
    assert info.value.state is not None and len(info.value.state.ids) == 16
    client.reboot([10])
    assert bus.value(10, "torque_enable") == 1 and bus.value(10, "goal_current") == 350
    client.check_hardware()


def test_disconnect_and_reconnect(client, bus):
    bus.disconnect()
    with pytest.raises(BusDisconnected):
        client.write_positions(np.zeros(16))
    assert not client.connected
    with pytest.raises(BusDisconnected):
        client.reconnect()
    bus.reconnect()
    client.reconnect()
    assert len(client.read_state().ids) == 16
    assert bus.values("torque_enable") == [1] * 16


def test_torque_off_and_on(client, bus):
    client.set_torque(False)
    assert bus.values("torque_enable") == [0] * 16
    bus.motors[3].poke("present_position", 2300)
    client.set_torque(True)
    assert bus.values("torque_enable") == [1] * 16
    assert bus.value(3, "goal_position") == 2300  # holds where it was moved to by hand


def test_shutdown_holds_or_releases(bus):
    c = make_client(bus)
    c.start()
    c.shutdown()
    assert bus.values("torque_enable") == [1] * 16
    c = make_client(bus)
    c.start()
    c.shutdown(release=True)
    assert bus.values("torque_enable") == [0] * 16


def test_tripped_bus_watchdog_is_rearmed(bus):
    import time

    c = make_client(bus, bus_watchdog_ms=40)
    c.start()
    assert bus.values("bus_watchdog") == [2] * 16
    deadline = time.monotonic() + 3.0
    while not all(m.watchdog_tripped for m in bus.motors.values()) and time.monotonic() < deadline:
        time.sleep(0.02)  # a quiet bus: the motors' watchdog runs out
        for m in bus.motors.values():
            m.update()
    assert bus.values("bus_watchdog") == [255] * 16
    c.check_hardware()
    assert bus.values("bus_watchdog") == [2] * 16
    c.config.max_joint_speed = 0.0
    c.write_positions(np.full(16, 0.2))
    assert bus.value(1, "goal_position") == conversions.sim_to_ticks(np.full(16, 0.2))[1]
    c.close()


def test_an_sdk_exception_does_not_leave_the_port_busy(client, monkeypatch):
    from dcubed_ros.bus.errors import CommunicationError

    def broken(*args):
        client.port.is_using = True
        raise IndexError("bytearray index out of range")

    monkeypatch.setattr(client.ph, "fastSyncReadRx", broken)
    assert len(client.read_state().ids) == 16  # the classic sync read took over
    assert client.stats["fast_read_failures"] == 1
    monkeypatch.setattr(client.ph, "rxPacket", broken)
    with pytest.raises(CommunicationError, match="IndexError"):
        client.read_state()
    assert not client.port.is_using
    monkeypatch.undo()
    assert len(client.read_state().ids) == 16


def test_whole_bus_quiet_is_named_at_once_and_never_leaves_the_port_busy(client, bus):
    """The path of issue 23: every motor silent. One read names all 16 (no ping per motor), a read of no
    motor makes no transfer, and the port is never left "in use" after a failed transfer."""
    import time

    bus.power_off()
    t0 = time.monotonic()
    with pytest.raises(MotorNotResponding) as info:
        client.read_state()
    assert info.value.motor_ids == tuple(range(16))
    assert time.monotonic() - t0 < 1.0  # three timeouts of a few ms, not 48 pings
    assert not client.port.is_using
    n = len(bus.packets())
    assert client.read_state(()).ids == () and len(bus.packets()) == n
    assert client.census(range(16)) == [] and not client.port.is_using
    bus.power_on()
    assert client.census(range(16)) == list(range(16))
    assert len(client.read_state().ids) == 16


def test_recover_configures_motors_that_lost_power_and_leaves_the_others(client, bus):
    client.config.max_joint_speed = 0.0
    client.write_positions(np.full(16, 0.3))
    held = conversions.sim_to_ticks(client.commanded)
    bus.power_off([2, 9])
    bus.motors[9].poke("present_position", 2300)  # moved by hand while limp
    bus.power_on([2, 9])
    bus.factory_reset(9)
    assert bus.value(9, "operating_mode") == ct.MODE_POSITION and bus.value(2, "torque_enable") == 0
    bus.clear_record()
    configured, errors = client.recover(range(16))
    assert configured == [2, 9] and errors == {}
    assert bus.values("torque_enable") == [1] * 16 and bus.values("goal_current") == [350] * 16
    assert bus.value(9, "operating_mode") == ct.MODE_CURRENT_BASED_POSITION and bus.value(9, "return_delay_time") == 0
    assert bus.value(9, "goal_position") == 2300  # holds where it is: no jump back
    assert [bus.value(i, "goal_position") for i in range(16) if i not in (2, 9)] == \
        [held[i] for i in range(16) if i not in (2, 9)]
    assert {w.motor_id for w in bus.writes(ct.GOAL_POSITION.address)} <= {2, 9}


def test_temperatures_and_a_lower_current_cap_that_configure_keeps(client, bus):
    temps = client.read_temperatures()
    assert sorted(temps) == list(range(16)) and all(20 <= t <= 30 for t in temps.values())
    assert client.temperature_limits == {i: 70 for i in range(16)}
    client.set_current_cap([4], 120)
    assert bus.value(4, "goal_current") == 120
    bus.power_off([4])
    bus.power_on([4])
    assert client.recover([4]) == ([4], {})
    assert bus.value(4, "goal_current") == 120  # still derated after the motor's reboot
    client.set_current_cap([4], None)
    assert bus.value(4, "goal_current") == 350


def test_an_adapter_gone_on_a_real_pty_is_a_disconnect(tmp_path):
    """A pty whose other end closes fails as a pulled USB adapter: EIO from termios (tcflush) and from
    pyserial. Each is BusDisconnected, the open fails while the path is gone, and the port comes back."""
    from dcubed_ros.bus.pty_server import PtyServer

    link = str(tmp_path / "leap_hand")
    with PtyServer(link=link) as server:
        c = LeapHandClient(HandConfig(port=link, latency_timer_ms=50))
        c.start()
        server.unplug()
        with pytest.raises(BusDisconnected):
            c.read_state()
        assert not c.connected
        with pytest.raises(BusDisconnected, match="cannot open"):
            c.open()
        server.replug()
        c.open()
        assert c.recover(range(16)) == ([], {})  # the motors kept power: nothing to configure
        assert len(c.read_state().ids) == 16
        c.close()
