"""Recording of a run: buffers filled in the loop, written in columns at the end (or on Ctrl-C).

The loop appends plain floats to lists (tens of nanoseconds a value); ``rerun`` gets them as columns through
``send_columns`` (per-scalar ``rr.log`` would cost about 35 us a value and make the rig slow). The trace, the
metrics and the resolved scenario are written beside the recording; the CAN log is written while the run goes.
"""
from __future__ import annotations

import array
import errno
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from hil.outputs import files

TRACE_COLUMNS = ("t", "x", "x_dot", "phi", "phi_dot", "phi_meas", "phi_dot_hat", "u_cmd", "u_applied")
# Extra per-tick series kept for the recording (not in trace.csv's fixed column set).
EXTRA_COLUMNS = ("x_meas", "x_dot_hat", "d", "state", "sent", "delivered", "dropped", "rejected")
ROW_COLUMNS = TRACE_COLUMNS + EXTRA_COLUMNS


class RunBuffers:
    """Column buffers of one run: one row per controller tick, plus one row per delivered frame.

    A loop fills either ``rows`` (a tuple per tick) or ``flat`` (the same values one after the other, as
    doubles: the lockstep loop's, no object per tick for the garbage collector to visit and one copy into the
    columns at the end).
    """

    def __init__(self) -> None:
        self.rows: list[tuple[float, ...]] = []  # one tuple per tick, in ROW_COLUMNS order
        self.flat = array.array("d")  # or: the rows' values in order (extend with a tuple per tick)
        self.frame_t: list[float] = []
        self.frame_latency: list[float] = []
        self.input_t: list[float] = []  # every change of the FMU inputs (applied force, disturbance)
        self.input_u: list[float] = []
        self.input_d: list[float] = []
        # each CAN node's fault confinement, as bus.channel.Channel.error_counter_history gives it (step series:
        # {node: {"t", "tec", "rec", "state"}}); None on a real bus, whose controllers keep their counters
        self.can_error_history: Mapping[str, Mapping[str, list]] | None = None
        # SecOC: the plant's bursts of refused ForceCommand frames, (start time, frames in a row), after the run
        self.secoc_bursts: list[tuple[float, int]] = []
        self._table: np.ndarray | None = None  # the rows read back from a writer's spool (:meth:`collect`)

    def stream_to(self, writer: Any) -> None:
        """Real time: every series goes to ``writer``'s streams (hil.realtime.writer) instead of memory; after the
        writer stopped, :meth:`collect` reads them back."""
        self.rows = self.flat = writer.stream("rows")
        self.frame_t, self.frame_latency = writer.stream("frame_t"), writer.stream("frame_latency")
        self.input_t, self.input_u, self.input_d = (writer.stream(n) for n in ("input_t", "input_u", "input_d"))

    def collect(self, writer: Any) -> None:
        """The streamed series, from ``writer``'s spool (after it stopped); the spool removed."""
        self._table = writer.spooled("rows")
        self.rows, self.flat = [], array.array("d")
        self.frame_t, self.frame_latency = writer.spooled("frame_t"), writer.spooled("frame_latency")
        self.input_t, self.input_u, self.input_d = (writer.spooled(n) for n in ("input_t", "input_u", "input_d"))

    def arrays(self) -> dict[str, np.ndarray]:
        if self._table is not None:
            table = self._table
        elif self.flat:
            table = np.frombuffer(self.flat, dtype=float).reshape(-1, len(ROW_COLUMNS))
        else:
            table = np.asarray(self.rows, dtype=float).reshape(-1, len(ROW_COLUMNS))
        return {name: table[:, i].copy() for i, name in enumerate(ROW_COLUMNS)}

    def __len__(self) -> int:
        if self._table is not None:
            return len(self._table)
        return len(self.rows) + len(self.flat) // len(ROW_COLUMNS)


