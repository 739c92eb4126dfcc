"""FmuPlant life cycle, validation, reset, roll back, FMI call order and memory."""
from __future__ import annotations

import ctypes
import math
from pathlib import Path

import pytest

from hil.errors import ConfigError, FmuError
from plant_fmu.wrapper import FmuPlant


def _run(plant: FmuPlant, n: int = 300) -> list[tuple[float, float, float, float]]:
    out = []
    for k in range(n):
        plant.set_inputs(math.sin(0.01 * k), 0.2)
        plant.do_step(1e-3 if k % 2 else 7e-4)
        out.append(plant.read())
    return out


@pytest.mark.parametrize("params,start,message", [
    ({"m_p": 0.0}, {}, r"m_p = 0 is invalid: it must be > 0"),
    ({"m_c": -1.0}, {}, r"m_c = -1 is invalid"),
    ({"l": 0.0}, {}, r"l = 0 is invalid"),
    ({"g": float("nan")}, {}, r"g = nan is not finite"),
    ({"b_cart": -0.1}, {}, r"b_cart = -0.1 is invalid: it must be >= 0"),
    ({"max_step": 0.0}, {}, r"max_step = 0 is invalid"),
    ({"track_limit": -1.0}, {}, r"track_limit = -1 is invalid"),
    ({}, {"phi0": float("inf")}, r"phi0 = inf is not finite"),
    ({"track_limit": 0.5}, {"x0": 0.6}, r"x0 = 0.6 is invalid: it lies outside the track"),
])
def test_invalid_values_fail_initialisation_with_the_fmu_message(fmu_path: Path, params: dict, start: dict,
                                                                 message: str) -> None:
    with pytest.raises(FmuError, match=r"fmi2ExitInitializationMode returned fmi2Error: .*" + message):
        FmuPlant(fmu_path, params=params, start=start)


def test_unknown_names_are_config_errors(fmu_path: Path) -> None:
    with pytest.raises(ConfigError, match="unknown plant parameter 'mass'"):
        FmuPlant(fmu_path, params={"mass": 1.0})
    with pytest.raises(ConfigError, match="unknown plant start 'theta0'"):
        FmuPlant(fmu_path, start={"theta0": 1.0})
    with pytest.raises(ConfigError, match="unknown plant parameter 'phi0'"):
        FmuPlant(fmu_path, params={"phi0": 1.0})  # initial state goes in start


def test_non_finite_input_is_refused(fmu_path: Path) -> None:
    with FmuPlant(fmu_path) as plant:
        with pytest.raises(FmuError, match=r"fmi2SetReal returned fmi2Error: .*input d = inf is not finite"):
            plant.set_inputs(0.0, math.inf)
        plant.reset()  # the instance is usable again after fmi2Reset
        plant.do_step(1e-3)


def test_bad_step_size_is_refused(fmu_path: Path) -> None:
    with FmuPlant(fmu_path) as plant:
        with pytest.raises(FmuError, match=r"fmi2DoStep returned fmi2Error: .*communicationStepSize = -0.001"):
            plant.do_step(-1e-3)


def test_reset_then_rerun_reproduces_exactly(fmu_path: Path) -> None:
    with FmuPlant(fmu_path, params={"b_cart": 0.1}, start={"phi0": 0.3}, start_time=2.0) as plant:
        first = _run(plant)
        t_end = plant.time
        plant.reset()
        assert plant.time == 2.0 and plant.read() == (0.0, 0.0, 0.3, 0.0)
        assert _run(plant) == first and plant.time == t_end
        plant.reset(params={"m_p": 0.4}, start={"phi": 0.2})
        assert plant.read() == (0.0, 0.0, 0.2, 0.0)
        assert _run(plant) != first


def test_get_set_state_rolls_back_exactly(fmu_path: Path) -> None:
    with FmuPlant(fmu_path, start={"phi0": 0.3}) as plant:
        _run(plant, 100)
        state, t0, y0 = plant.get_state(), plant.time, plant.read()
        ahead = _run(plant, 200)
        plant.set_state(state)
        assert plant.time == t0 and plant.read() == y0
        assert _run(plant, 200) == ahead
        plant.free_state(state)
        plant.free_state(state)  # harmless


def test_close_twice_and_temp_dir_removed(fmu_path: Path) -> None:
    plant = FmuPlant(fmu_path)
    unzipdir = Path(plant._unzipdir)  # noqa: SLF001 - the clean-up is what is tested
    assert unzipdir.is_dir()
    plant.get_state()  # left for close() to free
    plant.close()
    plant.close()
    assert not unzipdir.exists()


