"""A real-time run's outputs streamed through the writer process (hil.realtime.writer) equal those written at
once after a run: trace.csv byte for byte as recorder.write_trace writes it, every series of the recording as
rerun's reader returns it against the whole-run computation (recorder.series_values), the spooled series value
for value."""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pytest
from rerun.chunk import RrdReader

from hil.outputs import files
from hil.outputs.recorder import (
    LATENCY,
    ROW_COLUMNS,
    SERIES,
    can_node_series,
    series_values,
    time_ns,
    write_trace,
)
from hil.realtime.writer import LogWriterProcess
from hil.outputs.recorder import RunBuffers
from hil.rig.master import Rig, _Loop
from hil.rig.scenario import load_scenario


class _Run:
    """A run's columns, delivered frames and CAN nodes' history."""

    def __init__(self, fmu_path: Path) -> None:
        sc = load_scenario("hard", ["run.progress=false", "run.duration_s=2", "controller.timeout_s=0.002",
                                    "bus.log_format=none", "record.rerun=false"])
        rig = Rig(sc, fmu_path=fmu_path)
        buffers = RunBuffers()
        loop = _Loop(rig, buffers, None, progress=False)
        try:
            loop.run()
            stats = loop.stats()
        finally:
            rig.close()
        self.trace = buffers.arrays()
        self.frame_t = np.asarray(buffers.frame_t, dtype=float)
        self.frame_latency = np.asarray(buffers.frame_latency, dtype=float)
        self.history = stats["can_error_history"]
        assert stats["frames_dropped"] > 0 and stats["firmware"]["timeouts"] > 0


@pytest.fixture(scope="module")
def lockstep(fmu_path):
    """A 2 s run that drops, rejects and corrupts frames and times out into SAFE (the `hard` scenario)."""
    return _Run(fmu_path)


def _stream(r, out: Path) -> LogWriterProcess:
    """Feed the run's rows and frames to a writer process as a loop would, over about 1.5 s (several chunks)."""
    for name in ("trace.csv", "recording.rrd"):
        files.create_new(out / name)
    w = LogWriterProcess(None, trace=out / "trace.csv", spool=True,
                         recording={"path": str(out / "recording.rrd"), "pole_length": 1.0,
                                    "recording_name": "streamed", "period_s": 1e-3})
    rows, f_t, f_lat = w.stream("rows"), w.stream("frame_t"), w.stream("frame_latency")
    table = np.column_stack([r.trace[c] for c in ROW_COLUMNS])
    ft, fl = r.frame_t, r.frame_latency
    j = 0
    for i, row in enumerate(table):
        while j < ft.size and ft[j] <= row[0]:  # the frames delivered up to this tick, before its row
            f_t.append(float(ft[j]))
            f_lat.append(float(fl[j]))
            j += 1
        rows.extend(tuple(float(v) for v in row))
        if i % 500 == 499:
            time.sleep(0.3)
    while j < ft.size:
        f_t.append(float(ft[j]))
        f_lat.append(float(fl[j]))
        j += 1
    w.finish(r.history)
    w.stop()
    return w


@pytest.fixture(scope="module")
def streamed(lockstep, tmp_path_factory):
    out = tmp_path_factory.mktemp("streamed")
    w = _stream(lockstep, out)
    yield w, out
    w.remove_spool()


def test_trace_is_the_bytes_of_one_written_at_once(lockstep, streamed, tmp_path):
    w, out = streamed
    write_trace(tmp_path / "reference.csv", lockstep.trace)
    assert (out / "trace.csv").read_bytes() == (tmp_path / "reference.csv").read_bytes()
    assert w.result["rows"] == lockstep.trace["t"].size and w.stream_overflows == 0


def test_spooled_series_are_the_values_sent(lockstep, streamed):
    w, _ = streamed
    table = np.column_stack([lockstep.trace[c] for c in ROW_COLUMNS])
    assert np.array_equal(w.spooled("rows"), table, equal_nan=True)
    assert np.array_equal(w.spooled("frame_t"), np.asarray(lockstep.frame_t))
    assert np.array_equal(w.spooled("frame_latency"), np.asarray(lockstep.frame_latency))
    assert w.spooled("lateness").size == 0


def _read(reader, entity: str) -> tuple[np.ndarray, np.ndarray]:
    col = f"{entity}:Scalars:scalars"
    table = reader.select("sim_time", col).to_arrow_table()
    table = table.filter(pc.invert(pc.is_null(table[col])))
    return table["sim_time"].cast("int64").to_numpy(), np.array([v[0] for v in table[col].to_pylist()])


def test_recording_holds_every_series_of_the_whole_run(lockstep, streamed):
    _, out = streamed
    subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(out / "recording.rrd")], check=True,
                   capture_output=True)
    t = lockstep.trace["t"]
    reader = RrdReader(str(out / "recording.rrd")).stream().collect().reader("sim_time")
    for s in SERIES:
        ns, v = _read(reader, s.entity)
        assert np.array_equal(ns, time_ns(t)), s.entity
        assert np.allclose(v, series_values(lockstep.trace, s.column), rtol=0, atol=1e-12, equal_nan=True), s.entity
    ns, v = _read(reader, LATENCY.entity)
    assert np.array_equal(ns, time_ns(np.asarray(lockstep.frame_t)))
    assert np.allclose(v, np.asarray(lockstep.frame_latency) * 1e6, rtol=1e-12)
    nodes = can_node_series(lockstep.history, t)
    assert nodes
    for s, expected in nodes:
        ns, v = _read(reader, s.entity)
        assert np.array_equal(ns, time_ns(t)) and np.array_equal(v, expected), s.entity
