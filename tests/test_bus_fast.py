"""The bus model's C extension (bus/fast.py, bus/c/fastbus.c) against independent references: the bit-level frame
construction for stuff bits, autosar-e2e for the CRC-8; and a run with it gives the bytes of a run without."""
from __future__ import annotations

import os
import random

import numpy as np
import pytest
from e2e.crc import calculate_crc8
from test_bus_timing import _reference_frame

from bus import fast
from bus.timing import FD_LENGTHS, _fd_wire, _stuff_bits
from hil.rig.master import run_scenario
from hil.rig.scenario import load_scenario


@pytest.fixture(scope="module")
def ext(strict):
    """The installed extension. Where the caller sets ``CARTPOLE_HIL_STRICT`` (CI) it must be there; elsewhere a
    machine that could not build it at install time (no compiler, no Python headers) skips the tests that need
    it."""
    mod = fast.module()
    if mod is None:
        if strict:
            pytest.fail(f"CARTPOLE_HIL_STRICT is set and the bus extension is not built: {fast.unavailable_reason()}")
        pytest.skip(f"the bus extension is not built: {fast.unavailable_reason()}")
    return mod


def _payloads(rng: random.Random, n: int):
    """Random frames, with long runs of equal bits (where stuffing happens) as likely as random bytes."""
    for _ in range(n):
        dlc = rng.randrange(9)
        kind = rng.random()
        if kind < 0.3:
            data = bytes(rng.randrange(256) for _ in range(dlc))
        elif kind < 0.6:
            data = bytes(rng.choice((0x00, 0xFF, 0x0F, 0xF0, 0x1F, 0xE0)) for _ in range(dlc))
        else:
            data = bytes(rng.choice((0x00, 0xFF)) for _ in range(dlc))
        yield rng.choice((rng.randrange(0x800), 0x000, 0x7FF, 0x3E0, 0x41F)), data


def test_stuff_bits_equal_the_bit_level_construction(ext):
    rng = random.Random(2026)
    for can_id, data in _payloads(rng, 3000):
        wire = _reference_frame(can_id, data)
        expected = len(wire) - 10 - (34 + 8 * len(data))  # 10 tail bits; SOF..CRC has 34 + 8n bits unstuffed
        assert ext.stuff_bits(can_id, data) == expected, (hex(can_id), data.hex())


def test_stuff_bits_equal_the_python_tables_and_take_any_buffer(ext):
    rng = random.Random(7)
    for can_id, data in _payloads(rng, 20000):
        assert ext.stuff_bits(can_id, data) == _stuff_bits(can_id, data), (hex(can_id), data.hex())
    for data in (bytearray(b"\x00\xff\x00"), memoryview(b"\xff\xff\x00\x00")):  # what Message.data may be
        assert ext.stuff_bits(0x0F0, data) == _stuff_bits(0x0F0, bytes(data))


@pytest.mark.parametrize("version", ["c", "python"])
def test_crc8_continues_the_register_as_autosar_does(ext, version):
    """autosar-e2e's Crc_CalculateCRC8 XORs 0xFF in and out; continuing a raw register R over data is
    calculate_crc8(data, R ^ 0xFF, first_call=False) ^ 0xFF. The extension's and the Python version alike."""
    from bus.codec import crc8_register

    crc8 = ext.crc8 if version == "c" else crc8_register
    rng = random.Random(11)
    for _ in range(5000):
        data = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 9)))
        start = rng.randrange(len(data) + 1)
        register = rng.randrange(256)
        expected = calculate_crc8(data[start:], register ^ 0xFF, False) ^ 0xFF if start < len(data) else register
        assert crc8(register, data, start) == expected


def test_fd_wire_equals_the_python_tables(ext):
    """The CAN FD bit counts (through BRS, data phase, all) against bus.timing's (itself checked against a
    bit-level construction of the frame and the kernel's bounds in tests/test_bus_timing_fd.py), over every FD
    length, both BRS and ESI values."""
    rng = random.Random(11)
    for _ in range(20000):
        n = rng.choice(FD_LENGTHS)
        can_id = rng.choice((rng.randrange(0x800), 0x000, 0x7FF, 0x3E0))
        data = bytes(rng.choice((0x00, 0xFF, 0x0F, 0xF0, rng.randrange(256))) for _ in range(n))
        brs, esi = rng.random() < 0.7, rng.random() < 0.3
        assert ext.fd_wire(can_id, data, brs, esi) == _fd_wire(can_id, data, brs, esi), (
            hex(can_id), data.hex(), brs, esi)
    with pytest.raises(ValueError, match="got 256 and 9"):
        ext.fd_wire(0x100, bytes(9), True, False)
    with pytest.raises(ValueError, match="got 2048 and 0"):
        ext.fd_wire(0x800, b"", True, False)
    with pytest.raises(ValueError, match="fd_wire: .* got 256 and 13"):
        ext.fd_wire(0x100, bytes(13), True, False)


