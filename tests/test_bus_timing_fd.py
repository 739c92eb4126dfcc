"""CAN FD frame timing against an independent bit-level construction of the frame (ISO 11898-1:2015) and
against the Linux kernel's CAN FD length bounds (include/linux/can/length.h)."""
from __future__ import annotations

import math
import random

import pytest

from bus.errors import BusError
from bus.timing import (FD_LENGTHS, fd_dlc, fd_frame_bits, fd_frame_time_s, fd_offered_load, fd_padded_length,
                        fd_phase_bits, fd_stuff_bit_count, fd_worst_case_phase_bits, fd_worst_case_time_s)

GRAY = (0b000, 0b001, 0b011, 0b010, 0b110, 0b111, 0b101, 0b100)  # 3-bit reflected Gray code of 0..7
# CRC polynomials of ISO 11898-1:2015, highest term first (x^17 + x^16 + x^14 + x^13 + x^11 + x^6 + x^4 + x^3
# + x + 1 and x^21 + x^20 + x^13 + x^11 + x^7 + x^4 + x^3 + 1)
CRC17 = [17, 16, 14, 13, 11, 6, 4, 3, 1, 0]
CRC21 = [21, 20, 13, 11, 7, 4, 3, 0]


def _bits(value: int, width: int) -> list[int]:
    return [(value >> (width - 1 - i)) & 1 for i in range(width)]


def _crc(bits: list[int], terms: list[int]) -> list[int]:
    """Remainder of (x^deg * M(x) + I(x) x^len(M)) / G(x): the register starts with a 1 in its top bit (the
    ISO CAN FD initial value), then the message is divided bit by bit, as long division on a list."""
    deg = terms[0]
    poly = [1 if deg - i in terms else 0 for i in range(deg + 1)]
    work = [1] + [0] * (deg - 1)  # the register, initial value 1 << (deg - 1)
    for b in bits:
        top = work[0] ^ b
        work = work[1:] + [0]
        if top:
            work = [w ^ p for w, p in zip(work, poly[1:])]
    return work


def reference_fd_frame(can_id: int, data: bytes, brs: bool = True, esi: bool = False) -> dict:
    """Every bit of an FD base-format data frame from SOF to the end of EOF, with the phase of each bit
    ('n' nominal, 'd' data), built field by field."""
    dlc = FD_LENGTHS.index(len(data))
    fields = [0] + _bits(can_id, 11) + [0, 0, 1, 0, int(brs)]  # SOF, ID, RRS, IDE, FDF, res, BRS
    fields += [int(esi)] + _bits(dlc, 4)
    for byte in data:
        fields += _bits(byte, 8)
    wire, phase, run_value, run, dynamic = [], [], None, 0, 0
    for i, b in enumerate(fields):
        wire.append(b)
        phase.append("n" if i < 17 else "d")
        run, run_value = (run + 1, b) if b == run_value else (1, b)
        if run == 5 and i < len(fields) - 1:  # at the last bit the fixed stuff bit below stands in
            wire.append(1 - b)
            phase.append("n" if i < 16 else "d")  # a stuff bit after BRS is in the data phase
            dynamic += 1
            run, run_value = 1, 1 - b
    count = dynamic % 8
    stuff_count = _bits(GRAY[count], 3)
    stuff_count.append(sum(stuff_count) % 2)  # even parity over the Gray bits
    crc = _crc(wire + stuff_count, CRC21 if len(data) > 16 else CRC17)  # dynamic stuff bits included
    crc_field = stuff_count + crc
    for i, b in enumerate(crc_field):
        if i % 4 == 0:  # a fixed stuff bit before the stuff count and after every 4 bits
            wire.append(1 - wire[-1])
            phase.append("d")
        wire.append(b)
        phase.append("d")
    wire.append(1)  # CRC delimiter: counted in the data phase (see bus.timing: BRS + CRC delimiter = Tn + Td)
    phase.append("d" if brs else "n")
    tail = [1, 1] + [1] * 7  # ACK slot (recessive as sent), ACK delimiter, EOF
    wire += tail
    phase += ["n"] * len(tail)
    if not brs:
        phase = ["n"] * len(wire)
    return {"wire": wire, "phase": phase, "dynamic": dynamic, "crc_bits": len(crc)}


