"""Sweeps and Monte-Carlo runs: a spec of scenario keys to vary (:mod:`hil.batch.spec`), one lockstep run per
point and seed on the Dask workers of :class:`hil.batch.engine.Engine` (:func:`hil.batch.worker.execute_run`),
the rows into results.csv and results.parquet (:mod:`hil.batch.results`), then plots and summary.md
(:mod:`hil.batch.plots`). :func:`run_sweep` is the whole of it, in that order.
"""
from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import pyarrow as pa
from tqdm import tqdm

from hil.batch.engine import Engine, TlsFiles, check_options
from hil.batch.plots import write_report
from hil.batch.results import Results, results_schema
from hil.batch.spec import Run, Spec, expand, spec_toml
from hil.batch.worker import _identity, execute_run, flatten_metrics
from hil.errors import ConfigError
from hil.rig.master import run_scenario
from hil.rig.wiring import reference_params


@dataclass
class SweepOutcome:
    out: Path
    total: int
    ran: int
    skipped: int
    failed: int
    table: pa.Table
    interrupted: bool = False
    loop_wall_s: float = 0.0  # from the first submission to the last row written


def run_sweep(spec: Spec, out: Path, *, scheduler: str | None = None, workers: int | None = None,
              resume: bool = False, progress: bool = True, engine: Engine | None = None,
              tls: TlsFiles | None = None) -> SweepOutcome:
    """Validate every run, run the missing ones on Dask, write results, plots and summary.md into ``out``.

    ``engine``: an Engine already started (its workers are used as they are); by default one is started for
    the sweep (``scheduler``, ``workers``, ``tls``) and closed at the end.
    """
    if engine is None:
        check_options(scheduler, workers, tls)
    runs = expand(spec)  # everything that can refuse the spec, before anything runs or is written
    schema = results_schema(spec, runs, _metric_columns(runs))
    out = Path(out)
    results = Results(out, schema, resume=resume)
    known = {r.hash for r in runs}
    stale = [h for h in results.done if h not in known]
    if stale:
        raise ConfigError(f"--resume: {results.csv_path} holds {len(stale)} runs that are not in this spec "
                          f"(another spec wrote it: choose another --out)")
    todo = [r for r in runs if r.hash not in results.done]
    payloads = [_payload(r, out if spec.record else None) for r in todo]
    failed = sum(1 for r in results.rows if r["error"])
    interrupted = False
    loop_wall = 0.0
    with contextlib.ExitStack() as stack:
        if engine is None and todo:  # the cluster is up (or reached) before anything is written
            engine = stack.enter_context(Engine(scheduler=scheduler, workers=workers, plants=_plants(runs),
                                                tls=tls))
        out.mkdir(parents=True, exist_ok=True)
        (out / "sweep.toml").write_text(spec_toml(spec))
        bar = _bar(len(runs), len(runs) - len(todo), failed, progress)
        try:
            with results:
                loop0 = time.perf_counter()
                if todo:
                    keys = [f"run-{p['hash']}" for p in payloads]
                    for payload, row in engine.map_unordered(execute_run, payloads, keys=keys,
                                                             return_exceptions=True):
                        if isinstance(row, Exception):  # the run took its workers down with it
                            row = {**_identity(payload), "error": f"{type(row).__name__}: {row}"}
                        results.add(row)
                        failed += bool(row["error"])
                        if bar is not None:
                            bar.set_postfix_str(f"failed {failed}", refresh=False)
                            bar.update()
                loop_wall = time.perf_counter() - loop0
        except KeyboardInterrupt:
            interrupted = True
        finally:
            if bar is not None:
                bar.close()
    table = results.table()
    if not interrupted:
        write_report(out, spec, table)
    return SweepOutcome(out, len(runs), len(todo), len(runs) - len(todo), failed, table, interrupted, loop_wall)


def _metric_columns(runs: Sequence[Run]) -> dict[str, Any]:
    """An example of every metrics column the runs give: the union, in order of first appearance, over 2 ms
    probes of the first run with each combination of the swept text and true/false values (those change which
    metrics a run has, such as ``restbus.dbc`` its ``restbus`` and latency entries; numbers change only values)."""
    shapes: dict[tuple, Run] = {}
    for r in runs:
        shapes.setdefault(tuple((k, v) for k, v in sorted(r.values.items()) if isinstance(v, (str, bool))), r)
    columns: dict[str, Any] = {}
    for r in shapes.values():
        probe = run_scenario(r.scenario.with_overrides({"run.duration_s": 2e-3}), None, record=False)
        for k, v in flatten_metrics(probe.metrics).items():
            if columns.get(k) is None:  # a first example that is None tells no type: a later one may
                columns[k] = v
    return columns


def _plants(runs: Sequence[Run]) -> list[dict[str, float]]:
    """The base run's plant (for its gains), or nothing to design when the run brings its own gains file."""
    sc = runs[0].scenario
    if sc["controller.gains"]:
        return []
    p = reference_params(sc)
    return [{k: getattr(p, k) for k in ("m_p", "m_c", "l", "g", "b_cart", "b_pivot")}]


def _payload(run: Run, out: Path | None) -> dict[str, Any]:
    return {"run": run.index, "hash": run.hash, "values": dict(run.values), "seed": run.seed,
            "scenario": run.scenario.as_dict(), "source": run.scenario.source,
            "out": str(out / "runs" / f"run-{run.index:05d}-{run.hash[:8]}") if out is not None else None}


def _bar(total: int, done: int, failed: int, progress: bool) -> Any:
    if not progress:
        return None
    bar = tqdm(total=total, initial=done, unit="run", desc="sweep", dynamic_ncols=True,
               bar_format="{l_bar}{bar}| {n}/{total} runs{postfix} [{elapsed}<{remaining}, {rate_fmt}]")
    bar.set_postfix_str(f"failed {failed}")
    return bar
