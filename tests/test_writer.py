"""Real time off the loop: the CAN log's writer process (hil.realtime.writer) writes the file writing in-process
writes, its loop side never blocks and counts what a full pipe refused, its errors are raised at the end naming
the file, its log is finished even when the loop's process is killed; the CPUs' wake-up latency request
(hil.realtime.rt) holds for the real-time section only."""
from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from bus.canlog import CanLogWriter
from bus.channel import BIT_ERROR, BusStateChange, _error_frame, data_frame
from hil.errors import OutputError
from hil.realtime import rt
from hil.realtime.writer import LogWriterProcess


def _traffic(origin: float) -> list[can.Message]:
    """Every kind of message the rig logs: data frames both ways, a remote frame, an extended ID, a frame on a
    channel, an error frame with its detail and a fault-confinement state change, at Unix times."""
    msgs: list[can.Message] = []
    for k in range(200):
        t = origin + 1e-3 * k
        msgs.append(data_frame(0x100, bytes([k & 0xFF, 0x12, 0x34, k >> 8]), t, is_rx=True))
        msgs.append(data_frame(0x200, bytes(range(8)), t + 2e-4))
    msgs.append(can.Message(timestamp=origin + 0.3, arbitration_id=0x18FF50E5, is_extended_id=True, data=b"\x01\x02"))
    msgs.append(can.Message(timestamp=origin + 0.31, arbitration_id=0x123, is_remote_frame=True, dlc=4))
    msgs.append(can.Message(timestamp=origin + 0.32, arbitration_id=0x124, data=b"\xff", channel=1))
    msgs.append(_error_frame(origin + 0.33, msgs[0], code=BIT_ERROR, position=17, sender="plant", is_rx=True,
                             attempt_bits=40, bitrate=500_000))
    msgs.append(BusStateChange(origin + 0.34, "controller", "error_passive", 128, 3))
    return msgs


@pytest.mark.parametrize("suffix", [".blf", ".asc", ".mf4"])
def test_the_process_writes_the_file_writing_in_process_writes(tmp_path: Path, suffix: str) -> None:
    origin = 1.7e9 + 0.25
    direct = CanLogWriter(tmp_path / f"direct{suffix}", origin=origin)
    for m in _traffic(origin):
        direct.write(m)
    direct.stop()
    w = LogWriterProcess(tmp_path / f"proc{suffix}")
    w.start(origin, shift=False)
    for m in _traffic(origin):
        w.on_message_received(m)
    w.stop()
    assert w.overflows == 0 and w.written == len(_traffic(origin))
    a, b = (tmp_path / f"proc{suffix}").read_bytes(), (tmp_path / f"direct{suffix}").read_bytes()
    if suffix == ".blf":
        assert a == b
    elif suffix == ".asc":  # its first line is the file's creation time
        assert a.split(b"\n", 1)[1] == b.split(b"\n", 1)[1]
    # MF4 headers carry the file's creation time: compared by content below
    got = list(can.LogReader(str(tmp_path / f"proc{suffix}")))
    want = list(can.LogReader(str(tmp_path / f"direct{suffix}")))
    assert len(got) == len(want) > 400
    for a, b in zip(got, want):
        assert (a.timestamp, a.arbitration_id, a.is_extended_id, a.is_remote_frame, a.is_error_frame, a.dlc,
                bytes(a.data), a.is_rx) == (b.timestamp, b.arbitration_id, b.is_extended_id, b.is_remote_frame,
                                            b.is_error_frame, b.dlc, bytes(b.data), b.is_rx)


def test_batches_give_the_file_single_messages_give(tmp_path: Path) -> None:
    """write_many (the channel model's batches) packs whole records into pipe writes: the same file."""
    origin = 1.7e9
    msgs = _traffic(origin)
    one = LogWriterProcess(tmp_path / "one.blf")
    many = LogWriterProcess(tmp_path / "many.blf")
    for w in (one, many):
        w.start(origin, shift=False)
    for m in msgs:
        one.on_message_received(m)
    for k in range(0, len(msgs), 300):  # batches of 300 records span several pipe writes
        many.write_many(msgs[k:k + 300])
    one.stop()
    many.stop()
    assert many.overflows == 0 and many.written == len(msgs)
    assert (tmp_path / "one.blf").read_bytes() == (tmp_path / "many.blf").read_bytes()