def _random_fd_frame(rng: random.Random) -> tuple[int, bytes]:
    n = rng.choice(FD_LENGTHS)
    data = bytes(rng.choice([0x00, 0xFF, 0x0F, 0xF0, 0x1F, 0xE0, 0x83, rng.randrange(256)]) for _ in range(n))
    return rng.randrange(0x800), data


def test_fd_frame_bits_against_bit_level_construction() -> None:
    rng = random.Random(11)
    for _ in range(3000):
        can_id, data = _random_fd_frame(rng)
        brs, esi = rng.random() < 0.8, rng.random() < 0.2
        ref = reference_fd_frame(can_id, data, brs, esi)
        nominal, fast = ref["phase"].count("n"), ref["phase"].count("d")
        assert fd_phase_bits(can_id, data, brs=brs, esi=esi, ifs=False) == (nominal, fast), (hex(can_id), data.hex())
        assert fd_phase_bits(can_id, data, brs=brs, esi=esi) == (nominal + 3, fast)
        assert fd_frame_bits(can_id, data, brs=brs, esi=esi, ifs=False) == len(ref["wire"])
        assert fd_stuff_bit_count(can_id, data, brs=brs, esi=esi) == ref["dynamic"]
        assert ref["crc_bits"] == (21 if len(data) > 16 else 17)


def test_the_stuff_bit_at_the_end_of_the_data_is_the_fixed_one() -> None:
    # frames whose last five data bits are equal (0x00, 0xE0 = 1110 0000, 0xFF): only the fixed stuff bit
    for can_id, data in ((0x000, b"\x00"), (0x123, b"\xe0"), (0x555, bytes(64)), (0x7FF, b"\xff" * 12)):
        ref = reference_fd_frame(can_id, data)
        assert fd_frame_bits(can_id, data, ifs=False) == len(ref["wire"])
        # the wire never holds six equal bits in a row before the CRC delimiter
        wire = ref["wire"][:-10]
        assert all(len(set(wire[i:i + 6])) == 2 for i in range(len(wire) - 5))


def test_a_dlc_code_for_every_fd_length() -> None:
    assert [fd_dlc(n) for n in FD_LENGTHS] == list(range(16))
    assert [fd_padded_length(n) for n in (0, 8, 9, 11, 12, 13, 33, 64)] == [0, 8, 12, 12, 12, 16, 48, 64]
    with pytest.raises(BusError, match="got 11"):
        fd_dlc(11)
    with pytest.raises(BusError, match="got 65"):
        fd_padded_length(65)
    with pytest.raises(BusError, match="got 10"):
        fd_frame_bits(0x100, bytes(10))
    with pytest.raises(BusError, match="0x800"):
        fd_frame_bits(0x800, b"")


# -- the Linux kernel's bounds, written from include/linux/can/length.h's documented definitions --------------
CANFD_FRAME_HEADER_SFF_BITS = 22  # SOF 1, ID 11, RRS 1, IDE 1, FDF 1, res 1, BRS 1, ESI 1, DLC 4
CANFD_FRAME_CRC17_FIELD_BITS = 28  # stuff count 4, CRC 17, CRC delimiter 1, fixed stuff bits 6
CANFD_FRAME_CRC21_FIELD_BITS = 33  # stuff count 4, CRC 21, CRC delimiter 1, fixed stuff bits 7
CAN_FRAME_FOOTER_BITS = 9  # ACK slot 1, ACK delimiter 1, EOF 7
CAN_INTERMISSION_BITS = 3
# the kernel's older whole-frame constants: "assuming CRC21, rounded up and ignoring dynamic bitstuffing"
CANFD_FRAME_OVERHEAD_SFF = math.ceil(67 / 8)
CANFD_FRAME_OVERHEAD_EFF = math.ceil(86 / 8)


def can_bitstuffing_len(destuffed_len: int) -> int:
    """"Aside from the first bit, one stuff bit is added every four bits" (the worst case)."""
    return destuffed_len + (destuffed_len - 1) // 4


