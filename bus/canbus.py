"""python-can buses for real-time runs: any interface by configuration, errors as one-line BusErrors."""
from __future__ import annotations

import math
from typing import Any

import can

from hil.errors import BusError


def known_interfaces() -> list[str]:
    """Interface names python-can accepts (``virtual``, ``socketcan``, ``pcan``, ``kvaser``, ``slcan``, ...)."""
    return sorted(can.interfaces.VALID_INTERFACES)


def open_bus(interface: str, channel: str, bitrate: int | None = None, **kwargs: Any) -> can.BusABC:
    """Open a python-can bus.

    Parameters
    ----------
    interface
        python-can interface name.
    channel
        Interface channel (``"vcan0"``, ``"can0"``, ``"PCAN_USBBUS1"``, a virtual channel name, ...).
    bitrate
        Bit/s, passed to the interface when given (interfaces such as socketcan take it from the OS).
    kwargs
        Further interface options.

    Raises
    ------
    BusError
        Unknown interface, a bitrate the interface refuses, a missing device or driver.
    """
    known = known_interfaces()
    if interface not in known:
        raise BusError(f"unknown CAN interface '{interface}' (known: {', '.join(known)})")
    if bitrate is not None and (isinstance(bitrate, bool) or not isinstance(bitrate, int) or bitrate <= 0):
        raise BusError(f"CAN bitrate must be a positive integer, got {bitrate!r}")
    options = dict(kwargs)
    if bitrate is not None:
        options["bitrate"] = bitrate
    try:
        return can.Bus(interface=interface, channel=channel, **options)
    except Exception as exc:  # interfaces fail in their own ways (CanError, OSError, ImportError, NameError...)
        detail = " ".join(str(exc).split()) or type(exc).__name__
        rate = f"{bitrate} bit/s" if bitrate is not None else "default bitrate"
        raise BusError(f"cannot open CAN interface '{interface}' channel '{channel}' at {rate}: {detail}") from exc


class RealtimeLink:
    """Both nodes of an in-process real-time run on a real python-can bus (``socketcan`` ``vcan0``, ...).

    The same interface as :class:`bus.channel.LockstepLink` for the master, but the bus itself does the timing:
    ``send`` puts the frame on the wire at once, and ``advance`` collects what each node's bus has received by
    now (frames carry the interface's wall-clock timestamps). Latency is measured from the send to the
    receive timestamp; bus load is computed from the exact length of every frame seen. Loss and corruption
    are whatever the bus does: they show up as missing frames and as frames the receivers reject.
    """

    polls = True  # deliveries are not known in advance: the master polls at every event

    def __init__(self, interface: str, channel: str, bitrate: int | None = None) -> None:
        from bus.channel import NODES, Delivery

        self._delivery = Delivery
        self.nodes = NODES
        self._buses: dict[str, can.BusABC] = {}
        try:
            for node in NODES:
                self._buses[node] = open_bus(interface, channel, bitrate)
        except BaseException:
            self.shutdown()
            raise
        self.channel = _RealtimeStats(bitrate or 1_000_000)
        self._sent: dict[tuple[int, bytes], tuple[float, str]] = {}
        self._log: Any = None
        self._log_node = "controller"

    def attach_log(self, log: Any) -> None:
        """Feed ``log`` the traffic as node ``log.node`` sees it (own frames Tx, received frames Rx)."""
        self._log = log
        self._log_node = getattr(log, "node", "controller")

    def bus(self, node: str) -> can.BusABC:
        try:
            return self._buses[node]
        except KeyError:
            raise BusError(f"unknown CAN node '{node}' (nodes: {', '.join(self.nodes)})") from None

    def send(self, node: str, t: float, msg: can.Message) -> None:
        """Node ``node`` transmits ``msg`` now (``t`` is the schedule's time, kept for the latency)."""
        import time

        now = time.time()
        self._sent[(msg.arbitration_id, bytes(msg.data))] = (now, node)
        self._buses[node].send(msg)
        self.channel.frames_sent += 1
        if self._log is not None and node == self._log_node:
            self._log.on_message_received(can.Message(timestamp=now, arbitration_id=msg.arbitration_id,
                                                      is_extended_id=False, data=bytes(msg.data), is_rx=False))

    def next_event_time(self) -> float:
        return math.inf

    def advance(self, t: float) -> list[Any]:
        """Every frame the nodes' buses have received so far, as deliveries (``msg`` as the bus returned it)."""
        from bus.timing import frame_bits

        out = []
        stats = self.channel
        for node, bus in self._buses.items():
            while (msg := bus.recv(0)) is not None:
                if msg.is_error_frame:
                    continue
                sent = self._sent.pop((msg.arbitration_id, bytes(msg.data)), None)
                if sent is not None and sent[1] == node:
                    continue  # our own frame echoed back
                latency = msg.timestamp - sent[0] if sent is not None else 0.0
                out.append(self._delivery(msg, sent[1] if sent else "?", node, t - latency, latency))
                stats.on_frame(latency, frame_bits(msg.arbitration_id, bytes(msg.data)))
                if self._log is not None and node == self._log_node:
                    msg.is_rx = True
                    self._log.on_message_received(msg)
        return out

    def shutdown(self) -> None:
        for bus in self._buses.values():
            bus.shutdown()

    def __enter__(self) -> "RealtimeLink":
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()


class _RealtimeStats:
    """The channel counters the master reports, measured on a real bus."""

    frames_dropped = 0  # not observable from one end: losses show as missing frames and controller timeouts
    frames_corrupted = 0
    retransmissions = 0

    def __init__(self, bitrate: int) -> None:
        self._bit_s = 1.0 / bitrate
        self.frames_sent = 0
        self.frames_delivered = 0
        self.busy_time_s = 0.0
        self.latencies: list[float] = []

    def on_frame(self, latency: float, bits: int) -> None:
        self.frames_delivered += 1
        self.busy_time_s += bits * self._bit_s
        self.latencies.append(latency)
