"""`cartpole-hil compare`: the metrics side by side, where the traces first differ, the runs in one viewer."""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest
from rerun.chunk import RrdReader

from hil.outputs.compare import divergence, elide, fit_widths
from hil.outputs.recorder import TRACE_COLUMNS, read_trace
from hil.rig.master import run_scenario
from hil.rig.scenario import load_scenario


@pytest.fixture
def compare(cli):
    """`cartpole-hil compare ARGS...` in this process (the last test runs it in a fresh interpreter)."""
    return lambda *args: cli("compare", *args)


@pytest.fixture(scope="module")
def runs(fmu_path, tmp_path_factory):
    """Seeds 1 and 2 (jitter draws differ), and seed 1 again in a folder of the same name elsewhere."""
    root = tmp_path_factory.mktemp("compare")
    out = {}
    for name, seed in (("a/seed1", 1), ("seed2", 2), ("b/seed1", 1)):
        sc = load_scenario(None, ["run.progress=false", "run.duration_s=0.5", f"run.seed={seed}",
                                  "bus.log_format=none"])
        run_scenario(sc, root / name, fmu_path=fmu_path)
        out[name] = root / name
    return out


def test_first_difference_of_two_seeds_and_equal_seeds(compare, runs):
    a, b, same = runs["a/seed1"], runs["seed2"], runs["b/seed1"]
    res = compare(str(a), str(b), str(same), "--no-view")
    assert res.returncode == 0, res.stderr
    ta, tb = read_trace(a / "trace.csv"), read_trace(b / "trace.csv")
    # independent reference: the first row where any column differs, and the columns that differ there
    differs = np.zeros(ta["t"].size, dtype=bool)
    for c in TRACE_COLUMNS[1:]:
        differs |= ta[c] != tb[c]
    k = int(np.flatnonzero(differs)[0])
    first_cols = [c for c in TRACE_COLUMNS[1:] if ta[c][k] != tb[c][k]]
    line = next(ln for ln in res.stdout.splitlines() if ln.startswith("seed2: trace first differs"))
    assert f"at t = {ta['t'][k]:.9g} s in {first_cols[0]} " in line
    d = tb[first_cols[0]][k] - ta[first_cols[0]][k]
    assert f"difference {d:+.3g})" in line
    assert any(ln.startswith(f"{same}: trace equal to {a} over {ta['t'].size} ticks") for ln in res.stdout.splitlines())
    # the per-column table: each differing column's largest difference over the run
    for c in first_cols:
        row = next(ln.split() for ln in res.stdout.splitlines() if ln.split()[:2] == ["seed2", c])
        assert float(row[6]) == pytest.approx(np.abs(tb[c] - ta[c]).max(), rel=1e-2)


def test_every_metric_side_by_side_with_its_difference(compare, runs):
    a, b = runs["a/seed1"], runs["seed2"]
    res = compare(str(a), str(b), "--no-view", "--wide")
    ma, mb = (json.loads((p / "metrics.json").read_text()) for p in (a, b))
    rows = {ln.split()[0]: ln.split() for ln in res.stdout.splitlines() if ln.split()}

    def leaves(d, prefix=""):
        for k, v in d.items():
            yield from leaves(v, f"{prefix}{k}.") if isinstance(v, dict) else [prefix + k]

    keys = list(leaves(ma))
    assert "firmware.crc_errors" in keys
    for key in keys:
        assert key in rows, key
    sent = rows["frames_sent"]
    assert sent[1:] == [str(ma["frames_sent"]), str(mb["frames_sent"]), "0" if ma["frames_sent"] == mb["frames_sent"]
                        else f"{mb['frames_sent'] - ma['frames_sent']:+d}"]
    lat = rows["latency_mean_s"]
    assert float(lat[3]) == pytest.approx(mb["latency_mean_s"] - ma["latency_mean_s"], rel=1e-5)


def test_runs_open_as_distinct_recordings_in_one_viewer(compare, runs):
    """Two runs whose folders share a name (so their recording ids) still open as two recordings."""
    a, b, same = runs["a/seed1"], runs["seed2"], runs["b/seed1"]
    res = compare(str(a), str(b), str(same), "--web", "--print-command")
    assert res.returncode == 0, res.stderr
    cmd = res.stdout.strip().splitlines()[-1].split()
    assert "--serve-web" in cmd and cmd[cmd.index("--bind") + 1] == "127.0.0.1"
    rrds = [c for c in cmd if c.endswith(".rrd")]
    assert rrds[:2] == [str(a / "recording.rrd"), str(b / "recording.rrd")] and len(rrds) == 3
    ids = [RrdReader(p).recordings()[0].recording_id for p in rrds]
    assert len(set(ids)) == 3
    copy = RrdReader(rrds[2]).stream().collect().reader("sim_time")
    col = "/angle/true:Scalars:scalars"
    phi = [v[0] for v in copy.select(col).to_arrow_table()[col].to_pylist() if v is not None]
    assert np.array_equal(phi, read_trace(same / "trace.csv")["phi"])  # the copy holds that run's data


