"""SecOC: AES-128-CMAC against RFC 4493 (a CMAC written from the RFC in this file, over the AES block cipher),
the secured PDU's layout, freshness, key files refused by name, the key in no output, and every secured frame
of a run verified by the independent CMAC."""
from __future__ import annotations

import json
import os
import random
import stat
import struct
import subprocess
import sys
from pathlib import Path

import can
import cantools
import pytest
from cryptography.hazmat.primitives.ciphers import Cipher, algorithms, modes
from scapy.contrib.automotive.autosar.secoc_canfd import SecOC_CANFD

from bus.errors import ConfigError
from bus.secoc import (DEFAULT_DATA_IDS, FRESHNESS_FAILED, MAC_FAILED, OK, SYNC_SPAN, SecOCKey, SecOCRx, SecOCTx,
                       load_key, mac, secured_length)
from hil.errors import ConfigError as ScenarioError
from hil.rig.master import run_scenario
from hil.rig.scenario import load_scenario

RFC_KEY = bytes.fromhex("2b7e151628aed2a6abf7158809cf4f3c")
RFC_MESSAGE = bytes.fromhex("6bc1bee22e409f96e93d7e117393172aae2d8a571e03ac9c9eb76fac45af8e51"
                            "30c81c46a35ce411e5fbc1191a0a52eff69f2445df4f9b17ad2b417be66c3710")
RFC_VECTORS = {0: "bb1d6929e95937287fa37d129b756746", 16: "070a16b46b4d4144f79bdd9dd04a287c",
               40: "dfa66747de9ae63030ca32611497c827", 64: "51f0bebf7e3b9d92fc49741779363cfe"}
KEY_HEX = "8f3a0c61d2b94e5577a1c0de90f13b27"


def _aes(key: bytes, block: bytes) -> bytes:
    enc = Cipher(algorithms.AES(key), modes.ECB()).encryptor()
    return enc.update(block) + enc.finalize()


def rfc4493_cmac(key: bytes, message: bytes) -> bytes:
    """AES-CMAC as RFC 4493 section 2.3 writes it: subkeys K1, K2 by doubling L = AES(K, 0) in GF(2^128),
    the last block XORed with K1 (complete) or padded 10* and XORed with K2, then CBC-MAC."""
    def double(b: bytes) -> bytes:
        n = int.from_bytes(b, "big") << 1
        if n >> 128:
            n = (n & (2 ** 128 - 1)) ^ 0x87
        return n.to_bytes(16, "big")

    k1 = double(_aes(key, bytes(16)))
    k2 = double(k1)
    blocks = [message[i:i + 16] for i in range(0, len(message), 16)] or [b""]
    last = blocks[-1]
    if len(last) == 16:
        last = bytes(a ^ b for a, b in zip(last, k1))
    else:
        last = bytes(a ^ b for a, b in zip(last + b"\x80" + bytes(15 - len(last)), k2))
    x = bytes(16)
    for block in blocks[:-1] + [last]:
        x = _aes(key, bytes(a ^ b for a, b in zip(x, block)))
    return x


def test_the_reference_cmac_gives_rfc_4493s_vectors() -> None:
    for n, expected in RFC_VECTORS.items():
        assert rfc4493_cmac(RFC_KEY, RFC_MESSAGE[:n]).hex() == expected


def test_the_mac_is_aes_cmac_over_data_id_pdu_and_freshness() -> None:
    key = SecOCKey(RFC_KEY)
    # DataID | PDU | FV of 6 + 16 + 18 bytes is RFC 4493's 40-byte example: its published MAC
    data_id, pdu, fv = RFC_MESSAGE[:2], RFC_MESSAGE[2:36], RFC_MESSAGE[36:40]
    assert mac(key, int.from_bytes(data_id, "big"), pdu, int.from_bytes(fv, "big")).hex() == RFC_VECTORS[40]


def test_secured_pdu_layout_and_the_independent_mac() -> None:
    key = SecOCKey(bytes.fromhex(KEY_HEX))
    tx = SecOCTx(key, 0x5101, 7)
    authentic = bytes(range(7))
    for fv in range(1, 300):
        pdu = tx.protect(authentic)
        assert len(pdu) == secured_length(7) == 12
        assert pdu[:7] == authentic and pdu[7] == fv & 0xFF and pdu[11] == 0
        expected = rfc4493_cmac(key.secret(), (0x5101).to_bytes(2, "big") + authentic + fv.to_bytes(4, "big"))
        assert pdu[8:11] == expected[:3]


