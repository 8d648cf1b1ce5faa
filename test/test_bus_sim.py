"""The simulated bus through dynamixel-sdk's unmodified PortHandler/PacketHandler: what real XC330s answer,
the control-table rules, dynamics, faults, and the same over a pseudo-terminal."""
import time

import pytest

import dynamixel_sdk as sdk
import dynamixel_sdk.port_handler as port_handler

from dcubed_ros.bus import control_table as ct
from dcubed_ros.bus import fake_serial
from dcubed_ros.bus import protocol as p


@pytest.fixture
def fast_timeouts(monkeypatch):
    monkeypatch.setattr(port_handler, "LATENCY_TIMER", 1)




@pytest.fixture
def port(bus, fast_timeouts):
    fake_serial.install()
    port = sdk.PortHandler(bus.port_name)
    # As the LEAP API does it: open (1 Mbps), then change the baud: serial.Serial is built twice.
    assert port.openPort()
    assert port.setBaudRate(4_000_000)
    yield port
    port.closePort()


@pytest.fixture
def ph():
    return sdk.PacketHandler(2.0)


def ping_over_pty(ph, port, dxl_id, tries=3):
    """Ping through a pty served by a thread or process on this loaded 2-CPU machine: a reply delayed
    past the SDK's timeout by scheduling is tried again (timing is not what these tests check)."""
    for _ in range(tries):
        got = ph.ping(port, dxl_id)
        if got[1] == sdk.COMM_SUCCESS:
            break
    return got


def test_ping_every_motor_and_broadcast(port, ph):
    for i in range(16):
        model, result, error = ph.ping(port, i)
        assert (model, result, error) == (ct.MODEL_XC330_M288, sdk.COMM_SUCCESS, 0)
    assert ph.ping(port, 16)[1] == sdk.COMM_RX_TIMEOUT
    found, result = ph.broadcastPing(port)
    assert result == sdk.COMM_SUCCESS and sorted(found) == list(range(16))


def test_wrong_baud_gets_no_answer(bus, fast_timeouts, ph):
    fake_serial.install()
    port = sdk.PortHandler(bus.port_name)
    assert port.openPort()  # 1 Mbps; the motors talk at 4 Mbps
    assert ph.ping(port, 0)[1] == sdk.COMM_RX_TIMEOUT
    port.closePort()


def test_access_rules(port, ph, bus):
    # EEPROM with torque off: fine; read back.
    assert ph.write1ByteTxRx(port, 2, ct.OPERATING_MODE.address, 5) == (sdk.COMM_SUCCESS, 0)
    assert ph.read1ByteTxRx(port, 2, ct.OPERATING_MODE.address) == (5, sdk.COMM_SUCCESS, 0)
    # Torque on: EEPROM is locked (access error), RAM is not.
    assert ph.write1ByteTxRx(port, 2, ct.TORQUE_ENABLE.address, 1) == (sdk.COMM_SUCCESS, 0)
    assert ph.write1ByteTxRx(port, 2, ct.OPERATING_MODE.address, 3) == (sdk.COMM_SUCCESS, p.ERR_ACCESS)
    assert bus.value(2, "operating_mode") == 5
    assert ph.write2ByteTxRx(port, 2, ct.POSITION_P_GAIN.address, 700) == (sdk.COMM_SUCCESS, 0)
    # Read-only field, value out of range, Goal Current beyond Current Limit.
    assert ph.write4ByteTxRx(port, 2, ct.PRESENT_POSITION.address, 0)[1] == p.ERR_ACCESS
    assert ph.write1ByteTxRx(port, 2, ct.TORQUE_ENABLE.address, 2)[1] == p.ERR_DATA_RANGE
    assert ph.write2ByteTxRx(port, 2, ct.GOAL_CURRENT.address, 3000)[1] == p.ERR_DATA_LIMIT
    assert bus.value(2, "goal_current") == 2352  # unchanged: Current Limit after the mode switch
    # Partial field.
    assert ph.write1ByteTxRx(port, 2, ct.GOAL_POSITION.address, 0)[1] == p.ERR_DATA_LENGTH


