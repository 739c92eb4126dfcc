"""CAN fault confinement (ISO 11898-1) in the channel model: error counters, error passive, bus-off and recovery,
error frames in the CAN log, the firmware through its own node's bus-off, and the overloaded-bus refusal.

Expected values are worked out by hand from the standard's rules (TEC +8 per transmit error, REC +1 per receive
error, -1 per clean frame, passive above 127, bus-off above 255, recovery after 128 x 11 recessive bits) and the
frame layout, not taken from the channel's output.
"""
from __future__ import annotations

import struct
import zlib
from pathlib import Path

import can
import pytest

from bus.canlog import CanLogWriter
from bus.channel import ACK_ERROR, BIT_ERROR, STUFF_ERROR, Channel, ChannelConfig, ErrorFrame, LockstepLink
from bus.timing import frame_bits, worst_case_bits

BIT = 1e-6  # 1 Mbit/s
DATA = bytes(7)
WIRE = frame_bits(0x100, DATA) - 3  # SOF through EOF


def _msg(can_id: int = 0x100, data: bytes = DATA) -> can.Message:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=False)


def _scripted(ch: Channel, script: list[tuple[int, ...]]) -> Channel:
    """Each submitted frame fails at the listed bits (1-based), one entry per frame, then goes through (the
    channel's bit error rate must be 1, so that it asks for every frame)."""
    ch._draw_errors = lambda rng, wire_bits, hit=False: script.pop(0)  # type: ignore[method-assign]
    return ch


def test_every_bit_in_error_takes_the_transmitter_through_error_passive_to_bus_off_and_back() -> None:
    ch = Channel(ChannelConfig(latency_s=0.0, bit_error_rate=1.0))
    ch.submit(0.0, _msg(), "plant")
    ch.pop_due(1e-3)
    # 16 error-active attempts of 1 + 17 bits; the 16th error makes TEC 128: error passive, so 16 more attempts
    # of 1 + 6 (recessive flag) + 6 (the active receiver's flag) + 8 + 3 bits, each followed by 8 bits of
    # suspend transmission; the 32nd error makes TEC 256: bus-off
    starts = [18 * i for i in range(16)] + [16 * 18 + 8 + 32 * i for i in range(16)]
    hist = ch.error_counter_history()["plant"]
    assert hist["tec"] == [0] + [8 * i for i in range(1, 33)]
    assert hist["t"][1:] == pytest.approx([(s + 1) * BIT for s in starts], abs=1e-12)
    assert hist["state"] == [0] * 16 + [1] * 16 + [2]
    assert ch.busy_time_s == pytest.approx((16 * 18 + 16 * 24) * BIT, abs=1e-12)
    assert ch.retransmissions == 31 and ch.frames_dropped == 1 and ch.frames_delivered == 0
    ch.submit(1e-3, _msg(), "plant")  # bus-off: refused
    t_off, t_rec = (starts[-1] + 1) * BIT, (starts[-1] + 24 + 11 * 127) * BIT  # 128 x 11 recessive bits, the
    states = ch.node_states(2.0e-3)  # first 11 of them the delimiter and IFS of the last error frame
    plant, ctrl = states["plant"], states["controller"]
    assert plant["state"] == "bus_off" and plant["frames_refused_bus_off"] == 1
    assert plant["frames_flushed_bus_off"] == 1 and plant["bus_off_count"] == 1 and plant["tec_max"] == 256
    assert plant["first_bus_off_s"] == pytest.approx(t_off, abs=1e-12)
    assert plant["time_error_passive_s"] == pytest.approx(t_off - (starts[15] + 1) * BIT, abs=1e-12)
    assert plant["time_bus_off_s"] == pytest.approx(2.0e-3 - t_off, abs=1e-12)
    assert ctrl == {**ctrl, "state": "error_active", "rec": 32, "rx_errors": 32, "tec": 0, "bus_off_count": 0}
    ch.submit(3e-3, _msg(), "plant")  # recovered by then: accepted (and fails again)
    ch.pop_due(3.05e-3)
    states = ch.node_states(3.05e-3)["plant"]
    assert states["frames_refused_bus_off"] == 1 and states["tx_errors"] == 32 + 3  # 50 bits: 3 attempts begun
    assert states["transitions"] == {"bus_off->error_active": 1, "error_active->error_passive": 1,
                                     "error_passive->bus_off": 1, "error_passive->error_active": 0}
    assert states["time_bus_off_s"] == pytest.approx(t_rec - t_off, abs=1e-12)