class _Raw:
    """An FMU2Slave with a logger that collects messages, for call-order checks."""

    def __init__(self, fmu_path: Path, tmp: Path) -> None:
        from fmpy import calloc, extract, free, read_model_description
        from fmpy.fmi2 import (FMU2Slave, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                               fmi2CallbackFunctions, fmi2CallbackLoggerTYPE)

        md = read_model_description(str(fmu_path))
        self.messages: list[str] = []
        self.cb = fmi2CallbackFunctions()
        self.cb.logger = fmi2CallbackLoggerTYPE(lambda env, name, status, cat, msg: self.messages.append(msg.decode()))
        self.cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        self.cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        self.slave = FMU2Slave(guid=md.guid, unzipDirectory=str(extract(str(fmu_path), str(tmp))),
                               modelIdentifier="CartPole", instanceName="raw")
        self.dll = self.slave.dll  # status codes instead of FMPy's exceptions


def test_calls_in_the_wrong_state_are_refused_and_logged(fmu_path: Path, tmp_path: Path) -> None:
    raw = _Raw(fmu_path, tmp_path)
    raw.slave.instantiate(callbacks=raw.cb)
    c, dll = ctypes.c_void_p(raw.slave.component), raw.dll  # a pointer even where FMPy set no argtypes
    assert dll.fmi2DoStep(c, 0.0, 1e-3, 0) == 3
    assert "fmi2DoStep: illegal call sequence" in raw.messages[-1]
    assert dll.fmi2ExitInitializationMode(c) == 3
    assert dll.fmi2EnterEventMode(c) == 3 and "only for Model Exchange" in raw.messages[-1]
    assert dll.fmi2SetupExperiment(c, 0, 0.0, 0.0, 0, 0.0) == 0
    assert dll.fmi2EnterInitializationMode(c) == 0
    assert dll.fmi2ExitInitializationMode(c) == 0
    vr, val = (ctypes.c_uint * 1)(0), (ctypes.c_double * 1)(0.5)
    assert dll.fmi2SetReal(c, vr, 1, val) == 3 and "m_p cannot be set after initialisation" in raw.messages[-1]
    vr[0] = 99
    assert dll.fmi2GetReal(c, vr, 1, val) == 3 and "unknown value reference 99" in raw.messages[-1]
    assert dll.fmi2DoStep(c, 0.5, 1e-3, 0) == 3 and "currentCommunicationPoint" in raw.messages[-1]
    assert dll.fmi2DoStep(c, 0.0, 1e-3, 0) == 3  # that refusal put the instance into the error state
    assert dll.fmi2Reset(c) == 0 and dll.fmi2EnterInitializationMode(c) == 0
    assert dll.fmi2ExitInitializationMode(c) == 0 and dll.fmi2DoStep(c, 0.0, 1e-3, 0) == 0
    assert dll.fmi2Terminate(c) == 0 and dll.fmi2DoStep(c, 1e-3, 1e-3, 0) == 3
    raw.slave.freeInstance()  # FMPy's freeInstance also unloads the library


def test_serialized_state_round_trips(fmu_path: Path, tmp_path: Path) -> None:
    raw = _Raw(fmu_path, tmp_path)
    s = raw.slave
    s.instantiate(callbacks=raw.cb)
    s.setupExperiment(startTime=0.0)
    s.enterInitializationMode()
    s.setReal([9], [0.3])
    s.exitInitializationMode()
    s.doStep(0.0, 0.1)
    blob = s.serializeFMUstate(s.getFMUstate())
    y = s.getReal([13, 14, 15, 16])
    s.doStep(0.1, 0.4)
    state = s.deSerializeFMUstate(blob)
    s.setFMUstate(state)
    assert s.getReal([13, 14, 15, 16]) == y
    s.doStep(0.1, 0.1)  # time was restored too
    s.freeFMUstate(state)
    s.terminate()
    s.freeInstance()


def _rss_kib() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 // 1024


def test_instantiate_free_cycles_leave_memory_flat(fmu_path: Path, tmp_path: Path) -> None:
    raw = _Raw(fmu_path, tmp_path)
    s, dll = raw.slave, raw.dll

    def cycle() -> None:
        s.instantiate(callbacks=raw.cb)
        c = s.component
        assert dll.fmi2SetupExperiment(c, 0, 0.0, 0.0, 0, 0.0) == 0
        assert dll.fmi2EnterInitializationMode(c) == 0 and dll.fmi2ExitInitializationMode(c) == 0
        assert dll.fmi2DoStep(c, 0.0, 1e-3, 0) == 0
        state = ctypes.c_void_p()
        assert dll.fmi2GetFMUstate(c, ctypes.byref(state)) == 0 and dll.fmi2FreeFMUstate(c, ctypes.byref(state)) == 0
        assert dll.fmi2Terminate(c) == 0
        dll.fmi2FreeInstance(c)  # the raw call: FMPy's freeInstance would unload the library

    for _ in range(200):  # warm up the allocator and FMPy's caches
        cycle()
    before = _rss_kib()
    for _ in range(1000):
        cycle()
    growth = _rss_kib() - before
    s.freeLibrary()
    assert growth < 128, f"RSS grew by {growth} KiB over 1000 cycles"  # a leak of the instance alone is ~400 KiB
