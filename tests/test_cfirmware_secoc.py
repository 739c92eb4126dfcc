"""The C firmware's SecOC: its own AES-128 against FIPS-197's vectors, its AES-CMAC against RFC 4493's and
against a CMAC written from the RFC over random keys and messages, and the same checks, counters and secured
frames as the Python firmware for genuine, forged, replayed, stale and damaged EncoderAngle frames."""
from __future__ import annotations

import ctypes
import math
import os
import random

import pytest
from cryptography.hazmat.primitives import cmac
from cryptography.hazmat.primitives.ciphers import algorithms

from bus.codec import EncoderTx, FrameLayout
from bus.secoc import SecOCConfig, SecOCKey, SecOCRx
from controller.cfirmware import CFirmware, load_library
from controller.design import DesignConfig, cached_design
from controller.firmware import Firmware
from hil.rig.master import run_scenario
from hil.rig.scenario import load_scenario
from test_secoc import KEY_HEX, RFC_KEY, RFC_MESSAGE, RFC_VECTORS, rfc4493_cmac

# FIPS-197: Appendix B (the cipher example) and Appendix C.1 (AES-128)
FIPS_197 = [("2b7e151628aed2a6abf7158809cf4f3c", "3243f6a8885a308d313198a2e0370734", "3925841d02dc09fbdc118597196a0b32"),
            ("000102030405060708090a0b0c0d0e0f", "00112233445566778899aabbccddeeff", "69c4e0d86a7b0430d8cdb78070b4c55a")]


@pytest.fixture(scope="module")
def dll():
    return load_library("double").dll


def _c_cmac(dll, key: bytes, msg: bytes) -> bytes:
    out = ctypes.create_string_buffer(16)
    dll.cfw_aes_cmac(key, msg, len(msg), out)
    return out.raw


def test_c_aes128_gives_the_fips_197_vectors(dll) -> None:
    for key, plain, cipher in FIPS_197:
        out = ctypes.create_string_buffer(16)
        dll.cfw_aes128_encrypt(bytes.fromhex(key), bytes.fromhex(plain), out)
        assert out.raw.hex() == cipher


def test_c_cmac_gives_rfc_4493s_vectors_and_agrees_with_the_reference(dll) -> None:
    for n, expected in RFC_VECTORS.items():
        assert _c_cmac(dll, RFC_KEY, RFC_MESSAGE[:n]).hex() == expected
    rng = random.Random(4493)
    for _ in range(300):
        key, msg = rng.randbytes(16), rng.randbytes(rng.randrange(0, 80))
        c = cmac.CMAC(algorithms.AES(key))
        c.update(msg)
        assert _c_cmac(dll, key, msg) == rfc4493_cmac(key, msg) == c.finalize()


def _secoc() -> SecOCConfig:
    return SecOCConfig(key=SecOCKey(bytes.fromhex("0f1e2d3c4b5a69788796a5b4c3d2e1f0")), window=8)


@pytest.mark.parametrize("seed", range(3))
def test_python_and_c_firmware_agree_on_every_secured_frame(seed) -> None:
    gains = cached_design(DesignConfig())
    sec = _secoc()
    py = Firmware(gains, clock=lambda: 0.0, secoc=sec)
    c = CFirmware(gains, clock=lambda: 0.0, secoc=sec)
    layout = FrameLayout.load()
    enc = EncoderTx(layout)
    sender = sec.tx("EncoderAngle", layout.encoder_dlc)
    sender.fv = (0, 3000, 200)[seed]  # the firmware starts in step with the sensor, or after it (out of step)
    # the plant's view of the controller's frames, checked with the Python receiver
    force_rx, status_rx = sec.rx("ForceCommand", layout.force_dlc), sec.rx("ControllerStatus", layout.status_dlc)
    rng = random.Random(seed)
    sent: list[bytes] = []
    t = 0.0
    for k in range(2000):
        pdu = sender.protect(enc.pack(0.2 * math.sin(k / 40), 0.05 * math.cos(k / 90)))
        # (an outage loses 30 frames in a row: beyond the window of 8, the receiver synchronises by search)
        event = rng.choice(["good"] * 40 + ["flip", "replay", "stale", "other_key", "short", "lost", "pad"] * 2
                           + ["outage"])
        if event == "outage":
            for _ in range(30):
                pdu = sender.protect(pdu[:7])
        if event == "flip":
            bad = bytearray(pdu)
            bad[rng.randrange(len(bad) - 1)] ^= 1 << rng.randrange(8)
            pdu = bytes(bad)
        elif event == "replay" and sent:
            pdu = rng.choice(sent)
        elif event == "stale":  # a correct MAC, but an FV 40 ahead: beyond the window of 8
            ahead = sec.tx("EncoderAngle", layout.encoder_dlc)
            ahead.fv = sender.fv + 40
            pdu = ahead.protect(pdu[:7])
        elif event == "other_key":
            pdu = SecOCConfig(key=SecOCKey(os.urandom(16))).tx("EncoderAngle", 7).protect(pdu[:7])
        elif event == "short":
            pdu = pdu[:11]
        elif event == "pad":
            pdu = pdu[:11] + b"\x01"
        sent.append(pdu)
        if event != "lost":
            py.receive(layout.encoder_id, pdu, t)
            c.receive(layout.encoder_id, pdu, t)
        a, b = py.tick(t + 5e-4), c.tick(t + 5e-4)
        assert a == b, (seed, k, event)
        for can_id, data in a:
            rx = force_rx if can_id == layout.force_id else status_rx
            assert rx.verify(data) is not None and len(data) == rx.length
        assert py.secoc_status() == c.secoc_status(), (seed, k, event)
        assert py.frames_rejected == c.frames_rejected and py.state == c.state
        t += 1e-3
    status = c.secoc_status()
    assert status["ok"] > 1000 and status["mac_failed"] > 50 and status["freshness_failed"] > 10


def test_the_c_firmware_keeps_no_copy_of_the_key() -> None:
    sec = _secoc()
    c = CFirmware(cached_design(DesignConfig()), clock=lambda: 0.0, secoc=sec)
    assert bytes(c._params.secoc_key) == bytes(16)  # the host's parameter block is cleared after cfw_init
    assert SecOCRx(sec.key, 1, 7).length == 12


def test_python_and_c_runs_with_secoc_write_the_same_trace_and_log(fmu_path, tmp_path) -> None:
    key = tmp_path / "secoc.key"
    key.write_text(KEY_HEX)
    os.chmod(key, 0o600)
    runs = {}
    for fw in ("python", "c"):
        sc = load_scenario(None, ["run.progress=false", "run.duration_s=2", "bus.fd=true", "bus.secoc=true",
                                  f"bus.secoc_key_file={key}", "bus.jitter_s=2e-5", f"controller.firmware={fw}"])
        runs[fw] = run_scenario(sc, tmp_path / fw, fmu_path=fmu_path).metrics
    for name in ("trace.csv", "can.blf", "cartpole.dbc"):
        assert (tmp_path / "python" / name).read_bytes() == (tmp_path / "c" / name).read_bytes(), name
    assert runs["python"]["secoc"] == runs["c"]["secoc"]
    assert runs["c"]["secoc"]["controller"]["ok"] == 2000 and runs["c"]["stabilized"]
