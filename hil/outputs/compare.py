"""`cartpole-hil compare RUN_A RUN_B [...]`: runs side by side (before/after a change, two firmwares, two seeds).

Prints every metric of metrics.json for each run with its difference from the first run, then where each
run's trace first departs from the first run's (per trace.csv column: the time, both values, the difference,
and the largest difference over the run), then opens the runs' recordings together in one rerun viewer (each
its own recording; ``--web`` serves it to a browser; without a display and without ``--web`` it prints a note
that names ``--web`` instead). Traces sampled at other times than the first run's are compared at the first run's
ticks by linear interpolation, inside the time both cover. The tables fit :data:`WIDTH` columns, the longest
values elided in the middle (``--wide``: every value in full).
"""
from __future__ import annotations

import argparse
import json
import math
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from hil.cli import view as cli_view
from hil.errors import ConfigError
from hil.outputs.recorder import TRACE_COLUMNS, read_trace

TIME_TOL_S = 1e-12  # two runs tick at the same times when their time columns agree to this
WIDTH = 120  # columns of a table without --wide
MIN_CELL = 12  # no column is cut narrower than this to fit WIDTH (many runs: the table is wider then)
ELISION = "..."


@dataclass
class Run:
    label: str
    path: Path
    metrics: dict[str, Any]
    trace: dict[str, np.ndarray] | None


@dataclass
class Divergence:
    """Where one column of a trace first departs from the reference run's, and how far it goes."""

    column: str
    first_t: float | None  # None: never beyond the tolerance
    ref_value: float = math.nan
    value: float = math.nan
    max_abs: float = 0.0
    max_t: float = math.nan


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("runs", nargs="+", type=Path, metavar="RUN",
                   help="run folders (metrics.json, trace.csv, recording.rrd); the first is the reference")
    p.add_argument("--atol", type=float, default=0.0,
                   help="traces differ where |difference| > ATOL (default 0: any difference)")
    p.add_argument("--no-view", action="store_true", help="print the tables only, do not open the viewer")
    p.add_argument("--wide", action="store_true",
                   help=f"print every value in full (default: tables fit {WIDTH} columns, long values elided in the "
                        "middle)")
    cli_view.add_viewer_arguments(p)


def load_run(path: Path, label: str) -> Run:
    if not path.is_dir():
        raise ConfigError(f"run folder '{path}' does not exist (give the --out folder of a run)")
    metrics_file = path / "metrics.json"
    if not metrics_file.is_file():
        raise ConfigError(f"run folder '{path}' has no metrics.json (give the --out folder of a run)")
    try:
        metrics = json.loads(metrics_file.read_text())
    except ValueError as exc:
        raise ConfigError(f"'{metrics_file}' is not valid JSON: {exc}") from exc
    trace_file = path / "trace.csv"
    trace = read_trace(trace_file) if trace_file.is_file() else None
    return Run(label, path, metrics, trace)


def labels(paths: Sequence[Path]) -> list[str]:
    """Each run's folder name, or its path where two names are the same."""
    names = [p.resolve().name for p in paths]
    return [n if names.count(n) == 1 else str(p) for n, p in zip(names, paths)]


