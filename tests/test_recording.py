"""The recording read back with rerun's own reader: every series, on whole nanoseconds, against trace.csv."""
from __future__ import annotations

from fractions import Fraction

import numpy as np
import pyarrow.compute as pc
import pytest
from rerun.chunk import RrdReader

from hil.outputs.recorder import (
    CAN_NODE_SERIES,
    LATENCY,
    RATE_WINDOW_S,
    SECOC_BURSTS,
    SERIES,
    TRACE_COLUMNS,
    VIEWS,
    read_trace,
    time_ns,
)
from hil.rig.master import run_scenario
from hil.rig.scenario import load_scenario

DURATION = 2.0


@pytest.fixture(scope="module")
def faulty_run(fmu_path, tmp_path_factory):
    """A run that drops and rejects frames and times out into SAFE and back (a 2 ms timeout on the hard link)."""
    sc = load_scenario("hard", ["run.progress=false", f"run.duration_s={DURATION}", "controller.timeout_s=0.002",
                                "bus.log_format=none"])
    r = run_scenario(sc, tmp_path_factory.mktemp("faulty"), fmu_path=fmu_path)
    assert r.metrics["firmware"]["timeouts"] > 0 and r.metrics["frames_dropped"] > 0
    return r


@pytest.fixture(scope="module")
def recorded(faulty_run):
    """entity -> (sim_time in ns, values) as rerun's dataframe reader returns them."""
    reader = RrdReader(str(faulty_run.out_dir / "recording.rrd")).stream().collect().reader("sim_time")
    entities = [s.entity for s in SERIES] + [LATENCY.entity] + [
        spec[1].format(node=node) for node in ("plant", "controller") for spec in CAN_NODE_SERIES]
    cols = {entity: f"{entity}:Scalars:scalars" for entity in entities}
    # one query of every column (a query per column costs about 0.2 s each); each column's rows are those where
    # it is not null, as in a query of that column alone (the reader fills nothing in by default)
    every = reader.select("sim_time", *cols.values()).to_arrow_table()
    out = {}
    for entity, col in cols.items():
        table = every.filter(pc.invert(pc.is_null(every[col])))
        ns = table["sim_time"].cast("int64").to_numpy()
        values = np.array([v[0] for v in table[col].to_pylist()], dtype=float)
        out[entity] = ns, values
    return out


def _nearest_ns(t: np.ndarray) -> np.ndarray:
    """The exact nearest nanosecond of each double, in rational arithmetic (no tick time is a tie)."""
    return np.array([round(Fraction(float(x)) * 10**9) for x in t], dtype=np.int64)


def test_every_tick_series_is_on_the_ticks_rounded_to_the_nearest_nanosecond(faulty_run, recorded):
    trace = read_trace(faulty_run.out_dir / "trace.csv")
    expected_ns = _nearest_ns(trace["t"])
    truncated = np.array([int(Fraction(float(x)) * 10**9) for x in trace["t"]], dtype=np.int64)
    assert np.count_nonzero(expected_ns != truncated) > 100  # e.g. 0.5005 s is 500499999.99... ns
    for s in SERIES:
        ns, _ = recorded[s.entity]
        assert np.array_equal(ns, expected_ns), s.entity


def test_series_of_trace_columns_equal_trace_csv_exactly(faulty_run, recorded):
    trace = read_trace(faulty_run.out_dir / "trace.csv")
    checked = set()
    for s in SERIES:
        if s.column in TRACE_COLUMNS:
            assert np.array_equal(recorded[s.entity][1], trace[s.column]), s.entity
            checked.add(s.column)
    assert checked == set(TRACE_COLUMNS) - {"t"}  # every column of the trace is in the recording
    err = recorded["/angular_velocity/error"][1]
    assert np.array_equal(err, trace["phi_dot_hat"] - trace["phi_dot"])


