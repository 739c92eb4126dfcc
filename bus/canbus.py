"""python-can buses for real-time runs: any interface by configuration, errors as one-line BusErrors."""
from __future__ import annotations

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
