"""Restbus simulation: every periodic message of a vehicle DBC that no real node sends, sent at its cycle time.

A HIL rig rarely has the bus to itself: on a vehicle or a bench it shares it with every other ECU, and a frame
with a lower identifier wins arbitration over the rig's. Tools such as CANoe call sending the rest of the
vehicle's traffic from its DBC *restbus simulation*; this module does it for the channel model and for a real
python-can bus.

What is sent
------------
* Every message of the DBC with a cycle time (cantools' ``cycle_time``, which reads ``GenMsgCycleTime``, or
  else a ``CycleTime`` message attribute), sent by its DBC sender node: with ``nodes`` given, only the
  messages one of those nodes sends (a message with several senders, as DBCs of several vehicle variants
  have, goes out once, from the first of its senders that is simulated); ``nodes`` empty: every sender.
  ``exclude`` leaves messages out by name or frame ID.
* Message ``m`` is released at ``offset_m + k * period_m`` (k = 0, 1, ...: each time computed from k, never
  accumulated, so it is exact to the float), ``offset_m`` 0 (``phase = "zero"``: all together at t = 0) or
  uniform in ``[0, period_m)`` (``phase = "random"``, drawn from the run's seed).
* Payload: ``zero`` (all bytes 0), ``initial`` (every signal at its ``GenSigStartValue``, raw, the rest 0) or
  ``random`` (bytes drawn per frame from the run's seed: the stuff bits vary as a live bus's do).
* Classical CAN frames, base or extended format as the DBC says. An FD message is refused by name
  (``fd_as_classic = true`` sends FD messages of at most 8 bytes as classical frames, the same schedule on a
  classical bus).

In the channel model (:class:`RestbusChannel`) each DBC sender is a CAN node of its own, with its transmit
queue (lowest identifier first) and its fault confinement; its frames arbitrate with the rig's bit for bit,
suffer the same faults and count in the bus load. The rig's nodes do not hand them to the firmware or the I/O
board (their acceptance filters pass the rig's own IDs only), the CAN log shows them as the logging node
received them. On a real bus :class:`RestbusSender` sends the same schedule paced to the wall clock from a
process of its own.
"""
from __future__ import annotations

import hashlib
import heapq
import math
import multiprocessing as mp
import os
import random
import time
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any, Iterable, Sequence

import can
import cantools
import cantools.database

from bus.channel import NODES, Channel, ChannelConfig, Delivery, data_frame
from bus.errors import ConfigError
from bus.timing import FD_LENGTHS, fd_worst_case_time_s, worst_case_bits

PAYLOADS = ("zero", "random", "initial")
PHASES = ("zero", "random")
#: Node name of messages the DBC gives no sender (the DBC's own placeholder).
NO_SENDER = "Vector__XXX"
#: Classical CAN carries at most 8 data bytes.
MAX_CLASSIC_BYTES = 8


def shipped_dbc_dir() -> Path:
    """The vehicle DBCs installed with the ``bus`` package (``bus/vehicle/``, each with its licence)."""
    return Path(str(resources.files("bus").joinpath("vehicle")))


def resolve_dbc(name: str, base: Path | None = None) -> Path:
    """A DBC path: ``name`` as a file (relative to ``base``, the scenario's folder), else a shipped DBC of that
    name (``ford_lincoln_base_pt``); ConfigError naming it otherwise."""
    path = Path(name)
    if base is not None and not path.is_absolute():
        path = base / path
    if path.is_file():
        return path.absolute()
    shipped = shipped_dbc_dir() / f"{name}.dbc"
    if shipped.is_file():
        return shipped
    names = sorted(p.stem for p in shipped_dbc_dir().glob("*.dbc"))
    raise ConfigError(f"restbus DBC '{name}' not found (a file, or a shipped DBC: {', '.join(names)})")


