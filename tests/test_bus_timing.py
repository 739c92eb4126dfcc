"""Frame timing against an independent bit-level construction of the frame."""
from __future__ import annotations

import random

import pytest

from bus.timing import crc15, frame_bits, frame_time_s, stuff_bit_count, worst_case_bits
from bus.errors import BusError


def _reference_frame(can_id: int, data: bytes) -> list[int]:
    """Every bit on the wire from SOF to the end of EOF, built the slow, obvious way."""
    bits = [0] + [(can_id >> (10 - i)) & 1 for i in range(11)] + [0, 0, 0]  # SOF, ID, RTR, IDE, r0
    bits += [(len(data) >> (3 - i)) & 1 for i in range(4)]
    for byte in data:
        bits += [(byte >> (7 - i)) & 1 for i in range(8)]
    # CRC-15 as the remainder of the polynomial division M(x) * x^15 / (x^15 + x^14 + x^10 + x^8 + x^7 + x^4 + x^3 + 1)
    poly = [1, 1, 0, 0, 0, 1, 0, 1, 1, 0, 0, 1, 1, 0, 0, 1]
    work = bits + [0] * 15
    for i in range(len(bits)):
        if work[i]:
            for j, p in enumerate(poly):
                work[i + j] ^= p
    stuffable = bits + work[-15:]
    wire, run_value, run = [], None, 0
    for b in stuffable:
        wire.append(b)
        run, run_value = (run + 1, b) if b == run_value else (1, b)
        if run == 5:
            wire.append(1 - b)
            run, run_value = 1, 1 - b
    return wire + [1] + [1] + [1] + [1] * 7  # CRC delimiter, ACK slot (recessive as sent), ACK delimiter, EOF


def test_crc15_known_frame() -> None:
    # Reference frame: ID 0x123 (not RTR), DLC 1, data 0x00 -> bit-level CRC equals the polynomial division.
    bits = [0] + [(0x123 >> (10 - i)) & 1 for i in range(11)] + [0, 0, 0, 0, 0, 0, 1] + [0] * 8
    ref = _reference_frame(0x123, b"\x00")
    assert crc15(bits) == int("".join(map(str, _unstuff(ref)[len(bits):len(bits) + 15])), 2)


def _unstuff(wire: list[int]) -> list[int]:
    out, run_value, run, skip = [], None, 0, False
    for b in wire:
        if skip:
            skip, run_value, run = False, b, 1
            continue
        out.append(b)
        run, run_value = (run + 1, b) if b == run_value else (1, b)
        if run == 5:
            skip = True
    return out


def test_stuff_bits_against_bit_level_construction_for_random_frames() -> None:
    rng = random.Random(4)
    for _ in range(3000):
        can_id = rng.randrange(0x800)
        n = rng.randrange(9)
        # bias towards long runs (0x00, 0xFF, 0x0F...) where stuffing actually happens
        data = bytes(rng.choice([0x00, 0xFF, 0x0F, 0xF0, 0x1F, 0xE0, rng.randrange(256)]) for _ in range(n))
        wire = _reference_frame(can_id, data)
        assert frame_bits(can_id, data, ifs=False) == len(wire), (hex(can_id), data.hex())
        assert frame_bits(can_id, data) == len(wire) + 3
        assert stuff_bit_count(can_id, data) == len(wire) - (44 + 8 * n)


def test_worst_case_formula() -> None:
    assert worst_case_bits(8) == 135
    assert worst_case_bits(8, ifs=False) == 132
    assert worst_case_bits(0) == 55  # 47 fixed bits + floor(33 / 4) stuff bits
    rng = random.Random(5)
    for _ in range(500):
        n = rng.randrange(9)
        data = bytes(rng.choice([0x00, 0xFF, 0x0F, 0xF0, 0x87, rng.randrange(256)]) for _ in range(n))
        assert 47 + 8 * n <= frame_bits(rng.randrange(0x800), data) <= worst_case_bits(n)


@pytest.mark.parametrize("bitrate", [1_000_000, 500_000, 250_000])
def test_transmission_time_at_three_bitrates(bitrate: int) -> None:
    data = bytes([0xD3, 0x10, 0x41, 0x00, 0x00, 0x83, 0xFF])
    bits = len(_reference_frame(0x100, data)) + 3
    assert frame_time_s(0x100, data, bitrate) == pytest.approx(bits / bitrate, rel=1e-15)
    assert frame_time_s(0x100, data, bitrate, ifs=False) == pytest.approx((bits - 3) / bitrate, rel=1e-15)
    # an 8-byte worst-case frame at 250 kbit/s takes 540 us
    assert worst_case_bits(8) / 250_000 == pytest.approx(540e-6)


def test_bad_frames_are_refused() -> None:
    with pytest.raises(BusError, match="0x800"):
        frame_bits(0x800, b"")
    with pytest.raises(BusError, match="got 9"):
        frame_bits(0x100, bytes(9))
    with pytest.raises(BusError, match="bitrate"):
        frame_time_s(0x100, b"", 0)
