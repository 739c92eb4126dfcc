"""Real-time pieces: the plant and controller nodes, frames acting on arrival, Ctrl-C in the middle of a run."""
from __future__ import annotations

import itertools
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time

import can
import cantools
import numpy as np
import pytest
from can.interfaces.virtual import VirtualBus
from conftest import skip_if_the_host_starved

from bus.codec import MODE_RUN, ForceTx, FrameLayout
from hil.errors import HilError
from hil.outputs.recorder import read_trace
from hil.realtime.nodes import run_controller_node, run_plant_node
from hil.rig.scenario import load_scenario
from hil.rig.wiring import codec_config, plant_params_and_start, reference_params
from plant_fmu.reference import rk4_step

_names = itertools.count()


def _channel() -> str:
    return f"nodes-test-{os.getpid()}-{next(_names)}"


class _ListeningBus(VirtualBus):
    """A virtual bus that tells when its node listens: ``listening`` is set at its first recv() that finds no frame
    waiting (the node has dropped what was queued before it listened, and waits for the next frame)."""

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        self.listening = threading.Event()

    def recv(self, timeout: float | None = None) -> can.Message | None:
        msg = super().recv(timeout)
        if msg is None:
            self.listening.set()
        return msg


@pytest.fixture()
def fine_switching():
    """Two nodes in two threads of one process: hand the GIL over often, as two processes would not need."""
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-4)
    yield
    sys.setswitchinterval(old)


@pytest.mark.slow  # 3 s in real time, plus start-up
def test_split_nodes_wait_for_each_other_and_stabilise(fmu_path, tmp_path, fine_switching):
    """The plant starts first and holds its initial state until the controller's first command; the
    controller (started 0.3 s after the plant's first frame) then catches the pendulum. Both write a run
    folder."""
    sc = load_scenario(None, ["run.duration_s=3", "run.spin_s=0"])  # two threads: sleep, don't spin
    channel = _channel()
    results = {}
    with can.Bus(interface="virtual", channel=channel) as plant_bus, \
            can.Bus(interface="virtual", channel=channel) as ctrl_bus:
        plant = threading.Thread(target=lambda: results.setdefault(
            "p", run_plant_node(sc, plant_bus, out_dir=tmp_path / "plant", fmu_path=fmu_path)))
        plant.start()
        assert ctrl_bus.recv(timeout=30) is not None  # the plant is up, waiting and sending its angle
        time.sleep(0.3)
        results["c"] = run_controller_node(sc, ctrl_bus, out_dir=tmp_path / "controller")
        plant.join(timeout=30)
    p, c = results["p"], results["c"]
    assert p.metrics["wait_s"] > 0.3  # it waited for the controller (0.3 s and the controller's set-up) ...
    phi = p.columns["phi"]
    assert phi[0] == pytest.approx(math.pi / 9, abs=1e-12)  # ... holding the initial state, not falling
    assert np.max(np.abs(p.columns["u_applied"])) > 10.0  # the controller really drove the cart
    assert abs(p.metrics["started_unix_s"] - c.metrics["started_unix_s"]) < 0.05
    files = {side: json.loads((tmp_path / side / "metrics.json").read_text()) for side in ("plant", "controller")}
    for side, m in files.items():
        assert m["side"] == side and m["stabilized"] == {"plant": p, "controller": c}[side].metrics["stabilized"]
        trace = read_trace(tmp_path / side / "trace.csv")
        assert trace["t"].size == m["ticks"] > 2900
        # the loop's health as `run` reports it: paced by the same Pacer, its stalls the runs of late ticks
        h = m["realtime_health"]
        assert 0.0 < h["busy_fraction"] < 0.9  # spin 0: the loop sleeps to each tick, in the driver
        assert h["stall_clusters"] <= m["deadline_misses"] and (h["stall_clusters"] == 0) == (m["deadline_misses"] == 0)
        assert h["likely_cause"] is None or isinstance(h["likely_cause"], str)
    assert p.metrics["actuation_delay_p50_s"] is not None and 0 <= p.metrics["actuation_delay_p50_s"] < 0.05
    # the verdict last: only it depends on the loops keeping time
    if not (p.metrics["stabilized"] and c.metrics["stabilized"]):
        skip_if_the_host_starved([p.metrics, c.metrics])
    assert p.metrics["stabilized"] and c.metrics["stabilized"]
    # the controller's view: it measured the angle the plant had (quantised to the encoder's counts)
    lsb = 2 * math.pi / sc["sensor.encoder_cpr"]
    assert np.nanmax(np.abs(c.columns["phi_meas"][-1000:])) < 0.05 + lsb


