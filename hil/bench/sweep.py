"""`cartpole-hil bench sweep`: the cost of a sweep run, the scaling over workers, the sweep machinery's overhead.

Targets (issue 13), as ratios measured in one run: a sweep run (the default 10 s scenario, lockstep, no
recording) at most 5x the wall time of fmpy.simulate_fmu on the same FMU over 10 s at 1 ms; the default run with
full recording at most 8x; a sweep on 2 workers at least 1.7x the runs per second of 1 worker; the sweep
machinery (Dask dispatch, result rows, results.csv / results.parquet: the sweep's wall time on 1 worker beyond
the time the worker spent in the runs) at most 20% of the run itself.
"""
from __future__ import annotations

import argparse
import itertools
import os
import tempfile
import time
from pathlib import Path

import fmpy

from hil.batch.engine import Engine
from hil.batch.spec import expand, parse_spec
from hil.batch.sweep import _payload, run_sweep
from hil.batch.worker import execute_run
from hil.realtime import rt
from hil.rig.master import run_scenario
from hil.rig.scenario import load_scenario
from plant_fmu.build import build_fmu


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--repeat", type=int, default=5, help="rounds of the single-run timings (best is kept; default 5)")
    p.add_argument("--runs", type=int, default=16,
                   help="runs of each timed sweep (default 16: with fewer, the last run on one worker while the other idles weighs on the 2-worker rate)")
    p.add_argument("--sweep-rounds", type=int, default=3,
                   help="timed sweeps on 1 and on 2 workers (the best of each is kept; default 3)")
    p.add_argument("--duration", type=float, default=10.0, help="simulated seconds of each run (default 10)")


def run(args: argparse.Namespace) -> int:
    steal0, wall0, load0 = rt.cpu_steal_s(None), time.perf_counter(), os.getloadavg()[0]
    fmu = str(build_fmu())
    spec = parse_spec({"seeds": args.runs, "set": {"run.duration_s": args.duration}})
    sweep_runs = expand(spec)
    sc = load_scenario(None, ["run.progress=false", f"run.duration_s={args.duration!r}"])
    with tempfile.TemporaryDirectory() as tmp:
        folders = itertools.count()
        run_scenario(sc, Path(tmp) / "warm")  # warm caches (design, FMU extraction, imports)
        jobs = {
            "sim": lambda: fmpy.simulate_fmu(fmu, fmi_type="CoSimulation", stop_time=args.duration, output_interval=1e-3,
                                             start_values={"phi0": 0.3}),
            "rec": lambda: run_scenario(sc, Path(tmp) / f"rec{next(folders)}"),  # a fresh folder each time
            "sweep_run": lambda: execute_run(_payload(sweep_runs[0], None)),
        }
        best = {name: float("inf") for name in jobs}
        for _ in range(args.repeat):  # interleaved rounds, best of each: a busy spell hits all alike
            for name, job in jobs.items():
                t0 = time.perf_counter()
                job()
                best[name] = min(best[name], time.perf_counter() - t0)
        rate, busy = {1: 0.0, 2: 0.0}, {}
        with Engine(workers=1) as one, Engine(workers=2) as two:  # both up: their rounds interleave
            engines = {1: one, 2: two}
            for engine in engines.values():
                # every worker warm (imports, its FMU instance, the caches of a first run), not just the first
                # to take a task: one run pinned to each worker
                client = engine.client
                warm = [client.submit(execute_run, _payload(sweep_runs[0], None), workers=[address], pure=False)
                        for address in client.scheduler_info(n_workers=-1)["workers"]]
                errors = [row["error"] for row in client.gather(warm) if row["error"] is not None]
                assert not errors, errors
            for k in range(args.sweep_rounds):  # 1 worker, 2 workers, 1, 2, ...: the best round of each, so
                for n, engine in engines.items():  # a slow spell of the host hits both alike
                    res = run_sweep(spec, Path(tmp) / f"sweep{n}-{k}", progress=False, engine=engine)
                    assert res.failed == 0, res.table.column("error").to_pylist()
                    if res.table.num_rows / res.loop_wall_s > rate[n]:
                        rate[n] = res.table.num_rows / res.loop_wall_s
                        busy[n] = sum(res.table.column("task_time_s").to_pylist())  # inside execute_run
    t_sim, t_rec, t_run = best["sim"], best["rec"], best["sweep_run"]
    # 1 worker: the sweep's wall time beyond the time its worker spent in the runs, in the same interval
    overhead = (args.runs / rate[1] - busy[1]) / busy[1]
    d = f"{args.duration:g} s"
    print(f"simulate_fmu, {d} at 1 ms (CS):".ljust(48) + f"{t_sim * 1e3:8.1f} ms")
    print(f"sweep run, default {d}, lockstep, no files:".ljust(48) + f"{t_run * 1e3:8.1f} ms   "
          f"ratio {t_run / t_sim:5.2f} x simulate_fmu (target <= 5)")
    print(f"default run, {d}, full recording:".ljust(48) + f"{t_rec * 1e3:8.1f} ms   "
          f"ratio {t_rec / t_sim:5.2f} x simulate_fmu (target <= 8)")
    print(f"sweep of {args.runs} runs of {args.duration:g} s, 1 worker:        {rate[1]:8.2f} runs/s   "
          f"(best of {args.sweep_rounds} sweeps)")
    print(f"sweep of {args.runs} runs of {args.duration:g} s, 2 workers:       {rate[2]:8.2f} runs/s   "
          f"ratio {rate[2] / rate[1]:5.2f} x 1 worker (target >= 1.7)")
    print(f"mean run time on a worker, in those sweeps:     {busy[1] / args.runs * 1e3:8.1f} ms alone, "
          f"{busy[2] / args.runs * 1e3:.1f} ms two at a time; the 2 workers busy "
          f"{100 * busy[2] / (2 * args.runs / rate[2]):.0f} % of the sweep's wall time")
    print(f"sweep machinery per run (1 worker):            {(args.runs / rate[1] - busy[1]) / args.runs * 1e3:8.1f} ms   "
          f"{100 * overhead:5.1f} % of the run (target <= 20)")
    steal1, wall1 = rt.cpu_steal_s(None), time.perf_counter()
    steal = "n/a" if steal0 is None or steal1 is None else \
        f"{100 * (steal1 - steal0) / ((wall1 - wall0) * (os.cpu_count() or 1)):.1f} % of the CPU time"
    print(f"machine during the bench: host steal {steal}, load average {load0:.2f} before, "
          f"{os.getloadavg()[0]:.2f} after (1 min)")
    return 0
