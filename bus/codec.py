"""Frame codec: physical values <-> CAN payloads, with quantisation and AUTOSAR E2E Profile 1 protection.

The layout (bit positions, widths, signedness, scale, offset, limits, E2E data IDs and data ID modes) is read
from the DBC once per :class:`CodecConfig`; the hot-path ``pack``/``unpack`` methods then shift and mask plain
integers, which is several times faster than ``cantools.Message.encode``/``decode`` and agrees with them bit for
bit (tested).

Conventions
-----------
* Quantisation rounds to the nearest LSB (``round``, ties to even); values outside a signal's range saturate at
  the range end and are counted in ``.saturations``; ``pack`` never raises.
* E2E, exactly as AUTOSAR E2E Profile 1 (``E2E_P01Protect`` / ``E2E_P01Check``; docs/safety.md has the rules):
  CRC in byte 0, alive counter in the low nibble of byte 1. The counter is 0 in the first frame and counts
  0..14, wrapping 14 -> 0 (15 is never sent); ``Tx.counter`` is the value the *next* frame carries.
  The CRC is the CRC-8 SAE J1850 polynomial 0x1D as Profile 1 computes it: the register starts at 0x00 and
  there is no final xor (the library's start and xor values 0xFF cancel between the calls), over the data ID
  as the message's data ID mode says (BOTH: low byte, then high byte; ALT: the low byte for an even counter,
  the high byte for an odd one; LOW: the low byte; NIBBLE: the low byte, then 0x00, with the low nibble of the
  high byte sent in the high nibble of byte 1), then payload bytes 1..DLC-1.
* Receive: a frame whose length is not the DBC's DLC is refused before the E2E check (status
  :data:`RX_BAD_LENGTH`, as a CAN driver's DLC check); every other frame goes through the Profile 1 check state
  machine (``E2E_P01Check`` with NewDataAvailable = TRUE); ``end_cycle()`` runs it with NewDataAvailable =
  FALSE when no frame reached the check in the receiver's cycle (status NONEWDATA). A counter of 15, which
  Profile 1 never sends, is refused as WRONGCRC whatever the CRC (as autosar-e2e's ``e2e_p01_check``).
  Decoded values (``.phi`` etc.) are updated only for a usable status (:func:`usable`: OK, OKSOMELOST,
  INITIAL).
"""
from __future__ import annotations

import functools
import math
import struct
from dataclasses import dataclass
from pathlib import Path

import cantools
import cantools.database
from cantools.database.can.formats.dbc.dbc_attribute import DbcAttribute
from cantools.database.can.formats.dbc.dbc_attribute_definition import DbcAttributeDefinition

from bus import fast
from bus.dbc import DATA_ID_ATTRIBUTE, DATA_ID_MODE_ATTRIBUTE, REQUIRED, default_dbc_path, load_database
from bus.errors import BusError, ConfigError
from bus.secoc import DATA_ID_ATTRIBUTE as SECOC_DATA_ID_ATTRIBUTE
from bus.secoc import DEFAULT_DATA_IDS, secured_length

# E2E_P01CheckStatusType, with AUTOSAR's values
E2E_P01STATUS_OK = 0x00
E2E_P01STATUS_NONEWDATA = 0x01
E2E_P01STATUS_WRONGCRC = 0x02
E2E_P01STATUS_SYNC = 0x03
E2E_P01STATUS_INITIAL = 0x04
E2E_P01STATUS_REPEATED = 0x05
E2E_P01STATUS_OKSOMELOST = 0x06
E2E_P01STATUS_WRONGSEQUENCE = 0x07
#: The frame's length is not the DBC's DLC: refused before the E2E check (the check state is not touched).
RX_BAD_LENGTH = 0x08
#: Name of each receive status, indexed by the status value (metrics.json ``e2e_status`` keys).
RX_STATUS_NAMES: tuple[str, ...] = ("ok", "nonewdata", "wrongcrc", "sync", "initial", "repeated", "oksomelost",
                                    "wrongsequence", "bad_length")
# Short names of the statuses the rig reports most
RX_OK = E2E_P01STATUS_OK
RX_BAD_CRC = E2E_P01STATUS_WRONGCRC
RX_COUNTER_REPEAT = E2E_P01STATUS_REPEATED
RX_COUNTER_SKIP = E2E_P01STATUS_WRONGSEQUENCE

# E2E_P01DataIDMode
E2E_P01_DATAID_BOTH = 0
E2E_P01_DATAID_ALT = 1
E2E_P01_DATAID_LOW = 2
E2E_P01_DATAID_NIBBLE = 3
DATA_ID_MODE_NAMES: tuple[str, ...] = ("BOTH", "ALT", "LOW", "NIBBLE")

#: Largest Profile 1 counter value; also the limit of MaxDeltaCounter and NoNewOrRepeatedDataCounter.
E2E_P01_MAXCOUNTER = 14

MODE_RUN = 0
MODE_SAFE = 1
MODE_FAULT = 2


