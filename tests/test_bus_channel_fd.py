"""The channel model with CAN FD frames: two bit rates, ESI, error frames and fault confinement, bus load,
FD frames on python-can buses and in the CAN logs."""
from __future__ import annotations

import random
import shutil
import subprocess
from pathlib import Path

import can
import pytest

from bus.canlog import CanLogWriter
from bus.channel import (BUS_OFF, ERROR_FRAME_BITS, ERROR_PASSIVE, Channel, ChannelConfig, ErrorFrame,
                         LockstepLink)
from bus.errors import BusError, ConfigError
from conftest import channel_frame as _msg, drain_channel as _drain
from bus.timing import FD_LENGTHS, fd_frame_time_s, fd_phase_bits

NOMINAL, DATA = 1_000_000, 4_000_000


def _fd(**kw: object) -> ChannelConfig:
    settings: dict = {"bitrate": NOMINAL, "latency_s": 0.0, "fd": True, "data_bitrate": DATA, **kw}
    return ChannelConfig(**settings)


def test_fd_frames_back_to_back_at_their_two_bit_rates() -> None:
    ch = Channel(_fd())
    rng = random.Random(3)
    frames = [(0x100 + i, bytes(rng.randrange(256) for _ in range(rng.choice(FD_LENGTHS)))) for i in range(40)]
    for can_id, data in frames:
        ch.submit(0.0, _msg(can_id, data), "plant")
    got = _drain(ch)
    start, expected = 0.0, {}
    for can_id, data in frames:  # the lowest ID first: submission order here
        nominal, fast = fd_phase_bits(can_id, data)
        expected[can_id] = start + (nominal - 3) / NOMINAL + fast / DATA  # delivered at the end of EOF
        start += fd_frame_time_s(can_id, data, NOMINAL, DATA)
    assert [d.msg.arbitration_id for d in got] == [c for c, _ in frames]
    for d in got:
        assert d.msg.timestamp == pytest.approx(expected[d.msg.arbitration_id], abs=1e-12)
        assert d.msg.is_fd and d.msg.bitrate_switch
    assert ch.busy_time_s == pytest.approx(start, rel=1e-12)
    assert ch.bus_load(start) == pytest.approx(1.0)


def test_an_fd_frame_is_shorter_than_the_classical_one_and_holds_64_bytes() -> None:
    classic, fd = Channel(ChannelConfig(latency_s=0.0)), Channel(_fd())
    classic.submit(0.0, _msg(0x100, bytes(8)), "plant")
    fd.submit(0.0, _msg(0x100, bytes(8)), "plant")
    assert fd.next_event_time() < classic.next_event_time()
    _drain(fd)
    fd.submit(1.0, _msg(0x101, bytes(64)), "plant")
    (d,) = fd.pop_due(2.0)
    assert len(d.msg.data) == 64 and d.msg.is_fd
    with pytest.raises(BusError, match="got 11"):
        fd.submit(2.0, _msg(0x102, bytes(11)), "plant")
    with pytest.raises(BusError, match="got 9"):
        classic.submit(2.0, _msg(0x102, bytes(9)), "plant")
    with pytest.raises(ConfigError, match="data_bitrate"):
        ChannelConfig(fd=True, data_bitrate=0)


def test_an_error_passive_transmitter_sends_esi_recessive() -> None:
    # a payload whose stuffing differs with ESI = 1, so the frame's length tells which ESI was sent
    # (64 bytes: BRS 1, ESI 1 and DLC 1111 make six recessive bits, a stuff bit; ESI 0 breaks the run)
    data = next(bytes(n) for n in FD_LENGTHS if fd_phase_bits(0x123, bytes(n), esi=True) != fd_phase_bits(0x123, bytes(n)))
    for passive in (False, True):
        ch = Channel(_fd())
        if passive:
            ch._set(ch._node["plant"], 130, 0, 0.0, True)  # TEC above 127: error passive
            assert ch._node["plant"].state == ERROR_PASSIVE
        ch.submit(0.0, _msg(0x123, data), "plant")
        (d,) = _drain(ch)
        nominal, fast = fd_phase_bits(0x123, data, esi=passive)
        assert d.msg.timestamp == pytest.approx((nominal - 3) / NOMINAL + fast / DATA, abs=1e-12)


def test_fd_errors_fault_confinement_and_error_frames(tmp_path: Path) -> None:
    # every bit in error: each attempt fails at its first bit (nominal rate), 18 bits with the error frame
    log = CanLogWriter(tmp_path / "can.blf", node="plant")
    ch = Channel(_fd(bit_error_rate=1.0), log=log)
    ch.submit(0.0, _msg(0x100, bytes(12)), "plant")
    assert ch.pop_due(1.0) == []
    ch.flush_log()
    log.stop()
    states = ch.node_states(1.0)
    assert states["plant"]["bus_off_count"] == 1 and states["plant"]["tx_errors"] == 32
    assert states["controller"]["rx_errors"] == 32
    # 16 attempts error active (1 + 17 bits), 16 error passive (+6 flag bits, +8 suspend before the next)
    assert ch.busy_time_s == pytest.approx((16 * (1 + ERROR_FRAME_BITS) + 16 * (1 + ERROR_FRAME_BITS + 6)) / NOMINAL)
    back = [m for m in can.BLFReader(tmp_path / "can.blf") if m.is_error_frame]
    assert len(back) == 32


