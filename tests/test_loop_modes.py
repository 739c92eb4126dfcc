"""One event loop in both modes: a real-time run is the lockstep schedule paced to the wall clock, so it
leaves the same trace byte for byte; the real-time timing figures are computed in one place."""
from __future__ import annotations

import gc
import json

import numpy as np
import pytest

from hil.realtime import rt
from hil.rig import master
from hil.rig.master import run_scenario
from hil.rig.scenario import load_scenario

# what a run's schedule decides (not the wall clock): equal in both modes
SCHEDULE_KEYS = ("controller_ticks", "frames_sent", "frames_delivered", "frames_dropped", "frames_rejected",
                 "frames_corrupted", "retransmissions", "watchdog_trips", "stabilized", "final_abs_phi_rad",
                 "latency_mean_s", "latency_max_s", "bus_load", "firmware")
LATENESS_KEYS = {"deadline_misses", "late_fraction_0p5ms", "lateness_p50_s", "lateness_p99_s", "lateness_max_s"}


def _both_modes(fmu_path, tmp_path, name, overrides):
    out = {}
    for mode in ("lockstep", "realtime"):
        sc = load_scenario(name, ["run.progress=false", "record.rerun=false", f"run.mode={mode}", *overrides])
        out[mode] = run_scenario(sc, tmp_path / mode, fmu_path=fmu_path)
    return out


def _assert_same_run(runs, tmp_path):
    ls, rt_run = runs["lockstep"], runs["realtime"]
    assert (tmp_path / "lockstep" / "trace.csv").read_bytes() == (tmp_path / "realtime" / "trace.csv").read_bytes()
    for key in SCHEDULE_KEYS:
        assert rt_run.metrics[key] == ls.metrics[key], key
    for key in ("t", "u", "d"):  # every change of the FMU inputs, at the same times
        np.testing.assert_array_equal(rt_run.inputs[key], ls.inputs[key])
    # lockstep has no deadlines: no lateness keys but deadline_misses 0; real time writes them all
    lockstep_metrics = json.loads((tmp_path / "lockstep" / "metrics.json").read_text())
    realtime_metrics = json.loads((tmp_path / "realtime" / "metrics.json").read_text())
    assert LATENESS_KEYS & set(lockstep_metrics) == {"deadline_misses"} and lockstep_metrics["deadline_misses"] == 0
    assert LATENESS_KEYS <= set(realtime_metrics)
    assert realtime_metrics["controller_ticks"] == lockstep_metrics["controller_ticks"]


def test_a_realtime_run_leaves_the_lockstep_trace_byte_for_byte(fmu_path, tmp_path):
    runs = _both_modes(fmu_path, tmp_path, None, ["run.duration_s=3"])
    _assert_same_run(runs, tmp_path)
    assert runs["lockstep"].metrics["controller_ticks"] == 3000


@pytest.mark.slow
def test_a_realtime_run_of_the_hard_link_with_noise_leaves_the_lockstep_trace(fmu_path, tmp_path):
    # losses, bit errors, retransmissions, jitter and a white disturbance: every kind of event of the schedule
    runs = _both_modes(fmu_path, tmp_path, "hard", ["run.duration_s=5", "disturbance.kind=white"])
    _assert_same_run(runs, tmp_path)
    m = runs["lockstep"].metrics
    assert m["frames_dropped"] > 0 and m["retransmissions"] > 0 and m["frames_rejected"] > 0


def test_lateness_metrics_count_misses_over_half_a_millisecond_and_write_every_key_when_empty():
    late = [0.1e-3, 0.6e-3, 0.5e-3, 2e-3]  # 0.5 ms exactly is on time
    m = rt.lateness_metrics(late)
    assert m["deadline_misses"] == 2 and m["late_fraction_0p5ms"] == 0.5
    # linear interpolation between order statistics (sorted: 0.1, 0.5, 0.6, 2.0 ms): rank 0.5 * 3 and 0.99 * 3
    assert m["lateness_p50_s"] == pytest.approx(0.55e-3, rel=1e-12)
    assert m["lateness_p99_s"] == pytest.approx(0.6e-3 + 0.97 * 1.4e-3, rel=1e-12)
    assert m["lateness_max_s"] == 2e-3
    assert rt.lateness_metrics([]) == {"deadline_misses": 0, "late_fraction_0p5ms": None, "lateness_p50_s": None,
                                       "lateness_p99_s": None, "lateness_max_s": None}
    assert set(m) == LATENESS_KEYS


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_the_collector_is_frozen_and_disabled_once_around_the_loop(mode, monkeypatch):
    freezes = []
    real_freeze = gc.freeze
    monkeypatch.setattr(gc, "freeze", lambda: (freezes.append(1), real_freeze()))
    sc = load_scenario(None, [f"run.mode={mode}", "run.rt_priority=0", "run.idle_latency_us=-1"])
    assert gc.isenabled()
    with master._loop_section(sc):
        assert not gc.isenabled()
    assert len(freezes) == 1
    assert gc.isenabled()
