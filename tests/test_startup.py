"""Start-up: what a command imports before it needs it (each case in a fresh interpreter, since this one has
imported everything). The times themselves are `cartpole-hil bench startup`'s (docs/ARCHITECTURE.md, "Start-up")."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _python(code: str, *args: str) -> str:
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(code), *args], capture_output=True, text=True,
                          cwd=ROOT, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


HEAVY = ("numpy", "scipy", "can", "cantools", "fmpy", "pyarrow", "rerun", "dask", "cvxpy", "matplotlib",
         "hil.rig.scenario")


def _imported_by(argv: list[str], names: tuple[str, ...]) -> tuple[str, list[str]]:
    """What `cartpole-hil ARGV` printed, and which of the modules NAMES it had imported when it exited."""
    out = _python("""
        import json, runpy, sys
        names = json.loads(sys.argv[2])
        sys.argv = ["cartpole-hil", *json.loads(sys.argv[1])]
        try:
            runpy.run_module("hil.cli", run_name="__main__")
        except SystemExit:
            pass
        print(json.dumps([m for m in names if m in sys.modules]))
    """, json.dumps(argv), json.dumps(names))
    text, _, last = out.strip().rpartition("\n")
    return text, json.loads(last)


@pytest.mark.parametrize("argv, shown", [  # (controller: plant's module; bench: the test below)
    (["run", "--help"], "--junit"), (["plant", "--help"], "--junit"), (["bus-analysis", "--help"], "--json"),
    (["paper", "--help"], "--workers"),
])
def test_help_imports_none_of_the_rig(argv, shown):
    text, heavy = _imported_by(argv, HEAVY)
    assert shown in text  # the whole help was printed
    assert heavy == []


def test_a_benchmark_imports_only_its_own_module():
    """`bench NAME --help` imports hil.bench.NAME and no other benchmark's module (they import the rig, Dask,
    the design at their top); `bench --help` and an unknown name import none."""
    from hil.bench.cli import BENCHMARKS

    modules = tuple(f"hil.bench.{name}" for name in BENCHMARKS)
    text, imported = _imported_by(["bench", "startup", "--help"], modules)
    assert "--rounds" in text and imported == ["hil.bench.startup"]
    text, imported = _imported_by(["bench", "--help"], modules + HEAVY)
    assert "startup" in text and imported == []
    assert _imported_by(["bench", "nope"], modules)[1] == []


def test_python_can_without_asammdf_then_an_mf4_log_that_asammdf_and_python_can_read(tmp_path):
    """bus.pycan: python-can imported without its MF4 support, asammdf not loaded; then an MF4 log written through
    bus.canlog (which enables it) reads back, frame for frame, with asammdf itself and with python-can's reader,
    whose class is still the one can.MF4Reader names."""
    out = _python("""
        import json, sys
        from bus import pycan
        can = pycan.import_can()
        before = ["asammdf" in sys.modules, "pandas" in sys.modules, pycan.mf4_enabled()]
        from bus.canlog import CanLogWriter
        path = sys.argv[1]
        log = CanLogWriter(path)
        frames = [(0x10 + i, bytes([i, 255 - i, 7])) for i in range(20)]
        for i, (can_id, data) in enumerate(frames):
            log.write(can.Message(timestamp=0.001 * i, arbitration_id=can_id, data=data, is_extended_id=False))
        log.stop()
        import can.io.mf4 as mf4
        same_class = can.MF4Reader is mf4.MF4Reader and can.io.MF4Writer is mf4.MF4Writer
        with can.MF4Reader(path) as r:
            back = [(m.arbitration_id, bytes(m.data)) for m in r]
        print(json.dumps({"before": before, "after": pycan.mf4_enabled(), "same_class": same_class,
                          "ok": back == frames, "n": len(back)}))
    """, str(tmp_path / "log.mf4"))
    got = json.loads(out.strip().splitlines()[-1])
    assert got == {"before": [False, False, False], "after": True, "same_class": True, "ok": True, "n": 20}
    from asammdf import MDF  # an independent reader of the file

    with MDF(str(tmp_path / "log.mf4")) as mdf:
        ids = mdf.get("CAN_DataFrame.ID").samples.tolist()
    assert ids == [0x10 + i for i in range(20)]


def test_the_writer_process_starts_without_asammdf_and_pandas():
    """hil.realtime.writer is the writer process's entry point (python -m): it imports python-can as the CLI
    does, without MF4 support (asammdf and pandas, most of a second) until a log is MF4."""
    out = _python("""
        import json, sys
        import hil.realtime.writer
        print(json.dumps(["asammdf" in sys.modules, "pandas" in sys.modules, "can" in sys.modules]))
    """)
    assert json.loads(out.strip().splitlines()[-1]) == [False, False, True]


def test_a_program_that_imported_python_can_first_keeps_its_mf4_support():
    out = _python("""
        import can
        from bus import pycan
        assert pycan.import_can() is can and pycan.mf4_enabled()
        pycan.enable_mf4()
        print("ok")
    """)
    assert out.strip() == "ok"


def test_run_ends_without_the_teardown_and_loses_nothing(tmp_path):
    """`cartpole-hil run` as a program ends with os._exit once its files are finished (hil.cli.main._end_process):
    an object that the interpreter's teardown would finalise is not, while the atexit handlers still run, the
    printed line is flushed, and every file of the run is complete (metrics.json parses, recording.rrd has its
    footer). BLAS_THREADS is set for the program's processes where the environment lacks it, and a user's own
    value is kept."""
    out = tmp_path / "run"
    code = """
        import atexit, os, sys
        from pathlib import Path
        marks = Path(sys.argv[1])

        class Finalised:  # what it needs is its own: the teardown clears the module's names first
            def __init__(self, path):
                self.path = str(path)

            def __del__(self, _open=open):
                with _open(self.path, "w") as f:
                    f.write("ran")

        keep = Finalised(marks / "teardown")
        atexit.register(lambda: (marks / "atexit").write_text(os.environ.get("OPENBLAS_NUM_THREADS", "unset")))
        from hil.cli.main import main
        sys.argv = ["cartpole-hil", "run", "--quiet", "--out", sys.argv[2], "--set", "run.duration_s=0.5"]
        sys.exit(main())
    """
    for env_value, expected in ((None, "1"), ("3", "3")):
        marks = tmp_path / f"marks-{expected}"
        marks.mkdir()
        env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
        if env_value is not None:
            env["OPENBLAS_NUM_THREADS"] = env_value
        proc = subprocess.run([sys.executable, "-c", textwrap.dedent(code), str(marks), str(out)],
                              capture_output=True, text=True, cwd=ROOT, timeout=300, env=env)
        assert proc.returncode == 0, proc.stderr
        assert proc.stdout.strip() == f"wrote {out}"  # flushed before the process ended
        assert (marks / "atexit").read_text() == expected
        assert not (marks / "teardown").exists()  # no teardown: the object was never finalised
        metrics = json.loads((out / "metrics.json").read_text())
        assert metrics["sim_time_s"] == pytest.approx(0.5)
        assert (out / "recording.rrd").read_bytes()[-12:-4] == b"RRF2FOOT"
        shutil.rmtree(out)


def test_the_teardown_runs_where_a_thread_is_left():
    """A process with a thread still running takes the normal exit (its thread may be writing): the fast exit
    is only for a process with nothing left to do."""
    out = _python("""
        import threading, time, sys
        from hil.cli import main
        threading.Thread(target=time.sleep, args=(0.3,)).start()
        main._end_process(0)
        print("not ended")
    """)
    assert out.strip() == "not ended"


def test_run_with_its_standard_output_closed_ends_as_usual(tmp_path):
    """Started with stdout closed (Python then has no sys.stdout), the run writes its files and exits 0."""
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "hil.cli", "run", "--quiet", "--out", str(out), "--set",
                           "run.duration_s=0.3"],
                          stdout=None, stderr=subprocess.PIPE, text=True, cwd=ROOT, timeout=300,
                          preexec_fn=lambda: os.close(1))
    assert proc.returncode == 0, proc.stderr
    assert json.loads((out / "metrics.json").read_text())["sim_time_s"] == pytest.approx(0.3)
