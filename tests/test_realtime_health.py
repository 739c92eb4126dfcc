"""Stalls explained (hil.realtime.health): the kernel's counters read from synthetic and real files, and None
from missing ones; the stall clusters and the likely cause of synthetic lateness series; the pacer's back-off,
driven by a fake clock, keeping the loop's busy time under the real-time throttling limit in every window."""
from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import pytest

from hil.realtime import health
from hil.realtime.health import Pacer, Stall, likely_cause, stall_clusters

HZ = 100.0
PROC_STAT = ("cpu  113100 0 19575 54078 225 0 625 5759 0 0\n"
             "cpu0 52087 0 9298 32403 85 0 61 2769 0 0\n"
             "cpu1 61013 0 10277 21674 139 0 564 2990 0 0\n"
             "intr 1 2 3\n")


# --- readers -------------------------------------------------------------------------------------------------------

def test_steal_is_the_eighth_value_of_the_cpus_line() -> None:
    assert health.steal_from_proc_stat(PROC_STAT, None, HZ) == 57.59
    assert health.steal_from_proc_stat(PROC_STAT, 1, HZ) == 29.90
    assert health.steal_from_proc_stat(PROC_STAT, 3, HZ) is None
    assert health.steal_from_proc_stat("cpu0 1 2 3\n", 0, HZ) is None  # an old kernel without the column


def test_steal_from_missing_and_real_files(tmp_path: Path) -> None:
    assert health.read_steal_s(0, str(tmp_path / "stat")) is None
    (tmp_path / "stat").write_text(PROC_STAT)
    assert health.read_steal_s(1, str(tmp_path / "stat")) == 2990 / os.sysconf("SC_CLK_TCK")
    if not os.path.exists("/proc/stat"):
        pytest.skip("no /proc/stat here")
    line = next(ln for ln in open("/proc/stat") if ln.startswith("cpu0 "))
    expected = int(line.split()[8]) / os.sysconf("SC_CLK_TCK")  # the kernel's own line, split by hand
    assert health.read_steal_s(0) == pytest.approx(expected, abs=0.5)  # it may move between the two reads


def test_rt_limit(tmp_path: Path) -> None:
    assert health.rt_limit_from("950000\n", "1000000\n") == 0.95
    assert health.rt_limit_from("-1\n", "1000000\n") is None  # no throttling
    assert health.rt_limit_from(None, "1000000") is None and health.rt_limit_from("x", "1") is None
    kernel = tmp_path / "sys" / "kernel"
    assert health.read_rt_limit(str(tmp_path)) == (None, None)
    kernel.mkdir(parents=True)
    (kernel / "sched_rt_runtime_us").write_text("800000\n")
    (kernel / "sched_rt_period_us").write_text("2000000\n")
    assert health.read_rt_limit(str(tmp_path)) == (0.4, 2.0)
    real = Path("/proc/sys/kernel/sched_rt_runtime_us")
    if not real.exists():
        pytest.skip("no real-time throttling files here")
    runtime = int(real.read_text())
    period = int(Path("/proc/sys/kernel/sched_rt_period_us").read_text())
    share, period_s = health.read_rt_limit()
    assert (share, period_s) == ((None, None) if runtime < 0 else (runtime / period, period * 1e-6))


def test_runqueue_wait_from_schedstat() -> None:
    assert health.runqueue_wait_from_schedstat("418227191 241633888 358\n") == pytest.approx(0.241633888)
    assert health.runqueue_wait_from_schedstat("") is None
    path = health.schedstat_path()
    if not os.path.exists(path):
        pytest.skip("no schedstat here")
    assert path.endswith(f"/task/{threading.get_native_id()}/schedstat")
    run0 = int(open(path).read().split()[0])
    t = time.perf_counter()
    while time.perf_counter() - t < 0.05:
        pass
    fields = open(path).read().split()
    assert int(fields[0]) > run0  # this thread's file: its run time grew while it spun
    assert health.runqueue_wait_from_schedstat(" ".join(fields)) == int(fields[1]) * 1e-9