@dataclass(frozen=True)
class RestbusMessage:
    """One periodic message of the restbus: what the DBC says of it, and its place in the schedule."""

    name: str
    frame_id: int
    extended: bool
    sender: str
    dlc: int
    period_s: float
    initial: bytes  # the payload with every signal at its GenSigStartValue
    offset_s: float = 0.0
    fd: bool = False  # sent as a CAN FD frame (bit rate switch on): the DBC's FD messages on a CAN FD bus

    @property
    def worst_case_bits(self) -> int:
        """Frame length of a classical frame at worst-case stuffing, the inter-frame space included."""
        return worst_case_bits(self.dlc, extended=self.extended)

    def worst_case_time_s(self, bitrate: int, data_bitrate: int | None = None) -> float:
        """Transmission time at worst-case stuffing, the inter-frame space included (an FD frame at its two bit
        rates)."""
        if self.fd:
            return fd_worst_case_time_s(self.dlc, bitrate, data_bitrate or bitrate)
        return self.worst_case_bits / bitrate


@dataclass(frozen=True)
class RestbusPlan:
    """The restbus of a run: its DBC (path and sha256), the messages with their offsets, and the payload."""

    dbc: Path
    sha256: str
    messages: tuple[RestbusMessage, ...]
    payload: str
    seed: int

    @property
    def nodes(self) -> tuple[str, ...]:
        """The simulated sender nodes, in the order of their first message."""
        return tuple(dict.fromkeys(m.sender for m in self.messages))

    def offered_load(self, bitrate: int, data_bitrate: int | None = None) -> float:
        """Fraction of a ``bitrate`` bus (CAN FD frames' data phase at ``data_bitrate``) the messages need at
        worst-case stuffing."""
        return sum(m.worst_case_time_s(bitrate, data_bitrate) / m.period_s for m in self.messages)

    @property
    def classic_ids(self) -> frozenset[int]:
        """The base-format frame IDs sent as classical frames (on a CAN FD bus the channel sends the others as FD
        frames; the extended ones are classical)."""
        return frozenset(m.frame_id for m in self.messages if not m.fd and not m.extended)


def _cycle_time_ms(msg: Any) -> float | None:
    if msg.cycle_time:
        return float(msg.cycle_time)
    attrs = msg.dbc.attributes if msg.dbc is not None else {}
    attr = attrs.get("CycleTime")
    if attr is not None and isinstance(attr.value, (int, float)) and attr.value > 0:
        return float(attr.value)
    return None


def _initial_payload(msg: Any) -> bytes:
    """The payload with every signal at its raw GenSigStartValue (a multiplexed message: the multiplexer's start
    value picks the signals), placed by cantools; signals without one are 0."""
    values = {s.name: int(s.raw_initial) if s.raw_initial is not None else 0 for s in msg.signals}
    try:
        return bytes(msg.encode(values, scaling=False, padding=False, strict=False))
    except Exception:  # a value the DBC's own ranges refuse, an unused multiplexer branch: place the signals one by one
        data = 0
        for s in msg.signals:
            try:
                one = msg.encode({**dict.fromkeys(values, 0), s.name: values[s.name]}, scaling=False,
                                 padding=False, strict=False)
            except Exception:
                continue
            data |= int.from_bytes(one, "little")
        return data.to_bytes(msg.length, "little")


@lru_cache(maxsize=8)
def _parse(path: str, mtime_ns: int, size: int) -> tuple[str, tuple[str, ...], tuple[tuple, ...]]:
    """The periodic messages of a DBC (cached per file version: a vehicle DBC takes seconds to parse)."""
    raw = Path(path).read_bytes()
    digest = hashlib.sha256(raw).hexdigest()
    try:
        db = cantools.database.load_string(raw.decode("utf-8", errors="replace"), database_format="dbc",
                                           strict=False)
    except Exception as exc:  # cantools raises several parser error types
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ConfigError(f"restbus DBC '{path}' does not parse: {first}") from None
    rows = []
    for msg in db.messages:
        cycle = _cycle_time_ms(msg)
        if cycle is None:
            continue
        rows.append((msg.name, msg.frame_id, bool(msg.is_extended_frame), tuple(msg.senders or ()), msg.length,
                     cycle / 1e3, bool(msg.is_fd), _initial_payload(msg)))
    return digest, tuple(n.name for n in db.nodes), tuple(rows)


def _excluded(spec: Sequence[Any], name: str, frame_id: int) -> bool:
    return name in spec or frame_id in spec


