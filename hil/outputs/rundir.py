"""The files of a run (recording.rrd, can.blf|asc, trace.csv, metrics.json, scenario.toml) and its metrics.

A run's folder is claimed first (:func:`claim_out_dir`): locked against a second run, refused when it holds
files that are not a run's, emptied of a previous run's files with ``overwrite``. Every file is written without
following a symbolic link; metrics.json is written last and atomically, so a folder that holds metrics.json
holds a complete run. OS errors become one OutputError naming the file (exit code 3).
"""
from __future__ import annotations

import contextlib
import errno
import fcntl
import math
import os
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from bus.canlog import CanLogWriter
from bus.errors import BusError
from controller.metrics import is_stabilized, overshoot, settling_time, undershoot
from hil.errors import ConfigError, OutputError
from hil.outputs import files
from hil.outputs.recorder import RunBuffers, write_metrics, write_recording, write_trace_file
from hil.outputs.recording_process import RecordingProcess
from hil.realtime import rt
from hil.realtime.writer import LogWriterProcess
from hil.rig.scenario import Scenario

FELL_RAD = math.pi / 2        # the pendulum has fallen past horizontal
LOCK_FILE = ".cartpole-hil.lock"
#: What a run writes into its folder; metrics.json last. A folder holding anything else is not a run's.
RUN_FILES = ("scenario.toml", "can.blf", "can.asc", "trace.csv", "recording.rrd", "cartpole.dbc", "metrics.json")


class OutDir:
    """A claimed output folder: locked (``fcntl.flock`` on its lock file) until :meth:`release`."""

    def __init__(self, path: Path, fd: int, created: list[Path]) -> None:
        self.path = path
        self._fd = fd
        self._created = created  # folders this claim made, innermost last

    def release(self, *, keep: bool = True) -> None:
        """Unlock; with ``keep=False`` (nothing was written) remove the lock file and the folders made."""
        if self._fd < 0:
            return
        if not keep and _entries(self.path) <= {LOCK_FILE}:
            with contextlib.suppress(OSError):
                os.unlink(self.path / LOCK_FILE)
            for folder in reversed(self._created):
                with contextlib.suppress(OSError):
                    folder.rmdir()
        os.close(self._fd)
        self._fd = -1

    def __enter__(self) -> "OutDir":
        return self

    def __exit__(self, kind: Any, exc: Any, tb: Any) -> None:
        self.release(keep=kind is None or any((self.path / name).exists() for name in RUN_FILES))


def claim_out_dir(out: str | os.PathLike, *, overwrite: bool = False) -> OutDir:
    """Create (if needed), lock and check a run's output folder.

    Refused (ConfigError, exit 2): an empty name, a path that is or lies below a file, a folder another run is
    writing (its lock is held), a folder holding files that are not a run's, and one holding a run without
    ``overwrite`` (with it, the previous run's files are removed first). OutputError (exit 3) when the OS refuses
    to create the folder or the lock file.
    """
    text = os.fspath(out)
    if not text.strip():
        raise ConfigError("--out must name a folder, got an empty name")
    path = Path(text)
    created = _make_folders(path)
    fd = _lock(path)
    claim = OutDir(path, fd, created)
    try:
        _check_contents(path, overwrite)
    except BaseException:
        claim.release(keep=False)
        raise
    return claim


def _make_folders(path: Path) -> list[Path]:
    missing = []
    p = path
    while not os.path.lexists(p) and p != p.parent:
        missing.append(p)
        p = p.parent
    if os.path.lexists(p) and not p.is_dir():
        what = "is a file" if p == path else f"lies below {p}, which is a file"
        raise ConfigError(f"--out {path} {what}, not a folder")
    created = []
    for folder in reversed(missing):
        try:
            folder.mkdir()
        except FileExistsError:
            if not folder.is_dir():
                raise ConfigError(f"--out {path}: {folder} is a file, not a folder") from None
            continue
        except OSError as exc:
            raise OutputError(f"cannot create --out folder {folder}: {files.reason(exc)}") from exc
        created.append(folder)
    return created


