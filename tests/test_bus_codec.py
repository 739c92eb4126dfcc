"""Codec: quantisation, saturation, alive counter, E2E CRC-8, agreement with cantools, DBC checks.

tests/test_e2e.py checks the E2E Profile 1 protection and check state machine against autosar-e2e."""
from __future__ import annotations

import math
import random
from pathlib import Path

import pytest
from crccheck.crc import Crc8Base, Crc8SaeJ1850

from bus.codec import (E2E_P01STATUS_INITIAL, E2E_P01STATUS_OKSOMELOST, MODE_RUN, MODE_SAFE, RX_BAD_CRC,
                       RX_BAD_LENGTH, RX_COUNTER_REPEAT, RX_COUNTER_SKIP, RX_OK, RX_STATUS_NAMES, CodecConfig,
                       EncoderRx, EncoderTx, ForceRx, ForceTx, FrameLayout, StatusRx, StatusTx, crc8_j1850, e2e_crc,
                       usable)
from bus.dbc import default_dbc_path, load_database
from bus.errors import BusError, ConfigError


@pytest.fixture(scope="module")
def layout() -> FrameLayout:
    return FrameLayout.load(CodecConfig())


@pytest.fixture(scope="module")
def db():
    return load_database()


def test_crc8_check_value_and_crccheck_agree() -> None:
    assert crc8_j1850(b"123456789") == 0x4B
    rng = random.Random(1)
    for _ in range(300):
        data = bytes(rng.randrange(256) for _ in range(rng.randrange(12)))
        assert crc8_j1850(data) == Crc8SaeJ1850.calc(data)


class Crc8P01(Crc8Base):
    """The J1850 polynomial as E2E Profile 1 runs it: register from 0x00, no final xor."""

    _poly = 0x1D
    _initvalue = 0x00
    _xor_output = 0x00


def test_e2e_crc_covers_data_id_low_byte_first() -> None:
    payload = bytes([1, 2, 3, 4, 5, 6])
    assert e2e_crc(0x0101, payload) == Crc8P01.calc(bytes([0x01, 0x01]) + payload)
    assert e2e_crc(0x1234, payload) == Crc8P01.calc(bytes([0x34, 0x12]) + payload)


def test_layout_comes_from_dbc(layout: FrameLayout) -> None:
    assert (layout.encoder_id, layout.force_id, layout.status_id) == (0x100, 0x110, 0x200)
    assert (layout.encoder_dlc, layout.force_dlc, layout.status_dlc) == (7, 4, 6)
    assert (layout.encoder.data_id, layout.force.data_id, layout.status.data_id) == (257, 258, 259)
    assert layout.encoder_id < layout.force_id < layout.status_id  # the sensor frame wins arbitration
    assert layout.encoder.signals["PhiAngle"].scale == pytest.approx(2 * math.pi / 4096, rel=1e-15)
    assert FrameLayout.load(CodecConfig()) is layout  # cached per config


def _phys_range(layout: FrameLayout, msg: str, sig: str) -> tuple[float, float, float]:
    s = getattr(layout, msg).signals[sig]
    return s.minimum, s.maximum, s.scale


@pytest.mark.parametrize("cpr", [4096, 1000, 2**16])
def test_encoder_round_trip_within_half_lsb(cpr: int) -> None:
    layout = FrameLayout.load(CodecConfig(encoder_cpr=cpr, cart_lsb_m=2.5e-5))
    tx, rx = EncoderTx(layout), EncoderRx(layout)
    phi_min, phi_max, phi_lsb = _phys_range(layout, "encoder", "PhiAngle")
    x_min, x_max, x_lsb = _phys_range(layout, "encoder", "CartPosition")
    assert phi_lsb == pytest.approx(2 * math.pi / cpr) and x_lsb == 2.5e-5
    rng = random.Random(cpr)
    values = [(phi_min, x_min), (phi_max, x_max), (0.0, 0.0)]
    values += [(rng.uniform(phi_min, phi_max), rng.uniform(x_min, x_max)) for _ in range(2000)]
    for phi, x in values:
        end_stop = rng.random() < 0.5
        assert usable(rx.unpack(tx.pack(phi, x, end_stop)))
        assert abs(rx.phi - phi) <= 0.5 * phi_lsb * (1 + 1e-9)
        assert abs(rx.x - x) <= 0.5 * x_lsb * (1 + 1e-9)
        assert rx.end_stop is end_stop
    assert tx.saturations == 0


def test_force_round_trip_and_mode(layout: FrameLayout) -> None:
    tx, rx = ForceTx(layout), ForceRx(layout)
    f_min, f_max, lsb = _phys_range(layout, "force", "Force")
    assert (f_min, f_max) == pytest.approx((-327.68, 327.67))
    rng = random.Random(2)
    for force in [f_min, f_max] + [rng.uniform(f_min, f_max) for _ in range(2000)]:
        mode = rng.choice([MODE_RUN, MODE_SAFE])
        assert usable(rx.unpack(tx.pack(force, mode)))
        assert abs(rx.force - force) <= 0.5 * lsb * (1 + 1e-9)
        assert rx.mode == mode


