"""The HIL rig end to end: the default run, its files, the plant inside it, determinism, faults, latency."""
from __future__ import annotations

import json
import math
import subprocess
import sys

import can
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from hil.outputs.recorder import TRACE_COLUMNS, read_trace
from hil.rig.master import run_scenario
from hil.rig.scenario import load_scenario
from plant_fmu.reference import PlantParams, derivatives


@pytest.fixture(scope="module")
def default_run(fmu_path, tmp_path_factory):
    out = tmp_path_factory.mktemp("default-run")
    sc = load_scenario(None, ["run.progress=false"])
    return run_scenario(sc, out, fmu_path=fmu_path)


def _short(fmu_path, *overrides, duration=2.0, out=None, record=False):
    sc = load_scenario(None, ["run.progress=false", f"run.duration_s={duration}", *overrides])
    return run_scenario(sc, out, record=record, fmu_path=fmu_path)


def test_default_run_stabilises_and_writes_every_file(default_run):
    m, out = default_run.metrics, default_run.out_dir
    assert m["stabilized"] and m["final_abs_phi_rad"] < 0.01
    for name in ("recording.rrd", "can.blf", "cartpole.dbc", "trace.csv", "metrics.json", "scenario.toml"):
        assert (out / name).stat().st_size > 0, name
    on_disk = json.loads((out / "metrics.json").read_text())
    for key in ("stabilized", "settling_time_x_s", "settling_time_phi_s", "overshoot_x_m", "undershoot_phi_rad",
                "final_abs_phi_rad", "observer_rms_error", "observer_max_error", "frames_sent",
                "frames_delivered", "frames_dropped", "frames_rejected", "bus_load", "latency_mean_s",
                "latency_max_s", "sim_time_s", "wall_time_s", "real_time_factor", "deadline_misses"):
        assert key in on_disk, key
    assert load_scenario(out / "scenario.toml").as_dict() == load_scenario(None, ["run.progress=false"]).as_dict()


def test_trace_has_one_row_per_controller_tick(default_run):
    trace = read_trace(default_run.out_dir / "trace.csv")
    assert tuple(trace) == TRACE_COLUMNS
    assert trace["t"].size == 10_000  # 10 s at 1 kHz
    assert np.allclose(np.diff(trace["t"]), 1e-3, atol=1e-12)
    assert np.array_equal(trace["phi"], default_run.trace["phi"])


def test_blf_holds_the_frames_the_metrics_count(default_run):
    m = default_run.metrics
    with can.BLFReader(str(default_run.out_dir / "can.blf")) as reader:
        frames = [msg for msg in reader if not msg.is_error_frame]
    rx = [f for f in frames if f.is_rx]
    tx = [f for f in frames if not f.is_rx]
    # The log is the controller's view: EncoderAngle received, ForceCommand and heartbeat sent.
    assert {f.arbitration_id for f in rx} == {0x100}
    assert {f.arbitration_id for f in tx} == {0x110, 0x200}
    assert len(tx) == 10_000 + 100  # a command per tick, a heartbeat every 100 ms
    delivered_to_plant = len(tx) - sum(1 for f in tx if f.timestamp > 10.0 - 1e-3)
    assert len(rx) + delivered_to_plant <= m["frames_delivered"] <= len(rx) + len(tx)
    assert m["frames_sent"] - m["frames_delivered"] <= 2  # in flight at the end; nothing dropped
    assert all(0.0 <= f.timestamp <= 10.0 for f in frames)
    assert 0.15 < m["bus_load"] < 0.25


def test_the_run_dbc_decodes_the_log(fmu_path, tmp_path):
    """With a non-default scaling the DBC written with the run (not the shipped one) decodes its frames."""
    import cantools

    sc = load_scenario("hard", ["run.progress=false", "run.duration_s=0.5"])
    r = run_scenario(sc, tmp_path, fmu_path=fmu_path)
    db = cantools.database.load_file(str(tmp_path / "cartpole.dbc"))
    with can.BLFReader(str(tmp_path / "can.blf")) as reader:
        first = next(m for m in reader if m.arbitration_id == 0x100 and m.is_rx and m.dlc == 7)
    phi = db.decode_message(0x100, first.data)["PhiAngle"]
    first_seen = r.trace["phi_meas"][np.flatnonzero(r.trace["phi_meas"])[0]]  # 2 ms latency: not at tick 0
    assert phi == pytest.approx(first_seen, abs=1e-12)  # 1024 counts/rev, as the firmware saw it
    assert abs(phi - math.pi / 9) <= math.pi / 1024


