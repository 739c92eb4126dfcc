"""The C firmware (controller/c/) against the Python firmware, bit for bit, and its build, cache and cross-build.

The Python firmware is the reference: every comparison is exact (==, or equal bytes) for the double build.
Frame decoding is also checked against cantools' decode of the DBC, independently of both firmwares.
"""
from __future__ import annotations

import ctypes
import math
import os
import random
import shutil
import struct
import subprocess

import pytest

import controller.cfirmware
import controller.firmware
from e2e.p01 import e2e_p01_check

from bus.codec import E2E_P01_DATAID_ALT, E2E_P01_DATAID_BOTH, E2E_P01_DATAID_LOW, CodecConfig, EncoderTx, FrameLayout
from bus.dbc import default_dbc_path
from bus.dbc import load_database
from controller import cbuild
from controller.cfirmware import CFirmware, FirmwareError, Library
from controller.design import DesignConfig, cached_design
from controller.errors import BuildError, ConfigError
from plant_fmu import toolchain
from controller.firmware import Firmware
from controller.laws import LAWS, OBSERVERS, make_law

ENC_ID = 256


@pytest.fixture(scope="module")
def gains():
    return cached_design(DesignConfig())


@pytest.fixture(scope="module")
def layout():
    return FrameLayout.load()


def _pair(gains, **kw):
    return Firmware(gains, clock=lambda: 0.0, **kw), CFirmware(gains, clock=lambda: 0.0, **kw)


TELEMETRY = ("state", "phi_meas", "x_meas", "phi_dot_hat", "x_dot_hat", "u_cmd", "crc_errors", "counter_errors",
             "length_errors", "timeouts", "tick_overruns", "frames_ok", "frames_rejected", "nonfinite_faults",
             "trips", "trip_reason", "t_trip", "arm_refusals")


def _same(py, c, where):
    for name in TELEMETRY:
        a, b = getattr(py, name), getattr(c, name)
        assert a == b or (a != a and b != b), f"{where}: {name} python {a!r} c {b!r}"


def _bits(v: float) -> bytes:
    return struct.pack("<d", v)


