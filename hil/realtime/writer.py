"""Writing the files of a real-time run in a separate process, fed through a pipe that never blocks the loop.

The loop hands each CAN frame to :meth:`LogWriterProcess.on_message_received`: the frame is packed into a
25-byte record and written to a non-blocking pipe (one ``os.write``, a few microseconds, never waiting). A child
process (``python -m hil.realtime.writer``) reads the pipe every ``period_s`` and writes the frames with
:class:`bus.canlog.CanLogWriter` (python-can's BLF/ASC/MF4 writers, whose encoding and zlib compression take
milliseconds). When the pipe is full the frame is counted in ``overflows``, not written: the loop never waits
for the disk.

The same process streams the run's other outputs, so that nothing of a run is held in memory and a killed run
leaves its files: the loop's series (each tick's row of ``recorder.ROW_COLUMNS``, the delivered frames' times and
latencies, the lateness, ...; :meth:`LogWriterProcess.stream`) are packed into a buffer that goes into the pipe
at the first tick after it holds 2 KiB (a few ticks). The child appends each series to a spool file (raw
doubles, read back by the run at its end for the metrics), writes trace.csv (:func:`recorder.write_trace_rows`:
the bytes of a trace written at once) and recording.rrd (:class:`recorder.StreamedRecording`) every half second.

Why a process and not a thread: a writer thread shares the interpreter lock with the loop, and every time the
loop has to take the lock back it sleeps on it, waking as late as the machine wakes a sleeping thread (on a VM,
hundreds of microseconds now and then); measured at 1 kHz on the idle 2-core machine, a writer thread made 0.12%
of ticks more than 0.5 ms late against 0.005% without a log. A process has its own interpreter: the loop's
only cost is the write into the pipe.

What is kept when things go wrong:

- The child never wakes on the loop's writes (it polls), so the loop pays no wake-up of another CPU per frame.
- The child runs in its own session and ignores SIGINT, SIGTERM and SIGHUP: Ctrl-C reaches the loop's process,
  which finishes the run and closes the pipe; the child then writes what is left and closes the file. If the
  loop's process dies (even killed), the child sees the end of the pipe and closes the log all the same.
- An error of the writer (a full disk) is reported by the child at the end and raised by :meth:`stop` (an
  :class:`hil.errors.OutputError` naming the file); the frames that reach the child after it are read and
  dropped, so the loop carries on.

Record layout (little-endian): kind ``B``; kind 0, a classical frame: timestamp ``d``, arbitration ID ``I``,
flags ``B`` (extended, remote, error, rx, fd, brs, esi), DLC ``B``, data length ``B``, channel ``b`` (-1 for
none), data ``8s``; kind 1, any other message (the channel model's error frames and bus-state changes), pickled:
the offset to add to its timestamp ``d``, length ``I`` and the pickle; kind 2, the log's origin: ``d``; kind 3,
values of a series: series ``B``, count ``B``, the values ``d`` each; kind 4, the end of the run's data for the
recording (the CAN nodes' fault-confinement history and the SecOC bursts, pickled): length ``I`` and the
pickle.
"""
from __future__ import annotations

import bisect
import fcntl
import json
import os
import pickle
import select
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from bus import pycan

# python-can without asammdf and pandas (0.8 s) until a log is MF4 (bus/pycan.py): this module is also the writer
# process's entry point (python -m hil.realtime.writer), where nothing imported python-can before
can = pycan.import_can()

import numpy as np  # noqa: E402  (after python-can, above)

from bus.canbus import open_bus, rx_time, set_acceptance_filters  # noqa: E402
from bus.canlog import CanLogWriter  # noqa: E402
from bus.errors import BusError  # noqa: E402
from hil.errors import OutputError  # noqa: E402
from hil.outputs import files  # noqa: E402
from hil.outputs.recording_process import child_pythonpath  # noqa: E402