def write_trace(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    """trace.csv: the fixed columns, each double as the shortest text that reads back to it exactly (Arrow's CSV
    writer, in C++; ``nan``, ``inf``, ``-0`` as such), so equal runs give equal bytes; a sixth of the time of
    formatting the same rows in Python."""
    with open(path, "wb") as f:
        f.write(TRACE_HEADER)
        write_trace_rows(f, arrays)


def write_trace_file(path: Path, arrays: Mapping[str, np.ndarray]) -> Path:
    """trace.csv (:func:`write_trace`) written atomically; OutputError naming it."""
    return files.write_atomic(path, lambda tmp: write_trace(tmp, arrays))


TRACE_HEADER = (",".join(TRACE_COLUMNS) + "\n").encode()


def write_trace_rows(f: Any, arrays: Mapping[str, np.ndarray]) -> None:
    """Append rows of trace.csv to the open binary file ``f`` (no header), in :func:`write_trace`'s number format:
    a trace written in chunks (a real-time run's, streamed) has the bytes of one written at once."""
    # pyarrow only when a trace is written: `cartpole-hil run --help` imports this module
    import pyarrow as pa
    import pyarrow.csv as pa_csv

    # each column wraps the array's own bytes (Array.from_buffers): pa.table() and pa.array() would first ask
    # whether the data is a pandas object, importing pandas for nothing (docs/ARCHITECTURE.md, "Start-up")
    columns = [np.ascontiguousarray(arrays[name], dtype=np.float64) for name in TRACE_COLUMNS]
    table = pa.Table.from_arrays(
        [pa.Array.from_buffers(pa.float64(), len(c), [None, pa.py_buffer(c)]) for c in columns],
        names=list(TRACE_COLUMNS))
    if table.num_rows:
        pa_csv.write_csv(table, f, pa_csv.WriteOptions(include_header=False))


def read_trace(path: Path) -> dict[str, np.ndarray]:
    """Read a trace.csv back into columns."""
    data = np.genfromtxt(path, delimiter=",", names=True, dtype=float)
    return {name: np.atleast_1d(data[name]) for name in data.dtype.names}


def write_metrics(path: Path, metrics: Mapping[str, Any]) -> None:
    def clean(v: Any) -> Any:
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, (np.floating, np.integer)):
            return clean(v.item())
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        return v

    Path(path).write_text(json.dumps(clean(dict(metrics)), indent=2, sort_keys=True) + "\n")


STATE_NAMES = ("init", "run", "safe", "fault")  # controller.firmware.STATE_NAMES (not imported: 0.3 s)
RATE_WINDOW_S = 0.1  # frame rates are counted over the last 100 ms of simulated time


@dataclass(frozen=True)
class Series:
    """One time series of the recording: ``column`` is a ROW_COLUMNS name or a key of :data:`DERIVED`."""

    entity: str
    column: str
    legend: str
    color: tuple[int, int, int]


@dataclass(frozen=True)
class View:
    """One time-series view of the dashboard: its entities share one unit, so one axis.

    ``legend`` is the corner (rerun's Corner2D name) left free by the curves of a typical run; ``headroom`` is
    the fraction of the data's span added above it so that a top legend sits over empty plot; ``y_min_span``
    keeps small integer quantities (states, counters that stay at 0) readable.
    """

    name: str
    entities: tuple[str, ...]
    legend: str = "RightTop"
    headroom: float = 0.6
    y_min_span: float = 0.0
    y_floor: float | None = None  # the axis starts here at the lowest (counts and rates start at 0)


def _rate(t: np.ndarray, count: np.ndarray, window_s: float = RATE_WINDOW_S) -> np.ndarray:
    """Frames per second: the frames counted in the window (t - window_s, t], over window_s (no frames before
    the run starts at t = 0, so the rate ramps up over the first window)."""
    # first tick inside the window; 1 ns of tolerance, as tick times are sums of float periods
    j = np.searchsorted(t, t - window_s + 1e-9, side="right")
    before = np.where(j > 0, count[np.maximum(j - 1, 0)], 0.0)
    return (count - before) / window_s


def _entries(state: np.ndarray, value: int) -> np.ndarray:
    """How many times the state has entered ``value`` so far (a cumulative count per tick)."""
    prev = np.concatenate(([np.nan], state[:-1]))
    return np.cumsum((state == value) & (prev != value)).astype(float)


# Series computed from the row columns (name -> function of the arrays).
DERIVED: dict[str, Callable[[Mapping[str, np.ndarray]], np.ndarray]] = {
    "phi_dot_error": lambda a: a["phi_dot_hat"] - a["phi_dot"],
    "sent_rate": lambda a: _rate(a["t"], a["sent"]),
    "delivered_rate": lambda a: _rate(a["t"], a["delivered"]),
    "safe_entries": lambda a: _entries(a["state"], STATE_NAMES.index("safe")),
    "trips": lambda a: _entries(a["state"], STATE_NAMES.index("fault")),
}

