"""The CAN channel in simulated time: arbitration, exact frame times, latency, jitter, loss, corruption and
ISO 11898-1 fault confinement.

Model
-----
* Every node has a transmit queue. Whenever the bus goes idle, the waiting frame with the lowest identifier
  wins arbitration (ties: first submitted); a frame waits while the bus is busy. A frame occupies the bus for
  :func:`bus.timing.frame_bits` (stuff bits and the 3-bit inter-frame space included) at the bitrate;
  receivers have it at the end of its EOF (the IFS excluded).
* Delivery = end of frame + ``latency_s`` + jitter, jitter uniform in ``[0, jitter_s]`` (``jitter_s`` is a
  bound, so the mean latency is ``latency_s + jitter_s / 2`` plus the frame time). Receive drivers are FIFO:
  a frame is never delivered to a node before a frame that ended on the wire earlier.
* Loss (the frame is on the wire but the receivers lose it, e.g. a driver overrun): independently with
  ``drop_rate``; and in bursts: outside a burst each frame starts one with ``burst_drop_rate``, and a burst
  drops that frame and the next ``burst_length - 1`` frames of the bus. Long-run loss fraction:
  ``b = q L / (1 - q + q L)`` from bursts (``q`` burst_drop_rate, ``L`` burst_length) plus ``(1 - b) drop_rate``.
* Wire bit errors (``bit_error_rate``, the probability that a bit on the wire is flipped, bits independent):
  a transmission attempt of ``W`` wire bits (SOF through EOF, stuff bits included, the IFS excluded) is hit
  with ``p = 1 - (1 - bit_error_rate)**W``; its first errored bit ``k`` is drawn from the exact conditional
  law ``P(k) ~ (1 - bit_error_rate)**(k - 1)``, k = 1..W. The transmitter, which monitors every bit it sends,
  sees the error at once (a bit error; in the ACK slot an ACK error) and starts its error flag at bit
  ``k + 1``; the receivers see the disturbance too and flag it. An attempt by an error-active transmitter
  costs ``k`` bits plus error flag (6), error delimiter (8) and IFS (3), ``k + 17`` bits; an error-passive
  transmitter's flag is recessive, so an error-active receiver's flag follows it (6 more bits), and the
  passive transmitter then suspends transmission for 8 bits. The frame re-enters arbitration.
* Fault confinement (ISO 11898-1, per node): a transmit error counter (TEC) and a receive error counter
  (REC). A transmitter's error adds 8 to its TEC (not for an ACK error of an error-passive transmitter that no
  error-active node answers: a node alone on the bus stays error passive); every receiver that is not
  bus-off adds 1 to its REC. A successful frame subtracts 1 from the transmitter's TEC and from each
  receiver's REC (a REC above 127 is set to 119). TEC or REC above 127: error passive; TEC above 255: bus-off.
  A bus-off node transmits, acknowledges and receives nothing: its queued frames are discarded and frames
  offered to it are refused (as a CAN driver does), until it has seen 128 occurrences of 11 consecutive
  recessive bits (the 11 recessive bits that end every frame and error frame count once, an idle bus once per
  11 bit times); then it is error active with both counters at 0. A frame no node acknowledges (every other
  node bus-off) gets an ACK error.
* Payload fault (``payload_fault_rate``): one uniformly drawn payload bit is flipped in the delivered copy;
  the frame passes CAN's CRC (as a fault inside a node would) and only the E2E CRC-8 can catch it.

Simplifications: the receivers' error flags are taken to overlap the transmitter's (superposed flags can be up
to 12 bits); a disturbance seen only by a receiver, and a flip in the arbitration field that would look like
lost arbitration, are not modelled; a receiver's error is placed where the transmitter's error flag breaks the
stuffing rule (bit ``k + 6``) or, past the CRC, the frame's fixed form.

All random outcomes of a frame are drawn from one ``random.Random(seed)`` when it is submitted, so a run is a
pure function of the seed and the submitted sequence (a frame that fails more than 32 times draws its further
attempts from a generator of its own).

Time contract: frames must be submitted in non-decreasing time, and ``pop_due(t)`` promises that nothing will
be submitted before ``t``. Transmissions that start at the current time are left open until time moves on, so
a lower-ID frame submitted at the same instant still wins arbitration. ``next_event_time(quiet_until)``
promises the same up to ``quiet_until`` without moving the time: every attempt that starts earlier is played
then, once.

Cost: every node's queue is a heap, so an event costs O(log queue); an attempt is planned once when the
caller says when it will submit next (``quiet_until``), and a look-ahead without that promise plays at most
:data:`LOOKAHEAD_BITS` bit times ahead and is undone from a journal.
"""
from __future__ import annotations

import bisect
import heapq
import itertools
import math
import os
import queue
import random
from dataclasses import dataclass
from typing import Any

import can
from can.interfaces.virtual import VirtualBus
from can.interfaces.virtual import channels_lock as virtual_channels_lock

from bus import fast
from bus.errors import BusError, ConfigError
from bus.timing import FD_LENGTHS, IFS_BITS, TAIL_BITS, _fd_wire, _stuff_bits, fd_phase_bits, frame_bits

_FD_LENGTH_SET = frozenset(FD_LENGTHS)  # the FD payload lengths, for a membership test per frame

#: Failed attempts drawn when a frame is submitted: from TEC 0, the 32nd error puts its node bus-off.
MAX_ATTEMPTS = 32
#: Bits an attempt by an error-active transmitter adds after the bit in error: error flag 6, delimiter 8, IFS 3.
ERROR_FRAME_BITS = 17
#: An error-active receiver's flag after an error-passive transmitter's recessive one.
ERROR_FLAG_BITS = 6
#: Suspend transmission of an error-passive node after it transmitted.
SUSPEND_BITS = 8
#: Bits after the CRC sequence: CRC delimiter, ACK slot, ACK delimiter, end of frame.
_TAIL_BITS = 10
PASSIVE_LIMIT = 127  # a counter above this: error passive
BUS_OFF_LIMIT = 255  # a TEC above this: bus-off
REC_MAX = 255  # the REC saturates here, as the 8-bit counters of common controllers
REC_AFTER_PASSIVE = 119  # a successful reception sets a REC above 127 to a value in 119..127
RECOVERY_OCCURRENCES = 128
RECOVERY_RUN_BITS = 11
#: How far a look-ahead without a ``quiet_until`` promise plays, in bit times.
LOOKAHEAD_BITS = 2048
NODES = ("plant", "controller")

ERROR_ACTIVE, ERROR_PASSIVE, BUS_OFF = 0, 1, 2
STATE_NAMES = ("error_active", "error_passive", "bus_off")
#: The state changes fault confinement allows (a TEC of at most 127 cannot pass 255 in one step of 8).
TRANSITIONS = ("error_active->error_passive", "error_passive->error_active", "error_passive->bus_off",
               "bus_off->error_active")

