"""AUTOSAR Secure Onboard Communication (SecOC) for the rig's CAN FD frames: freshness and an AES-128-CMAC.

For every rig message (``SecOC_DataID`` in the run's DBC)::

    secured PDU   = authentic PDU | FV_trunc (1 byte) | MAC_trunc (3 bytes), zero-padded to the FD frame length
    authentic PDU = the E2E Profile 1 protected payload (CRC byte 0, counter in byte 1), as on classical CAN
    FV            = 32-bit freshness counter per message at its sender, 1 in the first frame, +1 per frame
    MAC           = AES-128-CMAC(key, DataID (2 bytes big-endian) | authentic PDU | FV (4 bytes big-endian))
    MAC_trunc     = the first 3 bytes of MAC

A receiver rebuilds the full FV from the last one it accepted and FV_trunc (the smallest value above the last
accepted whose low byte is FV_trunc), refuses it when it lies more than ``window`` past the last accepted
(``freshness_failed``), then checks MAC_trunc (``mac_failed``, also for a frame of the wrong length or with
non-zero padding); only a frame that passes both moves the last accepted FV on (``ok``). A refused frame is
never handed on: the E2E check and the firmware's or motor driver's timeouts then act as for a lost frame.

Synchronisation: a receiver that has accepted nothing since it started or resumed an earlier run's FV (a node
started after its sender), or has refused ``window`` frames in a row (a long outage), is out of step with its
sender, whose FV may lead by more than the window. Such a receiver also tries the candidates up to
:data:`SYNC_SPAN` x 256 frames ahead (one MAC each) and accepts a frame only when a second one verifies within
the window above the first: a forged frame has to pass two MAC checks (the first among ``SYNC_SPAN``
candidates), and a stream can only move forward. The frame that found the candidate is refused
(``freshness_failed``), so a receiver joins on its sender's second frame. Between runs the nodes keep their FVs
in a :class:`FreshnessStore`.
"""
from __future__ import annotations

import fcntl
import hmac
import json
import os
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bus.errors import ConfigError
from bus.timing import fd_padded_length

FV_TRUNC_BYTES = 1
MAC_TRUNC_BYTES = 3
#: Bytes SecOC adds to the authentic PDU (before padding).
OVERHEAD_BYTES = FV_TRUNC_BYTES + MAC_TRUNC_BYTES
#: DBC message attribute holding the 16-bit SecOC data ID.
DATA_ID_ATTRIBUTE = "SecOC_DataID"
#: The rig's SecOC data IDs where the DBC defines none (the packaged DBC leaves the attribute out, so that the
#: DBC of a run without SecOC stays as it was); written into the run's DBC when SecOC is on.
DEFAULT_DATA_IDS = {"EncoderAngle": 0x5101, "ForceCommand": 0x5102, "ControllerStatus": 0x5103}
#: Default freshness window: a frame may be this many frames ahead of the last one accepted. More refused in a
#: row than this and the receiver joins the stream again by search (:data:`SYNC_SPAN`); 64 frames are 64 ms at
#: 1 kHz, three times the firmware's timeout and the motor driver's watchdog, which act long before.
DEFAULT_WINDOW = 64
#: An out-of-step receiver searches this many candidate FVs 256 apart: it joins a stream up to 16,384 frames
#: (16 s at 1 kHz) ahead of the last FV it accepted (0 at start), for 63 extra MACs per refused frame meanwhile.
SYNC_SPAN = 64
FV_MAX = 0xFFFFFFFF
_equal = hmac.compare_digest  # constant time: reads every byte
STATUS_NAMES = ("ok", "mac_failed", "freshness_failed")
OK, MAC_FAILED, FRESHNESS_FAILED = range(3)
#: A receive status beside bus.codec's: SecOC refused the frame, it never reached the E2E check.
RX_AUTH_FAILED = 0x09