def test_mode_switch_resets_gains_and_goal_current(port, ph, bus):
    assert ph.write2ByteTxRx(port, 4, ct.POSITION_P_GAIN.address, 321)[1] == 0
    assert ph.write2ByteTxRx(port, 4, ct.CURRENT_LIMIT.address, 1000)[1] == 0
    assert ph.write2ByteTxRx(port, 4, ct.GOAL_CURRENT.address, 100)[1] == 0
    assert ph.write1ByteTxRx(port, 4, ct.OPERATING_MODE.address, 5)[1] == 0
    assert bus.value(4, "position_p_gain") == ct.POSITION_P_GAIN.default
    assert bus.value(4, "goal_current") == 1000


def test_position_limits_only_in_position_mode(port, ph):
    # Mode 3 (default): Goal Position outside Min/Max Position Limit is refused.
    assert ph.write4ByteTxRx(port, 1, ct.GOAL_POSITION.address, 5000)[1] == p.ERR_DATA_LIMIT
    assert ph.write1ByteTxRx(port, 1, ct.OPERATING_MODE.address, 5)[1] == 0
    assert ph.write4ByteTxRx(port, 1, ct.GOAL_POSITION.address, 5000)[1] == 0  # mode 5 ignores them


def test_dynamics_under_the_current_cap(port, ph, bus):
    for i in (0, 1):
        assert ph.write1ByteTxRx(port, i, ct.OPERATING_MODE.address, 5)[1] == 0
        assert ph.write2ByteTxRx(port, i, ct.GOAL_CURRENT.address, 350 if i == 0 else 0)[1] == 0
        assert ph.write1ByteTxRx(port, i, ct.TORQUE_ENABLE.address, 1)[1] == 0
        assert ph.write4ByteTxRx(port, i, ct.GOAL_POSITION.address, 2300)[1] == 0
    # Motor 2 has torque off: a goal does nothing.
    assert ph.write4ByteTxRx(port, 2, ct.GOAL_POSITION.address, 2300)[1] == 0
    deadline = time.monotonic() + 5.0
    while abs(bus.value(0, "present_position") - 2300) > 1 and time.monotonic() < deadline:
        time.sleep(0.02)
    pos = [ph.read4ByteTxRx(port, i, ct.PRESENT_POSITION.address)[0] for i in range(3)]
    assert abs(pos[0] - 2300) <= 1
    assert pos[1] == 2048  # zero current cap: no motion
    assert pos[2] == 2048  # no torque: no motion


def test_sync_write_and_both_sync_reads(port, ph, bus):
    w = sdk.GroupSyncWrite(port, ph, ct.POSITION_P_GAIN.address, 2)
    for i in range(16):
        w.addParam(i, [i, 3])
    assert w.txPacket() == sdk.COMM_SUCCESS
    assert bus.values("position_p_gain") == [3 * 256 + i for i in range(16)]
    # Return Delay Time 0: with the default 500 us x 16 motors the classic sync read outlasts the
    # SDK's timeout at LATENCY_TIMER 1 (as on a real bus).
    w = sdk.GroupSyncWrite(port, ph, ct.RETURN_DELAY_TIME.address, 1)
    for i in range(16):
        w.addParam(i, [0])
    assert w.txPacket() == sdk.COMM_SUCCESS
    r = sdk.GroupSyncRead(port, ph, ct.STATE_ADDRESS, ct.STATE_LENGTH)
    for i in range(16):
        r.addParam(i)
    assert r.fastSyncRead() == sdk.COMM_SUCCESS
    fast = [r.getData(i, ct.PRESENT_POSITION.address, 4) for i in range(16)]
    assert r.txRxPacket() == sdk.COMM_SUCCESS
    classic = [r.getData(i, ct.PRESENT_POSITION.address, 4) for i in range(16)]
    assert fast == classic == [2048] * 16
    b = sdk.GroupBulkRead(port, ph)
    b.addParam(3, ct.MODEL_NUMBER.address, 2)
    b.addParam(9, ct.PRESENT_POSITION.address, 4)
    assert b.txRxPacket() == sdk.COMM_SUCCESS
    assert (b.getData(3, 0, 2), b.getData(9, 132, 4)) == (ct.MODEL_XC330_M288, 2048)
    kinds = [pkt.instruction for pkt in bus.packets()]
    assert {p.SYNC_WRITE, p.FAST_SYNC_READ, p.SYNC_READ, p.BULK_READ} <= set(kinds)


