"""`cartpole-hil bench realtime`: the default scenario paced to the wall clock at 1 kHz, in A/B rounds of settings.

Each round runs every variant once: ``defaults`` (the scenario with the ``--set`` keys), then each ``--vs``
(a comma-separated list of keys set on top, e.g. ``--vs run.idle_latency_us=-1,run.spin_s=0``), and with
``--recording-off`` the defaults without rerun, trace and CAN log; the order alternates from round to round.
``--hog`` loads the CPUs the loop does not use with a busy process for the whole bench, as a noisy neighbour
would. Prints per run: the ticks more than 0.5 ms late (count and share), lateness p50/p99/max, the loop's busy
fraction, the steal time of the loop's CPU (on a virtual machine, the time the host ran something else on it),
the real-time and cgroup throttling seen (metrics.json ``realtime_health``; ``-`` where the kernel does not show
it), the stall clusters, the likely cause of a late run and the load average before and after; then the median
late share and p99 of each variant over the rounds.

Target (idle 2-core machine, full recording, default settings): at most 0.1 % of ticks more than 0.5 ms late
and p99 lateness below 100 us; with the hog on the other core, at most 0.5 %.
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from hil.errors import ConfigError
from hil.realtime import rt
from hil.realtime.rt import refusals
from hil.rig.master import run_scenario
from hil.rig.scenario import load_scenario

OFF = ["record.rerun=false", "record.trace=false", "bus.log_format=none"]
HOG = "import os, sys\nos.sched_setaffinity(0, {int(c) for c in sys.argv[1:]})\nwhile True:\n    pass\n"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=float, default=20.0, help="seconds of each real-time run (default 20)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a scenario key of every run (run.spin_s, run.cpu, run.rt_priority, ...)")
    p.add_argument("--vs", action="append", default=[], metavar="K=V[,K=V...]",
                   help="a variant against the defaults: these keys set on top (repeatable)")
    p.add_argument("--rounds", type=int, default=1, help="A/B rounds (each runs every variant once; default 1)")
    p.add_argument("--hog", action="store_true", help="keep the CPUs the loop does not use busy with another process")
    p.add_argument("--recording-off", action="store_true",
                   help="a variant with rerun, trace and CAN log off (the defaults without the writers)")


def variants(vs: list[str], recording_off: bool) -> list[tuple[str, list[str]]]:
    """(name, extra keys) of each variant, the defaults first."""
    out: list[tuple[str, list[str]]] = [("defaults", [])]
    for v in vs:
        keys = [k.strip() for k in v.split(",") if k.strip()]
        if not keys or any("=" not in k for k in keys):
            raise ConfigError(f"--vs must be K=V[,K=V...], got {v!r}")
        out.append((",".join(keys), keys))
    if recording_off:
        out.append(("recording off", OFF))
    return out


def run(args: argparse.Namespace) -> int:
    if not args.duration > 0:
        raise ConfigError(f"--duration must be > 0 s, got {args.duration!r}")
    if args.rounds < 1:
        raise ConfigError(f"--rounds must be >= 1, got {args.rounds!r}")
    base = ["run.mode=realtime", f"run.duration_s={args.duration}", "run.progress=false", *args.overrides]
    runs = variants(args.vs, args.recording_off)
    scenarios = {name: load_scenario(None, base + keys) for name, keys in runs}  # all refused before any runs
    cpu = rt.pick_cpu(scenarios["defaults"]["run.cpu"])
    hog_cpus = rt.writer_cpus(cpu)
    print(f"real time, default scenario, {args.duration:g} s at 1 kHz, {args.rounds} round(s); "
          f"CPUs {len(os.sched_getaffinity(0))}, loop on CPU {cpu}"
          + (f"; a CPU hog on CPU {sorted(hog_cpus)}" if args.hog and hog_cpus else
             "; no other CPU for a hog" if args.hog else ""))
    print(f"{'round':>5} {'variant':34} {'late':>6} {'share':>8} {'p50':>9} {'p99':>9} {'max':>9} {'busy':>6}"
          f" {'steal':>7} {'rt thr':>7} {'cg thr':>7} {'stalls':>6} {'load':>11}  cause / scheduling")
    hog = _start_hog(hog_cpus) if args.hog and hog_cpus else None
    results: dict[str, list[dict[str, Any]]] = {name: [] for name, _ in runs}
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for r in range(args.rounds):
                order = runs if r % 2 == 0 else runs[::-1]
                for name, keys in order:
                    record = keys is not OFF
                    load0 = os.getloadavg()[0]
                    out = Path(tmp) / f"{r}-{len(results[name])}-{abs(hash(name))}" if record else None
                    m = run_scenario(scenarios[name], out, record=record).metrics
                    load1 = os.getloadavg()[0]
                    results[name].append(m)
                    print(_line(r + 1, name, m, load0, load1), flush=True)
    finally:
        if hog is not None:
            hog.kill()
            hog.wait()
    print("median over the rounds:")
    for name, ms in results.items():
        print(f"  {name:34} late {100 * statistics.median(m['late_fraction_0p5ms'] for m in ms):.3f} %, "
              f"p99 {1e6 * statistics.median(m['lateness_p99_s'] for m in ms):.1f} us, "
              f"steal {1e3 * statistics.median(_health(m).get('steal_s') or 0.0 for m in ms):.0f} ms")
    share, p99 = (statistics.median(m[k] for m in results["defaults"]) for k in ("late_fraction_0p5ms",
                                                                                  "lateness_p99_s"))
    bound = 5e-3 if args.hog else 1e-3
    ok = share <= bound and p99 < 100e-6
    print(f"target for the defaults{' with the hog' if args.hog else ' (idle machine)'}: <= {100 * bound:.1f} % "
          f"late and p99 < 100 us: {'met' if ok else 'not met'} ({100 * share:.3f} %, p99 {p99 * 1e6:.1f} us)")
    return 0


def _start_hog(cpus: set[int]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", HOG, *map(str, sorted(cpus))], stdin=subprocess.DEVNULL)


def _health(m: dict[str, Any]) -> dict[str, Any]:
    return m.get("realtime_health") or {}


def _line(r: int, name: str, m: dict[str, Any], load0: float, load1: float) -> str:
    h, setup = _health(m), m["realtime_setup"]
    refused = "; ".join(refusals(setup))
    sched = (f"{setup.get('scheduler')}, CPU {setup.get('cpu')}"
             f"{', idle CPUs poll' if setup.get('idle_latency_us') == 0 else ''}"
             f"{' (' + refused + ')' if refused else ''}")
    busy = h.get("busy_fraction")
    return (f"{r:5d} {name[:34]:34} {m['deadline_misses']:6d} {100 * m['late_fraction_0p5ms']:7.3f}% "
            f"{_us(m['lateness_p50_s'])} {_us(m['lateness_p99_s'])} {_us(m['lateness_max_s'])} "
            f"{'-' if busy is None else f'{100 * busy:.0f}%':>6} {_ms(h.get('steal_s'))} "
            f"{_ms(h.get('rt_throttled_s'))} "
            f"{_ms(h.get('cgroup_throttled_s'))} {h.get('stall_clusters', 0):6d} {load0:5.2f}/{load1:5.2f}  "
            f"{h.get('likely_cause') or 'on time'}; {sched}")


def _ms(v: float | None) -> str:
    return f"{'-':>7}" if v is None else f"{v * 1e3:5.0f}ms"


def _us(v: float) -> str:
    return f"{v * 1e6:7.1f}us" if v < 1e-2 else f"{v * 1e3:7.2f}ms"