def load_plan(dbc: str | Path, *, nodes: Sequence[str] = (), exclude: Sequence[Any] = (), payload: str = "zero",
              phase: str = "zero", seed: int = 0, fd_as_classic: bool = False, fd_bus: bool = False) -> RestbusPlan:
    """The restbus of a DBC: its periodic messages from the chosen senders, with their offsets.

    Parameters
    ----------
    dbc
        The DBC file (read with cantools, ``strict=False``: vehicle DBCs often have overlapping signals).
    nodes
        Sender nodes to simulate; empty: every sender.
    exclude
        Message names or frame IDs to leave out.
    payload, phase
        See the module docstring.
    seed
        The run's seed (random phases and payloads).
    fd_as_classic
        Send the DBC's FD messages of at most 8 bytes as classical frames (on a classical bus instead of refusing
        them).
    fd_bus
        The rig's bus is CAN FD (bus.fd): the DBC's FD messages are sent as FD frames (bit rate switch on), its
        classical ones as classical frames.

    Raises
    ------
    ConfigError
        Naming the DBC, the message or node and the value: a DBC that cannot be read or parsed, an unknown
        node, an FD message on a classical bus, a message longer than its frame format carries (an FD message
        with an extended ID on an FD bus: not modelled), an unknown ``payload`` or ``phase``.
    """
    if payload not in PAYLOADS:
        raise ConfigError(f"restbus payload must be {', '.join(PAYLOADS)}, got {payload!r}")
    if phase not in PHASES:
        raise ConfigError(f"restbus phase must be {' or '.join(PHASES)}, got {phase!r}")
    path = Path(dbc)
    try:
        st = path.stat()
    except OSError as exc:
        raise ConfigError(f"restbus DBC '{path}' cannot be read: {exc.strerror or exc}") from None
    digest, db_nodes, rows = _parse(str(path), st.st_mtime_ns, st.st_size)
    for node in nodes:
        if node not in db_nodes:
            raise ConfigError(f"restbus DBC '{path}' has no node {node!r} (its nodes: {', '.join(db_nodes)})")
    wanted = set(nodes)
    messages = []
    for name, frame_id, extended, senders, length, period, is_fd, initial in rows:
        if _excluded(exclude, name, frame_id):
            continue
        if wanted:
            sender = next((s for s in senders if s in wanted), None)
            if sender is None:
                continue
        else:
            sender = senders[0] if senders else NO_SENDER
        fd = is_fd and not (fd_as_classic and length <= MAX_CLASSIC_BYTES)
        if fd and not fd_bus:
            why = "set bus.fd = true" if length <= MAX_CLASSIC_BYTES else \
                f"{length} bytes are more than a classical frame carries: set bus.fd = true"
            raise ConfigError(
                f"restbus DBC '{path}': message {name!r} ({frame_id:#x}) is a CAN FD frame of {length} bytes and "
                f"this rig's bus is classical CAN ({why}); exclude it (restbus.exclude) or, for FD frames of at "
                f"most 8 bytes, set restbus.fd_as_classic = true")
        if fd and (extended or length not in FD_LENGTHS):
            why = "an extended ID (CAN FD frames with extended IDs are not modelled)" if extended else \
                f"{length} bytes, not a CAN FD length ({', '.join(map(str, FD_LENGTHS))})"
            raise ConfigError(f"restbus DBC '{path}': message {name!r} ({frame_id:#x}) is a CAN FD frame with "
                              f"{why}; exclude it (restbus.exclude)")
        if not fd and length > MAX_CLASSIC_BYTES:
            raise ConfigError(f"restbus DBC '{path}': message {name!r} ({frame_id:#x}) has {length} bytes, more "
                              f"than the {MAX_CLASSIC_BYTES} of a classical CAN frame; exclude it (restbus.exclude)")
        messages.append(RestbusMessage(name, frame_id, extended, sender, length, period, initial, fd=fd))
    for item in exclude:
        if not any(_excluded([item], name, fid) for name, fid, *_ in rows):
            raise ConfigError(f"restbus DBC '{path}': restbus.exclude names {item!r}, which is no periodic "
                              f"message of it (by name or frame ID)")
    # arbitration order (base before extended at the same 11 bits), so that the plan reads as the bus ranks it
    messages.sort(key=lambda m: arbitration_key(m.frame_id, m.extended))
    if phase == "random":
        rng = random.Random(f"restbus-phase/{seed}")
        messages = [_with_offset(m, rng.random() * m.period_s) for m in messages]
    return RestbusPlan(path, digest, tuple(messages), payload, seed)


