"""E2E Profile 1 against autosar-e2e (the oracle for protect and CRC check) and against the check state machine
transcribed from AUTOSAR's E2E_P01Check flow; every frame of a run's CAN log checked by the oracle."""
from __future__ import annotations

import dataclasses
import random
from pathlib import Path

import can
import cantools
import pytest
from e2e.p01 import e2e_p01_check, e2e_p01_protect
from hypothesis import given, settings
from hypothesis import strategies as st

from bus.codec import (
    E2E_P01_DATAID_ALT,
    E2E_P01_DATAID_BOTH,
    E2E_P01_DATAID_LOW,
    E2E_P01_DATAID_NIBBLE,
    E2E_P01STATUS_INITIAL,
    E2E_P01STATUS_NONEWDATA,
    E2E_P01STATUS_OK,
    E2E_P01STATUS_OKSOMELOST,
    E2E_P01STATUS_REPEATED,
    E2E_P01STATUS_SYNC,
    E2E_P01STATUS_WRONGCRC,
    E2E_P01STATUS_WRONGSEQUENCE,
    RX_BAD_LENGTH,
    CodecConfig,
    EncoderTx,
    ForceTx,
    FrameLayout,
    MessageLayout,
    P01Receiver,
    StatusTx,
    e2e_crc,
    p01_protect,
    usable,
)
from bus.dbc import default_dbc_path, load_database
from bus.errors import BusError
from hil.rig.master import run_scenario
from hil.rig.scenario import load_scenario

MODES = (E2E_P01_DATAID_BOTH, E2E_P01_DATAID_ALT, E2E_P01_DATAID_LOW, E2E_P01_DATAID_NIBBLE)
LAYOUT = FrameLayout.load(CodecConfig())

data_ids = st.integers(0, 0xFFFF)
modes = st.sampled_from(MODES)
counters = st.integers(0, 14)
payloads = st.binary(min_size=2, max_size=8)


def _oracle_ok(data: bytes, data_id: int, mode: int) -> bool:
    return e2e_p01_check(bytearray(data), data_id, data_id_mode=mode)


# -- protect -------------------------------------------------------------------------------------------------


@settings(max_examples=300, deadline=None)
@given(payload=payloads, data_id=data_ids, mode=modes, counter=counters)
def test_protect_writes_what_the_oracle_writes(payload, data_id, mode, counter):
    ours = bytearray(payload)
    p01_protect(ours, data_id, counter, mode)
    ref = bytearray(payload)
    ref[1] = (ref[1] & 0xF0) | counter
    e2e_p01_protect(ref, data_id, data_id_mode=mode, increment_counter=False)
    assert ours == ref and ours[1] & 0x0F == counter
    assert e2e_crc(data_id, bytes(ours[1:]), mode) == ref[0]


def _with_e2e(layout: FrameLayout, data_id: int, mode: int) -> FrameLayout:
    """The shipped frames under another data ID and mode (what a DBC's E2E_DataID / E2E_DataIDMode give)."""
    msgs = {name: dataclasses.replace(getattr(layout, name), data_id=data_id, data_id_mode=mode)
            for name in ("encoder", "force", "status")}
    return dataclasses.replace(layout, **msgs)


@settings(max_examples=60, deadline=None)
@given(data_id=data_ids, mode=st.sampled_from(MODES[:3]), seed=st.integers(0, 2**32 - 1),
       skip=st.integers(0, 40))