def _lock(path: Path) -> int:
    lock = path / LOCK_FILE
    for _ in range(10):
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
        except OSError as exc:
            if exc.errno == errno.ELOOP:
                raise ConfigError(f"--out {path}: {LOCK_FILE} is a symbolic link") from None
            raise OutputError(f"cannot create {lock}: {files.reason(exc)}") from exc
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise ConfigError(f"--out {path} is in use by another run (its {LOCK_FILE} is locked)") from None
            raise OutputError(f"cannot lock {lock}: {files.reason(exc)}") from exc
        try:  # the file locked must still be the one with the name (a releasing run may have removed it)
            same = os.path.samestat(os.fstat(fd), os.stat(lock, follow_symlinks=False))
        except FileNotFoundError:
            same = False
        if same:
            return fd
        os.close(fd)
    raise OutputError(f"cannot lock {lock}: it keeps being replaced")


def _entries(path: Path) -> set[str]:
    try:
        return set(os.listdir(path))
    except OSError:
        return set()


def _is_run_file(name: str) -> bool:
    return name in RUN_FILES or name == LOCK_FILE or (
        name.startswith(".") and ".tmp-" in name and name[1:].split(".tmp-")[0] in RUN_FILES)


def _check_contents(path: Path, overwrite: bool) -> None:
    try:
        names = set(os.listdir(path))
    except OSError as exc:
        raise OutputError(f"cannot read --out folder {path}: {files.reason(exc)}") from exc
    foreign = sorted(n for n in names if not _is_run_file(n) or not _plain_file(path / n))
    if foreign:
        shown = ", ".join(foreign[:5]) + (", ..." if len(foreign) > 5 else "")
        raise ConfigError(f"--out {path} holds files that are not a run's ({shown}): choose another folder")
    previous = sorted(names - {LOCK_FILE})
    if not previous:
        return
    if not overwrite:
        what = "a run" if "metrics.json" in names else "an unfinished run"
        raise ConfigError(f"--out {path} already holds {what} (choose another folder or pass --overwrite)")
    # metrics.json first: from its removal on the folder no longer claims to hold a complete run
    for name in sorted(previous, key=lambda n: n != "metrics.json"):
        with files.naming(path / name, "cannot remove"):
            os.unlink(path / name)


def _plain_file(p: Path) -> bool:
    return p.is_file() and not p.is_symlink()


class _LogWriter(CanLogWriter):
    """The run's CAN log writer; an OS error (a full disk) names the file."""

    def write(self, msg: Any) -> None:
        try:  # a try costs nothing until it catches: no context manager per frame
            CanLogWriter.write(self, msg)
        except (OSError, BusError):
            with files.naming(self.path):
                raise

    on_message_received = write  # the channel's listener call, without CanLogWriter's forwarding

    def write_many(self, msgs: list[Any]) -> None:
        try:
            CanLogWriter.write_many(self, msgs)
        except (OSError, BusError):
            with files.naming(self.path):
                raise

    def stop(self) -> None:
        with files.naming(self.path):
            super().stop()


def open_can_log(sc: Scenario, out_dir: Path) -> Any:
    """A lockstep run's CAN log (the controller's view of the bus, bus.canlog), written by the channel directly,
    in simulation time; None for ``bus.log_format = none``. Real time: :func:`open_realtime_writer`."""
    fmt = sc["bus.log_format"]
    if fmt == "none":
        return None
    path = Path(out_dir) / f"can.{fmt}"
    files.create_new(path)  # refused if anything, a link included, has the name
    with files.naming(path, "cannot create"):
        return _LogWriter(path)


