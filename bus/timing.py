"""Exact length in bits of classical CAN data frames with an 11-bit identifier, and their transmission times.

Frame layout (ISO 11898-1, base format, data frame)::

    SOF 1 | ID 11 | RTR 1 | IDE 1 | r0 1 | DLC 4 | DATA 8n | CRC 15 |  <- bit-stuffed region (34 + 8n bits)
    CRC delimiter 1 | ACK slot 1 | ACK delimiter 1 | EOF 7 | (IFS 3)   <- fixed form, never stuffed

Stuffing: after five consecutive bits of equal value the transmitter inserts one bit of the opposite value; the
stuff bit counts towards the next run. This is applied through the last CRC bit, so five equal bits at the
very end of the CRC also get a stuff bit.
"""
from __future__ import annotations

import re
from collections.abc import Iterable

from hil.errors import BusError

CRC15_POLY = 0x4599
#: Bits after the CRC sequence: CRC delimiter, ACK slot, ACK delimiter, end of frame.
TAIL_BITS = 10
IFS_BITS = 3


def crc15(bits: Iterable[int]) -> int:
    """CAN CRC-15 (poly 0x4599, init 0) of a bit sequence (SOF through the last data bit), bit by bit."""
    crc = 0
    for bit in bits:
        top = ((crc >> 14) & 1) ^ (bit & 1)
        crc = (crc << 1) & 0x7FFF
        if top:
            crc ^= CRC15_POLY
    return crc


def _crc15_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 7
        for _ in range(8):
            crc = ((crc << 1) ^ CRC15_POLY) if crc & 0x4000 else crc << 1
        table.append(crc & 0x7FFF)
    return tuple(table)


_CRC15_TABLE = _crc15_table()


def _crc15_bytes(data: bytes) -> int:
    crc = 0
    table = _CRC15_TABLE
    for b in data:
        crc = ((crc << 8) & 0x7FFF) ^ table[((crc >> 7) ^ b) & 0xFF]
    return crc


def _check(can_id: int, data: bytes) -> None:
    if not 0 <= can_id <= 0x7FF:
        raise BusError(f"CAN identifier must be 11-bit (0..0x7FF), got {can_id:#x}")
    if len(data) > 8:
        raise BusError(f"classical CAN data length must be 0..8 bytes, got {len(data)}")


_RUN = re.compile(r"0{4,}|1{4,}")  # only runs of four or more can reach five with a carried stuff bit


def stuff_bit_count(can_id: int, data: bytes) -> int:
    """Number of stuff bits the frame needs (SOF through CRC)."""
    _check(can_id, data)
    n = len(data)
    # SOF (0), ID, RTR/IDE/r0 (0), DLC, DATA as one integer of 19 + 8n bits; SOF is the leading zero.
    value = (((can_id << 7) | n) << (8 * n)) | int.from_bytes(data, "big")
    # CRC-15 starts at 0, so five leading zero bits change nothing: they byte-align the stream.
    crc = _crc15_bytes(value.to_bytes(3 + n, "big"))
    bits = format((value << 15) | crc, f"0{34 + 8 * n}b")
    stuffs, prev_end, carry = 0, -1, 0
    for run in _RUN.finditer(bits):
        start, end = run.span()
        # A stuff bit inserted right after the previous run has this run's value and counts towards it.
        length = end - start + (carry if start == prev_end else 0)
        stuffs += length // 5
        carry = 1 if length % 5 == 0 else 0
        prev_end = end
    return stuffs


def frame_bits(can_id: int, data: bytes, *, ifs: bool = True) -> int:
    """Exact number of bits of a base-format data frame on the wire, stuff bits included.

    Parameters
    ----------
    can_id
        11-bit identifier.
    data
        Payload, 0 to 8 bytes.
    ifs
        Count the 3-bit inter-frame space after the frame.

    Raises
    ------
    BusError
        Identifier or length out of range.
    """
    return 34 + 8 * len(data) + stuff_bit_count(can_id, data) + TAIL_BITS + (IFS_BITS if ifs else 0)


def frame_time_s(can_id: int, data: bytes, bitrate: int, *, ifs: bool = True) -> float:
    """Transmission time in seconds of the frame at ``bitrate`` bit/s (see :func:`frame_bits`)."""
    if bitrate <= 0:
        raise BusError(f"bitrate must be positive, got {bitrate}")
    return frame_bits(can_id, data, ifs=ifs) / bitrate


def worst_case_bits(dlc: int, *, ifs: bool = True) -> int:
    """Longest possible frame with ``dlc`` data bytes: 34 + 8n stuffable bits, at most (33 + 8n) // 4 stuff bits.

    ``worst_case_bits(8) == 135`` (with the inter-frame space).
    """
    if not 0 <= dlc <= 8:
        raise BusError(f"classical CAN data length must be 0..8 bytes, got {dlc}")
    return 34 + 8 * dlc + (33 + 8 * dlc) // 4 + TAIL_BITS + (IFS_BITS if ifs else 0)
