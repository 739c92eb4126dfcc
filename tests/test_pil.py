"""Processor-in-the-loop: the C firmware as Cortex-M4F machine code in QEMU's mps2-an386, over python-can's slcan.

The SLCAN responder is checked against python-can's own driver (what it sends at open and close, the version
and serial number queries, frames of every length both ways, malformed lines refused with BELL); a lockstep run
against the same run on the host's C firmware (the same code compiled for x86-64, an independent compiler and
C library); the image's sizes against arm-none-eabi-size; the exit paths (no QEMU, a target that stops
answering, a HardFault, signals) by looking for the QEMU process afterwards.
"""
from __future__ import annotations

import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from controller.pil import image
from controller.pil.target import QEMU, QemuTarget

pytestmark = pytest.mark.skipif(
    shutil.which(QEMU) is None or image.missing_toolchain() is not None,
    reason="needs qemu-system-arm and gcc-arm-none-eabi with libnewlib-arm-none-eabi (Debian packages)")
pytest.importorskip("serial", reason="pyserial (python-can[serial]) is not installed: pip install -e .")

ROOT = Path(__file__).resolve().parent.parent


def _qemu_pids() -> set[int]:
    out = subprocess.run(["pgrep", "-x", QEMU], capture_output=True, text=True).stdout
    return {int(p) for p in out.split()}


def _parent(pid: int) -> int | None:
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().split(") ", 1)[1].split()[1])
    except (FileNotFoundError, IndexError, ValueError):
        return None


def _alive(pid: int) -> bool:
    """Running, not a zombie waiting for its parent."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ", 1)[1][0] != "Z"
    except (FileNotFoundError, IndexError):
        return False


@pytest.fixture()
def link():
    """A target running the double image and python-can's slcan driver on its UART."""
    import can
    from controller.pil.link import open_slcan

    with QemuTarget(image.build_image("double")) as target:
        bus = open_slcan(target)
        try:
            yield target, bus, can
        finally:
            bus.shutdown()


def _raw_lines(bus, n: int, timeout: float = 2.0) -> list[bytes]:
    """n reply lines read straight from the serial port (python-can drops the acknowledgements)."""
    port, buf, lines = bus.serialPortOrig, b"", []
    deadline = time.monotonic() + timeout
    while len(lines) < n and time.monotonic() < deadline:
        buf += port.read(1)
        if buf.endswith((b"\r", b"\a")):
            lines.append(buf)
            buf = b""
    return lines


def test_the_responder_answers_what_python_can_asks(link):
    target, bus, can = link
    assert bus.get_version(1.0) == (10, 13)
    assert bus.get_serial_number(1.0) == "QM4F"
    port = bus.serialPortOrig
    port.reset_input_buffer()
    # python-can's open and close sequence, Lawicel's answers: CR for a command it took
    for cmd in (b"C", b"S8", b"", b"O", b"C", b"L", b"C", b"O"):
        port.write(cmd + b"\r")
        assert _raw_lines(bus, 1) == [b"\r"], cmd
    port.write(b"F\r")
    assert _raw_lines(bus, 1) == [b"F00\r"]
    # malformed lines and what a classic-CAN adapter does not do: BELL
    for bad in (b"t12", b"t1239", b"t12310", b"t80000", b"T2000000000", b"t1232AABBCC", b"tXYZ0", b"d1230",
                b"Q", b"S", b"S99", b"x" * 60):
        port.write(bad + b"\r")
        assert _raw_lines(bus, 1) == [b"\a"], bad


@pytest.mark.parametrize("extended", [False, True])
def test_frames_of_every_length_go_both_ways(link, extended):
    """Echo mode sends each frame back as the firmware's own t / T line: python-can's send, the responder's parser,
    its formatter and python-can's receive, for every length 0..8 and IDs at the ends of the range."""
    from controller.pil.link import ID_ECHO

    target, bus, can = link
    rng = random.Random(7)
    bus.send(can.Message(arbitration_id=ID_ECHO, data=b"\x01", is_extended_id=True))
    ids = [0, 1, 0x7FF, 0x123] if not extended else [0, 0x800, 0x1FFEFFFF, 0x12345678]
    for can_id in ids:
        for n in range(9):
            data = bytes(rng.randrange(256) for _ in range(n))
            bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=extended))
            msg = bus.recv(2.0)
            assert msg is not None, (can_id, n)
            assert (msg.arbitration_id, msg.is_extended_id, bytes(msg.data), msg.dlc) == (can_id, extended, data, n)
    # closed, the responder refuses frames (BELL) and sends nothing back
    bus.close()
    port = bus.serialPortOrig
    assert _raw_lines(bus, 1) == [b"\r"]
    bus.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
    assert _raw_lines(bus, 1) == [b"\a"]
    port.write(b"O\r")
    assert _raw_lines(bus, 1) == [b"\r"]


