"""python-can buses for real-time runs: any interface by configuration, errors as one-line BusErrors."""
from __future__ import annotations

import errno
import math
import socket
import struct
import time
from collections import deque
from typing import Any

import can

from bus import udpfilter
from bus.channel import NODES, Delivery
from bus.errors import BusError
from bus.timing import fd_frame_time_s, frame_bits

#: Classical CAN (ISO 11898-1) runs at most 1 Mbit/s (and so does a CAN FD frame's arbitration phase).
MAX_CLASSICAL_BITRATE = 1_000_000
#: The fastest CAN FD data phase of ISO 11898-2:2016 transceivers (SIC), bit/s.
MAX_FD_DATA_BITRATE = 8_000_000
#: Interfaces without a wire, where the bitrate is only a number (the lockstep channel model's "ideal rig").
UNLIMITED_INTERFACES = frozenset({"virtual"})
#: Interfaces that carry frames over the network stack, with no bitrate of their own.
NO_BITRATE_INTERFACES = frozenset({"virtual", "udp_multicast"})
#: python-can's IPv4 multicast group: udp_multicast's channel when none is given (IPv6 groups need routes
#: that a loopback-only machine may lack).
UDP_MULTICAST_GROUP = "239.74.163.2"


#: udp_multicast's reach (scenario key ``bus.multicast_scope``): ``host`` sends and joins the group on the
#: loopback interface only, ``network`` on the interface of the default route as well (python-can's own).
MULTICAST_SCOPES = ("host", "network")


def default_channel(interface: str) -> str:
    """The channel used when the configuration names none."""
    return UDP_MULTICAST_GROUP if interface == "udp_multicast" else "cartpole-hil"


def known_interfaces() -> list[str]:
    """Interface names python-can accepts (``virtual``, ``socketcan``, ``pcan``, ``kvaser``, ``slcan``, ...)."""
    return sorted(can.interfaces.VALID_INTERFACES)


def set_acceptance_filters(bus: can.BusABC, filters: list[dict[str, Any]]) -> bool:
    """``bus.set_filters(filters)``, and on python-can's ``udp_multicast`` the same ID filter in the kernel
    (:mod:`bus.udpfilter`), as SocketCAN and a CAN controller filter before the frame reaches the process.
    Returns whether a kernel filter was attached there (SocketCAN's own is python-can's ``set_filters``)."""
    bus.set_filters(filters)
    if type(bus).__name__ != "UdpMulticastBus":
        return False
    return udpfilter.attach(bus, filters)


def keep_on_host(bus: Any, group: str) -> None:
    """Keep python-can's ``udp_multicast`` bus on this machine: its datagrams leave by the loopback interface and
    it hears the group there only, not on the default route's network interface.

    python-can joins the group on the interface of the default route and sends there (with a copy looped back
    to this machine's members): every frame is then also a packet through the network device, which on a VM is
    the hypervisor's work per packet. Measured on this project's 2-core VM (docs/restbus.md): the restbus's 2700
    frames a second through the device doubled the steal on the loop's CPU and made 5.9 % of its ticks late
    against 2.8 % without them, while a process waking on the same schedule without sending, or a CPU hog, made
    no difference; on the loopback interface a real-time run over udp_multicast was 0.2 % late with or without
    the restbus. There no frame reaches the device and no other machine hears the rig's bus; another machine's
    frames to the group reach it only while a process here has joined the group on the network (Linux passes a
    group's datagrams to every socket bound to the port, IP_MULTICAST_ALL), as a ``network`` bus does.
    Raises BusError naming the group for an IPv6 group (the loopback interface carries no IPv6 multicast) or
    when the kernel refuses.
    """
    if ":" in group:
        raise BusError(f"udp_multicast group '{group}' is IPv6: the loopback interface carries no IPv6 multicast, so "
                       f"bus.multicast_scope 'host' needs an IPv4 group (default {UDP_MULTICAST_GROUP}); "
                       f"bus.multicast_scope=network sends it on the network")
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, fileno=socket.dup(bus.fileno()))  # the same socket
    packed, here = socket.inet_aton(group), socket.inet_aton("127.0.0.1")
    try:
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, here)
        try:
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, packed + here)
        except OSError as exc:
            if exc.errno != errno.EADDRINUSE:
                raise
            return  # python-can's join already chose the loopback interface (the group routed through it)
        # python-can's join, on the default route's interface
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_DROP_MEMBERSHIP, packed + struct.pack("@I", socket.INADDR_ANY))
    except OSError as exc:
        raise BusError(f"udp_multicast group '{group}': cannot keep it on this machine's loopback interface "
                       f"({exc.strerror or exc}); bus.multicast_scope=network sends it on the network") from exc
    finally:
        sock.close()


