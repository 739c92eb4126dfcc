"""The real-time section of a loop: no garbage collector, a short GIL switch interval, a pinned CPU and
SCHED_FIFO where the system permits them (and a report of what it refused); the pacing of a loop to the wall
clock and its timing figures (lateness, deadline misses), the same for `run` and the two nodes.

The cyclic garbage collector pauses for milliseconds over the imported libraries' objects: it is frozen and
disabled (the loop's own garbage is freed by reference counting). Another thread holding the GIL when the loop
wakes (a progress bar's monitor, a library's) would keep it for the interpreter's switch interval (5 ms by
default): the interval is cut to 50 us.
"""
from __future__ import annotations

import contextlib
import gc
import os
import struct
import sys
import time
from typing import Any, Iterator, Sequence

SWITCH_INTERVAL_S = 5e-5
LATE_S = 0.5e-3  # a tick later than this is a deadline miss (metrics.json: deadline_misses, late_fraction_0p5ms)


def wait_until(deadline: float, spin_s: float) -> bool:
    """Sleep until ``spin_s`` before ``deadline`` (a ``time.perf_counter()`` time), then spin: time.sleep alone
    wakes up to milliseconds late. Returns False (nothing came first; a loop that also listens to a bus waits
    with bus.canbus.recv_until instead)."""
    remaining = deadline - time.perf_counter()
    if remaining > spin_s:
        time.sleep(remaining - spin_s)
    while time.perf_counter() < deadline:
        pass
    return False


def percentiles(name: str, values: Sequence[float]) -> dict[str, float | None]:
    """``{name}_p50_s``, ``{name}_p99_s`` and ``{name}_max_s`` of ``values`` (s); null (None) when empty."""
    import numpy as np  # here: `run --help` imports this module (hil.cli.run) and must not pay for numpy
    v = np.asarray(values, dtype=float)
    if not v.size:
        return {f"{name}_p50_s": None, f"{name}_p99_s": None, f"{name}_max_s": None}
    return {f"{name}_p50_s": float(np.percentile(v, 50)), f"{name}_p99_s": float(np.percentile(v, 99)),
            f"{name}_max_s": float(v.max())}


def lateness_metrics(lateness: Sequence[float]) -> dict[str, Any]:
    """The metrics.json keys of a paced loop's lateness (wall clock minus schedule time at each tick, s):
    ``deadline_misses`` (ticks later than LATE_S), ``late_fraction_0p5ms`` (their share) and the lateness
    percentiles. Every key is written: with no tick, 0 misses and null for the others."""
    import numpy as np  # as in percentiles

    late = np.asarray(lateness, dtype=float)
    return {
        "deadline_misses": int(np.sum(late > LATE_S)),
        "late_fraction_0p5ms": float(np.mean(late > LATE_S)) if late.size else None,
        **percentiles("lateness", late),
    }


@contextlib.contextmanager
def collector_paused() -> Iterator[None]:
    """No cyclic garbage collection in the body: a full collection over the imported libraries' objects takes
    milliseconds (a deadline miss in real time); the loop's own garbage is freed by reference counting. The
    objects alive are frozen (no gc.collect() first: a full collection takes a fraction of a second, stalling
    other threads). Restored on exit."""
    was_enabled = gc.isenabled()
    gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        gc.unfreeze()
        if was_enabled:
            gc.enable()


def pick_cpu(setting: int, side: str = "run") -> int | None:
    """The CPU to pin to: ``setting`` if >= 0, else the last allowed one (the controller node the one before,
    so that two nodes on one machine do not share a core); None where affinity is not supported."""
    if not hasattr(os, "sched_getaffinity"):
        return None
    allowed = sorted(os.sched_getaffinity(0))
    if setting >= 0:
        return setting
    if side == "controller" and len(allowed) > 1:
        return allowed[-2]
    return allowed[-1]


def writer_cpus(loop_cpu: int | None) -> set[int] | None:
    """The CPUs of a writer process beside a loop on ``loop_cpu`` (hil.realtime.writer): the others (None,
    anywhere, on a single-CPU machine or where affinity is not supported)."""
    if not hasattr(os, "sched_getaffinity"):
        return None
    others = set(os.sched_getaffinity(0)) - {loop_cpu}
    return others or None


