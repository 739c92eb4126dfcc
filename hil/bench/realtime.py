"""`cartpole-hil bench realtime`: the default scenario paced to the wall clock at 1 kHz, with full recording
(rerun, trace, BLF CAN log written off the loop) and with recording off.

Prints, for each, the ticks more than 0.5 ms late (count and share), lateness p50/p99/max, the CAN log frames a
full pipe could not take, the steal time of the loop's CPU (on a virtual machine: the time the host ran
something else on it, when no guest program can be on time), the scheduling the system granted, and the load
average beside them (the figures only mean something on an otherwise idle machine and host). Target (issue 9), idle 2-core machine, full
recording: at most 0.1% of ticks more than 0.5 ms late and p99 lateness below 100 us.
"""
from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

from hil.errors import ConfigError
from hil.realtime.rt import refusals
from hil.rig.master import run_scenario
from hil.rig.scenario import load_scenario


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=float, default=60.0, help="seconds of each real-time run (default 60)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a scenario key of both runs (run.spin_s, run.cpu, run.rt_priority, ...)")


def run(args: argparse.Namespace) -> int:
    if not args.duration > 0:
        raise ConfigError(f"--duration must be > 0 s, got {args.duration!r}")
    base = ["run.mode=realtime", f"run.duration_s={args.duration}", "run.progress=false", *args.overrides]
    print(f"real time, default scenario, {args.duration:g} s at 1 kHz; CPUs {len(os.sched_getaffinity(0))}")
    print(f"{'':22} {'ticks':>7} {'> 0.5 ms':>9} {'share':>8} {'p50':>9} {'p99':>9} {'max':>9} {'log lost':>8}"
          f" {'steal':>8}  load average before / after (1 min)  scheduling")
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, record in (("full recording", True), ("recording off", False)):
            sc = load_scenario(None, base if record else base + ["record.rerun=false", "record.trace=false",
                                                                  "bus.log_format=none"])
            load0 = os.getloadavg()[0]
            m = run_scenario(sc, Path(tmp) / name.replace(" ", "-") if record else None, record=record).metrics
            load1 = os.getloadavg()[0]
            results[name] = m
            setup = m["realtime_setup"]
            refused = "; ".join(refusals(setup))
            print(f"{name:22} {m['controller_ticks']:7d} {m['deadline_misses']:9d} "
                  f"{100 * m['late_fraction_0p5ms']:7.3f}% {_us(m['lateness_p50_s'])} {_us(m['lateness_p99_s'])} "
                  f"{_us(m['lateness_max_s'])} {m['log_overflows']:8d} {_steal(setup)}  {load0:6.2f} / {load1:6.2f}"
                  f"                      {setup.get('scheduler')}, CPU {setup.get('cpu')}"
                  f"{', idle CPUs poll' if setup.get('idle_latency_us') == 0 else ''}"
                  f"{' (' + refused + ')' if refused else ''}")
    full = results["full recording"]
    ok = full["late_fraction_0p5ms"] <= 1e-3 and full["lateness_p99_s"] < 100e-6
    print(f"target with full recording (idle machine): <= 0.1 % late and p99 < 100 us: "
          f"{'met' if ok else 'not met'} ({100 * full['late_fraction_0p5ms']:.3f} %, "
          f"p99 {full['lateness_p99_s'] * 1e6:.1f} us)")
    return 0


def _steal(setup: dict) -> str:
    """The loop CPU's steal time (what the hypervisor took), ms."""
    steal = setup.get("cpu_steal_s")
    return f"{'n/a':>8}" if steal is None else f"{steal * 1e3:6.0f}ms"


def _us(v: float) -> str:
    return f"{v * 1e6:7.1f}us"