#: The pipe's capacity asked of the kernel (F_SETPIPE_SZ): about 10 s of the rig's CAN traffic at 1 kHz.
PIPE_BYTES = 1 << 20
_F_SETPIPE_SZ = getattr(fcntl, "F_SETPIPE_SZ", 1031)
_FRAME = struct.Struct("<BdIBBBb8s")
_OTHER = struct.Struct("<BdI")
_ORIGIN = struct.Struct("<Bd")
_VALUES = struct.Struct("<BBB")
_END = struct.Struct("<BI")
_KIND_FRAME, _KIND_OTHER, _KIND_ORIGIN, _KIND_VALUES, _KIND_END = 0, 1, 2, 3, 4
#: The streamed series (:meth:`LogWriterProcess.stream`) and their values per record: each tick's row of
#: recorder.ROW_COLUMNS (17), the delivered frames' times and latencies, the FMU inputs' changes, the lateness of
#: each tick and the actuation delay of each command.
SERIES = {"rows": 17, "frame_t": 1, "frame_latency": 1, "input_t": 1, "input_u": 1, "input_d": 1,
          "lateness": 1, "actuation": 1}
_SERIES_ID = {name: i for i, name in enumerate(SERIES)}
_FLUSH_BYTES = 2048  # the streams' buffer goes into the pipe at the first row after it holds this much
_FULL_BYTES = select.PIPE_BUF - 256  # and at once when it holds this much (one write stays atomic)
CHUNK_S = 0.5  # the child writes trace.csv every CHUNK_S
#: ... and the recording every RECORDING_CHUNK_S: rerun's file sink keeps an entry per chunk for the file's
#: footer until the end, one chunk per series and send, so its memory grows with the number of sends (2.5-3 MB
#: a minute at CHUNK_S; docs/realtime.md, "Memory")
RECORDING_CHUNK_S = 5.0
#: A pipe write up to this size is atomic: the record goes in whole or not at all (POSIX PIPE_BUF).
_PIPE_BUF = select.PIPE_BUF
_Message = can.Message