def test_counters_count_down_with_clean_frames() -> None:
    ch = _scripted(Channel(ChannelConfig(latency_s=0.0, bit_error_rate=1.0)), [(5,), ()])
    ch.submit(0.0, _msg(), "plant")
    (d,) = ch.pop_due(1e-3)
    assert d.msg.timestamp == pytest.approx((5 + 17 + WIRE) * BIT, abs=1e-12)  # the error frame, then the frame
    hist = ch.error_counter_history()
    assert hist["plant"]["tec"] == [0, 8, 7] and hist["controller"]["rec"] == [0, 1, 0]
    ch.submit(1e-3, _msg(), "controller")  # a clean frame of the other node: the plant's REC is 0 already
    ch.pop_due(2e-3)
    assert ch.error_counter_history()["plant"]["tec"] == [0, 8, 7]


def test_a_receive_error_counter_above_127_makes_the_receiver_error_passive_until_a_clean_frame() -> None:
    ch = _scripted(Channel(ChannelConfig(latency_s=0.0, bit_error_rate=1.0)),
                   [tuple([3] * 32) for _ in range(4)] + [()])
    for i in range(5):  # 5 ms apart: the plant recovers from each bus-off (2.2 ms) before the next frame
        ch.submit(5e-3 * i, _msg(), "plant")
        ch.pop_due(5e-3 * i + 4e-3)
    ctrl = ch.node_states(0.03)["controller"]
    assert ctrl["rec_max"] == 128 and ctrl["rec"] == 119  # 4 x 32 receive errors; a clean frame sets 119
    assert ctrl["transitions"] == {"error_active->error_passive": 1, "error_passive->error_active": 1,
                                   "error_passive->bus_off": 0, "bus_off->error_active": 0}
    assert ch.node_states(0.03)["plant"]["bus_off_count"] == 4 and ch.frames_delivered == 1


def test_a_node_alone_on_the_bus_stays_error_passive_on_ack_errors() -> None:
    ch = Channel(ChannelConfig(latency_s=0.0), nodes=("a", "b"))
    ch._node["b"].state = 2  # b is off the bus (bus-off): nobody acknowledges a's frames
    ch._n_off = 1
    ch._node["b"].off_runs = -10 ** 9  # and stays off
    ch.submit(0.0, _msg(), "a")
    ch.pop_due(0.01)
    a = ch.node_states(0.01)["a"]
    ack = WIRE - 8  # the ACK slot, counted from SOF = 1
    # 16 ACK errors while error active (+8 each), then none counts: an error-passive transmitter's ACK error
    # with no dominant bit in its passive flag leaves the TEC as it is
    assert a["tec"] == a["tec_max"] == 128 and a["state"] == "error_passive" and a["bus_off_count"] == 0
    active_bits, passive_bits = 16 * (ack + 17), ack + 17 + 8
    assert a["tx_errors"] == 16 + (10_000 - active_bits) // passive_bits + 1
    assert ch.frames_delivered == 0


