"""Nothing lost on any exit: signals finish the files, metrics.json is written last and atomically, I/O errors
name the file (exit 3), the output folder is locked, checked and never written through a link."""
from __future__ import annotations

import errno
import fcntl
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from hil.errors import ConfigError, OutputError
from hil.outputs import files, recorder
from hil.outputs import rundir as outputs
from hil.outputs.recorder import RRD_END, read_trace
from hil.rig import signals
from hil.rig.master import run_scenario
from hil.rig.scenario import load_scenario

RUN_ARGS = ["run", "--set", "run.mode=realtime", "--set", "run.duration_s=60", "--set", "run.progress=true"]


def _cli(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], capture_output=True, text=True, timeout=120, **kw)


def assert_complete_run(out: Path, *, rerun: bool = True) -> dict:
    """A complete run: metrics.json, a trace with one row per tick, a BLF with every object it declares, a finished
    recording (its footer), the DBC and the scenario; no temporary file left."""
    names = set(os.listdir(out))
    assert {"metrics.json", "trace.csv", "can.blf", "cartpole.dbc", "scenario.toml"} <= names, names
    assert not [n for n in names if ".tmp-" in n], names
    metrics = json.loads((out / "metrics.json").read_text())
    trace = read_trace(out / "trace.csv")
    assert trace["t"].size == metrics["controller_ticks"] > 0
    with can.BLFReader(str(out / "can.blf")) as reader:
        n_objects = reader.object_count
        frames = sum(1 for _ in reader)
    assert frames > 0 and n_objects >= frames  # the header counts every object it holds (0 when cut short)
    load_scenario(out / "scenario.toml")
    if rerun:
        tail = (out / "recording.rrd").read_bytes()[-12:]
        assert tail[:8] == RRD_END
    return metrics


def _start_and_signal(out: Path, signals: list[tuple[float, int]], extra: tuple[str, ...] = ()) -> subprocess.Popen:
    """Start a real-time run into `out`, wait until its loop goes, then send each (delay, signal) in turn."""
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli", *RUN_ARGS, "--out", str(out), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen = ""
    while "%|" not in seen:  # the progress bar is drawn when the loop starts
        c = proc.stderr.read(1)
        if not c:
            break
        seen += c
    time.sleep(0.5)  # into the loop
    for delay, sig in signals:
        time.sleep(delay)
        if proc.poll() is None:
            proc.send_signal(sig)
    return proc


@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), pytest.param(signal.SIGHUP, 129, marks=pytest.mark.slow)])
def test_sigterm_and_sighup_finish_the_files_like_sigint(fmu_path, tmp_path, sig, code):
    out = tmp_path / "run"
    proc = _start_and_signal(out, [(0.0, sig)])
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == code, stderr
    assert "Traceback" not in stderr
    metrics = assert_complete_run(out)
    assert metrics["interrupted"] is True and 0.1 < metrics["sim_time_s"] < 60.0


def test_a_signal_while_the_files_open_ends_the_run_before_its_loop_with_every_file(fmu_path, tmp_path):
    """SIGTERM while the CAN log's writer process starts (between the log's creation and the loop): the run ends
    at t = 0 as interrupted, with metrics.json and a valid, empty CAN log."""
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli", *RUN_ARGS, "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 90
    while not (out / "can.blf").exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.005)
    proc.send_signal(signal.SIGTERM)  # the writer process takes about a second to be ready
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 143, stderr
    assert "Traceback" not in stderr and "%|" not in stderr  # the loop never started
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["interrupted"] is True and metrics["sim_time_s"] == 0.0 and metrics["controller_ticks"] == 0
    with can.BLFReader(str(out / "can.blf")) as reader:
        assert reader.object_count == 0 and list(reader) == []
    assert read_trace(out / "trace.csv")["t"].size == 0


@pytest.mark.slow
def test_a_second_sigint_while_finishing_loses_nothing(fmu_path, tmp_path):
    out = tmp_path / "run"
    proc = _start_and_signal(out, [(0.0, signal.SIGINT), (0.05, signal.SIGINT)])
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr
    assert assert_complete_run(out)["interrupted"] is True


@pytest.mark.slow
def test_sigint_every_20_ms_gives_complete_files_and_no_traceback(fmu_path, tmp_path):
    out = tmp_path / "run"
    proc = _start_and_signal(out, [(0.0 if i == 0 else 0.02, signal.SIGINT) for i in range(150)])
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr
    assert_complete_run(out)