class LogWriterProcess:
    """A python-can listener that hands frames to a child process writing the CAN log ``path``.

    The constructor starts the child and waits until it has opened the log (an error opening it is raised
    here, before the run starts). Call :meth:`start` once the run's clock starts, then feed frames, then
    :meth:`stop`.

    Parameters
    ----------
    path
        The log file (``.blf``, ``.asc`` or ``.mf4``), see :class:`bus.canlog.CanLogWriter`; None: no CAN log.
    node
        The node whose view the log is.
    cpus
        CPUs the child may run on (those the loop does not use); None leaves it unplaced.
    period_s
        How often the child reads the pipe.
    pipe_bytes
        Capacity asked for the pipe; the kernel may grant less (see ``setup``).
    trace
        trace.csv, written from the ``rows`` stream (None: not written).
    recording
        recording.rrd's :class:`hil.outputs.recorder.StreamedRecording` arguments (``path``, ``pole_length``,
        ``recording_name``, ``period_s``), from the ``rows``, ``frame_t`` and ``frame_latency`` streams.
    spool
        Keep every stream in a spool file for :meth:`spooled` (a folder of its own, removed by
        :meth:`remove_spool`, or by the child when the run's process is gone).

    Raises
    ------
    OutputError
        The log cannot be created (the OS's reason and the file named).
    BusError
        The file name is not a CAN log.
    """

    def __init__(self, path: str | Path | None, *, node: str = "controller", cpus: set[int] | None = None,
                 period_s: float = 0.01, pipe_bytes: int = PIPE_BYTES, ready_timeout_s: float = 60.0,
                 trace: str | Path | None = None, recording: dict[str, Any] | None = None,
                 spool: bool = False, listen: dict[str, Any] | None = None) -> None:
        self.path = None if path is None else Path(path)
        self.node = node
        self.overflows = 0
        self.stream_overflows = 0  # rows of the streams a full pipe refused
        self.written = 0
        self.result: dict[str, Any] = {}
        self.setup: dict[str, Any] = {"process": True}
        if listen is not None and path is not None:  # it logs other senders' frames from a bus of its own
            self.setup["logs_from_its_own_bus"] = {"interface": listen["interface"], "ids": len(listen["filters"])}
        self._pending = bytearray()
        self._pending_rows = 0
        self.spool = tempfile.mkdtemp(prefix="cartpole-hil-spool-") if spool else None
        config = {"can_log": None if path is None else str(path), "node": node, "period_s": float(period_s),
                  "trace": None if trace is None else str(trace), "recording": recording, "spool": self.spool,
                  "listen": listen}
        self._offset = 0.0
        self._stopped = False
        self._broken = False
        rfd, self._fd = os.pipe()
        try:
            try:
                fcntl.fcntl(self._fd, _F_SETPIPE_SZ, int(pipe_bytes))
            except OSError as exc:  # refused above /proc/sys/fs/pipe-max-size: the default size is kept
                self.setup["pipe_refused"] = f"pipe of {int(pipe_bytes)} bytes refused: {exc.strerror or exc}"
            self.setup["pipe_bytes"] = fcntl.fcntl(self._fd, getattr(fcntl, "F_GETPIPE_SZ", 1032))
            os.set_blocking(self._fd, False)
            self._proc = subprocess.Popen(
                # -P: the current folder is not put first on sys.path (PYTHONPATH names this code's)
                [sys.executable, "-P", "-m", "hil.realtime.writer", json.dumps(config)],
                stdin=rfd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True,
                env={**os.environ, "PYTHONPATH": child_pythonpath()})
        except BaseException:
            os.close(self._fd)
            self.remove_spool()
            raise
        finally:
            os.close(rfd)
        self.setup["pid"] = self._proc.pid
        if cpus and hasattr(os, "sched_setaffinity"):
            try:
                os.sched_setaffinity(self._proc.pid, cpus)
                self.setup["cpus"] = sorted(cpus)
            except OSError as exc:
                self.setup["cpus_refused"] = f"writer process on CPUs {sorted(cpus)} refused: {exc.strerror or exc}"
        try:
            self._await_ready(ready_timeout_s)
        except KeyboardInterrupt:  # Ctrl-C while it starts: the child still leaves a valid, empty log
            self.stop()
            raise
        except BaseException:
            self._kill()
            raise

    def _await_ready(self, timeout_s: float) -> None:
        out = self._proc.stdout
        assert out is not None
        ready, _, _ = select.select([out], [], [], timeout_s)
        line = out.readline() if ready else b""
        if not line:
            self._kill()
            detail = self._stderr_tail() or (f"no answer within {timeout_s:g} s" if not ready else
                                             f"exit code {self._proc.returncode}")
            raise OutputError(f"cannot create {self._named()}: the run's writer process did not start ({detail})")
        answer = json.loads(line)
        if answer.get("error"):
            self._proc.wait()
            self._raise(answer["error"], "cannot create")

    def start(self, origin: float, *, shift: bool) -> None:
        """The run's clock started at ``origin`` (Unix time): the log starts there; with ``shift`` the frames
        carry simulation time and are shifted by ``origin`` (the channel model), else they carry Unix time."""
        self._offset = float(origin) if shift else 0.0
        self._send(_ORIGIN.pack(_KIND_ORIGIN, float(origin)))

    def on_message_received(self, msg: can.Message) -> None:
        """Queue ``msg`` (from the loop): never blocks; counted in ``overflows`` when the pipe is full."""
        self._send(self._record(msg))

    def write_many(self, msgs: list[can.Message]) -> None:
        """Queue ``msgs`` in as few pipe writes as they fit in whole (PIPE_BUF bytes each); a write the full pipe
        refuses is counted in ``overflows``, one per message."""
        chunk: list[bytes] = []
        size = 0
        for msg in msgs:
            record = self._record(msg)
            if size + len(record) > _PIPE_BUF and chunk:
                self._send(b"".join(chunk), len(chunk))
                chunk, size = [], 0
            chunk.append(record)
            size += len(record)
        if chunk:
            self._send(b"".join(chunk), len(chunk))

    def stream(self, name: str) -> "Stream":
        """A list-like for the loop (``append`` one value; the rows: ``append`` or ``extend`` one row): its values
        go to the child."""
        return (RowStream if name == "rows" else Stream)(self, _SERIES_ID[name], SERIES[name], name == "rows")

    def flush_streams(self) -> None:
        """Put the streams' buffer into the pipe now (whole records; refused whole when the pipe is full)."""
        if self._pending:
            data, rows = bytes(self._pending), self._pending_rows
            self._pending.clear()
            self._pending_rows = 0
            before = self.overflows
            self._send(data)  # under PIPE_BUF (Stream keeps it so): atomic, whole records
            if self.overflows != before:
                self.overflows = before
                self.stream_overflows += max(rows, 1)

    def finish(self, can_error_history: Any = None, secoc_bursts: Any = ()) -> None:
        """The run's loop is over: the streams' last values, then the CAN nodes' history and the SecOC bursts for
        the recording, written even when the pipe is full (the loop no longer runs: this may wait for the
        child)."""
        self.flush_streams()
        body = pickle.dumps({"can": can_error_history, "secoc_bursts": list(secoc_bursts)}, pickle.HIGHEST_PROTOCOL)
        data = memoryview(_END.pack(_KIND_END, len(body)) + body)
        if self._broken or self._stopped:
            return
        os.set_blocking(self._fd, True)
        try:
            while data:
                data = data[os.write(self._fd, data):]
        except BrokenPipeError:
            self._broken = True
        finally:
            os.set_blocking(self._fd, False)

    def spooled(self, name: str) -> np.ndarray:
        """After :meth:`stop`: every value of stream ``name`` (rows: one row of 17 values each), from its spool."""
        if self.spool is None:
            raise ValueError("the writer process was started without a spool")
        path = Path(self.spool) / f"{name}.f64"
        values = np.fromfile(path, dtype="<f8") if path.exists() else np.empty(0)
        return values.reshape(-1, SERIES[name]) if SERIES[name] > 1 else values

    def remove_spool(self) -> None:
        if self.spool is not None:
            shutil.rmtree(self.spool, ignore_errors=True)
            self.spool = None

    def _named(self) -> str:
        return str(self.path) if self.path is not None else "the run's files"

    def _record(self, msg: can.Message) -> bytes:
        data = msg.data
        channel = msg.channel
        if msg.__class__ is _Message and len(data) <= 8 and (channel is None or (
                type(channel) is int and -1 < channel < 128)):
            flags = (msg.is_extended_id | msg.is_remote_frame << 1 | msg.is_error_frame << 2 | msg.is_rx << 3
                     | msg.is_fd << 4 | msg.bitrate_switch << 5 | msg.error_state_indicator << 6)
            return _FRAME.pack(_KIND_FRAME, msg.timestamp + self._offset, msg.arbitration_id, flags, msg.dlc,
                               len(data), -1 if channel is None else channel, bytes(data))
        # pickled as it is (the message is not changed), the child adds the offset
        body = pickle.dumps(msg, pickle.HIGHEST_PROTOCOL)
        return _OTHER.pack(_KIND_OTHER, self._offset, len(body)) + body

    def _send(self, records: bytes, n: int = 1) -> None:
        """One write of ``n`` whole records, or none of them (counted)."""
        if len(records) > _PIPE_BUF or self._broken:  # could be written in part: refused whole
            self.overflows += n
            return
        try:
            os.write(self._fd, records)
        except BlockingIOError:
            self.overflows += n
        except BrokenPipeError:  # the child is gone: stop() says why
            self._broken = True
            self.overflows += n

    def stop(self) -> None:
        """Close the pipe, let the child write what is left and close the file; raises its error if it had one
        (an OutputError naming the file). Idempotent."""
        if self._stopped:
            return
        self._stopped = True
        os.close(self._fd)
        out, err = self._proc.communicate()
        lines = out.decode(errors="replace").splitlines()
        result = json.loads(lines[-1]) if lines else None
        if result is None:
            tail = err.decode(errors="replace").strip().splitlines()
            raise OutputError(f"cannot write {self._named()}: the run's writer process ended with exit code "
                              f"{self._proc.returncode}" + (f" ({tail[-1]})" if tail else ""))
        self.result = result
        self.written = int(result["written"])
        if result.get("error"):
            self._raise(result["error"], "cannot write")

    def _raise(self, error: dict[str, Any], doing: str) -> None:
        path = Path(error["path"]) if error.get("path") else self.path
        if error.get("errno") is not None:
            with files.naming(path, doing):
                raise OSError(error["errno"], error["strerror"])
        raise BusError(error["message"])

    def _kill(self) -> None:
        self._stopped = True
        if self._proc.poll() is None:
            self._proc.kill()
        _, self._stderr = self._proc.communicate()  # (closes the pipes: _stderr_tail reads what it kept)
        try:
            os.close(self._fd)
        except OSError:
            pass
        self.remove_spool()

    def _stderr_tail(self) -> str:
        err = getattr(self, "_stderr", None)
        if err is None:
            err = self._proc.stderr.read() if self._proc.stderr is not None else b""
        tail = err.decode(errors="replace").strip().splitlines()
        return tail[-1] if tail else ""

    def __enter__(self) -> "LogWriterProcess":
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


