"""Exact length in bits of classical CAN data frames with an 11-bit identifier, and their transmission times.

Frame layout (ISO 11898-1, base format, data frame)::

    SOF 1 | ID 11 | RTR 1 | IDE 1 | r0 1 | DLC 4 | DATA 8n | CRC 15 |  <- bit-stuffed region (34 + 8n bits)
    CRC delimiter 1 | ACK slot 1 | ACK delimiter 1 | EOF 7 | (IFS 3)   <- fixed form, never stuffed

Stuffing: after five consecutive bits of equal value the transmitter inserts one bit of the opposite value; the
stuff bit counts towards the next run. This is applied through the last CRC bit, so five equal bits at the
very end of the CRC also get a stuff bit.
"""
from __future__ import annotations

from collections.abc import Iterable

from bus.errors import BusError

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


def _check(can_id: int, data: bytes) -> None:
    if not 0 <= can_id <= 0x7FF:
        raise BusError(f"CAN identifier must be 11-bit (0..0x7FF), got {can_id:#x}")
    if len(data) > 8:
        raise BusError(f"classical CAN data length must be 0..8 bytes, got {len(data)}")


def _stuff_table(width: int = 8) -> tuple[int, ...]:
    """Stuffing automaton over ``width`` bits at a time, MSB first (whole bytes; 7 for the CRC's last bits).

    State ``5 * value + count``: the last bit's value and how many equal bits end the stream (1..4).
    Entry ``[state << width | bits]`` is ``stuffs << 4 | new_state``.
    """
    table = []
    for state in range(10):
        for bits in range(1 << width):
            value, count = divmod(state, 5)
            stuffs = 0
            for i in range(width - 1, -1, -1):
                bit = (bits >> i) & 1
                value, count = (value, count + 1) if bit == value else (bit, 1)
                if count == 5:  # a stuff bit of the other value: it starts the next run
                    stuffs, value, count = stuffs + 1, 1 - value, 1
            table.append(stuffs << 4 | (5 * value + count))
    return tuple(table)


_STUFF_TABLE = _stuff_table()
#: The same automaton for an accumulator ``stuffs << 12 | state << 8``: ``acc += _STUFF_STEP[acc & 0xF00 | byte]``
#: adds the byte's stuff bits and moves to its new state (one table step and one addition a byte).
_STUFF_STEP = tuple(((e >> 4) << 12) + (((e & 0xF) - (i >> 8)) << 8) for i, e in enumerate(_STUFF_TABLE))
_STUFF_TABLE_7 = _stuff_table(7)  # the CRC's 15 bits are fed as 8 + 7
#: (can_id << 4 | dlc) -> (CRC register, stuffing state, stuff bits) after SOF, ID, RTR, IDE, r0 and DLC.
_HEADERS: dict[int, tuple[int, int, int]] = {}


def _header(can_id: int, dlc: int) -> tuple[int, int, int]:
    """The 19 bits before the data field, bit by bit: they depend on the identifier and the DLC only."""
    bits = [0] + [(can_id >> (10 - i)) & 1 for i in range(11)] + [0, 0, 0] + [(dlc >> (3 - i)) & 1 for i in range(4)]
    crc = 0
    for bit in bits:
        top = ((crc >> 14) & 1) ^ bit
        crc = (crc << 1) & 0x7FFF
        if top:
            crc ^= CRC15_POLY
    value, count, stuffs = 0, 0, 0
    for bit in bits:
        value, count = (value, count + 1) if bit == value and count else (bit, 1)
        if count == 5:
            stuffs, value, count = stuffs + 1, 1 - value, 1
    return _HEADERS.setdefault(can_id << 4 | dlc, (crc, 5 * value + count, stuffs))


def stuff_bit_count(can_id: int, data: bytes) -> int:
    """Number of stuff bits the frame needs (SOF through CRC)."""
    _check(can_id, data)
    return _stuff_bits(can_id, data)


def _stuff_bits(can_id: int, data: bytes) -> int:
    """:func:`stuff_bit_count` without the argument checks: the header's CRC register and stuffing state come
    from a table per (ID, DLC); then each data byte costs one CRC and one stuffing table step, and the CRC's 15
    bits two stuffing steps."""
    header = _HEADERS.get(can_id << 4 | len(data))
    crc, state, stuffs = header if header is not None else _header(can_id, len(data))
    crc_table, step = _CRC15_TABLE, _STUFF_STEP
    acc = stuffs << 12 | state << 8
    for b in data:
        crc = ((crc << 8) & 0x7FFF) ^ crc_table[(crc >> 7) ^ b]  # crc >> 7 and b are bytes
        acc += step[acc & 0xF00 | b]
    entry = _STUFF_TABLE[acc & 0xF00 | crc >> 7]
    entry = _STUFF_TABLE_7[(entry & 0xF) << 7 | (crc & 0x7F)] + (entry & 0xF0)
    return (acc >> 12) + (entry >> 4)