def open_bus(interface: str, channel: str, bitrate: int | None = None, *, multicast_scope: str = "host",
             **kwargs: Any) -> can.BusABC:
    """Open a python-can bus.

    Parameters
    ----------
    interface
        python-can interface name.
    channel
        Interface channel (``"vcan0"``, ``"can0"``, ``"PCAN_USBBUS1"``, a virtual channel name, ...).
    bitrate
        Bit/s, passed to the interface when given (interfaces such as socketcan take it from the OS); at most
        1 Mbit/s except on ``virtual``.
    kwargs
        Further interface options: ``fd=True`` opens a CAN FD bus (socketcan, udp_multicast, pcan, kvaser, ...;
        python-can's ``virtual`` carries FD frames either way), ``data_bitrate`` its data phase (at most
        8 Mbit/s on a real interface).
    multicast_scope
        ``udp_multicast`` only (:data:`MULTICAST_SCOPES`): ``host`` keeps the bus on this machine
        (:func:`keep_on_host`), ``network`` is python-can's own (the default route's interface, other machines).

    Raises
    ------
    BusError
        Unknown interface, a bitrate above 1 Mbit/s (data phase: 8 Mbit/s) on a real interface or one the
        interface refuses, a missing device or driver.
    """
    known = known_interfaces()
    if interface not in known:
        raise BusError(f"unknown CAN interface '{interface}' (known: {', '.join(known)})")
    if bitrate is not None and (isinstance(bitrate, bool) or not isinstance(bitrate, int) or bitrate <= 0):
        raise BusError(f"CAN bitrate must be a positive integer, got {bitrate!r}")
    if bitrate is not None and bitrate > MAX_CLASSICAL_BITRATE and interface not in UNLIMITED_INTERFACES:
        raise BusError(f"CAN interface '{interface}' channel '{channel}': bitrate {bitrate} bit/s is above the "
                       f"classical CAN maximum of 1 Mbit/s")
    data_bitrate = kwargs.get("data_bitrate")
    if data_bitrate is not None and data_bitrate > MAX_FD_DATA_BITRATE and interface not in UNLIMITED_INTERFACES:
        raise BusError(f"CAN interface '{interface}' channel '{channel}': data bitrate {data_bitrate} bit/s is "
                       f"above the CAN FD transceivers' 8 Mbit/s")
    if multicast_scope not in MULTICAST_SCOPES:
        raise BusError(f"udp_multicast scope must be one of {', '.join(MULTICAST_SCOPES)}, got {multicast_scope!r}")
    options = dict(kwargs)
    if bitrate is not None:
        options["bitrate"] = bitrate
    try:
        bus = can.Bus(interface=interface, channel=channel, **options)
    except Exception as exc:  # interfaces fail in their own ways (CanError, OSError, ImportError, NameError...)
        detail = " ".join(str(exc).split()) or type(exc).__name__
        rate = f"{bitrate} bit/s" if bitrate is not None else "default bitrate"
        raise BusError(f"cannot open CAN interface '{interface}' channel '{channel}' at {rate}: {detail}") from exc
    if interface == "udp_multicast" and multicast_scope == "host":
        try:
            keep_on_host(bus, channel)
        except BaseException:
            bus.shutdown()
            raise
    return bus


