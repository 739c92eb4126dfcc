"""bus.log_format = "mf4": an ASAM MDF 4 bus log, read back by asammdf (with the run's DBC) and python-can."""
from __future__ import annotations

import can
import numpy as np
import pytest
from asammdf import MDF

from hil.rig.master import run_scenario
from hil.rig.scenario import load_scenario

DURATION = 1.0


def _run(fmu_path, out, fmt, *extra):
    sc = load_scenario(None, ["run.progress=false", f"run.duration_s={DURATION}", f"bus.log_format={fmt}", *extra])
    return run_scenario(sc, out, fmu_path=fmu_path)


@pytest.fixture(scope="module")
def mf4_run(fmu_path, tmp_path_factory):
    # a coarse encoder so that consecutive samples differ in counts and each value names its frame
    return _run(fmu_path, tmp_path_factory.mktemp("mf4"), "mf4", "sensor.encoder_cpr=1024", "run.seed=3",
                "bus.jitter_s=2e-5")


def test_asammdf_decodes_every_encoder_value_the_firmware_used(mf4_run):
    """Decoded with asammdf's bus logging and the run's DBC, the Rx EncoderAngle frames carry, at simulation
    times, exactly the phi_meas of every controller tick (the newest frame at or before the tick)."""
    out = mf4_run.out_dir
    with MDF(str(out / "can.mf4")) as mdf:
        decoded = mdf.extract_bus_logging({"CAN": [(str(out / "cartpole.dbc"), 0)]})
        phi = decoded.get("PhiAngle")
    t_frames, phi_frames = np.asarray(phi.timestamps), np.asarray(phi.samples, dtype=float)
    assert 0.0 < t_frames[0] < 1e-3 and t_frames[-1] <= DURATION  # simulation time, not the writer's clock
    assert np.all(np.diff(t_frames) > 0)
    tr = mf4_run.trace
    newest = np.searchsorted(t_frames, tr["t"], side="right") - 1  # deliveries come before a tick at the same t
    seen = newest >= 0
    assert np.all(tr["phi_meas"][~seen] == 0.0)  # before the first frame the firmware holds 0
    assert np.abs(phi_frames[newest[seen]] - tr["phi_meas"][seen]).max() <= 1e-12
    assert len(set(tr["phi_meas"][seen])) > 50  # the angle moved through many encoder counts


def test_mf4_holds_the_same_frames_as_the_blf_log(mf4_run, fmu_path, tmp_path):
    """The same scenario logged as BLF (python-can's BLF writer, an independent path) gives the same frames:
    times to the nanosecond, IDs, directions, payloads, channel 1 as both files store it (python-can's BLF
    reader counts channels from 0, its MF4 reader as stored); python-can's MF4Reader reads simulation time back."""
    blf_run = _run(fmu_path, tmp_path, "blf", "sensor.encoder_cpr=1024", "run.seed=3", "bus.jitter_s=2e-5")
    with can.BLFReader(str(blf_run.out_dir / "can.blf")) as r:
        blf = [m for m in r if not m.is_error_frame]
    with can.MF4Reader(str(mf4_run.out_dir / "can.mf4")) as r:
        mf4 = list(r)
    assert len(mf4) == len(blf) > 2000
    assert [(m.arbitration_id, m.is_rx, bytes(m.data), m.channel) for m in mf4] == \
           [(m.arbitration_id, m.is_rx, bytes(m.data), m.channel + 1) for m in blf]
    assert np.abs(np.array([m.timestamp for m in mf4]) - np.array([m.timestamp for m in blf])).max() < 1e-9


def test_mf4_is_a_scenario_choice():
    assert load_scenario(None, ["bus.log_format=mf4"])["bus.log_format"] == "mf4"