def test_shifted_simulation_time_gives_the_same_log_as_unix_time(tmp_path: Path) -> None:
    """The channel model stamps simulation time; shifted by the origin, the log is the one of Unix times."""
    origin = 1.7e9 + 0.5
    unix = LogWriterProcess(tmp_path / "unix.blf")
    unix.start(origin, shift=False)
    sim = LogWriterProcess(tmp_path / "sim.blf")
    sim.start(origin, shift=True)
    for m in _traffic(origin):
        unix.on_message_received(m)
    for m in _traffic(0.0):
        sim.on_message_received(m)
    unix.stop()
    sim.stop()
    a = [(m.timestamp, m.arbitration_id) for m in can.BLFReader(str(tmp_path / "unix.blf"))]
    b = [(m.timestamp, m.arbitration_id) for m in can.BLFReader(str(tmp_path / "sim.blf"))]
    assert len(a) == len(b) > 400
    assert all(abs(x[0] - y[0]) < 1e-6 and x[1] == y[1] for x, y in zip(a, b))  # float sums of t and origin: 1 us


def test_a_stalled_writer_never_blocks_the_loop_and_every_frame_is_written_or_counted(tmp_path: Path) -> None:
    w = LogWriterProcess(tmp_path / "log.blf", pipe_bytes=4096)  # the smallest pipe: one page
    w.start(0.0, shift=False)
    os.kill(w.setup["pid"], signal.SIGSTOP)  # the child cannot read: the pipe fills up
    try:
        t0 = time.perf_counter()
        for k in range(0, 2000, 2):  # single messages and batches alike
            w.on_message_received(data_frame(0x100, k.to_bytes(2, "little"), 1e-3 * k))
            w.write_many([data_frame(0x100, (k + 1).to_bytes(2, "little"), 1e-3 * (k + 1))])
        elapsed = time.perf_counter() - t0
    finally:
        os.kill(w.setup["pid"], signal.SIGCONT)
    w.stop()
    assert elapsed < 1.0  # a blocking write would wait for ever: the child is stopped
    assert w.overflows > 1000 and w.written + w.overflows == 2000
    got = [int.from_bytes(m.data, "little") for m in can.BLFReader(str(tmp_path / "log.blf"))]
    assert got == list(range(w.written))  # the first frames, whole and in order; the rest counted


def test_a_full_disk_is_raised_at_the_end_naming_the_file(tmp_path: Path) -> None:
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full on this system")
    log = tmp_path / "can.blf"
    log.symlink_to("/dev/full")  # every write to it fails with ENOSPC
    w = LogWriterProcess(log)
    w.start(0.0, shift=False)
    for k in range(20000):  # past python-can's container size: the writer flushes, and fails
        w.on_message_received(data_frame(0x100, bytes(8), 1e-3 * k))
    with pytest.raises(OutputError, match=rf"cannot write {log}: No space left on device"):
        w.stop()
    w.stop()  # idempotent


def test_a_file_that_cannot_be_created_is_refused_before_the_run(tmp_path: Path) -> None:
    with pytest.raises(OutputError, match=r"cannot create .*missing/can.blf: No such file or directory"):
        LogWriterProcess(tmp_path / "missing" / "can.blf")


_KILLED_PARENT = """
import os, signal, sys
from bus.channel import data_frame
from hil.realtime.writer import LogWriterProcess
w = LogWriterProcess(sys.argv[1])
w.start(0.0, shift=False)
for k in range(3000):
    w.on_message_received(data_frame(0x100, k.to_bytes(2, "little"), 1e-3 * k))
print(w.setup["pid"], flush=True)
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_the_log_is_finished_when_the_loops_process_is_killed(tmp_path: Path) -> None:
    log = tmp_path / "can.blf"
    proc = subprocess.run([sys.executable, "-c", _KILLED_PARENT, str(log)], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == -signal.SIGKILL
    deadline = time.time() + 30
    frames: list[int] = []
    while time.time() < deadline:  # the child sees the end of the pipe and closes the file
        try:
            with can.BLFReader(str(log)) as reader:
                if reader.object_count == 3000:
                    frames = [int.from_bytes(m.data, "little") for m in reader]
                    break
        except Exception:  # the header is written last: not yet
            pass
        time.sleep(0.1)
    assert frames == list(range(3000))


def test_ctrl_c_in_the_terminal_does_not_reach_the_writer(tmp_path: Path) -> None:
    """SIGINT to the loop's process group (Ctrl-C) leaves the child writing: it has its own session."""
    w = LogWriterProcess(tmp_path / "can.blf")
    w.start(0.0, shift=False)
    pid = w.setup["pid"]
    assert os.getsid(pid) == pid != os.getsid(0)
    os.kill(pid, signal.SIGINT)  # and ignores it even when sent to it
    os.kill(pid, signal.SIGTERM)
    for k in range(10):
        w.on_message_received(data_frame(0x100, bytes([k]), 1e-3 * k))
    w.stop()
    assert [m.data[0] for m in can.BLFReader(str(tmp_path / "can.blf"))] == list(range(10))


def _qos_value() -> int:
    fd = os.open(rt.CPU_LATENCY_QOS, os.O_RDONLY)
    try:
        return struct.unpack("=i", os.read(fd, 4))[0]
    finally:
        os.close(fd)