# Every time series of the recording, one row each: adding a quantity is adding a row (and its view's entity).
SERIES: tuple[Series, ...] = (
    Series("/angle/true", "phi", "phi true", (31, 119, 180)),
    Series("/angle/measured", "phi_meas", "phi measured (encoder)", (255, 127, 14)),
    Series("/angular_velocity/true", "phi_dot", "phi_dot true", (31, 119, 180)),
    Series("/angular_velocity/estimated", "phi_dot_hat", "phi_dot estimated", (214, 39, 40)),
    Series("/angular_velocity/error", "phi_dot_error", "estimate error", (127, 127, 127)),
    Series("/cart/x", "x", "x true", (44, 160, 44)),
    Series("/cart/x_measured", "x_meas", "x measured", (188, 189, 34)),
    Series("/cart/x_dot", "x_dot", "x_dot true", (148, 103, 189)),
    Series("/cart/x_dot_estimated", "x_dot_hat", "x_dot estimated", (140, 86, 75)),
    Series("/force/commanded", "u_cmd", "commanded", (214, 39, 40)),
    Series("/force/applied", "u_applied", "applied", (31, 119, 180)),
    Series("/force/disturbance", "d", "disturbance d", (127, 127, 127)),
    Series("/firmware/state", "state", "state (" + ", ".join(f"{i} {n}" for i, n in enumerate(STATE_NAMES)) + ")",
           (23, 190, 207)),
    Series("/firmware/checks/safe_entries", "safe_entries", "entries into SAFE (timeouts)", (214, 39, 40)),
    Series("/firmware/checks/trips", "trips", "trips into FAULT (angle or cart beyond the envelope)", (148, 103, 189)),
    Series("/bus/frames_sent", "sent", "sent (cumulative)", (31, 119, 180)),
    Series("/bus/frames_delivered", "delivered", "delivered (cumulative)", (44, 160, 44)),
    Series("/bus/rate/sent", "sent_rate", "sent (frames/s over 100 ms)", (31, 119, 180)),
    Series("/bus/rate/delivered", "delivered_rate", "delivered (frames/s over 100 ms)", (44, 160, 44)),
    Series("/bus/frames_dropped", "dropped", "dropped by the channel", (214, 39, 40)),
    Series("/bus/frames_rejected", "rejected", "rejected by a receiver", (255, 127, 14)),
)
# Each CAN node's fault confinement, sampled at the ticks from its step series (RunBuffers.can_error_history):
# (key, entity with {node}, legend with {node}, colour per node in bus.channel.NODES order).
CAN_NODE_SERIES = (
    ("tec", "/can/counters/{node}_tec", "{node} TEC", ((31, 119, 180), (214, 39, 40))),
    ("rec", "/can/counters/{node}_rec", "{node} REC", ((174, 199, 232), (255, 152, 150))),
    ("state", "/can/state/{node}", "{node}", ((31, 119, 180), (214, 39, 40))),
)
# Per-frame series (one value per delivered frame): (entity, legend, colour), the values from RunBuffers.
LATENCY = Series("/bus/latency_us", "frame_latency", "frame latency (us)", (148, 103, 189))  # drawn as points
# SecOC bursts (RunBuffers.secoc_bursts): a point at each burst's start, its value the frames refused in a row,
# and a line of text there; drawn in the bus faults view.
SECOC_BURSTS = Series("/bus/secoc_bursts", "secoc_bursts", "SecOC burst (ForceCommand frames refused in a row)",
                      (0, 0, 0))
SECOC_LOG = "/bus/secoc_log"