class Stream:
    """One streamed series on the loop's side: ``append(v)`` (one value) or ``extend(row)`` (a row of ``width``
    values) packs a record into the writer's buffer, a few hundred nanoseconds; a row puts a full buffer into the
    pipe, so the buffer holds whole ticks."""

    __slots__ = ("_w", "_head", "_pack", "_rows")

    def __init__(self, writer: LogWriterProcess, series: int, width: int, rows: bool) -> None:
        self._w = writer
        self._head = _VALUES.pack(_KIND_VALUES, series, width)
        self._pack = struct.Struct(f"<{width}d").pack
        self._rows = rows

    def append(self, value: float) -> None:
        w = self._w
        w._pending += self._head + self._pack(value)
        if len(w._pending) >= _FULL_BYTES:
            w.flush_streams()

    def extend(self, row: tuple[float, ...]) -> None:
        w = self._w
        w._pending += self._head + self._pack(*row)
        if self._rows:
            w._pending_rows += 1
            if len(w._pending) >= _FLUSH_BYTES:
                w.flush_streams()
        elif len(w._pending) >= _FULL_BYTES:
            w.flush_streams()


class RowStream(Stream):
    """The rows' stream: ``append`` takes a row too (as a list of tuples would)."""

    __slots__ = ()

    def append(self, row: tuple[float, ...]) -> None:  # type: ignore[override]
        self.extend(row)


