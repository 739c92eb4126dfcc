"""Why a real-time run was late, from figures rather than guesses, and a pacing that never invites the kernel's
real-time throttling.

A loop on a shared host is late for one of four reasons, each with its own counter:

- **host steal**: the hypervisor ran something else on the loop's virtual CPU (the steal column of /proc/stat,
  per CPU, counted in clock ticks of 10 ms: short stalls can escape it);
- **cgroup CPU quota**: the process's cgroup used up its quota for the accounting period (``cpu.stat`` of the
  process's own cgroup: v2 ``nr_throttled`` / ``throttled_usec``, v1 ``nr_throttled`` / ``throttled_time``);
- **real-time throttling**: SCHED_FIFO tasks of a CPU ran ``sched_rt_runtime_us`` of a ``sched_rt_period_us``
  period and are stopped for the rest of it (950 ms of 1 s by default). The kernel keeps no count of it; a
  SCHED_FIFO loop alone at its priority on its pinned CPU waits on the run queue only then (and for a few
  microseconds at each wake-up), so the thread's run-queue wait (``/proc/self/task/TID/schedstat``, its second
  field), read every :data:`SLOT_S` by the pacer, counts as throttling in the slots where it exceeds
  :data:`THROTTLE_WAIT_S` while the loop's busy fraction over the last period was within :data:`NEAR_LIMIT` of
  the limit (a wait far from it is the host's: a woken thread whose virtual CPU is stolen waits too);
- **the loop's own work**: its busy fraction (the share of wall time it was not asleep) near 1.

Every reader is a pure function of the file's text, beside a function that reads the kernel's file (None when it
is missing or unreadable), so tests feed them synthetic files. :func:`stall_clusters` groups the late ticks,
:func:`likely_cause` names the cause of a late run from the figures, and :class:`Pacer` waits for a loop: it
sleeps until ``spin_s`` before each deadline, spins from there, measures the time it sleeps (the busy
fraction), and backs off its spin in any slot where the loop's busy time nears the real-time throttling limit.
"""
from __future__ import annotations

import math
import os
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable, Sequence

LATE_S = 0.5e-3  # a tick later than this is a deadline miss (metrics.json: deadline_misses)
SLOT_S = 0.05  # the pacer's accounting slot: the busy time is bounded per slot
THROTTLE_WAIT_S = 2e-3  # a slot's run-queue wait beyond this is throttling, not wake-ups (a few us each)
NEAR_LIMIT = 0.03  # ... when the loop's busy fraction over the last period was within this of the limit
LATE_SHARE = 1e-3  # a run with more of its ticks late than this is a late run, whose cause is named
EXPLAINS = 0.25  # a counter explains a late run when it shows at least this share of the time the stalls lost

CAUSES = ("host steal", "cgroup CPU quota", "real-time throttling", "the loop's own work")


# --- the readers: the text of a file to a figure (None where the file does not show it) ---------------------------

def _read(path: str) -> str | None:
    try:
        with open(path) as f:
            return f.read()
    except (OSError, UnicodeDecodeError):
        return None


def steal_from_proc_stat(text: str, cpu: int | None, hz: float) -> float | None:
    """The steal time of ``cpu`` (None: all CPUs) in /proc/stat's ``text`` (8th value, clock ticks of 1/``hz``
    s), s; None when the line or the column is missing."""
    name = "cpu" if cpu is None else f"cpu{cpu}"
    for line in text.splitlines():
        fields = line.split()
        if fields and fields[0] == name:
            try:
                return int(fields[8]) / hz if len(fields) > 8 else None
            except ValueError:
                return None
    return None


def read_steal_s(cpu: int | None, path: str = "/proc/stat") -> float | None:
    """The steal time of ``cpu`` since boot, s (None where the kernel does not show it)."""
    text = _read(path)
    return None if text is None else steal_from_proc_stat(text, cpu, os.sysconf("SC_CLK_TCK"))


