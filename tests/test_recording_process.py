"""recording.rrd written by a process of its own (hil/outputs/recording_process.py): the same recording as the
run's own process writes, read back with rerun's reader; and nothing lost when that process fails."""
from __future__ import annotations

import os
import pickle
import subprocess
import sys
import types

import numpy as np
import pyarrow as pa
import pytest
from rerun.chunk import RrdReader

from hil.errors import OutputError
from hil.outputs import recording_process
from hil.outputs.files import temporary_name
from hil.outputs.recorder import ROW_COLUMNS, RRD_END
from hil.outputs.recording_process import RecordingProcess
from hil.rig.master import run_scenario
from hil.rig.scenario import load_scenario

SETTINGS = ["run.progress=false", "run.duration_s=1.0", "bus.drop_rate=0.05"]


def _views(path) -> dict[str, dict[str, list]]:
    """The dashboard of a recording: per view (by its name), every property of it and of its parts (legend
    corner, axis range, contents, ...), the views' random ids left out."""
    r = RrdReader(str(path))
    props: dict[str, dict[str, list]] = {}
    for chunk in r.stream(store=r.blueprints()[0]).to_chunks():
        parts = chunk.entity_path.split("/")
        if len(parts) < 3 or parts[1] != "view":
            continue
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if ":" in name and not name.startswith("rerun."):
                props.setdefault(parts[2], {})["/".join(parts[3:]) + "|" + name] = batch.column(name).to_pylist()
    return {str(p["|ViewBlueprint:display_name"]): p for p in props.values()}


def _data(path) -> pa.Table:
    """Every column of the recording on the sim_time timeline, rows in time order."""
    table = RrdReader(str(path)).stream().collect().reader("sim_time").to_arrow_table()
    return table.select(sorted(table.column_names)).sort_by([(n, "ascending") for n in ("sim_time",)])


def _run(tmp_path, name, fmu_path, recording_process=None):
    return run_scenario(load_scenario(None, SETTINGS), tmp_path / name, fmu_path=fmu_path,
                        recording_process=recording_process)


# a tick period whose animation step (0.02 s / period = 12.5) a whole run's median spacing and the scenario's
# period would round apart
HALF_STEP = ["controller.period_s=0.0016", "sensor.period_s=0.0016", "actuator.watchdog_s=0.01",
             "controller.timeout_s=0.01"]


@pytest.mark.parametrize("extra", [[], HALF_STEP], ids=["default", "half-step"])
def test_the_process_writes_the_recording_the_run_would_write_itself(fmu_path, tmp_path, extra):
    """Streamed to the process while the loop goes, or written by the run at its end: the same trace.csv, the
    same dashboard, every column equal (the animation's frames among them)."""
    proc = RecordingProcess.start()
    assert proc is not None
    by_process = run_scenario(load_scenario(None, SETTINGS + extra), tmp_path / "process", fmu_path=fmu_path,
                              recording_process=proc)
    assert proc._answer is not None and b"written" in proc._answer[0]  # the process wrote it
    # without a process the run writes it itself
    in_process = run_scenario(load_scenario(None, SETTINGS + extra), tmp_path / "in-process", fmu_path=fmu_path)
    assert (by_process.out_dir / "trace.csv").read_bytes() == (in_process.out_dir / "trace.csv").read_bytes()
    a, b = _views(by_process.out_dir / "recording.rrd"), _views(in_process.out_dir / "recording.rrd")
    assert len(a) == 13 and all(any(k.endswith("PlotLegend:corner") for k in v) for n, v in a.items()
                                if "cart and pole" not in n)  # every plot's legend corner is there
    assert a == b
    assert _data(by_process.out_dir / "recording.rrd").equals(_data(in_process.out_dir / "recording.rrd"))


def _inputs():
    return types.SimpleNamespace(frame_t=[], frame_latency=[], can_error_history=None, secoc_bursts=[])


def _one_tick() -> dict[str, np.ndarray]:
    return {name: np.zeros(1) for name in ROW_COLUMNS}


def test_a_run_writes_the_recording_itself_when_the_process_is_gone(fmu_path, tmp_path):
    proc = RecordingProcess.start()
    assert proc is not None
    proc._proc.kill()  # as the OOM killer or a kill -9 would
    proc._proc.wait()
    r = _run(tmp_path, "lost", fmu_path, proc)
    rrd = (r.out_dir / "recording.rrd").read_bytes()
    assert rrd[-12:-4] == RRD_END and (r.out_dir / "metrics.json").exists()
    assert len(_views(r.out_dir / "recording.rrd")) == 13


