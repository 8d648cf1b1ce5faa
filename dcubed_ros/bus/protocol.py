"""Dynamixel Protocol 2.0 on the wire: packet layout, CRC-16, byte stuffing, a stream parser.

Instruction packet:  FF FF FD 00 | ID | LEN_L LEN_H | INST | PARAM... | CRC_L CRC_H   (LEN = params + 3)
Status packet:       FF FF FD 00 | ID | LEN_L LEN_H | 0x55 | ERR | PARAM... | CRC_L CRC_H (LEN = params + 4)

The CRC is CRC-16/BUYPASS (polynomial 0x8005, initial value 0, MSB first, no reflection, no final XOR)
over every byte from the first FF up to the last parameter, sent little-endian. When FF FF FD occurs
after the header (in INST..params) the sender inserts an extra FD, which LEN counts; the receiver
removes it after checking the CRC. dynamixel-sdk's Python ``txPacket`` drops the stuffed copy, so
instruction packets arrive unstuffed: a receiver here tolerates both. Fast-sync-read replies are not
stuffed at all.

This module is used by the simulated bus (device side) and by tests; the hand client talks through
dynamixel-sdk itself.
"""
from __future__ import annotations

from dataclasses import dataclass

HEADER = b"\xff\xff\xfd\x00"
BROADCAST_ID = 0xFE
MAX_ID = 0xFC

# Instructions
PING = 0x01
READ = 0x02
WRITE = 0x03
REG_WRITE = 0x04
ACTION = 0x05
FACTORY_RESET = 0x06
REBOOT = 0x08
CLEAR = 0x10
STATUS = 0x55
SYNC_READ = 0x82
SYNC_WRITE = 0x83
FAST_SYNC_READ = 0x8A
BULK_READ = 0x92
BULK_WRITE = 0x93
FAST_BULK_READ = 0x9A

INSTRUCTION_NAMES = {
    PING: "PING", READ: "READ", WRITE: "WRITE", REG_WRITE: "REG_WRITE", ACTION: "ACTION",
    FACTORY_RESET: "FACTORY_RESET", REBOOT: "REBOOT", CLEAR: "CLEAR", STATUS: "STATUS",
    SYNC_READ: "SYNC_READ", SYNC_WRITE: "SYNC_WRITE", FAST_SYNC_READ: "FAST_SYNC_READ",
    BULK_READ: "BULK_READ", BULK_WRITE: "BULK_WRITE", FAST_BULK_READ: "FAST_BULK_READ",
}

# Status error byte: bit 7 is the hardware alert, the low 7 bits one of these results.
ERR_NONE = 0x00
ERR_RESULT_FAIL = 0x01
ERR_INSTRUCTION = 0x02
ERR_CRC = 0x03
ERR_DATA_RANGE = 0x04
ERR_DATA_LENGTH = 0x05
ERR_DATA_LIMIT = 0x06
ERR_ACCESS = 0x07
ERR_ALERT = 0x80

ERROR_NAMES = {
    ERR_RESULT_FAIL: "result fail", ERR_INSTRUCTION: "instruction error", ERR_CRC: "CRC error",
    ERR_DATA_RANGE: "data range error", ERR_DATA_LENGTH: "data length error",
    ERR_DATA_LIMIT: "data limit error", ERR_ACCESS: "access error",
}


def describe_error(err: int) -> str:
    parts = []
    if err & 0x7F:
        parts.append(ERROR_NAMES.get(err & 0x7F, f"error {err & 0x7F}"))
    if err & ERR_ALERT:
        parts.append("hardware alert")
    return ", ".join(parts) or "no error"


# --- CRC-16/BUYPASS ------------------------------------------------------------------------------------

def _make_crc_table(poly: int = 0x8005) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        reg = byte << 8
        for _ in range(8):
            reg = ((reg << 1) ^ poly) if reg & 0x8000 else (reg << 1)
        table.append(reg & 0xFFFF)
    return tuple(table)


_CRC_TABLE = _make_crc_table()


def crc16(data, crc: int = 0) -> int:
    """CRC-16/BUYPASS of ``data`` (bytes or a sequence of ints), continuing from ``crc``."""
    table = _CRC_TABLE
    for b in data:
        crc = ((crc << 8) & 0xFFFF) ^ table[((crc >> 8) ^ b) & 0xFF]
    return crc


# --- stuffing -------------------------------------------------------------------------------------------

def stuff(body: bytes) -> bytes:
    """Insert FD after every FF FF FD in ``body`` (the INST..params part of a packet).

    The header's FF FF FD is not part of ``body``, but the bytes just before the body (LEN_H etc.)
    cannot form FF FF FD with it in practice; the search is over the body alone, as the SDK does it.
    """
    out = bytearray()
    for b in body:
        out.append(b)
        if b == 0xFD and len(out) >= 3 and out[-2] == 0xFF and out[-3] == 0xFF:
            out.append(0xFD)
    return bytes(out)