def rt_limit_from(runtime_text: str | None, period_text: str | None) -> float | None:
    """The share of each period SCHED_FIFO tasks may run (``sched_rt_runtime_us`` over ``sched_rt_period_us``);
    None without a limit (runtime -1) or when either is missing or unreadable."""
    try:
        runtime, period = int(str(runtime_text).strip()), int(str(period_text).strip())
    except ValueError:
        return None
    if runtime < 0 or period <= 0:
        return None
    return min(1.0, runtime / period)


def read_rt_limit(proc: str = "/proc") -> tuple[float | None, float | None]:
    """(share, period in s) of the kernel's real-time throttling (/proc/sys/kernel/sched_rt_*); None, None
    without a limit or where the files are missing."""
    runtime = _read(f"{proc}/sys/kernel/sched_rt_runtime_us")
    period = _read(f"{proc}/sys/kernel/sched_rt_period_us")
    share = rt_limit_from(runtime, period)
    return (share, int(str(period).strip()) * 1e-6) if share is not None else (None, None)


def runqueue_wait_from_schedstat(text: str) -> float | None:
    """The time a task waited on a run queue (runnable, not running), s: the second value of its schedstat."""
    fields = text.split()
    try:
        return int(fields[1]) * 1e-9 if len(fields) >= 2 else None
    except ValueError:
        return None


def schedstat_path(tid: int | None = None, proc: str = "/proc") -> str:
    """The schedstat file of thread ``tid`` (None: the calling thread)."""
    return f"{proc}/self/task/{threading.get_native_id() if tid is None else tid}/schedstat"


def cgroup_cpu_stat_path(cgroup_text: str, mountinfo_text: str) -> str | None:
    """The ``cpu.stat`` file of the process's own cgroup: /proc/self/cgroup's line of the ``cpu`` controller
    (cgroup v1) or its ``0::`` line (v2), found below the mount point that /proc/self/mountinfo gives for it;
    None when neither is mounted."""
    v1 = v2 = None
    for line in cgroup_text.splitlines():
        parts = line.split(":", 2)
        if len(parts) != 3:
            continue
        if parts[0] == "0" and parts[1] == "":
            v2 = parts[2]
        elif "cpu" in parts[1].split(","):
            v1 = parts[2]
    mounts_v1, mount_v2 = [], None
    for line in mountinfo_text.splitlines():
        left, sep, right = line.partition(" - ")
        if not sep:
            continue
        fields, tail = left.split(), right.split()
        if len(fields) < 5 or len(tail) < 3:
            continue
        root, point = fields[3], fields[4]
        if tail[0] == "cgroup" and "cpu" in tail[2].split(","):
            mounts_v1.append((root, point))
        elif tail[0] == "cgroup2":
            mount_v2 = (root, point)
    for path, mount in ([(v1, m) for m in mounts_v1] + [(v2, mount_v2)]):
        if path is None or mount is None:
            continue
        root, point = mount
        rel = path[len(root):] if root != "/" and path.startswith(root) else path
        return point.rstrip("/") + "/" + rel.strip("/") + ("/" if rel.strip("/") else "") + "cpu.stat"
    return None


def throttled_from_cpu_stat(text: str) -> tuple[int, float] | None:
    """(nr_throttled, throttled time in s) of a cgroup's ``cpu.stat`` (v2 ``throttled_usec``, v1
    ``throttled_time`` in ns); None when it shows neither (a v2 cgroup without the cpu controller)."""
    values: dict[str, int] = {}
    for line in text.splitlines():
        parts = line.split()
        if len(parts) == 2:
            try:
                values[parts[0]] = int(parts[1])
            except ValueError:
                continue
    if "nr_throttled" not in values:
        return None
    if "throttled_usec" in values:
        return values["nr_throttled"], values["throttled_usec"] * 1e-6
    if "throttled_time" in values:
        return values["nr_throttled"], values["throttled_time"] * 1e-9
    return None


