"""The Feetech bus protocol (Dynamixel protocol 1 framing): instructions, packets, checksums,
sign-magnitude values, and the bus's byte time."""

from __future__ import annotations

# Instructions (Feetech protocol 0, the Dynamixel protocol 1 framing).
PING, READ, WRITE, REG_WRITE, ACTION, SYNC_READ, SYNC_WRITE = (
    0x01,
    0x02,
    0x03,
    0x04,
    0x05,
    0x82,
    0x83,
)


BROADCAST_ID = 0xFE


BYTE_TIME_S = 10e-6
"""One byte on the wire at 1 Mbaud: 8 data bits plus start and stop."""


def encode_sign_magnitude(value: int, sign_bit: int) -> int:
    magnitude = min(abs(int(value)), (1 << sign_bit) - 1)
    return magnitude | (1 << sign_bit) if value < 0 else magnitude


def decode_sign_magnitude(raw: int, sign_bit: int) -> int:
    magnitude = raw & ((1 << sign_bit) - 1)
    return -magnitude if raw & (1 << sign_bit) else magnitude


def checksum(body: bytes | bytearray) -> int:
    """Feetech checksum: the inverted low byte of the sum of ID..last parameter."""
    return ~sum(body) & 0xFF


def instruction_packet(servo_id: int, instruction: int, params: bytes = b"") -> bytes:
    """An instruction packet as a host sends it (tests and benches use it to probe)."""
    body = bytes([servo_id, len(params) + 2, instruction]) + params
    return b"\xff\xff" + body + bytes([checksum(body)])


def status_packet(servo_id: int, error: int, params: bytes = b"", corrupt: bool = False) -> bytes:
    """A servo's status packet: FF FF ID LEN ERR PARAMS CHK, LEN = len(PARAMS) + 2."""
    body = bytes([servo_id, len(params) + 2, error]) + params
    return b"\xff\xff" + body + bytes([checksum(body) ^ (0xFF if corrupt else 0)])


def split_packets(buffer: bytearray) -> list[bytes]:
    """Take every complete, well-formed instruction packet off the front of `buffer`; bytes
    that cannot start one, and packets with a wrong checksum, are dropped as a servo's parser
    drops them. An incomplete packet stays for the next read."""
    packets = []
    while True:
        start = buffer.find(b"\xff\xff")
        if start < 0:
            del buffer[: max(0, len(buffer) - 1)]
            return packets
        del buffer[:start]
        if len(buffer) < 4:
            return packets
        if buffer[2] == 0xFF:  # FF FF FF ...: the header starts one byte later
            del buffer[0]
            continue
        total = buffer[3] + 4
        if buffer[3] < 2:
            del buffer[:2]
            continue
        if len(buffer) < total:
            return packets
        packet = bytes(buffer[:total])
        del buffer[:total]
        if checksum(packet[2:-1]) == packet[-1]:
            packets.append(packet)