def test_recording_is_a_valid_rrd(default_run):
    res = subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(default_run.out_dir / "recording.rrd")],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "verified without error" in (res.stdout + res.stderr)


def test_recording_holds_every_series_and_a_blueprint(default_run):
    from rerun.chunk import RrdReader

    reader = RrdReader(str(default_run.out_dir / "recording.rrd"))
    assert len(reader.recordings()) == 1 and len(reader.blueprints()) == 1
    summary = str(reader.store().summary())
    for entity in ("/angle/true", "/angle/measured", "/angular_velocity/true", "/angular_velocity/estimated",
                   "/cart/x", "/cart/x_dot", "/force/commanded", "/force/applied", "/force/disturbance",
                   "/bus/frames_sent", "/bus/frames_delivered", "/bus/frames_dropped", "/bus/frames_rejected",
                   "/firmware/state"):
        assert f"{entity} rows=10000 static=False timelines=['sim_time']" in summary, entity
    assert f"/bus/latency_us rows={default_run.metrics['frames_delivered']} " in summary
    assert "/animation/cart rows=500 " in summary and "/animation/pole rows=500 " in summary  # 50 fps


def test_plant_states_follow_the_plant_equations_with_the_applied_force(default_run):
    """Integrate the reference model from each logged state with the logged inputs: the FMU is in the loop."""
    tr, inp = default_run.trace, default_run.inputs
    p = PlantParams()
    ticks = list(range(0, 300)) + list(range(300, 9_999, 97))  # the transient densely, then a sample
    worst = 0.0
    for k in ticks:
        t0, t1 = tr["t"][k], tr["t"][k + 1]
        y = np.array([tr["x"][k], tr["x_dot"][k], tr["phi"][k], tr["phi_dot"][k]])
        j = np.searchsorted(inp["t"], t0, side="right") - 1
        bounds = [t0] + [t for t in inp["t"][j + 1:] if t < t1][:8] + [t1]
        for a, b in zip(bounds[:-1], bounds[1:]):
            i = np.searchsorted(inp["t"], a, side="right") - 1
            u, d = inp["u"][i], inp["d"][i]
            sol = solve_ivp(lambda t, s: derivatives(*s, u, d, p), (a, b), y, method="DOP853",
                            rtol=1e-12, atol=1e-12)
            y = sol.y[:, -1]
        logged = np.array([tr["x"][k + 1], tr["x_dot"][k + 1], tr["phi"][k + 1], tr["phi_dot"][k + 1]])
        worst = max(worst, float(np.max(np.abs(y - logged))))
    assert worst < 1e-8  # RK4 at <= 1 ms steps on this smooth model: ~1e-12 per tick


def test_same_seed_same_trace_different_seed_with_jitter_differs(fmu_path, tmp_path):
    jitter = ["bus.jitter_s=0.0002", "bus.drop_rate=0.01"]
    a = _short(fmu_path, *jitter, "run.seed=1", out=tmp_path / "a", duration=1.0)
    b = _short(fmu_path, *jitter, "run.seed=1", out=tmp_path / "b", duration=1.0)
    c = _short(fmu_path, *jitter, "run.seed=2", out=tmp_path / "c", duration=1.0)
    ta, tb, tc = ((r.out_dir / "trace.csv").read_bytes() for r in (a, b, c))
    assert ta == tb
    assert ta != tc


@pytest.mark.parametrize("law", ["lqr", "ts", "integrated", "ref11"])
@pytest.mark.parametrize("observer", ["none", "hoicd", "eso"])
def test_every_law_and_observer_runs(fmu_path, law, observer):
    r = _short(fmu_path, f"controller.law={law}", f"controller.observer={observer}", duration=3.0)
    m = r.metrics
    assert m["controller_ticks"] == 3000 and not m["fell"]
    assert abs(r.trace["phi"][-1]) < 0.1  # pendulum caught and coming back after 3 s
    if observer == "none":
        assert m["observer_rms_error"] == 0.0
    else:
        assert 0.0 < m["observer_rms_error"] < 5.0


def test_hard_scenario_runs_and_shows_its_losses(fmu_path, tmp_path):
    sc = load_scenario("hard", ["run.progress=false", "run.duration_s=5"])
    m = run_scenario(sc, tmp_path, fmu_path=fmu_path).metrics
    sent = m["frames_sent"]
    assert 0.005 * sent < m["frames_dropped"] < 0.05 * sent  # 1% independent loss plus bursts and abandons
    assert m["frames_rejected"] > 0 and m["frames_corrupted"] > 0 and m["retransmissions"] > 0
    assert m["latency_mean_s"] > 2e-3  # 2 ms driver latency plus frame time at 500 kbit/s
    assert m["firmware"]["crc_errors"] > 0