def test_saturation_at_the_ends_is_counted_not_raised(layout: FrameLayout) -> None:
    tx, rx = EncoderTx(layout), EncoderRx(layout)
    phi_min, phi_max, _ = _phys_range(layout, "encoder", "PhiAngle")
    x_min, x_max, _ = _phys_range(layout, "encoder", "CartPosition")
    assert rx.unpack(tx.pack(1e6, -1e6)) == E2E_P01STATUS_INITIAL
    assert (rx.phi, rx.x) == (pytest.approx(phi_max), pytest.approx(x_min))
    assert tx.saturations == 2
    assert rx.unpack(tx.pack(-math.inf, math.nan)) == RX_OK
    assert (rx.phi, rx.x) == (pytest.approx(phi_min), 0.0)
    assert tx.saturations == 4
    ftx, frx = ForceTx(layout), ForceRx(layout)
    assert frx.unpack(ftx.pack(1000.0, 7)) == E2E_P01STATUS_INITIAL
    assert frx.force == pytest.approx(327.67) and frx.mode == 3  # Mode is 2 bits wide
    assert ftx.saturations == 2


def test_counter_wraps_and_repeat_skip_are_detected(layout: FrameLayout) -> None:
    tx, rx = EncoderTx(layout), EncoderRx(layout)
    counters = []
    for k in range(40):
        data = tx.pack(0.1, 0.2)
        counters.append(data[1] & 0x0F)
        assert rx.unpack(data) == (E2E_P01STATUS_INITIAL if k == 0 else RX_OK)
    assert counters == [k % 15 for k in range(40)]  # 14 -> 0 wraps, accepted; 15 is never sent
    stale = tx.pack(0.3, 0.0)
    assert rx.unpack(stale) == RX_OK
    phi_before = rx.phi
    assert rx.unpack(stale) == RX_COUNTER_REPEAT  # a stale (repeated) frame
    assert rx.phi == phi_before
    tx.pack(0.0, 0.0)  # lost on the way: with MaxDeltaCounterInit 1 the next one is still taken
    assert rx.unpack(tx.pack(0.5, 0.0)) == E2E_P01STATUS_OKSOMELOST and rx.phi == pytest.approx(0.5, abs=1e-3)
    for _ in range(2):
        tx.pack(0.0, 0.0)  # two lost: step 3 at the first check after a valid frame is one too many
    assert rx.unpack(tx.pack(0.6, 0.0)) == RX_COUNTER_SKIP and rx.phi == pytest.approx(0.5, abs=1e-3)
    assert rx.errors[RX_COUNTER_REPEAT] == 1 and rx.errors[RX_COUNTER_SKIP] == 1 and rx.counts[RX_OK] == 40
    rx.reset()
    tx.pack(0.0, 0.0)
    tx.pack(0.0, 0.0)
    assert rx.unpack(tx.pack(0.7, 0.0)) == E2E_P01STATUS_INITIAL  # first frame after reset is taken
    assert RX_STATUS_NAMES[RX_COUNTER_SKIP] == "wrongsequence"


def test_max_counter_delta_allows_gaps() -> None:
    layout = FrameLayout.load(CodecConfig(max_counter_delta=3))
    tx, rx = ForceTx(layout), ForceRx(layout)
    assert rx.unpack(tx.pack(1.0, MODE_RUN)) == E2E_P01STATUS_INITIAL
    for _ in range(3):
        tx.pack(0.0, MODE_RUN)
    assert rx.unpack(tx.pack(2.0, MODE_RUN)) == E2E_P01STATUS_OKSOMELOST  # step 4 = MaxDeltaCounterInit + 1
    for _ in range(4):
        tx.pack(0.0, MODE_RUN)
    assert rx.unpack(tx.pack(3.0, MODE_RUN)) == RX_COUNTER_SKIP  # step 5
    assert rx.force == pytest.approx(2.0)


def test_every_single_bit_flip_and_bad_length_are_detected(layout: FrameLayout) -> None:
    tx, rx = EncoderTx(layout), EncoderRx(layout)
    good = tx.pack(0.25, -0.125, True)
    for bit in range(8 * len(good)):
        bad = bytearray(good)
        bad[bit >> 3] ^= 1 << (bit & 7)
        assert rx.unpack(bytes(bad)) == RX_BAD_CRC
    assert rx.unpack(good[:-1]) == RX_BAD_LENGTH
    assert rx.unpack(good + b"\x00") == RX_BAD_LENGTH
    assert rx.errors[RX_BAD_CRC] == 56 and rx.errors[RX_BAD_LENGTH] == 2
    assert rx.unpack(good) == E2E_P01STATUS_INITIAL and rx.phi == pytest.approx(0.25, abs=1e-3)
    # the same payload under another message's data ID fails: the data ID is part of the CRC
    frx = ForceRx(layout)
    ftx = ForceTx(layout)
    data = bytearray(ftx.pack(5.0, MODE_RUN))
    data[0] = e2e_crc(layout.status.data_id, bytes(data[1:]))
    assert frx.unpack(bytes(data)) == RX_BAD_CRC