VIEWS: tuple[View, ...] = (
    View("angle (rad)", ("/angle/true", "/angle/measured")),
    View("angular velocity (rad/s)", ("/angular_velocity/true", "/angular_velocity/estimated",
                                      "/angular_velocity/error")),
    View("firmware state", ("/firmware/state",), y_min_span=3.0, y_floor=0.0),
    View("firmware checks (cumulative count)", ("/firmware/checks/safe_entries", "/firmware/checks/trips"),
         legend="LeftTop", y_min_span=5.0, y_floor=0.0),
    View("force (N)", ("/force/commanded", "/force/applied", "/force/disturbance")),
    View("cart position (m)", ("/cart/x", "/cart/x_measured")),
    View("cart velocity (m/s)", ("/cart/x_dot", "/cart/x_dot_estimated")),
    View("bus traffic (frames/s)", ("/bus/rate/sent", "/bus/rate/delivered"), headroom=0.9, y_floor=0.0),
    View("bus faults (cumulative frames)", ("/bus/frames_dropped", "/bus/frames_rejected", SECOC_BURSTS.entity),
         legend="LeftTop", y_min_span=5.0, y_floor=0.0),
    View("frame latency (us)", (LATENCY.entity,), y_floor=0.0),
    View("CAN node state (0 error active, 1 passive, 2 bus-off)", ("/can/state/**",), y_min_span=2.0, y_floor=0.0),
    View("CAN error counters (TEC, REC)", ("/can/counters/**",), legend="LeftTop", y_min_span=8.0, y_floor=0.0),
)


def can_node_series(history: Mapping[str, Mapping[str, list]] | None, t: np.ndarray
                    ) -> list[tuple[Series, np.ndarray]]:
    """The CAN nodes' series and their values at the ticks ``t`` (each step series' value held since its last
    change at or before the tick)."""
    out: list[tuple[Series, np.ndarray]] = []
    for i, (node, h) in enumerate((history or {}).items()):
        at = np.searchsorted(np.asarray(h["t"], dtype=float), t, side="right") - 1
        for key, entity, legend, colors in CAN_NODE_SERIES:
            values = np.asarray(h[key], dtype=float)[np.maximum(at, 0)]
            out.append((Series(entity.format(node=node), key, legend.format(node=node), colors[i % len(colors)]),
                        values))
    return out


def _matching(pattern: str, values: Mapping[str, np.ndarray]) -> list[np.ndarray]:
    if pattern.endswith("/**"):
        return [v for e, v in values.items() if e.startswith(pattern[:-2])]
    return [values[pattern]] if pattern in values else []


def series_values(arrays: Mapping[str, np.ndarray], column: str) -> np.ndarray:
    """The values of one series: a row column or a derived one."""
    return DERIVED[column](arrays) if column in DERIVED else np.asarray(arrays[column], dtype=float)


def time_ns(t: np.ndarray) -> np.ndarray:
    """Simulated times in whole nanoseconds, rounded to the nearest (rerun's float conversion truncates)."""
    return np.rint(np.asarray(t, dtype=float) * 1e9).astype(np.int64)


def _time_column(t: np.ndarray) -> Any:
    import rerun as rr  # only when a recording is written: rerun is a large import

    return rr.TimeColumn("sim_time", duration=time_ns(t).astype("timedelta64[ns]"))


def _y_range(view: View, values: list[np.ndarray]) -> tuple[float, float] | None:
    finite = [v[np.isfinite(v)] for v in values]
    finite = [v for v in finite if v.size]
    if not finite:
        return None
    lo = min(float(v.min()) for v in finite)
    hi = max(float(v.max()) for v in finite)
    if view.y_floor is not None:
        lo = min(lo, view.y_floor)
    span = max(hi - lo, view.y_min_span, 1e-12)
    hi = lo + span if hi - lo < view.y_min_span else hi
    return lo - 0.05 * span, hi + view.headroom * span


def blueprint(values: Mapping[str, np.ndarray] | None = None) -> Any:
    """The dashboard shown when the recording is opened: the cart and pole and the angles, the firmware beside
    them, then the cart, the force and the bus. ``values`` (entity -> values) fixes each view's y range so that
    its legend sits over empty plot."""
    import rerun.blueprint as rrb  # only when a recording is written: rerun is a large import

    def series_view(view: View) -> Any:
        rng = _y_range(view, [v for e in view.entities for v in _matching(e, values)]) if values else None
        return rrb.TimeSeriesView(
            name=view.name, origin="/", contents=list(view.entities),
            plot_legend=rrb.PlotLegend(corner=getattr(rrb.Corner2D, view.legend)),
            axis_y=rrb.ScalarAxis(range=rng, zoom_lock=False) if rng else None)

    views = {v.name: series_view(v) for v in VIEWS}
    columns = (("angle (rad)", "angular velocity (rad/s)", "cart position (m)", "cart velocity (m/s)"),
               ("firmware state", "firmware checks (cumulative count)", "force (N)",
                "CAN node state (0 error active, 1 passive, 2 bus-off)"),
               ("bus traffic (frames/s)", "bus faults (cumulative frames)", "CAN error counters (TEC, REC)",
                "frame latency (us)"))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.Spatial2DView(name="cart and pole", origin="/animation"),
                         *(views[n] for n in columns[0]), row_shares=[3, 3, 3, 2, 2]),
            rrb.Vertical(*(views[n] for n in columns[1]), row_shares=[2, 2, 3, 2]),
            rrb.Vertical(*(views[n] for n in columns[2])),
            column_shares=[3, 2, 2],
        ),
        rrb.TimePanel(state="collapsed"),
        collapse_panels=True,
    )