def test_latency_degrades_and_then_destabilises(fmu_path):
    """Latency is injected by the channel model; the loop must notice it, and a large one must break it."""
    def run(latency):
        return _short(fmu_path, f"bus.latency_s={latency}", "bus.jitter_s=0", duration=8.0).metrics

    small, medium, large = run(50e-6), run(10e-3), run(60e-3)
    assert small["stabilized"] and medium["stabilized"]
    assert abs(medium["undershoot_phi_rad"]) > abs(small["undershoot_phi_rad"])  # a slower loop swings further
    assert medium["latency_mean_s"] == pytest.approx(10e-3 + 111e-6, abs=30e-6)
    assert not large["stabilized"]


def test_disturbance_enters_the_cart_force(fmu_path):
    r = _short(fmu_path, "disturbance.kind=white", "disturbance.power=0.01", "disturbance.sample_s=0.01",
               duration=4.0)
    d = r.trace["d"]
    held = d[::10]  # 10 ms samples, 1 ms ticks
    assert np.std(held) == pytest.approx(1.0, rel=0.25)  # variance = power / sample time = 1 N^2
    assert not r.metrics["fell"]


def test_realtime_mode_paces_to_the_wall_clock(fmu_path):
    r = _short(fmu_path, "run.mode=realtime", duration=1.0)
    m = r.metrics
    assert m["controller_ticks"] == 1000
    # paced, never ahead of the wall clock however busy the machine is (a slow machine only lowers the factor)
    assert 0.0 < m["real_time_factor"] <= 1.0 + 1e-3
    assert m["wall_time_s"] >= m["sim_time_s"] - 1e-3
    assert 0.0 <= m["lateness_p50_s"] <= m["lateness_p99_s"] <= m["lateness_max_s"]


def test_bad_input_is_refused_before_anything_runs(cli, tmp_path):
    out = tmp_path / "never"
    res = subprocess.run([sys.executable, "-m", "hil.cli", "run", "--set", "bus.drop_rate=2", "--out", str(out)],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert res.stderr.strip() == "error: scenario key 'bus.drop_rate' must be in [0, 1], got 2"
    assert not out.exists()
    bad = tmp_path / "gains.json"
    bad.write_text('{"lqr": {"K": [1, 2]}}')
    res = cli("run", "--set", f"controller.gains={bad}", "--out", str(out))
    assert res.returncode == 2 and len(res.stderr.splitlines()) == 1
    assert res.stderr.startswith("error: scenario key 'controller.gains': gains file") and "'lqr.K'" in res.stderr
    assert not out.exists()


def test_a_finished_run_is_not_overwritten(cli, default_run):
    before = (default_run.out_dir / "metrics.json").read_bytes()
    res = cli("run", "--out", str(default_run.out_dir))
    assert res.returncode == 2 and "already holds a run" in res.stderr
    assert (default_run.out_dir / "metrics.json").read_bytes() == before


def test_view_command_points_at_the_recording(cli, default_run):
    res = subprocess.run([sys.executable, "-m", "hil.cli", "view", "--print-command", str(default_run.out_dir)],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and res.stdout.strip().endswith("recording.rrd")
    res = cli("view", "/nonexistent")
    assert res.returncode == 2 and res.stderr.startswith("error: no recording at")


def test_bench_rig_help(cli):
    """In this process (tests/test_startup.py runs a benchmark's --help in a fresh interpreter)."""
    res = cli("bench", "rig", "--help")
    assert res.returncode == 0 and "--realtime-s" in res.stdout


def test_stabilised_means_small_final_angle(default_run):
    phi = default_run.trace["phi"]
    assert np.max(np.abs(phi[-1000:])) < 0.01
    assert math.isclose(default_run.metrics["final_abs_phi_rad"], abs(phi[-1]))


def test_cart_velocity_estimator_is_selectable(fmu_path):
    """The firmware's x_dot estimate: a differentiator (lags, smooth) or a backward difference (noisy)."""
    runs = {cv: _short(fmu_path, f"controller.cart_velocity={cv}", duration=2.0) for cv in ("hoicd", "difference")}
    err = {cv: r.trace["x_dot_hat"] - r.trace["x_dot"] for cv, r in runs.items()}
    # a backward difference of 0.1 mm counts at 1 kHz jumps by 0.1 m/s steps; the differentiator smooths them
    late = slice(1000, None)
    assert np.std(np.diff(err["difference"][late])) > 5 * np.std(np.diff(err["hoicd"][late]))
    assert all(not r.metrics["fell"] for r in runs.values())
