"""recording.rrd of a lockstep run, written by a process of its own that starts with the run.

Importing rerun and encoding the recording were most of a default run's time besides its loop: 0.35 s for the
import, 0.3 s for pandas (below) and a quarter of a second for the dashboard and the columns, on this project's
machine (docs/ARCHITECTURE.md, "Start-up"). A lockstep run that writes a recording starts this process first
(:meth:`RecordingProcess.start`; ``cartpole-hil run`` does so before it imports the rig, and only it: a sweep
worker or a program calling ``run_scenario`` writes its recordings itself). The process imports
rerun while the run loads its plant and runs its loop, and is handed the run's series when the loop ends, as
one pickle through its stdin (:meth:`RecordingProcess.hand_over`). The run's process meanwhile writes trace.csv
and the DBC; it then waits for the recording (:meth:`RecordingProcess.finish`) and writes metrics.json last, as
before. The recording is :func:`hil.outputs.recorder.write_rerun`'s, the function a run without this process
calls itself.

pyarrow's ``pa.array`` of a Python list asks pandas whether the list is a pandas object, and imports pandas to
find out (0.3 s); rerun builds its dashboard from such lists. This process holds no pandas object, so it tells
pyarrow that there is no pandas (an import finder that refuses it, installed before anything imports
pyarrow).

When things go wrong nothing is lost:

- The process runs in its own session and ignores SIGINT, SIGTERM and SIGHUP: a Ctrl-C reaches the run, which
  finishes its files as it always does, this recording among them.
- An error writing the file (a full disk) comes back as one OutputError naming recording.rrd.
- If the process cannot be started, or ends without an answer (killed, crashed), the run writes the recording
  itself (:meth:`RecordingProcess.finish` returns False).
- If the run's process dies before it hands the series over, this one reads the end of its stdin and exits
  without writing; after that it finishes the recording and ends.
"""
from __future__ import annotations

import errno
import importlib.abc
import json
import os
import pickle
import signal
import subprocess
import sys
import threading
import types
from pathlib import Path
from typing import Any, Mapping

from hil.errors import OutputError
from hil.outputs.files import temporary_name

#: How long :meth:`RecordingProcess.finish` waits for the recording before it gives up on it, s (an hour's run
#: takes about half a minute; a full disk is answered within a second, by the process's watcher).
FINISH_TIMEOUT_S = 600.0


