"""The rig with the C firmware: the same trace.csv and CAN log as with the Python firmware, byte for byte.

The fast cases run the default scenario and `hard` for 2 s; the slow ones the full runs and every law x
observer combination, and the single-precision build's deviation from the double one.
"""
from __future__ import annotations

import numpy as np
import pytest

from controller.laws import LAWS, OBSERVERS
from hil.outputs.recorder import read_trace
from hil.rig.master import run_scenario
from hil.rig.scenario import load_scenario


def _run(fmu_path, out, scenario, firmware, *overrides):
    sc = load_scenario(scenario, ["run.progress=false", "record.rerun=false", f"controller.firmware={firmware}",
                                  *overrides])
    return run_scenario(sc, out, fmu_path=fmu_path)


def _assert_identical(fmu_path, tmp_path, scenario, *overrides):
    runs = {fw: _run(fmu_path, tmp_path / fw, scenario, fw, *overrides) for fw in ("python", "c")}
    log = "can.blf" if (tmp_path / "python" / "can.blf").exists() else "can.asc"
    for name in ("trace.csv", log):
        a, b = (tmp_path / "python" / name).read_bytes(), (tmp_path / "c" / name).read_bytes()
        assert len(a) > 1000 and a == b, f"{scenario} {overrides}: {name} differs"
    ma, mb = runs["python"].metrics, runs["c"].metrics
    for key in ("stabilized", "frames_sent", "frames_rejected", "firmware"):
        assert ma[key] == mb[key], key
    return runs


@pytest.mark.parametrize("scenario", [None, "hard"])
def test_short_runs_are_byte_identical(fmu_path, tmp_path, scenario):
    runs = _assert_identical(fmu_path, tmp_path, scenario, "run.duration_s=2.0")
    if scenario == "hard":  # the faults reach the firmware: the comparison covers its rejection paths
        fw = runs["c"].metrics["firmware"]
        assert fw["crc_errors"] + fw["counter_errors"] > 0


def test_a_run_that_trips_the_interlock_is_byte_identical(fmu_path, tmp_path):
    """Too little force to hold the pendulum: it falls, the interlock latches FAULT in both firmwares alike."""
    runs = _assert_identical(fmu_path, tmp_path, None, "run.duration_s=2.0", "actuator.u_max=2.0")
    fw = runs["c"].metrics["firmware"]
    assert fw["state"] == "fault" and fw["fault_reason"] == "phi" and fw["trips"] == 1


@pytest.mark.slow
@pytest.mark.parametrize("scenario", [None, "hard"])
def test_full_runs_are_byte_identical(fmu_path, tmp_path, scenario):
    _assert_identical(fmu_path, tmp_path, scenario)


@pytest.mark.slow
@pytest.mark.parametrize("observer", OBSERVERS)
@pytest.mark.parametrize("law", LAWS)
def test_every_law_and_observer_is_byte_identical(fmu_path, tmp_path, law, observer):
    _assert_identical(fmu_path, tmp_path, None, f"controller.law={law}", f"controller.observer={observer}")


@pytest.mark.slow
def test_single_precision_build_stabilises_close_to_the_double_build(fmu_path, tmp_path):
    """The float build meets the default scenario's expectation (stabilised, settling within 0.1 s of the
    double build's); the trajectories differ by a few encoder counts at most (quantisation amplifies the
    single-precision rounding once the pendulum sits in its limit cycle)."""
    dbl = _run(fmu_path, tmp_path / "c", None, "c")
    flt = _run(fmu_path, tmp_path / "f", None, "c-float")
    assert flt.metrics["stabilized"] and flt.metrics["final_abs_phi_rad"] < 0.01
    assert abs(flt.metrics["settling_time_phi_s"] - dbl.metrics["settling_time_phi_s"]) < 0.1
    a, b = read_trace(tmp_path / "c" / "trace.csv"), read_trace(tmp_path / "f" / "trace.csv")
    lsb = 2 * np.pi / 4096
    dev = {k: float(np.max(np.abs(np.asarray(a[k]) - np.asarray(b[k])))) for k in ("phi", "x", "u_cmd")}
    print(f"float vs double build, default scenario: max |d phi| {dev['phi']:.3g} rad "
          f"({dev['phi'] / lsb:.2f} counts), max |d x| {dev['x']:.3g} m, max |d u_cmd| {dev['u_cmd']:.3g} N")
    assert 0 < dev["phi"] < 5 * lsb and dev["x"] < 0.01 and dev["u_cmd"] < 5.0