CGROUP_V1 = "12:cpu,cpuacct:/user.slice/job\n4:memory:/x\n0::/user.slice/job\n"
CGROUP_V2 = "0::/system.slice/ci.service\n"
MOUNTINFO = ("22 1 0:20 / /sys/fs/cgroup rw - tmpfs tmpfs rw\n"
             "30 22 0:26 / /sys/fs/cgroup/unified rw,relatime shared:9 - cgroup2 cgroup2 rw\n"
             "31 22 0:27 /user.slice /sys/fs/cgroup/cpu,cpuacct rw,relatime shared:10 - cgroup cgroup rw,cpu,cpuacct\n"
             "32 22 0:28 / /sys/fs/cgroup/memory rw - cgroup cgroup rw,memory\n")
MOUNTINFO_V2 = "30 1 0:26 / /sys/fs/cgroup rw,relatime - cgroup2 cgroup2 rw,nsdelegate\n"


def test_cgroup_cpu_stat_path() -> None:
    # v1: the cpu controller's line, below its mount (mounted from /user.slice, as in a container)
    assert health.cgroup_cpu_stat_path(CGROUP_V1, MOUNTINFO) == "/sys/fs/cgroup/cpu,cpuacct/job/cpu.stat"
    assert health.cgroup_cpu_stat_path(CGROUP_V2, MOUNTINFO_V2) == "/sys/fs/cgroup/system.slice/ci.service/cpu.stat"
    assert health.cgroup_cpu_stat_path("0::/\n", MOUNTINFO_V2) == "/sys/fs/cgroup/cpu.stat"
    assert health.cgroup_cpu_stat_path(CGROUP_V2, "") is None


def test_throttled_from_cpu_stat() -> None:
    v2 = "usage_usec 100\nuser_usec 60\nsystem_usec 40\nnr_periods 50\nnr_throttled 7\nthrottled_usec 350000\n"
    v1 = "nr_periods 50\nnr_throttled 3\nthrottled_time 150000000\n"
    assert health.throttled_from_cpu_stat(v2) == (7, pytest.approx(0.35))
    assert health.throttled_from_cpu_stat(v1) == (3, pytest.approx(0.15))
    assert health.throttled_from_cpu_stat("usage_usec 100\nuser_usec 60\n") is None  # v2 without cpu controller


def test_cgroup_throttled_from_a_fake_and_the_real_proc(tmp_path: Path) -> None:
    proc = tmp_path / "proc"
    (proc / "self").mkdir(parents=True)
    assert health.read_cgroup_throttled(str(proc), str(tmp_path)) is None  # no /proc/self/cgroup
    (proc / "self" / "cgroup").write_text(CGROUP_V2)
    (proc / "self" / "mountinfo").write_text(MOUNTINFO_V2)
    assert health.read_cgroup_throttled(str(proc), str(tmp_path)) is None  # no cpu.stat
    stat = tmp_path / "sys/fs/cgroup/system.slice/ci.service/cpu.stat"
    stat.parent.mkdir(parents=True)
    stat.write_text("usage_usec 9\nnr_periods 4\nnr_throttled 2\nthrottled_usec 90000\n")
    assert health.read_cgroup_throttled(str(proc), str(tmp_path)) == (2, pytest.approx(0.09))
    if not os.path.exists("/proc/self/mountinfo"):
        pytest.skip("no /proc here")
    path = health.cgroup_cpu_stat_path(Path("/proc/self/cgroup").read_text(), Path("/proc/self/mountinfo").read_text())
    if path is None or not os.path.exists(path) or "nr_throttled" not in Path(path).read_text():
        assert health.read_cgroup_throttled() is None
        return
    values = dict(ln.split() for ln in Path(path).read_text().splitlines())
    nr, seconds = health.read_cgroup_throttled()
    assert nr >= int(values["nr_throttled"]) and seconds >= 0.0  # counters only grow


def test_counter_deltas() -> None:
    a = health.Counters(10.0, (3, 0.5))
    b = health.Counters(11.25, (5, 0.75))
    assert health.counter_deltas(a, b) == {"steal_s": 1.25, "cgroup_throttled_s": 0.25, "cgroup_nr_throttled": 2}
    assert health.counter_deltas(health.Counters(None, None), b) == {
        "steal_s": None, "cgroup_throttled_s": None, "cgroup_nr_throttled": None}


# --- stalls and causes ---------------------------------------------------------------------------------------------