def _error(exc: BaseException, path: str | None = None) -> dict[str, Any]:
    if isinstance(exc, BusError) and isinstance(exc.__cause__, OSError):
        exc = exc.__cause__
    named = {"path": path} if path else {}
    if isinstance(exc, OSError) and exc.errno is not None:
        return {"errno": exc.errno, "strerror": exc.strerror or str(exc), **named}
    return {"message": str(exc), **named}


def _say(answer: dict[str, Any]) -> None:
    os.write(1, (json.dumps(answer) + "\n").encode())


def _decode(buf: bytearray, start: int, write: Any, stream: Any = None) -> int:
    """Write the whole records of ``buf`` from ``start`` (CAN log records with ``write``, stream values and the
    end record with ``stream(series, bytes)``, series -1 for the end); returns where the first incomplete one
    begins."""
    n = len(buf)
    pos = start
    frame_size, other_size, origin_size = _FRAME.size, _OTHER.size, _ORIGIN.size
    values_size, end_size = _VALUES.size, _END.size
    while pos < n:
        kind = buf[pos]
        if kind == _KIND_FRAME:
            if n - pos < frame_size:
                break
            _, ts, can_id, flags, dlc, length, channel, data = _FRAME.unpack_from(buf, pos)
            pos += frame_size
            write(_Message(timestamp=ts, arbitration_id=can_id, is_extended_id=bool(flags & 1),
                           is_remote_frame=bool(flags & 2), is_error_frame=bool(flags & 4), is_rx=bool(flags & 8),
                           is_fd=bool(flags & 16), bitrate_switch=bool(flags & 32),
                           error_state_indicator=bool(flags & 64), dlc=dlc, data=data[:length],
                           channel=None if channel < 0 else channel, check=False))
        elif kind == _KIND_OTHER:
            if n - pos < other_size:
                break
            _, offset, size = _OTHER.unpack_from(buf, pos)
            if n - pos < other_size + size:
                break
            msg = pickle.loads(bytes(buf[pos + other_size:pos + other_size + size]))
            msg.timestamp += offset
            write(msg)
            pos += other_size + size
        elif kind == _KIND_ORIGIN:
            if n - pos < origin_size:
                break
            write(_ORIGIN.unpack_from(buf, pos)[1], origin=True)
            pos += origin_size
        elif kind == _KIND_VALUES:
            if n - pos < values_size:
                break
            _, series, width = _VALUES.unpack_from(buf, pos)
            if n - pos < values_size + 8 * width:
                break
            stream(series, bytes(buf[pos + values_size:pos + values_size + 8 * width]))
            pos += values_size + 8 * width
        elif kind == _KIND_END:
            if n - pos < end_size:
                break
            size = _END.unpack_from(buf, pos)[1]
            if n - pos < end_size + size:
                break
            stream(-1, bytes(buf[pos + end_size:pos + end_size + size]))
            pos += end_size + size
        else:
            raise BusError(f"CAN log pipe: unknown record kind {kind} at byte {pos}")
    return pos


