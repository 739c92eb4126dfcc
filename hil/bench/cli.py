"""`cartpole-hil bench NAME`: each benchmark is a module ``bench.<name>`` with ``add_arguments`` and ``run``.

Figures are printed as absolute times and as ratios measured in the same run (the machines are shared and
noisy, so only the ratios compare across runs).

Only the named benchmark's module is imported, when its arguments are parsed: the modules import the rig, FMPy,
Dask and cvxpy's design at their top, seconds that `bench --help` and a usage error need not wait for.
"""
from __future__ import annotations

import argparse
import importlib

BENCHMARKS = {
    "fmu": "one 1 ms co-simulation step: wrapper vs FMPy high-level calls vs simulate_fmu",
    "controller": "microseconds per firmware tick for each law and observer, and the design's wall time",
    "bus": "codec per frame pair, channel overhead per frame, python-can virtual bus send/receive",
    "rig": "the default scenario in lockstep against simulate_fmu, start-up time, real-time lateness",
    "realtime": "real time at 1 kHz in A/B rounds of settings (--vs), optionally beside a CPU hog (--hog): late "
                "ticks, lateness, busy fraction, steal, throttling, load",
    "pil": "a 10 s lockstep processor-in-the-loop run (QEMU) against its host twin: wall time, round trip, instructions",
    "soak": "a 10-minute real-time run with full recording: resident memory of the run and its writer, minute by "
            "minute",
    "startup": "whole processes, alternating: a default 10 s run against simulate_fmu, run --help and bench "
               "--help (medians)",
    "sweep": "a sweep run against simulate_fmu, runs/s on 1 and 2 Dask workers, the sweep machinery's overhead",
}


class _OnDemand(argparse._SubParsersAction):
    """The benchmarks' sub-parsers, each given its module's arguments only once it is selected (argparse calls
    this with the benchmark's name and the rest of the command line, after checking the name is one of them)."""

    def __call__(self, parser, namespace, values, option_string=None):  # type: ignore[no-untyped-def]
        name = values[0]
        sub = self._name_parser_map[name]
        if not getattr(sub, "_bench_arguments", False):
            importlib.import_module(f"hil.bench.{name}").add_arguments(sub)
            sub._bench_arguments = True  # type: ignore[attr-defined]
        super().__call__(parser, namespace, values, option_string)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="bench_name", metavar="NAME", required=True, action=_OnDemand)
    for name, help_text in BENCHMARKS.items():
        sub.add_parser(name, help=help_text, description=help_text)


def run(args: argparse.Namespace) -> int:
    return int(importlib.import_module(f"hil.bench.{args.bench_name}").run(args) or 0)