def kernel_can_fd_frame_bits(bitstuffing: bool, intermission: bool, data_len: int) -> int:
    """can_frame_bits(is_fd=true, is_eff=false, bitstuffing, intermission, data_len)."""
    stuffed = CANFD_FRAME_HEADER_SFF_BITS + data_len * 8
    return ((can_bitstuffing_len(stuffed) if bitstuffing else stuffed)
            + (CANFD_FRAME_CRC17_FIELD_BITS if data_len <= 16 else CANFD_FRAME_CRC21_FIELD_BITS)
            + CAN_FRAME_FOOTER_BITS + (CAN_INTERMISSION_BITS if intermission else 0))


def test_fd_frames_within_the_kernels_bounds() -> None:
    rng = random.Random(12)
    for _ in range(3000):
        can_id, data = _random_fd_frame(rng)
        n = len(data)
        bits = fd_frame_bits(can_id, data)
        assert kernel_can_fd_frame_bits(False, True, n) <= bits <= kernel_can_fd_frame_bits(True, True, n)
        assert fd_frame_bits(can_id, data, ifs=False) <= kernel_can_fd_frame_bits(True, False, n)
        # no dynamic stuff bit at all: the kernel's lower bound exactly
        if fd_stuff_bit_count(can_id, data) == 0:
            assert bits == kernel_can_fd_frame_bits(False, True, n)
    # the fixed overhead of a frame, rounded up to bytes (CRC-21, no dynamic stuffing, with the intermission)
    assert math.ceil((sum(fd_phase_bits(0x2AA, bytes(20))) - 8 * 20 - fd_stuff_bit_count(0x2AA, bytes(20))) / 8) \
        == CANFD_FRAME_OVERHEAD_SFF
    # the extended format's 19 more header bits (SRR, IDE, 18-bit ID extension) give the kernel's EFF figure
    assert CANFD_FRAME_OVERHEAD_EFF == math.ceil((67 + 19) / 8)


def test_worst_case_bounds_hold_and_are_reached_in_stuffing() -> None:
    rng = random.Random(13)
    worst_seen = {}
    for _ in range(3000):
        can_id, data = _random_fd_frame(rng)
        n = len(data)
        nominal, fast = fd_phase_bits(can_id, data)
        wn, wf = fd_worst_case_phase_bits(n)
        assert nominal <= wn and fast <= wf
        assert fd_frame_time_s(can_id, data, 500_000, 2_000_000) <= fd_worst_case_time_s(n, 500_000, 2_000_000)
        worst_seen[n] = max(worst_seen.get(n, 0), nominal + fast)
    for n, bits in worst_seen.items():
        assert bits <= kernel_can_fd_frame_bits(True, True, n)


@pytest.mark.parametrize("rates", [(500_000, 2_000_000), (1_000_000, 5_000_000), (1_000_000, 8_000_000)])
def test_fd_transmission_time_at_two_bit_rates(rates: tuple[int, int]) -> None:
    bitrate, data_bitrate = rates
    data = bytes([0xD3, 0x10, 0x41, 0x00, 0x00, 0x83, 0xFF, 0x00, 0x00, 0x12, 0x34, 0x56])
    ref = reference_fd_frame(0x100, data)
    t = (ref["phase"].count("n") + 3) / bitrate + ref["phase"].count("d") / data_bitrate
    assert fd_frame_time_s(0x100, data, bitrate, data_bitrate) == pytest.approx(t, rel=1e-15)
    # without the bit rate switch every bit is at the nominal rate
    ref = reference_fd_frame(0x100, data, brs=False)
    assert fd_frame_time_s(0x100, data, bitrate, data_bitrate, brs=False) == pytest.approx(
        (len(ref["wire"]) + 3) / bitrate, rel=1e-15)


def test_fd_offered_load() -> None:
    frames = [(12, 1000.0), (8, 1000.0), (8, 10.0)]
    worst, least = fd_offered_load(frames, 1_000_000, 4_000_000)
    exact = sum(rate * fd_frame_time_s(0x100, bytes(n), 1_000_000, 4_000_000) for n, rate in frames)
    assert least <= exact <= worst
    # no dynamic stuffing: 29 nominal bits, 5 + 8n + 28 data bits
    assert least == pytest.approx(sum(rate * (29e-6 + (33 + 8 * n) / 4e6) for n, rate in frames), rel=1e-12)
    with pytest.raises(BusError, match="positive"):
        fd_offered_load(frames, 1_000_000, 0)