class _Outputs:
    """The child's streamed outputs: spool files and trace.csv written every CHUNK_S, recording.rrd every
    RECORDING_CHUNK_S."""

    def __init__(self, config: dict[str, Any]) -> None:
        from hil.outputs import recorder

        self._recorder = recorder
        self.spool = config.get("spool")
        self._spools: dict[int, Any] = {}
        self._rows = bytearray()
        self._frame_t = bytearray()
        self._frame_latency = bytearray()
        self.history: Any = None
        self.rows = 0
        self.trace_path = config.get("trace")
        self.trace = None
        self.recording = None
        self.rrd_path = None
        if self.trace_path:
            self.trace = open(self.trace_path, "r+b")  # created by the run (files.create_new)
            self.trace.write(recorder.TRACE_HEADER)
        rec = config.get("recording")
        if rec:
            self.rrd_path = rec["path"]
            self.recording = recorder.StreamedRecording(Path(rec["path"]), pole_length=rec["pole_length"],
                                                        recording_name=rec["recording_name"],
                                                        period_s=rec["period_s"])
        self._names = list(SERIES)
        self._rec_tables: list[np.ndarray] = []  # the ticks not yet sent to the recording
        self._next_recording = time.monotonic() + RECORDING_CHUNK_S

    def value(self, series: int, data: bytes) -> None:
        if series < 0:
            self.history = pickle.loads(data)
            return
        if self.spool:
            f = self._spools.get(series)
            if f is None:
                f = self._spools[series] = open(Path(self.spool) / f"{self._names[series]}.f64", "ab")
            f.write(data)
        if series == 0:
            self._rows += data
            self.rows += 1
        elif series == 1 and self.recording is not None:
            self._frame_t += data
        elif series == 2 and self.recording is not None:
            self._frame_latency += data

    def chunk(self, final: bool = False) -> None:
        """Write what came since the last chunk (to the recording: since its last, every RECORDING_CHUNK_S)."""
        path = None
        try:
            if self._rows:
                table = np.frombuffer(bytes(self._rows), dtype="<f8").reshape(-1, SERIES["rows"])
                self._rows.clear()
                if self.trace is not None:
                    path = self.trace_path
                    cols = {name: table[:, i] for i, name in enumerate(self._recorder.TRACE_COLUMNS)}
                    self._recorder.write_trace_rows(self.trace, cols)
                    self.trace.flush()
                if self.recording is not None:
                    self._rec_tables.append(table)
            if self.recording is not None and (final or time.monotonic() >= self._next_recording):
                self._next_recording = time.monotonic() + RECORDING_CHUNK_S
                path = self.rrd_path
                if self._rec_tables:
                    self.recording.rows(np.concatenate(self._rec_tables))
                    self._rec_tables.clear()
                if self._frame_t:
                    n = min(len(self._frame_t), len(self._frame_latency)) // 8
                    t = np.frombuffer(bytes(self._frame_t[:8 * n]), dtype="<f8")
                    lat = np.frombuffer(bytes(self._frame_latency[:8 * n]), dtype="<f8")
                    del self._frame_t[:8 * n], self._frame_latency[:8 * n]
                    self.recording.frames(t, lat)
                self.recording.flush()  # on disk now, not in rerun's batcher: a killed run keeps it
            for f in self._spools.values():
                path = f.name
                f.flush()
        except Exception as exc:
            raise _Failed(exc, path) from exc

    def close(self) -> None:
        """The last chunk, the recording finished (the CAN nodes' series, the dashboard), every file closed."""
        path = None
        try:
            self.chunk(final=True)
            for f in self._spools.values():
                path = f.name
                f.close()
            if self.trace is not None:
                path = self.trace_path
                self.trace.close()
            if self.recording is not None:
                path = self.rrd_path
                t = np.empty(0)
                end = self.history or {}
                if end.get("can") and self.spool:
                    rows = np.fromfile(Path(self.spool) / "rows.f64", dtype="<f8") if self.rows else np.empty(0)
                    t = rows.reshape(-1, SERIES["rows"])[:, 0].copy()
                self.recording.finish(end.get("can"), t, end.get("secoc_bursts", ()))
                self._recorder.check_rrd_complete(Path(self.rrd_path))
        except _Failed:
            raise
        except Exception as exc:
            raise _Failed(exc, path) from exc


class _Failed(Exception):
    """A streamed output failed (the file named)."""

    def __init__(self, exc: BaseException, path: str | None) -> None:
        super().__init__(str(exc))
        self.exc, self.path = exc, path