def test_random_frames_pass_the_same_checks_and_decode_as_cantools(gains, layout):
    """Random payloads, lengths, IDs, CRC and counter damage: the same verdicts, counts and values."""
    db = load_database()
    enc_msg = db.get_message_by_frame_id(ENC_ID)
    rnd = random.Random(11)
    py, c = _pair(gains)
    tx = EncoderTx(layout)
    accepted = 0
    for k in range(4000):
        kind = rnd.random()
        data = tx.pack(rnd.uniform(-4, 4), rnd.uniform(-50, 50), rnd.random() < 0.3)
        if kind < 0.15:  # random bytes of a random length
            data = bytes(rnd.randrange(256) for _ in range(rnd.randrange(0, 9)))
        elif kind < 0.3:  # one flipped bit
            bit = rnd.randrange(8 * len(data))
            data = bytearray(data)
            data[bit // 8] ^= 1 << (bit % 8)
            data = bytes(data)
        elif kind < 0.4:  # a counter repeated or skipped, or 15 (never sent by Profile 1)
            tx.counter = (tx.counter + rnd.choice((-2, 1, 2, 5))) % 15
            if rnd.random() < 0.2:
                data = bytes([data[0], (data[1] & 0xF0) | 0x0F]) + data[2:]
        can_id = ENC_ID if rnd.random() < 0.95 else rnd.choice((0x110, 0x200, 0x7FF, 0))
        before = py.frames_ok
        t = k * 1e-3
        py.receive(can_id, data, t)
        c.receive(can_id, bytearray(data), t)  # as python-can hands frames over
        _same(py, c, f"frame {k} {data.hex()}")
        assert py.e2e_status() == c.e2e_status()
        if py.frames_ok > before:
            accepted += 1
            dec = enc_msg.decode(data, scaling=False)
            assert c.phi_meas == dec["PhiAngle"] * layout.encoder.signals["PhiAngle"].scale
            assert c.x_meas == dec["CartPosition"] * layout.encoder.signals["CartPosition"].scale
    assert accepted > 1200 and c.crc_errors > 300 and c.counter_errors > 100 and c.length_errors > 50
    assert min(c.e2e_status()[k] for k in ("ok", "wrongcrc", "repeated", "oksomelost", "wrongsequence",
                                           "bad_length")) > 0


def _dbc_with_modes(tmp_path, encoder_mode: int, force_mode: int, data_id: int) -> str:
    """The shipped DBC with other E2E data ID modes and an EncoderAngle data ID."""
    text = default_dbc_path().read_text()
    text = text.replace('BA_ "E2E_DataIDMode" BO_ 256 0;', f'BA_ "E2E_DataIDMode" BO_ 256 {encoder_mode};')
    text = text.replace('BA_ "E2E_DataIDMode" BO_ 272 0;', f'BA_ "E2E_DataIDMode" BO_ 272 {force_mode};')
    text = text.replace('BA_ "E2E_DataIDMode" BO_ 512 0;', f'BA_ "E2E_DataIDMode" BO_ 512 {force_mode};')
    text = text.replace('BA_ "E2E_DataID" BO_ 256 257;', f'BA_ "E2E_DataID" BO_ 256 {data_id};')
    path = tmp_path / f"modes-{encoder_mode}-{force_mode}.dbc"
    path.write_text(text)
    return str(path)


@pytest.mark.parametrize("modes", [(E2E_P01_DATAID_BOTH, E2E_P01_DATAID_BOTH), (E2E_P01_DATAID_ALT,
                                   E2E_P01_DATAID_LOW), (E2E_P01_DATAID_LOW, E2E_P01_DATAID_ALT)])
@pytest.mark.parametrize("max_counter_delta", [0, 1, 3])
def test_e2e_modes_and_counter_tolerance_match_and_sent_frames_pass_autosar_e2e(gains, tmp_path, modes,
                                                                               max_counter_delta):
    """Data ID modes from the DBC and MaxDeltaCounterInit: the same check verdicts as the Python firmware
    under lost, repeated and damaged frames; every frame the C firmware sends passes autosar-e2e's check."""
    codec = CodecConfig(max_counter_delta=max_counter_delta,
                        dbc_path=_dbc_with_modes(tmp_path, *modes, data_id=0x1234))
    layout = FrameLayout.load(codec)
    py, c = _pair(gains, codec=codec)
    tx = EncoderTx(layout)
    rnd = random.Random(max_counter_delta)
    ids = {layout.force_id: layout.force.data_id, layout.status_id: layout.status.data_id}
    for k in range(400):
        data = tx.pack(0.1 * math.sin(k / 30), 0.0)
        r = rnd.random()
        t = k * 1e-3
        if r < 0.1:
            pass  # lost
        else:
            if r < 0.15:
                data = bytes([data[0] ^ 0x10]) + data[1:]
            py.receive(ENC_ID, data, t)
            c.receive(ENC_ID, data, t)
            if r > 0.95:  # the same frame again
                py.receive(ENC_ID, data, t)
                c.receive(ENC_ID, data, t)
        out = c.tick(t + 5e-4)
        assert py.tick(t + 5e-4) == out
        assert py.e2e_status() == c.e2e_status()
        _same(py, c, f"{modes} delta {max_counter_delta} tick {k}")
        for can_id, frame in out:
            assert e2e_p01_check(bytearray(frame), ids[can_id], data_id_mode=modes[1]), (can_id, frame.hex())
    st = c.e2e_status()
    assert st["ok"] > 200 and st["wrongcrc"] > 0 and st["repeated"] > 0 and st["nonewdata"] > 0


@pytest.mark.parametrize("law", LAWS)
def test_each_law_at_random_states_is_the_python_law(gains, law):
    """cfw_law at random states, inside and far outside the T-S box, zero, NaN and inf: the same bits."""
    rnd = random.Random(law)
    ref = make_law(law, gains)
    c = CFirmware(gains, law=law)
    specials = [0.0, -0.0, 1e-10, -1e-10, 1e-9, math.pi, 1e6, math.inf, -math.inf, math.nan]
    for k in range(1500):
        if k < 200:  # phi finite: it comes from encoder counts (Python's math.sin refuses inf)
            s = [rnd.choice(specials) for _ in range(4)]
            s[2] = rnd.choice(specials[:7])
        else:
            scale = 10.0 ** rnd.uniform(-6, 3)
            s = [rnd.gauss(0.0, scale) for _ in range(4)]
        a, b = ref(*s), c.law_value(*s)
        assert _bits(a) == _bits(b) or (a != a and b != b), (law, s, a, b)


def _measurements(rnd: random.Random, n: int):
    """A wandering angle and cart position with jumps, as encoder frames would carry."""
    phi = x = 0.0
    for _ in range(n):
        phi += rnd.gauss(0.0, 0.01) + (rnd.choice((-1, 1)) * rnd.uniform(0, 1.5) if rnd.random() < 0.01 else 0.0)
        x += rnd.gauss(0.0, 0.002)
        yield max(-3.0, min(3.0, phi)), x


@pytest.mark.parametrize("observer", OBSERVERS)
@pytest.mark.parametrize("law", LAWS)
def test_each_observer_and_law_through_the_tick_is_bit_identical(gains, layout, law, observer):
    """Random measurement sequences through the whole tick: every output frame and estimate, bit for bit."""
    rnd = random.Random(f"{law}-{observer}")
    for cart_velocity, observer_init in (("auto", "zero"), ("hoicd" if observer == "none" else "difference",
                                                            "measured")):
        py, c = _pair(gains, law=law, observer=observer, cart_velocity=cart_velocity, observer_init=observer_init,
                      arm_phi_rad=3.5, trip_phi_rad=4.0, arm_x_m=50.0, trip_x_m=100.0)  # the laws' whole range
        tx = EncoderTx(layout)
        for k, (phi, x) in enumerate(_measurements(rnd, 400)):
            t = k * 1e-3
            data = tx.pack(phi, x)
            py.receive(ENC_ID, data, t)
            c.receive(ENC_ID, data, t)
            assert py.tick(t + 5e-4) == c.tick(t + 5e-4), (law, observer, k)
            _same(py, c, f"{law}/{observer} tick {k}")
        assert c.state == 1 and c.frames_ok == 400


EVENTS = ("good", "good", "good", "good", "crc", "skip", "repeat", "length", "silence", "late_tick", "other_id")


def _fault_run(gains, layout, seed: int, n: int = 1500, **kw):
    rnd = random.Random(seed)
    py, c = _pair(gains, **kw)
    tx = EncoderTx(layout)
    t = 0.0
    states = set()
    for k in range(n):
        ev = rnd.choice(EVENTS)
        phi, x = 0.2 * math.sin(1e-2 * k), 0.1 * math.cos(3e-3 * k)
        if ev == "silence":
            t += rnd.choice((0.005, 0.019, 0.021, 0.05))
        elif ev == "late_tick":
            t += 0.0017
        else:
            data = tx.pack(phi, x)
            if ev == "crc":
                data = bytes([data[0] ^ 0x5A]) + data[1:]
            elif ev == "skip":
                tx.counter = (tx.counter + 3) % 15
            elif ev == "repeat":
                tx.counter = (tx.counter - 1) % 15
            elif ev == "length":
                data = data[:-1]
            can_id = 0x123 if ev == "other_id" else ENC_ID
            py.receive(can_id, data, t)
            c.receive(can_id, data, t)
        t_tick = t + 5e-4
        assert py.tick(t_tick) == c.tick(t_tick), (seed, k, ev)
        _same(py, c, f"seed {seed} step {k} ({ev})")
        assert py.e2e_status() == c.e2e_status()
        states.add(c.state)
        t += 1e-3
    return c, states


@pytest.mark.parametrize("seed", range(4))
def test_fault_sequences_through_the_state_machine(gains, layout, seed):
    """Random bad frames, silences, late ticks: the same states, counters and frames (heartbeat included)."""
    codec = CodecConfig(max_counter_delta=seed, max_no_new_or_repeated_data=(14, 2, 5, 0)[seed],
                        sync_counter_init=(0, 2, 1, 3)[seed])
    c, states = _fault_run(gains, FrameLayout.load(codec), seed, codec=codec, rearm_frames=3 + seed,
                           timeout_s=0.02 if seed % 2 else 0.01)
    assert states == {0, 1, 2} or states == {1, 2}, states
    assert c.timeouts > 0 and c.tick_overruns > 0 and c.crc_errors > 0 and c.counter_errors > 0
    if seed:
        assert c.e2e_status()["sync"] > 0


@pytest.mark.parametrize("seed", range(3))
def test_interlocks_trip_latch_and_refuse_to_arm_as_the_python_firmware(gains, layout, seed):
    """Measurements leaving the arm and trip envelopes (phi, x or both), silences and re-arms: the same states,
    arm refusals, trip reason and time, frames (Mode fault, TripReason) and counters()."""
    rnd = random.Random(seed)
    kw = dict(trip_phi_rad=0.9, trip_x_m=2.0, arm_phi_rad=0.3, arm_x_m=1.0, rearm_frames=3)
    py, c = _pair(gains, **kw)
    tx = EncoderTx(layout)
    trip_at = 300 + 50 * seed
    t = 0.0
    for k in range(500):
        if k < 40:
            phi, x = 0.5, 0.0  # outside the arm envelope: no arming yet
        elif k < trip_at:
            phi, x = 0.2 * math.sin(k / 20), 0.5 * math.sin(k / 50)
            if rnd.random() < 0.05:
                t += 0.03  # silence: SAFE, then re-arm only inside the arm envelope
                phi, x = rnd.choice([(0.35, 0.0), (0.0, 1.2), (0.1, 0.1)])
        else:
            phi, x = [(1.0, 0.0), (0.0, 2.5), (1.2, -2.2)][seed]  # the trip: phi, x, both
        data = tx.pack(phi, x)
        py.receive(ENC_ID, data, t)
        c.receive(ENC_ID, data, t)
        assert py.tick(t + 5e-4) == c.tick(t + 5e-4), (seed, k)
        _same(py, c, f"seed {seed} tick {k}")
        t += 1e-3
    assert py.counters() == c.counters()
    assert c.state == 3 and c.trips == 1 and c.trip_reason == seed + 1 and c.arm_refusals >= 40
    assert c.counters()["fault_reason"] == ("phi", "x", "phi+x")[seed]


def test_non_finite_command_is_caught_the_same_way(gains, layout, monkeypatch):
    """Gains that overflow the law: the fault is counted, the observers restart and 0 N is sent, as in Python."""
    # gains no document check saw (load_gains refuses |value| > 1e9): the firmwares' own guard is the last line
    for module in (controller.firmware, controller.cfirmware):
        monkeypatch.setattr(module, "validate_gains", lambda doc, *a, **k: doc)
    huge = dict(gains, lqr=dict(gains["lqr"], K=[1e308, 1e308, -1e308, 1e308]))
    py, c = _pair(huge, law="lqr", observer="hoicd")
    tx = EncoderTx(layout)
    for k in range(50):
        data = tx.pack(0.1 + 0.01 * k, 0.05)
        py.receive(ENC_ID, data, k * 1e-3)
        c.receive(ENC_ID, data, k * 1e-3)
        assert py.tick(k * 1e-3 + 5e-4) == c.tick(k * 1e-3 + 5e-4)
        _same(py, c, f"tick {k}")
    assert c.nonfinite_faults > 10 and c.u_cmd == 0.0


def test_frames_given_to_the_tick_equal_frames_given_to_receive(gains, layout):
    """cfw_tick(now, rx[], n) (a BSP draining its mailbox) is the same firmware as cfw_receive per frame."""
    c = CFirmware(gains)
    lib = c._lib
    Frame = lib.types["Frame"]
    tx = EncoderTx(layout)
    frames = [tx.pack(0.3 * math.sin(k / 50), 0.01 * k) for k in range(300)]
    out_a = []
    for k, data in enumerate(frames):
        c.receive(ENC_ID, data, k * 1e-3)
        out_a.append(c.tick(k * 1e-3 + 5e-4))
    c2 = CFirmware(gains)  # same image: takes it over and starts again
    with pytest.raises(FirmwareError, match="initialised by another"):
        c.tick(1.0)
    rx = Frame()
    txbuf = (Frame * 2)()
    for k, data in enumerate(frames):
        rx.t, rx.can_id, rx.len = k * 1e-3, ENC_ID, len(data)
        rx.data[:len(data)] = list(data)
        n = lib.dll.cfw_tick(k * 1e-3 + 5e-4, ctypes.addressof(rx), 1, ctypes.addressof(txbuf), 2)
        got = [(txbuf[i].can_id, bytes(txbuf[i].data[:txbuf[i].len])) for i in range(n)]
        assert got == out_a[k], k
    assert c2.frames_ok == 300


def test_same_arguments_are_refused_with_the_same_message(gains):
    for kw in ({"law": "pid"}, {"observer": "kalman"}, {"period_s": 0.0}, {"rearm_frames": 0},
               {"cart_velocity": "gps"}, {"u_max": math.nan}, {"arm_phi_rad": 1.2, "trip_phi_rad": 1.0},
               {"arm_x_m": 0.0}, {"trip_x_m": True}):
        with pytest.raises(ConfigError) as py_err:
            Firmware(gains, **kw)
        with pytest.raises(ConfigError) as c_err:
            CFirmware(gains, **kw)
        assert str(py_err.value) == str(c_err.value)


def test_single_precision_build_is_close_but_its_own(gains, layout):
    """The float build follows the double one to single-precision rounding, and is really single precision."""
    c = CFirmware(gains, precision="float")
    assert c._lib.dll.cfw_abi_size(3) == 4
    ref = make_law("integrated", gains)
    rnd = random.Random(3)
    differs = 0
    for _ in range(500):
        s = [rnd.uniform(-0.5, 0.5), rnd.uniform(-1, 1), rnd.uniform(-0.7, 0.7), rnd.uniform(-5, 5)]
        a, b = ref(*s), c.law_value(*s)
        assert abs(a - b) <= 1e-5 * (1.0 + abs(a)), (s, a, b)
        differs += a != b
    assert differs > 400


def test_cached_library_loads_without_a_compiler_and_a_damaged_one_is_not_loaded(tmp_path, monkeypatch):
    monkeypatch.setenv("CARTPOLE_HIL_CACHE", str(tmp_path))
    lib = cbuild.build_library("double")
    assert lib.parent == tmp_path and toolchain.build_record(lib)["sha256"] == cbuild.file_sha256(lib)
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    assert cbuild.compiler() is None
    assert cbuild.build_library("double") == lib  # from the cache, no compiler asked
    Library(lib, "double")
    blob = bytearray(lib.read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    damaged = tmp_path / "damaged"
    damaged.write_bytes(bytes(blob))
    os.replace(damaged, lib)  # a new file: the loaded image's pages stay as they were
    with pytest.raises(BuildError, match="does not match its SHA-256.*no C compiler"):
        cbuild.build_library("double")
    monkeypatch.delenv("CC")
    rebuilt = cbuild.build_library("double")
    assert cbuild.file_sha256(rebuilt) == toolchain.build_record(rebuilt)["sha256"]


def test_compile_errors_are_one_line(tmp_path, monkeypatch):
    monkeypatch.setenv("CARTPOLE_HIL_CACHE", str(tmp_path))
    bad = tmp_path / "bad.c"
    bad.write_text("int broken(void) { return undefined_name; }\n")
    with pytest.raises(BuildError, match="compiling the C firmware failed: .*undefined_name"):
        cbuild.build_library("double", name="bad", extra_sources=(bad,))


@pytest.mark.skipif(shutil.which(cbuild.ARM_CC) is None,
                    reason=f"{cbuild.ARM_CC} not installed (Debian package gcc-arm-none-eabi)")
@pytest.mark.parametrize("precision", cbuild.PRECISIONS)
def test_core_cross_compiles_for_cortex_m4_without_warnings(tmp_path, precision, record_property):
    obj = cbuild.cross_compile(tmp_path, precision)  # -Werror: any warning fails
    out = subprocess.run(["arm-none-eabi-size", str(obj)], capture_output=True, text=True, check=True).stdout
    text, data, bss = (int(v) for v in out.splitlines()[1].split()[:3])
    record_property(f"cortex_m4_{precision}_text_data_bss", (text, data, bss))
    print(f"Cortex-M4 ({precision}): text {text} B, data {data} B, bss {bss} B")
    assert 1000 < text < 32768 and data == 0 and bss < 4096
    undefined = subprocess.run(["arm-none-eabi-nm", "-u", str(obj)], capture_output=True, text=True,
                               check=True).stdout.split()
    assert not {"malloc", "free", "calloc", "realloc", "printf", "puts", "fopen"} & set(undefined), undefined
