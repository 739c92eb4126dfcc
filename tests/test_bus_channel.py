"""Channel model: arbitration, queueing, bus load, latency/jitter/loss statistics, reproducibility, links, logs."""
from __future__ import annotations

import math
from pathlib import Path

import can
import pytest

from bus.canbus import open_bus
from bus.canlog import CanLogWriter
from bus.channel import ERROR_FRAME_BITS, Channel, ChannelConfig, LockstepLink
from bus.codec import RX_BAD_CRC, RX_COUNTER_SKIP, EncoderRx, EncoderTx, ForceTx, FrameLayout, usable
from bus.timing import frame_bits
from bus.errors import BusError, ConfigError
from conftest import channel_frame as _msg, drain_channel as _drain

LAYOUT = FrameLayout.load()


def test_arbitration_and_queueing_with_three_nodes() -> None:
    cfg = ChannelConfig(bitrate=500_000, latency_s=0.0)
    ch = Channel(cfg, nodes=("a", "b", "c"))
    frames = {0x300: ("a", b"\x01\x02"), 0x200: ("b", b"\xff" * 8), 0x100: ("c", b"")}
    for can_id, (node, data) in frames.items():  # all at t=0, highest ID submitted first
        ch.submit(0.0, _msg(can_id, data), node)
    ch.pop_due(10e-6)  # time moves on while 0x100 is on the bus
    ch.submit(10e-6, _msg(0x050, b"\x00"), "a")  # waits for the bus, then beats the waiting 0x200 and 0x300
    got = _drain(ch)
    order = [d.msg.arbitration_id for d in got if d.receiver == ("b" if d.sender != "b" else "c")]
    assert order == [0x100, 0x050, 0x200, 0x300]
    assert {(d.msg.arbitration_id, d.receiver) for d in got} == {
        (0x100, "a"), (0x100, "b"), (0x050, "b"), (0x050, "c"), (0x200, "a"), (0x200, "c"), (0x300, "b"),
        (0x300, "c")}
    # back to back on the bus: each frame starts when the previous one (IFS included) ends
    start, expected = 0.0, {}
    for can_id, data in [(0x100, b""), (0x050, b"\x00"), (0x200, b"\xff" * 8), (0x300, b"\x01\x02")]:
        bits = frame_bits(can_id, data)
        expected[can_id] = start + (bits - 3) / cfg.bitrate
        start += bits / cfg.bitrate
    for d in got:
        assert d.msg.timestamp == pytest.approx(expected[d.msg.arbitration_id], abs=1e-12)
    assert ch.busy_time_s == pytest.approx(start)
    assert ch.frames_sent == ch.frames_delivered == 4


def test_lower_id_submitted_at_the_same_instant_still_wins() -> None:
    ch = Channel(ChannelConfig(latency_s=0.0))
    ch.submit(0.0, _msg(0x110, bytes(4)), "controller")
    t_force_alone = ch.next_event_time()  # look-ahead must not commit the transmission
    ch.submit(0.0, _msg(0x100, bytes(7)), "plant")
    got = _drain(ch)
    assert [d.msg.arbitration_id for d in got] == [0x100, 0x110]
    assert got[1].msg.timestamp > t_force_alone


def test_bus_load_of_default_traffic_matches_hand_calculation() -> None:
    ch = Channel(ChannelConfig())
    etx, ftx = EncoderTx(LAYOUT), ForceTx(LAYOUT)
    hand_bits = 0
    for k in range(1000):  # 1 s of traffic: EncoderAngle at each ms, ForceCommand when it has arrived
        t = k * 1e-3
        ch.pop_due(t)
        data = etx.pack(0.3 * math.sin(k / 50), 0.01 * k)
        ch.submit(t, _msg(LAYOUT.encoder_id, data), "plant")
        hand_bits += frame_bits(LAYOUT.encoder_id, data)
        t_rx = ch.next_event_time()
        ch.pop_due(t_rx)
        data = ftx.pack(5.0 * math.cos(k / 30), 0)
        ch.submit(t_rx, _msg(LAYOUT.force_id, data), "controller")
        hand_bits += frame_bits(LAYOUT.force_id, data)
    ch.pop_due(1.0)
    assert ch.bus_load(1.0) == pytest.approx(hand_bits / 1e6 / 1.0, rel=1e-9)
    # by hand: 7-byte frame 47 + 56 bits, 4-byte frame 47 + 32 bits, plus 0..22 and 0..16 stuff bits, at 1 Mbit/s
    assert (103 + 79) / 1000 <= ch.bus_load(1.0) <= (125 + 95) / 1000
    assert ch.frames_delivered == 2000


