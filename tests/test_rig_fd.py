"""The rig on a CAN FD bus (bus.fd): FD frames on the channel model and in the logs, the run's DBC, the bus
load at two bit rates, the same control as on classical CAN, overload refused."""
from __future__ import annotations

import math

import can
import cantools
import pytest

from bus.timing import fd_frame_time_s, frame_bits
from hil.errors import ConfigError
from hil.outputs.recorder import read_trace
from hil.rig.master import run_scenario
from hil.rig.scenario import load_scenario


def _run(fmu_path, out, *overrides, duration=2.0):
    sc = load_scenario(None, ["run.progress=false", f"run.duration_s={duration}", "bus.jitter_s=0", *overrides])
    return run_scenario(sc, out, fmu_path=fmu_path)


@pytest.mark.parametrize("log_format", ["blf", "asc", "mf4"])
def test_an_fd_run_logs_fd_frames_and_its_dbc_says_fd(fmu_path, tmp_path, log_format):
    r = _run(fmu_path, tmp_path, "bus.fd=true", "bus.data_bitrate=5000000", f"bus.log_format={log_format}")
    m = r.metrics
    assert m["stabilized"] is True and m["frames_rejected"] == 0
    frames = [f for f in can.LogReader(str(tmp_path / f"can.{log_format}")) if not f.is_error_frame]
    assert len(frames) > 3000 and all(f.is_fd and f.bitrate_switch for f in frames)
    db = cantools.database.load_file(str(tmp_path / "cartpole.dbc"))
    assert all(msg.is_fd for msg in db.messages)
    assert db.dbc.attributes["BusType"].value == "CAN FD"
    decoded = db.decode_message(0x100, next(f for f in frames if f.arbitration_id == 0x100).data)
    assert decoded["PhiAngle"] == pytest.approx(math.pi / 9, abs=2 * math.pi / 4096)
    if log_format == "blf":
        # the bus load is the logged frames' time at the two bit rates (every frame is in the controller's
        # log but the last ones in flight)
        busy = sum(fd_frame_time_s(f.arbitration_id, bytes(f.data), 1_000_000, 5_000_000) for f in frames)
        assert m["bus_load"] * 2.0 == pytest.approx(busy, rel=2e-3)


def test_fd_gives_the_same_control_with_less_bus_time(fmu_path, tmp_path):
    classic = _run(fmu_path, tmp_path / "classic")
    fd = _run(fmu_path, tmp_path / "fd", "bus.fd=true", "bus.data_bitrate=8000000")
    assert fd.metrics["stabilized"] and classic.metrics["stabilized"]
    assert fd.metrics["bus_load"] < 0.8 * classic.metrics["bus_load"]
    assert fd.metrics["latency_mean_s"] < classic.metrics["latency_mean_s"]
    # the same payloads: the trajectories differ only by the shorter frame times (well within the loop's margins)
    a, b = read_trace(tmp_path / "classic" / "trace.csv"), read_trace(tmp_path / "fd" / "trace.csv")
    assert max(abs(x - y) for x, y in zip(a["phi"], b["phi"])) < 1e-3
    # and the classical run is untouched by the FD keys: the same bus load as its frames' exact bits give
    frames = [f for f in can.BLFReader(str(tmp_path / "classic" / "can.blf")) if not f.is_error_frame]
    assert not any(f.is_fd for f in frames)
    busy = sum(frame_bits(f.arbitration_id, bytes(f.data)) for f in frames) / 1e6
    assert classic.metrics["bus_load"] * 2.0 == pytest.approx(busy, rel=2e-3)


def test_fd_keys_are_checked_before_anything_runs():
    with pytest.raises(ConfigError, match=r"bus.data_bitrate.*500000.*at least bus.bitrate"):
        load_scenario(None, ["bus.fd=true", "bus.bitrate=1000000", "bus.data_bitrate=500000"])
    # a bus the frames overload is refused as on classical CAN, at the two bit rates
    from hil.rig.wiring import channel_config

    sc = load_scenario(None, ["bus.fd=true", "bus.bitrate=100000", "bus.data_bitrate=200000"])
    with pytest.raises(ConfigError, match=r"bus.bitrate.*data phase 200000.*overloads"):
        channel_config(sc)
    channel_config(load_scenario(None, ["bus.fd=true", "bus.bitrate=125000", "bus.data_bitrate=2000000"]))