def flatten(metrics: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in metrics.items():
        if isinstance(value, Mapping):
            out.update(flatten(value, f"{prefix}{key}."))
        else:
            out[prefix + key] = value
    return out


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def difference(ref: Any, v: Any) -> str:
    """``v - ref`` for numbers (with the relative change), 'same' or 'differs' otherwise."""
    if _number(ref) and _number(v):
        d = v - ref
        if d == 0:
            return "0"
        text = f"{d:+d}" if isinstance(d, int) else f"{d:+.6g}"
        return f"{text} ({100 * d / abs(ref):+.3g}%)" if ref else text
    return "same" if ref == v else "differs"


def metrics_table(runs: Sequence[Run]) -> list[list[str]]:
    flat = [flatten(r.metrics) for r in runs]
    keys = sorted(set().union(*flat))
    header = ["metric", runs[0].label]
    for r in runs[1:]:
        header += [r.label, f"{r.label} - {runs[0].label}"]
    rows = [header]
    for key in keys:
        ref = flat[0].get(key)
        row = [key, _fmt(ref)]
        for f in flat[1:]:
            row += [_fmt(f.get(key)), difference(ref, f.get(key))]
        rows.append(row)
    return rows


def divergence(ref: Mapping[str, np.ndarray], other: Mapping[str, np.ndarray], atol: float = 0.0
               ) -> tuple[list[Divergence], bool]:
    """Each column's first departure of ``other`` from ``ref`` (beyond ``atol``), and whether ``other`` had to
    be interpolated onto ``ref``'s ticks."""
    t = ref["t"]
    n = min(t.size, other["t"].size)
    same_ticks = t.size == other["t"].size and bool(np.all(np.abs(t - other["t"]) <= TIME_TOL_S))
    if same_ticks:
        idx = np.arange(n)
        values = {c: other[c] for c in TRACE_COLUMNS if c != "t" and c in other}
    else:
        idx = np.flatnonzero((t >= other["t"][0]) & (t <= other["t"][-1]))
        values = {c: np.interp(t[idx], other["t"], other[c]) for c in TRACE_COLUMNS if c != "t" and c in other}
    out = []
    for column, v in values.items():
        a = ref[column][idx]
        d = np.abs(v - a)
        d = np.where(np.isnan(d), np.where(np.isnan(v) & np.isnan(a), 0.0, np.inf), d)  # NaN vs a number differs
        beyond = np.flatnonzero(d > atol)
        if beyond.size == 0:
            out.append(Divergence(column, None, max_abs=float(d.max()) if d.size else 0.0))
            continue
        k, m = beyond[0], int(np.argmax(d))
        out.append(Divergence(column, float(t[idx[k]]), float(a[k]), float(v[k]), float(d[m]), float(t[idx[m]])))
    return out, not same_ticks


def divergence_table(runs: Sequence[Run], atol: float) -> tuple[list[str], list[list[str]]]:
    """Lines that say where each run first differs from the first run, and a table per column."""
    lines: list[str] = []
    rows = [["run", "column", "first differs at (s)", runs[0].label, "run's value", "difference",
             "max |difference|", "at (s)"]]
    ref = runs[0]
    for r in runs[1:]:
        if ref.trace is None or r.trace is None:
            missing = ref if ref.trace is None else r
            lines.append(f"{r.label}: no trace to compare ({missing.path / 'trace.csv'} is missing)")
            continue
        divs, interpolated = divergence(ref.trace, r.trace, atol)
        note = " (interpolated onto the first run's ticks)" if interpolated else ""
        differing = [d for d in divs if d.first_t is not None]
        if not differing:
            worst = max((d.max_abs for d in divs), default=0.0)
            lines.append(f"{r.label}: trace equal to {ref.label} over {ref.trace['t'].size} ticks "
                         f"(max |difference| {worst:.3g} <= atol {atol:g}){note}")
            continue
        first = min(differing, key=lambda d: d.first_t)
        lines.append(f"{r.label}: trace first differs from {ref.label} at t = {first.first_t:.9g} s in "
                     f"{first.column} ({first.ref_value:.9g} vs {first.value:.9g}, difference "
                     f"{first.value - first.ref_value:+.3g}){note}")
        for d in sorted(differing, key=lambda d: (d.first_t, d.column)):
            rows.append([r.label, d.column, f"{d.first_t:.9g}", f"{d.ref_value:.9g}", f"{d.value:.9g}",
                         f"{d.value - d.ref_value:+.3g}", f"{d.max_abs:.3g}", f"{d.max_t:.9g}"])
    return lines, rows


def elide(text: str, width: int) -> str:
    """``text`` cut to ``width`` characters by taking out its middle (its start and end stay readable)."""
    if len(text) <= width:
        return text
    keep = max(width - len(ELISION), 0)
    head = (keep + 1) // 2
    return text[:head] + ELISION + text[len(text) - (keep - head):]


def fit_widths(widths: Sequence[int], total: int, sep: int = 2, floor: int = MIN_CELL) -> list[int]:
    """Column widths whose table (columns ``sep`` apart) is at most ``total`` wide: the widest columns are cut
    to one common width, as little as needed, never below ``floor`` (nor below their own width)."""
    room = total - sep * (len(widths) - 1)
    if sum(widths) <= room:
        return list(widths)
    cap = max(widths)
    while cap > floor and sum(min(w, cap) for w in widths) > room:
        cap -= 1
    return [min(w, cap) for w in widths]


def render(rows: Sequence[Sequence[str]], width: int | None = WIDTH) -> str:
    """The rows as a table (first column left-aligned, the others right-aligned); at most ``width`` columns
    wide where the floor of :func:`fit_widths` allows, the cells too long elided in the middle (None: all)."""
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    if width is not None:
        widths = fit_widths(widths, width)
        rows = [[elide(c, w) for c, w in zip(r, widths)] for r in rows]
    lines = ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths))).rstrip()
             for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def distinct_recordings(runs: Sequence[Run], workdir: Path) -> list[Path]:
    """The runs' recordings; where two share a recording id (runs in folders of the same name), a copy of the
    later one's data under the run's label as its id, so that the viewer keeps them apart (the copy has no
    blueprint of its own: the viewer shows it with the application's, which the other recordings carry)."""
    from rerun.chunk import RrdReader  # only to open the viewer: the tables need no rerun (a large import)

    rrds = [cli_view.recording_path(r.path) for r in runs]
    seen: set[str] = set()
    out = []
    for i, (run, rrd) in enumerate(zip(runs, rrds)):
        reader = RrdReader(str(rrd))
        recs = reader.recordings()
        rid = recs[0].recording_id if recs else ""
        if rid not in seen:
            seen.add(rid)
            out.append(rrd)
            continue
        new_id = f"{run.label} ({i + 1})"
        copy = workdir / f"{i + 1}-{rrd.parent.name}.rrd"
        reader.stream().write_rrd(copy, application_id=recs[0].application_id, recording_id=new_id)
        seen.add(new_id)
        out.append(copy)
    return out