@pytest.mark.parametrize("precision", ["double", "float"])
def test_image_sizes_match_arm_none_eabi_size(precision):
    """text / data / bss from the ELF's section headers, checked against the toolchain's own size tool (Berkeley
    format, which counts the stack section in bss)."""
    elf = image.build_image(precision)
    sizes = image.image_sizes(elf)
    out = subprocess.run(["arm-none-eabi-size", str(elf)], capture_output=True, text=True, check=True).stdout
    text, data, bss = (int(v) for v in out.splitlines()[1].split()[:3])
    assert (sizes.text_bytes, sizes.data_bytes, sizes.bss_bytes + sizes.stack_bytes) == (text, data, bss)
    assert sizes.stack_bytes == 0x2000 and sizes.text_bytes > 10_000


def test_the_image_is_cached_and_a_damaged_one_rebuilt():
    elf = image.build_image("float")
    assert image.build_image("float") == elf
    good = elf.read_bytes()
    elf.write_bytes(good[:-1] + bytes([good[-1] ^ 1]))
    assert image.cached_image("float") is None  # its SHA-256 no longer matches: never run
    assert image.build_image("float").read_bytes() == good  # rebuilt, the same bytes (a reproducible build)


def _run(tmp_path, name, firmware, *overrides, fmu_path=None):
    from hil.rig.master import run_scenario
    from hil.rig.scenario import load_scenario

    sc = load_scenario(None, ["run.progress=false", "record.rerun=false", f"controller.firmware={firmware}",
                              *overrides])
    return run_scenario(sc, tmp_path / name, fmu_path=fmu_path)


@pytest.mark.parametrize("duration", [0.5, pytest.param(2.0, marks=pytest.mark.slow)])
def test_a_lockstep_run_on_the_target_repeats_the_host_build(fmu_path, tmp_path, duration):
    """0.5 s (2 s in the slow set) of the default scenario on the emulated Cortex-M4F (double precision: soft-float on the M4, the
    hardware's SSE2 on the host, both IEEE 754 and correctly rounded; newlib's sin and cos against glibc's)
    against the host build of the same C firmware: the trace and the CAN log byte for byte. The target's
    report: sizes, stack, instructions per tick (from its SysTick, -icount shift=0)."""
    pil = _run(tmp_path, "pil", "qemu-m4", f"run.duration_s={duration}", "controller.sil_compare=false",
               fmu_path=fmu_path)
    sil = _run(tmp_path, "sil", "c", f"run.duration_s={duration}", fmu_path=fmu_path)
    for name in ("trace.csv", "can.blf"):
        assert (tmp_path / "pil" / name).read_bytes() == (tmp_path / "sil" / name).read_bytes(), name
    assert pil.metrics["firmware"] == sil.metrics["firmware"]
    tg = pil.metrics["target"]
    assert tg["board"] == "mps2-an386" and tg["ticks"] == pil.metrics["controller_ticks"] == round(duration * 1000)
    assert 0 < tg["stack_bytes_max"] < tg["stack_bytes"]
    # soft-float double arithmetic: thousands of instructions a tick, a fraction of a 1 ms tick at 168 MHz
    assert 1000 < tg["instructions_per_tick_mean"] <= tg["instructions_per_tick_max"] < 168_000
    assert tg["instructions_per_tick_max"] % tg["instructions_resolution"] == 0
    assert tg["hardfault"] is None and tg["rx_overruns"] == 0