def _independent_traffic(cfg: ChannelConfig, n: int) -> tuple[Channel, list]:
    """``n`` EncoderAngle frames 1 ms apart (no queueing); the channel and its deliveries."""
    ch, out = Channel(cfg), []
    etx = EncoderTx(LAYOUT)
    for k in range(n):
        out += ch.pop_due(k * 1e-3)
        ch.submit(k * 1e-3, _msg(LAYOUT.encoder_id, etx.pack(0.001 * k, 0.0)), "plant")
    out += ch.pop_due(n * 1e-3 + 1.0)
    return ch, out


def test_latency_jitter_and_loss_statistics_match_config() -> None:
    n, lat, jit, drop = 20_000, 100e-6, 40e-6, 0.1
    ch, got = _independent_traffic(ChannelConfig(latency_s=lat, jitter_s=jit, drop_rate=drop, seed=7), n)
    lost = ch.frames_dropped / n
    assert abs(lost - drop) <= 4 * math.sqrt(drop * (1 - drop) / n)
    assert ch.frames_delivered + ch.frames_dropped == n == ch.frames_sent
    # latency = wire time to the end of EOF (exact, from the delivered payload) + latency_s + U[0, jitter_s]
    jitter = [d.latency - lat - (frame_bits(d.msg.arbitration_id, d.msg.data) - 3) / 1e6 for d in got]
    m = len(jitter)
    assert m == ch.frames_delivered and min(jitter) >= -1e-12 and max(jitter) <= jit + 1e-12
    mean = sum(jitter) / m
    assert abs(mean - jit / 2) <= 4 * jit / math.sqrt(12 * m)
    var = sum((j - mean) ** 2 for j in jitter) / (m - 1)
    assert var == pytest.approx(jit**2 / 12, rel=0.05)  # 4 standard errors of the variance (1.3 % here)
    assert ch.latency_mean_s == pytest.approx(sum(d.latency for d in got) / m)
    assert ch.latency_max_s == max(d.latency for d in got)


def test_burst_loss_fraction_and_burst_lengths() -> None:
    n, q, length = 30_000, 0.01, 5
    ch = Channel(ChannelConfig(burst_drop_rate=q, burst_length=length, seed=3))
    etx, lost = EncoderTx(LAYOUT), []
    for k in range(n):
        ch.submit(k * 1e-3, _msg(LAYOUT.encoder_id, etx.pack(0.0, 0.0)), "plant")
        before = ch.frames_delivered
        ch.pop_due(k * 1e-3 + 0.5e-3)
        lost.append(ch.frames_delivered == before)
    expected = q * length / (1 - q + q * length)
    bursts = expected * n / length
    assert abs(sum(lost) / n - expected) <= 5 * length * math.sqrt(bursts) / n
    runs, run = [], 0
    for flag in lost + [False]:
        if flag:
            run += 1
        elif run:
            runs.append(run)
            run = 0
    assert all(r % length == 0 for r in runs)  # bursts only, each exactly burst_length (adjacent ones merge)


def _first_error_bit_mean(ber: float, wire_bits: int) -> float:
    """E[position of the first errored bit | the attempt has one], bits independent with probability ``ber``."""
    p = 1 - (1 - ber) ** wire_bits
    return sum(k * ber * (1 - ber) ** (k - 1) for k in range(1, wire_bits + 1)) / p


