"""`cartpole-hil bench soak`: a long real-time run (10 minutes by default) with full recording, its resident
memory sampled from outside every 5 s: the run's process and its writer process, from minute 1 to the end.

Nothing of a real-time run is held in memory (the writer process streams every series to its files), so the
run's resident memory stays flat; the target is a growth of at most 5 MB from minute 1 to minute 10. Prints
the samples once a minute, the growth of each process, the run's late share and p99 lateness, its steal and
busy fraction (metrics.json realtime_health) and the load average before and after.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from hil.errors import ConfigError

SAMPLE_S = 5.0
TARGET_MB = 5.0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=float, default=600.0, help="seconds of the real-time run (default 600)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a scenario key of the run")


def rss_mb(pid: int) -> float | None:
    """Resident memory of process ``pid`` (VmRSS of /proc/PID/status), MB; None when it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except (OSError, ValueError):
        return None
    return None


def children(pid: int) -> list[int]:
    out: list[int] = []
    try:
        for task in Path(f"/proc/{pid}/task").iterdir():
            out += [int(c) for c in (task / "children").read_text().split()]
    except OSError:
        pass
    return out


def run(args: argparse.Namespace) -> int:
    if not args.duration >= 120:
        raise ConfigError(f"--duration must be >= 120 s (minute 1 to the end), got {args.duration!r}")
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "soak"
        cmd = [sys.executable, "-m", "hil.cli.main", "run", "--quiet", "--out", str(out), "--set", "run.mode=realtime",
               "--set", f"run.duration_s={args.duration}", "--set", "run.progress=false"]
        for o in args.overrides:
            cmd += ["--set", o]
        start = time.time()
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        samples: list[tuple[float, float | None, float | None]] = []
        writer = None
        while proc.poll() is None:
            time.sleep(SAMPLE_S)
            if writer is None:
                kids = children(proc.pid)
                writer = kids[0] if kids else None
            samples.append((time.time() - start, rss_mb(proc.pid), rss_mb(writer) if writer else None))
        err = proc.stderr.read().decode() if proc.stderr else ""
        if proc.returncode != 0 or not (out / "metrics.json").exists():
            print(f"the run failed (exit code {proc.returncode}): {err.strip()}")
            return 1
        m = json.loads((out / "metrics.json").read_text())
    load1 = os.getloadavg()
    setup = m["setup_time_s"]
    loop = [(t - setup, a, b) for t, a, b in samples if a is not None and 0 <= t - setup <= args.duration]
    print(f"real time soak, default scenario{' with ' + ', '.join(args.overrides) if args.overrides else ''}, "
          f"{args.duration:g} s, full recording; resident memory every {SAMPLE_S:g} s (MB)")
    print(f"{'minute':>6} {'run':>8} {'writer':>8}")
    for minute in range(int(args.duration // 60) + 1):
        near = min(loop, key=lambda s: abs(s[0] - 60 * minute))
        print(f"{minute:6d} {near[1]:8.1f} {'-' if near[2] is None else f'{near[2]:.1f}':>8}")
    first = min(loop, key=lambda s: abs(s[0] - 60))
    last = loop[-1]
    grow_run = last[1] - first[1]
    grow_writer = (last[2] - first[2]) if last[2] is not None and first[2] is not None else None
    h = m.get("realtime_health") or {}
    print(f"growth from minute 1 ({first[0]:.0f} s) to {last[0]:.0f} s: run {grow_run:+.1f} MB, writer "
          f"{'n/a' if grow_writer is None else f'{grow_writer:+.1f} MB'} (target: at most {TARGET_MB:g} MB)")
    print(f"lateness: {100 * m['late_fraction_0p5ms']:.3f} % of {m['controller_ticks']} ticks over 0.5 ms, "
          f"p99 {m['lateness_p99_s'] * 1e6:.1f} us, max {m['lateness_max_s'] * 1e3:.2f} ms; busy "
          f"{100 * (h.get('busy_fraction') or 0):.0f} %, steal {1e3 * (h.get('steal_s') or 0):.0f} ms, "
          f"log frames lost {m['log_overflows']}")
    print(f"load average before {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}, after {load1[0]:.2f} {load1[1]:.2f} "
          f"{load1[2]:.2f}")
    ok = grow_run <= TARGET_MB and (grow_writer is None or grow_writer <= TARGET_MB)
    print(f"target (growth <= {TARGET_MB:g} MB from minute 1): {'met' if ok else 'not met'}")
    return 0