def run(args: argparse.Namespace) -> int:
    if len(args.runs) < 2:
        raise ConfigError(f"compare needs at least two run folders, got {len(args.runs)}")
    if not math.isfinite(args.atol) or args.atol < 0:
        raise ConfigError(f"--atol must be a finite number >= 0, got {args.atol!r}")
    if args.port is not None and not args.web:
        raise ConfigError(f"--port {args.port} is the web viewer's port: add --web")
    runs = [load_run(p, label) for p, label in zip(args.runs, labels(args.runs))]
    width = None if args.wide else WIDTH
    print(render(metrics_table(runs), width))
    lines, rows = divergence_table(runs, args.atol)
    print()
    print("\n".join(lines))
    if len(rows) > 1:
        print()
        print(render(rows, width))
    if args.no_view:
        return 0
    if not (args.web or args.print_command or cli_view.has_display()):  # the tables were the job: no error
        print()
        print("note: no display (DISPLAY, WAYLAND_DISPLAY unset) for the viewer: --web serves the recordings to a "
              "browser")
        return 0
    workdir = Path(tempfile.mkdtemp(prefix="cartpole-hil-compare-"))
    try:
        rrds = distinct_recordings(runs, workdir)
        return cli_view.open_viewer(rrds, web=args.web, port=args.port, print_command=args.print_command)
    finally:
        if not (args.print_command and any(workdir.iterdir())):  # a printed command may name the copies
            shutil.rmtree(workdir, ignore_errors=True)