# 5e-4 at most: from about 1e-3 on, the TEC's +8 per error outweighs its -1 per clean frame often enough for the
# node to go error passive (longer error frames) or bus-off, which tests/test_fault_confinement.py checks
@pytest.mark.parametrize("ber", [2e-4, 5e-4])
def test_wire_bit_errors_per_bit_cost_retransmissions_and_time(ber: float) -> None:
    n, data = 10_000, bytes(7)
    wire = frame_bits(LAYOUT.encoder_id, data) - 3  # SOF through EOF, stuff bits included
    p = 1 - (1 - ber) ** wire  # an attempt fails if any of its bits is hit
    cfg = ChannelConfig(latency_s=0.0, bit_error_rate=ber, seed=11)
    ch, clean = Channel(cfg), Channel(ChannelConfig(latency_s=0.0, seed=11))
    for k in range(n):  # 1 ms apart: no queueing, and even 32 attempts fit
        for c in (ch, clean):
            c.pop_due(k * 1e-3)
            c.submit(k * 1e-3, _msg(LAYOUT.encoder_id, data), "plant")
    ch.pop_due(n * 1e-3 + 1.0)
    clean.pop_due(n * 1e-3 + 1.0)
    # failed attempts per frame are geometric (the TEC stays far below error passive here)
    expect, sd = n * p / (1 - p), math.sqrt(n * p) / (1 - p)
    assert abs(ch.retransmissions - expect) <= 4 * sd
    assert ch.frames_delivered == n and ch.frames_dropped == 0
    assert ch.node_states(n * 1e-3 + 1.0)["plant"]["tec_max"] < 128
    # each failed attempt occupies the bus up to and including its first errored bit, then 17 error-frame bits
    extra_bits = (ch.busy_time_s - clean.busy_time_s) * cfg.bitrate
    mean_k = extra_bits / ch.retransmissions - ERROR_FRAME_BITS
    assert abs(mean_k - _first_error_bit_mean(ber, wire)) <= 4 * (wire / math.sqrt(12)) / math.sqrt(
        ch.retransmissions)
    assert ch.latency_max_s > clean.latency_max_s


def test_payload_faults_are_caught_by_crc8() -> None:
    n, rate = 5000, 0.05
    ch = Channel(ChannelConfig(payload_fault_rate=rate, seed=5))
    etx, erx, bad = EncoderTx(LAYOUT), EncoderRx(LAYOUT), 0
    for k in range(n):
        ch.submit(k * 1e-3, _msg(LAYOUT.encoder_id, etx.pack(0.01 * k, 0.0)), "plant")
        for d in ch.pop_due(k * 1e-3 + 0.5e-3):
            status = erx.unpack(d.msg.data)
            bad += status == RX_BAD_CRC
            assert usable(status) or status == RX_BAD_CRC  # E2E Profile 1 takes the frame after a rejected one
    assert abs(ch.frames_corrupted / n - rate) <= 4 * math.sqrt(rate * (1 - rate) / n)
    assert bad == ch.frames_corrupted > 0
    assert erx.errors[RX_COUNTER_SKIP] == 0


def test_same_seed_same_sequence() -> None:
    cfg = ChannelConfig(jitter_s=30e-6, drop_rate=0.05, burst_drop_rate=0.01, bit_error_rate=5e-4,
                        payload_fault_rate=0.05, seed=42)

    def trace(c: ChannelConfig) -> tuple:
        ch, got = _independent_traffic(c, 2000)
        return ([(d.msg.timestamp, bytes(d.msg.data)) for d in got], ch.frames_dropped, ch.retransmissions,
                ch.frames_corrupted)

    assert trace(cfg) == trace(cfg)
    assert trace(cfg) != trace(ChannelConfig(**{**cfg.__dict__, "seed": 43}))


