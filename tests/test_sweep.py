"""Sweeps on Dask: spec checks, expansion and sampling, result rows equal to `cartpole-hil run`, a killed worker,
an interrupted sweep resumed."""
from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from scipy import stats

from hil.batch.engine import Engine
from hil.batch.plots import write_report
from hil.batch.results import Results, read_results, results_schema
from hil.batch.spec import draw_samples, expand, load_spec, parse_spec
from hil.batch.sweep import _payload, run_sweep
from hil.batch.worker import _WORKER, execute_run, flatten_metrics
from hil.errors import ConfigError

# wall-clock dependent metrics: everything else of a run is deterministic
TIMING = {"wall_time_s", "real_time_factor", "setup_time_s", "task_time_s"}
EIGHT = """
seeds = [3, 7]
[set]
"run.duration_s" = {duration}
"bus.jitter_s" = 2e-4
"bus.drop_rate" = 0.03
[grid]
"bus.latency_s" = [5e-5, 0.004]
"sensor.encoder_cpr" = [4096, 256]
"""


def _spec(tmp_path: Path, text: str, name: str = "spec.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize("text, key", [
    ('bogus = 1', "bogus"),
    ('[grid]\n"bus.latency" = [0.0]', "bus.latency"),
    ('[grid]\n"bus.drop_rate" = [0.1, 2.0]', "bus.drop_rate"),
    ('[grid]\n"bus.latency_s" = []', "bus.latency_s"),
    ('[set]\n"run.mode" = "realtime"', "run.mode"),
    ('[set]\n"run.seed" = 3', "run.seed"),
    ('seeds = 0', "seeds"),
    ('seeds = [1, 1]', "seeds"),
    ('[sample]\ncount = 4\n"plant.m_p" = { dist = "beta", low = 0.1, high = 0.2 }', "dist"),
    ('[sample]\ncount = 4\n"plant.m_p" = { dist = "uniform", low = 0.3, high = 0.2 }', "plant.m_p"),
    ('[sample]\ncount = 4\n"plant.m_p" = { dist = "log-uniform", low = 0.0, high = 0.2 }', "plant.m_p"),
    ('[sample]\ncount = 4\n"plant.m_p" = { dist = "normal", mean = 0.2 }', "std"),
    ('[sample]\ncount = 4\n"plant.m_p" = { dist = "uniform", low = -1.0, high = 0.2 }', "plant.m_p"),
    ('[sample]\ncount = 4\n"controller.law" = { dist = "uniform", low = 0, high = 1 }', "controller.law"),
    ('[grid]\n"bus.latency_s" = [0.0]\n[set]\n"bus.latency_s" = 0.1', "bus.latency_s"),
    ('[grid]\n"sensor.cart_lsb_m" = [1e-4, 1e-7]', "sensor.cart_lsb_m"),  # the 20-bit signal: +-5 cm
    ('[set]\n"controller.gains" = "bad_gains.json"', "controller.gains"),
    ('[grid]\n"run.progress" = [true, false]', "run.progress"),
])
def test_a_bad_spec_is_refused_by_key(tmp_path, text, key):
    (tmp_path / "bad_gains.json").write_text('{"lqr": {"K": [1, 2]}}')
    with pytest.raises(ConfigError, match=f"'{key}'|{key}"):
        expand(load_spec(_spec(tmp_path, text)))