class SecOCKey:
    """A 128-bit key; ``repr`` and ``str`` never show it (it travels in configuration objects)."""

    __slots__ = ("_key",)

    def __init__(self, key: bytes) -> None:
        if not isinstance(key, bytes) or len(key) != 16:
            raise ConfigError("a SecOC key must be 16 bytes (AES-128)")
        self._key = key

    def secret(self) -> bytes:
        """The key's bytes, for the MAC functions only."""
        return self._key

    def __repr__(self) -> str:
        return "SecOCKey(<hidden>)"

    __str__ = __repr__

    def __eq__(self, other: object) -> bool:
        return isinstance(other, SecOCKey) and hmac.compare_digest(self._key, other._key)

    def __hash__(self) -> int:
        return hash((SecOCKey, len(self._key)))  # equal keys hash equal; the hash tells nothing of the key

    def __reduce__(self):  # sweep workers get the key as their scenario's key file, never pickled
        raise TypeError("a SecOC key is not pickled; pass its key file")


def load_key(path: str | Path, *, name: str = "bus.secoc_key_file") -> SecOCKey:
    """Read a key file: one AES-128 key as 32 hex digits (surrounding whitespace allowed).

    Raises
    ------
    ConfigError
        Naming ``name`` and the file, never its content: the file is missing or unreadable, readable or
        writable by group or others, or does not hold exactly 32 hex digits.
    """
    file = Path(path)
    try:
        st = os.stat(file)
    except FileNotFoundError:
        raise ConfigError(f"scenario key '{name}' ({str(file)!r}): no such file") from None
    except OSError as exc:
        raise ConfigError(f"scenario key '{name}' ({str(file)!r}): cannot read it: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError(f"scenario key '{name}' ({str(file)!r}) is not a regular file")
    if st.st_mode & 0o077:
        raise ConfigError(f"scenario key '{name}' ({str(file)!r}) is open to group or others (mode "
                          f"{stat.S_IMODE(st.st_mode):04o}): a key file must be readable by its owner only "
                          f"(chmod 600)")
    try:
        raw = file.read_bytes()
    except OSError as exc:
        raise ConfigError(f"scenario key '{name}' ({str(file)!r}): cannot read it: {exc.strerror}") from None
    text = raw.strip()
    if len(text) != 32 or any(c not in b"0123456789abcdefABCDEF" for c in text):
        raise ConfigError(f"scenario key '{name}' ({str(file)!r}) must hold one AES-128 key as 32 hex digits "
                          f"({len(raw)} bytes found; the content is not shown)")
    return SecOCKey(bytes.fromhex(text.decode("ascii")))


def secured_length(authentic_length: int) -> int:
    """The FD frame length of a secured PDU whose authentic PDU has ``authentic_length`` bytes."""
    return fd_padded_length(authentic_length + OVERHEAD_BYTES)


def _aes_cmac(secret: bytes) -> Any:
    """A new AES-128-CMAC context keyed with ``secret`` (cryptography's)."""
    # here, not at the top: cryptography's import is 9 ms of every run's start-up, and only a SecOC run uses it
    from cryptography.hazmat.primitives import cmac
    from cryptography.hazmat.primitives.ciphers import algorithms

    return cmac.CMAC(algorithms.AES(secret))


class _Mac:
    """AES-128-CMAC over DataID | PDU | FV with the key schedule done once (a copy per MAC)."""

    __slots__ = ("_copy", "_prefix")

    def __init__(self, key: SecOCKey, data_id: int) -> None:
        if isinstance(data_id, bool) or not isinstance(data_id, int) or not 0 <= data_id <= 0xFFFF:
            raise ConfigError(f"{DATA_ID_ATTRIBUTE} must be a 16-bit integer, got {data_id!r}")
        self._copy = _aes_cmac(key.secret()).copy
        self._prefix = data_id.to_bytes(2, "big")

    def truncated(self, authentic: bytes, fv: int) -> bytes:
        c = self._copy()
        c.update(self._prefix + authentic + fv.to_bytes(4, "big"))
        return c.finalize()[:MAC_TRUNC_BYTES]


def mac(key: SecOCKey, data_id: int, authentic: bytes, fv: int) -> bytes:
    """The full 16-byte AES-128-CMAC of a secured PDU (see the module docstring)."""
    c = _aes_cmac(key.secret())
    c.update(data_id.to_bytes(2, "big") + bytes(authentic) + fv.to_bytes(4, "big"))
    return c.finalize()


class SecOCTx:
    """The sender's side of one message: ``protect`` secures each authentic PDU with the next FV."""

    __slots__ = ("_mac", "_copy", "_prefix", "fv", "length", "_pad")

    def __init__(self, key: SecOCKey, data_id: int, authentic_length: int) -> None:
        self._mac = _Mac(key, data_id)
        self._copy, self._prefix = self._mac._copy, self._mac._prefix  # _Mac.truncated, inline below: per frame
        self.fv = 0  # the last FV sent
        self.length = secured_length(authentic_length)
        self._pad = bytes(self.length - authentic_length - OVERHEAD_BYTES)

    def protect(self, authentic: bytes) -> bytes:
        fv = self.fv = (self.fv + 1) & FV_MAX
        full = fv.to_bytes(4, "big")
        c = self._copy()
        c.update(b"".join((self._prefix, authentic, full)))
        return b"".join((authentic, full[3:], c.finalize()[:MAC_TRUNC_BYTES], self._pad))


class SecOCRx:
    """The receiver's side of one message: ``verify`` returns the authentic PDU, or None for a refused frame
    (counted in ``counts``: ok, mac_failed, freshness_failed); out of step with its sender it synchronises as the
    module docstring says."""

    __slots__ = ("_mac", "_copy", "_prefix", "_fv", "window", "_n", "length", "counts", "_zeros", "_misses",
                 "_pending", "_joined")

    def __init__(self, key: SecOCKey, data_id: int, authentic_length: int, window: int = DEFAULT_WINDOW) -> None:
        if isinstance(window, bool) or not isinstance(window, int) or not 1 <= window <= 255:
            raise ConfigError(f"bus.secoc_window must be an integer in [1, 255], got {window!r}")
        self._mac = _Mac(key, data_id)
        self._copy, self._prefix = self._mac._copy, self._mac._prefix  # _Mac.truncated, inline in verify
        self._fv = 0  # the last FV accepted
        self._joined = False  # a frame was accepted since the start or the last resume (fv set)
        self.window = window
        self._n = authentic_length
        self.length = secured_length(authentic_length)
        self._zeros = bytes(self.length - authentic_length - OVERHEAD_BYTES)
        self.counts = [0, 0, 0]
        self._misses = 0   # frames refused since the last one accepted
        self._pending = 0  # out of step: the FV a frame verified at by search, 0 for none

    @property
    def fv(self) -> int:
        """The last FV accepted; set it to resume an earlier run's (the receiver is then out of step until it
        accepts a frame)."""
        return self._fv

    @fv.setter
    def fv(self, value: int) -> None:
        self._fv, self._joined, self._misses, self._pending = value, False, 0, 0

    def verify(self, pdu: bytes) -> bytes | None:
        n = self._n
        if len(pdu) != self.length or pdu[n + OVERHEAD_BYTES:] != self._zeros:
            return self._refuse(MAC_FAILED)
        last = self._fv
        fv = (last & ~0xFF) | pdu[n]
        if fv <= last:
            fv += 0x100
        authentic = bytes(pdu[:n])
        mac = pdu[n + 1:n + OVERHEAD_BYTES]
        if fv - last <= self.window and fv <= FV_MAX:
            c = self._copy()
            c.update(b"".join((self._prefix, authentic, fv.to_bytes(4, "big"))))
            if _equal(c.finalize()[:MAC_TRUNC_BYTES], mac):  # accepted (_accept, inline: every frame)
                self._fv, self._joined, self._misses, self._pending = fv, True, 0, 0
                self.counts[OK] += 1
                return authentic
            status = MAC_FAILED
        else:
            status = FRESHNESS_FAILED
        if self._joined and self._misses < self.window:
            return self._refuse(status)
        return self._synchronise(fv, authentic, bytes(mac), status)

    def _synchronise(self, fv: int, authentic: bytes, mac: bytes, status: int) -> bytes | None:
        """Out of step: the frame at the first candidate FV that verifies (beyond the window too); accepted when
        it lies within the window above the previous frame found so."""
        pending = self._pending
        for j in range(SYNC_SPAN):
            cand = fv + (j << 8)
            if cand > FV_MAX:
                break
            if _equal(self._mac.truncated(authentic, cand), mac):
                if pending and 0 < cand - pending <= self.window:
                    return self._accept(cand, authentic)
                self._pending = cand
                return self._refuse(FRESHNESS_FAILED)
        return self._refuse(status)

    def _accept(self, fv: int, authentic: bytes) -> bytes:
        self._fv, self._joined = fv, True
        self._misses = self._pending = 0
        self.counts[OK] += 1
        return authentic

    def _refuse(self, status: int) -> None:
        self._misses += 1
        self.counts[status] += 1
        return None

    def status(self) -> dict[str, int]:
        return dict(zip(STATUS_NAMES, self.counts))


@dataclass(frozen=True)
class SecOCConfig:
    """SecOC of a run: the key, the freshness window, and the data ID of each rig message by name."""

    key: SecOCKey
    window: int = DEFAULT_WINDOW
    data_ids: tuple[tuple[str, int], ...] = tuple(DEFAULT_DATA_IDS.items())

    def data_id(self, message: str) -> int:
        return dict(self.data_ids)[message]

    def tx(self, message: str, authentic_length: int) -> SecOCTx:
        return SecOCTx(self.key, self.data_id(message), authentic_length)

    def rx(self, message: str, authentic_length: int) -> SecOCRx:
        return SecOCRx(self.key, self.data_id(message), authentic_length, self.window)


class FreshnessStore:
    """The freshness values a node keeps between runs, as an ECU keeps them in non-volatile memory: without them
    every run would start each FV at 0 again, and frames recorded in an earlier run under the same key would be
    fresh to the next one (a replay). One JSON file beside the key file (``<key file>.fv.json``), a section per
    node (``plant``, ``controller``), each value the last FV sent (``tx:<message>``) or accepted
    (``rx:<message>``); the FVs are sent in clear on the bus, so the file holds nothing secret. Values only grow:
    a save keeps the larger of the stored and the new value, under a lock, so two nodes on one machine can share
    the file.
    """

    SUFFIX = ".fv.json"

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    @classmethod
    def beside(cls, key_file: str | Path) -> "FreshnessStore":
        return cls(str(key_file) + cls.SUFFIX)

    def _read(self) -> dict[str, dict[str, int]]:
        try:
            text = self.path.read_text()
        except FileNotFoundError:
            return {}
        except OSError as exc:
            raise ConfigError(f"SecOC freshness file {str(self.path)!r}: cannot read it: {exc.strerror}") from None
        try:
            doc = json.loads(text)
            ok = isinstance(doc, dict) and all(
                isinstance(sec, dict) and all(isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= FV_MAX
                                              for v in sec.values()) for sec in doc.values())
        except ValueError:
            ok = False
        if not ok:
            raise ConfigError(f"SecOC freshness file {str(self.path)!r} is not a JSON object of node sections of "
                              f"FVs in [0, {FV_MAX}] (remove it only together with a new key: every FV would "
                              f"start at 0 again)")
        return doc

    def load(self, node: str) -> dict[str, int]:
        """The node's stored values ({} for a node or file never saved). A receiver resumes from the larger of
        what it accepted and what the message's sender stored, when the sender shares the file (two nodes on one
        machine): frames sent after the receiver stopped are then no more fresh than the rest.

        Raises
        ------
        ConfigError
            The file cannot be read or is not what :meth:`save` writes (naming the file).
        """
        doc = self._read()
        values = dict(doc.get(node, {}))
        for other, sec in doc.items():
            for name, fv in sec.items():
                if other != node and name.startswith("tx:"):
                    rx = "rx:" + name[3:]
                    values[rx] = max(values.get(rx, 0), fv)
        return values

    def check_writable(self) -> None:
        """Refuse, before a run, a store the run could not save (naming the file)."""
        target = self.path if self.path.exists() else self.path.parent
        if not os.access(target, os.W_OK):
            raise ConfigError(f"SecOC freshness file {str(self.path)!r} cannot be written (the node keeps its "
                              f"FVs there between runs)")

    def save(self, node: str, values: dict[str, int]) -> None:
        """Merge ``values`` into the node's section (each the larger of stored and new), atomically."""
        lock = Path(str(self.path) + ".lock")
        with open(lock, "a") as lf:
            fcntl.flock(lf, fcntl.LOCK_EX)
            doc = self._read()
            sec = doc.setdefault(node, {})
            for name, fv in values.items():
                sec[name] = max(int(fv), sec.get(name, 0))
            tmp = self.path.with_name(self.path.name + ".tmp")
            tmp.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
            os.replace(tmp, self.path)