def test_a_hardfault_reaches_the_summary_and_the_firmware_falls_silent(fmu_path, tmp_path, monkeypatch):
    """At tick 200 the target is made to read unmapped memory: its HardFault handler reports the stacked pc and
    the fault status over the UART; the run goes on without the controller (the driver's watchdog zeroes the
    force) and the summary names the fault."""
    from controller.pil.link import QemuFirmware
    from hil.cli.run import summary

    tick = QemuFirmware.tick

    def faulting_tick(self, t):
        if self.ticks == 200 and self.hardfault is None:
            self.fault_test()
        return tick(self, t)

    monkeypatch.setattr(QemuFirmware, "tick", faulting_tick)
    res = _run(tmp_path, "fault", "qemu-m4-float", "run.duration_s=0.4", fmu_path=fmu_path)
    hf = res.metrics["target"]["hardfault"]
    assert hf is not None and hf["tick"] == 201
    assert hf["cfsr"] & 0x8200 == 0x8200 and hf["fault_address"] == 0xF0000000  # precise bus fault, BFAR valid
    assert hf["hfsr"] & 0x40000000  # FORCED: escalated to HardFault
    assert res.metrics["watchdog_trips"] >= 1
    line = next(ln for ln in summary(res.metrics).splitlines() if "TARGET HARDFAULT" in ln)
    assert f"at tick 201" in line and f"pc 0x{hf['pc']:08X}" in line and "CFSR 0x00008200" in line


def _cli(*args, env=None, **kw):
    return subprocess.Popen([sys.executable, "-m", "hil.cli.main", *args], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, **kw)


def _which_without(*missing):
    real = shutil.which
    return lambda name, *a, **k: None if name in missing else real(name, *a, **k)


