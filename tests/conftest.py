"""Shared fixtures: the CartPole FMU built once per test session, and a raw FMI harness over its C functions."""
from __future__ import annotations

import ctypes
import math
import os
import subprocess
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping

import pytest

from bus import pycan

# python-can as the CLI imports it, without asammdf and pandas (most of a second in every test process) until a
# log is MF4 (bus/pycan.py)
can = pycan.import_can()

CS, ME = 1, 0  # fmi2CoSimulation, fmi2ModelExchange

# Whether the caller asked for strictness (CI: .ci/run sets CARTPOLE_HIL_STRICT=1), kept before the default below
# (in the environment, so that pytest-xdist's workers see the caller's value, not the default): then a test that
# needs an optional build (the bus extension, built at install time) fails where it would skip on a machine that
# could not build it.
os.environ.setdefault("_CARTPOLE_HIL_STRICT_GIVEN", os.environ.get("CARTPOLE_HIL_STRICT", ""))
# Warnings are errors in the tests and CI (users' builds only warn: see plant_fmu.toolchain).
os.environ.setdefault("CARTPOLE_HIL_STRICT", "1")


def strict_requested() -> bool:
    """Whether the tests' caller set CARTPOLE_HIL_STRICT (not the tests' own default)."""
    return os.environ.get("_CARTPOLE_HIL_STRICT_GIVEN", "").strip() not in ("", "0")


@pytest.hookimpl(tryfirst=True)
def pytest_cmdline_main(config: pytest.Config) -> None:
    """Both cores by default, as `-n auto --dist loadfile` (a test file to a worker), but only where the command
    line leaves it open: not with -n N (-n 0: one process), not without xdist (-p no:xdist), and not with --pdb
    or --trace (xdist itself runs `-n auto` in one process then, where the debugger can read the terminal)."""
    if not config.pluginmanager.hasplugin("xdist") or config.option.numprocesses is not None:
        return
    if hasattr(config, "workerinput") or os.environ.get("PYTEST_XDIST_WORKER"):  # a worker, or a pytest a test
        return  # starts: never workers of workers
    if config.getoption("trace", False):  # --trace: the debugger at each test's start, in this process
        config.option.numprocesses = 0
        return
    config.option.numprocesses = "auto"
    if config.option.dist == "no":
        config.option.dist = "loadfile"


#: A real-time loop whose CPU the hypervisor took for more than this share of the run cannot keep time on this VM.
STARVED_SHARE = 0.04
#: ... and it was late for it when a tick came this much after its deadline (a whole 1 ms control period).
LATE_TICK_S = 1e-3


def skip_if_the_host_starved(metrics: Iterable[Mapping[str, Any]]) -> None:
    """Call when a real-time verdict failed, after every assertion that does not depend on timing: skip the test,
    naming the figures, only when one side's own run shows both causes and effect. Cause: the hypervisor took
    more than STARVED_SHARE of one CPU's time over the loop (realtime_setup.cpu_steal_s, from /proc/stat, is the
    loop's CPU when pinned, the sum over all CPUs when not: then divided by their number). Effect: the loop was
    late (metrics.json: deadline_misses > 0 and lateness_max_s, the latest tick, over LATE_TICK_S). Otherwise
    return, and the test's assertions judge the run: a failure without late ticks is the rig's, whatever the
    steal. (The figures are the whole run's: metrics.json has no per-tick lateness to place the late ticks.)"""
    n_cpus = os.cpu_count() or 1
    for m in metrics:
        setup = m.get("realtime_setup") or {}
        steal = setup.get("cpu_steal_s")
        loop_s = m.get("wall_time_s") or m.get("sim_time_s") or 0.0
        if steal is None or loop_s <= 0:
            continue
        pinned = setup.get("cpu") is not None
        per_cpu = steal if pinned else steal / n_cpus
        misses, worst = m.get("deadline_misses") or 0, m.get("lateness_max_s")
        if per_cpu > STARVED_SHARE * loop_s and misses > 0 and worst is not None and worst > LATE_TICK_S:
            where = f"CPU {setup['cpu']}" if pinned else f"each of the {n_cpus} CPUs (on average)"
            pytest.skip(f"the hypervisor took {per_cpu * 1e3:.0f} ms of {where} in the {m.get('side', 'loop')}'s "
                        f"{loop_s:.1f} s real-time loop (over {100 * STARVED_SHARE:.0f} %), and the loop was late: "
                        f"{misses} deadline misses, the latest tick {worst * 1e3:.1f} ms late: the host, not the rig")