def cpu_steal_s(cpu: int | None, path: str = "/proc/stat") -> float | None:
    """Time a hypervisor has run something else while ``cpu`` (None: all CPUs together) wanted to run, since
    boot, s: the steal column of /proc/stat; None where it is not known. A real-time loop on a virtual machine
    is late whenever the host takes its CPU away, whatever the loop does."""
    name = "cpu" if cpu is None else f"cpu{cpu}"
    try:
        with open(path) as f:
            for line in f:
                fields = line.split()
                if fields and fields[0] == name and len(fields) > 8:
                    return int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError):
        return None
    return None


#: The kernel's PM QoS interface for the CPUs' wake-up latency: a request holds while the file stays open.
CPU_LATENCY_QOS = "/dev/cpu_dma_latency"


@contextlib.contextmanager
def idle_latency(us: int, path: str = CPU_LATENCY_QOS) -> Iterator[dict[str, Any]]:
    """Ask the kernel to keep the CPUs' wake-up latency at most ``us`` microseconds for the body (-1: not
    asked); yields the report. 0 keeps idle CPUs polling instead of halting: a sleeping loop then wakes without
    the CPU's (on a VM, the hypervisor's) wake-up from a halt, as cyclictest does by default."""
    report: dict[str, Any] = {}
    fd = None
    if us >= 0:
        try:
            fd = os.open(path, os.O_WRONLY)
            os.write(fd, struct.pack("=i", us))
            report["idle_latency_us"] = us
        except OSError as exc:
            report["idle_latency_refused"] = f"CPU wake-up latency {us} us refused: {path}: {exc.strerror or exc}"
    try:
        yield report
    finally:
        if fd is not None:
            os.close(fd)  # the request ends with the file


@contextlib.contextmanager
def realtime_section(cpu: int | None, priority: int, idle_latency_us: int = -1) -> Iterator[dict[str, Any]]:
    """Run the body as a real-time loop; yields the report (``cpu``, ``scheduler``, ``idle_latency_us``,
    refusals) for metrics.json.

    Everything is restored on exit. Affinity and the scheduling policy apply to the calling thread only
    (Linux); the CAN log's writer process (hil.realtime.writer) keeps normal scheduling on the other CPUs.
    """
    report: dict[str, Any] = {"gc": "frozen and disabled", "switch_interval_s": SWITCH_INTERVAL_S}
    with collector_paused(), _scheduled(cpu, priority, report):
        with idle_latency(idle_latency_us) as latency:
            report.update(latency)
            yield report


@contextlib.contextmanager
def _scheduled(cpu: int | None, priority: int, report: dict[str, Any]) -> Iterator[None]:
    """The switch interval, the affinity and the scheduling policy of :func:`realtime_section` (filling
    ``report``), and the steal time over the body."""
    old_switch = sys.getswitchinterval()
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    old_affinity = old_policy = None
    if cpu is not None and hasattr(os, "sched_setaffinity"):
        try:
            old_affinity = os.sched_getaffinity(0)
            os.sched_setaffinity(0, {cpu})
            report["cpu"] = cpu
        except OSError as exc:
            old_affinity = None
            report["cpu"] = None
            report["cpu_refused"] = f"pinning to CPU {cpu} refused: {exc.strerror or exc}"
    if priority > 0 and hasattr(os, "sched_setscheduler"):
        try:
            old_policy = (os.sched_getscheduler(0), os.sched_getparam(0))
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            report["scheduler"] = f"SCHED_FIFO {priority}"
        except OSError as exc:
            old_policy = None
            report["scheduler"] = "normal"
            report["scheduler_refused"] = f"SCHED_FIFO {priority} refused: {exc.strerror or exc}"
    else:
        report["scheduler"] = "normal"
    steal0 = cpu_steal_s(report.get("cpu"))
    try:
        yield
    finally:
        steal1 = cpu_steal_s(report.get("cpu"))
        if steal0 is not None and steal1 is not None:  # of the loop's CPU (all CPUs when not pinned)
            report["cpu_steal_s"] = round(steal1 - steal0, 6)
        if old_policy is not None:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, old_policy[0], old_policy[1])
        if old_affinity is not None:
            with contextlib.suppress(OSError):
                os.sched_setaffinity(0, old_affinity)
        sys.setswitchinterval(old_switch)


def refusals(report: dict[str, Any]) -> list[str]:
    """What the system refused, as lines for the summary."""
    writer = report.get("writer", {})
    return [report[k] for k in ("cpu_refused", "scheduler_refused", "idle_latency_refused") if k in report] + [
        writer[k] for k in ("cpus_refused", "pipe_refused") if k in writer]
