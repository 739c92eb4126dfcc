"""A real-time run's outputs streamed through the writer process (hil.realtime.writer) equal those written at
once after a run: trace.csv byte for byte as recorder.write_trace writes it, every series of the recording as
rerun's reader returns it against the whole-run computation (recorder.series_values), the spooled series value
for value."""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import can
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
    read_trace,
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


def _read_all(path: Path, entities: list[str]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """entity -> (sim_time in ns, values) as rerun's dataframe reader returns them (one query for all)."""
    reader = RrdReader(str(path)).stream().collect().reader("sim_time")
    cols = [f"{e}:Scalars:scalars" for e in entities]
    table = reader.select("sim_time", *cols).to_arrow_table()
    ns = table["sim_time"].cast("int64").to_numpy()
    out = {}
    for e, col in zip(entities, cols):
        present = pc.invert(pc.is_null(table[col])).to_numpy(zero_copy_only=False)
        out[e] = ns[present], np.array([v[0] for v in table[col].filter(present).to_pylist()], dtype=float)
    return out


def test_recording_holds_every_series_of_the_whole_run(lockstep, streamed):
    _, out = streamed
    t = lockstep.trace["t"]
    nodes = can_node_series(lockstep.history, t)
    assert nodes
    got = _read_all(out / "recording.rrd", [s.entity for s in SERIES] + [LATENCY.entity] + [s.entity for s, _ in nodes])
    for s in SERIES:
        ns, v = got[s.entity]
        assert np.array_equal(ns, time_ns(t)), s.entity
        assert np.array_equal(v, series_values(lockstep.trace, s.column), equal_nan=True), s.entity
    ns, v = got[LATENCY.entity]
    assert np.array_equal(ns, time_ns(lockstep.frame_t))
    assert np.allclose(v, lockstep.frame_latency * 1e6, rtol=1e-12)
    for s, expected in nodes:
        ns, v = got[s.entity]
        assert np.array_equal(ns, time_ns(t)) and np.array_equal(v, expected), s.entity


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        out += [int(c) for c in (task / "children").read_text().split()]
    return out


def _last_t(trace: Path) -> float:
    lines = trace.read_bytes().splitlines()
    return float(lines[-1].split(b",")[0]) if len(lines) > 1 else -1.0


@pytest.mark.slow
def test_a_killed_real_time_run_leaves_its_trace_recording_and_log(tmp_path: Path) -> None:
    """SIGKILL at 10 s of a 20 s real-time run: the writer process finishes trace.csv (every tick to within the
    last second), recording.rrd (it verifies) and the CAN log; there is no metrics.json (the run did not end)."""
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli.main", "run", "--set", "run.mode=realtime",
                             "--set", "run.duration_s=20", "--set", "run.progress=false", "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    writers: list[int] = []
    try:
        deadline = time.time() + 60
        while time.time() < deadline and not (out / "trace.csv").exists():
            time.sleep(0.05)
        writers = _children(proc.pid)
        while time.time() < deadline and _last_t(out / "trace.csv") < 9.5:  # written every half second
            time.sleep(0.05)
        seen = _last_t(out / "trace.csv")
        assert 9.5 <= seen < 12 and proc.poll() is None, proc.stderr.read().decode() if proc.poll() else seen
        time.sleep(10.0 - seen + 0.25)  # the schedule's 10 s (the trace lags it by up to half a second)
        proc.kill()
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert writers
    for pid in writers:  # the writer sees the end of the pipe, finishes the files and exits
        end = time.time() + 30
        while time.time() < end and os.path.exists(f"/proc/{pid}") and \
                "zombie" not in Path(f"/proc/{pid}/status").read_text():
            time.sleep(0.05)
    trace = read_trace(out / "trace.csv")
    t = trace["t"]
    assert t[-1] >= 9.0  # every tick up to the last second before the kill
    assert np.allclose(np.diff(t), 1e-3, atol=1e-9) and t[0] == 0.0005  # none missing
    assert np.all(np.isfinite(trace["phi"])) and np.all(np.abs(trace["phi"]) < 0.5)
    subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(out / "recording.rrd")], check=True,
                   capture_output=True)
    with can.BLFReader(str(out / "can.blf")) as reader:
        stamps = [m.timestamp for m in reader]
    assert len(stamps) > 2 * t.size and stamps[-1] - stamps[0] >= 9.0  # two frames a tick at least
    assert not (out / "metrics.json").exists()