def test_an_error_of_the_process_is_one_output_error_naming_the_file(tmp_path):
    (tmp_path / "a-file").write_text("not a folder")
    target = tmp_path / "a-file" / "recording.rrd"
    proc = RecordingProcess.start()
    assert proc is not None
    assert proc.hand_over(target, _one_tick(), _inputs(), pole_length=1.0, recording_name="x")
    with pytest.raises(OutputError, match=r"a-file/recording\.rrd: Not a directory"):
        proc.finish()


def test_the_process_writes_nothing_when_the_run_hands_nothing_over(tmp_path):
    proc = RecordingProcess.start()
    assert proc is not None
    proc._proc.stdin.close()  # the run's process gone before its loop ended
    assert proc._proc.wait(30) == 0
    assert list(tmp_path.iterdir()) == []


def test_a_run_gone_mid_stream_leaves_no_file(tmp_path):
    """The run's process dies while its loop goes (the messages stop before their end): the process removes
    both temporary files, answers nothing and ends."""
    proc = RecordingProcess.start()
    assert proc is not None
    job = {"path": str(tmp_path / "recording.rrd"), "trace": str(tmp_path / "trace.csv"), "pole_length": 1.0,
           "recording_name": "x", "period_s": 1e-3}
    rows = np.column_stack([np.arange(50) * 1e-3] + [np.zeros(50)] * (len(ROW_COLUMNS) - 1))
    stdin = proc._proc.stdin
    stdin.write(pickle.dumps(("begin", job)) + pickle.dumps(("rows", rows.tobytes())))
    stdin.close()
    assert proc._proc.wait(60) == 0 and proc._proc.stdout.read() == b""
    assert list(tmp_path.iterdir()) == []


def test_pyarrow_in_the_process_converts_lists_without_importing_pandas():
    code = ("import sys; from hil.outputs.recording_process import _NoPandas; sys.meta_path.insert(0, _NoPandas()); "
            "import pyarrow as pa; a = pa.array([2, 1], type=pa.uint8()); "
            "print(a.to_pylist(), 'pandas' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "PYTHONPATH": recording_process.child_pythonpath()}).stdout
    assert out.split() == ["[2,", "1]", "False"]


def test_a_full_disk_is_an_error_naming_the_recording_not_a_hang(fmu_path, tmp_path):
    """rerun (0.41) never returns from opening a file or flushing it once the disk is full: the process's
    watcher answers for it (ENOSPC, naming the file), removes the temporary file and ends. Several rounds: the
    hang came in about two of three."""
    disk = tmp_path / "disk"
    disk.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(disk)],
                                           capture_output=True).returncode != 0:
        pytest.skip("needs root to mount a small tmpfs")
    try:
        arrays = _run(tmp_path, "source", fmu_path).trace
        for _ in range(3):
            proc = RecordingProcess.start()
            assert proc is not None
            proc.hand_over(disk / "recording.rrd", arrays, _inputs(), pole_length=1.0, recording_name="x")
            with pytest.raises(OutputError, match=r"disk/recording\.rrd: No space left on device"):
                proc.finish()
            assert os.listdir(disk) == []
    finally:
        subprocess.run(["umount", str(disk)], check=False)


def test_a_process_killed_while_it_writes_leaves_no_temporary_file(tmp_path):
    proc = RecordingProcess.start()
    assert proc is not None
    target = tmp_path / "recording.rrd"
    assert proc.hand_over(target, _one_tick(), _inputs(), pole_length=1.0, recording_name="x")
    proc._proc.kill()  # mid-write, as an OOM kill would: its write_atomic temporary file stays behind
    proc._proc.wait()
    temporary_name(target, proc._proc.pid).write_bytes(b"half a recording")
    assert proc.finish() is False  # no answer: the run writes the recording itself
    assert list(tmp_path.iterdir()) == []


def test_series_that_cannot_be_packed_are_left_to_the_run(tmp_path):
    proc = RecordingProcess.start()
    assert proc is not None
    assert not proc.hand_over(tmp_path / "recording.rrd", {**_one_tick(), "x": [lambda: 0.0]}, _inputs(), pole_length=1.0,
                              recording_name="x")
    assert proc._proc.poll() is not None  # ended