def unstuff(body: bytes) -> bytes:
    """Remove the FD that follows each FF FF FD FD in ``body``; unstuffed FF FF FD X is kept as is."""
    out = bytearray()
    i = 0
    n = len(body)
    while i < n:
        b = body[i]
        out.append(b)
        if b == 0xFD and len(out) >= 3 and out[-2] == 0xFF and out[-3] == 0xFF and i + 1 < n and body[i + 1] == 0xFD:
            i += 1  # skip the stuffing byte
        i += 1
    return bytes(out)


# --- building -------------------------------------------------------------------------------------------

def _frame(dxl_id: int, body: bytes, stuffing: bool) -> bytes:
    if stuffing:
        body = stuff(body)
    length = len(body) + 2
    head = HEADER + bytes((dxl_id & 0xFF, length & 0xFF, (length >> 8) & 0xFF))
    pkt = head + body
    crc = crc16(pkt)
    return pkt + bytes((crc & 0xFF, crc >> 8))


def instruction_packet(dxl_id: int, instruction: int, params: bytes = b"", stuffing: bool = True) -> bytes:
    return _frame(dxl_id, bytes((instruction,)) + bytes(params), stuffing)


def status_packet(dxl_id: int, error: int, params: bytes = b"", stuffing: bool = True) -> bytes:
    return _frame(dxl_id, bytes((STATUS, error & 0xFF)) + bytes(params), stuffing)


def fast_sync_read_reply(blocks: list[tuple[int, int, bytes]]) -> bytes:
    """The one status packet of a fast sync read: per device ERR, ID, DATA, CRC (no stuffing).

    ``blocks`` is [(error, id, data)] in request order. The CRC after each block is the CRC of the
    packet so far (cumulative), so the last one is the packet CRC.
    """
    length = 1 + sum(len(d) + 4 for _, _, d in blocks)  # LEN = INST + each (ERR, ID, DATA, CRC)
    pkt = bytearray(HEADER + bytes((BROADCAST_ID, length & 0xFF, (length >> 8) & 0xFF, STATUS)))
    for err, dxl_id, data in blocks:
        pkt += bytes((err & 0xFF, dxl_id & 0xFF)) + bytes(data)
        crc = crc16(pkt)
        pkt += bytes((crc & 0xFF, crc >> 8))
    return bytes(pkt)


def u16(v: int) -> bytes:
    return bytes((v & 0xFF, (v >> 8) & 0xFF))


def le_bytes(value: int, size: int) -> bytes:
    return (value & ((1 << (8 * size)) - 1)).to_bytes(size, "little")


def read_params(address: int, length: int) -> bytes:
    return u16(address) + u16(length)


# --- parsing --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Packet:
    """One framed packet: ``params`` is unstuffed; for a status packet ``error`` is set and ``params``
    excludes it. ``raw`` is the bytes as they came on the wire; ``crc_ok`` whether its CRC matched."""
    id: int
    instruction: int
    params: bytes
    raw: bytes
    crc_ok: bool
    error: int | None = None

    @property
    def name(self) -> str:
        return INSTRUCTION_NAMES.get(self.instruction, f"0x{self.instruction:02X}")


def parse_packet(raw: bytes, unstuffing: bool = True) -> Packet:
    """Parse one complete packet (header through CRC)."""
    if len(raw) < 10 or raw[:4] != HEADER:
        raise ValueError("not a Protocol 2.0 packet")
    length = raw[5] | (raw[6] << 8)
    if len(raw) != 7 + length:
        raise ValueError(f"packet length field {length} does not match {len(raw)} bytes")
    crc_ok = crc16(raw[:-2]) == (raw[-2] | (raw[-1] << 8))
    body = raw[7:-2]
    if unstuffing:
        body = unstuff(body)
    inst = body[0]
    if inst == STATUS:
        return Packet(raw[4], inst, bytes(body[2:]), bytes(raw), crc_ok, body[1] if len(body) > 1 else None)
    return Packet(raw[4], inst, bytes(body[1:]), bytes(raw), crc_ok)


class StreamParser:
    """Splits a byte stream into packets. Garbage before a header is dropped; a partial packet waits
    for more bytes. ``feed`` returns the complete packets found (CRC failures included, flagged)."""

    MAX_LENGTH = 1024

    def __init__(self):
        self.buf = bytearray()

    def reset(self):
        self.buf.clear()

    def feed(self, data) -> list[Packet]:
        self.buf += bytes(data)
        out = []
        while True:
            start = self.buf.find(HEADER)
            if start < 0:
                # keep a possible partial header at the end
                keep = 0
                for k in (3, 2, 1):
                    if self.buf.endswith(HEADER[:k]):
                        keep = k
                        break
                del self.buf[:len(self.buf) - keep]
                return out
            if start:
                del self.buf[:start]
            if len(self.buf) < 7:
                return out
            length = self.buf[5] | (self.buf[6] << 8)
            if length < 3 or length > self.MAX_LENGTH:
                del self.buf[:1]  # not a real header
                continue
            total = 7 + length
            if len(self.buf) < total:
                return out
            raw = bytes(self.buf[:total])
            del self.buf[:total]
            out.append(parse_packet(raw))