def frame_bits(can_id: int, data: bytes, *, ifs: bool = True, extended: bool = False) -> int:
    """Exact number of bits of a data frame on the wire, stuff bits included.

    Parameters
    ----------
    can_id
        11-bit identifier (29-bit with ``extended``).
    data
        Payload, 0 to 8 bytes.
    ifs
        Count the 3-bit inter-frame space after the frame.
    extended
        Extended format (:func:`extended_stuff_bits`).

    Raises
    ------
    BusError
        Identifier or length out of range.
    """
    if extended:
        return 54 + 8 * len(data) + extended_stuff_bits(can_id, data) + TAIL_BITS + (IFS_BITS if ifs else 0)
    _check(can_id, data)
    return 34 + 8 * len(data) + _stuff_bits(can_id, data) + TAIL_BITS + (IFS_BITS if ifs else 0)


def extended_stuff_bits(can_id: int, data: bytes) -> int:
    """Stuff bits of an extended-format data frame (ISO 11898-1): SOF, base ID 11, SRR (recessive), IDE
    (recessive), ID extension 18, RTR, r1, r0, DLC 4, data, CRC 15: 54 + 8n stuffed bits, built bit by bit."""
    if not 0 <= can_id <= 0x1FFFFFFF:
        raise BusError(f"extended CAN identifier must be 29-bit (0..0x1FFFFFFF), got {can_id:#x}")
    if len(data) > 8:
        raise BusError(f"classical CAN data length must be 0..8 bytes, got {len(data)}")
    bits = [0] + [(can_id >> (28 - i)) & 1 for i in range(11)] + [1, 1] + \
        [(can_id >> (17 - i)) & 1 for i in range(18)] + [0, 0, 0] + [(len(data) >> (3 - i)) & 1 for i in range(4)]
    bits += [(b >> (7 - i)) & 1 for b in data for i in range(8)]
    crc = crc15(bits)
    bits += [(crc >> (14 - i)) & 1 for i in range(15)]
    value, count, stuffs = -1, 0, 0
    for bit in bits:
        value, count = (value, count + 1) if bit == value else (bit, 1)
        if count == 5:
            stuffs, value, count = stuffs + 1, 1 - value, 1
    return stuffs


def frame_time_s(can_id: int, data: bytes, bitrate: int, *, ifs: bool = True) -> float:
    """Transmission time in seconds of the frame at ``bitrate`` bit/s (see :func:`frame_bits`)."""
    if bitrate <= 0:
        raise BusError(f"bitrate must be positive, got {bitrate}")
    return frame_bits(can_id, data, ifs=ifs) / bitrate


def worst_case_bits(dlc: int, *, ifs: bool = True, extended: bool = False) -> int:
    """Longest possible frame with ``dlc`` data bytes: g + 8n stuffable bits (g = 34, 54 extended), at most
    (g - 1 + 8n) // 4 stuff bits (Davis et al. 2007, eq. 1).

    ``worst_case_bits(8) == 135`` (with the inter-frame space), ``worst_case_bits(8, extended=True) == 160``.
    """
    if not 0 <= dlc <= 8:
        raise BusError(f"classical CAN data length must be 0..8 bytes, got {dlc}")
    g = 54 if extended else 34
    return g + 8 * dlc + (g - 1 + 8 * dlc) // 4 + TAIL_BITS + (IFS_BITS if ifs else 0)


def offered_load(frames: Iterable[tuple[int, float]], bitrate: int) -> tuple[float, float]:
    """Fraction of the bus that periodic frames need: ``frames`` is ``(dlc, frames per second)`` pairs.

    Returns ``(worst, least)``: with every frame at its worst-case stuffing (:func:`worst_case_bits`, the length
    CAN schedulability analysis assumes) and with no stuff bits at all; both with the inter-frame space.
    Above 1 the bus cannot carry the traffic and the transmit queues grow without bound.
    """
    if bitrate <= 0:
        raise BusError(f"bitrate must be positive, got {bitrate}")
    worst = least = 0.0
    for dlc, rate in frames:
        worst += worst_case_bits(dlc) * rate
        least += (34 + 8 * dlc + TAIL_BITS + IFS_BITS) * rate
    return worst / bitrate, least / bitrate