def test_command_is_applied_at_its_arrival_not_at_the_next_tick(fmu_path, fine_switching):
    """A ForceCommand sent between two 50 ms sensor ticks changes the FMU input at its reception timestamp: the
    trajectory matches the reference model with the force switched then, not at the next tick."""
    sc = load_scenario(None, ["plant.start=immediately", "plant.phi0=0.0", "sensor.period_s=0.05",
                              "controller.timeout_s=0.2", "actuator.watchdog_s=1.0", "run.duration_s=0.4",
                              "run.spin_s=0", "run.rt_priority=0"])
    layout = FrameLayout.load(codec_config(sc))
    channel = _channel()
    results = {}
    with can.Bus(interface="virtual", channel=channel) as plant_bus, \
            can.Bus(interface="virtual", channel=channel) as tx_bus, \
            can.Bus(interface="virtual", channel=channel) as listener:
        node = threading.Thread(target=lambda: results.setdefault("p", run_plant_node(sc, plant_bus,
                                                                                     fmu_path=fmu_path)))
        node.start()
        first = listener.recv(5.0)  # the plant's first EncoderAngle, sent at its schedule time 0
        assert first is not None
        while time.time() < first.timestamp + 0.125:  # between the ticks at 0.1 and 0.15 s
            time.sleep(1e-3)
        tx_bus.send(can.Message(arbitration_id=layout.force_id, data=ForceTx(layout).pack(5.0, MODE_RUN),
                                is_extended_id=False))
        while (msg := listener.recv(2.0)) is not None and msg.arbitration_id != layout.force_id:
            pass
        assert msg is not None
        node.join(timeout=30)
    p = results["p"]
    t_rx = msg.timestamp - p.metrics["started_unix_s"]  # the frame's own reception timestamp, schedule time
    assert 0.1 < t_rx < 0.15
    (i,) = np.flatnonzero(p.inputs["u"] == 5.0)[:1]
    t_applied = p.inputs["t"][i]
    assert t_applied == pytest.approx(t_rx, abs=2e-3)  # the virtual bus stamps at send, the node at recv
    assert abs(t_applied - 0.15) > 0.01

    params, start = plant_params_and_start(sc)
    ref = reference_params(sc)

    def reference(t_switch: float) -> float:
        state = (start["x0"], start["x_dot0"], start["phi0"], start["phi_dot0"])
        edges = sorted({0.05 * k for k in range(9)} | {t_switch})
        for a, b in zip(edges, edges[1:]):
            state = rk4_step(state, 5.0 if a >= t_switch - 1e-12 else 0.0, 0.0, b - a, ref)
        return state[0]

    x_end = p.columns["x"][-1]
    assert p.columns["t"][-1] == pytest.approx(0.4)
    assert x_end == pytest.approx(reference(t_applied), rel=1e-9, abs=1e-12)
    assert abs(x_end - reference(0.15)) > 0.01  # what applying it at the next tick would have given