def test_time_contract_and_nodes() -> None:
    ch = Channel()
    ch.submit(1e-3, _msg(0x100, bytes(7)), "plant")
    with pytest.raises(BusError, match="before the channel time"):
        ch.submit(0.5e-3, _msg(0x100, bytes(7)), "plant")
    with pytest.raises(BusError, match="unknown CAN node 'pump'"):
        ch.submit(2e-3, _msg(0x100, bytes(7)), "pump")
    assert Channel().next_event_time() == math.inf


@pytest.mark.parametrize("field, value", [("latency_s", -1e-6), ("jitter_s", -1.0), ("drop_rate", 1.5),
                                          ("drop_rate", -0.1), ("burst_drop_rate", 2), ("bit_error_rate", -1),
                                          ("payload_fault_rate", 1.01), ("bitrate", 0), ("bitrate", -500000),
                                          ("burst_length", 0)])
def test_channel_config_errors_name_field_and_value(field: str, value: object) -> None:
    with pytest.raises(ConfigError, match=rf"{field}.*{value}"):
        ChannelConfig(**{field: value})


def test_lockstep_link_carries_frames_on_python_can() -> None:
    etx, erx = EncoderTx(LAYOUT), EncoderRx(LAYOUT)
    with LockstepLink(ChannelConfig(latency_s=20e-6)) as link, LockstepLink() as other:
        link.send("plant", 0.0, _msg(LAYOUT.encoder_id, etx.pack(0.2, -0.1)))
        t = link.next_event_time()
        assert link.advance(t - 1e-9) == [] and link.recv("controller") is None
        (d,) = link.advance(t)
        msg = d.msg  # as the controller's python-can bus handed it over
        assert msg.channel == link.channel_name and msg.timestamp == t and msg.is_rx
        assert link.recv("controller") is None  # advance() read it off the receiving bus
        assert usable(erx.unpack(msg.data)) and erx.phi == pytest.approx(0.2, abs=1e-3)
        assert link.recv("plant") is None and other.recv("controller") is None  # no echo, no cross-talk
    link.shutdown()  # a second shutdown is harmless


def _logged_run(path: Path) -> tuple[list[can.Message], Channel, int]:
    written: list[can.Message] = []
    to_controller = 0
    log = CanLogWriter(path)
    original, original_many = log.write, log.write_many
    log.write = lambda m: (written.append(m), original(m))  # type: ignore[method-assign]
    log.write_many = lambda ms: (written.extend(ms), original_many(ms))  # type: ignore[method-assign]
    cfg = ChannelConfig(jitter_s=10e-6, drop_rate=0.05, bit_error_rate=5e-4, seed=9)
    with LockstepLink(cfg, log=log) as link:
        etx, ftx = EncoderTx(LAYOUT), ForceTx(LAYOUT)
        for k in range(300):
            t = k * 1e-3
            to_controller += sum(d.receiver == "controller" for d in link.advance(t))
            link.send("plant", t, _msg(LAYOUT.encoder_id, etx.pack(0.001 * k, 0.0)))
            t_rx = link.next_event_time()
            if t_rx < t + 1e-3:
                to_controller += sum(d.receiver == "controller" for d in link.advance(t_rx))
                link.send("controller", t_rx, _msg(LAYOUT.force_id, ftx.pack(0.1 * k, 0)))
        to_controller += sum(d.receiver == "controller" for d in link.advance(1.0))
    log.stop()
    log.stop()
    return written, link.channel, to_controller