def write_rerun(path: Path, arrays: Mapping[str, np.ndarray], buffers: RunBuffers, *,
                application_id: str = "cartpole-hil", pole_length: float = 1.0,
                recording_name: str = "run", period_s: float | None = None) -> None:
    """recording.rrd: every series of :data:`SERIES` on the simulation-time timeline ``sim_time`` (whole
    nanoseconds, rounded), written in columns, with the dashboard of :data:`VIEWS`. ``period_s``: the ticks'
    period, for the animation's frames (:func:`animation_step`; default the median of the ticks' spacing)."""
    import rerun as rr  # only when a recording is written: rerun is a large import

    t = arrays["t"]
    values = {s.entity: series_values(arrays, s.column) for s in SERIES} if t.size else {}
    nodes = can_node_series(buffers.can_error_history, t) if t.size else []
    values.update((s.entity, v) for s, v in nodes)
    if buffers.frame_t:
        values[LATENCY.entity] = np.asarray(buffers.frame_latency, dtype=float) * 1e6
    if buffers.secoc_bursts:
        values[SECOC_BURSTS.entity] = _burst_frames(buffers.secoc_bursts)
    rec = rr.RecordingStream(application_id, recording_id=recording_name)
    rec.save(str(path), default_blueprint=blueprint(values))
    if t.size == 0:  # interrupted before the first tick: an empty recording with its blueprint
        _close(rec, path)
        return
    times = [_time_column(t)]
    for s in (*SERIES, *(s for s, _ in nodes)):
        rec.log(s.entity, rr.SeriesLines(names=s.legend, colors=[s.color]), static=True)
        rec.send_columns(s.entity, indexes=times, columns=rr.Scalars.columns(scalars=values[s.entity]))
    if buffers.frame_t:
        rec.log(LATENCY.entity, rr.SeriesPoints(names=LATENCY.legend, colors=[LATENCY.color], marker_sizes=1.0),
                static=True)
        rec.send_columns(LATENCY.entity, indexes=[_time_column(np.asarray(buffers.frame_t, dtype=float))],
                         columns=rr.Scalars.columns(scalars=values[LATENCY.entity]))
    _write_bursts(rec, buffers.secoc_bursts)
    _write_animation(rec, t, arrays["x"], arrays["phi"], pole_length,
                     tick_period(t) if period_s is None else period_s)
    _close(rec, path)


RRD_END = b"RRF2FOOT"  # a finished .rrd ends with its footer's magic and a 4-byte version


def check_rrd_complete(path: Path) -> None:
    """rerun writes the file on its own thread and only logs a write error: check that the footer is there."""
    with open(path, "rb") as f:
        f.seek(0, os.SEEK_END)
        size = f.tell()
        f.seek(max(0, size - len(RRD_END) - 4))
        tail = f.read()
    if not tail.startswith(RRD_END):
        full = disk_full(path)
        raise OSError(errno.ENOSPC if full else errno.EIO,
                      os.strerror(errno.ENOSPC) if full else "rerun could not finish the recording")


def write_recording(path: Path, arrays: Mapping[str, np.ndarray], buffers: Any, *, pole_length: float,
                    recording_name: str, period_s: float | None = None) -> Path:
    """recording.rrd (:func:`write_rerun`) written atomically and checked complete; OutputError naming it.
    ``buffers``: what write_rerun reads of the run's RunBuffers (frame_t, frame_latency, can_error_history,
    secoc_bursts)."""
    def recording(tmp: Path) -> None:
        write_rerun(tmp, arrays, buffers, pole_length=pole_length, recording_name=recording_name,
                    period_s=period_s)
        check_rrd_complete(tmp)

    return files.write_atomic(path, recording)