#: A received frame whose timestamp is further than this from the wall clock is not on the wall clock (some
#: adapters stamp with their own uptime): its reception time is then taken when it is read.
WALL_CLOCK_TOLERANCE_S = 1.0


def recv_until(bus: can.BusABC, deadline: float, spin_s: float) -> can.Message | None:
    """The next frame ``bus`` receives before ``deadline`` (a ``time.perf_counter()`` time), or None then.

    Blocks in the driver until ``spin_s`` before the deadline (a frame wakes it at once), then polls: a
    real-time loop waits this way to act on a frame when it arrives, not at its next tick.
    """
    remaining = deadline - time.perf_counter()
    if remaining > spin_s:
        msg = bus.recv(remaining - spin_s)
        if msg is not None:
            return msg
    while time.perf_counter() < deadline:
        msg = bus.recv(0)
        if msg is not None:
            return msg
    return None


def rx_time(msg: can.Message) -> float:
    """When ``msg`` was received, as a Unix time: its own timestamp where the interface stamps frames on the
    wall clock (virtual, udp_multicast, socketcan), else now."""
    now = time.time()
    ts = msg.timestamp
    return ts if abs(now - ts) < WALL_CLOCK_TOLERANCE_S else now


class _Sent:
    """A frame on its way: when it was sent, by whom; ``open`` until delivered to the other node or expired."""

    __slots__ = ("t", "sender", "open")

    def __init__(self, t: float, sender: str) -> None:
        self.t, self.sender, self.open = t, sender, True


