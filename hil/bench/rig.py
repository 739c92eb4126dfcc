"""`cartpole-hil bench rig`: the default scenario in lockstep against simulate_fmu, start-up, real-time pacing.

Targets (issue 5): the default 10 s lockstep run, recording everything, at most 8x the wall time of
fmpy.simulate_fmu on the same FMU over 10 s at 1 ms; start-up (command to first step) under 1.5 s; real time
at 1 kHz for 60 s with at most 0.1% of ticks more than 0.5 ms late and p99 lateness under 100 us.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import fmpy

from hil.rig.master import run_scenario
from hil.rig.scenario import load_scenario
from plant_fmu.build import build_fmu


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--repeat", type=int, default=3, help="repetitions of each timed run (best is kept)")
    p.add_argument("--realtime-s", type=float, default=60.0, help="length of the real-time run (0 = skip)")


def _best(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def run(args: argparse.Namespace) -> int:
    fmu = str(build_fmu())
    start = {"phi0": 0.3}
    sc = load_scenario(None, ["run.progress=false"])
    with tempfile.TemporaryDirectory() as tmp:
        run_scenario(sc, Path(tmp) / "warm")  # warm caches (design, FMU extraction, imports)
        cmd = [sys.executable, "-m", "hil.cli", "run", "--quiet", "--set", "run.duration_s=0.001",
               "--set", "record.rerun=false", "--overwrite", "--out", str(Path(tmp) / "startup")]
        jobs = {
            "sim": lambda: fmpy.simulate_fmu(fmu, fmi_type="CoSimulation", stop_time=10.0, output_interval=1e-3,
                                             start_values=start),
            "rec": lambda: run_scenario(sc, Path(tempfile.mkdtemp(dir=tmp))),  # a new folder each round
            "bare": lambda: run_scenario(sc, None, record=False),
            "start": lambda: subprocess.run(cmd, check=True, capture_output=True),
        }
        # interleaved rounds, best of each: a busy spell of the shared machine hits all of them alike
        best = {name: float("inf") for name in jobs}
        for _ in range(args.repeat):
            for name, job in jobs.items():
                best[name] = min(best[name], _best(job, 1))
    t_sim, t_rec, t_bare, t_start = best["sim"], best["rec"], best["bare"], best["start"]
    print(f"simulate_fmu, 10 s at 1 ms (CS):           {t_sim * 1e3:8.1f} ms")
    print(f"rig, default 10 s, lockstep, recording:     {t_rec * 1e3:8.1f} ms   "
          f"ratio {t_rec / t_sim:5.2f} x simulate_fmu (target <= 8)  {10.0 / t_rec:6.1f} x real time")
    print(f"rig, default 10 s, lockstep, no files:      {t_bare * 1e3:8.1f} ms   "
          f"ratio {t_bare / t_sim:5.2f} x simulate_fmu   {(t_bare / 1e4) * 1e6:6.1f} us per 1 ms period")
    print(f"start-up, command to end of a 1 ms run:     {t_start * 1e3:8.1f} ms   (target < 1500)")
    if args.realtime_s > 0:
        sc_rt = load_scenario(None, ["run.mode=realtime", f"run.duration_s={args.realtime_s}",
                                     "run.progress=false", "record.rerun=false"])
        res = run_scenario(sc_rt, None, record=False)
        m = res.metrics
        keys = ("controller_ticks", "deadline_misses", "late_fraction_0p5ms", "lateness_p50_s", "lateness_p99_s",
                "lateness_max_s", "real_time_factor", "stabilized")
        print(f"real time, {args.realtime_s:g} s at 1 kHz:")
        print(json.dumps({k: m.get(k) for k in keys}, indent=2))
        print(f"  late > 0.5 ms: {100 * m['late_fraction_0p5ms']:.3f} % of ticks (target <= 0.1 %), "
              f"p99 {m['lateness_p99_s'] * 1e6:.1f} us (target < 100)")
    return 0
