"""A restbus on a CAN FD bus: the DBC's FD messages go out as FD frames, its classical ones as classical frames,
each timed at its own format (against bus.timing's bit-level lengths), and the measured latencies of the rig's
FD frames stay within the analysis's bounds with the FD frames' two bit rates."""
from __future__ import annotations

import can
import pytest

from bus.channel import Channel, ChannelConfig
from bus.errors import ConfigError
from bus.restbus import RestbusChannel, load_plan, resolve_dbc
from bus.timing import fd_frame_time_s, frame_bits
from conftest import drain_channel
from hil.rig.master import run_scenario
from hil.rig.scenario import load_scenario
from hil.rig.wiring import bus_analysis

FORD = resolve_dbc("ford_lincoln_base_pt")
BITRATE, DATA_BITRATE = 500_000, 2_000_000


def _frame(can_id: int, data: bytes, fd: bool = False) -> can.Message:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=False, is_fd=fd)


def test_on_an_fd_bus_classical_ids_stay_classical_and_the_rest_are_fd_each_timed_at_its_format():
    ch = Channel(ChannelConfig(bitrate=BITRATE, fd=True, data_bitrate=DATA_BITRATE, latency_s=0.0, jitter_s=0.0))
    ch._classic_ids = frozenset({0x300})
    classic, fd = bytes([0x55, 0, 0xFF, 3, 4, 5, 6, 7]), bytes(range(12))
    ch.submit(0.0, _frame(0x300, classic), "plant")
    ch.submit(0.01, _frame(0x100, fd), "plant")
    got = {d.msg.arbitration_id: d for d in drain_channel(ch) if d.receiver == "controller"}
    # delivered at the end of EOF (the inter-frame space not yet passed), a frame alone on the bus
    assert got[0x300].msg.is_fd is False
    assert got[0x300].msg.timestamp == pytest.approx(frame_bits(0x300, classic, ifs=False) / BITRATE, abs=1e-12)
    assert got[0x100].msg.is_fd is True and got[0x100].msg.bitrate_switch is True
    assert got[0x100].msg.timestamp - 0.01 == pytest.approx(
        fd_frame_time_s(0x100, fd, BITRATE, DATA_BITRATE, ifs=False), abs=1e-12)


def test_the_dbcs_fd_messages_are_refused_on_a_classical_bus_and_sent_as_fd_on_an_fd_one():
    with pytest.raises(ConfigError, match="is a CAN FD frame of 8 bytes and this rig's bus is classical CAN "
                                          r"\(set bus.fd = true\)"):
        load_plan(FORD, exclude=["TorqueDataEngFlags"])
    plan = load_plan(FORD, exclude=["TorqueDataEngFlags"], fd_bus=True)
    assert len(plan.messages) == 149 and all(m.fd for m in plan.messages if not m.extended)
    as_classic = load_plan(FORD, exclude=["TorqueDataEngFlags"], fd_bus=True, fd_as_classic=True)
    assert not any(m.fd for m in as_classic.messages)
    assert as_classic.classic_ids == {m.frame_id for m in as_classic.messages if not m.extended}
    # FD frames need less of the bus at a faster data phase
    assert plan.offered_load(BITRATE, DATA_BITRATE) < as_classic.offered_load(BITRATE)


@pytest.mark.parametrize("fd_as_classic", [False, True])
def test_a_restbus_run_on_an_fd_bus_logs_each_format_and_meets_the_fd_bounds(fmu_path, tmp_path, fd_as_classic):
    sets = ["run.progress=false", "run.duration_s=1", "bus.fd=true", f"bus.bitrate={BITRATE}",
            f"bus.data_bitrate={DATA_BITRATE}", f"restbus.fd_as_classic={str(fd_as_classic).lower()}"]
    sc = load_scenario("restbus_ford", sets)
    r = run_scenario(sc, tmp_path / "run", fmu_path=fmu_path)
    plan = load_plan(FORD, exclude=["TorqueDataEngFlags"], fd_bus=True, fd_as_classic=fd_as_classic)
    restbus_ids = {m.frame_id for m in plan.messages}
    with can.BLFReader(str(tmp_path / "run" / "can.blf")) as reader:
        frames = [f for f in reader if not f.is_error_frame]
    rig = [f for f in frames if f.arbitration_id in (0x100, 0x110, 0x200)]
    rest = [f for f in frames if f.arbitration_id in restbus_ids and f.arbitration_id not in (0x100, 0x110, 0x200)]
    assert rig and rest and all(f.is_fd for f in rig)
    assert all(f.is_fd is (not fd_as_classic) for f in rest if not f.is_extended_id)
    bounds = bus_analysis(sc)
    for name, lat in r.metrics["latency_by_message"].items():
        # the channel delivers at the end of EOF: the bound less the inter-frame space (3 nominal bits)
        assert lat["max_s"] <= bounds[name].wcrt_s - 3 / BITRATE + 1e-12, name
    assert r.metrics["restbus"]["frames_sent"] > 0 and r.metrics["stabilized"] is not None


def test_a_restbus_channel_marks_its_plans_classical_ids():
    plan = load_plan(FORD, exclude=["TorqueDataEngFlags"], fd_bus=True, fd_as_classic=True)
    ch = RestbusChannel(ChannelConfig(bitrate=BITRATE, fd=True, data_bitrate=DATA_BITRATE), plan)
    assert ch._classic_ids == plan.classic_ids and 0x100 not in ch._classic_ids


@pytest.mark.slow  # the restbus process started twice (about 2 s each)
def test_the_restbus_process_sends_fd_messages_as_fd_frames_on_a_real_bus():
    """On an FD udp_multicast bus the restbus process sends the DBC's FD messages as FD frames with bit rate
    switch, and its classical ones (fd_as_classic) as classical frames, each with its DBC length."""
    import time

    from bus.canbus import UDP_MULTICAST_GROUP
    from bus.restbus import RestbusSender
    from test_two_processes import _free_port, _multicast_works

    port = _free_port()
    if not _multicast_works(port):
        pytest.skip("no IP multicast on this machine's loopback")
    args = ("udp_multicast", UDP_MULTICAST_GROUP, None, {"port": port, "fd": True})
    for fd_as_classic in (False, True):
        plan = load_plan(FORD, nodes=["ABS_ESC"], exclude=["TorqueDataEngFlags"], fd_bus=True,
                         fd_as_classic=fd_as_classic)
        by_id = {m.frame_id: m for m in plan.messages}
        with can.Bus(interface="udp_multicast", channel=UDP_MULTICAST_GROUP, port=port, fd=True) as listener:
            sender = RestbusSender(plan, args, t_end=1.0)
            sender.start(time.time())
            got: list[can.Message] = []
            deadline = time.time() + 3.0
            while time.time() < deadline and len(got) < 200:
                msg = listener.recv(0.2)
                if msg is not None:
                    got.append(msg)
            sender.stop()
        assert len(got) >= 100
        for msg in got:
            m = by_id[msg.arbitration_id]
            assert msg.is_fd is m.fd and len(msg.data) == m.dlc
            assert msg.bitrate_switch is m.fd
        assert any(m.fd for m in plan.messages) is not fd_as_classic