def _burst_frames(bursts: Sequence[tuple[float, int]]) -> np.ndarray:
    """The frames refused in a row of each SecOC burst, the values of :data:`SECOC_BURSTS`."""
    return np.asarray([n for _, n in bursts], dtype=float)


def _write_bursts(rec: Any, bursts: Sequence[tuple[float, int]]) -> None:
    """The SecOC bursts: points (frames refused in a row) and a warning line each, at their start times."""
    import rerun as rr  # only when a recording is written: rerun is a large import

    if not bursts:
        return
    t = np.asarray([b[0] for b in bursts], dtype=float)
    n = _burst_frames(bursts)
    rec.log(SECOC_BURSTS.entity, rr.SeriesPoints(names=SECOC_BURSTS.legend, colors=[SECOC_BURSTS.color],
                                                  marker_sizes=3.0), static=True)
    rec.send_columns(SECOC_BURSTS.entity, indexes=[_time_column(t)], columns=rr.Scalars.columns(scalars=n))
    rec.send_columns(SECOC_LOG, indexes=[_time_column(t)],
                     columns=rr.TextLog.columns(text=[f"SecOC: {int(k)} ForceCommand frames refused in a row "
                                                      f"(forged, replayed or damaged)" for k in n],
                                                level=["WARN"] * len(n)))


#: rerun's file sink never finishes a flush once the disk is full (0.41: its flush and disconnect wait forever),
#: so a flush is waited for in slices, watching the disk and the file (:func:`flush_recording`).
FLUSH_SLICE_S = 0.5
#: A flush whose file has not grown for this long (the disk not full) is given up as an I/O error, s.
FLUSH_STALL_S = 30.0


def flush_recording(rec: Any, path: Path) -> None:
    """``rec.flush()``, everything sent so far written to ``path``; OSError (ENOSPC) when the disk filled up and
    the flush cannot finish, EIO when the file has stopped growing for FLUSH_STALL_S. After either the stream
    cannot be closed (its disconnect would wait for the same flush): a process that gives up on it ends with
    ``os._exit`` (hil.outputs.recording_process, hil.realtime.writer)."""
    size, since = -1, time.monotonic()
    while True:
        try:
            rec.flush(timeout_sec=FLUSH_SLICE_S)
            return
        except RuntimeError:  # not finished within the slice
            pass
        try:
            full = disk_full(path)
            now = os.path.getsize(path)
        except OSError:
            full, now = False, size
        if full:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        if now != size:
            size, since = now, time.monotonic()
        elif time.monotonic() - since > FLUSH_STALL_S:
            raise OSError(errno.EIO, f"rerun wrote nothing to the recording for {FLUSH_STALL_S:g} s")


def disk_full(path: Path) -> bool:
    """No block left for this process on ``path``'s file system (root may also use the reserved ones)."""
    st = os.statvfs(path)
    return (st.f_bfree if hasattr(os, "geteuid") and os.geteuid() == 0 else st.f_bavail) == 0


def _close(rec: Any, path: Path) -> None:
    """The file sink writes on rerun's own thread: wait for it (:func:`flush_recording`, OSError on a full disk),
    then close the file (with its footer) now, not whenever the stream is collected (in a Dask worker that came
    after the footer check, now and then)."""
    flush_recording(rec, path)
    try:
        rec.disconnect()
    except RuntimeError:  # the writer thread stopped: the caller's footer check names the cause
        pass


#: The animation's frame period in simulated time, s (50 frames per second).
ANIMATION_FRAME_S = 0.02


def tick_period(t: np.ndarray) -> float:
    """The ticks' period where none is given: the median of their spacing (:data:`ANIMATION_FRAME_S` for fewer
    than two ticks)."""
    return float(np.median(np.diff(t))) if t.size > 1 else ANIMATION_FRAME_S


def animation_step(period_s: float) -> int:
    """Every how many ticks of ``period_s`` the animation has a frame (the whole run's recording and the one
    streamed in chunks take the same ticks)."""
    return max(1, int(round(ANIMATION_FRAME_S / max(period_s, 1e-9))))