def test_packet_record_lists_writes(port, ph, bus):
    ph.write4ByteTxRx(port, 6, ct.GOAL_POSITION.address, 2100)
    w = sdk.GroupSyncWrite(port, ph, ct.GOAL_POSITION.address, 4)
    w.addParam(7, list((2200).to_bytes(4, "little")))
    w.txPacket()
    writes = bus.writes(ct.GOAL_POSITION.address)
    assert [(x.motor_id, x.value(), x.instruction) for x in writes] == [(6, 2100, "WRITE"), (7, 2200, "SYNC_WRITE")]


def test_silent_motor(port, ph, bus):
    bus.silence(5)
    assert ph.ping(port, 5)[1] == sdk.COMM_RX_TIMEOUT
    r = sdk.GroupSyncRead(port, ph, ct.STATE_ADDRESS, ct.STATE_LENGTH)
    for i in range(16):
        r.addParam(i)
    assert r.fastSyncRead() != sdk.COMM_SUCCESS
    assert not r.isAvailable(0, ct.PRESENT_POSITION.address, 4)
    assert r.txRxPacket() != sdk.COMM_SUCCESS
    bus.silence(5, False)
    assert ph.ping(port, 5)[1] == sdk.COMM_SUCCESS


def test_crc_corruption(port, ph, bus):
    bus.corrupt_crc(1)
    assert ph.read1ByteTxRx(port, 0, ct.OPERATING_MODE.address)[1] == sdk.COMM_RX_CORRUPT
    assert ph.read1ByteTxRx(port, 0, ct.OPERATING_MODE.address)[1] == sdk.COMM_SUCCESS


def test_overload_alert_shutdown_and_reboot(port, ph, bus):
    assert ph.write1ByteTxRx(port, 3, ct.TORQUE_ENABLE.address, 1)[1] == 0
    bus.raise_hardware_error(3, ct.HW_OVERLOAD)
    value, result, error = ph.read1ByteTxRx(port, 3, ct.HARDWARE_ERROR_STATUS.address)
    assert (value, result, error) == (ct.HW_OVERLOAD, sdk.COMM_SUCCESS, p.ERR_ALERT)
    assert ph.read1ByteTxRx(port, 3, ct.TORQUE_ENABLE.address)[0] == 0  # shutdown: limp
    assert ph.write1ByteTxRx(port, 3, ct.TORQUE_ENABLE.address, 1)[1] & 0x7F == p.ERR_ACCESS
    assert ph.reboot(port, 3) == (sdk.COMM_SUCCESS, p.ERR_ALERT)  # the reply still carries the alert
    assert ph.read1ByteTxRx(port, 3, ct.HARDWARE_ERROR_STATUS.address) == (0, sdk.COMM_SUCCESS, 0)
    assert ph.write1ByteTxRx(port, 3, ct.TORQUE_ENABLE.address, 1) == (sdk.COMM_SUCCESS, 0)


def test_bus_watchdog(port, ph, bus):
    assert ph.write1ByteTxRx(port, 8, ct.OPERATING_MODE.address, 5)[1] == 0
    assert ph.write1ByteTxRx(port, 8, ct.BUS_WATCHDOG.address, 1)[1] == 0  # 20 ms
    assert ph.write1ByteTxRx(port, 8, ct.TORQUE_ENABLE.address, 1)[1] == 0
    deadline = time.monotonic() + 2.0
    while not bus.motors[8].watchdog_tripped and time.monotonic() < deadline:
        time.sleep(0.03)
        bus.motors[8].update()
    assert ph.read1ByteTxRx(port, 8, ct.BUS_WATCHDOG.address)[0] == 0xFF
    assert ph.write4ByteTxRx(port, 8, ct.GOAL_POSITION.address, 2100)[1] == p.ERR_DATA_RANGE
    assert ph.write1ByteTxRx(port, 8, ct.BUS_WATCHDOG.address, 0)[1] == 0
    assert ph.write4ByteTxRx(port, 8, ct.GOAL_POSITION.address, 2100)[1] == 0