def test_the_loop_asks_for_polling_idle_cpus_and_gives_the_request_back() -> None:
    """The kernel's aggregate CPU wake-up latency (PM QoS) is 0 while a real-time section holds it and back to
    what it was after; a refused request is reported, not raised."""
    if not os.access(rt.CPU_LATENCY_QOS, os.W_OK):
        pytest.skip(f"{rt.CPU_LATENCY_QOS} is not writable here")
    before = _qos_value()
    with rt.realtime_section(None, 0, 0) as report:
        assert report["idle_latency_us"] == 0 and _qos_value() == 0
    assert _qos_value() == before
    with rt.realtime_section(None, 0, -1) as report:
        assert "idle_latency_us" not in report and _qos_value() == before


def test_a_refused_latency_request_is_reported(tmp_path: Path) -> None:
    with rt.idle_latency(0, str(tmp_path / "no-such-device")) as report:
        assert "idle_latency_us" not in report
        assert "refused" in report["idle_latency_refused"] and "No such file" in report["idle_latency_refused"]
    assert rt.refusals(report) == [report["idle_latency_refused"]]


def test_steal_time_is_read_per_cpu_from_proc_stat(tmp_path: Path) -> None:
    stat = tmp_path / "stat"
    stat.write_text("cpu  10 0 5 100 0 0 1 250 0 0\ncpu0 5 0 2 50 0 0 0 50 0 0\ncpu1 5 0 3 50 0 0 1 200 0 0\n"
                    "intr 1 2 3\n")
    hz = os.sysconf("SC_CLK_TCK")
    assert rt.cpu_steal_s(None, str(stat)) == 250 / hz and rt.cpu_steal_s(1, str(stat)) == 200 / hz
    assert rt.cpu_steal_s(7, str(stat)) is None and rt.cpu_steal_s(0, str(tmp_path / "none")) is None
    with rt.realtime_section(None, 0, -1) as report:
        pass
    if os.path.exists("/proc/stat"):  # the loop's report: the steal time over the section, never negative
        assert report["cpu_steal_s"] >= 0.0


def test_the_writer_logs_other_senders_from_its_own_bus_in_time_order(tmp_path: Path) -> None:
    """With ``listen`` (a restbus on udp_multicast) the writer process opens the bus itself and logs the IDs it
    was given, received, beside the loop's frames from the pipe, all in time order; other IDs and frames from
    before the log's origin are not logged."""
    from test_two_processes import _free_port, _multicast_works

    from bus.canbus import UDP_MULTICAST_GROUP

    port = _free_port()
    if not _multicast_works(port):
        pytest.skip("no IP multicast on this machine's loopback")
    listen = {"interface": "udp_multicast", "channel": UDP_MULTICAST_GROUP, "bitrate": None,
              "options": {"port": port}, "filters": [{"can_id": 0x80, "can_mask": 0x7FF, "extended": False},
                                                     {"can_id": 0x18FF50E5, "can_mask": 0x1FFFFFFF,
                                                      "extended": True}]}
    w = LogWriterProcess(tmp_path / "can.blf", listen=listen)
    assert w.setup["logs_from_its_own_bus"] == {"interface": "udp_multicast", "ids": 2}
    with can.Bus(interface="udp_multicast", channel=UDP_MULTICAST_GROUP, port=port) as vehicle:
        vehicle.send(can.Message(timestamp=time.time(), arbitration_id=0x80, data=b"\x00", is_extended_id=False))
        time.sleep(0.1)  # received before the origin: not in the log
        origin = time.time()
        w.start(origin, shift=False)
        for k in range(100):
            now = time.time()
            w.on_message_received(data_frame(0x100, bytes([k]), now, is_rx=True))  # the loop's own frames
            vehicle.send(can.Message(timestamp=now, arbitration_id=0x80, data=bytes([k]), is_extended_id=False))
            vehicle.send(can.Message(timestamp=now, arbitration_id=0x18FF50E5, data=bytes([k]), is_extended_id=True))
            vehicle.send(can.Message(timestamp=now, arbitration_id=0x90, data=bytes([k]), is_extended_id=False))
            time.sleep(2e-3)
        time.sleep(0.1)
    w.stop()
    got = list(can.BLFReader(str(tmp_path / "can.blf")))
    by_id: dict[int, list[int]] = {}
    for m in got:
        by_id.setdefault(m.arbitration_id, []).append(m.data[0])
    assert sorted(by_id) == [0x80, 0x100, 0x18FF50E5]  # 0x90 not asked for
    assert by_id[0x80] == by_id[0x100] == by_id[0x18FF50E5] == list(range(100))  # from the origin on, each once
    times = [m.timestamp for m in got]
    assert times == sorted(times) and times[0] >= origin - 1e-3
    assert all(m.is_rx for m in got) and w.written == 300