@pytest.mark.parametrize("suffix", [".blf", ".asc"])
def test_logs_read_back_frame_for_frame(tmp_path: Path, suffix: str) -> None:
    written, ch, to_controller = _logged_run(tmp_path / f"can{suffix}")
    reader = can.BLFReader if suffix == ".blf" else can.ASCReader
    back = list(reader(str(tmp_path / f"can{suffix}")))
    assert len(back) == len(written) > 500
    for w, r in zip(written, back):  # simulation time, as written (ASC keeps microseconds, BLF nanoseconds)
        assert r.is_error_frame == w.is_error_frame
        if not w.is_error_frame:
            assert (r.arbitration_id, bytes(r.data), r.is_rx) == (w.arbitration_id, bytes(w.data), w.is_rx)
        assert r.timestamp == pytest.approx(w.timestamp, abs=0.6e-6)
    times = [w.timestamp for w in written]
    assert times == sorted(times)
    rx = [w for w in written if w.is_rx and not w.is_error_frame]
    tx = [w for w in written if not w.is_rx and not w.is_error_frame]
    assert {w.arbitration_id for w in rx} == {LAYOUT.encoder_id}  # controller-side view
    assert {w.arbitration_id for w in tx} == {LAYOUT.force_id}
    assert len(rx) == to_controller  # frames lost on the way to the controller are not in its log
    assert len(tx) + len(rx) + ch.frames_dropped >= ch.frames_sent - 1  # only abandoned/in-flight frames missing
    assert sum(w.is_error_frame for w in written) == ch.retransmissions


FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def _blf_frame(i: int) -> can.Message:
    if i % 4 == 1:  # a CAN FD frame: every length, bit rate switch and ESI each way
        n = FD_LENGTHS[i % len(FD_LENGTHS)]
        return can.Message(timestamp=1.5 + 1e-4 * i, arbitration_id=0x200 + i % 0x500, is_extended_id=False,
                           is_fd=True, bitrate_switch=bool(i % 3), error_state_indicator=i % 5 == 1,
                           data=bytes((i + k) & 0xFF for k in range(n)), is_rx=bool(i % 2),
                           channel=None if i % 5 else 2)
    return can.Message(timestamp=1.5 + 1e-4 * i, arbitration_id=(0x100 + i) if i % 3 else 0x1ABCDE0 + i,
                       is_extended_id=not i % 3, is_remote_frame=i % 7 == 0, dlc=i % 9,
                       data=None if i % 7 == 0 else bytes(range(i % 9)), is_rx=bool(i % 2),
                       channel=None if i % 5 else 2)


def test_blf_data_frames_are_python_cans_bytes(tmp_path: Path) -> None:
    """Data and remote frames (standard and extended IDs, Rx and Tx, short and empty payloads, a channel number)
    and CAN FD frames (every length, BRS and ESI set and clear) come out exactly as python-can's own BLF writer
    writes them, one frame at a time and in the channel's batches."""
    frames = [_blf_frame(i) for i in range(3000)]  # more than one compressed container
    assert sum(m.is_fd for m in frames) == 750
    ours, ref = tmp_path / "ours.blf", tmp_path / "ref.blf"
    with CanLogWriter(ours, origin=0.0) as log:
        for m in frames:
            log.write(m)
    batched = tmp_path / "batched.blf"
    with CanLogWriter(batched, origin=0.0) as log:
        for k in range(0, len(frames), 256):
            log.write_many([_blf_frame(i) for i in range(k, min(k + 256, len(frames)))])
    writer = can.BLFWriter(str(ref), channel=1, compression_level=1)
    writer.start_timestamp = 0.0  # as CanLogWriter starts a simulation-time log
    for m in frames:
        writer.on_message_received(m)
    writer.stop()
    assert ours.read_bytes() == ref.read_bytes()
    assert batched.read_bytes() == ref.read_bytes()


