"""recording.rrd and trace.csv of a lockstep run, written by a process of its own that starts with the run.

Importing rerun and encoding the recording were most of a default run's time besides its loop: 0.35 s for the
import, 0.3 s for pandas (below) and a quarter of a second for the dashboard and the columns, on this project's
machine (docs/ARCHITECTURE.md, "Start-up"). A lockstep run that writes a recording starts this process first
(:meth:`RecordingProcess.start`; ``cartpole-hil run`` does so before it imports python-can, and only it: a sweep
worker or a program calling ``run_scenario`` writes its recordings itself). The process imports rerun while the
run loads its plant. Once the loop starts (:meth:`RecordingProcess.stream`), a thread of the run's process sends
it the ticks and delivered frames the loop has added, every :data:`FEED_EVERY_S`, through its stdin (pickled
messages: ``begin``, then ``rows`` and ``frames``, then ``end``); the loop itself does nothing for it. The
process writes them as they come, on the other CPU: the recording with
:class:`hil.outputs.recorder.StreamedRecording` (the series a run without this process writes with
:func:`~hil.outputs.recorder.write_rerun`, value for value, and the same dashboard, sent once at the end with its
y ranges) and trace.csv with :func:`~hil.outputs.recorder.write_trace_rows` (the bytes of one written at once),
each under its temporary name. When the loop ends (:meth:`RecordingProcess.hand_over`) the thread sends the rest
and the CAN nodes' history; the process finishes both files, renames them into place and answers. The run's
process meanwhile writes the CAN log and the DBC; it then waits for the answer (:meth:`RecordingProcess.finish`)
and writes metrics.json last, as before.

pyarrow's ``pa.array`` of a Python list asks pandas whether the list is a pandas object, and imports pandas to
find out (0.3 s); rerun builds its dashboard from such lists. This process holds no pandas object, so it tells
pyarrow that there is no pandas (an import finder that refuses it, installed before anything imports
pyarrow).

When things go wrong nothing is lost:

- The process runs in its own session and ignores SIGINT, SIGTERM and SIGHUP: a Ctrl-C reaches the run, which
  finishes its files as it always does, these two among them.
- An error writing a file (a full disk) comes back as one OutputError naming it; the temporary files go.
- If the process cannot be started, or ends without an answer (killed, crashed), the run writes both files
  itself from its own copy of the series (:meth:`RecordingProcess.finish` returns False).
- If the run's process dies before the end, this one reads the end of its stdin, removes its temporary files
  and exits without writing; after the end it finishes the files and ends.
"""
from __future__ import annotations

import array
import contextlib
import errno
import importlib.abc
import json
import os
import pickle
import queue
import signal
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any, Iterator, Mapping, NoReturn

from hil.errors import OutputError
from hil.outputs import files
from hil.outputs.files import temporary_name

#: How long :meth:`RecordingProcess.finish` waits for the recording before it gives up on it, s (an hour's run
#: takes about half a minute; a full disk is answered within a second, by the process's watcher).
FINISH_TIMEOUT_S = 600.0
#: How often the run's thread sends the ticks the loop added, s (a default run's loop adds about 800 in this time
#: on this project's machine; the process writes them in a fifth of it). The last of them is written after the
#: loop: the shorter the time, the less the run waits at its end.
FEED_EVERY_S = 0.02