def test_a_receiver_out_of_step_joins_on_two_frames_and_only_forward() -> None:
    """A receiver started after its sender (or after a long outage) finds the FV among SYNC_SPAN candidates and
    accepts the second frame that verifies within the window above the first; older frames never move it."""
    key = SecOCKey(bytes.fromhex(KEY_HEX))
    tx = SecOCTx(key, 7, 4)
    tx.fv = 5000  # the sender has sent 5000 frames before the receiver starts: beyond the window of 16
    rx = SecOCRx(key, 7, 4, window=16)
    first, second, third = (tx.protect(bytes([i, 1, 2, 3])) for i in range(3))
    assert rx.verify(first) is None and rx.counts == [0, 0, 1]  # FV 5001 found, not yet accepted
    assert rx.verify(second) == second[:4] and rx.fv == 5002  # confirmed within the window
    assert rx.verify(third) == third[:4] and rx.fv == 5003
    # a frame found by search is confirmed only by one within the window above it
    rx = SecOCRx(key, 7, 4, window=16)
    far = SecOCTx(key, 7, 4)
    far.fv = 9000
    assert rx.verify(first) is None  # pending at 5001
    assert rx.verify(far.protect(b"\x00\x01\x02\x03")) is None  # 9001: 4000 above, a new candidate instead
    assert rx.verify(far.protect(b"\x00\x01\x02\x03")) is not None and rx.fv == 9002
    # out of step after a long outage: the stream is found again, but an older frame never is
    for _ in range(3000):
        tx.protect(b"\x00\x00\x00\x00")
    old = [tx.protect(bytes([9, 9, 9, i])) for i in range(2)]  # FV 6004, 6005: older than 9002
    for _ in range(16):
        assert rx.verify(b"\x00" * 8) is None  # 16 refused in a row: out of step
    assert rx.verify(old[0]) is None and rx.verify(old[1]) is None and rx.fv == 9002
    # beyond the search's reach (SYNC_SPAN x 256 frames) the stream is not found
    rx = SecOCRx(key, 7, 4, window=16)
    tx.fv = SYNC_SPAN * 256 + 100
    assert all(rx.verify(tx.protect(b"\x01\x02\x03\x04")) is None for _ in range(5)) and rx.fv == 0
    # a random MAC never passes, out of step or not
    rng = random.Random(1)
    rx = SecOCRx(key, 7, 4, window=16)
    assert all(rx.verify(bytes([1, 2, 3, 4, rng.randrange(256)]) + rng.randbytes(3)) is None for _ in range(2000))
    assert rx.counts[OK] == 0