def test_every_frame_the_senders_pack_passes_the_oracle(data_id, mode, seed, skip):
    layout = _with_e2e(LAYOUT, data_id, mode)
    rng = random.Random(seed)
    etx, ftx, stx = EncoderTx(layout), ForceTx(layout), StatusTx(layout)
    for _ in range(skip):  # start anywhere in the counter cycle
        etx.pack(0.0, 0.0)
    for k in range(45):
        expect = (skip + k) % 15
        frames = [(etx.pack(rng.uniform(-4, 4), rng.uniform(-2, 2), rng.random() < 0.5), expect),
                  (ftx.pack(rng.uniform(-400, 400), rng.randrange(3)), k % 15),
                  (stx.pack(rng.randrange(4), rng.randrange(300), rng.randrange(300), 0, 0, rng.randrange(4)),
                   k % 15)]
        for data, counter in frames:
            assert data[1] & 0x0F == counter  # 0..14, then 0 again; never 15
            assert _oracle_ok(data, data_id, mode)
            # the data ID is protected: the bytes of it that the mode includes (ALT: low byte for an even counter)
            covered = 8 if mode == E2E_P01_DATAID_ALT and counter % 2 else 0
            width = 16 if mode == E2E_P01_DATAID_BOTH else 8
            flip = 1 << (covered + rng.randrange(width))
            assert not _oracle_ok(data, data_id ^ flip, mode)


def test_the_shipped_dbc_says_both_with_a_data_id_per_message():
    db = load_database()
    for name, msg in (("EncoderAngle", LAYOUT.encoder), ("ForceCommand", LAYOUT.force),
                      ("ControllerStatus", LAYOUT.status)):
        attrs = db.get_message_by_name(name).dbc.attributes
        assert msg.data_id == attrs["E2E_DataID"].value and msg.data_id_mode == E2E_P01_DATAID_BOTH
        assert db.get_message_by_name(name).get_signal_by_name("AliveCounter").maximum == 14


def test_dbc_data_id_mode_is_read_and_nibble_needs_free_bits(tmp_path: Path):
    text = default_dbc_path().read_text()
    alt = tmp_path / "alt.dbc"
    alt.write_text(text.replace('BA_ "E2E_DataIDMode" BO_ 272 0;', 'BA_ "E2E_DataIDMode" BO_ 272 1;'))
    layout = FrameLayout.load(CodecConfig(dbc_path=str(alt)))
    assert layout.force.data_id_mode == E2E_P01_DATAID_ALT and layout.encoder.data_id_mode == E2E_P01_DATAID_BOTH
    tx = ForceTx(layout)
    for _ in range(3):
        assert _oracle_ok(tx.pack(1.0), layout.force.data_id, E2E_P01_DATAID_ALT)
    nibble = tmp_path / "nibble.dbc"
    nibble.write_text(text.replace('BA_ "E2E_DataIDMode" BO_ 272 0;', 'BA_ "E2E_DataIDMode" BO_ 272 3;'))
    with pytest.raises(BusError, match="NIBBLE .* bits 12..15, which signal Mode uses"):
        FrameLayout.load(CodecConfig(dbc_path=str(nibble)))
    big = tmp_path / "big.dbc"
    big.write_text(text.replace('BA_ "E2E_DataID" BO_ 272 258;', 'BA_ "E2E_DataID" BO_ 272 70000;')
                   .replace('"E2E_DataID" INT 0 65535', '"E2E_DataID" INT 0 99999'))
    with pytest.raises(BusError, match="E2E_DataID must be an integer in \\[0, 65535\\], got 70000"):
        FrameLayout.load(CodecConfig(dbc_path=str(big)))


# -- check: the reference state machine ------------------------------------------------------------------------


