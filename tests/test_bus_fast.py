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
from bus.timing import _stuff_bits
from hil.rig.master import run_scenario
from hil.rig.scenario import load_scenario


@pytest.fixture(scope="module")
def ext():
    mod = fast.module()
    assert mod is not None, fast.unavailable_reason()  # the tests' machines have a compiler and the headers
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


@pytest.mark.parametrize("call, message", [
    (lambda m: m.stuff_bits(0x800, b""), "got 2048 and 0"), (lambda m: m.stuff_bits(-1, b""), "got -1 and 0"),
    (lambda m: m.stuff_bits(1, bytes(9)), "got 1 and 9"), (lambda m: m.crc8(256, b"\x00", 0), "got 256 and 0"),
    (lambda m: m.crc8(0, b"\x00", 2), "start 0..1, got 0 and 2"), (lambda m: m.crc8(0, b"\x00", -1), "got 0 and -1"),
])
def test_out_of_range_arguments_are_refused_with_their_values(ext, call, message):
    with pytest.raises(ValueError, match=message):
        call(ext)


def test_without_a_compiler_the_python_versions_run(monkeypatch, tmp_path):
    monkeypatch.setattr(fast, "_STATE", {})
    monkeypatch.setenv("CARTPOLE_HIL_CACHE", str(tmp_path))  # nothing cached here
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    with pytest.warns(RuntimeWarning, match="no C compiler"):  # said once: the run is slower than it need be
        assert fast.module() is None
    assert "no C compiler" in fast.unavailable_reason() and "no C compiler" in fast.description()
    monkeypatch.setattr(fast, "_STATE", {})
    monkeypatch.setenv("CARTPOLE_HIL_PURE_PYTHON", "1")
    assert fast.module() is None and "CARTPOLE_HIL_PURE_PYTHON" in fast.unavailable_reason()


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


def test_a_cache_folder_others_may_write_is_refused(monkeypatch, tmp_path):
    from controller import cbuild
    from controller.errors import BuildError

    shared = tmp_path / "cache"
    shared.mkdir()
    shared.chmod(0o777)
    monkeypatch.setenv("CARTPOLE_HIL_CACHE", str(shared))
    with pytest.raises(BuildError, match="writable by its group or by others"):
        cbuild.build_library("double")
    monkeypatch.setattr(fast, "_STATE", {})
    with pytest.warns(RuntimeWarning):
        assert fast.module() is None
    assert "writable by its group or by others" in fast.unavailable_reason()
    assert not list(shared.iterdir())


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


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() != 0, reason="needs root to give a folder away")
def test_a_cache_folder_of_another_user_is_never_loaded_from(monkeypatch, tmp_path):
    """The shared libraries of the cache are loaded into the process: the C firmware's builder refuses a folder
    another user owns, and the bus falls back to its Python versions, naming the folder."""
    from controller import cbuild
    from controller.errors import BuildError

    foreign = tmp_path / "cache"
    foreign.mkdir(mode=0o700)
    os.chown(foreign, 1, 1)
    monkeypatch.setenv("CARTPOLE_HIL_CACHE", str(foreign))
    with pytest.raises(BuildError, match="belongs to another user"):
        cbuild.build_library("double")
    monkeypatch.setattr(fast, "_STATE", {})
    with pytest.warns(RuntimeWarning):
        assert fast.module() is None
    assert "belongs to another user" in fast.unavailable_reason()
    assert not list(foreign.iterdir())