def read_cgroup_throttled(proc: str = "/proc", root: str = "") -> tuple[int, float] | None:
    """(nr_throttled, throttled s) of the process's own cgroup since it was made; None where not shown.
    ``root`` prefixes the mount points (tests)."""
    cgroup, mountinfo = _read(f"{proc}/self/cgroup"), _read(f"{proc}/self/mountinfo")
    if cgroup is None or mountinfo is None:
        return None
    path = cgroup_cpu_stat_path(cgroup, mountinfo)
    text = None if path is None else _read(root + path)
    return None if text is None else throttled_from_cpu_stat(text)


# --- the counters over a run ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Counters:
    """The kernel's counters at one instant (None: not shown here)."""

    steal_s: float | None
    cgroup_throttled: tuple[int, float] | None

    @classmethod
    def read(cls, cpu: int | None, proc: str = "/proc", root: str = "") -> "Counters":
        return cls(read_steal_s(cpu, f"{proc}/stat"), read_cgroup_throttled(proc, root))


def counter_deltas(before: Counters, after: Counters) -> dict[str, Any]:
    """steal_s, cgroup_throttled_s and cgroup_nr_throttled over the interval (None where not shown)."""
    steal = None if before.steal_s is None or after.steal_s is None else max(0.0, after.steal_s - before.steal_s)
    a, b = before.cgroup_throttled, after.cgroup_throttled
    return {"steal_s": None if steal is None else round(steal, 6),
            "cgroup_throttled_s": None if a is None or b is None else round(max(0.0, b[1] - a[1]), 6),
            "cgroup_nr_throttled": None if a is None or b is None else max(0, b[0] - a[0])}


# --- the stalls ----------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Stall:
    """A run of consecutive ticks later than LATE_S: its first tick (index), how many, the worst lateness (at
    least how long the loop was away), s."""

    first: int
    ticks: int
    worst_s: float


def stall_clusters(lateness: Sequence[float], late_s: float = LATE_S) -> list[Stall]:
    """The runs of consecutive ticks later than ``late_s`` in a lateness series (s per tick), in order."""
    out: list[Stall] = []
    start, worst = -1, 0.0
    for i, v in enumerate(lateness):
        if v > late_s:
            if start < 0:
                start, worst = i, v
            elif v > worst:
                worst = v
        elif start >= 0:
            out.append(Stall(start, i - start, worst))
            start = -1
    if start >= 0:
        out.append(Stall(start, len(lateness) - start, worst))
    return out


def likely_cause(*, late_fraction: float | None, lost_s: float, busy_fraction: float | None,
                 steal_s: float | None, rt_throttled_s: float | None, cgroup_throttled_s: float | None) -> str | None:
    """The likely cause of a late run (more than LATE_SHARE of its ticks late), one of :data:`CAUSES`, from the
    figures; None for a run on time; "not shown by the counters" when none explains at least EXPLAINS of the time
    the stalls lost (``lost_s``, the sum of each stall's worst lateness) and the loop was not busy.

    The counter that shows the most time wins; a loop busy more than 90% of the time is its own cause when no
    counter explains its stalls.
    """
    if late_fraction is None or late_fraction <= LATE_SHARE:
        return None
    shown = {"host steal": steal_s, "cgroup CPU quota": cgroup_throttled_s, "real-time throttling": rt_throttled_s}
    cause, most = max(((k, v) for k, v in shown.items() if v is not None), key=lambda kv: kv[1],
                      default=(None, 0.0))
    if cause is not None and most > 0 and most >= EXPLAINS * lost_s:
        return cause
    if busy_fraction is not None and busy_fraction > 0.9:
        return "the loop's own work"
    return "not shown by the counters"