def test_plant_reports_the_real_end_stop(fmu_path, fine_switching):
    """EncoderAngle's EndStop bit (decoded with cantools from the DBC) is set while the cart rests against the
    end stop: a constant 20 N command pushes it there from x = 0."""
    sc = load_scenario(None, ["plant.track_limit=0.05", "plant.phi0=0.0", "actuator.watchdog_s=1.0",
                              "run.duration_s=0.3", "run.spin_s=0", "run.rt_priority=0"])
    layout = FrameLayout.load(codec_config(sc))
    db = cantools.database.load_file("bus/cartpole.dbc")
    channel = _channel()
    results = {}
    with can.Bus(interface="virtual", channel=channel) as plant_bus, \
            can.Bus(interface="virtual", channel=channel) as tx_bus, \
            can.Bus(interface="virtual", channel=channel) as listener:
        node = threading.Thread(target=lambda: results.setdefault("p", run_plant_node(sc, plant_bus,
                                                                                     fmu_path=fmu_path)))
        node.start()
        assert listener.recv(5.0) is not None  # the plant is waiting: command it
        tx_bus.send(can.Message(arbitration_id=layout.force_id, data=ForceTx(layout).pack(20.0, MODE_RUN),
                                is_extended_id=False))
        node.join(timeout=30)
        frames = []
        while (msg := listener.recv(0)) is not None:
            if msg.arbitration_id == layout.encoder_id:
                frames.append(msg)
    res = results["p"]
    x = res.columns["x"]
    stops = np.array([db.decode_message(f.arbitration_id, f.data)["EndStop"] for f in frames[-x.size:]])
    assert stops[0] == 0 and stops[-1] == 1  # free at the start, resting against the stop at the end
    assert np.all(x[stops == 1] == pytest.approx(0.05, abs=1e-9))
    assert np.all(x[stops == 0] < 0.05)


def test_plant_gives_up_without_a_controller(fmu_path, tmp_path):
    sc = load_scenario(None, ["run.wait_s=0.2", "run.rt_priority=0"])
    with can.Bus(interface="virtual", channel=_channel()) as bus:
        with pytest.raises(HilError, match=r"plant node: no valid ForceCommand within run.wait_s = 0.2 s"):
            run_plant_node(sc, bus, out_dir=tmp_path, fmu_path=fmu_path)
    assert (tmp_path / "scenario.toml").exists() and not (tmp_path / "metrics.json").exists()
    with can.BLFReader(str(tmp_path / "can.blf")) as reader:  # the frames it sent while waiting
        assert 150 < sum(1 for _ in reader) < 260


def test_virtual_interface_across_processes_is_refused(capsys):
    from hil.cli.main import main

    assert main(["plant", "--set", "run.duration_s=1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: scenario key 'bus.interface' ('virtual')")
    assert all(word in err[0] for word in ("udp_multicast", "socketcan", "vcan0", "real adapter"))


def test_ctrl_c_mid_run_leaves_readable_files(fmu_path, tmp_path):
    out = tmp_path / "interrupted"
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "run", "--out", str(out),
                             "--set", "run.duration_s=600", "--set", "run.progress=false"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    blf = out / "can.blf"
    # well into the loop: its frames are reaching the CAN log (the writer streams them, about 500 kB/s)
    while not (blf.exists() and blf.stat().st_size > 50_000) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["interrupted"] is True and 0.0 < metrics["sim_time_s"] < 600.0
    assert f"interrupted at t = {metrics['sim_time_s']:.3f} s" in stdout
    assert stdout.startswith("run defaults: law integrated, observer hoicd, lockstep, bus channel model")
    assert "lateness" not in stdout and "deadline" not in stdout  # lockstep has no deadlines
    trace = read_trace(out / "trace.csv")
    assert trace["t"].size == metrics["controller_ticks"] > 100
    with can.BLFReader(str(out / "can.blf")) as reader:
        assert sum(1 for _ in reader) > 100
    res = subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(out / "recording.rrd")],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]


def test_realtime_run_on_a_configured_bus_puts_both_nodes_on_it(fmu_path, tmp_path):
    """run.mode=realtime with a bus channel: frames go through python-can as on vcan0, wall-clock stamped;
    a ForceCommand is applied when it arrives, not at the next tick."""
    from hil.rig.master import run_scenario

    sc = load_scenario(None, ["run.mode=realtime", "run.duration_s=2", "run.progress=false",
                              "bus.interface=virtual", "bus.channel=rt-test"])
    r = run_scenario(sc, tmp_path, fmu_path=fmu_path)
    m = r.metrics
    assert m["controller_ticks"] == 2000 and not m["fell"]
    assert m["frames_delivered"] >= 0.99 * m["frames_sent"] and 0.15 < m["bus_load"] < 0.25
    assert 0.0 <= m["latency_mean_s"] < 1e-3
    assert m["actuation_delay_p50_s"] is not None and m["actuation_delay_p50_s"] < 5e-3
    # commands change the FMU input when they arrive after a controller tick (at k + 0.5 ms), not at the next
    # sensor sample (at k ms), where a loop that only polls at its ticks would apply them
    t_in = r.inputs["t"][1:]
    on_sample = np.abs(t_in * 1000 - np.round(t_in * 1000)) < 1e-6
    assert t_in.size > 500 and on_sample.mean() < 0.1
    with can.BLFReader(str(tmp_path / "can.blf")) as reader:
        frames = list(reader)
    assert len(frames) > 3000 and frames[0].timestamp > 1e9  # epoch seconds, not simulation time
    assert {f.arbitration_id for f in frames if f.is_rx} == {0x100}


