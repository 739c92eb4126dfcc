"""The plant and controller nodes as two OS processes over python-can's udp_multicast on this machine (no root),
in both start orders: both exit 0, the plant says stabilized, its CAN log decodes with the run's DBC."""
from __future__ import annotations

import json
import math
import os
import random
import subprocess
import sys
import time
import xml.etree.ElementTree as ET

import can
import cantools
import pytest

from bus.canbus import UDP_MULTICAST_GROUP
from conftest import skip_if_the_host_starved


def _free_port() -> int:
    return random.Random(os.getpid() ^ time.time_ns()).randrange(40000, 60000)


def _multicast_works(port: int) -> bool:
    """Two udp_multicast buses on this machine hear each other (needs multicast on loopback)."""
    try:
        with can.Bus(interface="udp_multicast", channel=UDP_MULTICAST_GROUP, port=port) as a, \
                can.Bus(interface="udp_multicast", channel=UDP_MULTICAST_GROUP, port=port) as b:
            a.send(can.Message(arbitration_id=0x7FF, data=b"\x01", is_extended_id=False))
            deadline = time.time() + 1.0
            while time.time() < deadline:
                msg = b.recv(0.1)
                if msg is not None and msg.arbitration_id == 0x7FF:
                    return True
    except (can.CanError, OSError):
        return False
    return False


def _node(side: str, port: int, out, *extra: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "hil.cli", side, "--out", str(out), "--junit", str(out) + ".xml",
           "--set", "bus.interface=udp_multicast", "--set", f"bus.port={port}", "--set", "run.duration_s=2.5",
           "--set", "run.wait_s=60", "--set", "expect.stabilized=true", *extra]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.slow  # two processes, each about 2.5 s in real time plus start-up
@pytest.mark.parametrize("first, fd", [("plant", False), ("controller", False), ("plant", True)])
def test_two_processes_over_udp_multicast(tmp_path, first, fd):
    port = _free_port()  # a port of its own: other rigs on this machine may use the default one
    if not _multicast_works(port):
        pytest.skip("no IP multicast on this machine's loopback (udp_multicast cannot connect two processes)")
    second = "controller" if first == "plant" else "plant"
    extra = ("--set", "bus.fd=true") if fd else ()
    procs = {first: _node(first, port, tmp_path / first, *extra)}
    deadline = time.time() + 60
    while not (tmp_path / first / "scenario.toml").exists() and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)  # the first one is up and waiting for the other
    procs[second] = _node(second, port, tmp_path / second, *extra)
    outs = {side: p.communicate(timeout=120) for side, p in procs.items()}
    for side, p in procs.items():  # 0, or 1: an expectation failed (the verdict, judged last)
        assert p.returncode in (0, 1), f"{side}: {outs[side][0][-2000:]} {outs[side][1][-2000:]}"
        assert outs[side][0].startswith(f"{side} ")
    plant = json.loads((tmp_path / "plant" / "metrics.json").read_text())
    ctrl = json.loads((tmp_path / "controller" / "metrics.json").read_text())
    if first == "plant":
        assert plant["wait_s"] > 0.5  # it held the pendulum until the controller came
    assert abs(plant["started_unix_s"] - ctrl["started_unix_s"]) < 0.05

    db = cantools.database.load_file(str(tmp_path / "plant" / "cartpole.dbc"))
    with can.BLFReader(str(tmp_path / "plant" / "can.blf")) as reader:
        frames = list(reader)
    names = [db.get_message_by_frame_id(f.arbitration_id).name for f in frames]
    decoded = [db.decode_message(f.arbitration_id, f.data) for f in frames]
    tx = [d for f, n, d in zip(frames, names, decoded) if n == "EncoderAngle" and not f.is_rx]
    rx = [d for f, n, d in zip(frames, names, decoded) if n == "ForceCommand" and f.is_rx]
    assert len(tx) == plant["frames_sent"] and len(rx) == plant["frames_received"]
    assert tx[0]["PhiAngle"] == pytest.approx(math.pi / 9, abs=2 * math.pi / 4096)  # held at the start
    assert max(abs(d["Force"]) for d in rx) > 10.0
    assert frames[0].timestamp > 1e9  # Unix time: the two nodes' logs line up
    assert all(f.is_fd == fd and f.bitrate_switch == fd for f in frames)  # FD frames both ways
    assert all(m.is_fd == fd for m in db.messages)

    # the verdict last: only it depends on the loops keeping time
    if any(p.returncode == 1 for p in procs.values()):  # an expectation failed: was it the host's doing?
        skip_if_the_host_starved([plant, ctrl])
    for side, p in procs.items():
        assert p.returncode == 0, f"{side}: {outs[side][0][-2000:]} {outs[side][1][-2000:]}"
        assert "expectations: 1 held, 0 failed" in outs[side][0]
    assert plant["stabilized"] is True and ctrl["stabilized"] is True
    for side in ("plant", "controller"):
        (case,) = ET.parse(str(tmp_path / side) + ".xml").getroot().iter("testcase")
        assert case.get("name") == "expect.stabilized" and case.find("failure") is None


@pytest.mark.slow  # two processes, a few seconds in real time
def test_a_killed_plant_node_leaves_its_trace_and_recording(tmp_path):
    """A node keeps nothing of its run in memory: SIGKILLed 3 s into a 20 s run, the plant node's trace.csv holds
    its ticks to within a second of the kill (streamed by its writer process every 0.5 s), and recording.rrd is
    a complete recording (rerun's own verifier)."""
    import signal

    import numpy as np

    port = _free_port()
    if not _multicast_works(port):
        pytest.skip("no IP multicast on this machine's loopback (udp_multicast cannot connect two processes)")
    plant = _node("plant", port, tmp_path / "plant", "--set", "run.duration_s=20")
    controller = _node("controller", port, tmp_path / "controller", "--set", "run.duration_s=20")
    trace = tmp_path / "plant" / "trace.csv"
    deadline = time.time() + 60
    while time.time() < deadline:  # the plant's run has begun: rows in its trace
        if trace.exists() and len(trace.read_bytes().splitlines()) > 100:
            break
        time.sleep(0.05)
    time.sleep(3.0)
    rows_before_kill = len(trace.read_bytes().splitlines()) - 1
    plant.send_signal(signal.SIGKILL)
    plant.communicate(timeout=30)
    controller.send_signal(signal.SIGINT)
    controller.communicate(timeout=60)
    time.sleep(1.0)  # the orphaned writer sees its pipe end and finishes the files
    t = np.genfromtxt(trace, delimiter=",", names=True)["t"]
    assert t.size >= rows_before_kill > 2000  # 1 kHz for 3 s at least, every row whole
    assert np.all(np.diff(t) > 0)
    verify = subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(tmp_path / "plant" / "recording.rrd")],
                            capture_output=True, text=True, timeout=120)
    assert verify.returncode == 0, verify.stderr
    assert not (tmp_path / "plant" / "metrics.json").exists()  # the run did not end: no verdict