class RecordingProcess:
    """The process that writes one run's recording.rrd (the module's docstring says how and why)."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self._proc = proc
        self._thread: threading.Thread | None = None
        self._answer: tuple[bytes, Any] | None = None
        self._timed_out = False
        self._path: Path | None = None
        self._trace: Path | None = None

    @classmethod
    def start(cls) -> "RecordingProcess | None":
        """Start the process (it imports rerun at once); None where it cannot be started (the run then writes
        its recording itself)."""
        try:
            # stderr is the run's: a warning of rerun's reaches the user as it would from the run itself
            # -P: the current folder is not put first on sys.path (PYTHONPATH names this code's)
            proc = subprocess.Popen([sys.executable, "-P", "-m", "hil.outputs.recording_process"],
                                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, start_new_session=True,
                                    env={**os.environ, "PYTHONPATH": child_pythonpath()})
        except OSError:
            return None
        return cls(proc)

    def hand_over(self, path: Path, arrays: Mapping[str, Any], buffers: Any, *, pole_length: float,
                  recording_name: str, trace: Path | None = None) -> bool:
        """Send the run's series and start writing ``path`` (and, with ``trace``, trace.csv there, on a thread
        beside the recording); returns at once (a thread feeds the pipe). False, with the process ended, when
        the series cannot be packed (no memory for the copy): the caller then writes both itself."""
        inputs = types.SimpleNamespace(frame_t=buffers.frame_t, frame_latency=buffers.frame_latency,
                                       can_error_history=buffers.can_error_history,
                                       secoc_bursts=list(buffers.secoc_bursts or ()))
        try:
            payload = pickle.dumps({"path": str(path), "arrays": dict(arrays), "buffers": inputs,
                                    "pole_length": float(pole_length), "recording_name": recording_name,
                                    "trace": None if trace is None else str(trace)},
                                   protocol=pickle.HIGHEST_PROTOCOL)
        except Exception:  # MemoryError, or an object pickle cannot take: the run has the series either way
            self.cancel()
            return False
        self._path, self._trace = Path(path), None if trace is None else Path(trace)
        self._thread = threading.Thread(target=self._talk, args=(payload,), name="cartpole-hil-recording",
                                        daemon=True)
        self._thread.start()
        return True

    def _talk(self, payload: bytes) -> None:
        try:
            self._answer = self._proc.communicate(payload, timeout=FINISH_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self._timed_out = True
        except (OSError, ValueError):
            self._answer = None

    def finish(self) -> bool:
        """Wait for the recording: True when the process wrote it; False when it ended without an answer (the
        caller writes the recording itself). Raises OutputError naming the file when the process could not write
        it, or did not finish within FINISH_TIMEOUT_S."""
        if self._thread is None:
            self.cancel()
            return False
        self._thread.join()
        if self._timed_out:  # alive but silent: writing it here would most likely hang the same way
            self.cancel()
            raise OutputError(f"cannot write {self._path}: the recording process did not finish it within "
                              f"{FINISH_TIMEOUT_S:g} s")
        answer = _last_json(self._answer[0]) if self._answer is not None else {}
        if answer.get("written"):
            return True
        self.cancel()  # ended or ending: what it left of the file goes
        if "error" in answer:
            raise OutputError(answer["error"])
        return False  # killed or crashed before it answered (what it said is on the run's stderr)

    def cancel(self) -> None:
        """End the process without a recording (the run wrote none, or writes it itself), and remove what it
        left of the file; safe to call twice, and after :meth:`finish`."""
        if self._proc.poll() is None:
            self._proc.kill()
        try:
            self._proc.communicate(timeout=10.0)
        except (OSError, ValueError, subprocess.TimeoutExpired):
            pass
        for path in (self._path, self._trace):  # killed or crashed while it wrote: write_atomic's temporary file
            if path is not None:
                try:
                    os.unlink(temporary_name(path, self._proc.pid))
                except OSError:
                    pass


def child_pythonpath() -> str:
    """PYTHONPATH for a child process of the project (this one, hil.realtime.writer's): the folder this package
    is imported from first, so that it runs this code."""
    root = str(Path(__file__).resolve().parents[2])
    rest = os.environ.get("PYTHONPATH", "")
    return root + (os.pathsep + rest if rest else "")


def _last_json(out: bytes) -> dict[str, Any]:
    for line in reversed(out.decode("utf-8", "replace").splitlines()):
        try:
            answer = json.loads(line)
        except ValueError:
            continue
        if isinstance(answer, dict):
            return answer
    return {}


_ANSWER = threading.Lock()


class _NoPandas(importlib.abc.MetaPathFinder):
    """An import finder that refuses pandas: its import raises ModuleNotFoundError, as where it is not installed
    (pyarrow's own import of it is compiled code that would take a ``None`` in sys.modules for the module)."""

    def find_spec(self, name: str, path: Any = None, target: Any = None) -> None:
        if name == "pandas" or name.startswith("pandas."):
            raise ModuleNotFoundError(f"No module named {name!r} (the recording process does without it)", name=name)
        return None


def _child() -> int:
    """The process: rerun imported, then one pickle read from stdin and its recording (and trace.csv) written."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    sys.meta_path.insert(0, _NoPandas())  # pyarrow: no pandas here (the module's docstring says why)
    import rerun  # noqa: F401  (here, after pandas is hidden: the import this process takes off the run's path)

    # the process's own: `cartpole-hil run --help` imports this module (for the class above), and numpy with it
    # would double that command's time
    from hil.outputs.recorder import FLUSH_SLICE_S, disk_full, write_recording, write_trace_file

    try:
        job = pickle.load(sys.stdin.buffer)
    except (EOFError, pickle.UnpicklingError):  # the run ended without handing anything over
        return 0
    path = Path(job["path"])
    done = threading.Event()
    threading.Thread(target=_watch_the_disk, args=(path, temporary_name(path), done, FLUSH_SLICE_S, disk_full),
                     name="cartpole-hil-disk", daemon=True).start()
    trace_error: list[str] = []
    tracer = None
    if job.get("trace"):  # pyarrow's CSV writer and rerun's encoder both release the interpreter: two CPUs
        def trace() -> None:
            try:
                write_trace_file(Path(job["trace"]), job["arrays"])
            except OutputError as exc:
                trace_error.append(str(exc))

        tracer = threading.Thread(target=trace, name="cartpole-hil-trace")
        tracer.start()
    try:
        write_recording(path, job["arrays"], job["buffers"], pole_length=job["pole_length"],
                        recording_name=job["recording_name"])
        answer, code = {"written": str(path)}, 0
    except OutputError as exc:
        answer, code = {"error": str(exc)}, 1
    if tracer is not None:
        tracer.join()
        if trace_error:  # trace.csv's error first, as a run writing both itself reports it
            answer, code = {"error": trace_error[0]}, 1
    with _ANSWER:  # one answer: this one, or the watcher's
        done.set()
        _say(answer)
    return code


def _say(answer: dict[str, Any]) -> None:
    try:
        print(json.dumps(answer), flush=True)
    except OSError:  # the run's process is gone (a closed pipe): nobody to tell
        pass


def _watch_the_disk(path: Path, tmp: Path, done: threading.Event, every_s: float, disk_full: Any) -> None:
    """End the process with an error naming ``path`` when its disk is full and the file stops growing: rerun
    (0.41) then never returns from opening the file (``save``, which writes the dashboard) nor from a flush, and
    neither can be interrupted. The temporary file ``tmp`` goes first; the run reports the error."""
    size, full_checks = -1, 0
    while not done.wait(every_s):
        try:
            full = disk_full(path.parent)
            now = os.path.getsize(tmp)
        except OSError:
            full, now = False, size
        full_checks = full_checks + 1 if full and now == size else 0
        size = now
        if full_checks >= 2:
            with _ANSWER:
                if done.is_set() or not os.path.exists(tmp):  # finished meanwhile (renamed): its answer comes
                    return
                try:
                    os.unlink(tmp)
                except OSError:
                    pass
                _say({"error": f"cannot write {path}: {os.strerror(errno.ENOSPC)}"})
                os._exit(1)


if __name__ == "__main__":
    code = _child()
    sys.stdout.flush()
    # the recording is on the disk (written, synced and renamed) and the answer said: end here, without the
    # interpreter's teardown of rerun (0.15-0.25 s, which the run would wait for)
    os._exit(code)