def usable(status: int) -> bool:
    """True for the statuses whose data a receiver uses: OK, OKSOMELOST and INITIAL (the first frame after
    start-up, as Profile 1's legacy mapping to the E2E state machine takes it as OK); SYNC, REPEATED,
    WRONGSEQUENCE, WRONGCRC and the refused frames are not used."""
    return status == E2E_P01STATUS_OK or status == E2E_P01STATUS_OKSOMELOST or status == E2E_P01STATUS_INITIAL


def _make_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


def _make_pairs(table: tuple[int, ...]) -> bytes:
    """The two-byte table: entry ``h << 8 | l`` is ``table[table[h] ^ l]``. Row ``h`` is the table read at
    ``l ^ table[h]``: the bytes ``l ^ c`` (one integer xor of 256 bytes) translated through the table, a row per
    ``c``, so the 65,536 entries cost 256 steps (a byte-by-byte build was 4 ms of every process's start-up)."""
    t = bytes(table)
    ramp = int.from_bytes(bytes(range(256)), "big")
    rows = [(ramp ^ int.from_bytes(bytes((c,)) * 256, "big")).to_bytes(256, "big").translate(t) for c in range(256)]
    return b"".join(rows[table[h]] for h in range(256))


_CRC8_TABLE = _make_table(0x1D)
#: Two bytes a step: ``_CRC8_PAIRS[(crc << 8) ^ (a << 8 | b)]`` is ``_CRC8_TABLE[_CRC8_TABLE[crc ^ a] ^ b]``.
_CRC8_PAIRS = _make_pairs(_CRC8_TABLE)
#: ``k`` big-endian byte pairs.
_WORDS = tuple(struct.Struct(">" + "H" * k) for k in range(5))


def crc8_register(crc: int, data: bytes, start: int) -> int:
    """The Profile 1 CRC register ``crc`` continued over ``data[start:]`` (no final xor), two bytes a step: the
    Python version of ``fastbus.crc8`` (bus.fast), which the codec calls where the extension is built."""
    n = len(data) - start
    pairs = _CRC8_PAIRS
    for w in _WORDS[n >> 1].unpack_from(data, start):
        crc = pairs[(crc << 8) ^ w]
    if n & 1:
        crc = _CRC8_TABLE[crc ^ data[-1]]
    return crc


def crc8_j1850(data: bytes, init: int = 0xFF, xorout: int = 0xFF) -> int:
    """CRC-8 SAE J1850 (poly 0x1D) of ``data``, table-driven; ``crc8_j1850(b"123456789") == 0x4B``.

    The defaults are the standard's (start 0xFF, final xor 0xFF); Profile 1 uses start 0x00 and no final xor.
    """
    crc = init
    table = _CRC8_TABLE
    for b in data:
        crc = table[crc ^ b]
    return crc ^ xorout


def _crc8_function():
    """``fastbus.crc8`` (bus.fast: :func:`crc8_register` in C), or :func:`crc8_register` where the extension is
    not available: the same register either way."""
    mod = fast.module()
    return mod.crc8 if mod is not None else crc8_register


def p01_start_register(data_id: int, mode: int, counter: int) -> int:
    """The Profile 1 CRC register after the data ID bytes of ``mode`` for a frame carrying ``counter``."""
    table = _CRC8_TABLE
    lo, hi = data_id & 0xFF, (data_id >> 8) & 0xFF
    if mode == E2E_P01_DATAID_BOTH:
        return table[table[lo] ^ hi]
    if mode == E2E_P01_DATAID_ALT:
        return table[lo] if counter % 2 == 0 else table[hi]
    if mode == E2E_P01_DATAID_LOW:
        return table[lo]
    if mode == E2E_P01_DATAID_NIBBLE:
        return table[table[lo]]
    raise ConfigError(f"unknown E2E Profile 1 data ID mode {mode!r} (0 BOTH, 1 ALT, 2 LOW, 3 NIBBLE)")


def e2e_crc(data_id: int, payload_wo_crc: bytes, mode: int = E2E_P01_DATAID_BOTH) -> int:
    """Profile 1 CRC of a frame: ``payload_wo_crc`` is bytes 1..DLC-1 (its first byte holds the counter)."""
    crc = p01_start_register(data_id, mode, payload_wo_crc[0] & 0x0F if payload_wo_crc else 0)
    table = _CRC8_TABLE
    for b in payload_wo_crc:
        crc = table[crc ^ b]
    return crc


def p01_protect(data: bytearray, data_id: int, counter: int, mode: int = E2E_P01_DATAID_BOTH) -> None:
    """``E2E_P01Protect`` of one frame in place: ``counter`` (0..14) into the low nibble of byte 1, in NIBBLE mode
    the data ID's nibble into its high nibble, then the CRC into byte 0 (the counter is not advanced here)."""
    if not 0 <= counter <= E2E_P01_MAXCOUNTER:
        raise ConfigError(f"E2E Profile 1 counter must be in [0, 14], got {counter!r}")
    data[1] = (data[1] & 0xF0) | counter
    if mode == E2E_P01_DATAID_NIBBLE:
        data[1] = (data[1] & 0x0F) | (((data_id >> 8) & 0x0F) << 4)
    data[0] = e2e_crc(data_id, bytes(data[1:]), mode)