def test_the_cli_refuses_a_bad_spec_with_one_error_line_and_writes_nothing(tmp_path, capsys):
    from hil.cli.main import main

    spec = _spec(tmp_path, '[grid]\n"bus.latency_s" = [0.001, -0.5]\n')
    out = tmp_path / "out"
    assert main(["sweep", str(spec), "--out", str(out)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "'bus.latency_s'" in lines[0] and "-0.5" in lines[0]
    assert not out.exists()


def test_a_grid_times_seeds_is_the_full_factorial_in_order(tmp_path):
    runs = expand(load_spec(_spec(tmp_path, EIGHT.format(duration=1.0))))
    assert [(r.values["bus.latency_s"], r.values["sensor.encoder_cpr"], r.seed) for r in runs] == [
        (lat, cpr, seed) for lat in (5e-5, 0.004) for cpr in (4096, 256) for seed in (3, 7)]
    assert all(r.scenario["run.mode"] == "lockstep" and r.scenario["bus.drop_rate"] == 0.03 for r in runs)
    assert [r.scenario["run.seed"] for r in runs] == [r.seed for r in runs]
    again = expand(load_spec(_spec(tmp_path, EIGHT.format(duration=1.0), "copy.toml")))
    assert [r.hash for r in again] == [r.hash for r in runs] and len({r.hash for r in runs}) == 8


def test_a_seed_count_counts_from_the_base_seed_and_nested_tables_are_dotted_keys(tmp_path):
    spec = parse_spec({"scenario": "hard", "seeds": 3, "set": {"run": {"duration_s": 1.0}},
                       "grid": {"bus": {"latency_s": [0.0, 0.001]}}})
    runs = expand(spec)
    base_seed = expand(parse_spec({"scenario": "hard"}))[0].seed
    assert [r.seed for r in runs[:3]] == [base_seed, base_seed + 1, base_seed + 2]
    assert runs[0].scenario["sensor.encoder_cpr"] == 1024 and runs[0].scenario["run.duration_s"] == 1.0


def test_samples_are_reproducible_within_bounds_and_follow_their_distributions():
    spec = parse_spec({"sample": {"count": 4000, "seed": 5,
                                  "plant.m_p": {"dist": "uniform", "low": 0.1, "high": 0.3},
                                  "bus.latency_s": {"dist": "log-uniform", "low": 1e-5, "high": 1e-2},
                                  "plant.l": {"dist": "normal", "mean": 1.0, "std": 0.2, "low": 0.9, "high": 1.5},
                                  "sensor.encoder_cpr": {"dist": "log-uniform", "low": 256, "high": 8192}}})
    draws = draw_samples(spec)
    assert draws == draw_samples(spec)
    cols = {k: np.array([d[k] for d in draws]) for k in draws[0]}
    assert cols["plant.m_p"].min() >= 0.1 and cols["plant.m_p"].max() <= 0.3
    assert abs(cols["plant.m_p"].mean() - 0.2) < 0.005  # sd of the mean: 0.058 / sqrt(4000) = 0.0009
    logs = np.log10(cols["bus.latency_s"])
    assert logs.min() >= -5 and logs.max() <= -2 and abs(logs.mean() + 3.5) < 0.05  # uniform in the exponent
    assert cols["plant.l"].min() >= 0.9 and cols["plant.l"].max() <= 1.5
    ref = stats.truncnorm((0.9 - 1.0) / 0.2, (1.5 - 1.0) / 0.2, loc=1.0, scale=0.2)
    assert abs(cols["plant.l"].mean() - ref.mean()) < 4 * ref.std() / np.sqrt(4000)
    assert cols["sensor.encoder_cpr"].dtype.kind == "i" and cols["sensor.encoder_cpr"].min() >= 256


def test_a_failing_run_is_a_row_with_its_error(tmp_path):
    run = expand(parse_spec({"set": {"run.duration_s": 0.01}}))[0]
    _WORKER["fmu_path"] = tmp_path / "missing.fmu"
    try:
        row = execute_run(_payload(run, None))
    finally:
        _WORKER.clear()
    assert row["error"].startswith("FmuError") and "missing.fmu" in row["error"]
    assert row["run"] == 0 and row["hash"] == run.hash and row["task_time_s"] >= 0


def test_results_are_kept_as_they_come_and_resume_keeps_them(tmp_path):
    spec = parse_spec({"grid": {"bus.latency_s": [0.0, 0.001, 0.002]}})
    runs = expand(spec)
    schema = results_schema(spec, runs, {"stabilized": True, "settling_time_phi_s": None, "frames_sent": 3})
    rows = [{"run": r.index, "hash": r.hash, "bus.latency_s": r.values["bus.latency_s"], "seed": r.seed,
             "stabilized": r.index != 1, "settling_time_phi_s": 0.5 * r.index or None, "frames_sent": 10 + r.index,
             "error": "FmuError: x, \"y\"" if r.index == 2 else None, "wall_time_s": 0.1, "task_time_s": 0.2}
            for r in runs]
    with pytest.raises(KeyboardInterrupt), Results(tmp_path, schema, resume=False) as res:
        res.add(rows[2])
        res.add(rows[0])
        raise KeyboardInterrupt
    assert read_results(tmp_path / "results.csv", schema).to_pylist() == [rows[2], rows[0]]
    assert pq.read_table(tmp_path / "results.parquet").to_pylist() == [rows[0], rows[2]]
    with pytest.raises(ConfigError, match="--resume"):
        Results(tmp_path, schema, resume=False)
    res = Results(tmp_path, schema, resume=True)
    assert res.done == {runs[0].hash, runs[2].hash}
    with res:
        res.add(rows[1])
    assert read_results(tmp_path / "results.csv", schema).to_pylist() == rows  # in run order once complete
    assert pq.read_table(tmp_path / "results.parquet").to_pylist() == rows



def test_resume_from_results_with_other_columns_keeps_the_rows_in_the_new_columns(tmp_path):
    """A results.csv of another version (a metric less, one that is gone): resumed, its rows are kept under this
    sweep's columns (the new one empty) before any line is appended, so an interrupted resume still reads back."""
    import csv

    spec = parse_spec({"grid": {"bus.latency_s": [0.0, 0.001]}})
    runs = expand(spec)
    new = results_schema(spec, runs, {"stabilized": True, "frames_sent": 3})
    old = results_schema(spec, runs, {"stabilized": True, "gone_metric": 1.5})
    row = {"run": 0, "hash": runs[0].hash, "bus.latency_s": 0.0, "seed": runs[0].seed, "stabilized": True,
           "gone_metric": 1.5, "error": None, "wall_time_s": 0.1, "task_time_s": 0.2}
    with Results(tmp_path, old, resume=False) as res:
        res.add(row)
    with pytest.raises(KeyboardInterrupt), Results(tmp_path, new, resume=True) as res:
        assert res.done == {runs[0].hash}
        res.add({**row, "run": 1, "hash": runs[1].hash, "frames_sent": 7})
        raise KeyboardInterrupt
    with open(tmp_path / "results.csv", newline="") as f:
        lines = list(csv.reader(f))
    assert lines[0] == new.names and {len(ln) for ln in lines} == {len(new.names)} and len(lines) == 3
    back = read_results(tmp_path / "results.csv", new).to_pylist()
    assert [r["frames_sent"] for r in back] == [None, 7] and back[0]["stabilized"] is True

def _metrics_equal(row: dict, metrics: dict) -> None:
    flat = {k: v for k, v in flatten_metrics(metrics).items() if k not in TIMING}
    assert flat, "no metrics"
    assert {k: row[k] for k in flat} == flat


@pytest.mark.slow
def test_an_8_run_sweep_on_2_workers_equals_cartpole_hil_run(tmp_path):
    from hil.cli.main import main

    out = tmp_path / "sweep"
    res = run_sweep(load_spec(_spec(tmp_path, EIGHT.format(duration=1.5))), out, workers=2, progress=False)
    assert res.failed == 0 and res.table.num_rows == 8
    rows = res.table.to_pylist()
    assert [r["run"] for r in rows] == list(range(8))
    assert len({(r["frames_dropped"], r["observer_rms_error"]) for r in rows}) == 8  # seeds and keys matter
    for row in rows:
        run_dir = tmp_path / f"run{row['run']}"
        assert main(["run", "--quiet", "--out", str(run_dir), "--set", "run.duration_s=1.5",
                     "--set", "bus.jitter_s=2e-4", "--set", "bus.drop_rate=0.03",
                     "--set", f"bus.latency_s={row['bus.latency_s']!r}",
                     "--set", f"sensor.encoder_cpr={row['sensor.encoder_cpr']}",
                     "--set", f"run.seed={row['seed']}"]) == 0
        _metrics_equal(row, json.loads((run_dir / "metrics.json").read_text()))
    assert read_results(out / "results.csv").num_rows == 8
    assert (out / "stabilized_heatmap.png").stat().st_size > 0 and "![" in (out / "summary.md").read_text()


@pytest.mark.slow
def test_a_killed_worker_is_retried_and_the_sweep_still_gives_every_row(tmp_path):
    from distributed import Client, LocalCluster

    out = tmp_path / "sweep"
    killed: list[int] = []
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address="127.0.0.1:0", scheduler_kwargs={"dashboard": False}) as cluster:
        # the worker processes' ids, asked before the sweep: the killer thread then makes no Dask call (a second
        # client used from another thread while the sweep's client waits is a Dask race of its own)
        with Client(cluster) as client:
            victim = next(iter(client.run(os.getpid).values()))

        def killer() -> None:
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:
                csv = out / "results.csv"
                if csv.exists() and len(csv.read_text().splitlines()) >= 2:  # header and a first row
                    os.kill(victim, signal.SIGKILL)
                    killed.append(len(csv.read_text().splitlines()) - 1)
                    return
                time.sleep(0.02)

        thread = threading.Thread(target=killer)
        thread.start()
        res = run_sweep(load_spec(_spec(tmp_path, EIGHT.format(duration=4.0))), out,
                        scheduler=cluster.scheduler_address, progress=False)
        thread.join()
    assert killed and killed[0] < 8, "the worker was not killed while the sweep ran"
    rows = res.table.to_pylist()
    assert len(rows) == 8 and len({r["hash"] for r in rows}) == 8
    assert all(r["error"] is None for r in rows), [r["error"] for r in rows]


@pytest.mark.slow
def test_an_interrupted_sweep_resumed_runs_only_the_missing_rows(tmp_path):
    spec = _spec(tmp_path, EIGHT.format(duration=3.0))
    out = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "hil.cli", "sweep", str(spec), "--workers", "2", "--out", str(out), "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    csv = out / "results.csv"
    while time.monotonic() < deadline and not (csv.exists() and len(csv.read_text().splitlines()) >= 3):
        time.sleep(0.02)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    first = read_results(csv).to_pylist()
    assert 2 <= len(first) < 8 and pq.read_table(out / "results.parquet").num_rows == len(first)
    res = subprocess.run(cmd + ["--resume"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert f"{8 - len(first)} run now, {len(first)} already done" in res.stdout
    rows = read_results(csv).to_pylist()
    assert len(rows) == 8 and len({r["hash"] for r in rows}) == 8
    by_hash = {r["hash"]: r for r in rows}
    assert all(by_hash[r["hash"]] == r for r in first)  # the same rows, task times included: not run again


def test_a_worker_s_reused_fmu_gives_the_trace_of_a_fresh_one(fmu_path):
    from hil.rig.master import run_scenario
    from hil.rig.scenario import load_scenario
    from plant_fmu.wrapper import FmuPlant

    sc = load_scenario("hard", {"run.duration_s": 1.0, "run.progress": False})
    other = sc.with_overrides({"plant.m_p": 0.3, "plant.phi0": -0.2})
    fresh = run_scenario(sc, None, record=False, fmu_path=fmu_path).trace
    with FmuPlant(fmu_path) as plant:
        run_scenario(other, None, record=False, plant=plant)  # another plant and start first
        reused = run_scenario(sc, None, record=False, plant=plant).trace
    assert all(np.array_equal(fresh[k], reused[k]) for k in fresh)


@pytest.mark.slow
def test_a_task_that_fails_on_the_cluster_is_returned_as_its_error_when_asked():
    with Engine(workers=1, plants=[]) as engine:
        out = dict(engine.map_unordered(math.sqrt, [-1.0, 4.0], return_exceptions=True))
        assert isinstance(out[-1.0], ValueError) and out[4.0] == 2.0
        with pytest.raises(ValueError):
            list(engine.map_unordered(math.sqrt, [-1.0]))


@pytest.mark.slow
def test_record_writes_each_run_s_folder_with_a_finished_recording(tmp_path):
    out = tmp_path / "sweep"
    spec = _spec(tmp_path, 'record = true\nseeds = 3\n[set]\n"run.duration_s" = 0.5\n')
    res = run_sweep(load_spec(spec), out, workers=1, progress=False)
    rows = res.table.to_pylist()
    assert res.failed == 0 and len(rows) == 3
    for row in rows:
        run_dir = out / "runs" / f"run-{row['run']:05d}-{row['hash'][:8]}"
        _metrics_equal(row, json.loads((run_dir / "metrics.json").read_text()))
        verify = subprocess.run([str(Path(sys.executable).parent / "rerun"), "rrd", "verify",
                                 str(run_dir / "recording.rrd")], capture_output=True, text=True, timeout=120)
        assert verify.returncode == 0, verify.stderr


@pytest.mark.parametrize("grid", [['"controller.law" = ["lqr", "integrated"]'],
                                  ['"controller.law" = ["lqr", "integrated"]', '"bus.latency_s" = [0.0, 0.002]']])
def test_text_valued_keys_are_plotted_on_named_ticks(tmp_path, grid):
    """A grid over a law (text, not a number) gets its plots and summary: one point per named value."""
    spec = load_spec(_spec(tmp_path, "[grid]\n" + "\n".join(grid) + "\n"))
    laws = ["lqr", "integrated"] * (1 if len(grid) == 1 else 2)
    cols = {"run": list(range(len(laws))), "controller.law": laws, "seed": [0] * len(laws),
            "stabilized": [True, False] * (len(laws) // 2), "settling_time_phi_s": [3.2, None] * (len(laws) // 2),
            "settling_time_x_s": [3.0, None] * (len(laws) // 2), "final_abs_phi_rad": [0.001, 2.0] * (len(laws) // 2),
            "error": [None] * len(laws)}
    if len(grid) == 2:
        cols["bus.latency_s"] = [0.0, 0.0, 0.002, 0.002]
    files = write_report(tmp_path, spec, pa.table(cols))
    assert all(f.is_file() and f.stat().st_size > 0 for f in files)
    assert "stabilized" in files[0].name and (tmp_path / "summary.md").read_text().count("| lqr |") >= 1


@pytest.mark.slow
def test_bench_sweep_measures_every_ratio_it_reports():
    """`cartpole-hil bench sweep`, small: it runs to the end and prints each target's line with a number (the
    figures themselves are for an idle machine, docs/sweeps.md, not for a test)."""
    res = subprocess.run([sys.executable, "-m", "hil.cli", "bench", "sweep", "--runs", "2", "--repeat", "1",
                          "--sweep-rounds", "1", "--duration", "0.5"], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    lines = res.stdout.splitlines()
    for target in ("(target <= 5)", "(target <= 8)", "(target >= 1.7)", "(target <= 20)"):
        line = next(ln for ln in lines if target in ln)
        figure = re.search(r"(-?\d+\.\d+) (x|%) [^(]*\(target", line)  # "ratio  3.41 x simulate_fmu (target <= 5)"
        assert figure and math.isfinite(float(figure.group(1))) and float(figure.group(1)) > 0, line
    assert any(ln.startswith("machine during the bench: host steal") for ln in lines)