def _stalled_series(seconds: int, stall_s: float, every_s: float, period: float = 1e-3,
                    work: float = 20e-6) -> list[float]:
    """Lateness of a 1 kHz loop away for ``stall_s`` every ``every_s``: the first tick after the stall is late by
    it, the missed ticks then run back to back (``work`` each) until the loop has caught up."""
    out, late = [], 0.0
    for k in range(int(seconds / period)):
        t = k * period
        if k and abs(t / every_s - round(t / every_s)) < period / (2 * every_s):
            late = stall_s
        out.append(late if late > 0 else 10e-6)
        late = max(0.0, late - (period - work))
    return out


def test_clusters_of_synthetic_stalls() -> None:
    series = _stalled_series(20, 0.1, 1.0)
    clusters = stall_clusters(series)
    assert len(clusters) == 19  # one a second, none at t = 0
    # each: 0.1 s late first, then 0.1 - 0.98 ms, ... while over 0.5 ms: (0.1 - 0.0005) / 0.00098 + 1 ticks
    expected_ticks = int((0.1 - 0.5e-3) / 0.98e-3) + 1
    assert all(c.ticks == expected_ticks and c.worst_s == 0.1 for c in clusters)
    assert clusters[0].first == 1000
    assert stall_clusters([0.0, 0.6e-3, 0.7e-3, 0.0, 0.0, 0.9e-3]) == [Stall(1, 2, 0.7e-3), Stall(5, 1, 0.9e-3)]
    assert stall_clusters([]) == [] and stall_clusters([0.5e-3]) == []  # not over 0.5 ms


@pytest.mark.parametrize("figures, cause", [
    ({"steal_s": 1.6, "cgroup_throttled_s": None, "rt_throttled_s": 0.0}, "host steal"),
    ({"steal_s": 0.01, "cgroup_throttled_s": 1.9, "rt_throttled_s": 0.0}, "cgroup CPU quota"),
    ({"steal_s": 0.02, "cgroup_throttled_s": 0.0, "rt_throttled_s": 0.95}, "real-time throttling"),
    ({"steal_s": 0.0, "cgroup_throttled_s": None, "rt_throttled_s": None, "busy_fraction": 0.97},
     "the loop's own work"),
    ({"steal_s": 0.0, "cgroup_throttled_s": None, "rt_throttled_s": None}, "not shown by the counters"),
    ({"steal_s": None, "cgroup_throttled_s": None, "rt_throttled_s": None}, "not shown by the counters"),
])
def test_likely_cause_of_a_late_run(figures: dict, cause: str) -> None:
    series = _stalled_series(20, 0.1, 1.0)
    clusters = stall_clusters(series)
    late = sum(c.ticks for c in clusters) / len(series)
    assert late > 0.05  # 19 stalls of ~100 ticks in 20,000
    args = {"busy_fraction": 0.3, **figures}
    assert likely_cause(late_fraction=late, lost_s=sum(c.worst_s for c in clusters), **args) == cause


def test_a_run_on_time_has_no_cause_and_small_counters_explain_nothing() -> None:
    assert likely_cause(late_fraction=0.0005, lost_s=0.01, busy_fraction=0.99, steal_s=5.0, rt_throttled_s=None,
                        cgroup_throttled_s=None) is None
    # 10 ms of steal (one clock tick) against 1.9 s lost: it does not explain the stalls
    assert likely_cause(late_fraction=0.09, lost_s=1.9, busy_fraction=0.3, steal_s=0.01, rt_throttled_s=0.0,
                        cgroup_throttled_s=0.0) == "not shown by the counters"


def test_health_metrics_of_a_series() -> None:
    m = health.health_metrics(_stalled_series(10, 0.05, 2.0), {"steal_s": 0.2, "cgroup_throttled_s": None,
                                                               "cgroup_nr_throttled": None}, None)
    assert m["stall_clusters"] == 4 and m["longest_stall_s"] == 0.05 and m["stalled_s"] == pytest.approx(0.2)
    assert m["likely_cause"] == "host steal" and m["busy_fraction"] is None and m["rt_throttled_s"] is None


# --- the pacer -----------------------------------------------------------------------------------------------------

class FakeClock:
    """Time moves by ``step`` at each reading (a spinning loop's reads) and by the time slept; the sleeps are
    logged, so the busy time of any window can be computed independently of the pacer."""

    def __init__(self, step: float = 1e-6) -> None:
        self.t, self.step = 0.0, step
        self.sleeps: list[tuple[float, float]] = []

    def now(self) -> float:
        self.t += self.step
        return self.t

    def sleep(self, s: float) -> None:
        self.sleeps.append((self.t, self.t + s))
        self.t += s

    def work(self, s: float) -> None:
        self.t += s

    def busy_in(self, a: float, b: float) -> float:
        asleep = sum(max(0.0, min(e, b) - max(s, a)) for s, e in self.sleeps)
        return (b - a) - asleep