class RecordingProcess:
    """The process that writes one run's recording.rrd and trace.csv (the module's docstring says how and why)."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self._proc = proc
        self._thread: threading.Thread | None = None
        self._answer: tuple[bytes, Any] | None = None
        self._timed_out = False
        self._path: Path | None = None
        self._trace: Path | None = None
        self._buffers: Any = None
        self._width = 0
        self._done = threading.Event()  # the loop is over (hand_over) or the run gives the process up (cancel)
        self._end: dict[str, Any] | None = None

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

    def stream(self, path: Path, buffers: Any, *, pole_length: float, recording_name: str, period_s: float,
               trace: Path | None = None) -> None:
        """Start sending the series of ``buffers`` (a lockstep loop's hil.outputs.recorder.RunBuffers: ``flat``
        rows, ``frame_t``, ``frame_latency``) as the loop adds them; the process writes ``path`` (and, with
        ``trace``, trace.csv there) from them. Returns at once (a thread sends them)."""
        from hil.outputs.recorder import ROW_COLUMNS  # here: numpy comes with it (`run --help` imports this)

        self._path, self._trace = Path(path), None if trace is None else Path(trace)
        self._buffers, self._width = buffers, len(ROW_COLUMNS)
        begin = pickle.dumps(("begin", {"path": str(path), "trace": None if trace is None else str(trace),
                                        "pole_length": float(pole_length), "recording_name": recording_name,
                                        "period_s": float(period_s)}), protocol=pickle.HIGHEST_PROTOCOL)
        self._thread = threading.Thread(target=self._feed, args=(begin,), name="cartpole-hil-recording",
                                        daemon=True)
        self._thread.start()

    def hand_over(self, path: Path, arrays: Mapping[str, Any], buffers: Any, *, pole_length: float,
                  recording_name: str, trace: Path | None = None, period_s: float | None = None) -> bool:
        """The loop is over: send what the process has not had yet and the end (the CAN nodes' history and the
        SecOC bursts of ``buffers``), and let it finish ``path`` (and ``trace``); returns at once. Without
        :meth:`stream` first the whole run goes now, from ``arrays``. False, with the process ended, when the
        series cannot be sent (no memory for the copy, values that are not numbers, the process gone): the
        caller then writes both files itself."""
        if self._thread is None:
            try:
                self._buffers = _WholeRun(arrays, buffers)
            except (KeyError, TypeError, ValueError, MemoryError):
                self.cancel()
                return False
            self.stream(path, self._buffers, pole_length=pole_length, recording_name=recording_name,
                        period_s=self._buffers.period_s if period_s is None else period_s, trace=trace)
        try:
            self._end = pickle.dumps(("end", {"can": buffers.can_error_history,
                                              "secoc_bursts": list(buffers.secoc_bursts or ())}),
                                     protocol=pickle.HIGHEST_PROTOCOL)
        except Exception:  # MemoryError, or an object pickle cannot take: the run has the series either way
            self.cancel()
            return False
        self._done.set()
        return True

    def _feed(self, begin: bytes) -> None:
        """The thread: ``begin``, the new ticks and frames every FEED_EVERY_S, the rest and ``end`` once the loop
        is over; then the process's answer."""
        stdin = self._proc.stdin
        rows = frames = 0
        try:
            stdin.write(begin)
            while True:
                over = self._done.wait(FEED_EVERY_S)
                rows, frames = self._send_new(stdin, rows, frames)
                if over:
                    break
            if self._end is not None:  # (None: cancelled; the process reads the end of its stdin)
                stdin.write(self._end)
        except Exception:  # noqa: BLE001  the process ended (its answer, if any, says why) or was killed, or no
            pass          # memory for a copy: without its end the process writes nothing, and the run both files
        try:
            self._answer = self._proc.communicate(timeout=FINISH_TIMEOUT_S)  # stdin flushed and closed first
        except subprocess.TimeoutExpired:
            self._timed_out = True
        except (OSError, ValueError):
            self._answer = None

    def _send_new(self, stdin: Any, rows: int, frames: int) -> tuple[int, int]:
        """The ticks and frames added since ``rows`` and ``frames`` were sent (slices taken under the
        interpreter lock, whole rows only: the loop only appends)."""
        b, w = self._buffers, self._width
        n = len(b.flat) // w
        if n > rows:
            stdin.write(pickle.dumps(("rows", b.flat[rows * w:n * w].tobytes()), protocol=pickle.HIGHEST_PROTOCOL))
        m = min(len(b.frame_t), len(b.frame_latency))
        if m > frames:
            stdin.write(pickle.dumps(("frames", (array.array("d", b.frame_t[frames:m]).tobytes(),
                                                 array.array("d", b.frame_latency[frames:m]).tobytes())),
                                     protocol=pickle.HIGHEST_PROTOCOL))
        stdin.flush()
        return max(n, rows), max(m, frames)

    def finish(self) -> bool:
        """Wait for the files: True when the process wrote them; False when it ended without an answer (the
        caller writes both itself). Raises OutputError naming the file when the process could not write it, or
        did not finish within FINISH_TIMEOUT_S."""
        if self._thread is None or self._end is None:
            self.cancel()
            return False
        self._thread.join(FINISH_TIMEOUT_S)  # (the thread may wait on a pipe the process no longer reads)
        if self._timed_out or self._thread.is_alive():  # alive but silent: here it would most likely hang too
            self.cancel()
            raise OutputError(f"cannot write {self._path}: the recording process did not finish it within "
                              f"{FINISH_TIMEOUT_S:g} s")
        answer = _last_json(self._answer[0]) if self._answer is not None else {}
        if answer.get("written"):
            return True
        self.cancel()  # ended or ending: what it left of the files goes
        if "error" in answer:
            raise OutputError(answer["error"])
        return False  # killed or crashed before it answered (what it said is on the run's stderr)

    def cancel(self) -> None:
        """End the process without its files (the run wrote none, or writes them itself), and remove what it left
        of them; safe to call twice, and after :meth:`finish`."""
        if self._proc.poll() is None:
            self._proc.kill()
        self._done.set()
        if self._thread is not None:
            self._thread.join(timeout=30.0)
        else:
            try:
                self._proc.communicate(timeout=10.0)
            except (OSError, ValueError, subprocess.TimeoutExpired):
                pass
        for path in (self._path, self._trace):  # killed or crashed while it wrote: its temporary files
            if path is not None:
                try:
                    os.unlink(temporary_name(path, self._proc.pid))
                except OSError:
                    pass