def _with_offset(m: RestbusMessage, offset: float) -> RestbusMessage:
    return RestbusMessage(m.name, m.frame_id, m.extended, m.sender, m.dlc, m.period_s, m.initial, offset, m.fd)


def arbitration_key(frame_id: int, extended: bool) -> int:
    """Order of arbitration: the 11 base bits first; at equal base bits a base frame (dominant RTR, then IDE)
    beats an extended one (recessive SRR and IDE), then the 18 extension bits."""
    if extended:
        return (frame_id >> 18) << 20 | 0b11 << 18 | (frame_id & 0x3FFFF)
    return frame_id << 20


def check_collisions(plan: RestbusPlan, rig_ids: dict[str, int]) -> None:
    """Refuse a restbus message with the frame ID of one of the rig's own (two senders of one ID destroy each
    other's frames on a real bus)."""
    by_id = {can_id: name for name, can_id in rig_ids.items()}
    for m in plan.messages:
        if not m.extended and m.frame_id in by_id:
            raise ConfigError(
                f"restbus DBC '{plan.dbc}': message {m.name!r} ({m.frame_id:#x}, sent by {m.sender}) has the ID of "
                f"the rig's {by_id[m.frame_id]}; leave it out with restbus.exclude = [{m.name!r}]")


def payloads(plan: RestbusPlan) -> list[Any]:
    """Per message, its payload source: constant bytes, or a seeded generator of bytes (``random``)."""
    if plan.payload == "zero":
        return [bytes(m.dlc) for m in plan.messages]
    if plan.payload == "initial":
        return [m.initial for m in plan.messages]
    return [random.Random(f"restbus-payload/{plan.seed}/{m.name}") for m in plan.messages]


def _frame(m: RestbusMessage, source: Any, t: float) -> can.Message:
    data = source if isinstance(source, bytes) else source.randbytes(m.dlc)
    if m.extended:
        return can.Message(timestamp=t, arbitration_id=m.frame_id, is_extended_id=True, data=data, check=False)
    return data_frame(m.frame_id, data, t, fd=m.fd)


class RestbusChannel(Channel):
    """The channel model with a restbus: the plan's sender nodes beside the rig's, their frames submitted at
    their release times.

    The rig's event loop needs no hook: every call the loop makes (``submit``, ``next_event_time``, ``pop_due``)
    first submits the restbus frames released before its time (the time contract of :class:`Channel` holds,
    since the loop promises nothing before those times). ``pop_due`` returns the rig's deliveries only; the log
    node's copies of restbus frames go to the CAN log.

    Attributes
    ----------
    restbus_sent
        Frames submitted per restbus message, in plan order.
    latency_by_id
        Per rig frame ID, every delivery's latency (submission to delivery), s.
    """

    def __init__(self, config: ChannelConfig | None, plan: RestbusPlan, *, log: Any = None,
                 rig_nodes: tuple[str, ...] = NODES) -> None:
        clash = set(plan.nodes) & set(rig_nodes)
        if clash:
            raise ConfigError(f"restbus DBC '{plan.dbc}': node {sorted(clash)[0]!r} has the name of a rig node")
        super().__init__(config, log=log, nodes=tuple(rig_nodes) + plan.nodes)
        self._classic_ids = plan.classic_ids  # on a CAN FD bus, what the DBC says is classical stays so
        self.plan = plan
        self._rig_nodes = frozenset(rig_nodes)
        self._restbus_nodes = frozenset(plan.nodes)
        self._messages = plan.messages
        self._sources = payloads(plan)
        self._releases = [(m.offset_s, i, 0) for i, m in enumerate(plan.messages)]
        heapq.heapify(self._releases)
        self._next_release = self._releases[0][0] if self._releases else math.inf
        self.restbus_sent = [0] * len(plan.messages)
        self.latency_by_id: dict[int, list[float]] = {}

    def metrics(self, rig_names: dict[int, str]) -> dict[str, Any]:
        """metrics.json's ``restbus`` and ``latency_by_message`` (the rig's messages, named by ``rig_names``)."""
        return {"restbus": plan_metrics(self.plan, self.restbus_sent),
                "latency_by_message": latency_summary(self.latency_by_id, rig_names)}

    def _release(self, until: float, inclusive: bool) -> None:
        """Submit every restbus frame released before ``until`` (at ``until`` too if ``inclusive``)."""
        heap, messages, sources, sent = self._releases, self._messages, self._sources, self.restbus_sent
        submit = Channel.submit
        while heap and (heap[0][0] < until or (inclusive and heap[0][0] == until)):
            t, i, k = heap[0]
            m = messages[i]
            submit(self, t, _frame(m, sources[i], t), m.sender)
            sent[i] += 1
            heapq.heapreplace(heap, (m.offset_s + (k + 1) * m.period_s, i, k + 1))
        self._next_release = heap[0][0] if heap else math.inf

    def submit(self, t: float, msg: can.Message, sender: str) -> None:
        if self._next_release <= t:
            self._release(t, True)
        super().submit(t, msg, sender)

    def next_event_time(self, quiet_until: float | None = None) -> float:
        if quiet_until is None:
            return min(super().next_event_time(None), self._next_release)
        if self._next_release < quiet_until:
            self._release(quiet_until, False)
        return super().next_event_time(quiet_until)

    def pop_due(self, t: float) -> list[Delivery]:
        if self._next_release <= t:
            self._release(t, True)
        out = super().pop_due(t)
        rig, by_id = self._rig_nodes, self.latency_by_id
        mine = []
        for d in out:
            if d.sender in rig:
                mine.append(d)
                lat = by_id.get(d.msg.arbitration_id)
                if lat is None:
                    lat = by_id[d.msg.arbitration_id] = []
                lat.append(d.latency)
        return mine

    def _deliver(self, f: Any, receivers: Any) -> None:
        """The rig's frames to the rig's nodes; a restbus frame to the log's node only (for the CAN log)."""
        if f.sender in self._restbus_nodes:
            keep = [rx for rx in receivers if rx.name == self._log_node] if self.log is not None else []
        else:
            keep = [rx for rx in receivers if rx.name in self._rig_nodes]
        if keep:
            super()._deliver(f, keep)