@pytest.mark.parametrize("suffix", [".blf", ".asc"])
def test_log_times_are_simulation_time_from_the_origin(tmp_path: Path, suffix: str) -> None:
    reader = can.BLFReader if suffix == ".blf" else can.ASCReader
    times = [0.5, 0.5012345, 1.25]
    with CanLogWriter(tmp_path / f"a{suffix}", origin=0.0) as log:
        for t in times:
            log.write(can.Message(timestamp=t, arbitration_id=0x100, data=bytes(7), is_extended_id=False))
    back = [m.timestamp for m in reader(str(tmp_path / f"a{suffix}"))]
    assert back == pytest.approx(times, abs=0.6e-6)
    # a real-time run: times relative to its origin (ASC) or absolute (BLF, origin kept to the millisecond)
    origin = 1_700_000_000.123
    with CanLogWriter(tmp_path / f"b{suffix}") as log:
        log.set_origin(origin)  # known once the run starts, before its first frame
        for t in times:
            log.write(can.Message(timestamp=origin + t, arbitration_id=0x100, data=bytes(7), is_extended_id=False))
    back = [m.timestamp for m in reader(str(tmp_path / f"b{suffix}"))]
    expect = [origin + t for t in times] if suffix == ".blf" else times
    assert back == pytest.approx(expect, abs=1e-6)
    with CanLogWriter(tmp_path / f"c{suffix}", origin=1.0) as log, pytest.raises(BusError, match="0.5.*origin 1.0"):
        log.write(can.Message(timestamp=0.5, arbitration_id=0x100, data=bytes(7), is_extended_id=False))
    with CanLogWriter(tmp_path / f"d{suffix}") as log, pytest.raises(BusError, match="after the first frame"):
        log.write(can.Message(timestamp=0.5, arbitration_id=0x100, data=bytes(7), is_extended_id=False))
        log.set_origin(0.25)
    with pytest.raises(BusError, match="origin must be a finite time >= 0 s, got -1.0"):
        CanLogWriter(tmp_path / f"e{suffix}", origin=-1.0)
    CanLogWriter(tmp_path / f"f{suffix}").stop()  # an empty log is still a valid file
    assert list(reader(str(tmp_path / f"f{suffix}"))) == []


def test_log_writer_refuses_unknown_suffix(tmp_path: Path) -> None:
    with pytest.raises(BusError, match=r"\.txt"):
        CanLogWriter(tmp_path / "can.txt")