def test_no_qemu_is_one_error_line_naming_the_package(tmp_path, monkeypatch, capsys):
    from controller.pil import target
    from hil.cli.main import main

    monkeypatch.setattr(target.shutil, "which", _which_without(QEMU))
    assert main(["run", "--set", "controller.firmware=qemu-m4", "--quiet", "--out", str(tmp_path / "run")]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and "'qemu-system-arm' is not on PATH (Debian package " \
        "qemu-system-arm)" in lines[0], lines
    assert not (tmp_path / "run" / "trace.csv").exists()


def test_no_cross_compiler_is_one_error_line_naming_the_package(tmp_path, monkeypatch, capsys):
    """No image in the cache yet and no arm-none-eabi-gcc."""
    from hil.cli.main import main

    monkeypatch.setattr(image, "cached_image", lambda precision: None)
    monkeypatch.setattr(image.shutil, "which", _which_without("arm-none-eabi-gcc"))
    assert main(["run", "--set", "controller.firmware=qemu-m4-float", "--quiet", "--out", str(tmp_path / "run")]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "(Debian package gcc-arm-none-eabi)" in lines[0], lines
    assert not (tmp_path / "run" / "trace.csv").exists()


def test_realtime_pil_faster_than_the_link_holds_is_refused_with_the_reason(monkeypatch):
    from hil.errors import ConfigError
    from hil.rig.scenario import PIL_REALTIME_MIN_PERIOD_S, load_scenario

    for key in ("sensor.period_s", "controller.period_s"):
        other = "controller.period_s" if key == "sensor.period_s" else "sensor.period_s"
        with pytest.raises(ConfigError, match=rf"'{key}' \(0.001\) is too fast for real-time processor-in-the-"
                                              r"loop: QEMU's UART takes one byte per pass"):
            load_scenario(None, ["controller.firmware=qemu-m4", "run.mode=realtime", f"{key}=0.001",
                                 f"{other}=0.002"])
    ok = [f"sensor.period_s={PIL_REALTIME_MIN_PERIOD_S}", f"controller.period_s={PIL_REALTIME_MIN_PERIOD_S}"]
    load_scenario(None, ["controller.firmware=qemu-m4", "run.mode=realtime", *ok])
    load_scenario(None, ["controller.firmware=c", "run.mode=realtime"])  # the host firmwares keep 1 ms
    from hil.realtime.nodes import run_controller_node

    # the controller node is always real time: the same refusal at the default 1 ms, before QEMU starts
    def no_target(*args, **kwargs):
        raise AssertionError("the target was started before the refusal")

    monkeypatch.setattr("controller.pil.link.QemuFirmware", no_target)
    with pytest.raises(ConfigError, match=r"'sensor.period_s' \(0.001\) is too fast for real-time processor"):
        run_controller_node(load_scenario(None, ["controller.firmware=qemu-m4-float"]), bus=None)


def _started_qemu(before: set[int], timeout: float = 30.0) -> int:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        new = _qemu_pids() - before
        if new:
            return new.pop()
        time.sleep(0.05)
    raise AssertionError("no QEMU process started")


@pytest.mark.slow
def test_a_target_that_stops_answering_ends_the_run_naming_port_and_tick(tmp_path):
    """QEMU stopped (SIGSTOP) mid-run: within ANSWER_S the run ends with one error line naming the port and the
    last tick, exit 3, its files written, and the stopped QEMU is gone."""
    before = _qemu_pids()
    out = tmp_path / "run"
    proc = _cli("run", "--set", "controller.firmware=qemu-m4-float", "--set", "run.duration_s=5",
                "--set", "record.rerun=false", "--quiet", "--out", str(out))
    pid = _started_qemu(before)
    time.sleep(3.0)  # boot and some ticks
    os.kill(pid, signal.SIGSTOP)
    t0 = time.monotonic()
    _, err = proc.communicate(timeout=60)
    assert time.monotonic() - t0 < 10.0
    lines = err.strip().splitlines()
    assert proc.returncode == 3, err
    assert len(lines) == 1 and lines[0].startswith("error: bufsocket://127.0.0.1:"), err
    assert "stopped answering" in lines[0] and "after tick" in lines[0], err
    last_tick = int(lines[0].split("after tick ")[1].split()[0])
    assert last_tick > 0
    trace = (out / "trace.csv").read_text().splitlines()
    assert len(trace) == 1 + last_tick  # the header and every tick the target answered
    assert (out / "metrics.json").exists()
    assert not _alive(pid)


@pytest.mark.parametrize("sig, code", [pytest.param(signal.SIGINT, 130, marks=pytest.mark.slow),
                                       pytest.param(signal.SIGTERM, 143, marks=pytest.mark.slow),
                                       pytest.param(signal.SIGHUP, 129, marks=pytest.mark.slow)])
def test_no_qemu_outlives_a_signalled_run(tmp_path, sig, code):
    before = _qemu_pids()
    out = tmp_path / "run"
    proc = _cli("run", "--set", "controller.firmware=qemu-m4-float", "--set", "run.duration_s=5",
                "--set", "record.rerun=false", "--quiet", "--out", str(out))
    pid = _started_qemu(before)
    time.sleep(1.5)  # the loop runs (the target answers within 0.2 s of QEMU's start)
    proc.send_signal(sig)
    proc.communicate(timeout=60)
    assert proc.returncode == code
    assert (out / "trace.csv").exists() and (out / "metrics.json").exists()
    assert not _alive(pid)


def test_no_qemu_outlives_a_killed_rig():
    """SIGKILL leaves no cleanup to the rig: the kernel's parent-death signal ends QEMU."""
    before = _qemu_pids()
    code = ("import sys; from controller.pil import image; from controller.pil.target import QemuTarget; "
            "t = QemuTarget(image.build_image('float')); print(t.pid, flush=True); sys.stdin.read()")
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            text=True)
    pid = int(proc.stdout.readline())
    assert pid in _qemu_pids() - before and _alive(pid)
    proc.kill()
    proc.wait()
    deadline = time.monotonic() + 5
    while _alive(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(pid)


def test_two_targets_at_once_use_different_ports():
    from controller.pil.link import ID_INFO, ID_INFO_REPLY, open_slcan
    import can

    elf = image.build_image("float")
    with QemuTarget(elf) as a, QemuTarget(elf) as b:
        assert a.port != b.port
        buses = [open_slcan(a), open_slcan(b)]
        try:
            for bus in buses:
                bus.send(can.Message(arbitration_id=ID_INFO, is_extended_id=True))
                msg = bus.recv(2.0)
                assert msg is not None and msg.arbitration_id == ID_INFO_REPLY
        finally:
            for bus in buses:
                bus.shutdown()


def _host_libm(precision: str, x: float) -> tuple[float, float]:
    import ctypes
    import ctypes.util

    libm = ctypes.CDLL(ctypes.util.find_library("m"))
    real = ctypes.c_double if precision == "double" else ctypes.c_float
    out = []
    for name in (("sin", "cos") if precision == "double" else ("sinf", "cosf")):
        fn = getattr(libm, name)
        fn.argtypes, fn.restype = [real], real
        out.append(fn(x))
    return out[0], out[1]


@pytest.mark.slow
@pytest.mark.parametrize("firmware, precision", [("qemu-m4", "double"), ("qemu-m4-float", "float")])
def test_sil_against_pil_over_the_default_run(fmu_path, tmp_path, firmware, precision):
    """10 s of the default scenario on the target against its SIL twin (metrics.json sil_difference, from the
    twin run in-process, checked here against a second twin run through the files): identical up to a first
    differing tick, where the target's own sin / cos (newlib) of that tick's measured angle differ from the
    host's (glibc); the pendulum stabilises on the target with settling times within 1 % of SIL."""
    from hil.outputs.recorder import read_trace
    from hil.rig.wiring import make_firmware
    from hil.rig.scenario import load_scenario

    pil = _run(tmp_path, "pil", firmware, fmu_path=fmu_path)
    sil = _run(tmp_path, "sil", "c" if precision == "double" else "c-float", fmu_path=fmu_path)
    m, diff = pil.metrics, pil.metrics["sil_difference"]
    assert diff["against"] == ("c" if precision == "double" else "c-float") and diff["ticks"] == 10_000
    a, b = read_trace(tmp_path / "pil" / "trace.csv"), read_trace(tmp_path / "sil" / "trace.csv")
    columns = [c for c in a if c != "t"]
    differs = {c: np.flatnonzero(a[c].view(np.uint64) != b[c].view(np.uint64)) for c in columns}
    assert diff["identical"] == (not any(d.size for d in differs.values()))
    for c in columns:  # the metrics' figures are the files' figures
        first = int(differs[c][0]) if differs[c].size else None
        assert diff["columns"][c]["first_tick"] == first, c
        assert diff["columns"][c]["max_abs"] == pytest.approx(float(np.max(np.abs(a[c] - b[c]))), abs=0.0), c
    assert m["stabilized"] and sil.metrics["stabilized"]
    for key in ("settling_time_phi_s", "settling_time_x_s"):
        assert m[key] == pytest.approx(sil.metrics[key], rel=0.01), key
        assert diff[key] == sil.metrics[key]
    if diff["identical"]:
        return
    k = min(int(d[0]) for d in differs.values() if d.size)
    # the first difference is in the firmware's arithmetic (its outputs), not in the plant, which is the same
    assert all(a[c][k] == b[c][k] for c in ("x", "x_dot", "phi", "phi_dot", "phi_meas")), k
    phi = float(a["phi_meas"][k])
    sc = load_scenario(None, [f"controller.firmware={firmware}"])
    fw = make_firmware(sc, lambda: 0.0)
    try:
        target = fw.libm(phi)
    finally:
        fw.close()
    host = _host_libm(precision, phi)
    print(f"{firmware}: first difference at tick {k} (t = {a['t'][k]:.4f} s); sin, cos of phi_meas = {phi!r}: "
          f"target {target}, host {host}; largest per column: "
          f"{ {c: diff['columns'][c]['max_abs'] for c in columns} }")
    assert target != host


@pytest.mark.slow
def test_the_interlock_trips_on_the_target(fmu_path, tmp_path):
    """Too little force to hold the pendulum: the target's firmware latches FAULT on phi as the host's does."""
    pil = _run(tmp_path, "pil", "qemu-m4-float", "run.duration_s=2.0", "actuator.u_max=2.0", fmu_path=fmu_path)
    sil = _run(tmp_path, "sil", "c-float", "run.duration_s=2.0", "actuator.u_max=2.0", fmu_path=fmu_path)
    fw = pil.metrics["firmware"]
    assert fw["state"] == "fault" and fw["fault_reason"] == "phi" and fw["trips"] == 1
    assert fw["fault_time_s"] == pytest.approx(sil.metrics["firmware"]["fault_time_s"], abs=0.01)
    assert pil.metrics["target"]["hardfault"] is None


def test_a_port_taken_before_qemu_binds_it_is_replaced(monkeypatch):
    """The kernel's free port can be taken by another process before QEMU binds it: QEMU exits, another port."""
    import socket

    from controller.pil import target
    from hil.rig.scenario import load_scenario
    from hil.rig.wiring import make_firmware

    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    ports = iter([taken.getsockname()[1]])
    real = target.free_port
    monkeypatch.setattr(target, "free_port", lambda: next(ports, None) or real())
    try:
        fw = make_firmware(load_scenario(None, ["controller.firmware=qemu-m4-float"]), lambda: 0.0)
        try:
            assert fw.target.port != taken.getsockname()[1]
            assert len(fw.tick(0.0005)) == 2  # ForceCommand and the first ControllerStatus
        finally:
            fw.close()
    finally:
        taken.close()


@pytest.mark.slow
def test_realtime_pil_runs_the_target_on_its_systick(tmp_path):
    """4 s in real time at 5 ms: the target ticks on its own clock (about 800 ticks), the plant node receives
    its ForceCommands, the run folder is complete, QEMU is gone. Timing figures are the bench's (they need an
    idle machine): here only what any machine gives."""
    import json

    before = _qemu_pids()
    out = tmp_path / "rt"
    proc = _cli("run", "--set", "run.mode=realtime", "--set", "controller.firmware=qemu-m4-float",
                "--set", "sensor.period_s=0.005", "--set", "controller.period_s=0.005", "--set", "run.duration_s=4",
                "--set", "run.spin_s=0", "--set", "run.idle_latency_us=-1", "--set", "record.rerun=false",
                "--out", str(out))
    stdout, err = proc.communicate(timeout=120)
    assert proc.returncode in (0, 1), err
    m = json.loads((out / "metrics.json").read_text())
    p = m["pil_realtime"]
    assert 600 < p["ticks"] + p["ticks_lost"] < 1000
    assert m["frames_received"] > 0.5 * p["ticks"] and m["firmware"]["frames_ok"] > 0.5 * p["ticks"]
    assert "target ticks / lost / without a new frame" in stdout
    assert (out / "trace.csv").exists() and not (_qemu_pids() - before)


@pytest.mark.slow  # a plant node and a PIL controller node, two processes, 5 s in real time
def test_the_controller_node_bridges_a_target_on_its_systick_to_the_bus(tmp_path):
    """`cartpole-hil controller` with a qemu firmware: the target ticks on its SysTick and the node forwards
    frames between the bus (udp_multicast, to a plant node in another process) and the target's slcan link.
    The plant applies the target's commands (the loop is closed through a real driver and a second process),
    the node's trace is what the bus showed, its metrics have the target's figures, QEMU is gone. Timing
    figures are the bench's: here only what any machine gives, and the verdict only where the run kept time."""
    import json

    from conftest import skip_if_the_host_starved
    from test_two_processes import _free_port, _multicast_works

    port = _free_port()
    if not _multicast_works(port):
        pytest.skip("no IP multicast on this machine's loopback (udp_multicast cannot connect two processes)")
    period, duration = 0.005, 5.0
    common = ["--set", "bus.interface=udp_multicast", "--set", f"bus.port={port}", "--set", "run.wait_s=30",
              "--set", f"sensor.period_s={period}", "--set", f"controller.period_s={period}",
              "--set", f"run.duration_s={duration}", "--set", "run.spin_s=0", "--set", "run.idle_latency_us=-1",
              "--set", "controller.firmware=qemu-m4-float", "--set", "expect.stabilized=true"]
    plant = _cli("plant", *common, "--out", str(tmp_path / "plant"))
    controller = _cli("controller", *common, "--out", str(tmp_path / "controller"))
    ours: set[int] = set()  # the node's QEMU (other test files may run targets meanwhile)
    deadline = time.monotonic() + 180
    while controller.poll() is None and time.monotonic() < deadline:
        ours |= {pid for pid in _qemu_pids() if _parent(pid) == controller.pid}
        time.sleep(0.1)
    out = {"plant": plant.communicate(timeout=180), "controller": controller.communicate(timeout=10)}
    assert len(ours) == 1 and not any(_alive(pid) for pid in ours)
    assert plant.returncode in (0, 1) and controller.returncode in (0, 1), out
    m = {side: json.loads((tmp_path / side / "metrics.json").read_text()) for side in ("plant", "controller")}
    c, p = m["controller"], m["plant"]
    rt = c["pil_realtime"]
    ticks = duration / period
    # the target ran on its own clock for the run (and the node's wait for the first frame, and its stop)
    assert 0.8 * ticks < rt["ticks"] + rt["ticks_lost"] < 1.6 * ticks, rt
    assert c["target"]["board"] == "mps2-an386" and c["target"]["hardfault"] is None
    # every EncoderAngle the node heard went to the target, and the target's frames reached the plant
    assert rt["frames_to_target"] == c["frames_received"] > 0.5 * ticks
    assert rt["frames_from_target"] > 0.5 * ticks and p["frames_received"] > 0.5 * ticks
    assert c["firmware"]["frames_ok"] > 0.5 * ticks  # the target checked them itself (E2E on the target)
    trace = np.genfromtxt(tmp_path / "controller" / "trace.csv", delimiter=",", names=True)
    assert trace.size > 0.5 * ticks and np.isfinite(trace["phi_meas"]).all() and np.isnan(trace["phi_dot_hat"]).all()
    assert (tmp_path / "controller" / "can.blf").exists()
    # the verdict last: only it depends on the link and the loops keeping time
    if plant.returncode != 0 or controller.returncode != 0:
        skip_if_the_host_starved(m.values())
    assert plant.returncode == 0 and controller.returncode == 0, out
    assert p["stabilized"] and c["stabilized"]