def _short(**extra):
    return load_scenario(None, {"run.duration_s": 0.2, "run.progress": False, **extra})


def test_an_io_error_names_the_file_and_leaves_no_metrics(fmu_path, tmp_path, monkeypatch):
    """ENOSPC while the trace is written: OutputError naming trace.csv and the OS reason; no metrics.json (the
    folder does not look like a finished run) and no temporary file."""
    def full_disk(path, arrays):
        Path(path).write_text("t,x\n0,")  # part of it made it to the disk
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(recorder, "write_trace", full_disk)  # as write_trace_file calls it
    out = tmp_path / "run"
    with pytest.raises(OutputError, match=r"trace\.csv: No space left on device"):
        run_scenario(_short(), out, fmu_path=fmu_path)
    names = set(os.listdir(out))
    assert "metrics.json" not in names and "trace.csv" not in names
    assert not [n for n in names if ".tmp-" in n]


def test_a_full_disk_at_the_can_logs_last_write_is_that_error(fmu_path, tmp_path, monkeypatch):
    """The disk fills as the CAN log's last frames are written, after the loop: OutputError naming can.blf and
    ENOSPC (exit 3), not the closed log that the link's shutdown then met with the frames still queued (a
    BusError, exit 2: seen once in a fresh clone's CI on a 1 MiB disk)."""
    from bus.canlog import CanLogWriter
    from hil.rig.master import _Loop

    over: list[bool] = []
    loop_run, write_many = _Loop.run, CanLogWriter.write_many

    def run(self, *args, **kwargs):
        try:
            return loop_run(self, *args, **kwargs)
        finally:
            over.append(True)

    def full_once(self, msgs):
        if len(over) == 1:  # the first write after the loop: the one that finds the disk full
            over.append(True)
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return write_many(self, msgs)

    monkeypatch.setattr(_Loop, "run", run)
    monkeypatch.setattr(CanLogWriter, "write_many", full_once)
    with pytest.raises(OutputError, match=r"can\.blf: No space left on device"):
        run_scenario(_short(), tmp_path / "run", fmu_path=fmu_path)
    assert len(over) == 2  # the failing write did happen


def test_metrics_json_is_never_left_half_written(fmu_path, tmp_path, monkeypatch):
    def cut_short(path, metrics):
        Path(path).write_text('{"stabilized": ')
        raise OSError(errno.EIO, os.strerror(errno.EIO))

    monkeypatch.setattr(outputs, "write_metrics", cut_short)
    out = tmp_path / "run"
    with pytest.raises(OutputError, match=r"metrics\.json: Input/output error"):
        run_scenario(_short(), out, fmu_path=fmu_path)
    assert not (out / "metrics.json").exists()
    assert (out / "trace.csv").exists()  # the files before it are complete, the folder is visibly unfinished


def _tmpfs(path: Path, size: str) -> bool:
    path.mkdir()
    if os.geteuid() != 0:
        return False
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                          capture_output=True).returncode == 0


@pytest.mark.slow
@pytest.mark.parametrize("size", ["64k", "1m"])
def test_a_full_disk_is_one_error_line_with_exit_3(fmu_path, tmp_path, size):
    disk = tmp_path / "disk"
    if not _tmpfs(disk, size):
        pytest.skip("needs root to mount a small tmpfs (the ENOSPC path is tested in-process above)")
    try:
        res = _cli("run", "--quiet", "--set", "run.duration_s=2", "--out", str(disk / "run"),
                   env={**os.environ, "RUST_LOG": "off"})
        assert res.returncode == 3, res.stderr
        lines = [ln for ln in res.stderr.splitlines() if ln.startswith("error:")]
        assert len(lines) == 1 and "No space left on device" in lines[0] and str(disk / "run") in lines[0]
        assert "Traceback" not in res.stderr
        assert not (disk / "run" / "metrics.json").exists()
    finally:
        subprocess.run(["umount", str(disk)], check=False)


def test_a_second_run_into_a_locked_folder_is_refused(tmp_path):
    out = tmp_path / "run"
    with outputs.claim_out_dir(out):
        with pytest.raises(ConfigError, match="in use by another run"):
            outputs.claim_out_dir(out, overwrite=True)
    with outputs.claim_out_dir(out):  # released: free again
        pass