def health_metrics(lateness: Sequence[float], deltas: dict[str, Any], pacer: "Pacer | None") -> dict[str, Any]:
    """metrics.json ``realtime_health`` of a loop: busy fraction (and the busiest second's), the stall clusters
    (number, the longest in ticks, ``longest_stall_s`` its worst lateness), the counters over the run, the spin
    back-offs and the likely cause of a late run."""
    stalls = stall_clusters(lateness)
    n = len(lateness)
    late = sum(s.ticks for s in stalls)
    busy = pacer.busy_fraction() if pacer is not None else None
    rt_throttled = pacer.throttled_s() if pacer is not None else None
    m = {
        "busy_fraction": None if busy is None else round(busy, 4),
        "busy_fraction_max_1s": None if pacer is None else round(pacer.busiest, 4),
        "stall_clusters": len(stalls),
        "stall_cluster_ticks_max": max((s.ticks for s in stalls), default=0),
        "longest_stall_s": max((s.worst_s for s in stalls), default=0.0),
        "stalled_s": round(sum(s.worst_s for s in stalls), 6),
        "steal_s": deltas.get("steal_s"),
        "rt_throttled_s": rt_throttled,
        "rt_limit": None if pacer is None else pacer.limit,
        "runqueue_wait_s": None if pacer is None else pacer.runqueue_wait_s(),
        "cgroup_throttled_s": deltas.get("cgroup_throttled_s"),
        "cgroup_nr_throttled": deltas.get("cgroup_nr_throttled"),
        "spin_backoffs": 0 if pacer is None else pacer.backoffs,
    }
    m["likely_cause"] = likely_cause(late_fraction=late / n if n else None, lost_s=m["stalled_s"],
                                     busy_fraction=busy, steal_s=m["steal_s"], rt_throttled_s=rt_throttled,
                                     cgroup_throttled_s=m["cgroup_throttled_s"])
    return m


# --- the pacing ----------------------------------------------------------------------------------------------------

