"""`cartpole-hil bench startup`: start-up as a user meets it, whole processes timed from outside, alternating.

Four commands, each a fresh interpreter, run in turn ``--rounds`` times (so that a slower moment of a shared
machine falls on all of them alike), medians reported, and the ratios taken in the same run (the run's against
``simulate_fmu``'s median, the target's figure; beside it the median of each round's own ratio):

- ``run``: ``cartpole-hil run --quiet`` of the default scenario (10 s simulated, every output file written);
- ``simulate_fmu``: a process that imports FMPy and runs ``fmpy.simulate_fmu`` on the same FMU for 10 s at
  1 ms (Co-Simulation), the floor a Python co-simulation of this plant starts from, in the environment the bench
  was given (without what the program sets for its own processes, hil.cli.main.BLAS_THREADS);
- ``run --help``: the parser of the main command alone;
- ``bench --help``: the benchmarks' list, which imports none of them.

Targets: ``run`` within 3x of ``simulate_fmu``; ``run --help`` and ``bench --help`` under 0.4 s. How the start-up is kept short is in
docs/ARCHITECTURE.md, "Start-up".
"""
from __future__ import annotations

import argparse
import importlib.util
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from hil.cli import main
from hil.errors import ConfigError
from plant_fmu.build import build_fmu

RUN_RATIO_TARGET = 3.0
HELP_TARGET_S = 0.4


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rounds", type=int, default=5, help="alternating rounds; medians are reported (5)")


def run_module_file() -> str:
    """The source of the `run` command's module, whose compiled cache tells whether modules are cached."""
    return str(Path(__file__).resolve().parents[1] / "cli" / "run.py")


def _timed(cmd: list[str], env: dict[str, str] | None = None) -> float:
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    elapsed = time.perf_counter() - t0
    if proc.returncode != 0:
        raise ConfigError(f"bench startup: {' '.join(cmd[:4])} ... exited with {proc.returncode}: "
                          f"{(proc.stderr or proc.stdout).strip().splitlines()[-1:]}")
    return elapsed


def commands(fmu: Path, out: Path) -> dict[str, list[str]]:
    """The four commands (the same interpreter as this one)."""
    py = sys.executable
    sim = ("import fmpy, sys; fmpy.simulate_fmu(sys.argv[1], fmi_type='CoSimulation', stop_time=10.0, "
           "output_interval=1e-3)")
    return {"run": [py, "-m", "hil.cli", "run", "--quiet", "--overwrite", "--out", str(out)],
            "simulate_fmu": [py, "-c", sim, str(fmu)],
            "run --help": [py, "-m", "hil.cli", "run", "--help"],
            "bench --help": [py, "-m", "hil.cli", "bench", "--help"]}


def run(args: argparse.Namespace) -> int:
    if args.rounds < 1:
        raise ConfigError(f"--rounds must be at least 1, got {args.rounds}")
    fmu = build_fmu()
    with tempfile.TemporaryDirectory(prefix="cartpole-bench-startup-") as tmp:
        cmds = commands(fmu, Path(tmp) / "run")
        # the FMPy process in the environment this command was given, without what the program sets for its own
        # processes (hil.cli.main.BLAS_THREADS)
        envs = {name: None for name in cmds}
        envs["simulate_fmu"] = {k: v for k, v in os.environ.items() if k not in main.set_by_program}
        for name, cmd in cmds.items():  # warm: the FMU, the gains and the C firmware cached, the files in the page cache
            _timed(cmd, envs[name])
        times: dict[str, list[float]] = {name: [] for name in cmds}
        for _ in range(args.rounds):
            for name, cmd in cmds.items():
                times[name].append(_timed(cmd, envs[name]))
    med = {name: statistics.median(v) for name, v in times.items()}
    for name, v in times.items():
        print(f"{name:13s} median {med[name] * 1e3:7.0f} ms   (min {min(v) * 1e3:.0f}, max {max(v) * 1e3:.0f}, "
              f"{len(v)} rounds)")
    if not os.path.exists(importlib.util.cache_from_source(run_module_file())):
        print("note: the project's modules have no compiled cache (PYTHONDONTWRITEBYTECODE was set), so every "
              "process above compiled them again (about 0.13 s of each run here); unset it and run once to "
              "measure what an installed rig does")
    ratio = med["run"] / med["simulate_fmu"]
    paired = statistics.median(r / s for r, s in zip(times["run"], times["simulate_fmu"]))
    print(f"run / simulate_fmu: {ratio:.2f} x (target <= {RUN_RATIO_TARGET:g}; the median of each round's own "
          f"ratio: {paired:.2f} x)   "
          f"run --help: {med['run --help'] * 1e3:.0f} ms, bench --help: {med['bench --help'] * 1e3:.0f} ms "
          f"(target < {HELP_TARGET_S * 1e3:.0f} each)")
    return 0