@dataclass(frozen=True)
class CodecConfig:
    """Quantisation and checking settings of the codec.

    Parameters
    ----------
    encoder_cpr
        Pendulum encoder counts per revolution; PhiAngle's scale is ``2*pi/encoder_cpr`` rad.
    cart_lsb_m
        Cart position per count, m.
    force_lsb_n
        Force per bit of ForceCommand, N.
    max_counter_delta
        Profile 1's MaxDeltaCounterInit, in [0, 14]: the counter step a receiver accepts at the check after a
        valid frame is ``max_counter_delta + 1``, one more for every check call since (frames refused, cycles
        without a frame); 1 (the default, AUTOSAR's example) accepts the frame after one lost frame.
    max_no_new_or_repeated_data
        Profile 1's MaxNoNewOrRepeatedData, in [0, 14]: more cycles than this without new data (NONEWDATA or
        REPEATED in a row) make the next valid frame start a resynchronisation (SYNC). 14 (the default) never
        does: the counter of such cycles stops at 14.
    sync_counter_init
        Profile 1's SyncCounterInit, in [0, 14]: valid frames reported SYNC after a resynchronisation starts
        (and after WRONGSEQUENCE); 0 (the default) reports only the frame that starts it.
    dbc_path
        DBC file; ``None`` for the packaged ``bus/cartpole.dbc``.
    fd
        The frames are CAN FD frames (bit rate switch on): the run's DBC says so (:func:`effective_database`).
    secoc
        The frames carry SecOC (bus.secoc): the run's DBC gives each message its secured length and its
        ``SecOC_DataID``. The key is not part of this configuration.
    """

    encoder_cpr: int = 4096
    cart_lsb_m: float = 1e-4
    force_lsb_n: float = 0.01
    max_counter_delta: int = 1
    max_no_new_or_repeated_data: int = E2E_P01_MAXCOUNTER
    sync_counter_init: int = 0
    dbc_path: str | None = None
    fd: bool = False
    secoc: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.encoder_cpr, bool) or not isinstance(self.encoder_cpr, int) or self.encoder_cpr < 1:
            raise ConfigError(f"encoder_cpr must be a positive integer, got {self.encoder_cpr!r}")
        for name in ("cart_lsb_m", "force_lsb_n"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
                    math.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be a positive finite number, got {value!r}")
        for name in ("max_counter_delta", "max_no_new_or_repeated_data", "sync_counter_init"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= E2E_P01_MAXCOUNTER:
                raise ConfigError(f"{name} must be an integer in [0, 14], got {value!r}")
        if self.dbc_path is not None and not isinstance(self.dbc_path, str):
            raise ConfigError(f"dbc_path must be a string or None, got {self.dbc_path!r}")
        for name in ("fd", "secoc"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"{name} must be true or false, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class SignalLayout:
    """One little-endian signal: ``raw = (payload_int >> shift) & mask``, ``phys = raw * scale + offset``."""

    name: str
    shift: int
    bits: int
    signed: bool
    scale: float
    offset: float
    raw_min: int
    raw_max: int

    @property
    def mask(self) -> int:
        return (1 << self.bits) - 1

    @property
    def minimum(self) -> float:
        return self.raw_min * self.scale + self.offset

    @property
    def maximum(self) -> float:
        return self.raw_max * self.scale + self.offset


@dataclass(frozen=True)
class MessageLayout:
    """A frame's ID, DLC, E2E data ID and data ID mode, and signals."""

    name: str
    frame_id: int
    dlc: int
    data_id: int
    signals: dict[str, SignalLayout]
    data_id_mode: int = E2E_P01_DATAID_BOTH


def _signal_layout(msg, sig, scale_override: float | None) -> SignalLayout:
    if sig.byte_order != "little_endian":
        raise BusError(f"DBC signal {msg.name}.{sig.name}: byte order {sig.byte_order} is not supported")
    if sig.start + sig.length > 8 * msg.length:
        raise BusError(f"DBC signal {msg.name}.{sig.name}: bits {sig.start}..{sig.start + sig.length - 1} "
                       f"exceed DLC {msg.length}")
    bit_min = -(1 << (sig.length - 1)) if sig.is_signed else 0
    bit_max = (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1
    dbc_scale, dbc_offset = float(sig.scale), float(sig.offset)
    raw_min, raw_max = bit_min, bit_max
    # The DBC's [min|max] is in its own scale; keep it as a raw-count limit so a scale override keeps the counts.
    if sig.minimum is not None and sig.maximum is not None and sig.minimum < sig.maximum:
        raw_min = max(bit_min, math.ceil((sig.minimum - dbc_offset) / dbc_scale - 1e-6))
        raw_max = min(bit_max, math.floor((sig.maximum - dbc_offset) / dbc_scale + 1e-6))
    scale = dbc_scale if scale_override is None else float(scale_override)
    return SignalLayout(sig.name, sig.start, sig.length, bool(sig.is_signed), scale, dbc_offset, raw_min, raw_max)


def _message_layout(db, name: str, overrides: dict[str, float]) -> MessageLayout:

    msg = db.get_message_by_name(name)
    signals = {s.name: _signal_layout(msg, s, overrides.get(s.name)) for s in msg.signals}
    crc, counter = signals["Crc"], signals["AliveCounter"]
    if (crc.shift, crc.bits) != (0, 8) or (counter.shift, counter.bits) != (8, 4):
        raise BusError(f"DBC message {name}: Crc must be bits 0..7 and AliveCounter bits 8..11")
    attrs = msg.dbc.attributes
    data_id = attrs[DATA_ID_ATTRIBUTE].value
    if isinstance(data_id, bool) or not isinstance(data_id, int) or not 0 <= data_id <= 0xFFFF:
        raise BusError(f"DBC message {name}: {DATA_ID_ATTRIBUTE} must be an integer in [0, 65535], got {data_id!r}")
    mode = attrs[DATA_ID_MODE_ATTRIBUTE].value if DATA_ID_MODE_ATTRIBUTE in attrs else _default_mode(db)
    if isinstance(mode, str):
        mode = DATA_ID_MODE_NAMES.index(mode) if mode in DATA_ID_MODE_NAMES else -1
    if isinstance(mode, bool) or not isinstance(mode, int) or not 0 <= mode < len(DATA_ID_MODE_NAMES):
        raise BusError(f"DBC message {name}: {DATA_ID_MODE_ATTRIBUTE} must be one of "
                       f"{', '.join(DATA_ID_MODE_NAMES)}, got {mode!r}")
    if mode == E2E_P01_DATAID_NIBBLE:  # the data ID nibble is sent in bits 12..15
        for s in signals.values():
            if s.name not in ("Crc", "AliveCounter") and s.shift < 16 and s.shift + s.bits > 12:
                raise BusError(f"DBC message {name}: data ID mode NIBBLE sends the data ID nibble in bits 12..15, "
                               f"which signal {s.name} uses")
    return MessageLayout(name, int(msg.frame_id), int(msg.length), data_id, signals, mode)


def _default_mode(db) -> int | str:
    """The DBC's default E2E_DataIDMode (BOTH when the DBC does not define the attribute)."""

    definition = db.dbc.attribute_definitions.get(DATA_ID_MODE_ATTRIBUTE) if db.dbc is not None else None
    if definition is None or definition.default_value is None:
        return E2E_P01_DATAID_BOTH
    return definition.default_value


@dataclass(frozen=True)
class FrameLayout:
    """The three frames' layouts, read from the DBC with the codec's quantisation applied."""

    config: CodecConfig
    encoder: MessageLayout
    force: MessageLayout
    status: MessageLayout

    @property
    def encoder_id(self) -> int:
        return self.encoder.frame_id

    @property
    def force_id(self) -> int:
        return self.force.frame_id

    @property
    def status_id(self) -> int:
        return self.status.frame_id

    @property
    def encoder_dlc(self) -> int:
        return self.encoder.dlc

    @property
    def force_dlc(self) -> int:
        return self.force.dlc

    @property
    def status_dlc(self) -> int:
        return self.status.dlc

    @staticmethod
    def load(cfg: CodecConfig | None = None) -> "FrameLayout":
        """Layout for ``cfg`` (default :class:`CodecConfig`); the DBC is read once per distinct config."""
        return _load_layout(CodecConfig() if cfg is None else cfg)


@functools.lru_cache(maxsize=16)
def _load_layout(cfg: CodecConfig) -> FrameLayout:

    db = load_database(cfg.dbc_path)
    return FrameLayout(
        cfg,
        _message_layout(db, "EncoderAngle", {"PhiAngle": 2 * math.pi / cfg.encoder_cpr,
                                             "CartPosition": cfg.cart_lsb_m}),
        _message_layout(db, "ForceCommand", {"Force": cfg.force_lsb_n}),
        _message_layout(db, "ControllerStatus", {}),
    )


class _Field:
    """Hot-path copy of a signal layout as plain attributes (cheaper than dataclass properties)."""

    __slots__ = ("shift", "mask", "sign", "scale", "offset", "raw_min", "raw_max")

    def __init__(self, s: SignalLayout) -> None:
        self.shift, self.mask, self.scale, self.offset = s.shift, s.mask, s.scale, s.offset
        self.sign = 1 << (s.bits - 1) if s.signed else 0
        self.raw_min, self.raw_max = s.raw_min, s.raw_max


class _Tx:
    """Common transmit state: the Profile 1 counter, the saturation count, the CRC start register per counter."""

    def __init__(self, msg: MessageLayout) -> None:
        self.layout = msg
        self.counter = 0
        self.saturations = 0
        # E2E_P01Protect's CRC over the data ID depends on the counter only in mode ALT: one start per counter
        self._start = tuple(p01_start_register(msg.data_id, msg.data_id_mode, c)
                            for c in range(E2E_P01_MAXCOUNTER + 1))
        # mode NIBBLE sends the low nibble of the data ID's high byte in bits 12..15
        self._nibble = ((msg.data_id >> 8) & 0x0F) << 12 if msg.data_id_mode == E2E_P01_DATAID_NIBBLE else 0
        self._dlc = msg.dlc
        self._crc8 = _crc8_function()
        self._f = {name: _Field(s) for name, s in msg.signals.items()}

    def reset(self) -> None:
        """E2E_P01ProtectInit: the next frame carries counter 0 (the saturation count is kept)."""
        self.counter = 0

    def _quantise(self, f: _Field, value: float) -> int:
        """Raw counts of ``value`` in field ``f``, saturated (and counted) at the field's range."""
        try:
            raw = round((value - f.offset) / f.scale)
        except (ValueError, OverflowError):  # NaN or inf: saturate, NaN to the value nearest zero
            self.saturations += 1
            if value > 0:
                return f.raw_max
            if value < 0:
                return f.raw_min
            return min(max(0, f.raw_min), f.raw_max)
        if raw > f.raw_max:
            self.saturations += 1
            return f.raw_max
        if raw < f.raw_min:
            self.saturations += 1
            return f.raw_min
        return raw

    def _finish(self, body: int) -> bytes:
        """E2E_P01Protect: the counter (and data ID nibble) into byte 1, the CRC over bytes 1.. into byte 0;
        returns the payload and advances the counter 0..14."""
        counter = self.counter
        body |= (counter << 8) | self._nibble
        self.counter = counter + 1 if counter < E2E_P01_MAXCOUNTER else 0
        crc = self._start[counter]
        raw = body.to_bytes(self._dlc, "little")
        crc = self._crc8(crc, raw, 1)
        return (body | crc).to_bytes(self._dlc, "little")


class P01Receiver:
    """The receiving end of one message: the length check and the Profile 1 check state machine, with
    per-status counts (the message decoders below add their signals; with no signals it checks frames only).

    The check state is E2E_P01CheckStateType's: ``last_valid_counter``, ``max_delta_counter``,
    ``wait_for_first_data``, ``lost_data``, ``status``, ``sync_counter``, ``no_new_or_repeated_data_counter``
    (docs/safety.md, "E2E Profile 1", has the state machine).
    """

    def __init__(self, msg: MessageLayout, cfg: CodecConfig) -> None:
        self.layout = msg
        self.max_delta_counter_init = cfg.max_counter_delta
        self.max_no_new_or_repeated_data = cfg.max_no_new_or_repeated_data
        self.sync_counter_init = cfg.sync_counter_init
        self._start = tuple(p01_start_register(msg.data_id, msg.data_id_mode, c) for c in range(16))
        nibble = msg.data_id_mode == E2E_P01_DATAID_NIBBLE
        self._nibble_mask = 0xF0 if nibble else 0
        self._nibble = ((msg.data_id >> 8) & 0x0F) << 4 if nibble else 0
        self._dlc = msg.dlc
        self._crc8 = _crc8_function()
        self._f = {name: _Field(s) for name, s in msg.signals.items()}
        #: Check calls and refused frames, indexed by status (``counts[RX_OK]`` frames with status OK).
        self.counts = [0] * len(RX_STATUS_NAMES)
        self._v = 0
        self.reset()

    @property
    def errors(self) -> list[int]:
        """Same list as :attr:`counts`: ``errors[RX_BAD_CRC]`` etc."""
        return self.counts

    def reset(self) -> None:
        """E2E_P01CheckInit: wait for a first frame again (which is then INITIAL whatever its counter)."""
        self.last_valid_counter = 0
        self.max_delta_counter = 0
        self.wait_for_first_data = True
        self.lost_data = 0
        self.status = E2E_P01STATUS_NONEWDATA
        self.sync_counter = 0
        self.no_new_or_repeated_data_counter = 0
        self._fresh = False  # a frame reached the check since the last end_cycle()

    def end_cycle(self) -> bool:
        """The receiver's cycle ends: when no frame reached the check since the last call, E2E_P01Check with
        NewDataAvailable = FALSE (status NONEWDATA, counted). Returns True when it ran."""
        if self._fresh:
            self._fresh = False
            return False
        if self.max_delta_counter < E2E_P01_MAXCOUNTER:
            self.max_delta_counter += 1
        if self.no_new_or_repeated_data_counter < E2E_P01_MAXCOUNTER:
            self.no_new_or_repeated_data_counter += 1
        self.status = E2E_P01STATUS_NONEWDATA
        self.counts[E2E_P01STATUS_NONEWDATA] += 1
        return True

    def _check(self, data: bytes) -> int:
        """E2E_P01Check of ``data`` with NewDataAvailable = TRUE (after the length check); returns the status.
        For a usable status the payload integer is left in ``self._v``."""
        if len(data) != self._dlc:
            self.counts[RX_BAD_LENGTH] += 1
            return RX_BAD_LENGTH
        self._fresh = True
        max_delta = self.max_delta_counter
        if max_delta < E2E_P01_MAXCOUNTER:
            max_delta += 1
        self.max_delta_counter = max_delta
        b1 = data[1]
        received = b1 & 0x0F
        crc = self._start[received]
        crc = self._crc8(crc, data, 1)
        if crc != data[0] or (b1 & self._nibble_mask) != self._nibble or received > E2E_P01_MAXCOUNTER:
            status = E2E_P01STATUS_WRONGCRC  # counter 15 is never sent: refused with the CRC failures
        elif self.wait_for_first_data:
            self.wait_for_first_data = False
            self.max_delta_counter = self.max_delta_counter_init
            self.last_valid_counter = received
            status = E2E_P01STATUS_INITIAL
        else:
            delta = received - self.last_valid_counter
            if delta < 0:
                delta += E2E_P01_MAXCOUNTER + 1
            if delta == 0:
                if self.no_new_or_repeated_data_counter < E2E_P01_MAXCOUNTER:
                    self.no_new_or_repeated_data_counter += 1
                status = E2E_P01STATUS_REPEATED
            elif delta <= max_delta:
                self.max_delta_counter = self.max_delta_counter_init
                self.last_valid_counter = received
                self.lost_data = delta - 1
                if self.no_new_or_repeated_data_counter <= self.max_no_new_or_repeated_data:
                    self.no_new_or_repeated_data_counter = 0
                    if self.sync_counter > 0:
                        self.sync_counter -= 1
                        status = E2E_P01STATUS_SYNC
                    elif delta == 1:
                        status = E2E_P01STATUS_OK
                    else:
                        status = E2E_P01STATUS_OKSOMELOST
                else:
                    self.no_new_or_repeated_data_counter = 0
                    self.sync_counter = self.sync_counter_init
                    status = E2E_P01STATUS_SYNC
            else:
                self.no_new_or_repeated_data_counter = 0
                self.sync_counter = self.sync_counter_init
                if self.sync_counter > 0:
                    self.max_delta_counter = self.max_delta_counter_init
                    self.last_valid_counter = received
                status = E2E_P01STATUS_WRONGSEQUENCE
        self.status = status
        self.counts[status] += 1
        if status == E2E_P01STATUS_OK or status == E2E_P01STATUS_OKSOMELOST or status == E2E_P01STATUS_INITIAL:
            self._v = int.from_bytes(data, "little")
        return status


def _raw(v: int, f: _Field) -> int:
    raw = (v >> f.shift) & f.mask
    return raw - (f.sign << 1) if raw & f.sign else raw


class EncoderTx(_Tx):
    """Plant side: packs EncoderAngle (pendulum angle, cart position, end-stop flag)."""

    def __init__(self, layout: FrameLayout) -> None:
        super().__init__(layout.encoder)
        self._phi, self._x, self._stop = self._f["PhiAngle"], self._f["CartPosition"], self._f["EndStop"]

    def pack(self, phi: float, x: float, end_stop: bool = False) -> bytes:
        """Payload for angle ``phi`` (rad), cart position ``x`` (m) and the end-stop flag."""
        fp, fx = self._phi, self._x
        try:  # inlined fast path of _quantise; NaN/inf fall back to it
            rp = round((phi - fp.offset) / fp.scale)
            rx = round((x - fx.offset) / fx.scale)
        except (ValueError, OverflowError):
            rp, rx = self._quantise(fp, phi), self._quantise(fx, x)
        if not fp.raw_min <= rp <= fp.raw_max:
            rp = self._quantise(fp, phi)
        if not fx.raw_min <= rx <= fx.raw_max:
            rx = self._quantise(fx, x)
        body = ((rp & fp.mask) << fp.shift) | ((rx & fx.mask) << fx.shift) | (
            (1 if end_stop else 0) << self._stop.shift)
        return self._finish(body)


class EncoderRx(P01Receiver):
    """Controller side: checks and unpacks EncoderAngle into ``.phi`` (rad), ``.x`` (m), ``.end_stop``."""

    def __init__(self, layout: FrameLayout) -> None:
        super().__init__(layout.encoder, layout.config)
        self._phi, self._x, self._stop = self._f["PhiAngle"], self._f["CartPosition"], self._f["EndStop"]
        self.phi = 0.0
        self.x = 0.0
        self.end_stop = False

    def unpack(self, data: bytes) -> int:
        """Check ``data``; returns its status, the values are updated only when :func:`usable` says so."""
        status = self._check(data)
        if status == E2E_P01STATUS_OK or status == E2E_P01STATUS_OKSOMELOST or status == E2E_P01STATUS_INITIAL:
            v, fp, fx = self._v, self._phi, self._x
            raw = (v >> fp.shift) & fp.mask  # _raw, inline
            self.phi = (raw - (fp.sign << 1) if raw & fp.sign else raw) * fp.scale + fp.offset
            raw = (v >> fx.shift) & fx.mask
            self.x = (raw - (fx.sign << 1) if raw & fx.sign else raw) * fx.scale + fx.offset
            self.end_stop = bool((v >> self._stop.shift) & 1)
        return status


class ForceTx(_Tx):
    """Controller side: packs ForceCommand (force in N, mode :data:`MODE_RUN`, :data:`MODE_SAFE`, :data:`MODE_FAULT`)."""

    def __init__(self, layout: FrameLayout) -> None:
        super().__init__(layout.force)
        self._force, self._mode = self._f["Force"], self._f["Mode"]

    def pack(self, force: float, mode: int = MODE_RUN) -> bytes:
        """Payload commanding ``force`` (N) in ``mode``."""
        ff, fm = self._force, self._mode
        try:  # inlined fast path of _quantise; NaN/inf fall back to it
            rf = round((force - ff.offset) / ff.scale)
        except (ValueError, OverflowError):
            rf = self._quantise(ff, force)
        if not ff.raw_min <= rf <= ff.raw_max:
            rf = self._quantise(ff, force)
        rm = mode if fm.raw_min <= mode <= fm.raw_max and type(mode) is int else self._quantise(fm, mode)
        return self._finish(((rf & ff.mask) << ff.shift) | ((rm & fm.mask) << fm.shift))


class ForceRx(P01Receiver):
    """Plant side: checks and unpacks ForceCommand into ``.force`` (N) and ``.mode``."""

    def __init__(self, layout: FrameLayout) -> None:
        super().__init__(layout.force, layout.config)
        self._force, self._mode = self._f["Force"], self._f["Mode"]
        self.force = 0.0
        self.mode = MODE_SAFE

    def unpack(self, data: bytes) -> int:
        """Check ``data``; returns its status, the values are updated only when :func:`usable` says so."""
        status = self._check(data)
        if status == E2E_P01STATUS_OK or status == E2E_P01STATUS_OKSOMELOST or status == E2E_P01STATUS_INITIAL:
            v, ff, fm = self._v, self._force, self._mode
            raw = (v >> ff.shift) & ff.mask  # _raw, inline
            self.force = (raw - (ff.sign << 1) if raw & ff.sign else raw) * ff.scale + ff.offset
            raw = (v >> fm.shift) & fm.mask
            self.mode = raw - (fm.sign << 1) if raw & fm.sign else raw
        return status


_STATUS_FIELDS = (("state", "State"), ("crc_errors", "CrcErrors"), ("counter_errors", "CounterErrors"),
                  ("timeouts", "Timeouts"), ("tick_overruns", "TickOverruns"), ("trip_reason", "TripReason"))


class StatusTx(_Tx):
    """Controller side: packs ControllerStatus; counts above 255 saturate (and are counted as saturations)."""

    def __init__(self, layout: FrameLayout) -> None:
        super().__init__(layout.status)
        self._fields = tuple(self._f[sig] for _, sig in _STATUS_FIELDS)

    def pack(self, state: int, crc_errors: int = 0, counter_errors: int = 0, timeouts: int = 0,
             tick_overruns: int = 0, trip_reason: int = 0) -> bytes:
        """Payload with the controller ``state``, its fault counters and the reason of a latched trip."""
        body = 0
        for f, value in zip(self._fields, (state, crc_errors, counter_errors, timeouts, tick_overruns, trip_reason)):
            body |= (self._quantise(f, value) & f.mask) << f.shift
        return self._finish(body)


class StatusRx(P01Receiver):
    """Plant side: checks and unpacks ControllerStatus into ``.state``, ``.crc_errors``, ``.counter_errors``,
    ``.timeouts``, ``.tick_overruns``, ``.trip_reason`` (ints)."""

    def __init__(self, layout: FrameLayout) -> None:
        super().__init__(layout.status, layout.config)
        self._fields = tuple((attr, self._f[sig]) for attr, sig in _STATUS_FIELDS)
        self.state = self.crc_errors = self.counter_errors = self.timeouts = self.tick_overruns = 0
        self.trip_reason = 0

    def unpack(self, data: bytes) -> int:
        """Check ``data``; returns its status, the values are updated only when :func:`usable` says so."""
        status = self._check(data)
        if status == E2E_P01STATUS_OK or status == E2E_P01STATUS_OKSOMELOST or status == E2E_P01STATUS_INITIAL:
            for attr, f in self._fields:
                setattr(self, attr, int(round(_raw(self._v, f) * f.scale + f.offset)))
        return status


#: The network attribute that tells DBC tools (and cantools' writer) that a bus is CAN FD.
BUS_TYPE_ATTRIBUTE = "BusType"
#: Signals whose scale the codec takes from its configuration instead of the DBC, by message.
CONFIGURED_SIGNALS: dict[str, tuple[str, ...]] = {
    "EncoderAngle": ("PhiAngle", "CartPosition"),
    "ForceCommand": ("Force",),
}


def effective_database(cfg: CodecConfig | None = None) -> "cantools.database.Database":
    """The DBC as the codec applies it: the configured scales and the resulting limits written in.

    The codec keeps each signal's raw-count range from the DBC and applies ``cfg``'s scale (PhiAngle
    ``2*pi/encoder_cpr``, CartPosition ``cart_lsb_m``, Force ``force_lsb_n``), so the packaged DBC decodes a
    log correctly only at the default scales; this database decodes it at any. With ``cfg.fd`` the database is
    a CAN FD one (network attribute ``BusType`` "CAN FD") and every rig message an FD frame with bit rate switch
    (cantools writes ``VFrameFormat`` StandardCAN_FD and ``CANFD_BRS`` 1 for them).

    Parameters
    ----------
    cfg
        Codec configuration (default :class:`bus.codec.CodecConfig`); its ``dbc_path`` is the source DBC.

    Returns
    -------
    cantools.database.Database
        A fresh database (safe to modify); only the configured signals differ from the source DBC.
    """
    cfg = CodecConfig() if cfg is None else cfg
    layout = FrameLayout.load(cfg)
    by_name = {m.name: m for m in (layout.encoder, layout.force, layout.status)}
    db = load_database(cfg.dbc_path)
    for msg_name, signal_names in CONFIGURED_SIGNALS.items():
        msg = db.get_message_by_name(msg_name)
        for sig_name in signal_names:
            sig, eff = msg.get_signal_by_name(sig_name), by_name[msg_name].signals[sig_name]
            sig.scale, sig.offset = eff.scale, eff.offset
            sig.minimum, sig.maximum = eff.minimum, eff.maximum
        msg.refresh()
    if cfg.fd:
        _mark_fd(db)
    if cfg.secoc:
        _mark_secoc(db)
    return db


def secoc_data_ids(cfg: CodecConfig | None = None) -> dict[str, int]:
    """Each rig message's SecOC data ID: the DBC's ``SecOC_DataID`` where it has one, else the rig's default
    (:data:`bus.secoc.DEFAULT_DATA_IDS`)."""
    db = load_database((CodecConfig() if cfg is None else cfg).dbc_path)
    out = {}
    for name in REQUIRED:
        attr = (db.get_message_by_name(name).dbc.attributes or {}).get(SECOC_DATA_ID_ATTRIBUTE)
        value = DEFAULT_DATA_IDS[name] if attr is None else attr.value
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= 0xFFFF:
            raise BusError(f"DBC message '{name}': {SECOC_DATA_ID_ATTRIBUTE} must be a 16-bit integer, got {value!r}")
        out[name] = value
    return out


def _mark_secoc(db: "cantools.database.Database") -> None:
    """Give the rig messages of ``db`` their secured length and their ``SecOC_DataID``."""
    definitions = db.dbc.attribute_definitions
    definition = definitions.get(SECOC_DATA_ID_ATTRIBUTE)
    if definition is None:
        definition = definitions[SECOC_DATA_ID_ATTRIBUTE] = DbcAttributeDefinition(
            SECOC_DATA_ID_ATTRIBUTE, default_value=0, kind="BO_", type_name="INT", minimum=0, maximum=0xFFFF)
    for name in REQUIRED:
        msg = db.get_message_by_name(name)
        attrs = msg.dbc.attributes
        if SECOC_DATA_ID_ATTRIBUTE not in attrs:
            attrs[SECOC_DATA_ID_ATTRIBUTE] = DbcAttribute(DEFAULT_DATA_IDS[name], definition)
        msg.length = secured_length(msg.length)
        msg.refresh()


def _mark_fd(db: "cantools.database.Database") -> None:
    """Make ``db`` a CAN FD database whose rig messages are FD frames (see :func:`effective_database`)."""
    definitions, attributes = db.dbc.attribute_definitions, db.dbc.attributes
    bus_type = definitions.get(BUS_TYPE_ATTRIBUTE)
    if bus_type is None:
        bus_type = definitions[BUS_TYPE_ATTRIBUTE] = DbcAttributeDefinition(
            BUS_TYPE_ATTRIBUTE, default_value="CAN", kind=None, type_name="STRING")
    attributes[BUS_TYPE_ATTRIBUTE] = DbcAttribute("CAN FD", bus_type)
    for name in REQUIRED:
        db.get_message_by_name(name).is_fd = True


def write_effective_dbc(cfg: CodecConfig | None, path: str | Path) -> Path:
    """Write :func:`effective_database` of ``cfg`` as a DBC file to ``path`` (e.g. next to a run's CAN log).

    Raises
    ------
    BusError
        The file cannot be written.
    """
    out = Path(path)
    cfg = CodecConfig() if cfg is None else cfg
    try:
        source = Path(cfg.dbc_path if cfg.dbc_path is not None else default_dbc_path()).read_bytes()
    except OSError:
        effective_database(cfg)  # raises the BusError that names the source DBC
        raise
    try:
        text = _effective_dbc_text(cfg, source)
        # as cantools.database.dump_file writes a DBC: cp1252, Windows line endings already in the text
        with open(out, "w", encoding="cp1252", newline="", errors="replace") as f:
            f.write(text)
    except OSError as exc:
        raise BusError(f"cannot write DBC file '{out}': {exc.strerror or exc}") from exc
    return out


@functools.lru_cache(maxsize=16)
def _effective_dbc_text(cfg: CodecConfig, source: bytes) -> str:
    """The text of :func:`effective_database`, by the config and the source DBC's content (every run of a sweep
    writes the same file: cantools takes about 20 ms to read and write it)."""
    del source  # the key: a changed file is read again
    return effective_database(cfg).as_dbc_string()