def _paced(limit: float | None, spin: float, seconds: float = 3.0, work: float = 0.1e-3) -> tuple[FakeClock, Pacer,
                                                                                                  list[float]]:
    clock = FakeClock()
    pacer = Pacer(spin, limit=limit, period_s=1.0, clock=clock.now, sleep=clock.sleep)
    lateness = []
    for k in range(1, int(seconds * 1000)):
        deadline = k * 1e-3
        pacer.wait_until(deadline)
        lateness.append(clock.t - deadline)
        clock.work(work)
    pacer.finish()
    return clock, pacer, lateness


def test_without_a_limit_a_long_spin_keeps_the_cpu_busy() -> None:
    clock, pacer, lateness = _paced(None, 0.95e-3)
    assert pacer.busy_fraction() > 0.99 and pacer.backoffs == 0
    assert clock.busy_in(1.0, 2.0) > 0.99


@pytest.mark.parametrize("spin", [0.95e-3, 0.3e-3])
def test_the_spin_backs_off_below_the_throttling_limit_in_every_window(spin: float) -> None:
    clock, pacer, lateness = _paced(0.95, spin)
    # every 1 s window (at 10 ms steps) of the run, computed from the fake clock's sleeps: under 95 %
    worst = max(clock.busy_in(a / 100, a / 100 + 1.0) for a in range(0, 200))
    assert worst <= 0.95
    assert max(lateness) < 1e-4  # the fake wakes on time: cutting the spin costs no deadline here
    if spin > 0.9e-3:  # spinning 95 % of the time, the budget is reached in every slot
        assert pacer.backoffs >= 55 and worst > 0.8 and pacer.busiest <= 0.95
    else:  # 0.3 ms spin + 0.1 ms work: 40 % busy, never near the limit
        assert pacer.backoffs == 0 and abs(pacer.busy_fraction() - worst) < 0.02


def test_busy_fraction_is_the_share_not_asleep() -> None:
    clock, pacer, _ = _paced(None, 0.2e-3, seconds=1.0)
    span = pacer._last - pacer.t0
    # the pacer times each sleep with two clock readings, each 1 us of the fake: 1 us a sleep, 1,000 sleeps a second
    assert pacer.busy_fraction() == pytest.approx(1 - sum(e - s for s, e in clock.sleeps) / span, abs=1.5e-3)
    assert pacer.busy_fraction() == pytest.approx(0.3, abs=0.01)  # 0.2 ms spin + 0.1 ms work per 1 ms


def test_recv_until_blocks_in_the_driver_then_polls() -> None:
    clock = FakeClock()

    class Bus:
        def __init__(self) -> None:
            self.timeouts: list[float] = []

        def recv(self, timeout: float) -> object:
            self.timeouts.append(timeout)
            if timeout > 0:
                clock.sleep(timeout)
            return None

    bus = Bus()
    pacer = Pacer(0.3e-3, clock=clock.now, sleep=clock.sleep)
    assert pacer.recv_until(bus, 1e-3) is None
    assert bus.timeouts[0] == pytest.approx(0.7e-3, abs=1e-5) and set(bus.timeouts[1:]) == {0}
    assert clock.t >= 1e-3 and pacer.asleep == pytest.approx(0.7e-3, abs=1e-5)


def test_the_summary_names_the_cause_from_the_figures() -> None:
    from hil.cli.run import health_rows

    m = health.health_metrics(_stalled_series(20, 0.1, 1.0), {"steal_s": 1.6, "cgroup_throttled_s": 0.0,
                                                              "cgroup_nr_throttled": 0}, None)
    rows = dict(health_rows(m))
    assert rows["likely cause of the late ticks"].startswith("host steal")
    assert rows["CPU taken: steal / rt / cgroup"].startswith("1600 ms / not shown / 0 ms")
    assert "19 stall(s), the longest 100 ms" in rows["loop busy / stalls"]
    on_time = health.health_metrics([10e-6] * 1000, {"steal_s": 0.0}, None)
    assert "likely cause of the late ticks" not in dict(health_rows(on_time)) and health_rows(None) == []