class _Listener:
    """The other senders' frames of a real-time run (a restbus), logged by this process from a bus of its own
    (``listen``: python-can's ``interface``, ``channel``, ``bitrate``, ``options`` and the ``filters`` that pass
    those IDs only, in the kernel on udp_multicast and SocketCAN), so that the loop never receives them. The
    loop's frames and these are written in time order: each is held until ``HOLD_S`` after its time (a frame
    the loop hands over later than that is written as it comes)."""

    HOLD_S = 0.05

    def __init__(self, listen: dict[str, Any]) -> None:
        self.bus = open_bus(listen["interface"], listen["channel"], listen.get("bitrate"),
                            **listen.get("options", {}))
        set_acceptance_filters(self.bus, listen["filters"])
        self.origin: float | None = None
        self.pending: list[Any] = []

    def write_due(self, log: CanLogWriter, final: bool) -> None:
        while (msg := self.bus.recv(0)) is not None:
            msg.timestamp = rx_time(msg)
            if self.origin is not None and msg.timestamp >= self.origin and not msg.is_error_frame:
                self.pending.append(msg)
        if not self.pending:
            return
        self.pending.sort(key=lambda m: m.timestamp)
        due = len(self.pending) if final else bisect.bisect_right(
            self.pending, time.time() - self.HOLD_S, key=lambda m: m.timestamp)
        if due:
            log.write_many(self.pending[:due])
            del self.pending[:due]

    def close(self) -> None:
        self.bus.shutdown()


def _child(config: dict[str, Any]) -> int:
    """The writer process: the files open, ``ready`` said, then the pipe (stdin) read until its end."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    path, period_s = config.get("can_log"), float(config["period_s"])
    log = None
    try:
        if path:
            log = CanLogWriter(path, node=config["node"])
    except (OSError, BusError) as exc:
        _say({"error": _error(exc, path)})
        return 1
    try:
        outputs = _Outputs(config)
    except Exception as exc:
        if log is not None:
            log.stop()
        _say({"error": _error(exc, config.get("trace") or (config.get("recording") or {}).get("path"))})
        return 1
    listener = None
    if log is not None and config.get("listen"):
        try:
            listener = _Listener(config["listen"])
        except (OSError, BusError, can.CanError) as exc:
            log.stop()
            outputs.close()
            _say({"error": _error(exc, path)})
            return 1
    _say({"ready": True})
    error: dict[str, Any] | None = None

    def write(msg: Any, origin: bool = False) -> None:
        if log is None:
            return
        if origin:
            log.set_origin(msg)
            if listener is not None:
                listener.origin = msg
        elif listener is not None:
            listener.pending.append(msg)  # in time order with the bus's own frames (below)
        else:
            log.write(msg)

    os.set_blocking(0, False)
    buf = bytearray()
    next_chunk = time.monotonic() + CHUNK_S
    while True:
        try:
            chunk = os.read(0, PIPE_BYTES)
        except BlockingIOError:
            chunk = None
        if error is None and chunk:
            buf += chunk
            try:
                del buf[:_decode(buf, 0, write, outputs.value)]
            except Exception as exc:  # a full disk: kept for the end, the rest of the pipe is read and dropped
                error = _error(exc, path)
                buf.clear()
        if error is None and listener is not None:
            try:
                listener.write_due(log, final=chunk == b"")
            except Exception as exc:
                error = _error(exc, path)
        if error is None and (chunk == b"" or time.monotonic() >= next_chunk):
            next_chunk = time.monotonic() + CHUNK_S
            try:
                outputs.chunk()
            except _Failed as exc:
                error = _error(exc.exc, exc.path)
        if chunk == b"":
            break
        if chunk is None:
            time.sleep(period_s)
    if listener is not None:
        listener.close()
    for close, named in ((outputs.close if error is None else None, None), (log.stop if log else None, path)):
        if close is None:
            continue
        try:
            close()
        except _Failed as exc:
            error = error or _error(exc.exc, exc.path)
        except Exception as exc:
            error = error or _error(exc, named)
    written = (log.frames + log.state_changes) if log is not None else 0
    try:
        _say({"written": written, "rows": outputs.rows, "error": error})
    except OSError:  # the run's process is gone: nobody will read the spool
        if config.get("spool"):
            shutil.rmtree(config["spool"], ignore_errors=True)
    return 0


if __name__ == "__main__":
    code = _child(json.loads(sys.argv[1]))
    # every file is closed (or given up on) and the answer said: end without the interpreter's teardown, in
    # which a recording stream rerun could not flush (a full disk) would wait forever
    os._exit(code)