class RealtimeLink:
    """Both nodes of an in-process real-time run on a real python-can bus (``socketcan`` ``vcan0``, ...).

    The same interface as :class:`bus.channel.LockstepLink` for the master, but the bus itself does the timing:
    ``send`` puts the frame on the wire at once, and ``advance`` collects what each node's bus has received by
    now (frames carry the interface's wall-clock timestamps). A received frame is matched to the oldest frame
    sent with the same ID and payload by the other node (a FIFO per ``(id, payload)``), and its latency is
    the receive timestamp minus that send time. A sent frame not received within ``expiry_s`` is counted in
    ``channel.frames_dropped`` (and forgotten, so it cannot lend its send time to a later identical frame);
    a frame received on the plant's bus is an event of its own (:meth:`wait_until`, :meth:`next_event_time`),
    so that a ForceCommand acts when it arrives;
    at :meth:`shutdown` the frames that have arrived are counted as delivered and the rest as dropped, so
    afterwards ``frames_sent == frames_delivered + frames_dropped``. Bus load is computed from the exact
    length of every frame received. Corruption is whatever the bus does: frames the receivers reject.

    Parameters
    ----------
    interface, channel, bitrate, options
        As :func:`open_bus`, for both nodes' buses.
    expiry_s
        Time after which an undelivered frame counts as lost, s.
    fd, data_bitrate
        CAN FD: the buses are opened with ``fd=True`` (and the data bit rate where the interface has a bit rate
        of its own), every frame sent is an FD frame with bit rate switch, and the bus load counts each frame's
        two phases at ``bitrate`` and ``data_bitrate``.
    """

    polls = True  # deliveries are not known in advance: the master polls at every event
    #: IDs of other senders' frames (a restbus) the log's node logs as Rx frames when it receives them.
    log_foreign: frozenset = frozenset()

    def __init__(self, interface: str, channel: str, bitrate: int | None = None, *,
                 expiry_s: float = 1.0, fd: bool = False, data_bitrate: int | None = None,
                 **options: Any) -> None:
        if isinstance(expiry_s, bool) or not isinstance(expiry_s, (int, float)) or not (
                math.isfinite(expiry_s) and expiry_s > 0):
            raise BusError(f"expiry_s must be a positive finite time, got {expiry_s!r}")
        self._delivery = Delivery
        self.nodes = NODES
        self.expiry_s = float(expiry_s)
        self._buses: dict[str, can.BusABC] = {}
        self._closed = False
        self.fd = bool(fd)
        if self.fd:
            options["fd"] = True
            if bitrate is not None and data_bitrate is not None:
                options["data_bitrate"] = data_bitrate
        try:
            for node in NODES:
                self._buses[node] = open_bus(interface, channel, bitrate, **options)
        except BaseException:
            self.shutdown()
            raise
        nominal = bitrate or 1_000_000
        self.channel = _RealtimeStats(nominal, (data_bitrate or nominal) if self.fd else None)
        self._sent: dict[tuple[int, bytes], deque[_Sent]] = {}
        self._in_flight: deque[tuple[_Sent, tuple[int, bytes]]] = deque()  # in send order, for the expiry
        self._log: Any = None
        self._log_node = "controller"
        # per node, frames received but not yet delivered (stamped with their reception time), in arrival order
        self._held: dict[str, deque[can.Message]] = {node: deque() for node in NODES}
        self._origin = math.inf  # Unix time of schedule time 0 (set_origin); until then no arrival events
        self._now = 0.0

    def set_origin(self, origin: float) -> None:
        """The Unix time of schedule time 0: arrival events are reported in schedule time from then on."""
        self._origin = float(origin)

    def wait_until(self, deadline: float, spin_s: float, recv: Any = None) -> bool:
        """Wait until ``deadline`` (``time.perf_counter()``) unless the plant's bus receives a frame first;
        True when one came (it is then the next event, at its own reception time). ``recv``: the waiting, as
        :func:`recv_until` (a loop's pacer, hil.realtime.health)."""
        msg = (recv or recv_until)(self._buses["plant"], deadline, spin_s)
        if msg is None:
            return False
        msg.timestamp = rx_time(msg)
        self._held["plant"].append(msg)
        return True

    def attach_log(self, log: Any, *, batch: int = 1) -> None:
        """Feed ``log`` the traffic as node ``log.node`` sees it (own frames Tx, received frames Rx), each frame
        as it is seen (``batch`` is the channel model's and has no use here)."""
        self._log = log
        self._log_node = getattr(log, "node", "controller")

    def flush_log(self) -> None:
        """Nothing to do: a real bus's frames are logged as they are seen."""

    def bus(self, node: str) -> can.BusABC:
        try:
            return self._buses[node]
        except KeyError:
            raise BusError(f"unknown CAN node '{node}' (nodes: {', '.join(self.nodes)})") from None

    def send(self, node: str, t: float, msg: can.Message) -> None:
        """Node ``node`` transmits ``msg`` now (``t`` is the schedule's time, kept for the latency)."""
        now = time.time()
        key = (msg.arbitration_id, bytes(msg.data))
        entry = _Sent(now, node)
        fifo = self._sent.get(key)
        if fifo is None:
            fifo = self._sent[key] = deque()
        fifo.append(entry)
        self._in_flight.append((entry, key))
        if self.fd:
            msg.is_fd = msg.bitrate_switch = True
        self._buses[node].send(msg)
        self.channel.frames_sent += 1
        if self._log is not None and node == self._log_node:
            msg.timestamp, msg.is_rx = now, False  # the frame as logged at its sender (the bus has copied it)
            self._log.on_message_received(msg)

    def next_event_time(self, quiet_until: float | None = None) -> float:
        """Schedule time of the next frame received and not yet delivered (its reception timestamp, not
        before the last event), or inf."""
        t = math.inf
        for held in self._held.values():
            if held and held[0].timestamp - self._origin < t:
                t = held[0].timestamp - self._origin
        return t if t > self._now or t == math.inf else self._now

    def _match(self, node: str, key: tuple[int, bytes]) -> _Sent | None:
        """The oldest open frame with ``key`` sent by a node other than ``node``; closed and unlinked."""
        fifo = self._sent.get(key)
        if not fifo:
            return None
        for i, entry in enumerate(fifo):
            if entry.sender != node:
                del fifo[i]
                if not fifo:
                    del self._sent[key]
                entry.open = False
                return entry
        return None

    def _expire(self, before: float) -> None:
        """Count as dropped the frames sent before ``before`` that were never delivered."""
        flight = self._in_flight
        while flight and (not flight[0][0].open or flight[0][0].t < before):
            entry, key = flight.popleft()
            if entry.open:
                entry.open = False
                fifo = self._sent[key]
                fifo.remove(entry)
                if not fifo:
                    del self._sent[key]
                self.channel.frames_dropped += 1

    def _collect(self, t: float, out: list[Any] | None) -> None:
        stats = self.channel
        until = t + self._origin + 1e-9 if out is not None else math.inf
        for node, bus in self._buses.items():
            held = self._held[node]
            while (msg := bus.recv(0)) is not None:
                msg.timestamp = rx_time(msg)
                held.append(msg)
            # a frame received after t (the loop runs late) is delivered at its own reception time, not early
            while held and held[0].timestamp <= until:
                msg = held.popleft()
                if msg.is_error_frame or not msg.is_rx:
                    continue  # error frames; our own frames echoed back
                sent = self._match(node, (msg.arbitration_id, bytes(msg.data)))
                if sent is None:  # not one of ours (another device on the bus, a restbus), or already expired
                    if (out is not None and msg.arbitration_id in self.log_foreign and self._log is not None
                            and node == self._log_node and msg.timestamp >= self._origin):
                        self._log.on_message_received(msg)
                    continue
                latency = msg.timestamp - sent.t
                stats.on_frame(msg.arbitration_id, bytes(msg.data))
                if out is None:
                    continue
                out.append(self._delivery(msg, sent.sender, node, t - latency, latency))
                if self._log is not None and node == self._log_node:
                    self._log.on_message_received(msg)

    def advance(self, t: float) -> list[Any]:
        """Every frame the nodes' buses have received so far, as deliveries (``msg`` as the bus returned it)."""
        out: list[Any] = []
        self._now = t
        self._collect(t, out)
        self._expire(time.time() - self.expiry_s)
        return out

    def shutdown(self) -> None:
        """Count what has arrived as delivered and the rest as dropped, then shut the buses down; idempotent."""
        if self._closed:
            return
        self._closed = True
        if hasattr(self, "_in_flight"):
            try:
                self._collect(0.0, None)
            finally:
                self._expire(math.inf)
        for bus in self._buses.values():
            bus.shutdown()

    def __enter__(self) -> "RealtimeLink":
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()


class _RealtimeStats:
    """The channel counters the master reports, measured on a real bus."""

    frames_corrupted = 0  # not observable here: a corrupted frame shows as one the receiver rejects
    retransmissions = 0  # done by the controllers, invisible to python-can

    def __init__(self, bitrate: int, data_bitrate: int | None = None) -> None:
        self._bit_s = 1.0 / bitrate
        self._bitrate, self._data_bitrate = bitrate, data_bitrate  # data_bitrate: CAN FD frames
        self.frames_sent = 0
        self.frames_delivered = 0
        self.frames_dropped = 0
        self.busy_time_s = 0.0  # (each frame's latency goes to the run's buffers: nothing per frame is kept here)

    def on_frame(self, can_id: int, data: bytes) -> None:
        self.frames_delivered += 1
        if self._data_bitrate is None:
            self.busy_time_s += frame_bits(can_id, data) * self._bit_s
        else:
            self.busy_time_s += fd_frame_time_s(can_id, data, self._bitrate, self._data_bitrate)
