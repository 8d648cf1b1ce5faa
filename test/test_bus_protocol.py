"""Protocol 2.0 framing: CRC-16/BUYPASS, byte stuffing, packet parsing, the fast-sync-read reply."""
import random

import pytest

from dcubed_ros.bus import protocol as p


def test_crc16_catalogue_check_value():
    assert p.crc16(b"123456789") == 0xFEE8  # CRC-16/BUYPASS check value


@pytest.mark.parametrize("packet, crc", [
    # e-manual examples (ID 1): ping, and read of Present Position (132, 4 bytes)
    (bytes.fromhex("FFFFFD0001030001"), bytes.fromhex("194E")),
    (bytes.fromhex("FFFFFD0001070002840004 00".replace(" ", "")), bytes.fromhex("1D15")),
])
def test_crc16_emanual_examples(packet, crc):
    value = p.crc16(packet)
    assert bytes((value & 0xFF, value >> 8)) == crc


def test_crc16_agrees_with_dynamixel_sdk():
    from dynamixel_sdk import PacketHandler

    ph = PacketHandler(2.0)
    rng = random.Random(3)
    for n in (0, 1, 7, 64, 300):
        data = bytes(rng.randrange(256) for _ in range(n))
        assert p.crc16(data) == ph.updateCRC(0, list(data), n)


def test_instruction_packet_matches_sdk_ping():
    assert p.instruction_packet(1, p.PING) == bytes.fromhex("FFFFFD0001030001194E")


def test_stuffing_round_trip_and_length():
    body = bytes([p.WRITE, 0x74, 0x00, 0xFF, 0xFF, 0xFD, 0x12])
    stuffed = p.stuff(body)
    assert stuffed == bytes([p.WRITE, 0x74, 0x00, 0xFF, 0xFF, 0xFD, 0xFD, 0x12])
    assert p.unstuff(stuffed) == body
    pkt = p.instruction_packet(3, p.WRITE, body[1:])
    assert pkt[5] | pkt[6] << 8 == len(stuffed) + 2  # LEN counts the stuffing byte
    parsed = p.parse_packet(pkt)
    assert parsed.crc_ok and parsed.id == 3 and parsed.params == body[1:]
    # The SDK sends instruction packets unstuffed: still parsed as sent.
    raw = p.instruction_packet(3, p.WRITE, body[1:], stuffing=False)
    assert p.parse_packet(raw).params == body[1:]


def test_status_packet_parse():
    pkt = p.status_packet(7, p.ERR_ALERT | p.ERR_ACCESS, b"\x01\x02")
    parsed = p.parse_packet(pkt)
    assert (parsed.id, parsed.instruction, parsed.error, parsed.params, parsed.crc_ok) == (
        7, p.STATUS, 0x87, b"\x01\x02", True)
    assert p.describe_error(0x87) == "access error, hardware alert"


def test_stream_parser_resyncs_over_garbage_and_split_feeds():
    a = p.instruction_packet(1, p.PING)
    b = p.instruction_packet(2, p.READ, p.read_params(132, 4))
    bad = bytearray(p.instruction_packet(4, p.PING))
    bad[-1] ^= 0xFF
    stream = b"\x00\xff\x13" + a + bytes(bad) + b
    parser = p.StreamParser()
    got = []
    for i in range(0, len(stream), 5):
        got += parser.feed(stream[i:i + 5])
    assert [(g.id, g.crc_ok) for g in got] == [(1, True), (4, False), (2, True)]
    assert got[2].params == p.read_params(132, 4)


def test_fast_sync_read_reply_layout():
    blocks = [(0, 0, b"\x01\x02"), (0x80, 5, b"\x03\x04")]
    pkt = p.fast_sync_read_reply(blocks)
    assert pkt[4] == p.BROADCAST_ID and pkt[7] == p.STATUS
    assert pkt[5] | pkt[6] << 8 == 1 + 2 * (2 + 4)
    assert p.crc16(pkt[:-2]) == pkt[-2] | pkt[-1] << 8
    assert pkt[8:12] == bytes([0, 0, 1, 2])
    # the first block's CRC is the CRC of the packet up to it
    assert p.crc16(pkt[:12]) == pkt[12] | pkt[13] << 8
    assert pkt[14:18] == bytes([0x80, 5, 3, 4])