def test_a_bus_off_node_receives_nothing() -> None:
    ch = _scripted(Channel(ChannelConfig(latency_s=0.0, bit_error_rate=1.0), nodes=("a", "b", "c")),
                   [tuple([2] * 32), ()])
    ch.submit(0.0, _msg(), "a")
    ch.pop_due(1e-3)
    ch.submit(1e-3, _msg(0x200), "b")
    got = ch.pop_due(1.5e-3)
    assert [d.receiver for d in got] == ["c"]
    states = ch.node_states(1.5e-3)
    assert states["a"]["state"] == "bus_off" and states["a"]["rec"] == 0
    assert states["c"]["rec"] == 31 and states["b"]["rec"] == 32  # c's clean reception counted down


def _blf_error_objects(path: Path) -> list[tuple]:
    """Every CAN_ERROR_EXT object of a BLF file, parsed from Vector's layout (file header, zlib containers,
    objects with a 32-byte header), independently of the writer."""
    raw = path.read_bytes()
    header_size = struct.unpack_from("<4sL", raw)[1]
    pos, out = header_size, []
    while pos + 16 <= len(raw):
        sig, hsize, _, size, kind = struct.unpack_from("<4sHHLL", raw, pos)
        assert sig == b"LOBJ"
        if kind == 10:  # LOG_CONTAINER: method, uncompressed size, then the zlib stream
            inner = zlib.decompress(raw[pos + hsize + 16:pos + size])
            ip = 0
            while ip + 16 <= len(inner):
                _, ih, _, isize, ikind = struct.unpack_from("<4sHHLL", inner, ip)
                if ikind == 73:
                    ts = struct.unpack_from("<LHHQ", inner, ip + 16)[3]
                    body = struct.unpack_from("<HHLBBBBLLHH8s", inner, ip + ih)
                    out.append((ts * 1e-9,) + body)
                ip += isize + isize % 4
        pos += size + size % 4
    return out


def test_error_frames_in_the_blf_log_say_what_went_wrong(tmp_path: Path) -> None:
    path = tmp_path / "can.blf"
    log = CanLogWriter(path)
    with LockstepLink(ChannelConfig(latency_s=0.0, bit_error_rate=1.0), log=log) as link:
        link.send("plant", 0.0, _msg())  # the controller receives: 32 errors, then the plant is bus-off
        link.advance(5e-3)
        link.send("controller", 5e-3, _msg(0x110, bytes(4)))  # the controller's own: 32 bit errors
        link.advance(10e-3)
    log.stop()
    objs = _blf_error_objects(path)
    assert len(objs) == 64
    rx, tx = objs[:32], objs[32:]
    starts = [18 * i for i in range(16)] + [16 * 18 + 8 + 32 * i for i in range(16)]
    for i, (t, channel, _, flags, ecc, position, dlc, _, length_ns, can_id, ext, _, data) in enumerate(rx):
        # the plant's error flag from bit 2 on breaks the stuffing rule at its 6th bit: bit 7, position 6
        assert (can_id, dlc & 0xF, data[:7], channel) == (0x100, 7, DATA, 1)
        assert flags == 0xE and ecc == (2 << 6) | 2 and position == 6  # RX, stuff error
        assert ext == 0x20 | 2 << 6 | 2 << 12
        assert length_ns == (18000 if i < 16 else 24000)
        assert t == pytest.approx((starts[i] + 7) * BIT, abs=1.5e-9)
    t0 = 5e-3 / BIT
    for i, (t, _, _, flags, ecc, position, dlc, _, length_ns, can_id, ext, _, _) in enumerate(tx):
        assert (can_id, dlc & 0xF, flags, position) == (0x110, 4, 0xE, 0)
        assert ecc == 3 << 6 and ext == 3 << 12  # TX, bit error
        assert t == pytest.approx((t0 + starts[i] + 1) * BIT, abs=1.5e-9)
    back = [m for m in can.BLFReader(str(path)) if m.is_error_frame]  # python-can reads them as error frames
    assert [m.arbitration_id for m in back] == [0x100] * 32 + [0x110] * 32


