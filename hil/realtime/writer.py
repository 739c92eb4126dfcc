"""Writing the CAN log of a real-time run in a separate process, fed through a pipe that never blocks the loop.

The loop hands each CAN frame to :meth:`LogWriterProcess.on_message_received`: the frame is packed into a
25-byte record and written to a non-blocking pipe (one ``os.write``, a few microseconds, never waiting). A child
process (``python -m hil.realtime.writer``) reads the pipe every ``period_s`` and writes the frames with
:class:`bus.canlog.CanLogWriter` (python-can's BLF/ASC/MF4 writers, whose encoding and zlib compression take
milliseconds). When the pipe is full the frame is counted in ``overflows``, not written: the loop never waits
for the disk.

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
the offset to add to its timestamp ``d``, length ``I`` and the pickle; kind 2, the log's origin: ``d``.
"""
from __future__ import annotations

import fcntl
import json
import os
import pickle
import select
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import can

from bus.canlog import CanLogWriter
from bus.errors import BusError
from hil.errors import OutputError
from hil.outputs import files

#: The pipe's capacity asked of the kernel (F_SETPIPE_SZ): about 10 s of the rig's CAN traffic at 1 kHz.
PIPE_BYTES = 1 << 20
_F_SETPIPE_SZ = getattr(fcntl, "F_SETPIPE_SZ", 1031)
_FRAME = struct.Struct("<BdIBBBb8s")
_OTHER = struct.Struct("<BdI")
_ORIGIN = struct.Struct("<Bd")
_KIND_FRAME, _KIND_OTHER, _KIND_ORIGIN = 0, 1, 2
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
        The log file (``.blf``, ``.asc`` or ``.mf4``), see :class:`bus.canlog.CanLogWriter`.
    node
        The node whose view the log is.
    cpus
        CPUs the child may run on (those the loop does not use); None leaves it unplaced.
    period_s
        How often the child reads the pipe.
    pipe_bytes
        Capacity asked for the pipe; the kernel may grant less (see ``setup``).

    Raises
    ------
    OutputError
        The log cannot be created (the OS's reason and the file named).
    BusError
        The file name is not a CAN log.
    """

    def __init__(self, path: str | Path, *, node: str = "controller", cpus: set[int] | None = None,
                 period_s: float = 0.01, pipe_bytes: int = PIPE_BYTES, ready_timeout_s: float = 60.0) -> None:
        self.path = Path(path)
        self.node = node
        self.overflows = 0
        self.written = 0
        self.setup: dict[str, Any] = {"process": True}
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
                [sys.executable, "-m", "hil.realtime.writer", str(self.path), node, repr(float(period_s))],
                stdin=rfd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True,
                env={**os.environ, "PYTHONPATH": _import_path()})
        except BaseException:
            os.close(self._fd)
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
            raise OutputError(f"cannot create {self.path}: the CAN log writer process did not start ({detail})")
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
            raise OutputError(f"cannot write {self.path}: the CAN log writer process ended with exit code "
                              f"{self._proc.returncode}" + (f" ({tail[-1]})" if tail else ""))
        self.written = int(result["written"])
        if result.get("error"):
            self._raise(result["error"], "cannot write")

    def _raise(self, error: dict[str, Any], doing: str) -> None:
        if error.get("errno") is not None:
            with files.naming(self.path, doing):
                raise OSError(error["errno"], error["strerror"])
        raise BusError(error["message"])

    def _kill(self) -> None:
        self._stopped = True
        if self._proc.poll() is None:
            self._proc.kill()
        self._proc.communicate()
        try:
            os.close(self._fd)
        except OSError:
            pass

    def _stderr_tail(self) -> str:
        err = self._proc.stderr.read() if self._proc.stderr is not None else b""
        tail = err.decode(errors="replace").strip().splitlines()
        return tail[-1] if tail else ""

    def __enter__(self) -> "LogWriterProcess":
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _import_path() -> str:
    """PYTHONPATH for the child: the folder this package is imported from first, so the child runs this code."""
    root = str(Path(__file__).resolve().parents[2])
    rest = os.environ.get("PYTHONPATH", "")
    return root + (os.pathsep + rest if rest else "")


def _error(exc: BaseException) -> dict[str, Any]:
    if isinstance(exc, BusError) and isinstance(exc.__cause__, OSError):
        exc = exc.__cause__
    if isinstance(exc, OSError) and exc.errno is not None:
        return {"errno": exc.errno, "strerror": exc.strerror or str(exc)}
    return {"message": str(exc)}


def _say(answer: dict[str, Any]) -> None:
    os.write(1, (json.dumps(answer) + "\n").encode())


def _decode(buf: bytearray, start: int, write: Any) -> int:
    """Write the whole records of ``buf`` from ``start``; returns where the first incomplete one begins."""
    n = len(buf)
    pos = start
    frame_size, other_size, origin_size = _FRAME.size, _OTHER.size, _ORIGIN.size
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
        else:
            raise BusError(f"CAN log pipe: unknown record kind {kind} at byte {pos}")
    return pos


def _child(path: str, node: str, period_s: float) -> int:
    """The writer process: the log open, ``ready`` said, then the pipe (stdin) read until its end."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    try:
        log = CanLogWriter(path, node=node)
    except (OSError, BusError) as exc:
        _say({"error": _error(exc)})
        return 1
    _say({"ready": True})
    error: dict[str, Any] | None = None

    def write(msg: Any, origin: bool = False) -> None:
        if origin:
            log.set_origin(msg)
        else:
            log.write(msg)

    os.set_blocking(0, False)
    buf = bytearray()
    while True:
        try:
            chunk = os.read(0, PIPE_BYTES)
        except BlockingIOError:
            time.sleep(period_s)
            continue
        if error is None and chunk:
            buf += chunk
            try:
                del buf[:_decode(buf, 0, write)]
            except Exception as exc:  # a full disk: kept for the end, the rest of the pipe is read and dropped
                error = _error(exc)
                buf.clear()
        if not chunk:
            break
    try:
        log.stop()
    except Exception as exc:
        error = error or _error(exc)
    _say({"written": log.frames + log.state_changes, "error": error})
    return 0


if __name__ == "__main__":
    sys.exit(_child(sys.argv[1], sys.argv[2], float(sys.argv[3])))