def open_realtime_writer(sc: Scenario, out_dir: Path, *, record: bool, cpus: set[int] | None = None,
                         node: str = "controller", listen: dict[str, Any] | None = None) -> LogWriterProcess | None:
    """The writer process of a real-time run (hil.realtime.writer) on ``cpus``: the CAN log (with ``record``
    and a log format), trace.csv (``record.trace``) and recording.rrd (with ``record`` and ``record.rerun``),
    streamed from the loop, each file created here first; every stream spooled for the metrics. None when the
    run writes none of them. ``listen``: a bus the writer opens itself to log other senders' frames (a
    restbus's; hil.realtime.writer's ``_Listener``)."""
    out_dir = Path(out_dir)
    fmt = sc["bus.log_format"]
    log = out_dir / f"can.{fmt}" if record and fmt != "none" else None
    trace = out_dir / "trace.csv" if sc["record.trace"] else None
    rrd = out_dir / "recording.rrd" if record and sc["record.rerun"] else None
    if log is None and trace is None and rrd is None:
        return None
    for path in (log, trace, rrd):
        if path is not None:
            files.create_new(path)  # refused if anything, a link included, has the name
    period = sc["controller.period_s"] if node == "controller" else sc["sensor.period_s"]
    recording = None if rrd is None else {"path": str(rrd), "pole_length": sc["plant.l"],
                                          "recording_name": out_dir.name, "period_s": period}
    return LogWriterProcess(log, node=node, cpus=cpus, trace=trace, recording=recording, spool=True,
                            listen=listen if log is not None else None)


def response_metrics(t: np.ndarray, x: np.ndarray, phi: np.ndarray, interrupted: bool) -> dict[str, Any]:
    """The response keys of metrics.json (settling with the 2% band of controller.metrics) of x and phi over t;
    the plant and controller nodes give the signals each side has."""
    n = t.size
    fell = bool(n and np.max(np.abs(phi)) >= FELL_RAD)
    return {
        "stabilized": bool(n and not fell and not interrupted and is_stabilized(t, phi)),
        "fell": fell,
        "interrupted": interrupted,
        "settling_time_x_s": settling_time(t, x) if n else None,
        "settling_time_phi_s": settling_time(t, phi) if n else None,
        "overshoot_x_m": overshoot(x) if n else None,
        "undershoot_phi_rad": undershoot(phi) if n else None,
        "final_abs_phi_rad": float(abs(phi[-1])) if n else None,
        "final_abs_x_m": float(abs(x[-1])) if n else None,
        "max_abs_x_m": float(np.max(np.abs(x))) if n else None,
    }


def compute_metrics(sc: Scenario, a: Mapping[str, np.ndarray], rig: Mapping[str, Any], *,
                    wall_time_s: float, interrupted: bool) -> dict[str, Any]:
    """metrics.json: the keys of docs/ARCHITECTURE.md, SI units; settling with the 2% band of controller.metrics."""
    t, phi = a["t"], a["phi"]
    n = t.size
    err = a["phi_dot_hat"] - a["phi_dot"] if sc["controller.observer"] != "none" else np.zeros(n)
    lat = np.asarray(rig["latencies"], dtype=float)
    sim = float(rig["sim_time_s"])
    m: dict[str, Any] = {
        **response_metrics(t, a["x"], phi, interrupted),
        "observer_rms_error": float(np.sqrt(np.mean(err ** 2))) if n else None,
        "observer_max_error": float(np.max(err)) if n else None,
        "observer_min_error": float(np.min(err)) if n else None,
        "frames_sent": int(rig["frames_sent"]),
        "frames_delivered": int(rig["frames_delivered"]),
        "frames_dropped": int(rig["frames_dropped"]),
        "frames_rejected": int(rig["frames_rejected"]),
        "frames_corrupted": int(rig["frames_corrupted"]),
        "retransmissions": int(rig["retransmissions"]),
        "bus_load": float(rig["busy_time_s"] / sim) if sim > 0 else 0.0,
        "latency_mean_s": float(lat.mean()) if lat.size else None,
        "latency_max_s": float(lat.max()) if lat.size else None,
        "sim_time_s": sim,
        "wall_time_s": float(wall_time_s),
        "real_time_factor": float(sim / wall_time_s) if wall_time_s > 0 else None,
        # real time: the lateness keys, null when no tick ran; lockstep has no deadlines, so no lateness keys
        **(rt.lateness_metrics(rig["lateness"]) if sc["run.mode"] == "realtime" else {"deadline_misses": 0}),
        "watchdog_trips": int(rig["watchdog_trips"]),
        "encoder_saturations": int(rig["encoder_saturations"]),
        "controller_ticks": int(n),
        "firmware": dict(rig["firmware"]),
        "ioboard": dict(rig["ioboard"]),
    }
    if rig.get("restbus"):  # a restbus run (bus.restbus): what it sent, and the rig's latency per message
        m["restbus"] = rig["restbus"]
        if "latency_by_message" in rig:  # the channel model's (a real bus times its frames itself)
            m["latency_by_message"] = rig["latency_by_message"]
    if rig.get("secoc"):
        m["secoc"] = rig["secoc"]  # per receiver: ok, mac_failed, freshness_failed (the plant: its bursts too)
    if rig.get("can_nodes"):
        m["can_nodes"] = rig["can_nodes"]  # per node: state, TEC/REC and their maxima, time in each state
    return m