def test_error_frame_messages_carry_the_error() -> None:
    ch = Channel(ChannelConfig(latency_s=0.0), nodes=("a", "controller"))
    ch._node["a"].state, ch._n_off, ch._node["a"].off_runs = 2, 1, -10 ** 9  # a is off the bus for good
    written: list[can.Message] = []
    ch.attach_log(type("Log", (), {"node": "controller", "on_message_received": staticmethod(written.append)})())
    ch.submit(0.0, _msg(0x110, bytes(4)), "controller")
    ch.pop_due(1e-3)
    ch.flush_log()
    assert written and all(isinstance(m, ErrorFrame) and m.is_error_frame and not m.is_rx for m in written)
    assert {m.error_code for m in written} == {ACK_ERROR} and written[0].error_name == "ack"
    assert {m.error_position for m in written} == {frame_bits(0x110, bytes(4)) - 3 - 8 - 1}
    assert BIT_ERROR != STUFF_ERROR != ACK_ERROR


def test_firmware_survives_its_own_node_going_bus_off(fmu_path: Path) -> None:
    from hil.rig.master import run_scenario
    from hil.rig.scenario import load_scenario

    sc = load_scenario(None, ["run.progress=false", "run.duration_s=1.0", "bus.bit_error_rate=1e-2"])
    result = run_scenario(sc, None, record=False, fmu_path=fmu_path)
    m = result.metrics
    ctrl = m["can_nodes"]["controller"]
    assert ctrl["bus_off_count"] >= 1 and not m["interrupted"]
    assert m["firmware"]["timeouts"] >= 1 and m["watchdog_trips"] >= 1  # SAFE, and the plant's watchdog
    for node in m["can_nodes"].values():
        total = node["time_error_active_s"] + node["time_error_passive_s"] + node["time_bus_off_s"]
        assert total == pytest.approx(m["sim_time_s"], abs=1e-9)


def test_an_overloaded_bus_is_refused_with_its_load(fmu_path: Path) -> None:
    from hil.errors import ConfigError
    from hil.rig.master import run_scenario
    from hil.rig.scenario import load_scenario

    # worst-case frames: EncoderAngle (7 bytes) and ForceCommand (4) every ms, ControllerStatus (6) every 100 ms
    need = (worst_case_bits(7) * 1000 + worst_case_bits(4) * 1000 + worst_case_bits(6) * 10) / 10_000
    sc = load_scenario(None, ["run.progress=false", "run.duration_s=0.05", "bus.bitrate=10000"])
    with pytest.raises(ConfigError, match=rf"'bus.bitrate' \(10000\) overloads the bus.* {need:.1%}"):
        run_scenario(sc, None, record=False, fmu_path=fmu_path)
    ok = run_scenario(sc.with_overrides({"bus.allow_overload": True}), None, record=False, fmu_path=fmu_path)
    assert ok.metrics["bus_load"] > 0.99


def _blf_objects(path):
    """(type, body) of every object of a BLF file, read without python-can (containers decompressed with zlib)."""
    import struct
    import zlib

    def walk(data, offset):
        while True:
            i = data.find(b"LOBJ", offset)
            if i < 0 or i + 16 > len(data):
                return
            header_size, _, size, kind = struct.unpack_from("<HHLL", data, i + 4)
            yield kind, data[i:i + size], header_size
            offset = i + size + (size % 4)

    raw = path.read_bytes()
    out = []
    for kind, obj, header_size in walk(raw, struct.unpack_from("<L", raw, 4)[0]):
        if kind == 10:  # LOG_CONTAINER: compression method, reserved, uncompressed size, reserved, data
            inner = zlib.decompress(obj[header_size + 16:]) if struct.unpack_from("<H", obj, header_size)[0] else \
                obj[header_size + 16:]
            out += [(k, o[h:]) for k, o, h in walk(inner, 0)]
    return out