def _write_animation(rec: Any, t: np.ndarray, x: np.ndarray, phi: np.ndarray, pole_length: float,
                     period_s: float) -> None:
    """A 2D cart and pole at 50 frames per second of simulated time (y up; the view flips nothing)."""
    idx = np.arange(0, t.size, animation_step(period_s))
    _animation_statics(rec, pole_length)
    _animation_columns(rec, t[idx], x[idx], phi[idx], pole_length)


def _animation_statics(rec: Any, pole_length: float) -> None:
    import rerun as rr  # only when a recording is written: rerun is a large import

    rec.log("/animation/track", rr.LineStrips2D([[[-3.0 * pole_length, 0.0], [3.0 * pole_length, 0.0]]],
                                                colors=[(120, 120, 120)]), static=True)
    rec.log("/animation/cart", rr.Boxes2D.from_fields(colors=[(31, 119, 180)]), static=True)
    rec.log("/animation/pole", rr.LineStrips2D.from_fields(colors=[(214, 39, 40)], radii=[0.02]), static=True)


def _animation_columns(rec: Any, ta: np.ndarray, xa: np.ndarray, pa: np.ndarray, pole_length: float) -> None:
    """The cart and pole at the frames ``ta`` (cart positions ``xa``, angles ``pa``)."""
    import rerun as rr  # only when a recording is written: rerun is a large import

    cart_h = 0.1 * pole_length
    # y is drawn downward in rerun's 2D view: negate heights so that the pole points up.
    centers = np.stack([xa, -np.full_like(xa, cart_h / 2)], axis=1)
    rec.send_columns("/animation/cart", indexes=[_time_column(ta)],
                     columns=rr.Boxes2D.columns(centers=centers,
                                                half_sizes=np.tile([[0.15 * pole_length, cart_h / 2]],
                                                                   (len(ta), 1))))
    tip = np.stack([xa + pole_length * np.sin(pa), -cart_h - pole_length * np.cos(pa)], axis=1)
    base = np.stack([xa, -np.full_like(xa, cart_h)], axis=1)
    strips = np.stack([base, tip], axis=1)  # (n, 2 points, 2)
    rec.send_columns("/animation/pole", indexes=[_time_column(ta)],
                     columns=rr.LineStrips2D.columns(strips=strips))


