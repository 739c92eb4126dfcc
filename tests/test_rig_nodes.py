"""Real-time pieces: the split plant and controller nodes, and Ctrl-C in the middle of a run."""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time

import can
import numpy as np
import pytest

from hil.nodes import run_controller_node, run_plant_node
from hil.recorder import read_trace
from hil.scenario import load_scenario


def test_split_nodes_stabilise_in_real_time_over_the_virtual_interface(fmu_path):
    sc = load_scenario(None, ["run.duration_s=4", "run.spin_s=0"])  # two threads: sleep, don't spin
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-4)
    results = {}
    try:
        with can.Bus(interface="virtual", channel="split-test", receive_own_messages=False) as plant_bus, \
                can.Bus(interface="virtual", channel="split-test", receive_own_messages=False) as ctrl_bus:
            ctrl = threading.Thread(target=lambda: results.setdefault("c", run_controller_node(sc, ctrl_bus)))
            ctrl.start()
            results["p"] = run_plant_node(sc, plant_bus, fmu_path=fmu_path)
            ctrl.join(timeout=30)
    finally:
        sys.setswitchinterval(old)
    p, c = results["p"], results["c"]
    phi = np.asarray(p.columns["phi"])
    assert phi.size > 3000 and abs(phi[0] - np.pi / 9) < 0.01
    assert np.max(np.abs(phi[-500:])) < 0.05  # caught and held upright over a real-time bus
    assert c.counters["frames_ok"] > 3000 and p.counters["frames_received"] > 3000
    assert max(p.columns["u_applied"]) > 10.0  # the controller really drove the cart


def test_ctrl_c_mid_run_leaves_readable_files(fmu_path, tmp_path):
    out = tmp_path / "interrupted"
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "run", "--quiet", "--out", str(out),
                             "--set", "run.duration_s=600", "--set", "run.progress=false"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while not (out / "scenario.toml").exists() and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(2.0)  # well into the loop
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["interrupted"] is True and 0.0 < metrics["sim_time_s"] < 600.0
    trace = read_trace(out / "trace.csv")
    assert trace["t"].size == metrics["controller_ticks"] > 100
    with can.BLFReader(str(out / "can.blf")) as reader:
        assert sum(1 for _ in reader) > 100
    res = subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(out / "recording.rrd")],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]


def test_realtime_run_on_a_configured_bus_puts_both_nodes_on_it(fmu_path, tmp_path):
    """run.mode=realtime with a bus channel: frames go through python-can as on vcan0, wall-clock stamped."""
    from hil.master import run_scenario

    sc = load_scenario(None, ["run.mode=realtime", "run.duration_s=2", "run.progress=false",
                              "bus.interface=virtual", "bus.channel=rt-test"])
    r = run_scenario(sc, tmp_path, fmu_path=fmu_path)
    m = r.metrics
    assert m["controller_ticks"] == 2000 and not m["fell"]
    assert m["frames_delivered"] >= 0.99 * m["frames_sent"] and 0.15 < m["bus_load"] < 0.25
    assert 0.0 <= m["latency_mean_s"] < 1e-3  # the virtual bus is immediate; the loop picks frames up at events
    with can.BLFReader(str(tmp_path / "can.blf")) as reader:
        frames = list(reader)
    assert len(frames) > 3000 and frames[0].timestamp > 1e9  # epoch seconds, not simulation time
    assert {f.arbitration_id for f in frames if f.is_rx} == {0x100}


def test_fault_injection_is_refused_on_a_real_bus(fmu_path):
    from hil.errors import ConfigError
    from hil.master import run_scenario

    sc = load_scenario(None, ["run.mode=realtime", "bus.channel=rt-test2", "bus.drop_rate=0.1"])
    with pytest.raises(ConfigError, match="'bus.drop_rate' .* needs the channel model"):
        run_scenario(sc, None, fmu_path=fmu_path)