class Pacer:
    """Waits for a real-time loop: sleep (or block in a bus driver) until ``spin_s`` before each deadline, then
    spin, with the time asleep measured.

    With ``limit`` (the share of each period the kernel lets SCHED_FIFO tasks run, :func:`read_rt_limit`), the
    spin is cut for the rest of any slot of :data:`SLOT_S` in which the loop's busy time (not asleep) would reach
    ``limit * period / (period + SLOT_S) - 0.01`` of the slot: slots are at least SLOT_S long, so any period
    overlaps at most period / SLOT_S + 1 of them and the loop's spinning never takes its CPU past the limit
    (awake time bounds run time). Work that alone exceeds it cannot be cut: the loop then sleeps to every
    deadline and is late by its work.

    ``clock`` and ``sleep`` are injected (tests drive a fake clock); ``wait_file``, the loop thread's schedstat,
    is read at each slot's end (one ``pread``, every SLOT_S) to find the run-queue waits that are throttling when
    the loop runs SCHED_FIFO (``fifo``); None: not read. Call :meth:`finish` after the loop.
    """

    def __init__(self, spin_s: float, *, limit: float | None = None, period_s: float | None = 1.0,
                 slot_s: float = SLOT_S, clock: Callable[[], float] = time.perf_counter,
                 sleep: Callable[[float], None] = time.sleep, wait_file: str | None = None,
                 fifo: bool = False) -> None:
        self.spin_s = float(spin_s)
        self.fifo = fifo
        self.limit = limit
        self.slot_s = slot_s
        period = period_s or 1.0
        self.share = None if limit is None else max(0.0, limit * period / (period + slot_s) - 0.01)
        self.budget = None if self.share is None else self.share * slot_s
        self._clock, self._sleep = clock, sleep
        self._recent: deque[tuple[float, float]] = deque(maxlen=max(1, math.ceil(period / slot_s)))
        self.busiest = 0.0  # the largest busy fraction over about one period (the last slots)
        self.backoffs = 0  # slots in which the spin was cut
        self.asleep = 0.0
        self.t0 = self._slot_start = self._last = clock()
        self._slot_asleep = 0.0
        self._cut = False
        self._wait_fd = -1
        self._wait0 = self._wait_slot = self._wait_end = None
        self._throttled = 0.0
        if wait_file is not None:
            try:
                self._wait_fd = os.open(wait_file, os.O_RDONLY)
                self._wait0 = self._wait_slot = self._read_wait()
            except OSError:
                self._wait_fd = -1

    def _read_wait(self) -> float | None:
        try:
            return runqueue_wait_from_schedstat(os.pread(self._wait_fd, 128, 0).decode())
        except OSError:
            return None

    def _spin(self, now: float) -> float:
        """The spin of a wait starting at ``now``: the slot's accounting first."""
        self._last = now
        if now - self._slot_start >= self.slot_s:
            self._roll(now)
        if self.budget is not None and not self._cut:
            busy = (now - self._slot_start) - (self.asleep - self._slot_asleep)
            if busy + self.spin_s >= self.budget:
                self._cut = True
                self.backoffs += 1
        return 0.0 if self._cut else self.spin_s

    def _roll(self, now: float) -> None:
        length = now - self._slot_start
        self._recent.append((length, length - (self.asleep - self._slot_asleep)))
        span = sum(x for x, _ in self._recent)
        recent = sum(b for _, b in self._recent) / span if span > 0 else 0.0  # over about the last period
        if span >= self.slot_s * self._recent.maxlen:
            self.busiest = max(self.busiest, recent)
        self._slot_start, self._slot_asleep, self._cut = now, self.asleep, False
        if self._wait_fd >= 0:
            wait = self._read_wait()
            if wait is not None and self._wait_slot is not None and wait - self._wait_slot > THROTTLE_WAIT_S \
                    and self.limit is not None and recent >= self.limit - NEAR_LIMIT:
                self._throttled += wait - self._wait_slot
            self._wait_slot = wait

    def wait_until(self, deadline: float, spin_s: float | None = None) -> bool:
        """Wait until ``deadline`` (a clock time); returns False (nothing came first), as
        :func:`hil.realtime.rt.wait_until`. ``spin_s`` is ignored: the pacer's own spin applies."""
        clock = self._clock
        now = clock()
        remaining = deadline - now
        spin = self._spin(now)
        if remaining > spin:
            self._sleep(remaining - spin)
            self.asleep += clock() - now
        while clock() < deadline:
            pass
        return False

    def recv_until(self, bus: Any, deadline: float, spin_s: float | None = None) -> Any:
        """The next frame ``bus`` receives before ``deadline``, or None then, as :func:`bus.canbus.recv_until`:
        blocked in the driver (asleep) until the spin, polling from there."""
        clock = self._clock
        now = clock()
        remaining = deadline - now
        spin = self._spin(now)
        if remaining > spin:
            msg = bus.recv(remaining - spin)
            self.asleep += clock() - now
            if msg is not None:
                return msg
        while clock() < deadline:
            msg = bus.recv(0)
            if msg is not None:
                return msg
        return None

    def finish(self) -> None:
        """The loop ended: its last slot counted, the schedstat file closed."""
        if self._last > self._slot_start:
            self._roll(self._last)
        if self._wait_fd >= 0:
            self._wait_end = self._read_wait()
            os.close(self._wait_fd)
            self._wait_fd = -1

    def busy_fraction(self) -> float | None:
        """The share of wall time since the start not asleep, up to the last wait; None before any."""
        span = self._last - self.t0
        return None if span <= 0 else max(0.0, min(1.0, 1.0 - self.asleep / span))

    def throttled_s(self) -> float | None:
        """SCHED_FIFO only: the run-queue waits of the slots where they exceeded THROTTLE_WAIT_S, s (None when
        the thread's schedstat was not read or the loop was not SCHED_FIFO)."""
        return round(self._throttled, 6) if self.fifo and self._wait0 is not None else None

    def runqueue_wait_s(self) -> float | None:
        """The thread's whole run-queue wait from the start to :meth:`finish`, s (None when not read)."""
        if self._wait0 is None or self._wait_end is None:
            return None
        return round(self._wait_end - self._wait0, 6)


def pacer_for(spin_s: float, report: dict[str, Any]) -> Pacer:
    """The pacer of a loop whose real-time section granted ``report`` (hil.realtime.rt.realtime_section): with
    the kernel's throttling limit when the loop runs SCHED_FIFO, reading the calling thread's schedstat."""
    fifo = str(report.get("scheduler", "")).startswith("SCHED_FIFO")
    limit, period = read_rt_limit() if fifo else (None, None)
    return Pacer(spin_s, limit=limit, period_s=period, wait_file=schedstat_path(), fifo=fifo)