class _Derived:
    """The derived series of :data:`DERIVED` computed chunk by chunk, equal to computing them over the whole run:
    the frame rates look back over the last rows of the chunks before, the entry counts carry on."""

    def __init__(self) -> None:
        self._tail: dict[str, np.ndarray] = {k: np.empty(0) for k in ("t", "sent", "delivered")}
        self._prev_state = math.nan
        self._entries = {"safe_entries": 0.0, "trips": 0.0}

    def values(self, a: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        n = a["t"].size
        ctx = {k: np.concatenate((self._tail[k], a[k])) for k in self._tail}
        out = {"phi_dot_error": a["phi_dot_hat"] - a["phi_dot"],
               "sent_rate": _rate(ctx["t"], ctx["sent"])[-n:],
               "delivered_rate": _rate(ctx["t"], ctx["delivered"])[-n:]}
        keep = ctx["t"] >= ctx["t"][-1] - 2 * RATE_WINDOW_S  # more than a window back: the rows before it
        keep[-min(3, keep.size):] = True
        self._tail = {k: v[keep] for k, v in ctx.items()}
        state = a["state"]
        prev = np.concatenate(([self._prev_state], state[:-1]))
        for name, value in (("safe_entries", STATE_NAMES.index("safe")), ("trips", STATE_NAMES.index("fault"))):
            out[name] = self._entries[name] + np.cumsum((state == value) & (prev != value)).astype(float)
            self._entries[name] = float(out[name][-1])
        self._prev_state = float(state[-1])
        return out


class StreamedRecording:
    """recording.rrd written while the run goes (a real-time run's writer process, hil.realtime.writer): each
    chunk of ticks and of delivered frames sent in columns as it comes, as :func:`write_rerun` sends the whole
    run; at :meth:`finish` the CAN nodes' series and the dashboard with each view's y range, from the extremes of
    the values sent. The file is a valid recording at every chunk (rerun's file sink appends)."""

    def __init__(self, path: Path, *, application_id: str = "cartpole-hil", pole_length: float = 1.0,
                 recording_name: str = "run", period_s: float = 1e-3, dashboard_first: bool = True) -> None:
        """``dashboard_first``: the dashboard (without y ranges) at the start too, so that the file shows it at
        every chunk (a real-time run's, which a kill may end); without it, only the one of :meth:`finish` (a
        file renamed into place once finished, as :func:`write_rerun` writes it)."""
        import rerun as rr  # only when a recording is written: rerun is a large import

        self.path = Path(path)
        self._rec = rec = rr.RecordingStream(application_id, recording_id=recording_name)
        rec.save(str(path), default_blueprint=blueprint() if dashboard_first else None)
        self._dashboard_sent = dashboard_first
        self._frames_started = False  # the series' styles are logged with their first values, as write_rerun does
        self._pole = pole_length
        self._step = animation_step(period_s)
        self._rows = 0
        self._derived = _Derived()
        self._extremes: dict[str, list[float]] = {}
        self._animation_started = False

    def _extend(self, entity: str, v: np.ndarray) -> None:
        finite = v[np.isfinite(v)]
        if finite.size:
            lo, hi = float(finite.min()), float(finite.max())
            e = self._extremes.setdefault(entity, [lo, hi])
            e[0], e[1] = min(e[0], lo), max(e[1], hi)

    def rows(self, table: np.ndarray) -> None:
        """A chunk of ticks: rows of ROW_COLUMNS, in order."""
        import rerun as rr  # only when a recording is written: rerun is a large import

        if not len(table):
            return
        if not self._rows:
            for s in SERIES:
                self._rec.log(s.entity, rr.SeriesLines(names=s.legend, colors=[s.color]), static=True)
        a = {name: np.ascontiguousarray(table[:, i]) for i, name in enumerate(ROW_COLUMNS)}
        derived = self._derived.values(a)
        times = [_time_column(a["t"])]
        for s in SERIES:
            v = derived[s.column] if s.column in derived else a[s.column]
            self._rec.send_columns(s.entity, indexes=times, columns=rr.Scalars.columns(scalars=v))
            self._extend(s.entity, v)
        first = (-self._rows) % self._step
        idx = np.arange(first, len(table), self._step)
        if idx.size:
            if not self._animation_started:
                _animation_statics(self._rec, self._pole)
                self._animation_started = True
            _animation_columns(self._rec, a["t"][idx], a["x"][idx], a["phi"][idx], self._pole)
        self._rows += len(table)

    def flush(self) -> None:
        """Everything sent so far written to the file (rerun's batcher emptied); OSError on a full disk."""
        flush_recording(self._rec, self.path)

    def frames(self, t: np.ndarray, latency: np.ndarray) -> None:
        """A chunk of delivered frames: their delivery times and latencies, s."""
        import rerun as rr  # only when a recording is written: rerun is a large import

        if not t.size:
            return
        if not self._frames_started:
            self._frames_started = True
            self._rec.log(LATENCY.entity, rr.SeriesPoints(names=LATENCY.legend, colors=[LATENCY.color],
                                                          marker_sizes=1.0), static=True)
        us = np.asarray(latency, dtype=float) * 1e6
        self._rec.send_columns(LATENCY.entity, indexes=[_time_column(t)], columns=rr.Scalars.columns(scalars=us))
        self._extend(LATENCY.entity, us)

    def finish(self, can_error_history: Mapping[str, Mapping[str, list]] | None, t: np.ndarray,
               secoc_bursts: Sequence[tuple[float, int]] = ()) -> None:
        """The CAN nodes' series at the ticks ``t`` of the whole run, the SecOC bursts, the dashboard with its y
        ranges; closes the file (with its footer)."""
        import rerun as rr  # only when a recording is written: rerun is a large import

        _write_bursts(self._rec, secoc_bursts)
        if secoc_bursts:
            self._extend(SECOC_BURSTS.entity, _burst_frames(secoc_bursts))

        for s, v in can_node_series(can_error_history, t) if t.size else []:
            self._rec.log(s.entity, rr.SeriesLines(names=s.legend, colors=[s.color]), static=True)
            self._rec.send_columns(s.entity, indexes=[_time_column(t)], columns=rr.Scalars.columns(scalars=v))
            self._extend(s.entity, v)
        values = {e: np.asarray(lo_hi, dtype=float) for e, lo_hi in self._extremes.items()}  # _y_range: extremes
        if values or not self._dashboard_sent:
            self._rec.send_blueprint(blueprint(values), make_active=True, make_default=True)
        _close(self._rec, self.path)