def test_series_beyond_the_trace_agree_with_the_run(faulty_run, recorded):
    """Columns trace.csv does not hold, each against what the run says elsewhere (its inputs, its metrics)."""
    tr, m, inputs = faulty_run.trace, faulty_run.metrics, faulty_run.inputs
    t = tr["t"]
    held = np.searchsorted(inputs["t"], t, side="right") - 1  # the disturbance held at each tick
    assert np.array_equal(recorded["/force/disturbance"][1], inputs["d"][held])
    state = recorded["/firmware/state"][1]
    assert set(np.unique(state)) == {0.0, 1.0, 2.0} and state[0] == 0.0  # INIT until the first frame (2 ms)
    trips = recorded["/firmware/checks/trips"][1]
    assert trips[-1] == m["firmware"]["trips"] == 0  # FAULT latches: 3 never appears in this run
    entries = recorded["/firmware/checks/safe_entries"][1]
    assert entries[-1] == m["firmware"]["timeouts"] and np.all(np.diff(entries) >= 0)
    assert np.array_equal(np.flatnonzero(np.diff(entries)) + 1,
                          np.flatnonzero((state[1:] == 2.0) & (state[:-1] != 2.0)) + 1)
    for entity, key in (("/bus/frames_sent", "frames_sent"), ("/bus/frames_delivered", "frames_delivered"),
                        ("/bus/frames_dropped", "frames_dropped"), ("/bus/frames_rejected", "frames_rejected")):
        v = recorded[entity][1]
        assert np.all(np.diff(v) >= 0) and 0 < v[-1] <= m[key] <= v[-1] + 3, entity  # frames after the last tick
    x_meas = recorded["/cart/x_measured"][1]
    lsb = 0.001  # the hard scenario's cart resolution
    assert np.abs(x_meas - np.round(x_meas / lsb) * lsb).max() < 1e-9
    assert np.abs(x_meas - tr["x"])[t > 0.01].max() < 0.02  # quantised and delayed, not another signal


def test_frame_rates_count_the_frames_of_the_last_100_ms(faulty_run, recorded):
    ticks_per_window = round(RATE_WINDOW_S / 1e-3)
    for rate_entity, count_entity in (("/bus/rate/sent", "/bus/frames_sent"),
                                      ("/bus/rate/delivered", "/bus/frames_delivered")):
        rate, count = recorded[rate_entity][1], recorded[count_entity][1]
        before = np.concatenate((np.zeros(ticks_per_window), count[:-ticks_per_window]))
        assert np.allclose(rate * RATE_WINDOW_S, count - before, atol=1e-9), rate_entity
    steady = recorded["/bus/rate/sent"][1][ticks_per_window:]
    assert 1900 < np.median(steady) < 2100  # EncoderAngle and ForceCommand at 1 kHz, a heartbeat at 10 Hz


def test_latency_is_one_point_per_delivered_frame_in_microseconds(faulty_run, recorded):
    ns, lat_us = recorded[LATENCY.entity]
    m = faulty_run.metrics
    assert lat_us.size == m["frames_delivered"]
    assert lat_us.mean() * 1e-6 == pytest.approx(m["latency_mean_s"], rel=1e-12)
    assert lat_us.max() * 1e-6 == pytest.approx(m["latency_max_s"], rel=1e-12)
    assert np.all(np.diff(ns) >= 0) and ns[-1] <= DURATION * 1e9


def test_can_nodes_fault_confinement_at_the_ticks(faulty_run, recorded):
    """TEC, REC and state of each CAN node (the channel's step series sampled at the ticks) against metrics.json's
    fault confinement summary of the same run."""
    nodes = faulty_run.metrics["can_nodes"]
    assert set(nodes) == {"plant", "controller"}
    for node, summary in nodes.items():
        for key in ("tec", "rec"):
            v = recorded[f"/can/counters/{node}_{key}"][1]
            assert v[-1] == summary[key] and 0 <= v.min() and v.max() <= summary[f"{key}_max"], (node, key)
        assert recorded[f"/can/counters/{node}_tec"][1].max() > 0  # the wire errors of the hard link show
        state = recorded[f"/can/state/{node}"][1]
        passive = np.count_nonzero(state == 1.0) * 1e-3  # ticks every 1 ms
        tol = 1e-3 * (1 + summary["error_passive_count"])  # a tick's worth per entry into error passive
        assert passive == pytest.approx(summary["time_error_passive_s"], abs=tol)


def test_every_view_shows_one_quantity_and_every_shown_series_exists(recorded):
    entities = {s.entity for s in SERIES} | {LATENCY.entity, SECOC_BURSTS.entity}  # (the last: SecOC runs only)
    shown = {e for v in VIEWS for e in v.entities if not e.endswith("/**")}
    assert shown <= entities
    for v in VIEWS:
        for e in v.entities:
            if e.endswith("/**"):
                assert any(k.startswith(e[:-2]) for k in recorded), e
    # the cumulative sent and delivered counts are recorded but shown as rates (20,000 frames would flatten
    # the drop and reject counts on a shared axis)
    assert entities - shown == {"/bus/frames_sent", "/bus/frames_delivered"}
    units = {v.name: v.name[v.name.find("("):] for v in VIEWS if "(" in v.name}
    assert units["frame latency (us)"] == "(us)" and units["bus traffic (frames/s)"] == "(frames/s)"


def test_recorded_times_round_half_a_nanosecond_up():
    assert time_ns(np.array([0.5005, 1e-9 * 0.5 + 1e-18, 2.0])).tolist() == [500500000, 1, 2000000000]


def test_state_names_are_the_firmwares():
    from controller.firmware import STATE_NAMES as FIRMWARE_STATES
    from hil.outputs.recorder import STATE_NAMES

    assert STATE_NAMES == FIRMWARE_STATES