def test_disconnect(bus, port, ph):
    import serial

    bus.disconnect()
    with pytest.raises(serial.SerialException):
        ph.ping(port, 0)
    port.is_using = False
    with pytest.raises(serial.SerialException):
        port.openPort()
    bus.reconnect()
    assert port.openPort() and port.setBaudRate(4_000_000)
    assert ph.ping(port, 0)[1] == sdk.COMM_SUCCESS


def test_fake_serial_surface(bus):
    s = fake_serial.FakeSerial(port=bus.port_name, baudrate=4_000_000, timeout=0)
    assert s.write([0xFF, 0xFF, 0xFD, 0x00, 0x01, 0x03, 0x00, 0x01, 0x19, 0x4E]) == 10  # a list of ints
    got = b""
    deadline = time.monotonic() + 1.0
    while len(got) < 14 and time.monotonic() < deadline:
        got += s.read(14 - len(got))  # non-blocking: what has arrived so far
    status = p.parse_packet(got)
    assert status.crc_ok and status.id == 1 and status.params[:2] == p.u16(ct.MODEL_XC330_M288)
    assert s.in_waiting == 0 and s.read(10) == b""
    s.close()


@pytest.fixture
def tolerant_timeouts(monkeypatch):
    """Over a pty the answer comes from another thread or process; on this shared 2-CPU machine the
    scheduler can hold it back past the SDK's default 34 ms timeout (a late reply then confuses the
    next read). These tests check bytes, not timing: give the SDK ~100 ms, and a short GIL switch
    interval, since the SDK busy-waits for status packets holding the GIL."""
    import sys

    monkeypatch.setattr(port_handler, "LATENCY_TIMER", 50)
    old = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)
    yield
    sys.setswitchinterval(old)


def test_serves_over_a_pty(ph, tolerant_timeouts):
    from dcubed_ros.bus.pty_server import PtyServer

    with PtyServer() as server:
        port = sdk.PortHandler(server.path)  # a real pyserial port on /dev/pts/N
        assert port.openPort() and port.setBaudRate(4_000_000)
        assert ping_over_pty(ph, port, 15)[:2] == (ct.MODEL_XC330_M288, sdk.COMM_SUCCESS)
        r = sdk.GroupSyncRead(port, ph, ct.STATE_ADDRESS, ct.STATE_LENGTH)
        for i in range(16):
            r.addParam(i)
        assert any(r.fastSyncRead() == sdk.COMM_SUCCESS for _ in range(3))
        assert r.getData(11, ct.PRESENT_POSITION.address, 4) == 2048
        assert ph.write1ByteTxRx(port, 11, ct.field("led").address, 1)[1] == 0
        assert server.bus.value(11, "led") == 1
        port.closePort()


def test_pty_server_command_prints_its_pty(tolerant_timeouts):
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "dcubed_ros.bus.pty_server"], stdout=subprocess.PIPE, text=True)
    try:
        path = proc.stdout.readline().strip()
        assert path.startswith("/dev/pts/")
        port = sdk.PortHandler(path)
        assert port.openPort() and port.setBaudRate(4_000_000)
        assert ping_over_pty(sdk.PacketHandler(2.0), port, 0)[:2] == (ct.MODEL_XC330_M288, sdk.COMM_SUCCESS)
        port.closePort()
    finally:
        proc.terminate()
        assert proc.wait(timeout=10) == 0


def test_timed_crc_corruption(port, ph, bus):
    bus.corrupt_crc(seconds=0.2)
    assert all(ph.read1ByteTxRx(port, i, ct.OPERATING_MODE.address)[1] == sdk.COMM_RX_CORRUPT for i in range(16))
    time.sleep(0.25)
    assert ph.read1ByteTxRx(port, 0, ct.OPERATING_MODE.address)[1] == sdk.COMM_SUCCESS