def test_interpolates_onto_the_reference_ticks_when_the_rates_differ():
    t1 = np.arange(0.0, 1.0, 1e-3)
    t2 = np.arange(0.0, 1.0, 5e-4)
    ref = {c: np.sin(t1) for c in TRACE_COLUMNS}
    ref["t"] = t1
    other = {c: np.sin(t2) for c in TRACE_COLUMNS}
    other["t"] = t2
    other["u_cmd"] = np.where(t2 >= 0.25, np.sin(t2) + 1e-3, np.sin(t2))
    divs, interpolated = divergence(ref, other, atol=1e-6)
    assert interpolated
    by = {d.column: d for d in divs}
    assert by["u_cmd"].first_t == pytest.approx(0.25, abs=1e-12) and by["u_cmd"].max_abs == pytest.approx(1e-3)
    assert by["phi"].first_t is None and by["phi"].max_abs < 1e-6  # linear interpolation of sin at 0.5 ms


@pytest.mark.parametrize("args, message", [
    (("one",), "compare needs at least two run folders"),
    (("/nonexistent-a", "/nonexistent-b", "--no-view"), "run folder '/nonexistent-a' does not exist"),
])
def test_bad_input_is_one_error_line(compare, args, message):
    res = compare(*args)
    assert res.returncode == 2 and res.stderr.startswith(f"error: {message}") and len(res.stderr.splitlines()) == 1


def _flat(d, prefix=""):
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k: v})
    return out


def test_tables_fit_120_columns_with_long_values_elided_in_the_middle(compare, runs):
    """The default tables are at most 120 wide; a long value (the FMU's sha256, from metrics.json) shows as its
    own start and end around '...'; --wide prints it whole."""
    a, b = runs["a/seed1"], runs["seed2"]
    narrow, wide = compare(str(a), str(b), "--no-view"), compare(str(a), str(b), "--no-view", "--wide")
    assert narrow.returncode == 0 and wide.returncode == 0, narrow.stderr + wide.stderr
    flat = _flat(json.loads((a / "metrics.json").read_text()))
    long_values = {k: v for k, v in flat.items() if isinstance(v, str) and len(v) > 40}
    assert long_values, "no long value to elide"
    assert max(len(ln) for ln in wide.stdout.splitlines()) > 120  # the case at hand: it would not fit
    assert max(len(ln) for ln in narrow.stdout.splitlines()) <= 120
    for key, value in long_values.items():
        assert value in wide.stdout
        assert value not in narrow.stdout
        shown = [c for ln in narrow.stdout.splitlines() for c in ln.split() if "..." in c and
                 c.startswith(value[:4]) and c.endswith(value[-4:])]
        assert shown, key
        head, tail = shown[0].split("...")
        assert value.startswith(head) and value.endswith(tail) and abs(len(head) - len(tail)) <= 1


def test_elision_and_widths():
    assert elide("abcdefghij", 10) == "abcdefghij"
    assert elide("abcdefghijklmnop", 9) == "abc...nop" and len(elide("x" * 99, 20)) == 20
    assert fit_widths([10, 20, 30], 100) == [10, 20, 30]  # fits: unchanged
    w = fit_widths([60, 64, 64, 24], 120)  # the widest cut to one common width, as little as needed
    assert sum(w) + 2 * 3 <= 120 and sum(w) + 2 * 3 > 117 and w[3] == 24 and w[0] == w[1] == w[2]
    assert fit_widths([50] * 10, 120) == [12] * 10  # never below the floor: then the table is wider


def test_without_a_display_the_tables_and_a_note_naming_web_exit_0(runs):
    """The tables are the job: without a display (and without --web) compare prints them, then one note that
    names --web, and exits 0, with nothing on stderr."""
    a, b = runs["a/seed1"], runs["seed2"]
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    res = subprocess.run([sys.executable, "-m", "hil.cli", "compare", str(a), str(b)], capture_output=True,
                         text=True, timeout=120, env=env)
    assert res.returncode == 0 and res.stderr == ""
    lines = res.stdout.splitlines()
    assert lines[0].split()[:1] == ["metric"] and any(ln.startswith("frames_sent ") for ln in lines)
    notes = [ln for ln in lines if ln.startswith("note:")]
    assert notes == [lines[-1]] and "--web" in notes[0] and re.search(r"\bno display\b", notes[0])