class ReferenceCheck:
    """E2E_P01Check as AUTOSAR's flow chart draws it, with autosar-e2e for the CRC verdict."""

    def __init__(self, data_id, mode, max_delta_counter_init, max_no_new_or_repeated_data, sync_counter_init):
        self.cfg = dict(DataID=data_id, DataIDMode=mode, MaxDeltaCounterInit=max_delta_counter_init,
                        MaxNoNewOrRepeatedData=max_no_new_or_repeated_data, SyncCounterInit=sync_counter_init)
        self.s = dict(LastValidCounter=0, MaxDeltaCounter=0, WaitForFirstData=True, NewDataAvailable=True,
                      LostData=0, Status=E2E_P01STATUS_NONEWDATA, SyncCounter=0, NoNewOrRepeatedDataCounter=0)

    def __call__(self, data):
        c, s = self.cfg, self.s
        s["NewDataAvailable"] = data is not None
        s["MaxDeltaCounter"] = min(s["MaxDeltaCounter"] + 1, 14)
        if not s["NewDataAvailable"]:
            s["NoNewOrRepeatedDataCounter"] = min(s["NoNewOrRepeatedDataCounter"] + 1, 14)
            s["Status"] = E2E_P01STATUS_NONEWDATA
            return s["Status"]
        received = data[1] & 0x0F
        if not e2e_p01_check(bytearray(data), c["DataID"], data_id_mode=c["DataIDMode"]):  # also for counter 15
            s["Status"] = E2E_P01STATUS_WRONGCRC
            return s["Status"]
        if s["WaitForFirstData"]:
            s["WaitForFirstData"] = False
            s["MaxDeltaCounter"] = c["MaxDeltaCounterInit"]
            s["LastValidCounter"] = received
            s["Status"] = E2E_P01STATUS_INITIAL
            return s["Status"]
        delta = (received - s["LastValidCounter"]) % 15
        if delta == 0:
            s["NoNewOrRepeatedDataCounter"] = min(s["NoNewOrRepeatedDataCounter"] + 1, 14)
            s["Status"] = E2E_P01STATUS_REPEATED
        elif delta <= s["MaxDeltaCounter"]:
            s["MaxDeltaCounter"] = c["MaxDeltaCounterInit"]
            s["LastValidCounter"] = received
            s["LostData"] = delta - 1
            plain = E2E_P01STATUS_OK if delta == 1 else E2E_P01STATUS_OKSOMELOST
            if s["NoNewOrRepeatedDataCounter"] <= c["MaxNoNewOrRepeatedData"]:
                s["NoNewOrRepeatedDataCounter"] = 0
                if s["SyncCounter"] > 0:
                    s["SyncCounter"] -= 1
                    s["Status"] = E2E_P01STATUS_SYNC
                else:
                    s["Status"] = plain
            else:
                s["NoNewOrRepeatedDataCounter"] = 0
                s["SyncCounter"] = c["SyncCounterInit"]
                s["Status"] = E2E_P01STATUS_SYNC
        else:
            s["NoNewOrRepeatedDataCounter"] = 0
            s["SyncCounter"] = c["SyncCounterInit"]
            if s["SyncCounter"] > 0:
                s["MaxDeltaCounter"] = c["MaxDeltaCounterInit"]
                s["LastValidCounter"] = received
            s["Status"] = E2E_P01STATUS_WRONGSEQUENCE
        return s["Status"]


def _receiver(data_id, mode, dlc, delta, no_new, sync) -> P01Receiver:
    cfg = CodecConfig(max_counter_delta=delta, max_no_new_or_repeated_data=no_new, sync_counter_init=sync)
    return P01Receiver(MessageLayout("Test", 0x123, dlc, data_id, {}, mode), cfg)


def _same_state(rx: P01Receiver, ref: ReferenceCheck) -> bool:
    s = ref.s
    return (rx.last_valid_counter, rx.max_delta_counter, rx.wait_for_first_data, rx.lost_data, rx.sync_counter,
            rx.no_new_or_repeated_data_counter) == (
        s["LastValidCounter"], s["MaxDeltaCounter"], s["WaitForFirstData"], s["LostData"], s["SyncCounter"],
        s["NoNewOrRepeatedDataCounter"])


EVENTS = ("next", "next", "next", "lose", "repeat", "corrupt", "none", "jump", "garbage", "fifteen")


@settings(max_examples=150, deadline=None)
@given(data_id=data_ids, mode=modes, dlc=st.integers(2, 8), delta=st.integers(0, 14), no_new=st.integers(0, 14),
       sync=st.integers(0, 14), seed=st.integers(0, 2**32 - 1))