def test_codec_agrees_with_cantools_bit_for_bit(layout: FrameLayout, db) -> None:
    rng = random.Random(3)
    enc, frc, sts = (db.get_message_by_name(n) for n in ("EncoderAngle", "ForceCommand", "ControllerStatus"))
    etx, ftx, stx = EncoderTx(layout), ForceTx(layout), StatusTx(layout)
    erx, frx, srx = EncoderRx(layout), ForceRx(layout), StatusRx(layout)
    for _ in range(500):
        phi, x, stop = rng.uniform(-800, 800), rng.uniform(-52, 52), rng.random() < 0.5
        counter = etx.counter
        data = etx.pack(phi, x, stop)
        ref = enc.decode(data, decode_choices=False)
        assert ref["AliveCounter"] == counter and ref["EndStop"] == int(stop)
        assert ref["Crc"] == e2e_crc(layout.encoder.data_id, data[1:])
        assert usable(erx.unpack(data))
        assert (erx.phi, erx.x) == (pytest.approx(ref["PhiAngle"], abs=1e-12), pytest.approx(ref["CartPosition"]))
        assert enc.encode(ref, strict=False) == data  # cantools re-encodes the same bytes

        force, mode = rng.uniform(-300, 300), rng.choice([MODE_RUN, MODE_SAFE])
        data = ftx.pack(force, mode)
        ref = frc.decode(data, decode_choices=False)
        assert usable(frx.unpack(data)) and frx.force == pytest.approx(ref["Force"]) and frx.mode == ref["Mode"]
        assert frc.encode(ref, strict=False) == data

        counts = [rng.randrange(4)] + [rng.randrange(300) for _ in range(4)] + [rng.randrange(4)]
        data = stx.pack(*counts)
        ref = sts.decode(data, decode_choices=False)
        expect = [counts[0]] + [min(c, 255) for c in counts[1:5]] + [counts[5]]
        assert [ref[k] for k in ("State", "CrcErrors", "CounterErrors", "Timeouts", "TickOverruns",
                                 "TripReason")] == expect
        assert usable(srx.unpack(data))
        assert [srx.state, srx.crc_errors, srx.counter_errors, srx.timeouts, srx.tick_overruns,
                srx.trip_reason] == expect
        assert sts.encode(ref, strict=False) == data


@pytest.mark.parametrize("field, value", [("encoder_cpr", 0), ("encoder_cpr", 2.5), ("cart_lsb_m", -1e-4),
                                          ("force_lsb_n", math.nan), ("max_counter_delta", 15),
                                          ("max_counter_delta", -1), ("sync_counter_init", 15),
                                          ("max_no_new_or_repeated_data", 1.5)])
def test_codec_config_errors_name_field_and_value(field: str, value: object) -> None:
    with pytest.raises(ConfigError, match=rf"{field}.*{value}"):
        CodecConfig(**{field: value})


def test_dbc_missing_message_or_signal(tmp_path: Path) -> None:
    text = default_dbc_path().read_text()
    no_msg = tmp_path / "no_msg.dbc"
    no_msg.write_text(text.replace("BO_ 272 ForceCommand", "BO_ 272 ForceCmd"))
    with pytest.raises(BusError, match="lacks required message 'ForceCommand'"):
        load_database(no_msg)
    no_sig = tmp_path / "no_sig.dbc"
    no_sig.write_text(text.replace(" SG_ CartPosition ", " SG_ CartPos "))
    with pytest.raises(BusError, match="'EncoderAngle' lacks required signal 'CartPosition'"):
        load_database(no_sig)
    with pytest.raises(BusError, match="lacks required signal"):
        FrameLayout.load(CodecConfig(dbc_path=str(no_sig)))
    with pytest.raises(BusError, match="not found"):
        load_database(tmp_path / "absent.dbc")
    garbage = tmp_path / "garbage.dbc"
    garbage.write_text("BO_ this is not a dbc\n")
    with pytest.raises(BusError, match="garbage.dbc"):
        load_database(garbage)


def test_crc8_pair_table_is_two_byte_steps() -> None:
    """The two-bytes-a-step CRC table of the E2E check and protect: every entry against two single-byte steps."""
    from bus.codec import _CRC8_PAIRS, _CRC8_TABLE

    t = _CRC8_TABLE
    assert len(_CRC8_PAIRS) == 1 << 16
    for crc in range(256):
        for a in range(256):
            row = t[crc ^ a]
            for b in (0, 1, 0x55, 0x80, 0xAA, 0xFF, (crc * 7 + a) & 0xFF):
                assert _CRC8_PAIRS[(crc << 8) ^ (a << 8 | b)] == t[row ^ b]