def test_power_cut_boots_with_ram_defaults_and_factory_reset_keeps_id_and_baud(port, ph, bus):
    assert ph.write1ByteTxRx(port, 4, ct.OPERATING_MODE.address, 5)[1] == 0
    assert ph.write2ByteTxRx(port, 4, ct.POSITION_P_GAIN.address, 700)[1] == 0
    assert ph.write1ByteTxRx(port, 4, ct.TORQUE_ENABLE.address, 1)[1] == 0
    bus.power_off([4])
    assert ph.ping(port, 4)[1] == sdk.COMM_RX_TIMEOUT
    bus.power_on([4])
    assert ph.read1ByteTxRx(port, 4, ct.TORQUE_ENABLE.address)[0] == 0        # RAM: default
    assert ph.read2ByteTxRx(port, 4, ct.POSITION_P_GAIN.address)[0] == 1100   # RAM: default
    assert ph.read1ByteTxRx(port, 4, ct.OPERATING_MODE.address)[0] == 5       # EEPROM: kept
    bus.factory_reset(4)
    assert ph.read1ByteTxRx(port, 4, ct.OPERATING_MODE.address)[0] == ct.MODE_POSITION
    assert ph.read1ByteTxRx(port, 4, ct.RETURN_DELAY_TIME.address)[0] == 250
    assert ph.ping(port, 4)[1] == sdk.COMM_SUCCESS  # same ID, same baud


def test_heat_overheating_shutdown_and_cooling(port, ph, bus):
    """Current heats a motor to its steady state (ambient + 280 degC/A^2), at the Temperature Limit it raises
    the overheating bit and goes limp, and it cools with the torque off."""
    from dcubed_ros.bus import sim_thermal

    m = bus.motors[2]
    assert m.thermal.steady_state(350) == pytest.approx(25 + 280 * 0.35 ** 2)
    assert ph.write1ByteTxRx(port, 2, ct.OPERATING_MODE.address, 5)[1] == 0
    assert ph.write1ByteTxRx(port, 2, ct.TORQUE_ENABLE.address, 1)[1] == 0
    bus.obstruct(2, 2100)  # an object: the finger stops there, pressing with its whole cap
    assert ph.write4ByteTxRx(port, 2, ct.GOAL_POSITION.address, 2600)[1] == 0
    time.sleep(0.05)
    m.update()
    assert m.q == pytest.approx(2100) and abs(m.current) == pytest.approx(2352, rel=1e-3)
    bus.heat_time_scale = 1000.0  # 2.352 A: steady state far above 70 degC, reached in ms of wall time
    deadline = time.monotonic() + 2.0
    while not m.hardware_error & ct.HW_OVERHEATING and time.monotonic() < deadline:
        time.sleep(0.005)
        m.update()
    value, result, error = ph.read1ByteTxRx(port, 2, ct.HARDWARE_ERROR_STATUS.address)
    assert (value, error) == (ct.HW_OVERHEATING, p.ERR_ALERT)
    assert ph.read1ByteTxRx(port, 2, ct.TORQUE_ENABLE.address)[0] == 0
    assert ph.read1ByteTxRx(port, 2, ct.PRESENT_TEMPERATURE.address)[0] >= 70
    hot = m.thermal.temperature_c
    time.sleep(0.05)
    assert bus.temperatures()[2] < hot  # cooling: no current with the torque off
    assert bus.temperatures()[3] == pytest.approx(sim_thermal.AMBIENT_C)  # an idle motor stays at ambient


def test_pty_server_unplug_and_replug_behind_a_link(tmp_path, ph, tolerant_timeouts):
    import os

    from dcubed_ros.bus.pty_server import PtyServer

    link = str(tmp_path / "leap_hand")
    with PtyServer(link=link) as server:
        port = sdk.PortHandler(link)
        assert port.openPort() and port.setBaudRate(4_000_000)
        assert ping_over_pty(ph, port, 3)[1] == sdk.COMM_SUCCESS
        server.unplug()
        assert not os.path.exists(link)
        port.is_using = False
        with pytest.raises(Exception):
            ph.ping(port, 3)
        server.replug()
        assert os.path.islink(link) and os.path.exists(os.path.realpath(link))
        port = sdk.PortHandler(link)
        assert port.openPort() and port.setBaudRate(4_000_000)
        assert ping_over_pty(ph, port, 3)[1] == sdk.COMM_SUCCESS
        port.closePort()