def test_check_state_machine_matches_the_reference(data_id, mode, dlc, delta, no_new, sync, seed):
    rng = random.Random(seed)
    rx, ref = _receiver(data_id, mode, dlc, delta, no_new, sync), ReferenceCheck(data_id, mode, delta, no_new, sync)
    counter, last_sent, cycles = 0, None, 0
    seen = set()
    for _ in range(300):
        event = rng.choice(EVENTS)
        data = None
        if event in ("next", "lose", "jump", "corrupt", "fifteen"):
            if event == "jump":
                counter = (counter + rng.randrange(1, 15)) % 15
            frame = bytearray(rng.randbytes(dlc))
            p01_protect(frame, data_id, counter, mode)
            counter = (counter + 1) % 15
            last_sent = bytes(frame)
            if event == "lose":  # the sender moves on, the receiver sees nothing of it
                continue
            if event == "corrupt":
                bit = rng.randrange(8 * dlc)
                frame[bit >> 3] ^= 1 << (bit & 7)
            if event == "fifteen":  # a sender that counts to 15: a valid CRC over counter 15
                frame[1] |= 0x0F
                frame[0] = e2e_crc(data_id, bytes(frame[1:]), mode)
            data = bytes(frame)
        elif event == "repeat" and last_sent is not None:
            data = last_sent
        elif event == "garbage":
            data = rng.randbytes(dlc)
        if data is None:
            assert rx.end_cycle() is True
            status = E2E_P01STATUS_NONEWDATA
        else:
            status = rx._check(data)
            assert rx.end_cycle() is False  # a frame reached the check in this cycle
        assert status == ref(data) == rx.status
        assert _same_state(rx, ref)
        seen.add(status)
        cycles += 1
    assert sum(rx.counts) == cycles
    assert E2E_P01STATUS_WRONGCRC in seen and E2E_P01STATUS_INITIAL in seen and E2E_P01STATUS_NONEWDATA in seen


@settings(max_examples=200, deadline=None)
@given(data=st.binary(min_size=0, max_size=9), data_id=data_ids, mode=modes)
def test_any_payload_is_judged_as_the_oracle_judges_its_crc(data, data_id, mode):
    rx = _receiver(data_id, mode, 6, 1, 14, 0)
    status = rx._check(data)
    if len(data) != 6:
        assert status == RX_BAD_LENGTH and sum(rx.counts) == 1 and rx.max_delta_counter == 0
        return
    # the oracle refuses a counter of 15 whatever the CRC, and so does the check
    assert status == (E2E_P01STATUS_INITIAL if _oracle_ok(data, data_id, mode) else E2E_P01STATUS_WRONGCRC)


def test_the_specifications_example_of_max_delta_counter():
    # AUTOSAR: with MaxDeltaCounterInit 1 and counter 1 received, the next reception may carry 2 or 3, not 4;
    # each check without new data adds one to the tolerance
    def after_one(counter, no_data_cycles=0):
        rx = _receiver(0x1234, E2E_P01_DATAID_BOTH, 4, 1, 14, 0)
        for c in (0, 1):
            frame = bytearray(4)
            p01_protect(frame, 0x1234, c)
            rx._check(bytes(frame))
            rx.end_cycle()
        for _ in range(no_data_cycles):
            rx.end_cycle()
        frame = bytearray(4)
        p01_protect(frame, 0x1234, counter)
        return rx._check(bytes(frame))

    assert [after_one(c) for c in (1, 2, 3, 4)] == [E2E_P01STATUS_REPEATED, E2E_P01STATUS_OK,
                                                    E2E_P01STATUS_OKSOMELOST, E2E_P01STATUS_WRONGSEQUENCE]
    assert after_one(4, no_data_cycles=1) == E2E_P01STATUS_OKSOMELOST
    assert after_one(6, no_data_cycles=2) == E2E_P01STATUS_WRONGSEQUENCE


def test_resynchronisation_after_too_many_cycles_without_new_data():
    rx = _receiver(7, E2E_P01_DATAID_LOW, 3, 1, 2, 3)  # MaxNoNewOrRepeatedData 2, SyncCounterInit 3
    frames = []
    for c in range(12):
        frame = bytearray(3)
        p01_protect(frame, 7, c % 15, E2E_P01_DATAID_LOW)
        frames.append(bytes(frame))
    got = [rx._check(frames[0]), rx._check(frames[1])]
    rx.end_cycle()  # the cycle of frame 1
    for _ in range(3):  # three cycles without data: more than MaxNoNewOrRepeatedData
        rx.end_cycle()
    got += [rx._check(f) for f in frames[2:8]]
    assert got == [E2E_P01STATUS_INITIAL, E2E_P01STATUS_OK] + [E2E_P01STATUS_SYNC] * 4 + [E2E_P01STATUS_OK] * 2
    assert [usable(s) for s in got[:3]] == [True, True, False]