@pytest.mark.parametrize("call, message", [
    (lambda m: m.stuff_bits(0x800, b""), "got 2048 and 0"), (lambda m: m.stuff_bits(-1, b""), "got -1 and 0"),
    (lambda m: m.stuff_bits(1, bytes(9)), "got 1 and 9"), (lambda m: m.crc8(256, b"\x00", 0), "got 256 and 0"),
    (lambda m: m.crc8(0, b"\x00", 2), "start 0..1, got 0 and 2"), (lambda m: m.crc8(0, b"\x00", -1), "got 0 and -1"),
])
def test_out_of_range_arguments_are_refused_with_their_values(ext, call, message):
    with pytest.raises(ValueError, match=message):
        call(ext)


def test_without_the_extension_the_python_versions_run(monkeypatch):
    monkeypatch.setattr(fast, "_STATE", {})
    monkeypatch.setattr(fast, "MODULE", "bus._no_such_extension")  # what an install without a compiler leaves
    with pytest.warns(RuntimeWarning, match="not built at install time"):  # said once: slower than need be
        assert fast.module() is None
    assert "not built at install time" in fast.unavailable_reason()
    assert fast.description().startswith("Python (not built at install time")
    monkeypatch.setattr(fast, "_STATE", {})
    monkeypatch.setenv("CARTPOLE_HIL_PURE_PYTHON", "1")
    assert fast.module() is None and "CARTPOLE_HIL_PURE_PYTHON" in fast.unavailable_reason()


def test_the_install_time_build_gives_a_module_of_the_same_integers(tmp_path):
    """What setup.py runs (bus.fast.build, through the toolchain), into a folder of its own, then loaded from
    there: its results are those of the Python versions (and of autosar-e2e, above)."""
    import importlib.machinery
    import importlib.util
    import sysconfig

    from bus.codec import crc8_register
    from plant_fmu import toolchain

    if toolchain.find_compiler() is None or not os.path.isfile(os.path.join(sysconfig.get_paths()["include"],
                                                                            "Python.h")):
        pytest.skip("no C compiler or no Python.h here: the install could not build it either")
    path = fast.build(tmp_path / f"_fastbus{importlib.machinery.EXTENSION_SUFFIXES[0]}")
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]  # no temporary file left beside it
    spec = importlib.util.spec_from_file_location(fast.MODULE, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    rng = random.Random(5)
    for can_id, data in _payloads(rng, 2000):
        assert mod.stuff_bits(can_id, data) == _stuff_bits(can_id, data)
        assert mod.crc8(0xA5, data, 0) == crc8_register(0xA5, data, 0)


def test_the_install_time_build_without_a_compiler_says_so(monkeypatch, tmp_path):
    from plant_fmu.errors import ToolchainError

    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    with pytest.raises(ToolchainError, match="no C compiler found: '.*no-such-cc' is not on PATH"):
        fast.build(tmp_path / "out" / "_fastbus.so")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("value, off", [("", False), ("0", False), ("false", False), ("No", False), ("1", True),
                                        ("true", True), ("on", True)])
def test_the_pure_python_switch_reads_its_value(monkeypatch, value, off):
    monkeypatch.setenv("CARTPOLE_HIL_PURE_PYTHON", value)
    assert fast.disabled() is off


def test_a_pure_python_switch_of_another_value_is_refused_by_name(monkeypatch):
    from bus.errors import ConfigError

    monkeypatch.setattr(fast, "_STATE", {})
    monkeypatch.setenv("CARTPOLE_HIL_PURE_PYTHON", "maybe")
    with pytest.raises(ConfigError, match="CARTPOLE_HIL_PURE_PYTHON.*'maybe'"):
        fast.module()


@pytest.mark.parametrize("name", [None, "hard"])
def test_a_run_with_the_extension_gives_the_bytes_of_a_run_without(ext, monkeypatch, tmp_path, fmu_path, name):
    """The default scenario and `hard` (loss, corruption, bit errors, fault confinement): the same trace.csv and
    CAN log bytes, and the same frame counts, with the C stuff bits and CRC and with the Python ones."""
    sc = load_scenario(name, ["run.duration_s=3", "record.rerun=false"])
    with_c = run_scenario(sc, tmp_path / "c", fmu_path=fmu_path)
    monkeypatch.setattr(fast, "_STATE", {"module": None, "reason": "test"})
    without = run_scenario(sc, tmp_path / "py", fmu_path=fmu_path)
    for f in ("trace.csv", "can.blf"):
        assert (tmp_path / "c" / f).read_bytes() == (tmp_path / "py" / f).read_bytes(), f
    for key in ("frames_sent", "frames_delivered", "frames_dropped", "frames_corrupted", "retransmissions"):
        assert with_c.metrics[key] == without.metrics[key], key
    assert with_c.metrics["provenance"]["bus_extension"].startswith("C extension")
    assert np.array_equal(with_c.trace["u_cmd"], without.trace["u_cmd"])