def test_freshness_is_rebuilt_across_the_truncation_and_old_frames_are_refused() -> None:
    key = SecOCKey(bytes.fromhex(KEY_HEX))
    tx, rx = SecOCTx(key, 7, 4), SecOCRx(key, 7, 4, window=16)
    frames = [tx.protect(bytes([i & 0xFF, 1, 2, 3])) for i in range(600)]  # FV 1..600: wraps its low byte twice
    for i, pdu in enumerate(frames):
        if i % 7 == 3:
            continue  # lost frames: the receiver still rebuilds the FV
        assert rx.verify(pdu) == pdu[:4]
    assert rx.fv == 600 and rx.counts[OK] == 600 - len(range(3, 600, 7))
    assert rx.verify(frames[599]) is None  # a replay of the last frame: its FV is not greater
    assert rx.verify(frames[100]) is None  # an older one
    assert rx.counts[OK] == 600 - len(range(3, 600, 7))
    assert rx.counts[MAC_FAILED] + rx.counts[FRESHNESS_FAILED] == 2
    # a frame further ahead than the window: refused for freshness, whatever its MAC
    for _ in range(30):
        ahead = tx.protect(b"\x00\x01\x02\x03")
    assert rx.verify(ahead) is None and rx.counts[FRESHNESS_FAILED] >= 1
    # a flipped bit anywhere is refused; another key's MAC is refused; padding must be zero
    rx2 = SecOCRx(key, 7, 4)
    tx2 = SecOCTx(key, 7, 4)
    good = tx2.protect(b"\x10\x11\x12\x13")
    for bit in range(8 * 8):
        bad = bytearray(good)
        bad[bit // 8] ^= 1 << (bit % 8)
        assert rx2.verify(bytes(bad)) is None
    other = SecOCTx(SecOCKey(bytes(16)), 7, 4).protect(b"\x10\x11\x12\x13")
    assert rx2.verify(other) is None
    assert rx2.verify(good) == b"\x10\x11\x12\x13"
    assert rx2.counts[OK] == 1 and rx2.counts[MAC_FAILED] + rx2.counts[FRESHNESS_FAILED] == 64 + 1


def _key_file(tmp_path: Path, text: str = KEY_HEX + "\n", mode: int = 0o600) -> Path:
    path = tmp_path / "secoc.key"
    path.write_text(text)
    os.chmod(path, mode)
    return path


def test_key_files_are_refused_by_name_never_by_content(tmp_path: Path) -> None:
    assert load_key(_key_file(tmp_path)).secret() == bytes.fromhex(KEY_HEX)
    assert "hidden" in repr(load_key(_key_file(tmp_path))) and KEY_HEX not in repr(load_key(_key_file(tmp_path)))
    cases = [(KEY_HEX[:31], 0o600, "32 hex digits"), (KEY_HEX[:-1] + "g", 0o600, "32 hex digits"),
             (KEY_HEX + KEY_HEX, 0o600, "32 hex digits"), (KEY_HEX, 0o644, "group or others"),
             (KEY_HEX, 0o640, "group or others"), (KEY_HEX, 0o604, "group or others")]
    for text, mode, what in cases:
        path = _key_file(tmp_path, text, mode)
        with pytest.raises(ConfigError, match=what) as exc:
            load_key(path)
        assert str(path) in str(exc.value) and KEY_HEX[:8] not in str(exc.value)
    with pytest.raises(ConfigError, match="no such file"):
        load_key(tmp_path / "missing.key")


def test_secoc_keys_are_checked_before_anything_runs(tmp_path: Path) -> None:
    key = _key_file(tmp_path)
    with pytest.raises(ScenarioError, match=r"bus.secoc.*needs bus.fd"):
        load_scenario(None, ["bus.secoc=true", f"bus.secoc_key_file={key}"])
    with pytest.raises(ScenarioError, match=r"bus.secoc_key_file.*must name"):
        load_scenario(None, ["bus.fd=true", "bus.secoc=true"])
    os.chmod(key, 0o644)
    out = tmp_path / "out"
    res = subprocess.run([sys.executable, "-m", "hil.cli", "run", "--out", str(out), "--set", "bus.fd=true",
                          "--set", "bus.secoc=true", "--set", f"bus.secoc_key_file={key}"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and not out.exists()
    (line,) = res.stderr.strip().splitlines()
    assert line.startswith("error: scenario key 'bus.secoc_key_file'") and "0644" in line
    assert KEY_HEX not in res.stderr + res.stdout


class _RigSecOC(SecOC_CANFD):
    """scapy's AUTOSAR SecOC CAN FD packet (authentic PDU | FV_trunc | 3 bytes of MAC) with the rig's MAC input:
    the data ID, the PDU and the full FV; the key and FV are set on the class before each frame is parsed."""

    key, fv, data_id = b"", 0, 0

    @classmethod
    def dispatch_hook(cls, s=None, *args, **kwargs):  # this class for every identifier (scapy's registry aside)
        return cls

    def get_secoc_key(self) -> bytes:
        return type(self).key

    def get_secoc_freshness_value(self) -> bytes:
        return type(self).fv.to_bytes(4, "big")

    def get_secoc_payload(self) -> bytes:
        return type(self).data_id.to_bytes(2, "big") + bytes(self.pdu_payload)


def _scapy_verifies(can_id: int, secured: bytes, data_id: int, fv: int) -> bool:
    """scapy's check of one secured PDU (without the FD padding) at the FV the receiver rebuilt."""
    _RigSecOC.key, _RigSecOC.fv, _RigSecOC.data_id = bytes.fromhex(KEY_HEX), fv, data_id
    pkt = _RigSecOC(struct.pack(">IBBH", can_id, len(secured), 0x05, 0) + secured)  # CAN FD with BRS
    return pkt.tfv == fv & 0xFF and pkt.secoc_verify()


def test_a_secoc_run_every_frame_verified_independently_and_the_key_in_no_output(fmu_path, tmp_path):
    key = _key_file(tmp_path)
    out = tmp_path / "run"
    sc = load_scenario(None, ["run.progress=false", "run.duration_s=2", "bus.fd=true", "bus.secoc=true",
                              f"bus.secoc_key_file={key}", "bus.log_format=asc", "expect.stabilized=true"])
    r = run_scenario(sc, out, fmu_path=fmu_path, record=True)
    m = r.metrics
    assert m["stabilized"] and m["frames_rejected"] == 0
    assert m["secoc"]["controller"] == {"ok": 2000, "mac_failed": 0, "freshness_failed": 0}
    assert m["secoc"]["plant"]["ok"] >= 1999 and m["secoc"]["plant"]["bursts"] == 0
    db = cantools.database.load_file(str(out / "cartpole.dbc"))
    ids = {msg.frame_id: msg for msg in db.messages}
    last_fv: dict[int, int] = {}
    frames = [f for f in can.LogReader(str(out / "can.asc")) if not f.is_error_frame]
    assert len(frames) > 4000
    for f in frames:
        msg = ids[f.arbitration_id]
        data_id = msg.dbc.attributes["SecOC_DataID"].value
        assert data_id == DEFAULT_DATA_IDS[msg.name] and len(f.data) == msg.length
        n = {"EncoderAngle": 7, "ForceCommand": 4, "ControllerStatus": 6}[msg.name]
        fv = last_fv.get(f.arbitration_id, 0) + 1  # no frame is lost on this bus: each FV follows the last
        assert f.data[n] == fv & 0xFF
        expected = rfc4493_cmac(bytes.fromhex(KEY_HEX), data_id.to_bytes(2, "big") + bytes(f.data[:n])
                                + fv.to_bytes(4, "big"))
        assert bytes(f.data[n + 1:n + 4]) == expected[:3] and not any(f.data[n + 4:])
        # and scapy's AUTOSAR SecOC CAN FD layer, given the rig's MAC input, verifies it
        assert _scapy_verifies(f.arbitration_id, bytes(f.data[:n + 4]), data_id, fv)
        last_fv[f.arbitration_id] = fv
    bad = bytearray(frames[0].data)
    bad[0] ^= 1
    assert not _scapy_verifies(frames[0].arbitration_id, bytes(bad[:11]), 0x5101, 1)  # the oracle can fail
    # the key in no output, in any form
    forms = [KEY_HEX.encode(), KEY_HEX.upper().encode(), bytes.fromhex(KEY_HEX)]
    files = [p for p in out.rglob("*") if p.is_file()]
    assert {p.name for p in files} >= {"metrics.json", "trace.csv", "can.asc", "cartpole.dbc", "scenario.toml",
                                       "recording.rrd"}
    for p in files:
        content = p.read_bytes()
        assert not any(form in content for form in forms), p.name
    assert str(key) in (out / "scenario.toml").read_text()  # the file's name, not its content


def test_the_freshness_store_keeps_fvs_between_runs_and_only_forward(tmp_path) -> None:
    """A node resumes its FVs from the store beside the key file: an earlier run's frames are not fresh to the
    next run's receiver, the sender goes on above them, and a receiver sharing the file with its sender also
    refuses the frames sent after it stopped."""
    from bus.secoc import FreshnessStore

    key = SecOCKey(bytes.fromhex(KEY_HEX))
    store = FreshnessStore.beside(tmp_path / "secoc.key")
    assert store.path == tmp_path / "secoc.key.fv.json" and store.load("plant") == {}
    tx, rx = SecOCTx(key, 7, 4), SecOCRx(key, 7, 4)
    run1 = [tx.protect(bytes([i & 0xFF, 0, 0, 0])) for i in range(300)]
    for pdu in run1[:250]:  # the receiver stops first: 50 frames it never saw
        assert rx.verify(pdu) is not None
    store.save("controller", {"tx:ForceCommand": tx.fv})
    store.save("plant", {"rx:ForceCommand": rx.fv})
    store.save("plant", {"rx:ForceCommand": 3})  # a save never moves a value back
    assert json.loads(store.path.read_text()) == {"controller": {"tx:ForceCommand": 300},
                                                  "plant": {"rx:ForceCommand": 250}}
    # the next run: the receiver resumes at the sender's 300, not its own 250
    assert store.load("plant") == {"rx:ForceCommand": 300}
    tx2, rx2 = SecOCTx(key, 7, 4), SecOCRx(key, 7, 4)
    tx2.fv, rx2.fv = store.load("controller")["tx:ForceCommand"], store.load("plant")["rx:ForceCommand"]
    assert all(rx2.verify(pdu) is None for pdu in run1)  # a replay of every frame of run 1, in order
    fresh = [tx2.protect(b"\x01\x02\x03\x04") for _ in range(3)]
    assert all(rx2.verify(pdu) is not None for pdu in fresh) and rx2.fv == 303  # in step: each one accepted
    # without the store both restart at 0, and the replay is taken for fresh: the attack the store stops
    rx3 = SecOCRx(key, 7, 4)
    assert sum(rx3.verify(pdu) is not None for pdu in run1) == 300
    # a damaged store is refused by name
    store.path.write_text('{"plant": {"rx:ForceCommand": -1}}')
    with pytest.raises(ConfigError, match="secoc.key.fv.json"):
        store.load("plant")