def test_open_bus_errors(monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(BusError, match=r"unknown CAN interface 'canbus9000' \(known: .*socketcan.*virtual"):
        open_bus("canbus9000", "x")
    with pytest.raises(BusError, match="'pcan' channel 'PCAN_USBBUS1' at 500000 bit/s"):
        open_bus("pcan", "PCAN_USBBUS1", 500000)  # no PCAN driver on this machine

    def refuse(**kwargs):
        raise can.CanInitializationError(f"bitrate {kwargs['bitrate']} not supported\nby this device")

    monkeypatch.setattr(can, "Bus", refuse)
    with pytest.raises(BusError, match=r"'kvaser' channel '0' at 123 bit/s: bitrate 123 not supported by this"):
        open_bus("kvaser", "0", 123)


def test_open_bus_refuses_bitrates_above_classical_can_on_real_interfaces(monkeypatch: pytest.MonkeyPatch) -> None:
    opened = []
    monkeypatch.setattr(can, "Bus", lambda **kwargs: opened.append(kwargs))  # would open the adapter
    for interface in ("socketcan", "pcan", "kvaser", "slcan"):
        with pytest.raises(BusError, match=rf"'{interface}'.*2000000 bit/s.*1 Mbit/s"):
            open_bus(interface, "can0", 2_000_000)
    assert opened == []
    open_bus("socketcan", "can0", 1_000_000)  # the limit itself is fine
    open_bus("virtual", "ideal-rig", 100_000_000)  # the model's 'ideal rig': no wire, no limit
    assert [o["bitrate"] for o in opened] == [1_000_000, 100_000_000]


def test_channel_model_may_run_faster_than_classical_can() -> None:
    ch = Channel(ChannelConfig(bitrate=100_000_000, latency_s=0.0))
    ch.submit(0.0, _msg(0x100, bytes(7)), "plant")
    (d,) = _drain(ch)
    assert d.latency == pytest.approx((frame_bits(0x100, bytes(7)) - 3) / 100e6, rel=1e-12)


def test_open_bus_virtual() -> None:
    with open_bus("virtual", "bus-test-open", 500_000) as a, open_bus("virtual", "bus-test-open") as b:
        a.send(_msg(0x100, b"\x01"))
        assert bytes(b.recv(1.0).data) == b"\x01"


def test_data_frame_is_the_message_python_can_builds() -> None:
    from bus.channel import data_frame

    for can_id, data, t, rx in ((0x100, bytes(range(7)), 0.0125, False), (0x7FF, b"", 3.5, True),
                                (0x0, bytes(8), 0.0, False)):
        ours = data_frame(can_id, data, t, is_rx=rx)
        ref = can.Message(arbitration_id=can_id, data=data, is_extended_id=False, timestamp=t, is_rx=rx)
        for slot in can.Message.__slots__:
            if slot != "__weakref__":
                assert getattr(ours, slot) == getattr(ref, slot), slot
        assert ours.equals(ref) and isinstance(ours.data, bytearray)


def _reference_schedule(frames: list[tuple[float, int, bytes, str]], bitrate: int, latency: float,
                        nodes: tuple[str, ...]) -> dict[tuple[int, str], float]:
    """Delivery times of error-free traffic, the slow obvious way: at each idle instant scan every frame that has
    been submitted and pick the lowest (ID, submission order); FIFO receivers."""
    bit = 1.0 / bitrate
    waiting = list(range(len(frames)))
    free, last, out = 0.0, {n: -math.inf for n in nodes}, {}
    while waiting:
        start = max(free, min(frames[i][0] for i in waiting))
        seq = min((i for i in waiting if frames[i][0] <= start), key=lambda i: (frames[i][1], i))
        waiting.remove(seq)
        _, can_id, data, sender = frames[seq]
        free = start + frame_bits(can_id, data) * bit
        for n in nodes:
            if n != sender:
                last[n] = max(last[n], free - 3 * bit + latency)
                out[(seq, n)] = last[n]
    return out


@pytest.mark.parametrize("quiet", [False, True])
def test_schedule_matches_a_brute_force_reference_and_look_ahead_is_exact(quiet: bool) -> None:
    """Random traffic from three nodes, in bursts that queue: every delivery at the reference's time; the answer
    of next_event_time (a look-ahead, or with the caller's promise of no frame before its next submission) is
    the time of the next delivery, so a caller never wakes with nothing due (but at its own next submission)."""
    import random as _random

    rnd = _random.Random(4)
    nodes = ("a", "b", "c")
    t, frames = 0.0, []
    for i in range(600):  # the first two payload bytes number the frame
        t += rnd.choice((0.0, 0.0, 3e-5, 1.7e-4, 1e-3))
        data = i.to_bytes(2, "big") + bytes(rnd.randrange(256) for _ in range(rnd.randrange(7)))
        frames.append((t, rnd.choice((0x100, 0x110, 0x200, 0x050)), data, rnd.choice(nodes)))
    ref = _reference_schedule(frames, 500_000, 37e-6, nodes)
    ch = Channel(ChannelConfig(latency_s=37e-6, bitrate=500_000), nodes=nodes)
    got = {}
    for t, can_id, data, sender in frames + [(math.inf, 0, b"", "a")]:
        while (t_next := ch.next_event_time(t) if quiet else ch.next_event_time()) <= t and t_next < math.inf:
            due = ch.pop_due(t_next)
            if not due:  # only a promise's own end may come back as a bound
                assert quiet and t_next == t, f"woken at {t_next} with nothing due"
                break
            for d in due:
                got[(int.from_bytes(d.msg.data[:2], "big"), d.receiver)] = d.msg.timestamp
        if t < math.inf:
            ch.submit(t, _msg(can_id, data), sender)
    assert len(got) == len(ref) == 2 * len(frames)
    for key, t_ref in ref.items():
        assert got[key] == pytest.approx(t_ref, abs=1e-12), key