def write_run(out_dir: Path, sc: Scenario, arrays: Mapping[str, np.ndarray], buffers: RunBuffers,
              metrics: Mapping[str, Any], *, record: bool, streamed: bool = False,
              recording_process: RecordingProcess | None = None) -> list[Path]:
    """Write the run's files after its CAN log was closed, each atomically, metrics.json last; ``streamed``:
    trace.csv and recording.rrd were written while the run went (:func:`open_realtime_writer`), and are only
    made durable here. ``recording_process``: started with the run, it writes recording.rrd and trace.csv while
    this writes the other files (hil.outputs.recording_process); where it gives no answer, both are written here.

    Call it with the terminating signals held (hil.rig.signals.deferred). Raises OutputError naming the file.
    """
    out_dir = Path(out_dir)
    written = [out_dir / "scenario.toml"]
    rrd = out_dir / "recording.rrd"
    recording = record and sc["record.rerun"] and not streamed
    trace = out_dir / "trace.csv" if sc["record.trace"] and not streamed else None
    # first: it writes the recording and trace.csv while the files below are written
    handed = recording and recording_process is not None and recording_process.hand_over(
        rrd, arrays, buffers, pole_length=sc["plant.l"], recording_name=out_dir.name, trace=trace,
        period_s=sc["controller.period_s"])
    try:
        written += _log_and_trace(out_dir, sc, arrays, record=record, streamed=streamed, trace=not handed)
    except BaseException:
        if handed:  # the recording is finished all the same; the first error is the one reported
            with contextlib.suppress(Exception):
                recording_process.finish()
        raise
    if recording:
        if not (handed and recording_process.finish()):  # where it gave no answer, both are written here
            if trace is not None and handed:
                written.append(write_trace_file(trace, arrays))
            write_recording(rrd, arrays, buffers, pole_length=sc["plant.l"], recording_name=out_dir.name,
                            period_s=sc["controller.period_s"])
        elif trace is not None:
            written.append(trace)
        written.append(rrd)
    written.append(files.write_atomic(out_dir / "metrics.json", lambda tmp: write_metrics(tmp, metrics)))
    files.fsync_dir(out_dir)
    return written


def _log_and_trace(out_dir: Path, sc: Scenario, arrays: Mapping[str, np.ndarray], *, record: bool,
                   streamed: bool, trace: bool = True) -> list[Path]:
    """The CAN log made durable and its DBC, and trace.csv (written here, or made durable when ``streamed``;
    not with ``trace`` False, when the recording process writes it)."""
    # here, not at the top: `cartpole-hil run --help` imports this module, and these bring the codec and
    # cantools (a tenth of a second); a run has them loaded by now
    from bus.codec import write_effective_dbc
    from hil.rig.wiring import codec_config

    written = []
    fmt = sc["bus.log_format"]
    if record and fmt != "none":
        log = out_dir / f"can.{fmt}"
        with files.naming(log):
            files.fsync_file(log)
        written.append(log)
        # the DBC with this run's scaling (encoder counts, cart and force resolution): it decodes the log exactly
        written.append(files.write_atomic(out_dir / "cartpole.dbc",
                                          lambda tmp: write_effective_dbc(codec_config(sc), tmp)))
    if streamed:
        for name, on in (("trace.csv", sc["record.trace"]), ("recording.rrd", record and sc["record.rerun"])):
            if on:
                with files.naming(out_dir / name):
                    files.fsync_file(out_dir / name)
                written.append(out_dir / name)
    elif sc["record.trace"] and trace:
        written.append(write_trace_file(out_dir / "trace.csv", arrays))
    return written
