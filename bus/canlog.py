"""CAN logs the tools of the field read (Vector BLF and ASC), written through python-can's writers.

Direction convention: the log is the view of one node, ``node`` (default ``"controller"``), as if taken at its
CAN adapter. With :class:`bus.channel.Channel` feeding it, that node's own frames (ForceCommand,
ControllerStatus) are Tx, stamped at their end of frame on the wire; frames it receives (EncoderAngle) are Rx,
stamped at their delivery time; frames the channel lost on the way to it do not appear; wire bit errors appear
as error frames. In lockstep runs the timestamps are simulation time in seconds.
"""
from __future__ import annotations

from pathlib import Path

import can

from hil.errors import BusError

SUFFIXES = (".blf", ".asc")


class CanLogWriter(can.Listener):
    """Write CAN traffic to ``path``; the format follows the suffix (``.blf`` or ``.asc``).

    Parameters
    ----------
    path
        Output file, ``*.blf`` or ``*.asc``.
    node
        Node whose view the log is (see the module docstring).
    channel
        CAN channel number written for messages that carry none.

    Raises
    ------
    BusError
        Unsupported suffix or a file that cannot be created.
    """

    def __init__(self, path: str | Path, *, node: str = "controller", channel: int = 1) -> None:
        self.path = Path(path)
        self.node = node
        suffix = self.path.suffix.lower()
        if suffix not in SUFFIXES:
            raise BusError(f"CAN log '{self.path}' must end in .blf or .asc, got '{suffix or '(none)'}'")
        writer_type = can.BLFWriter if suffix == ".blf" else can.ASCWriter
        try:
            self._writer = writer_type(self.path, channel=channel)
        except OSError as exc:
            raise BusError(f"cannot create CAN log '{self.path}': {exc.strerror or exc}") from exc
        self.frames = 0
        self._closed = False

    def write(self, msg: can.Message) -> None:
        """Append one message (its ``timestamp``, ``is_rx`` and ``channel`` are written as they are)."""
        if self._closed:
            raise BusError(f"CAN log '{self.path}' is already closed")
        self._writer.on_message_received(msg)
        self.frames += 1

    def on_message_received(self, msg: can.Message) -> None:
        """python-can listener hook: same as :meth:`write`."""
        self.write(msg)

    def stop(self) -> None:
        """Flush and close the file; safe to call more than once (e.g. on Ctrl-C paths)."""
        if not self._closed:
            self._closed = True
            self._writer.stop()

    close = stop

    def __enter__(self) -> "CanLogWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