class _WholeRun:
    """A run's series handed over at once, in the shape :meth:`RecordingProcess.stream` reads (the rows as
    doubles, the frames' lists)."""

    def __init__(self, arrays: Mapping[str, Any], buffers: Any) -> None:
        import numpy as np  # the run has it by now (this module is imported by `run --help`)

        from hil.outputs.recorder import ROW_COLUMNS, tick_period

        table = np.column_stack([np.asarray(arrays[name], dtype=np.float64) for name in ROW_COLUMNS])
        self.flat = array.array("d", table.tobytes())
        self.frame_t, self.frame_latency = list(buffers.frame_t), list(buffers.frame_latency)
        self.period_s = tick_period(table[:, 0])  # where none is given, as write_rerun takes it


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


class _Files:
    """The process's two files, each under its temporary name until :meth:`finish` renames it into place."""

    def __init__(self, job: Mapping[str, Any]) -> None:
        # the process's own: `cartpole-hil run --help` imports this module, and numpy with it would double that
        # command's time
        from hil.outputs import recorder

        self._recorder = recorder
        self.path = Path(job["path"])
        self.trace_path = Path(job["trace"]) if job.get("trace") else None
        self._t: list[Any] = []
        self.trace = None
        self.recording = None
        with self._naming(self.path):
            tmp = files.start_atomic(self.path)
            self.recording = recorder.StreamedRecording(tmp, pole_length=job["pole_length"],
                                                        recording_name=job["recording_name"],
                                                        period_s=job["period_s"], dashboard_first=False)
        if self.trace_path is not None:
            with self._naming(self.trace_path):
                self.trace = open(files.start_atomic(self.trace_path), "r+b")
                self.trace.write(recorder.TRACE_HEADER)

    @contextlib.contextmanager
    def _naming(self, path: Path) -> Iterator[None]:
        """Any error writing ``path`` as one OutputError naming it (files.naming turns the OS's; rerun raises
        RuntimeError, with ENOSPC in its words on a full disk; pyarrow its own errors)."""
        try:
            with files.naming(path):
                yield
        except OutputError:
            raise
        except Exception as exc:  # noqa: BLE001  (see above)
            try:
                full = self._recorder.disk_full(path.parent)
            except OSError:
                full = False
            raise OutputError(f"cannot write {path}: {os.strerror(errno.ENOSPC) if full else exc}") from exc

    def rows(self, data: bytes) -> None:
        import numpy as np  # (see __init__)

        table = np.frombuffer(data, dtype=np.float64).reshape(-1, len(self._recorder.ROW_COLUMNS))
        if self.trace is not None:
            with self._naming(self.trace_path):
                self._recorder.write_trace_rows(
                    self.trace, {name: table[:, i] for i, name in enumerate(self._recorder.TRACE_COLUMNS)})
        with self._naming(self.path):
            self.recording.rows(table)
        self._t.append(table[:, 0].copy())

    def frames(self, t: bytes, latency: bytes) -> None:
        import numpy as np  # (see __init__)

        with self._naming(self.path):
            self.recording.frames(np.frombuffer(t, dtype=np.float64), np.frombuffer(latency, dtype=np.float64))

    def finish(self, end: Mapping[str, Any]) -> None:
        """trace.csv, then the recording (the CAN nodes' series, the SecOC bursts, the dashboard), each complete
        and renamed into place; OutputError naming the file."""
        import numpy as np  # (see __init__)

        if self.trace is not None:
            with self._naming(self.trace_path):
                self.trace.close()
                files.finish_atomic(self.trace_path)
        t = np.concatenate(self._t) if self._t else np.empty(0)
        with self._naming(self.path):
            self.recording.finish(end.get("can"), t, end.get("secoc_bursts", ()))
            self._recorder.check_rrd_complete(files.temporary_name(self.path))
            files.finish_atomic(self.path)

    def discard(self) -> None:
        """Both temporary files removed (the run ended without its end, or a file failed)."""
        if self.trace is not None:
            self.trace.close()
            files.discard_atomic(self.trace_path)
        files.discard_atomic(self.path)