def plan_metrics(plan: RestbusPlan, sent: Sequence[int]) -> dict[str, Any]:
    """metrics.json ``restbus``: the DBC, the messages and nodes simulated, the frames sent."""
    return {"dbc": plan.dbc.name, "dbc_sha256": plan.sha256, "messages": len(plan.messages),
            "nodes": list(plan.nodes), "frames_sent": int(sum(sent)),
            "frames_sent_by_message": {m.name: int(n) for m, n in zip(plan.messages, sent)}}


def latency_summary(latency_by_id: dict[int, list[float]], names: dict[int, str]) -> dict[str, Any]:
    """``{message: {mean_s, p99_s, max_s}}`` of the latencies of each named frame ID (None where none came)."""
    import numpy as np

    out: dict[str, Any] = {}
    for can_id, name in names.items():
        lat = np.asarray(latency_by_id.get(can_id, ()), dtype=float)
        out[name] = {"mean_s": float(lat.mean()), "p99_s": float(np.percentile(lat, 99)),
                     "max_s": float(lat.max()), "frames": int(lat.size)} if lat.size else \
            {"mean_s": None, "p99_s": None, "max_s": None, "frames": 0}
    return out


def release_times(m: RestbusMessage, t_end: float) -> list[float]:
    """Release times of ``m`` before ``t_end``: ``offset + k * period``."""
    n = max(0, math.ceil((t_end - m.offset_s) / m.period_s))
    return [m.offset_s + k * m.period_s for k in range(n) if m.offset_s + k * m.period_s < t_end]


# -- a real bus --------------------------------------------------------------------------------------------------

#: The restbus process's wake-up granule on a real bus: it sends every frame released since its last wake-up,
#: at most once per granule (720-900 wake-ups a second for the Ford DBC's 149 messages, against 1740 at one a
#: release; docs/restbus.md).
RELEASE_GRANULE_S = 1e-3
#: How often the restbus process looks whether it was told to stop (a multiprocessing Event's lock each time).
STOP_CHECK_S = 0.05