def test_a_trip_is_counted_when_the_firmware_enters_fault(fmu_path, tmp_path):
    """A cart beyond a narrow trip envelope: the run's FAULT entry is the recording's trip, at its tick."""
    sc = load_scenario(None, ["run.progress=false", "run.duration_s=0.3", "controller.trip_x_m=0.3",
                              "controller.arm_x_m=0.2", "bus.log_format=none"])
    r = run_scenario(sc, tmp_path, fmu_path=fmu_path)
    assert r.metrics["firmware"]["trips"] == 1
    reader = RrdReader(str(tmp_path / "recording.rrd")).stream().collect().reader("sim_time")
    col = "/firmware/checks/trips:Scalars:scalars"
    trips = np.array([v[0] for v in reader.select(col).to_arrow_table()[col].to_pylist() if v is not None])
    state = r.trace["state"]
    k = int(np.flatnonzero(state == 3.0)[0])
    assert np.all(trips[:k] == 0) and np.all(trips[k:] == 1)
    assert r.trace["t"][k] == pytest.approx(r.metrics["firmware"]["fault_time_s"], abs=1e-9)


def test_flat_row_buffer_gives_the_columns_of_row_tuples():
    """The lockstep loop's flat double buffer and the real-time loop's row tuples give the same arrays, bit for bit
    (ints, NaN, infinities and signed zeros included)."""
    from hil.outputs.recorder import ROW_COLUMNS, RunBuffers

    rng = np.random.default_rng(13)
    special = [0.0, -0.0, np.nan, np.inf, -np.inf, 5e-324, 1.7976931348623157e308]
    rows = []
    for _ in range(500):
        values = [float(v) for v in rng.normal(size=len(ROW_COLUMNS)) * 10.0 ** rng.integers(-300, 300)]
        values[-5:] = [int(v) for v in rng.integers(0, 2**31, size=5)]  # state and the counters are ints
        values[int(rng.integers(0, 12))] = special[int(rng.integers(0, len(special)))]
        rows.append(tuple(values))
    by_rows, flat = RunBuffers(), RunBuffers()
    for row in rows:
        by_rows.rows.append(row)
        flat.flat.extend(row)
    a, b = by_rows.arrays(), flat.arrays()
    assert len(by_rows) == len(flat) == len(rows)
    assert list(a) == list(b) == list(ROW_COLUMNS)
    for name in ROW_COLUMNS:
        assert a[name].dtype == b[name].dtype and a[name].tobytes() == b[name].tobytes(), name
    assert RunBuffers().arrays()["t"].size == 0


def test_trace_csv_reads_back_every_double_exactly_with_the_csv_module(tmp_path):
    """trace.csv holds each double as text that Python's float() (an independent parser) turns back into the same
    bits: random bit patterns over the whole range, subnormals, signed zero, infinities and NaN."""
    import csv

    from hil.outputs.recorder import write_trace

    rng = np.random.default_rng(7)
    bits = rng.integers(0, 2**63, 4000, dtype=np.int64).view(float)
    bits = bits[np.isfinite(bits)] * np.where(rng.random(bits[np.isfinite(bits)].size) < 0.5, -1.0, 1.0)
    special = np.array([0.0, -0.0, 5e-324, -2.2250738585072014e-308, 1.7976931348623157e308, np.inf, -np.inf,
                        np.nan, 0.1, 1 / 3, 1e16, 1e-7, 123456789.0])
    values = np.concatenate([special, bits, rng.normal(size=4000) * 10.0 ** rng.integers(-15, 15, 4000)])
    arrays = {name: np.roll(values, i) for i, name in enumerate(TRACE_COLUMNS)}
    write_trace(tmp_path / "trace.csv", arrays)
    with open(tmp_path / "trace.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == list(TRACE_COLUMNS) and len(rows) == values.size + 1
    for i, name in enumerate(TRACE_COLUMNS):
        back = np.array([float(r[i]) for r in rows[1:]])
        same = (back.view(np.int64) == arrays[name].view(np.int64)) | (np.isnan(back) & np.isnan(arrays[name]))
        assert same.all(), [(rows[1 + j][i], arrays[name][j]) for j in np.flatnonzero(~same)[:3]]


def test_a_trace_of_no_rows_is_its_header(tmp_path):
    """An interrupted run before its first tick: trace.csv is the header line alone, and reads back empty."""
    from hil.outputs.recorder import write_trace

    write_trace(tmp_path / "trace.csv", {name: np.array([]) for name in TRACE_COLUMNS})
    assert (tmp_path / "trace.csv").read_text() == ",".join(TRACE_COLUMNS) + "\n"
    assert all(v.size == 0 for v in read_trace(tmp_path / "trace.csv").values())