def test_fd_error_in_the_data_phase_is_timed_at_the_data_rate() -> None:
    # one drawn error at a known data-phase bit: the attempt lasts its bits to the error at the frame's rates
    # and the error frame at the nominal rate
    data = bytes(range(12))
    ch = Channel(_fd())
    ch.submit(0.0, _msg(0x100, data), "plant")
    f = ch._node["plant"].heap[0][1]
    k = f.arb + 10  # ten bits into the data phase
    f.errors = (k,)
    got = _drain(ch)
    t_fail = f.arb / NOMINAL + 10 / DATA + ERROR_FRAME_BITS / NOMINAL
    nominal, fast = fd_phase_bits(0x100, data)
    assert got[0].msg.timestamp == pytest.approx(t_fail + (nominal - 3) / NOMINAL + fast / DATA, abs=1e-12)
    assert ch.busy_time_s == pytest.approx(t_fail + fd_frame_time_s(0x100, data, NOMINAL, DATA), abs=1e-12)
    assert ch.retransmissions == 1


def test_fd_error_frames_in_the_blf_log_carry_the_attempts_duration(tmp_path: Path) -> None:
    log = CanLogWriter(tmp_path / "can.blf", node="plant")
    ch = Channel(_fd(), log=log)
    ch.submit(0.0, _msg(0x100, bytes(range(12))), "plant")
    f = ch._node["plant"].heap[0][1]
    f.errors = (f.arb + 10,)
    captured: list = []
    ch.log = type("Tap", (), {"node": "plant", "write_many": staticmethod(captured.extend)})()
    _drain(ch)
    ch.flush_log()
    (err,) = [m for m in captured if isinstance(m, ErrorFrame)]
    assert err.is_fd and err.attempt_s == pytest.approx((f.arb + ERROR_FRAME_BITS) / NOMINAL + 10 / DATA)
    log.write_many(captured)
    log.stop()
    assert [m.is_fd for m in can.BLFReader(tmp_path / "can.blf") if not m.is_error_frame] == [True]


def test_a_node_alone_gets_ack_errors_on_fd_frames_too() -> None:
    ch = Channel(_fd(), nodes=("plant", "controller"))
    ch._set(ch._node["controller"], 256, 0, 0.0, True)
    assert ch._node["controller"].state == BUS_OFF
    ch.submit(0.0, _msg(0x100, bytes(8)), "plant")
    ch.next_event_time(0.01)
    assert ch._node["plant"].tx_errors >= 1


def test_fd_lockstep_link_carries_fd_frames_over_python_can(tmp_path: Path) -> None:
    with LockstepLink(_fd()) as link:
        link.send("plant", 0.0, _msg(0x100, bytes(range(12))))
        (d,) = link.advance(1.0)
        assert d.msg.is_fd and d.msg.bitrate_switch and bytes(d.msg.data) == bytes(range(12))


@pytest.mark.parametrize("suffix", [".blf", ".asc", ".mf4"])
def test_fd_frames_read_back_from_every_log_format(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"can{suffix}"
    log = CanLogWriter(path, node="controller")
    ch = Channel(_fd(latency_s=50e-6), log=log)
    sent = []
    for i, n in enumerate((7, 12, 4, 64)):
        data = bytes((i * 31 + j) & 0xFF for j in range(n))
        ch.submit(i * 1e-3, _msg(0x100 + i, data), "plant" if i % 2 == 0 else "controller")
        sent.append((0x100 + i, data, i % 2 == 0))
    _drain(ch)
    ch.flush_log()
    log.stop()
    back = list(can.LogReader(path))
    assert [(m.arbitration_id, bytes(m.data), m.is_rx) for m in back] == sent
    assert all(m.is_fd and m.bitrate_switch and not m.error_state_indicator for m in back)


@pytest.mark.skipif(shutil.which("asc2log") is None, reason="can-utils (asc2log) is not installed")
def test_can_utils_reads_the_fd_asc_log(tmp_path: Path) -> None:
    path = tmp_path / "can.asc"
    log = CanLogWriter(path)
    ch = Channel(_fd(), log=log)
    ch.submit(0.0, _msg(0x100, bytes(range(12))), "plant")
    ch.submit(0.0, _msg(0x110, bytes(4)), "controller")
    _drain(ch)
    ch.flush_log()
    log.stop()
    out = subprocess.run(["asc2log", "-I", str(path)], capture_output=True, text=True, check=True).stdout
    # candump's log format: "(time) canX ID##<flags><data>" is an FD frame (flags 1: bit rate switch)
    frames = [line.split()[2] for line in out.splitlines() if line.startswith("(")]
    assert frames == ["100##1" + bytes(range(12)).hex().upper(), "110##100000000"]