# error codes of an error frame (the numbering of Vector's CAN-Core error code, as BLF CAN_ERROR_EXT stores it)
BIT_ERROR, FORM_ERROR, STUFF_ERROR, OTHER_ERROR, CRC_ERROR, ACK_DELIMITER_ERROR = range(6)
ACK_ERROR = 7  # the transmitter saw no dominant ACK (BLF: "TX NAK")
ERROR_CODE_NAMES = {BIT_ERROR: "bit", FORM_ERROR: "form", STUFF_ERROR: "stuff", OTHER_ERROR: "other",
                    CRC_ERROR: "crc", ACK_DELIMITER_ERROR: "ack_delimiter", ACK_ERROR: "ack"}


def _rate(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:
        raise ConfigError(f"{name} must be a probability in [0, 1], got {value!r}")


@dataclass(frozen=True)
class ChannelConfig:
    """Channel model parameters (see the module docstring for the model).

    Parameters
    ----------
    bitrate
        Bus bitrate, bit/s. Classical CAN runs at most 1 Mbit/s and :func:`bus.canbus.open_bus` refuses more
        on a real interface, but the model takes any positive rate on purpose: the paper's "ideal rig" runs it
        at 100 Mbit/s to make frame times negligible.
    latency_s
        Fixed driver and processing delay added to every delivery, s.
    jitter_s
        Bound of the uniform extra delay ``[0, jitter_s]``, s.
    drop_rate
        Probability a frame is lost, independently of the others.
    burst_drop_rate
        Probability that a frame outside a burst starts a burst of ``burst_length`` lost frames.
    burst_length
        Frames per loss burst.
    bit_error_rate
        Bit error rate on the wire: probability that one bit is flipped (error frame and retransmission; an
        attempt of ``W`` bits fails with ``1 - (1 - bit_error_rate)**W``, about ``2e-5 * 110 = 0.22 %`` for
        2e-5 and a 110-bit frame).
    payload_fault_rate
        Probability a delivered frame has one payload bit flipped.
    seed
        Seed of the channel's random generator.
    fd
        CAN FD: every frame is sent as an FD frame with bit rate switch (its ESI bit says whether the
        transmitter is error passive when the attempt starts), timed by :func:`bus.timing.fd_phase_bits`.
    data_bitrate
        The FD data phase's bit rate, bit/s (with ``fd``; as ``bitrate``, any positive rate).
    """

    bitrate: int = 1_000_000
    latency_s: float = 50e-6
    jitter_s: float = 0.0
    drop_rate: float = 0.0
    burst_drop_rate: float = 0.0
    burst_length: int = 5
    bit_error_rate: float = 0.0
    payload_fault_rate: float = 0.0
    seed: int = 0
    fd: bool = False
    data_bitrate: int = 4_000_000

    def __post_init__(self) -> None:
        if isinstance(self.bitrate, bool) or not isinstance(self.bitrate, int) or self.bitrate <= 0:
            raise ConfigError(f"bitrate must be a positive integer (bit/s), got {self.bitrate!r}")
        for name in ("latency_s", "jitter_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
                    math.isfinite(value) and value >= 0):
                raise ConfigError(f"{name} must be a finite number >= 0, got {value!r}")
        for name in ("drop_rate", "burst_drop_rate", "bit_error_rate", "payload_fault_rate"):
            _rate(name, getattr(self, name))
        if isinstance(self.burst_length, bool) or not isinstance(self.burst_length, int) or self.burst_length < 1:
            raise ConfigError(f"burst_length must be an integer >= 1, got {self.burst_length!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise ConfigError(f"seed must be an integer, got {self.seed!r}")
        if not isinstance(self.fd, bool):
            raise ConfigError(f"fd must be true or false, got {self.fd!r}")
        if isinstance(self.data_bitrate, bool) or not isinstance(self.data_bitrate, int) or self.data_bitrate <= 0:
            raise ConfigError(f"data_bitrate must be a positive integer (bit/s), got {self.data_bitrate!r}")


@dataclass(slots=True)
class Delivery:
    """A frame handed to a receiving node: ``msg.timestamp`` is the delivery time."""

    msg: can.Message
    sender: str
    receiver: str
    t_submit: float
    latency: float  # delivery time - submit time, s

    @property
    def message(self) -> can.Message:
        """Same as :attr:`msg`."""
        return self.msg


_new_object = object.__new__


def _c_function(name: str) -> Any:
    """``fastbus.<name>`` (bus.fast: ``stuff_bits``, ``fd_wire``), or None where the extension is not available
    (the channel then counts with bus.timing's tables and caches the counts of repeated payloads)."""
    return getattr(fast.module(), name, None)


def data_frame(can_id: int, data: bytes, timestamp: float, *, is_rx: bool = False, fd: bool = False) -> can.Message:
    """A base-format data frame, the Message ``can.Message(...)`` would build, without its argument checks (a
    third of the cost: the rig builds two or three per millisecond); ``fd``: a CAN FD frame with bit rate
    switch. For frames that are valid by construction only: an 11-bit ID and at most 8 bytes (FD: a CAN FD
    length), as the codec's frames are."""
    m = _new_object(can.Message)
    m.timestamp = timestamp
    m.arbitration_id = can_id
    m.is_extended_id = m.is_remote_frame = m.is_error_frame = False
    m.is_fd = m.bitrate_switch = fd
    m.error_state_indicator = False
    m.is_rx = is_rx
    m.channel = None
    m.dlc = len(data)
    m.data = bytearray(data)
    return m


class BusStateChange(can.Message):
    """A CAN node's fault-confinement state change, for the CAN log (not a frame: the log writers turn it into a
    BLF CAN_DRIVER_ERROR object or an ASC comment line; MF4 has no place for it).

    Attributes
    ----------
    node
        The node whose state changed (the log's own node).
    state
        The new state: ``error_active``, ``error_passive`` or ``bus_off``.
    tec, rec
        The node's transmit and receive error counters after the change.
    """

    def __init__(self, t: float, node: str, state: str, tec: int, rec: int) -> None:
        super().__init__(timestamp=t, is_error_frame=False, is_extended_id=False, check=False)
        self.node, self.state, self.tec, self.rec = node, state, tec, rec


class ErrorFrame(can.Message):
    """An error frame as one node saw it: a python-can error-frame Message (``is_error_frame``) that carries the
    frame in error (``arbitration_id``, ``dlc``, ``data``) and what went wrong.

    Attributes
    ----------
    error_code
        :data:`BIT_ERROR`, :data:`FORM_ERROR`, :data:`STUFF_ERROR`, :data:`ACK_ERROR`, ...
    error_position
        Bit of the frame where the node detected the error, counted from SOF = 0, stuff bits included.
    sender
        Node that transmitted the frame in error (``is_rx`` is False when that is the logging node).
    attempt_bits
        Bits the failed attempt occupied the bus, from SOF to the end of the error frame's IFS.
    bitrate
        Bus bitrate, bit/s (to turn bits into time).
    attempt_s
        CAN FD: the failed attempt's duration, s (its bits before the error may be at the data bit rate); None
        for a classical frame (``attempt_bits / bitrate``).
    """

    __slots__ = ("error_code", "error_position", "sender", "attempt_bits", "bitrate", "attempt_s")

    @property
    def error_name(self) -> str:
        """``"bit"``, ``"form"``, ``"stuff"``, ``"ack"``, ..."""
        return ERROR_CODE_NAMES.get(self.error_code, "other")


def _error_frame(t: float, msg: can.Message, *, code: int, position: int, sender: str, is_rx: bool,
                 attempt_bits: int, bitrate: int, attempt_s: float | None = None) -> ErrorFrame:
    e = _new_object(ErrorFrame)
    e.timestamp = t
    e.arbitration_id = msg.arbitration_id
    e.is_remote_frame = e.error_state_indicator = False
    e.is_fd = e.bitrate_switch = msg.is_fd
    e.is_extended_id = msg.is_extended_id
    e.is_error_frame = True
    e.is_rx = is_rx
    e.channel = None
    e.dlc = msg.dlc
    e.data = bytearray(msg.data)
    e.error_code, e.error_position, e.sender = code, position, sender
    e.attempt_bits, e.bitrate, e.attempt_s = attempt_bits, bitrate, attempt_s
    return e


#: Log events buffered before they are sorted and written (bounded memory, amortised ordering).
LOG_BATCH = 2048
#: The same in real time: a few frames per write, so no tick pays for writing thousands at once.
REALTIME_LOG_BATCH = 4


class _Frame:
    """A submitted frame with its pre-drawn fate."""

    __slots__ = ("msg", "sender", "t", "key", "bits", "errors", "more", "dropped", "fault_bit", "delay",
                 "attempt", "arb", "fast", "esi")

    def __init__(self, msg: can.Message, sender: str, t: float, key: int, bits: int) -> None:
        self.msg, self.sender, self.t, self.key, self.bits = msg, sender, t, key, bits
        # CAN FD: bits up to BRS (stuff bits included) and bits of the data phase; 0 for a classical frame
        self.arb = self.fast = 0
        self.esi = False  # the ESI bit its timing counts (the transmitter error passive)
        self.errors: tuple[int, ...] = ()
        self.more = False  # every drawn attempt failed: the next ones are still to be drawn
        self.dropped = False
        self.fault_bit = -1
        self.delay = 0.0
        self.attempt = 0  # failed attempts so far


class _Node:
    """One CAN controller: its transmit queue and fault-confinement state."""

    __slots__ = ("name", "heap", "t_last", "others", "tec", "rec", "state", "ready_at", "off_runs",
                 "last_delivery", "t_state", "time_in", "tec_max", "rec_max", "tx_errors", "rx_errors",
                 "bus_off_count", "passive_count", "flushed", "refused", "transitions", "first_bus_off",
                 "hist_t", "hist_tec", "hist_rec", "hist_state")

    def __init__(self, name: str) -> None:
        self.name = name
        self.heap: list = []  # (frame key, _Frame): the lowest identifier first
        self.t_last = -math.inf  # submit time of the node's latest frame
        self.others: tuple[_Node, ...] = ()
        self.tec = self.rec = 0
        self.state = ERROR_ACTIVE
        self.ready_at = -math.inf  # suspend transmission of an error-passive transmitter ends here
        self.off_runs = 0  # bus-off: occurrences of 11 recessive bits seen before the current recessive run
        self.last_delivery = -math.inf  # FIFO receive driver
        self.t_state = 0.0
        self.time_in = [0.0, 0.0, 0.0]
        self.tec_max = self.rec_max = 0
        self.tx_errors = self.rx_errors = self.bus_off_count = self.passive_count = 0
        self.flushed = self.refused = 0
        self.transitions: dict[str, int] = {}
        self.first_bus_off: float | None = None
        self.hist_t, self.hist_tec, self.hist_rec, self.hist_state = [0.0], [0], [0], [ERROR_ACTIVE]

    def scalars(self) -> tuple:
        return (self.heap, self.tec, self.rec, self.state, self.ready_at, self.off_runs, self.last_delivery)

    def restore(self, s: tuple) -> None:
        self.heap, self.tec, self.rec, self.state, self.ready_at, self.off_runs, self.last_delivery = s


class Channel:
    """Discrete-event model of one CAN bus shared by ``nodes``.

    Parameters
    ----------
    config
        The channel model.
    log
        Optional python-can listener (e.g. :class:`bus.canlog.CanLogWriter`) fed the traffic as seen from node
        ``log.node`` (default ``"controller"``): its own frames as Tx at their end of frame on the wire, frames
        it receives as Rx at their delivery time, wire errors it sees as :class:`ErrorFrame` at the bit where
        it detected them.
    nodes
        Node names; every frame is delivered to every node but its sender (and but nodes that are bus-off).
    """

    # Slots: more than 30 instance attributes would leave CPython 3.11's shared-key instance dictionary (slower
    # attribute access on every frame); __dict__ keeps the object open to extra attributes.
    __slots__ = ("config", "nodes", "log", "_log_node", "_rng", "_bit_s", "_node", "_node_list", "_free_at",
                 "_n_off", "_pending", "_deliveries", "_log_events", "_now", "_quiet", "_seq", "_log_seq", "_log_batch",
                 "_burst_left", "_bits_cache", "_c_stuff", "_p_attempt", "_fate", "_draws", "_jitter_only", "_random",
                 "_latency", "_jitter", "_ber", "_ifs_s", "_next_time", "_journal", "frames_sent",
                 "frames_delivered", "frames_dropped", "frames_corrupted", "retransmissions", "busy_time_s",
                 "_latency_sum_s", "latency_max_s", "_fd", "_data_bit_s", "_classic_ids", "_c_fd_wire", "__dict__")

    def __init__(self, config: ChannelConfig | None = None, *, log: Any = None,
                 nodes: tuple[str, ...] = NODES) -> None:
        self.config = config = ChannelConfig() if config is None else config
        self.nodes = tuple(nodes)
        self.log = log
        self._log_node = getattr(log, "node", "controller")
        self._log_batch = LOG_BATCH
        self._rng = random.Random(config.seed)
        self._bit_s = 1.0 / config.bitrate
        self._fd = config.fd
        # base-format IDs sent as classical frames on a CAN FD bus (a restbus's classical messages); the rest FD
        self._classic_ids: frozenset[int] = frozenset()
        self._data_bit_s = 1.0 / config.data_bitrate
        self._node = {n: _Node(n) for n in self.nodes}
        self._node_list = tuple(self._node.values())
        for nd in self._node_list:
            nd.others = tuple(o for o in self._node_list if o is not nd)
        self._free_at = 0.0  # the bus is idle from here (the end of the last attempt's IFS)
        self._n_off = 0  # nodes in bus-off
        self._pending = 0  # frames in the nodes' queues
        self._deliveries: list = []  # heap of (time, seq, Delivery, first)
        self._log_events: list = []  # (time, seq, Message) not yet written to the log, in no order
        self._now = -math.inf
        self._quiet = -math.inf  # attempts starting before this are played (the caller's promise)
        self._seq = 0
        self._log_seq = 0
        self._burst_left = 0
        self._bits_cache: dict[tuple[int, bytes], int] = {}  # payloads repeat while the pendulum is still
        self._c_stuff = _c_function("stuff_bits")  # stuff-bit counts in C (bus.fast), or None: the cache above
        self._c_fd_wire = _c_function("fd_wire")  # a CAN FD frame's bit counts in C, or None: bus.timing
        self._p_attempt: dict[int, float] = {}  # frame bits -> probability that an attempt is hit
        self._fate = (config.burst_drop_rate, config.burst_length, config.drop_rate, config.latency_s,
                      config.jitter_s, config.payload_fault_rate, config.bit_error_rate)
        # a frame's fate draws nothing but its bit errors when these are all zero (and no burst is under way)
        self._draws = bool(config.burst_drop_rate or config.drop_rate or config.jitter_s or config.payload_fault_rate)
        self._jitter_only = bool(config.jitter_s) and not (config.burst_drop_rate or config.drop_rate or
                                                            config.payload_fault_rate)
        self._random = self._rng.random
        self._latency, self._jitter, self._ber = config.latency_s, config.jitter_s, config.bit_error_rate
        self._ifs_s = IFS_BITS * self._bit_s
        self._next_time: float | None = None  # next_event_time() until the state changes
        self._journal: list = []  # what a look-ahead changed: (frame, attempts) and (node, heap entry)
        self.frames_sent = 0
        self.frames_delivered = 0
        self.frames_dropped = 0
        self.frames_corrupted = 0
        self.retransmissions = 0
        self.busy_time_s = 0.0
        self._latency_sum_s = 0.0  # of the delivered frames (no list per frame: memory stays flat in long runs)
        self.latency_max_s = 0.0

    def attach_log(self, log: Any, *, batch: int = LOG_BATCH) -> None:
        """Start feeding ``log`` (a python-can listener) the traffic, as the ``log`` argument does, sorted and
        written every ``batch`` events (:data:`LOG_BATCH`; :data:`REALTIME_LOG_BATCH` on a wall-clock loop).

        A log with a ``write_many(messages)`` method (:class:`bus.canlog.CanLogWriter`,
        :class:`hil.realtime.writer.LogWriterProcess`) gets each batch in one call; any other listener one
        ``on_message_received`` call per message."""
        self.log = log
        self._log_node = getattr(log, "node", "controller")
        self._log_batch = int(batch)

    # -- submitting ------------------------------------------------------------------------------------------
    def submit(self, t: float, msg: can.Message, sender: str) -> None:
        """Queue ``msg`` for transmission by node ``sender`` at simulated time ``t`` (s).

        The channel takes the Message over (a transceiver's mailbox): it is delivered as the first receiver's
        copy, with the delivery timestamp, so the sender must not reuse it. A bus-off node refuses the frame
        (counted as dropped).
        """
        node = self._node.get(sender)
        if node is None:
            raise BusError(f"unknown CAN node '{sender}' (nodes: {', '.join(self.nodes)})")
        if t < self._now or t < self._quiet:
            raise BusError(f"frame submitted at t={t!r} s, before the channel time {max(self._now, self._quiet)!r} s")
        if self._pending and t > self._quiet:  # (up to the promised time the attempts are played already)
            self._run(t, True)
        self._now = t
        self._next_time = None
        self.frames_sent += 1
        if node.state == BUS_OFF and not self._recovered(node, t):
            node.refused += 1
            self.frames_dropped += 1
            return
        self._seq = seq = self._seq + 1
        can_id, data = msg.arbitration_id, msg.data
        n = len(data)
        # on a CAN FD bus a frame is an FD frame, unless its ID is one of the classical ones or it is an extended
        # frame that is not marked FD (a restbus's classical messages; FD frames with extended IDs are not modelled)
        fd = self._fd and can_id not in self._classic_ids and not (msg.is_extended_id and not msg.is_fd)
        if fd:
            if msg.is_extended_id:
                raise BusError(f"CAN FD frames with an extended identifier are not modelled, got {can_id:#x}")
            msg.is_fd = msg.bitrate_switch = True
            c_fd = self._c_fd_wire
            if c_fd is not None and 0 <= can_id <= 0x7FF and n in _FD_LENGTH_SET:  # _fd_bits, inline: every frame
                bits, fd_arb, fast = c_fd(can_id, data, True, False)
            else:
                bits, fd_arb, fast = self._fd_bits(can_id, data, False)
        elif msg.is_extended_id or not (0 <= can_id <= 0x7FF and n <= 8):
            bits = frame_bits(can_id, data, extended=msg.is_extended_id)  # raises the BusError that names the field
        elif self._c_stuff is not None:  # frame_bits, its argument check and sum inline; stuff bits in C
            bits = 34 + 8 * n + self._c_stuff(can_id, data) + TAIL_BITS + IFS_BITS
        elif (bits := self._bits_cache.get(key := (can_id, bytes(data)))) is None:  # in Python, cached
            cache = self._bits_cache
            if len(cache) >= 4096:
                cache.clear()
            bits = cache[key] = 34 + 8 * n + _stuff_bits(can_id, data) + TAIL_BITS + IFS_BITS
        # arbitration: lowest ID (base frames: the 11 bits; an extended frame after a base one of its 11 base bits,
        # then by its 18 extension bits), then first submitted
        arb = ((can_id >> 18) << 20 | 0xC0000 | can_id & 0x3FFFF) if msg.is_extended_id else can_id << 20
        f = _Frame(msg, sender, t, (arb << 40) | seq, bits)
        if fd:
            f.arb, f.fast = fd_arb, fast
        # the frame's fate, drawn in a fixed order
        if self._jitter_only:  # the block below for jitter alone: one draw
            f.delay = self._latency + self._random() * self._jitter
        elif self._draws or self._burst_left:
            burst_rate, burst_length, drop_rate, latency, jitter, fault_rate, _ = self._fate
            rnd = self._rng.random
            if self._burst_left > 0:
                self._burst_left -= 1
                f.dropped = True
            elif burst_rate and rnd() < burst_rate:
                self._burst_left = burst_length - 1
                f.dropped = True
            if drop_rate and rnd() < drop_rate:
                f.dropped = True
            f.delay = latency + (rnd() * jitter if jitter else 0.0)
            if fault_rate and f.msg.dlc and rnd() < fault_rate:
                f.fault_bit = self._rng.randrange(8 * f.msg.dlc)
        else:  # a clean channel draws nothing but the bit errors
            f.delay = self._latency + 0.0
        ber = self._ber
        if ber:
            rnd = self._rng.random
            p_attempt = self._p_attempt.get(bits)
            if p_attempt is None:
                p_attempt = self._p_attempt[bits] = 1.0 - (1.0 - ber) ** (bits - IFS_BITS)
            if rnd() < p_attempt:  # the first draw of _draw_errors, inline: most frames go through
                f.errors = self._draw_errors(self._rng, bits - IFS_BITS, hit=True)
                f.more = len(f.errors) == MAX_ATTEMPTS
        heapq.heappush(node.heap, (f.key, f))
        node.t_last = t
        self._pending += 1

    def _fd_bits(self, can_id: int, data: bytes, esi: bool) -> tuple[int, int, int]:
        """(bits with the IFS, bits through BRS, data-phase bits) of an FD frame (:func:`bus.timing._fd_wire`),
        counted in C where the bus extension is built, else cached by payload as the classical counts are."""
        c_fd = self._c_fd_wire
        if c_fd is not None and 0 <= can_id <= 0x7FF and len(data) in _FD_LENGTH_SET:
            return c_fd(can_id, data, True, esi)
        key = (can_id, bytes(data), esi)
        wire = self._bits_cache.get(key)
        if wire is None:
            if not (0 <= can_id <= 0x7FF and len(data) in FD_LENGTHS):
                fd_phase_bits(can_id, data)  # raises the BusError that names the field
            if len(self._bits_cache) >= 4096:
                self._bits_cache.clear()
            wire = self._bits_cache[key] = _fd_wire(can_id, data, True, esi)
        return wire

    def _fd_esi(self, f: _Frame, esi: bool) -> None:
        """Time ``f`` with the ESI bit ``esi`` (the transmitter's state when an attempt starts): the bit takes
        part in the stuffing. A drawn error past the frame's new end moves to its last bit."""
        f.bits, f.arb, f.fast = self._fd_bits(f.msg.arbitration_id, f.msg.data, esi)
        f.esi = esi
        wire = f.bits - IFS_BITS
        f.errors = tuple(k if k <= wire else wire for k in f.errors)

    def _fd_time(self, f: _Frame, k: int) -> float:
        """Time from the start of FD frame ``f`` to the end of its bit ``k`` (1-based): bits through BRS at the
        nominal rate, then the data phase (through the CRC delimiter) at the data rate, then nominal again."""
        arb, fast = f.arb, f.fast
        if k <= arb:
            return k * self._bit_s
        if k <= arb + fast:
            return arb * self._bit_s + (k - arb) * self._data_bit_s
        return (k - fast) * self._bit_s + fast * self._data_bit_s

    def _draw_errors(self, rng: random.Random, wire_bits: int, hit: bool = False) -> tuple[int, ...]:
        """First errored bit of each failed attempt before the first clean one, at most :data:`MAX_ATTEMPTS`
        (``hit``: the first attempt is known to fail, its draw was made)."""
        ber = self.config.bit_error_rate
        p_attempt = 1.0 - (1.0 - ber) ** wire_bits
        rnd = rng.random
        errors = []
        while len(errors) < MAX_ATTEMPTS and (hit or rnd() < p_attempt):
            hit = False
            # inverse CDF of the truncated geometric law, P(K <= k) = (1 - (1 - ber)**k) / p_attempt
            if ber >= 1.0:
                errors.append(1)
                continue
            k = math.ceil(math.log1p(-rnd() * p_attempt) / math.log1p(-ber))
            errors.append(min(max(k, 1), wire_bits))
        return tuple(errors)

    def _more_errors(self, f: _Frame) -> None:
        """A frame that failed all its drawn attempts (its node recovered in between): draw the next ones from a
        generator of its own, so that a look-ahead and the committed plan agree."""
        frame = f.msg.arbitration_id << 40 | f.key & 0xFFFFFFFFFF  # the ID and the submission's number
        rng = random.Random(f"{self.config.seed}/{frame}/{len(f.errors)}")
        more = self._draw_errors(rng, f.bits - IFS_BITS)
        f.errors, f.more = f.errors + more, len(more) == MAX_ATTEMPTS

    # -- fault confinement -----------------------------------------------------------------------------------
    def _recovery_time(self, nd: _Node) -> float:
        """When bus-off node ``nd`` completes its 128 x 11 recessive bits if the bus stays idle from now on."""
        return self._free_at + RECOVERY_RUN_BITS * (RECOVERY_OCCURRENCES - 1 - nd.off_runs) * self._bit_s

    def _recovered(self, nd: _Node, t: float) -> bool:
        """Bring bus-off node ``nd`` up to time ``t`` of an idle bus; True if it has recovered by then."""
        t_rec = self._recovery_time(nd)
        if t < t_rec:
            return False
        self._set(nd, 0, 0, t_rec, True)
        return True

    def _runs_until(self, start: float, commit: bool) -> None:
        """The bus was idle from ``_free_at`` to ``start``: bus-off nodes count that recessive run."""
        for nd in self._node_list:
            if nd.state == BUS_OFF:
                t_rec = self._recovery_time(nd)
                if start >= t_rec:
                    self._set(nd, 0, 0, t_rec, commit)
                else:
                    gap_bits = (start - self._free_at) * self.config.bitrate
                    nd.off_runs += 1 + int(gap_bits // RECOVERY_RUN_BITS)

    def _set(self, nd: _Node, tec: int, rec: int, t: float, commit: bool) -> None:
        """New counters of ``nd`` at time ``t``, and the state they give."""
        if nd.state == BUS_OFF:
            state = BUS_OFF if tec else ERROR_ACTIVE  # only recovery (both counters reset) leaves bus-off
        elif tec > BUS_OFF_LIMIT:
            state = BUS_OFF
        elif tec > PASSIVE_LIMIT or rec > PASSIVE_LIMIT:
            state = ERROR_PASSIVE
        else:
            state = ERROR_ACTIVE
        old = nd.state
        if state == old and tec == nd.tec and rec == nd.rec:
            return  # e.g. a REC saturated at 255, a TEC held by the ACK-error exception
        nd.tec, nd.rec = tec, rec
        if state != old:
            nd.state = state
            if state == BUS_OFF:
                nd.off_runs = 0
                nd.ready_at = -math.inf
                self._n_off += 1
                flushed = len(nd.heap)
                self._pending -= flushed
                nd.heap = []  # a bus-off controller's transmit requests are cancelled
                if commit:
                    nd.flushed += flushed
                    self.frames_dropped += flushed
                    nd.bus_off_count += 1
                    if nd.first_bus_off is None:
                        nd.first_bus_off = t
            elif old == BUS_OFF:
                self._n_off -= 1
        if commit:
            if tec > nd.tec_max:
                nd.tec_max = tec
            if rec > nd.rec_max:
                nd.rec_max = rec
            if state != old:
                nd.time_in[old] += t - nd.t_state
                nd.t_state = t
                name = f"{STATE_NAMES[old]}->{STATE_NAMES[state]}"
                nd.transitions[name] = nd.transitions.get(name, 0) + 1
                if self.log is not None and nd.name == self._log_node:  # the log's own node: its states too
                    self._log_events.append((t, self._next_log_seq(),
                                             BusStateChange(t, nd.name, STATE_NAMES[state], tec, rec)))
                if state == ERROR_PASSIVE:
                    nd.passive_count += 1
            nd.hist_t.append(t)
            nd.hist_tec.append(tec)
            nd.hist_rec.append(rec)
            nd.hist_state.append(state)

    # -- the planner: the one computation of attempts, outcomes and delivery times ---------------------------
    def _run(self, limit: float, commit: bool, horizon: float = math.inf) -> float:
        """Play the bus attempts that start before ``limit``; returns the earliest delivery time they produce.

        Each turn is one attempt on the wire: :meth:`_arbitrate` picks the frame and its start,
        :meth:`_outcome` says at which bit it fails (if it does) and who listens, then :meth:`_attempt_failed`
        or :meth:`_transmitted` apply it.

        With ``commit`` the outcomes are final (counters, statistics, deliveries, log). Without, the caller has
        saved the state (:meth:`_look_ahead`): the limit then shrinks to the earliest delivery found (nothing
        starting later can be delivered earlier), play stops at ``horizon`` (the returned time is then a bound:
        nothing is delivered before it), and ``journal`` lists what to undo.
        """
        earliest = math.inf
        journal = self._journal
        while self._pending:
            start, win = self._arbitrate()
            if start >= limit or (not commit and (start >= earliest or start >= horizon)):
                if not commit and start >= horizon and start < earliest:
                    earliest = start
                break
            if self._n_off:
                self._runs_until(start, commit)
            f = win.heap[0][1]
            if f.fast and (win.state == ERROR_PASSIVE) is not f.esi:
                self._fd_esi(f, not f.esi)
            if f.errors or self._n_off or not win.others:  # this attempt may fail (most frames have no errors)
                k, ack_slot, receivers = self._outcome(f, win)
                if k:
                    self._attempt_failed(f, win, receivers, start, k, ack_slot, commit)
                    if not commit:
                        journal.append((f, f.attempt))
                    f.attempt += 1
                    continue
            else:  # no drawn error, every other node listening: the attempt goes through
                receivers = win.others
            t_first = self._transmitted(f, win, receivers, start, commit)
            if t_first < earliest:
                earliest = t_first
        return earliest

    def _arbitrate(self) -> tuple[float, _Node | None]:
        """The next attempt: its start and the node that wins the bus (whose head frame goes on the wire).

        A node can start at the end of the bus's last attempt, once its frame is submitted and once an
        error-passive node's suspend-transmission time is over; of those starting first, the lowest frame key
        (identifier, then submit order) wins arbitration. ``(inf, None)`` when no node has a frame."""
        free_at = self._free_at
        start, win, wkey = math.inf, None, 0
        for nd in self._node_list:
            h = nd.heap
            if h:
                s = free_at
                if nd.t_last > s:
                    s = nd.t_last
                if nd.ready_at > s:
                    s = nd.ready_at
                if s < start or (s == start and h[0][0] < wkey):
                    start, wkey, win = s, h[0][0], nd
        return start, win

    def _outcome(self, f: _Frame, tx: _Node) -> tuple[int, int, Any]:
        """How the next attempt of ``f`` by ``tx`` ends: ``(k, ack_slot, receivers)``.

        ``k`` is the attempt's first errored bit (1-based), 0 for a clean attempt; a frame nobody is there to
        acknowledge fails at its ACK slot. ``ack_slot`` (the bit of the ACK slot) is set when the attempt fails
        or has no receivers, else 0. ``receivers`` are the nodes that are not bus-off but the sender."""
        n = f.attempt
        k = 0
        if f.errors:  # most frames have no drawn errors
            if f.more and n >= len(f.errors):
                self._more_errors(f)
            k = f.errors[n] if n < len(f.errors) else 0
        receivers = [o for o in tx.others if o.state != BUS_OFF] if self._n_off else tx.others
        ack_slot = 0
        if k or not receivers:
            ack_slot = f.bits - IFS_BITS - 8  # SOF through the ACK slot
            if not receivers and (k == 0 or k > ack_slot):
                k = ack_slot  # nobody acknowledges
        return k, ack_slot, receivers

    def _transmitted(self, f: _Frame, tx: _Node, receivers: Any, start: float, commit: bool) -> float:
        """A clean attempt of ``f`` by ``tx`` from ``start``: the frame is on the wire to its end. Counters,
        the log's Tx copy, then the receivers' delivery times (FIFO per receiver); returns the earliest of
        those (inf for a frame the channel drops). With ``commit`` the deliveries are queued."""
        bit_s = self._bit_s
        entry = heapq.heappop(tx.heap)
        self._pending -= 1
        if not commit:
            self._journal.append((tx, entry))
        # (the whole frame: _fd_time(f, f.bits), inline; the same arithmetic)
        on_bus = f.bits * bit_s if not f.fast else (f.bits - f.fast) * bit_s + f.fast * self._data_bit_s
        end = start + on_bus
        eof = end - self._ifs_s
        self._free_at = end
        if tx.tec:
            self._set(tx, tx.tec - 1, tx.rec, eof, commit)
        if tx.state == ERROR_PASSIVE:
            tx.ready_at = end + SUSPEND_BITS * bit_s
        for rx in receivers:
            if rx.rec:
                self._set(rx, rx.tec, rx.rec - 1 if rx.rec <= PASSIVE_LIMIT else REC_AFTER_PASSIVE, eof, commit)
        if commit:
            self.busy_time_s += on_bus
            if self.log is not None and tx.name == self._log_node:
                self._log_seq = seq = self._log_seq + 1  # _next_log_seq(), inline
                self._log_events.append((eof, seq, data_frame(f.msg.arbitration_id, f.msg.data, eof,
                                                              fd=f.msg.is_fd)))
        if f.dropped:
            if commit:
                self.frames_dropped += 1
            return math.inf
        t_del = eof + f.delay
        earliest = math.inf
        for rx in receivers:
            t_node = rx.last_delivery if rx.last_delivery > t_del else t_del
            rx.last_delivery = t_node
            if t_node < earliest:
                earliest = t_node
        if commit:
            self._deliver(f, receivers)
        return earliest

    def _attempt_failed(self, f: _Frame, tx: _Node, receivers: list, start: float, k: int, ack_slot: int,
                        commit: bool) -> None:
        """Attempt of ``f`` by ``tx`` destroyed at its bit ``k``: error frame, counters, retransmission."""
        bit_s = self._bit_s
        passive = tx.state == ERROR_PASSIVE
        active_rx = False
        for rx in receivers:
            if rx.state == ERROR_ACTIVE:
                active_rx = True
                break
        bits = k + ERROR_FRAME_BITS + (ERROR_FLAG_BITS if passive and active_rx else 0)
        if f.fast:  # the bits up to the error at the frame's rates, the error frame at the nominal rate
            t_err = start + self._fd_time(f, k)
            end = t_err + (bits - k) * bit_s
        else:
            end = start + bits * bit_s
            t_err = start + k * bit_s
        self._free_at = end
        ack = k == ack_slot
        tec = tx.tec if (ack and passive and not active_rx) else tx.tec + 8
        self._set(tx, tec, tx.rec, t_err, commit)
        if tx.state == ERROR_PASSIVE:
            tx.ready_at = end + SUSPEND_BITS * bit_s
        for rx in receivers:
            self._set(rx, rx.tec, rx.rec + 1 if rx.rec < REC_MAX else REC_MAX, t_err, commit)
        if not commit:
            return
        self.busy_time_s += end - start
        tx.tx_errors += 1
        for rx in receivers:
            rx.rx_errors += 1
        if tx.state != BUS_OFF:
            self.retransmissions += 1
        if self.log is None:
            return
        log_node = self._log_node
        if tx.name == log_node:
            code, pos, t_log, is_rx = (ACK_ERROR if ack else BIT_ERROR), k - 1, t_err, False
        elif any(rx.name == log_node for rx in receivers):
            stuffed = ack_slot - 2  # SOF through the last CRC bit
            p = k + ERROR_FLAG_BITS
            if p <= stuffed:
                code = STUFF_ERROR
            else:  # past the CRC the error flag breaks the frame's fixed form (the ACK slot may be dominant)
                code, p = FORM_ERROR, max(k + 1, stuffed + 1)
                if p == ack_slot:
                    p += 1
            pos, t_log, is_rx = p - 1, (t_err + (p - k) * bit_s) if f.fast else start + p * bit_s, True
        else:
            return
        err = _error_frame(t_log, f.msg, code=code, position=pos, sender=f.sender, is_rx=is_rx,
                           attempt_bits=bits, bitrate=self.config.bitrate,
                           attempt_s=(end - start) if f.fast else None)
        self._log_events.append((t_log, self._next_log_seq(), err))

    def _deliver(self, f: _Frame, receivers: Any) -> None:
        data = f.msg.data
        if f.fault_bit >= 0:
            data = bytearray(data)  # the sender's frame is left as it was sent
            data[f.fault_bit >> 3] ^= 1 << (f.fault_bit & 7)
            self.frames_corrupted += 1
        first = True
        for rx in receivers:
            t_node = rx.last_delivery  # already FIFO-adjusted by the planner
            if first:  # the submitted Message itself becomes the first receiver's copy
                msg = f.msg
                msg.timestamp, msg.is_rx, msg.data = t_node, True, data
            else:
                msg = data_frame(f.msg.arbitration_id, data, t_node, is_rx=True, fd=f.msg.is_fd)
            d = _new_object(Delivery)  # Delivery(msg, f.sender, rx.name, f.t, t_node - f.t), without the call
            d.msg, d.sender, d.receiver, d.t_submit, d.latency = msg, f.sender, rx.name, f.t, t_node - f.t
            self._seq = seq = self._seq + 1
            heapq.heappush(self._deliveries, (t_node, seq, d, first))
            first = False

    def _next_log_seq(self) -> int:
        self._log_seq += 1
        return self._log_seq

    def _look_ahead(self, limit: float) -> float:
        """What :meth:`_run` would deliver first, without committing anything: played, then undone."""
        saved = (self._free_at, self._n_off, self._pending, [nd.scalars() for nd in self._node_list])
        self._journal = []
        try:
            return self._run(limit, False, self._free_at + LOOKAHEAD_BITS * self._bit_s
                             if self._free_at > self._now else self._now + LOOKAHEAD_BITS * self._bit_s)
        finally:
            self._free_at, self._n_off, self._pending, scalars = saved
            for nd, s in zip(self._node_list, scalars):
                nd.restore(s)
            for item in reversed(self._journal):
                if isinstance(item[0], _Frame):
                    item[0].attempt = item[1]
                else:
                    heapq.heappush(item[0].heap, item[1])
            self._journal = []

    # -- time advance ----------------------------------------------------------------------------------------
    def next_event_time(self, quiet_until: float | None = None) -> float:
        """Time of the next delivery (``math.inf`` if nothing is queued or in flight).

        With ``quiet_until`` the caller promises to submit nothing before that time: the attempts that start
        earlier are played for good (once). The answer is the next delivery if it comes by ``quiet_until``;
        past it, ``quiet_until`` itself while frames wait whose attempts start from then on (nothing is
        delivered earlier: ask again after the next submission). Without it, a look-ahead plays at most
        :data:`LOOKAHEAD_BITS` bit times: the answer is the next delivery, or a time before which nothing is
        delivered.
        """
        if quiet_until is not None:
            if quiet_until > self._quiet:
                if self._pending and quiet_until > self._now:
                    self._run(quiet_until, True)
                self._quiet = quiet_until
            best = self._deliveries[0][0] if self._deliveries else math.inf
            return quiet_until if self._pending and best > quiet_until > self._now else best
        if self._next_time is None:
            best = self._deliveries[0][0] if self._deliveries else math.inf
            if self._pending:
                best = min(best, self._look_ahead(best))
            self._next_time = best
        return self._next_time

    def pop_due(self, t: float) -> list[Delivery]:
        """Deliveries with delivery time <= ``t``, in delivery order; the channel time moves to ``t``."""
        if t > self._now:
            if self._pending:
                self._run(t, True)
                self._next_time = None
            self._now = t
        heap = self._deliveries
        out = []
        if heap and heap[0][0] <= t:
            self._next_time = None
            while heap and heap[0][0] <= t:
                _, _, d, first = heapq.heappop(heap)
                out.append(d)
                if first:  # count each frame once, however many receivers it has
                    self.frames_delivered += 1
                    self._latency_sum_s += d.latency
                    if d.latency > self.latency_max_s:
                        self.latency_max_s = d.latency
        if self.log is not None:
            self._write_log(t, out)
        return out

    def _write_log(self, t: float, out: list[Delivery]) -> None:
        events, node = self._log_events, self._log_node
        for d in out:
            if d.receiver == node:
                self._log_seq = seq = self._log_seq + 1  # _next_log_seq(), inline
                events.append((d.msg.timestamp, seq, d.msg))
        if len(events) >= self._log_batch:
            self._flush_log(t)

    def _flush_log(self, t: float) -> None:
        """Write the log's events up to time ``t`` in time order (then creation order); later ones wait.

        Events are kept unordered and sorted once per batch: a heap push and pop per frame cost more.
        """
        events = self._log_events
        events.sort()  # (time, sequence number, message): the numbers are unique
        n = bisect.bisect_right(events, (t, math.inf))
        many = getattr(self.log, "write_many", None)
        if many is not None:
            if n:
                many([event[2] for event in events[:n]])
        else:
            write = self.log.on_message_received
            for event in events[:n]:
                write(event[2])
        del events[:n]

    def flush_log(self) -> None:
        """Write every logged event up to the channel's time (call before closing the log)."""
        if self.log is not None:
            self._flush_log(max(self._now, self._quiet))

    # -- statistics ------------------------------------------------------------------------------------------
    def bus_load(self, elapsed_s: float) -> float:
        """Fraction of ``elapsed_s`` the bus was busy (frames, IFS and error frames)."""
        if elapsed_s <= 0:
            raise BusError(f"bus_load needs a positive elapsed time, got {elapsed_s!r}")
        return self.busy_time_s / elapsed_s

    @property
    def latency_mean_s(self) -> float:
        """Mean delivery latency (submit to delivery), s; NaN before the first delivery."""
        n = self.frames_delivered
        return self._latency_sum_s / n if n else math.nan

    def node_states(self, t_end: float) -> dict[str, dict[str, Any]]:
        """Fault confinement of every node up to ``t_end`` (s), for metrics.json: final state and counters,
        maxima, time in each state, entries into error passive and bus-off, transitions, frames lost to bus-off.
        """
        out = {}
        for nd in self._node_list:
            time_in, state, tec, rec, t_state = list(nd.time_in), nd.state, nd.tec, nd.rec, nd.t_state
            transitions = dict(nd.transitions)
            if state == BUS_OFF and t_end >= self._recovery_time(nd) >= self._free_at:
                # recovered on the idle bus since the last attempt
                t_rec = self._recovery_time(nd)
                time_in[BUS_OFF] += t_rec - t_state
                state, tec, rec, t_state = ERROR_ACTIVE, 0, 0, t_rec
                transitions["bus_off->error_active"] = transitions.get("bus_off->error_active", 0) + 1
            time_in[state] += max(0.0, t_end - t_state)
            out[nd.name] = {
                "state": STATE_NAMES[state], "tec": tec, "rec": rec,
                "tec_max": nd.tec_max, "rec_max": nd.rec_max,
                "time_error_active_s": time_in[ERROR_ACTIVE], "time_error_passive_s": time_in[ERROR_PASSIVE],
                "time_bus_off_s": time_in[BUS_OFF],
                "error_passive_count": nd.passive_count, "bus_off_count": nd.bus_off_count,
                "first_bus_off_s": nd.first_bus_off,
                "tx_errors": nd.tx_errors, "rx_errors": nd.rx_errors,
                "frames_flushed_bus_off": nd.flushed, "frames_refused_bus_off": nd.refused,
                "transitions": {name: transitions.get(name, 0) for name in TRANSITIONS},
            }
        return out

    def error_counter_history(self) -> dict[str, dict[str, list]]:
        """Every change of each node's counters and state, for plotting: ``{node: {"t": [...], "tec": [...],
        "rec": [...], "state": [...]}}``, step series (a value holds until the next entry, the first entry is
        t = 0), state codes :data:`ERROR_ACTIVE` (0), :data:`ERROR_PASSIVE` (1), :data:`BUS_OFF` (2) as in
        :data:`STATE_NAMES`. The lists are the channel's own: copy them before the channel goes on."""
        return {nd.name: {"t": nd.hist_t, "tec": nd.hist_tec, "rec": nd.hist_rec, "state": nd.hist_state}
                for nd in self._node_list}


class _LockstepVirtualBus(VirtualBus):
    """python-can's virtual bus, minus the per-receiver deep copy.

    The channel model already builds a fresh Message for every receiver, so the copy that VirtualBus.send makes
    (about half of the cost of a hop) protects nothing here; the receive path (recv, filters, timeouts) is
    python-can's own, but for a filterless poll.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        # A C-implemented SimpleQueue in place of queue.Queue: the same FIFO semantics, a third of the cost.
        with virtual_channels_lock:
            fast: queue.SimpleQueue = queue.SimpleQueue()
            self.channel[self.channel.index(self.queue)] = fast
            self.queue = fast  # type: ignore[assignment]

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if not self._open:
            self._check_if_open()
        for bus_queue in self.channel:
            if bus_queue is not self.queue:
                msg.channel = self.channel_id
                bus_queue.put_nowait(msg)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """python-can's ``recv``; a poll (``timeout=0``) without filters, the lockstep link's only call, takes
        the frame off the queue directly (the same answer, without the generic loop, clock reads and the
        per-frame debug log call)."""
        if timeout != 0 or self._filters is not None:
            return super().recv(timeout)
        if not self._open:
            self._check_if_open()
        try:
            return self.queue.get_nowait()
        except queue.Empty:
            return None


class LockstepLink:
    """The channel model in front of one python-can ``virtual`` bus per node, for lockstep runs.

    Frames are submitted to the :class:`Channel`; ``advance(t)`` puts every frame due by ``t`` on its sender's
    python-can bus, so it arrives (timestamp = delivery time) on the receiver's bus, where ``recv`` polls it.

    Parameters
    ----------
    config
        The channel model.
    channel_name
        Name of the virtual CAN channel; default unique per link, so concurrent rigs never hear each other.
    log
        Passed to :class:`Channel`.
    channel
        The channel model to use (a :class:`bus.restbus.RestbusChannel`, say) instead of a new
        :class:`Channel` of ``config`` and ``log``; its nodes must include :data:`NODES`.
    """

    _names = itertools.count(1)
    polls = False  # deliveries are scheduled: next_event_time() says when

    def __init__(self, config: ChannelConfig | None = None, *, channel_name: str | None = None,
                 log: Any = None, channel: "Channel | None" = None) -> None:
        if channel_name is None:
            channel_name = f"cartpole-hil-{os.getpid()}-{next(LockstepLink._names)}"
        self.channel_name = channel_name
        self.channel = Channel(config, log=log, nodes=NODES) if channel is None else channel
        self._buses: dict[str, can.BusABC] = {}
        try:
            for node in NODES:
                self._buses[node] = _LockstepVirtualBus(channel=channel_name, receive_own_messages=False,
                                                        preserve_timestamps=True)
        except Exception:
            self.shutdown()
            raise

    def attach_log(self, log: Any, *, batch: int = LOG_BATCH) -> None:
        """Feed ``log`` the traffic (see :meth:`Channel.attach_log`)."""
        self.channel.attach_log(log, batch=batch)

    def flush_log(self) -> None:
        """Write what the log holds up to now (see :meth:`Channel.flush_log`)."""
        self.channel.flush_log()

    def bus(self, node: str) -> can.BusABC:
        """The python-can bus of ``node`` (``"plant"`` or ``"controller"``)."""
        try:
            return self._buses[node]
        except KeyError:
            raise BusError(f"unknown CAN node '{node}' (nodes: {', '.join(NODES)})") from None

    def send(self, node: str, t: float, msg: can.Message) -> None:
        """Node ``node`` transmits ``msg`` at simulated time ``t``."""
        self.channel.submit(t, msg, node)

    def advance(self, t: float) -> list[Delivery]:
        """Carry every frame due by ``t`` across python-can: sent on its sender's bus, read back from its
        receiver's bus (FIFO, so it is the frame just sent); returns those deliveries with ``msg`` as the
        receiving bus handed it over."""
        deliveries = self.channel.pop_due(t)
        buses = self._buses
        for d in deliveries:
            buses[d.sender].send(d.msg)
            d.msg = buses[d.receiver].recv(0)
        return deliveries

    def next_event_time(self, quiet_until: float | None = None) -> float:
        """Time of the next delivery (``math.inf`` if none); see :meth:`Channel.next_event_time`."""
        return self.channel.next_event_time(quiet_until)

    def recv(self, node: str) -> can.Message | None:
        """The next frame waiting on ``node``'s bus, or ``None``."""
        return self.bus(node).recv(0)

    def shutdown(self) -> None:
        """Write what the log holds up to now, shut the python-can buses down; safe to call twice."""
        self.channel.flush_log()
        for bus in self._buses.values():
            bus.shutdown()

    def __enter__(self) -> "LockstepLink":
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()
