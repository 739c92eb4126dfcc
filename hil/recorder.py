"""Recording of a run: buffers filled in the loop, written in columns at the end (or on Ctrl-C).

The loop appends plain floats to lists (tens of nanoseconds a value); ``rerun`` gets them as columns through
``send_columns`` (per-scalar ``rr.log`` would cost about 35 us a value and make the rig slow). The trace, the
metrics and the resolved scenario are written beside the recording; the CAN log is written while the run goes.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Mapping

import numpy as np

TRACE_COLUMNS = ("t", "x", "x_dot", "phi", "phi_dot", "phi_meas", "phi_dot_hat", "u_cmd", "u_applied")
# Extra per-tick series kept for the recording (not in trace.csv's fixed column set).
EXTRA_COLUMNS = ("x_meas", "x_dot_hat", "d", "state", "sent", "delivered", "dropped", "rejected")
ROW_COLUMNS = TRACE_COLUMNS + EXTRA_COLUMNS


class RunBuffers:
    """Column buffers of one run: one row per controller tick, plus one row per delivered frame."""

    def __init__(self) -> None:
        self.rows: list[tuple[float, ...]] = []  # one tuple per tick, in ROW_COLUMNS order
        self.frame_t: list[float] = []
        self.frame_latency: list[float] = []
        self.input_t: list[float] = []  # every change of the FMU inputs (applied force, disturbance)
        self.input_u: list[float] = []
        self.input_d: list[float] = []

    def arrays(self) -> dict[str, np.ndarray]:
        table = np.asarray(self.rows, dtype=float).reshape(-1, len(ROW_COLUMNS))
        return {name: table[:, i].copy() for i, name in enumerate(ROW_COLUMNS)}

    def __len__(self) -> int:
        return len(self.rows)


def write_trace(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    """trace.csv: the fixed columns with 17 significant digits (every double reads back exactly, so equal runs
    give equal bytes; a third faster to format than repr)."""
    cols = [arrays[name].tolist() for name in TRACE_COLUMNS]
    fmt = ",".join(["%.17g"] * len(TRACE_COLUMNS)) + "\n"
    with open(path, "w", newline="") as f:
        f.write(",".join(TRACE_COLUMNS) + "\n")
        f.writelines(fmt % row for row in zip(*cols))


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


# (entity, trace column, legend, colour) of every time series in the recording
SERIES = (
    ("/angle/true", "phi", "phi true", (31, 119, 180)),
    ("/angle/measured", "phi_meas", "phi measured", (255, 127, 14)),
    ("/angular_velocity/true", "phi_dot", "phi_dot true", (31, 119, 180)),
    ("/angular_velocity/estimated", "phi_dot_hat", "phi_dot estimated", (214, 39, 40)),
    ("/angular_velocity/error", "phi_dot_error", "estimate error", (127, 127, 127)),
    ("/cart/x", "x", "x true (m)", (44, 160, 44)),
    ("/cart/x_measured", "x_meas", "x measured (m)", (188, 189, 34)),
    ("/cart/x_dot", "x_dot", "x_dot true (m/s)", (148, 103, 189)),
    ("/cart/x_dot_estimated", "x_dot_hat", "x_dot estimated (m/s)", (140, 86, 75)),
    ("/force/commanded", "u_cmd", "commanded", (214, 39, 40)),
    ("/force/applied", "u_applied", "applied", (31, 119, 180)),
    ("/force/disturbance", "d", "disturbance d", (127, 127, 127)),
    ("/firmware/state", "state", "state (0 init, 1 run, 2 safe)", (23, 190, 207)),
    ("/bus/frames_sent", "sent", "sent", (31, 119, 180)),
    ("/bus/frames_delivered", "delivered", "delivered", (44, 160, 44)),
    ("/bus/frames_dropped", "dropped", "dropped", (214, 39, 40)),
    ("/bus/frames_rejected", "rejected", "rejected", (255, 127, 14)),
)


def blueprint() -> Any:
    """The dashboard shown when the recording is opened."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(name="cart and pole", origin="/animation"),
                rrb.TimeSeriesView(name="force (N)", origin="/force"),
                rrb.TimeSeriesView(name="bus", origin="/bus"),
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(name="angle (rad)", origin="/angle"),
                rrb.TimeSeriesView(name="angular velocity (rad/s)", origin="/angular_velocity"),
                rrb.TimeSeriesView(name="cart", origin="/cart"),
                rrb.TimeSeriesView(name="firmware", origin="/firmware"),
            ),
            column_shares=[2, 3],
        ),
        rrb.TimePanel(state="collapsed"),
        collapse_panels=True,
    )