def test_fault_injection_is_refused_on_a_real_bus(fmu_path):
    from hil.errors import ConfigError
    from hil.rig.master import run_scenario

    sc = load_scenario(None, ["run.mode=realtime", "bus.channel=rt-test2", "bus.drop_rate=0.1"])
    with pytest.raises(ConfigError, match="'bus.drop_rate' .* needs the channel model"):
        run_scenario(sc, None, fmu_path=fmu_path)


def test_realtime_section_sets_and_restores_scheduling_or_reports_the_refusal(monkeypatch):
    import gc

    from hil.realtime import rt

    before = (os.sched_getscheduler(0), os.sched_getaffinity(0), sys.getswitchinterval(), gc.isenabled())
    cpu = rt.pick_cpu(-1)
    with rt.realtime_section(cpu, 10) as report:
        assert not gc.isenabled() and sys.getswitchinterval() == pytest.approx(rt.SWITCH_INTERVAL_S)
        if "scheduler_refused" not in report:
            assert os.sched_getscheduler(0) == os.SCHED_FIFO and report["scheduler"] == "SCHED_FIFO 10"
        if "cpu_refused" not in report:
            assert os.sched_getaffinity(0) == {cpu} and report["cpu"] == cpu
    assert (os.sched_getscheduler(0), os.sched_getaffinity(0), sys.getswitchinterval(), gc.isenabled()) == before

    def refuse(*args):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(os, "sched_setaffinity", refuse)
    with rt.realtime_section(cpu, 50) as report:
        assert report["scheduler"] == "normal"
    assert rt.refusals(report) == [f"pinning to CPU {cpu} refused: Operation not permitted",
                                   "SCHED_FIFO 50 refused: Operation not permitted"]


def test_controller_side_is_not_stabilized_when_the_frames_stop(tmp_path, fine_switching):
    """The firmware holds the last measured angle when the plant goes quiet: the held value looks perfectly still,
    but the controller side saw nothing for the last second, so its verdict is not 'stabilized'."""
    from bus.codec import EncoderTx
    from controller.firmware import STATE_RUN, STATE_SAFE
    from controller.metrics import is_stabilized

    sc = load_scenario(None, ["run.duration_s=2.5", "run.spin_s=0", "run.rt_priority=0", "controller.timeout_s=0.2"])
    layout = FrameLayout.load(codec_config(sc))
    channel = _channel()
    with can.Bus(interface="virtual", channel=channel) as plant_bus, \
            _ListeningBus(channel=channel) as ctrl_bus:
        def plant() -> None:  # from the node's first listen: an upright, still pendulum for 1 s, then nothing
            tx = EncoderTx(layout)
            if not ctrl_bus.listening.wait(60):
                return  # the node never listened: it fails on its own (no valid EncoderAngle frame)
            t0 = time.perf_counter()
            while time.perf_counter() - t0 < 1.0:
                plant_bus.send(can.Message(arbitration_id=layout.encoder_id, data=tx.pack(0.0, 0.0),
                                           is_extended_id=False))
                time.sleep(1e-3)

        feeder = threading.Thread(target=plant)
        feeder.start()
        res = run_controller_node(sc, ctrl_bus, out_dir=tmp_path / "controller")
        feeder.join(timeout=30)
    a, m = res.columns, res.metrics
    assert np.any(a["state"] == STATE_RUN) and a["state"][-1] == STATE_SAFE and m["safe_entries"] >= 1
    assert is_stabilized(a["t"], a["phi_meas"])  # the held measurement alone would pass
    assert m["stabilized"] is False
    assert json.loads((tmp_path / "controller" / "metrics.json").read_text())["stabilized"] is False
