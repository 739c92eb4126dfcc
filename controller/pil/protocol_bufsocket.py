"""pyserial URL handler ``bufsocket://HOST:PORT``: a TCP socket as a serial port, buffered and without Nagle.

pyserial's own ``socket://`` costs a ``select`` and a ``recv`` per byte and reports at most one byte waiting, and
leaves Nagle's algorithm on, so a short SLCAN line can wait for the previous one's acknowledgement: python-can's
slcan driver, which reads byte by byte, saw a p99 round trip of about 15 ms through it against under 2 ms
through this handler. Here each ``recv`` takes whatever the socket holds into a buffer that ``read`` and
``in_waiting`` serve, the socket has TCP_NODELAY, and ``close`` does not sleep. Options: ``?connect_s=S`` keeps
retrying a refused connection for S seconds (a server that is still starting, such as QEMU's serial).

Registered by adding ``controller.pil`` to ``serial.protocol_handler_packages`` (controller.pil.link does).
"""
from __future__ import annotations

import select
import socket
import time
import urllib.parse

from serial.serialutil import PortNotOpenError, SerialBase, SerialException, Timeout


class Serial(SerialBase):
    """A serial port over a buffered, no-delay TCP connection."""

    def open(self) -> None:
        if self._port is None:
            raise SerialException("Port must be configured before it can be used.")
        if self.is_open:
            raise SerialException("Port is already open.")
        host, port, connect_s = self._parse(self.portstr)
        deadline = time.monotonic() + connect_s
        while True:
            try:
                self._socket = socket.create_connection((host, port), timeout=1.0)
                break
            except OSError as exc:
                if time.monotonic() >= deadline:
                    raise SerialException(f"Could not open port {self.portstr}: {exc}") from exc
                time.sleep(0.01)
        self._socket.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._socket.setblocking(False)
        self._buf = bytearray()
        self.is_open = True

    def _reconfigure_port(self) -> None:  # nothing to configure on a socket
        pass

    @staticmethod
    def _parse(url: str) -> tuple[str, int, float]:
        parts = urllib.parse.urlsplit(url)
        if parts.scheme != "bufsocket" or not parts.hostname or parts.port is None:
            raise SerialException(f"expected bufsocket://HOST:PORT[?connect_s=S], got {url!r}")
        connect_s = 0.0
        for option, values in urllib.parse.parse_qs(parts.query, True).items():
            if option != "connect_s":
                raise SerialException(f"unknown option {option!r} in {url!r}")
            connect_s = float(values[0])
        return parts.hostname, parts.port, connect_s

    def close(self) -> None:
        if self.is_open:
            try:
                self._socket.close()
            finally:
                self._socket = None
                self.is_open = False

    def _fill(self, wait: float | None) -> None:
        """Take what the socket holds into the buffer, waiting up to ``wait`` seconds (None: forever) for it."""
        ready, _, _ = select.select([self._socket], [], [], wait)
        if not ready:
            return
        try:
            data = self._socket.recv(65536)
        except BlockingIOError:
            return
        except OSError as exc:
            raise SerialException(f"read failed: {exc}") from exc
        if not data:
            raise SerialException("socket disconnected")
        self._buf += data

    @property
    def in_waiting(self) -> int:
        if not self.is_open:
            raise PortNotOpenError()
        if not self._buf:
            self._fill(0)
        return len(self._buf)

    def read(self, size: int = 1) -> bytes:
        if not self.is_open:
            raise PortNotOpenError()
        timeout = Timeout(self._timeout)
        while len(self._buf) < size:
            left = timeout.time_left()
            self._fill(left)
            if timeout.expired():
                break
        out = bytes(self._buf[:size])
        del self._buf[:size]
        return out

    def write(self, data: bytes) -> int:
        if not self.is_open:
            raise PortNotOpenError()
        view = memoryview(bytes(data))
        timeout = Timeout(self._write_timeout)
        while view:
            try:
                n = self._socket.send(view)
            except BlockingIOError:
                n = 0
            except OSError as exc:
                raise SerialException(f"write failed: {exc}") from exc
            view = view[n:]
            if view:
                if timeout.expired():
                    raise SerialException("write timeout")
                select.select([], [self._socket], [], timeout.time_left())
        return len(data)

    def reset_input_buffer(self) -> None:
        if not self.is_open:
            raise PortNotOpenError()
        self._buf.clear()
        while True:
            ready, _, _ = select.select([self._socket], [], [], 0)
            if not ready:
                return
            try:
                if not self._socket.recv(65536):
                    return
            except BlockingIOError:
                return

    def reset_output_buffer(self) -> None:
        pass

    def fileno(self) -> int:
        return self._socket.fileno()

    def _update_rts_state(self) -> None:
        pass

    def _update_dtr_state(self) -> None:
        pass

    def _update_break_state(self) -> None:
        pass