def write_rerun(path: Path, arrays: Mapping[str, np.ndarray], buffers: RunBuffers, *,
                application_id: str = "cartpole-hil", pole_length: float = 1.0,
                recording_name: str = "run") -> None:
    """recording.rrd: every series on the simulation-time timeline ``sim_time``, written in columns."""
    import rerun as rr

    rec = rr.RecordingStream(application_id, recording_id=recording_name)
    rec.save(str(path), default_blueprint=blueprint())
    t = arrays["t"]
    if t.size == 0:  # interrupted before the first tick: an empty recording with its blueprint
        return
    times = [rr.TimeColumn("sim_time", duration=t)]

    for entity, column, name, color in SERIES:
        values = arrays["phi_dot_hat"] - arrays["phi_dot"] if column == "phi_dot_error" else arrays[column]
        rec.log(entity, rr.SeriesLines(names=name, colors=[color]), static=True)
        rec.send_columns(entity, indexes=times, columns=rr.Scalars.columns(scalars=values))
    if buffers.frame_t:
        ft = np.asarray(buffers.frame_t, dtype=float)
        rec.log("/bus/latency_us", rr.SeriesPoints(names="frame latency (us)", marker_sizes=1.0), static=True)
        rec.send_columns("/bus/latency_us", indexes=[rr.TimeColumn("sim_time", duration=ft)],
                         columns=rr.Scalars.columns(scalars=np.asarray(buffers.frame_latency) * 1e6))
    _write_animation(rec, t, arrays["x"], arrays["phi"], pole_length)


def _write_animation(rec: Any, t: np.ndarray, x: np.ndarray, phi: np.ndarray, pole_length: float) -> None:
    """A 2D cart and pole at 50 frames per second of simulated time (y up; the view flips nothing)."""
    import rerun as rr

    step = max(1, int(round(0.02 / max(float(np.median(np.diff(t))) if t.size > 1 else 0.02, 1e-9))))
    idx = np.arange(0, t.size, step)
    ta, xa, pa = t[idx], x[idx], phi[idx]
    cart_h = 0.1 * pole_length
    rec.log("/animation/track", rr.LineStrips2D([[[-3.0 * pole_length, 0.0], [3.0 * pole_length, 0.0]]],
                                                colors=[(120, 120, 120)]), static=True)
    # y is drawn downward in rerun's 2D view: negate heights so that the pole points up.
    centers = np.stack([xa, -np.full_like(xa, cart_h / 2)], axis=1)
    rec.log("/animation/cart", rr.Boxes2D.from_fields(colors=[(31, 119, 180)]), static=True)
    rec.send_columns("/animation/cart", indexes=[rr.TimeColumn("sim_time", duration=ta)],
                     columns=rr.Boxes2D.columns(centers=centers,
                                                half_sizes=np.tile([[0.15 * pole_length, cart_h / 2]],
                                                                   (len(ta), 1))))
    tip = np.stack([xa + pole_length * np.sin(pa), -cart_h - pole_length * np.cos(pa)], axis=1)
    base = np.stack([xa, -np.full_like(xa, cart_h)], axis=1)
    strips = np.stack([base, tip], axis=1)  # (n, 2 points, 2)
    rec.log("/animation/pole", rr.LineStrips2D.from_fields(colors=[(214, 39, 40)], radii=[0.02]), static=True)
    rec.send_columns("/animation/pole", indexes=[rr.TimeColumn("sim_time", duration=ta)],
                     columns=rr.LineStrips2D.columns(strips=strips))