def _sender_main(plan: RestbusPlan, bus_args: tuple, origin: float, t_end: float, spin_s: float, ready: Any,
                 stop: Any, counts: Any, late: Any, cpus: tuple[int, ...]) -> None:
    """The restbus process: open the bus, send every release at ``origin + t`` (wall clock), count."""
    from bus.canbus import open_bus

    if cpus:
        try:
            os.sched_setaffinity(0, cpus)
        except OSError:
            pass
    interface, channel, bitrate, options = bus_args
    bus = open_bus(interface, channel, bitrate, **options)
    try:
        sources = payloads(plan)
        heap = [(m.offset_s, i, 0) for i, m in enumerate(plan.messages)]
        heapq.heapify(heap)
        origin = max(origin, time.time())  # the schedule starts once the bus is open (spawning takes a while)
        ready.set()
        late_max = 0.0
        woke = -math.inf
        check_stop = 0.0  # the stop event is looked at every STOP_CHECK_S (each look takes its lock)
        while heap:
            t, i, k = heap[0]
            if t >= t_end:
                break
            # the releases are served in granules: the process wakes at most once a RELEASE_GRANULE_S and sends
            # every frame released by then (as an ECU's task on a 1 ms tick does), not once per release time
            deadline = max(origin + t, woke + RELEASE_GRANULE_S)
            now = time.time()
            if now >= check_stop:
                if stop.is_set():
                    break
                check_stop = now + STOP_CHECK_S
            remaining = deadline - now
            if remaining > spin_s:
                time.sleep(min(remaining - spin_s, STOP_CHECK_S))
                continue
            while time.time() < deadline:
                pass
            now = woke = time.time()
            due = now - origin
            while heap and heap[0][0] <= due and heap[0][0] < t_end:
                t, i, k = heap[0]
                late_max = max(late_max, now - (origin + t))
                m = plan.messages[i]
                try:
                    bus.send(_frame(m, sources[i], time.time()))
                    counts[i] += 1
                except can.CanError:
                    pass  # a full transmit queue: the frame is lost, as an ECU's would be
                heapq.heapreplace(heap, (m.offset_s + (k + 1) * m.period_s, i, k + 1))
        late.value = late_max
    finally:
        bus.shutdown()


class RestbusSender:
    """The restbus on a real python-can bus: a process of its own sends the plan's frames at ``origin + t`` on
    the wall clock (the rig's loop pays nothing for it; on a two-core machine pin it away from the loop's CPU).

    Parameters
    ----------
    plan
        The restbus.
    bus_args
        ``(interface, channel, bitrate, options)`` of :func:`bus.canbus.open_bus`.
    t_end
        Simulated time the run ends; nothing is released from then on.
    cpus
        CPUs the process may run on (empty: the parent's affinity).
    """

    def __init__(self, plan: RestbusPlan, bus_args: tuple, *, t_end: float, spin_s: float = 0.0003,
                 cpus: Iterable[int] = ()) -> None:
        ctx = mp.get_context("spawn")
        self.plan = plan
        self._ready, self._stop = ctx.Event(), ctx.Event()
        self._counts = ctx.Array("q", len(plan.messages), lock=False)
        self._late = ctx.Value("d", 0.0, lock=False)
        self._ctx, self._args = ctx, (plan, bus_args)
        self._t_end, self._spin, self._cpus = t_end, spin_s, tuple(cpus)
        self._proc: Any = None

    def start(self, origin: float, timeout: float = 30.0) -> None:
        """Start sending with schedule time 0 at Unix time ``origin``, or when the process has opened its bus if
        that is later."""
        self._proc = self._ctx.Process(target=_sender_main, name="cartpole-hil-restbus", daemon=True,
                                       args=(*self._args, origin, self._t_end, self._spin, self._ready, self._stop,
                                             self._counts, self._late, self._cpus))
        self._proc.start()
        if not self._ready.wait(timeout):
            self.stop()
            raise ConfigError("the restbus sender did not open its CAN bus within "
                              f"{timeout:g} s")

    def stop(self) -> None:
        """Stop sending and wait for the process; safe to call twice."""
        if self._proc is None:
            return
        self._stop.set()
        self._proc.join(10.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join()
        self._proc = None

    @property
    def restbus_sent(self) -> list[int]:
        return list(self._counts)

    @property
    def late_max_s(self) -> float:
        """The latest a frame was handed to the bus after its release, s."""
        return float(self._late.value)