def _child() -> NoReturn:
    """The process: rerun imported, then the run's messages from stdin, its recording and trace.csv written; it
    ends with :func:`_end`."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    sys.meta_path.insert(0, _NoPandas())  # pyarrow: no pandas here (the module's docstring says why)
    import rerun  # noqa: F401  (here, after pandas is hidden: the import this process takes off the run's path)

    # the process's own (see _Files)
    from hil.outputs.recorder import FLUSH_SLICE_S, disk_full

    messages: queue.SimpleQueue = queue.SimpleQueue()
    threading.Thread(target=_read_messages, args=(sys.stdin.buffer, messages), name="cartpole-hil-stdin",
                     daemon=True).start()
    first = messages.get()
    if first is None:  # the run ended without a loop
        _end(0)
    job = first[1]
    path = Path(job["path"])
    done = threading.Event()
    others = [temporary_name(Path(job["trace"]))] if job.get("trace") else []
    threading.Thread(target=_watch_the_disk, args=(path, temporary_name(path), done, FLUSH_SLICE_S, disk_full,
                                                   others), name="cartpole-hil-disk", daemon=True).start()
    out: _Files | None = None
    try:
        out = _Files(job)
        while True:
            batch = [messages.get()]  # and all that came meanwhile, written as one chunk: a process that is behind
            while True:               # (still importing rerun when the loop started) catches up in fewer steps
                try:
                    batch.append(messages.get_nowait())
                except queue.Empty:
                    break
            rows = [payload for kind, payload in filter(None, batch) if kind == "rows"]
            if rows:
                out.rows(b"".join(rows))
            frames = [payload for kind, payload in filter(None, batch) if kind == "frames"]
            if frames:
                out.frames(b"".join(t for t, _ in frames), b"".join(lat for _, lat in frames))
            end = [payload for kind, payload in filter(None, batch) if kind == "end"]
            if end:
                out.finish(end[0])
                break
            if None in batch:  # the run ended before its end: nothing written
                with _ANSWER:
                    done.set()
                out.discard()
                _end(0)
        answer, code = {"written": str(path)}, 0
    except Exception as exc:  # noqa: BLE001  (an OutputError naming the file: _Files turns every error into one)
        answer, code = {"error": str(exc) if isinstance(exc, OutputError) else f"cannot write {path}: {exc}"}, 1
        if out is not None:
            out.discard()
    with _ANSWER:  # one answer: this one, or the watcher's
        done.set()
        _say(answer)
    _end(code)


def _read_messages(stdin: Any, messages: queue.SimpleQueue) -> None:
    """The thread that reads the run's messages as they come (while the process writes the ones before), then
    None at the end of stdin."""
    while True:
        try:
            messages.put(pickle.load(stdin))
        except Exception:  # noqa: BLE001  (EOFError at the end; anything else ends the messages as well)
            messages.put(None)
            return


def _end(code: int) -> NoReturn:
    """End the process now: the files are on the disk (written, synced and renamed) or gone, and the answer said.
    Not through the interpreter's teardown: it takes 0.15-0.25 s with rerun loaded, which the run would wait for,
    and it would close the recording's stream again, which on a full disk never returns (rerun 0.41's
    disconnect), leaving the run waiting on a process that no longer reads."""
    sys.stdout.flush()
    os._exit(code)


def _say(answer: dict[str, Any]) -> None:
    try:
        print(json.dumps(answer), flush=True)
    except OSError:  # the run's process is gone (a closed pipe): nobody to tell
        pass


def _watch_the_disk(path: Path, tmp: Path, done: threading.Event, every_s: float, disk_full: Any,
                    others: list[Path] = ()) -> None:
    """End the process with an error naming ``path`` when its disk is full and the file stops growing: rerun
    (0.41) then never returns from opening the file (``save``, which writes the dashboard) nor from a flush, and
    neither can be interrupted. The temporary file ``tmp`` (and ``others``, trace.csv's) goes first; the run
    reports the error."""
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
                for name in (tmp, *others):
                    try:
                        os.unlink(name)
                    except OSError:
                        pass
                _say({"error": f"cannot write {path}: {os.strerror(errno.ENOSPC)}"})
                os._exit(1)


if __name__ == "__main__":
    _child()