# -- the frames of a run -----------------------------------------------------------------------------------------


def _run_log(tmp_path: Path, name: str | None, fmu_path):
    sc = load_scenario(name, ["run.progress=false", "run.duration_s=3", "record.rerun=false", "record.trace=false"])
    out = tmp_path / (name or "default")
    metrics = run_scenario(sc, out, fmu_path=fmu_path).metrics
    db = cantools.database.load_file(str(out / "cartpole.dbc"))  # the run's DBC, not the codec's layout
    data_id = {m.frame_id: m.dbc.attributes["E2E_DataID"].value for m in db.messages}
    log = list(can.BLFReader(str(out / "can.blf")))
    metrics["error_frames_in_log"] = sum(m.is_error_frame for m in log)
    return metrics, data_id, [m for m in log if not m.is_error_frame]


def _passes(msg: can.Message, data_id: dict[int, int]) -> bool:
    return _oracle_ok(bytes(msg.data), data_id[msg.arbitration_id], E2E_P01_DATAID_BOTH)


def _one_bit_from_valid(msg: can.Message, data_id: dict[int, int]) -> bool:
    for bit in range(8 * len(msg.data)):
        data = bytearray(msg.data)
        data[bit >> 3] ^= 1 << (bit & 7)
        if _oracle_ok(bytes(data), data_id[msg.arbitration_id], E2E_P01_DATAID_BOTH):
            return True
    return False


def test_every_frame_of_a_default_run_passes_the_oracle(tmp_path, fmu_path):
    m, data_id, frames = _run_log(tmp_path, None, fmu_path)
    assert len(frames) > 6000 and {f.arbitration_id for f in frames} == set(data_id)
    assert all(_passes(f, data_id) for f in frames)
    for can_id in data_id:  # no loss on the default bus: each message's counters run 0, 1, ..., 14, 0, ...
        counters = [f.data[1] & 0x0F for f in frames if f.arbitration_id == can_id]
        assert counters == [k % 15 for k in range(len(counters))]
    assert m["frames_rejected"] == 0
    assert m["firmware"]["e2e_status"]["initial"] == 1 and m["ioboard"]["e2e_status"]["initial"] == 1


def test_in_a_hard_run_exactly_the_corrupted_frames_fail_the_oracle(tmp_path, fmu_path):
    m, data_id, frames = _run_log(tmp_path, "hard", fmu_path)
    rx_enc = [f for f in frames if f.is_rx]
    tx = [f for f in frames if not f.is_rx]
    assert {f.arbitration_id for f in rx_enc} == {LAYOUT.encoder_id}
    assert all(_passes(f, data_id) for f in tx)  # the controller's frames as transmitted
    failed = [f for f in rx_enc if not _passes(f, data_id)]
    fw, io = m["firmware"]["e2e_status"], m["ioboard"]["e2e_status"]
    # the log is the controller's view: what fails there is what its firmware found; the channel's corrupted
    # frames are those and the ForceCommand frames the I/O board found
    assert len(failed) == fw["wrongcrc"] > 0 and m["frames_corrupted"] == fw["wrongcrc"] + io["wrongcrc"]
    assert all(_one_bit_from_valid(f, data_id) for f in failed)  # one flipped bit each, as injected
    assert fw["bad_length"] == io["bad_length"] == 0
    # wire errors: each one an error frame in the log and a retransmission, never a frame passed on
    assert m["error_frames_in_log"] == m["retransmissions"] > 0


def test_protect_refuses_what_profile_1_does_not_define():
    from bus.errors import ConfigError

    with pytest.raises(ConfigError, match="counter must be in \\[0, 14\\], got 15"):
        p01_protect(bytearray(4), 1, 15)
    with pytest.raises(ConfigError, match="data ID mode 4"):
        p01_protect(bytearray(4), 1, 0, 4)