@pytest.mark.slow
def test_the_cli_refuses_a_folder_another_process_has_locked(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    fd = os.open(out / outputs.LOCK_FILE, os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX)
    try:
        res = _cli("run", "--quiet", "--set", "run.duration_s=0.1", "--out", str(out), "--overwrite")
    finally:
        os.close(fd)
    assert res.returncode == 2 and res.stderr.count("\n") == 1 and "in use by another run" in res.stderr
    assert os.listdir(out) == [outputs.LOCK_FILE]


@pytest.mark.parametrize("setup, pattern", [
    (lambda d: (d / "f").write_text("x") and d / "f", r"is a file, not a folder"),
    (lambda d: (d / "f").write_text("x") and d / "f" / "sub", r"lies below .*f, which is a file"),
    (lambda d: Path("/proc/self/cartpole-hil-out"), r"cannot create --out folder"),
    (lambda d: (d / "o").mkdir() or (d / "o" / "notes.txt").write_text("mine") and d / "o",
     r"holds files that are not a run's \(notes\.txt\)"),
    (lambda d: (d / "o").mkdir() or (d / "o" / "trace.csv").symlink_to(d / "elsewhere") or d / "o",
     r"holds files that are not a run's \(trace\.csv\)"),
    (lambda d: "", r"empty name"),
])
def test_bad_out_folders_are_refused(tmp_path, setup, pattern):
    out = setup(tmp_path)
    with pytest.raises((ConfigError, OutputError), match=pattern):
        outputs.claim_out_dir(out, overwrite=True)
    assert not (tmp_path / "elsewhere").exists()


def test_overwrite_removes_the_previous_run_and_a_refused_claim_leaves_nothing(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    for name in ("metrics.json", "trace.csv", "can.blf"):
        (out / name).write_text("old")
    with pytest.raises(ConfigError, match="already holds a run"):
        outputs.claim_out_dir(out)
    (tmp_path / "unfinished").mkdir()
    (tmp_path / "unfinished" / "scenario.toml").write_text("")
    with pytest.raises(ConfigError, match="already holds an unfinished run"):
        outputs.claim_out_dir(tmp_path / "unfinished")
    with outputs.claim_out_dir(out, overwrite=True):
        assert set(os.listdir(out)) == {outputs.LOCK_FILE}
    fresh = tmp_path / "a" / "b"
    with pytest.raises(RuntimeError):
        with outputs.claim_out_dir(fresh):
            raise RuntimeError("refused before anything was written")
    assert not (tmp_path / "a").exists()  # the folders it made are gone again


def test_files_are_never_written_through_a_link(tmp_path):
    target = tmp_path / "precious"
    target.write_text("keep")
    link = tmp_path / "metrics.json"
    link.symlink_to(target)
    files.write_text_atomic(link, "{}")
    assert target.read_text() == "keep" and not link.is_symlink() and link.read_text() == "{}"
    log = tmp_path / "can.blf"
    log.symlink_to(target)
    with pytest.raises(OutputError, match=r"can\.blf: File exists"):
        files.create_new(log)
    assert target.read_text() == "keep"


def test_signals_while_the_loop_unwinds_are_only_remembered():
    """The first SIGINT stops the loop; one that arrives while the loop unwinds (its context managers' exits, before
    the files are finished inside signals.deferred) must only be remembered: raised there, nothing would catch it
    and the run's files would be lost (seen with SIGINT every 20 ms: only scenario.toml and a 0-byte can.blf).
    Once the files are finished, a signal interrupts again (a benchmark's next run)."""
    previous = signals.install()
    try:
        with pytest.raises(KeyboardInterrupt, match="SIGINT"):
            signal.raise_signal(signal.SIGINT)
            time.sleep(1.0)  # the handler runs here at the latest
        signal.raise_signal(signal.SIGTERM)  # while unwinding: remembered, not raised
        signal.raise_signal(signal.SIGINT)
        with signals.deferred() as late:
            signal.raise_signal(signal.SIGHUP)
        assert late == [signal.SIGHUP]
        assert signals.exit_status() == 130  # the first signal's status
        with pytest.raises(KeyboardInterrupt, match="SIGTERM"):  # the files are finished: it interrupts again
            signal.raise_signal(signal.SIGTERM)
            time.sleep(1.0)
    finally:
        signals.leave(previous, exiting=False)
        signals.reset()
