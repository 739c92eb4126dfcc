"""Exact length in bits of CAN data frames with an 11-bit identifier, classical and FD, and their transmission
times.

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


def _stuff_bits_of(state: int, bits: int, width: int) -> tuple[int, int, int]:
    """``width`` bits fed MSB first to the stuffing automaton in ``state``: (stuff bits, new state, 1 when the last
    bit is the fifth equal one, so that a stuff bit follows it)."""
    value, count = divmod(state, 5)
    stuffs = last = 0
    for i in range(width - 1, -1, -1):
        bit = (bits >> i) & 1
        value, count = (value, count + 1) if bit == value else (bit, 1)
        last = 0
        if count == 5:  # a stuff bit of the other value: it starts the next run
            stuffs, value, count, last = stuffs + 1, 1 - value, 1, 1
    return stuffs, 5 * value + count, last


def _stuff_table(width: int = 8) -> tuple[int, ...]:
    """Stuffing automaton over ``width`` bits at a time, MSB first (whole bytes; 7 for the CRC's last bits).

    State ``5 * value + count``: the last bit's value and how many equal bits end the stream (1..4).
    Entry ``[state << width | bits]`` is ``stuffs << 4 | new_state``. Built from the automaton over the low
    four bits and over the rest (a tenth of the bit steps: the tables are built at every start-up).
    """
    lo_w = min(4, width)
    hi_w = width - lo_w
    lo = [_stuff_bits_of(state, bits, lo_w) for state in range(10) for bits in range(1 << lo_w)]
    hi = [_stuff_bits_of(state, bits, hi_w) for state in range(10) for bits in range(1 << hi_w)]
    table = []
    for state in range(10):
        for h in range(1 << hi_w):
            s1, mid, _ = hi[state << hi_w | h]
            row = mid << lo_w
            for low in range(1 << lo_w):
                s2, end, _ = lo[row | low]
                table.append((s1 + s2) << 4 | end)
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


# -- CAN FD (ISO 11898-1:2015, FD base frame format) ---------------------------------------------------------
#
#     SOF 1 | ID 11 | RRS 1 | IDE 1 | FDF 1 | res 1 | BRS 1 |   <- nominal bit rate; dynamic stuffing
#     ESI 1 | DLC 4 | DATA 8n |                                 <- data bit rate (BRS = 1); dynamic stuffing
#     stuff count 4 | CRC 17 (n <= 16) or 21 | fixed stuff bits 6 or 7 | CRC delimiter 1   <- data bit rate
#     ACK slot 1 | ACK delimiter 1 | EOF 7 | (IFS 3)            <- nominal bit rate, fixed form
#
# Dynamic stuffing runs from SOF through the last data bit, as in classical CAN; where the last five bits before
# the stuff count are equal, only the fixed stuff bit that opens the CRC field is sent (no dynamic one as well).
# The CRC field has fixed stuff bits instead: one before the stuff count and one after every 4 bits of the stuff
# count (3 Gray-coded bits of the dynamic stuff count modulo 8, then their even parity) and the CRC sequence,
# each the complement of the bit before it: 6 with CRC-17, 7 with CRC-21. Their number is fixed, so the CRC's
# value never changes a frame's length (the bit-level construction in tests/test_bus_timing.py builds it all).
#
# The bit rate switches at the sample point of BRS and back at the sample point of the CRC delimiter: BRS lasts
# SP_n T_n + (1 - SP_d) T_d and the CRC delimiter SP_d T_d + (1 - SP_n) T_n, T_n + T_d together whatever the
# sample points. Counting BRS at the nominal rate and the CRC delimiter at the data rate therefore gives every
# frame's exact duration; only the instants inside those two bits are placed to within a bit.

#: Data lengths of CAN FD frames, indexed by DLC code (9..15 code 12, 16, 20, 24, 32, 48 and 64 bytes).
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
_FD_DLC = {n: code for code, n in enumerate(FD_LENGTHS)}
#: SOF through BRS: the bits before the data phase.
FD_ARBITRATION_BITS = 17
#: ESI and DLC: the control field's bits in the data phase.
FD_CONTROL_DATA_BITS = 5
#: Stuff count, CRC sequence, fixed stuff bits and CRC delimiter, with CRC-17 (up to 16 bytes) and CRC-21.
FD_CRC17_FIELD_BITS = 4 + 17 + 6 + 1
FD_CRC21_FIELD_BITS = 4 + 21 + 7 + 1
#: ACK slot, ACK delimiter, EOF: after the bit rate switches back.
FD_FOOTER_BITS = 9


def fd_dlc(length: int) -> int:
    """DLC code of a CAN FD data length (0..8, 12, 16, 20, 24, 32, 48, 64 bytes)."""
    try:
        return _FD_DLC[length]
    except KeyError:
        raise BusError(f"CAN FD data length must be one of {', '.join(map(str, FD_LENGTHS))} bytes, "
                       f"got {length!r}") from None


def fd_padded_length(n: int) -> int:
    """The shortest CAN FD data length that holds ``n`` bytes (the payload is padded to it)."""
    for length in FD_LENGTHS:
        if length >= n:
            return length
    raise BusError(f"a CAN FD frame holds at most 64 bytes, got {n!r}")


def _fd_check(can_id: int, data: bytes) -> None:
    if not 0 <= can_id <= 0x7FF:
        raise BusError(f"CAN identifier must be 11-bit (0..0x7FF), got {can_id:#x}")
    fd_dlc(len(data))


def _ends_with_stuff_table() -> tuple[int, ...]:
    """``[state << 8 | byte]``: 1 where the byte's last bit is the fifth equal one (a stuff bit follows it):
    the automaton over the high four bits, then over the low four, whose last bit decides."""
    nibble = [_stuff_bits_of(state, bits, 4) for state in range(10) for bits in range(16)]
    table = []
    for state in range(10):
        for byte in range(256):
            mid = nibble[state << 4 | byte >> 4][1]
            table.append(nibble[mid << 4 | (byte & 0xF)][2])
    return tuple(table)


_ENDS_WITH_STUFF = _ends_with_stuff_table()
#: (can_id << 6 | dlc << 2 | brs << 1 | esi) -> (stuffing state, stuff bits before BRS, stuff bits through the
#: DLC, 1 if the DLC's last bit would take a stuff bit).
_FD_HEADERS: dict[int, tuple[int, int, int, int]] = {}


def _fd_header(can_id: int, dlc: int, brs: bool, esi: bool) -> tuple[int, int, int, int]:
    """The 22 bits before the data field, bit by bit."""
    bits = ([0] + [(can_id >> (10 - i)) & 1 for i in range(11)] + [0, 0, 1, 0, int(brs), int(esi)]
            + [(dlc >> (3 - i)) & 1 for i in range(4)])
    value, count, stuffs, before_brs, last = 0, 0, 0, 0, 0
    for i, bit in enumerate(bits):
        value, count = (value, count + 1) if bit == value and count else (bit, 1)
        last = 0
        if count == 5:
            stuffs, value, count, last = stuffs + 1, 1 - value, 1, 1
            if i < FD_ARBITRATION_BITS - 1:  # after a bit before BRS: sent at the nominal rate
                before_brs += 1
    key = can_id << 6 | dlc << 2 | int(brs) << 1 | int(esi)
    return _FD_HEADERS.setdefault(key, (5 * value + count, before_brs, stuffs, last))


def _fd_stuff_bits(can_id: int, data: bytes, brs: bool, esi: bool) -> tuple[int, int]:
    """(dynamic stuff bits sent before BRS, all dynamic stuff bits) of an FD frame, without argument checks."""
    dlc = _FD_DLC[len(data)]
    header = _FD_HEADERS.get(can_id << 6 | dlc << 2 | int(brs) << 1 | int(esi))
    state, before_brs, stuffs, last = header if header is not None else _fd_header(can_id, dlc, brs, esi)
    if data:
        step = _STUFF_STEP
        acc = stuffs << 12 | state << 8
        for b in data[:-1]:
            acc += step[acc & 0xF00 | b]
        index = acc & 0xF00 | data[-1]
        acc += step[index]
        last = _ENDS_WITH_STUFF[index]
        stuffs = acc >> 12
    return before_brs, stuffs - last  # the fixed stuff bit takes the place of a dynamic one at the very end


def fd_stuff_bit_count(can_id: int, data: bytes, *, brs: bool = True, esi: bool = False) -> int:
    """Dynamic stuff bits of a CAN FD base-format frame (SOF through the last data bit); this is the count
    that the stuff count field carries modulo 8."""
    _fd_check(can_id, data)
    return _fd_stuff_bits(can_id, data, brs, esi)[1]


def fd_phase_bits(can_id: int, data: bytes, *, brs: bool = True, esi: bool = False,
                  ifs: bool = True) -> tuple[int, int]:
    """Bits of a CAN FD base-format data frame at the nominal and at the data bit rate, stuff bits included.

    With ``brs`` False the whole frame runs at the nominal rate: ``(all bits, 0)``.

    Parameters
    ----------
    can_id
        11-bit identifier.
    data
        Payload: 0..8, 12, 16, 20, 24, 32, 48 or 64 bytes.
    brs
        Bit rate switch.
    esi
        Error state indicator (recessive = 1: the transmitter is error passive).
    ifs
        Count the 3-bit inter-frame space (nominal rate).

    Raises
    ------
    BusError
        Identifier or length out of range.
    """
    _fd_check(can_id, data)
    return _fd_phases(can_id, data, brs, esi, ifs)


def _fd_phases(can_id: int, data: bytes, brs: bool, esi: bool, ifs: bool) -> tuple[int, int]:
    total, _, fast = _fd_wire(can_id, data, brs, esi)
    nominal = total - fast - (0 if ifs else IFS_BITS)
    return (nominal + fast, 0) if not brs else (nominal, fast)


def _fd_wire(can_id: int, data: bytes, brs: bool, esi: bool) -> tuple[int, int, int]:
    """(all bits with the IFS, bits from SOF through BRS with their stuff bits, bits of the data phase) of an FD
    frame, without argument checks."""
    n = len(data)
    before_brs, stuffs = _fd_stuff_bits(can_id, data, brs, esi)
    arb = FD_ARBITRATION_BITS + before_brs
    fast = FD_CONTROL_DATA_BITS + 8 * n + stuffs - before_brs + (
        FD_CRC17_FIELD_BITS if n <= 16 else FD_CRC21_FIELD_BITS)
    return arb + fast + FD_FOOTER_BITS + IFS_BITS, arb, fast


def fd_frame_bits(can_id: int, data: bytes, *, brs: bool = True, esi: bool = False, ifs: bool = True) -> int:
    """Exact number of bits of a CAN FD base-format data frame on the wire (both phases; see
    :func:`fd_phase_bits`)."""
    return sum(fd_phase_bits(can_id, data, brs=brs, esi=esi, ifs=ifs))


def fd_frame_time_s(can_id: int, data: bytes, bitrate: int, data_bitrate: int, *, brs: bool = True,
                    esi: bool = False, ifs: bool = True) -> float:
    """Transmission time in seconds of a CAN FD frame: its nominal bits at ``bitrate``, its data phase at
    ``data_bitrate`` (bit/s)."""
    if bitrate <= 0 or data_bitrate <= 0:
        raise BusError(f"bit rates must be positive, got {bitrate} and {data_bitrate}")
    nominal, fast = fd_phase_bits(can_id, data, brs=brs, esi=esi, ifs=ifs)
    return nominal / bitrate + fast / data_bitrate


def fd_worst_case_phase_bits(length: int, *, ifs: bool = True) -> tuple[int, int]:
    """Upper bounds of an FD frame's bits at each rate (bit rate switch on) with ``length`` data bytes.

    Dynamic stuffing covers 22 + 8n bits, so at most (21 + 8n) // 4 stuff bits (one every four bits after the
    first, the bound of Linux's ``can_bitstuffing_len``); at most 3 of them fall before BRS (16 bits precede
    it). The bounds count those 3 at the nominal rate and all of them at the data rate: the time they give,
    :func:`fd_worst_case_time_s`, is never less than a frame's.
    """
    fd_dlc(length)
    crc_field = FD_CRC17_FIELD_BITS if length <= 16 else FD_CRC21_FIELD_BITS
    nominal = FD_ARBITRATION_BITS + 3 + FD_FOOTER_BITS + (IFS_BITS if ifs else 0)
    fast = FD_CONTROL_DATA_BITS + 8 * length + (21 + 8 * length) // 4 + crc_field
    return nominal, fast


def fd_worst_case_time_s(length: int, bitrate: int, data_bitrate: int, *, ifs: bool = True) -> float:
    """An upper bound of the transmission time of an FD frame of ``length`` data bytes (bit rate switch on)."""
    nominal, fast = fd_worst_case_phase_bits(length, ifs=ifs)
    return nominal / bitrate + fast / data_bitrate


def fd_offered_load(frames: Iterable[tuple[int, float]], bitrate: int,
                    data_bitrate: int) -> tuple[float, float]:
    """:func:`offered_load` for CAN FD frames (``(data length, frames per second)`` pairs, bit rate switch on):
    ``(worst, least)`` fractions of the bus, at :func:`fd_worst_case_time_s` and with no dynamic stuff bits."""
    if bitrate <= 0 or data_bitrate <= 0:
        raise BusError(f"bit rates must be positive, got {bitrate} and {data_bitrate}")
    worst = least = 0.0
    for length, rate in frames:
        worst += fd_worst_case_time_s(length, bitrate, data_bitrate) * rate
        crc_field = FD_CRC17_FIELD_BITS if length <= 16 else FD_CRC21_FIELD_BITS
        least += ((FD_ARBITRATION_BITS + FD_FOOTER_BITS + IFS_BITS) / bitrate
                  + (FD_CONTROL_DATA_BITS + 8 * length + crc_field) / data_bitrate) * rate
    return worst, least
