"""The starved-host skip of the real-time tests: it skips only on the run's own evidence (steal over a share of
one CPU's time and late ticks), so a rig that fails on a calm loop still fails."""
from __future__ import annotations

import os

import pytest
from conftest import LATE_TICK_S, STARVED_SHARE, skip_if_the_host_starved


def _metrics(steal_s: float, *, cpu: int | None = 0, misses: int = 0, worst_s: float | None = 0.0,
             wall_s: float = 2.0) -> dict:
    setup = {"cpu_steal_s": steal_s, "scheduler": "normal"}
    if cpu is not None:
        setup["cpu"] = cpu
    return {"side": "controller", "wall_time_s": wall_s, "sim_time_s": wall_s, "realtime_setup": setup,
            "deadline_misses": misses, "lateness_max_s": worst_s}


def _skips(metrics: dict) -> bool:
    try:
        skip_if_the_host_starved([metrics])
    except pytest.skip.Exception:
        return True
    return False


def test_steal_without_late_ticks_does_not_skip():
    """Ten times the share of steal, but every tick in time: the failure is the rig's."""
    assert not _skips(_metrics(10 * STARVED_SHARE * 2.0, misses=0, worst_s=0.2e-3))
    assert not _skips(_metrics(10 * STARVED_SHARE * 2.0, misses=3, worst_s=0.9 * LATE_TICK_S))  # late, not by much
    assert not _skips(_metrics(10 * STARVED_SHARE * 2.0, misses=0, worst_s=None))  # no tick measured


def test_late_ticks_without_steal_do_not_skip():
    assert not _skips(_metrics(0.5 * STARVED_SHARE * 2.0, misses=50, worst_s=20e-3))


def test_steal_and_late_ticks_skip():
    assert _skips(_metrics(2 * STARVED_SHARE * 2.0, misses=50, worst_s=20e-3))


def test_steal_of_an_unpinned_loop_is_taken_per_cpu():
    """Unpinned, /proc/stat's steal is the sum over the CPUs: what one CPU lost is that sum over their number."""
    n = os.cpu_count() or 1
    total = 1.5 * STARVED_SHARE * 2.0  # 1.5 times the share of one CPU, summed over all CPUs
    assert _skips(_metrics(total, cpu=0, misses=50, worst_s=20e-3))  # pinned: all of it is the loop's CPU's
    assert _skips(_metrics(total, cpu=None, misses=50, worst_s=20e-3)) == (n == 1)  # unpinned: 1.5 / n of it
    assert _skips(_metrics(n * total, cpu=None, misses=50, worst_s=20e-3))