@pytest.mark.parametrize("fmt", ["asc", "blf"])
def test_the_can_log_carries_the_node_s_state_changes(tmp_path, fmu_path, fmt):
    """At a bit error rate that takes the controller's node error passive and bus-off, every state change of the
    log's node is in its CAN log with the counters (ASC: a comment line; BLF: CAN_DRIVER_ERROR, type 31)."""
    import json
    import struct

    import can

    from hil.rig.master import run_scenario
    from hil.rig.scenario import load_scenario

    sc = load_scenario("hard", ["run.duration_s=1", "bus.bit_error_rate=0.01", f"bus.log_format={fmt}",
                                "record.rerun=false", "run.progress=false"])
    run_scenario(sc, tmp_path, fmu_path=fmu_path)
    node = json.loads((tmp_path / "metrics.json").read_text())["can_nodes"]["controller"]
    changes = sum(node["transitions"].values())
    assert changes >= 3 and node["bus_off_count"] >= 1
    if fmt == "asc":
        lines = [ln for ln in (tmp_path / "can.asc").read_text().splitlines() if "CAN node controller:" in ln]
        assert len(lines) == changes and "error_passive (TEC 1" in lines[0]
        assert sum("bus_off" in ln for ln in lines) == node["bus_off_count"]
    else:
        drv = [struct.unpack_from("<HBBL", body) for kind, body in _blf_objects(tmp_path / "can.blf")
               if kind == 31]  # the body after the object header
        assert len(drv) == changes
        assert [code for *_, code in drv].count(2) == node["bus_off_count"]  # 2: bus-off
        assert all(tec > 127 for _, tec, _, code in drv if code == 1)  # error passive: TEC (or REC) > 127
        frames = sum(1 for _ in can.BLFReader(str(tmp_path / "can.blf")))  # python-can still reads the log
        assert frames > 0


@pytest.mark.parametrize("suffix", [".blf", ".asc"])
def test_a_batch_write_gives_the_file_of_one_write_per_message(tmp_path: Path, suffix: str) -> None:
    """CanLogWriter.write_many (the channel model's batches) against write() for each message: data frames both
    ways, error frames with their detail, state changes, in random batches; the files are byte-identical (but
    ASC's wall-clock date line)."""
    import random

    from bus.channel import BusStateChange, _error_frame, data_frame

    rng = random.Random(23)
    msgs: list[can.Message] = []
    t = 0.0
    for _ in range(5000):
        t += rng.choice([0.0, 1e-6, 3.7e-5, 1e-3])
        kind = rng.random()
        frame = data_frame(rng.randrange(0x800), bytes(rng.randrange(256) for _ in range(rng.randrange(9))), t,
                           is_rx=rng.random() < 0.5)
        if kind < 0.05:
            msgs.append(_error_frame(t, frame, code=rng.choice([BIT_ERROR, STUFF_ERROR, ACK_ERROR]),
                                     position=rng.randrange(120), sender="plant", is_rx=frame.is_rx,
                                     attempt_bits=rng.randrange(20, 140), bitrate=500_000))
        elif kind < 0.07:
            msgs.append(BusStateChange(t, "controller", rng.choice(["error_active", "error_passive", "bus_off"]),
                                       rng.randrange(300), rng.randrange(300)))
        else:
            msgs.append(frame)
    one, many = CanLogWriter(tmp_path / f"one{suffix}"), CanLogWriter(tmp_path / f"many{suffix}")
    for m in msgs:
        one.write(m)
    i = 0
    while i < len(msgs):
        n = rng.choice([1, 2, 17, 300, 2048])
        many.write_many(msgs[i:i + n])
        i += n
    one.stop()
    many.stop()
    assert (one.frames, one.state_changes) == (many.frames, many.state_changes)
    a, b = one.path.read_bytes(), many.path.read_bytes()
    if suffix == ".asc":
        a, b = a.split(b"\n", 1)[1], b.split(b"\n", 1)[1]
    assert a == b and len(a) > 50_000
    with pytest.raises(Exception, match="already closed"):
        many.write_many(msgs[:1])