@pytest.fixture(scope="session")
def fmu_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The CartPole FMU, built from the sources into a fresh cache (as on a clean machine) once per session."""
    from plant_fmu.build import build_fmu

    cache = tmp_path_factory.mktemp("fmu-cache")
    old = os.environ.get("CARTPOLE_HIL_CACHE")
    os.environ["CARTPOLE_HIL_CACHE"] = str(cache)
    try:
        return build_fmu()
    finally:
        if old is None:
            del os.environ["CARTPOLE_HIL_CACHE"]
        else:
            os.environ["CARTPOLE_HIL_CACHE"] = old


class RawFmu:
    """The FMU's library loaded by FMPy's FMU2Slave, driven through its C functions (status codes, no exceptions).

    The logger collects the messages; the memory callbacks count every allocateMemory / freeMemory call and keep
    the set of blocks still allocated, so a test can see a leak of a single block.
    """

    def __init__(self, fmu_path: Path, tmp: Path) -> None:
        from fmpy import calloc, extract, free, read_model_description
        from fmpy.fmi2 import (FMU2Slave, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                               fmi2CallbackFunctions, fmi2CallbackLoggerTYPE)

        self.md = read_model_description(str(fmu_path))
        self.messages: list[str] = []
        self.allocations = 0
        self.frees = 0
        self.live: set[int] = set()
        self.foreign_frees = 0  # blocks freed that these callbacks did not allocate
        self._calloc, self._free = calloc, free
        self.cb = fmi2CallbackFunctions()
        self.cb.logger = fmi2CallbackLoggerTYPE(lambda env, name, status, cat, msg: self.messages.append(msg.decode()))
        self.cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(self._allocate)
        self.cb.freeMemory = fmi2CallbackFreeMemoryTYPE(self._release)
        self.slave = FMU2Slave(guid=self.md.guid, unzipDirectory=str(extract(str(fmu_path), str(tmp))),
                               modelIdentifier="CartPole", instanceName="raw")
        self.dll = self.slave.dll
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}

    def _allocate(self, n: int, size: int) -> int | None:
        p = self._calloc(n, size)
        if p:
            self.allocations += 1
            self.live.add(p)
        return p

    def _release(self, p: int | None) -> None:
        if p is None:
            return  # free(NULL) is allowed and does nothing
        self.frees += 1
        if p in self.live:
            self.live.discard(p)
        else:
            self.foreign_frees += 1
        self._free(p)

    def instantiate(self, kind: int, name: bytes = b"raw", guid: str | None = None,
                    logging_on: bool = False) -> ctypes.c_void_p:
        """fmi2Instantiate of a CS or ME instance (a NULL pointer on failure)."""
        guid = self.md.guid if guid is None else guid
        return ctypes.c_void_p(self.dll.fmi2Instantiate(name, kind, guid.encode(), b"", ctypes.byref(self.cb), 0,
                                                        int(logging_on)))

    def initialize(self, c: ctypes.c_void_p, **values: float) -> None:
        """Setup, initialisation mode with the values by name, exit: asserts every call returns fmi2OK."""
        assert self.dll.fmi2SetupExperiment(c, 0, 0.0, 0.0, 0, 0.0) == 0
        assert self.dll.fmi2EnterInitializationMode(c) == 0
        if values:
            assert self.set_real(c, values) == 0, self.messages[-1:]
        assert self.dll.fmi2ExitInitializationMode(c) == 0, self.messages[-1:]

    def set_real(self, c: ctypes.c_void_p, values: dict[str, float] | list[tuple[int, float]]) -> int:
        """fmi2SetReal by name (a dict) or by raw value reference (a list of pairs); the status code."""
        pairs = [(self.vr[k], v) for k, v in values.items()] if isinstance(values, dict) else values
        vrs = (ctypes.c_uint * len(pairs))(*(vr for vr, _ in pairs))
        vals = (ctypes.c_double * len(pairs))(*(v for _, v in pairs))
        return self.dll.fmi2SetReal(c, vrs, len(pairs), vals)

    def get_real(self, c: ctypes.c_void_p, names: list[str] | list[int]) -> list[float]:
        """fmi2GetReal by name or value reference; asserts fmi2OK."""
        vrs = [self.vr[n] if isinstance(n, str) else n for n in names]
        vals = (ctypes.c_double * len(vrs))()
        assert self.dll.fmi2GetReal(c, (ctypes.c_uint * len(vrs))(*vrs), len(vrs), vals) == 0, self.messages[-1:]
        return list(vals)

    def close(self) -> None:
        """Unload the library (once; instances must have been freed with the raw fmi2FreeInstance)."""
        if self.slave is not None:
            self.slave.freeLibrary()
            self.slave = None


@pytest.fixture
def raw_fmu(fmu_path: Path, tmp_path: Path) -> Iterator[RawFmu]:
    """A fresh :class:`RawFmu` (its own extracted copy of the FMU), unloaded after the test."""
    raw = RawFmu(fmu_path, tmp_path)
    yield raw
    raw.close()


@pytest.fixture(scope="session")
def strict() -> bool:
    """:func:`strict_requested`: whether a test that needs an optional build must fail rather than skip."""
    return strict_requested()


def channel_frame(can_id: int, data: bytes) -> can.Message:
    """A classic base-ID data frame for the channel model's tests."""
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=False)


def drain_channel(ch: Any) -> list:
    """Every delivery a channel model still holds, in order (runs it to its end)."""
    out = []
    while (t := ch.next_event_time()) < math.inf:
        out += ch.pop_due(t)
    return out


@pytest.fixture
def cli(capsys: pytest.CaptureFixture[str]) -> Callable[..., subprocess.CompletedProcess]:
    """`cartpole-hil ARGS...` called in this process (hil.cli.main.main, as the entry point calls it): its exit
    code (a usage error's SystemExit included), stdout and stderr, as subprocess.run would give them. For the
    checks of what a command says and returns; a fresh interpreter (seconds of imports per call) only where the
    process itself is tested (the entry point, exit codes after a signal, a traceback on --debug)."""
    from hil.cli.main import main

    def call(*args: str) -> subprocess.CompletedProcess:
        capsys.readouterr()
        try:
            code = main(list(args))
        except SystemExit as exc:  # argparse: --help, a usage error
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        out, err = capsys.readouterr()
        return subprocess.CompletedProcess(["cartpole-hil", *args], code, out, err)

    return call
