"""Dynamixel Protocol 2.0 packets: CRC-16, byte stuffing, encoding, and a decoder for a byte stream.

Written from the ROBOTIS e-Manual (Protocol 2.0, XM430-W350), independently of the SDK, so that the SDK
talking to the emulator is a real test of both.
"""

from __future__ import annotations

from dataclasses import dataclass

HEADER = bytes([0xFF, 0xFF, 0xFD, 0x00])
BROADCAST_ID = 0xFE
PING, READ, WRITE, SYNC_READ, SYNC_WRITE, STATUS = 0x01, 0x02, 0x03, 0x82, 0x83, 0x55
# error byte of a status packet (low 7 bits; bit 7 is the hardware alert)
ERROR_INSTRUCTION = 0x02
ERROR_CRC = 0x03
ERROR_DATA_RANGE = 0x04
ERROR_DATA_LENGTH = 0x05
ERROR_ACCESS = 0x07


def crc16(data: bytes) -> int:
    """CRC-16 of Protocol 2.0: polynomial 0x8005, initial value 0, not reflected."""
    crc = 0
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
    return crc


def stuff(body: bytes) -> bytes:
    """An extra 0xFD after every FF FF FD inside the body, so it cannot be taken for a header."""
    out = bytearray()
    for byte in body:
        out.append(byte)
        if byte == 0xFD and out[-3:-1] == b"\xff\xff":
            out.append(0xFD)
    return bytes(out)


def unstuff(body: bytes) -> bytes:
    out = bytearray()
    for byte in body:
        if byte == 0xFD and out[-3:] == b"\xff\xff\xfd":
            continue
        out.append(byte)
    return bytes(out)


def encode(servo_id: int, instruction: int, params: bytes = b"") -> bytes:
    """A whole packet: header, ID, length, instruction, (stuffed) parameters, CRC little-endian."""
    body = stuff(bytes([instruction]) + bytes(params))
    packet = HEADER + bytes([servo_id]) + (len(body) + 2).to_bytes(2, "little") + body
    return packet + crc16(packet).to_bytes(2, "little")


def status(servo_id: int, error: int = 0, params: bytes = b"") -> bytes:
    """A status packet: instruction 0x55, the error byte, then the parameters."""
    return encode(servo_id, STATUS, bytes([error]) + bytes(params))


@dataclass(frozen=True)
class Packet:
    servo_id: int
    instruction: int
    params: bytes
    crc_ok: bool = True

    @property
    def error(self) -> int:
        """A status packet's error byte."""
        return self.params[0]


class Decoder:
    """Feed bytes as they arrive; take out whole packets. Bytes before a header are skipped."""

    def __init__(self) -> None:
        self._buffer = bytearray()

    def feed(self, data: bytes) -> list[Packet]:
        self._buffer += data
        packets = []
        while True:
            start = self._buffer.find(HEADER)
            if start < 0:
                del self._buffer[: max(0, len(self._buffer) - 3)]  # keep a possible header's beginning
                return packets
            del self._buffer[:start]
            if len(self._buffer) < 7:
                return packets
            length = int.from_bytes(self._buffer[5:7], "little")
            if len(self._buffer) < 7 + length:
                return packets
            packet = bytes(self._buffer[: 7 + length])
            del self._buffer[: 7 + length]
            body = unstuff(packet[7:-2])
            crc_ok = crc16(packet[:-2]) == int.from_bytes(packet[-2:], "little")
            packets.append(Packet(packet[4], body[0] if body else 0, body[1:], crc_ok))
