"""An acceptance filter in the kernel for python-can's ``udp_multicast`` bus.

A CAN controller filters frames in hardware, and SocketCAN in the kernel (python-can's ``set_filters`` hands
them to ``CAN_RAW_FILTER``), so a node that takes only a few IDs is not woken by the rest of the bus. python-can's
``udp_multicast`` filters in Python after every ``recv``: on a bus with a restbus (thousands of vehicle frames
a second) every one of them wakes the loop, is unpacked and thrown away. This module gives that socket the same
filter in the kernel, as a classic BPF socket filter (``SO_ATTACH_FILTER``): a datagram whose CAN ID no filter
accepts is dropped before it reaches the socket's queue.

The program reads python-can's own datagram (``can.interfaces.udp_multicast.utils.pack_message``, msgpack of a
map of 11 keys in a fixed order): the map header, the key ``timestamp`` and a float64 value, then the key
``arbitration_id`` and the ID as msgpack encodes a non-negative integer (positive fixint, uint8, uint16 or
uint32, big-endian). A datagram of any other shape (another python-can version, an integer timestamp) is passed
to python-can, whose own filter then decides: the kernel only drops what it has read as a frame no filter takes.
The ID test is python-can's (``can_id & can_mask == filter_id & can_mask``); the ``extended`` flag stays with
python-can's filter, which the caller sets as well (:func:`set_acceptance_filters`).
"""
from __future__ import annotations

import ctypes
import socket
import struct
from collections.abc import Iterable, Mapping
from typing import Any

#: Linux's SO_ATTACH_FILTER (asm-generic/socket.h), not in Python's socket module.
SO_ATTACH_FILTER = 26
#: The kernel's longest classic BPF program (BPF_MAXINSNS, linux/bpf_common.h).
BPF_MAXINSNS = 4096
#: The UDP header before the payload in the buffer a UDP socket's filter sees (the kernel runs the filter with
#: the buffer at the transport header).
UDP_HEADER = 8

# classic BPF (linux/filter.h)
_LD_W_ABS, _LD_H_ABS, _LD_B_ABS = 0x20, 0x28, 0x30
_JEQ_K, _JGT_K, _JA = 0x15, 0x25, 0x05
_RET_K = 0x06
_TAX, _TXA, _AND_K = 0x07, 0x87, 0x54
_ACCEPT, _DROP = 0xFFFFFFFF, 0

_TIMESTAMP_KEY = b"\xa9timestamp"  # fixstr of 9
_ID_KEY = b"\xaearbitration_id"  # fixstr of 14
_MAP_11, _FLOAT64, _UINT8, _UINT16, _UINT32 = 0x8B, 0xCB, 0xCC, 0xCD, 0xCE
#: payload offsets: map header 0, timestamp key 1..10, float64 11..19, ID key 20..34, the ID's encoding 35
_ID_AT = 1 + len(_TIMESTAMP_KEY) + 9 + len(_ID_KEY)


class _Program:
    """A BPF program built with forward jumps to labels (jt / jf are offsets from the next instruction)."""

    def __init__(self) -> None:
        self.code: list[list[Any]] = []  # [code, jt, jf, k]; jt / jf a label name or an int until resolved
        self.labels: dict[str, int] = {}

    def op(self, code: int, k: Any = 0, jt: Any = 0, jf: Any = 0) -> None:
        self.code.append([code, jt, jf, k])

    def label(self, name: str) -> None:
        self.labels[name] = len(self.code)

    def expect(self, at: int, data: bytes) -> None:
        """Unless the payload holds ``data`` at ``at``, pass the datagram to python-can."""
        i = 0
        while i < len(data):
            n = 4 if len(data) - i >= 4 else 2 if len(data) - i >= 2 else 1
            load = {4: _LD_W_ABS, 2: _LD_H_ABS, 1: _LD_B_ABS}[n]
            self.op(load, UDP_HEADER + at + i)
            self.op(_JEQ_K, int.from_bytes(data[i:i + n], "big"), 0, "pass")
            i += n

    def assemble(self) -> bytes:
        out = []
        for i, (code, jt, jf, k) in enumerate(self.code):
            if isinstance(k, str):  # BPF_JA: its offset is k
                k = self.labels[k] - i - 1
            jt = self.labels[jt] - i - 1 if isinstance(jt, str) else jt
            jf = self.labels[jf] - i - 1 if isinstance(jf, str) else jf
            if not (0 <= jt <= 255 and 0 <= jf <= 255):
                raise ValueError(f"BPF jump out of range at instruction {i}")
            out.append(struct.pack("=HBBI", code, jt, jf, k))
        return b"".join(out)


def program(filters: Iterable[Mapping[str, Any]]) -> bytes:
    """The socket filter (``struct sock_filter`` instructions) that passes python-can datagrams whose CAN ID
    one of ``filters`` (python-can's ``can_id`` / ``can_mask``) accepts, and datagrams it cannot read.

    Every conditional jump is short (BPF's are 8 bits): the shape checks jump to a ``pass`` just after them,
    and each filter is tested by four instructions that end in its own ``accept``."""
    rules = [(int(f["can_id"]) & int(f["can_mask"]), int(f["can_mask"])) for f in filters]
    if 40 + 4 * len(rules) > BPF_MAXINSNS:
        raise ValueError(f"{len(rules)} acceptance filters do not fit in a socket filter")
    p = _Program()
    p.expect(0, bytes((_MAP_11,)) + _TIMESTAMP_KEY + bytes((_FLOAT64,)))
    p.expect(1 + len(_TIMESTAMP_KEY) + 9, _ID_KEY)
    p.op(_LD_B_ABS, UDP_HEADER + _ID_AT)  # the ID's msgpack type
    p.op(_JGT_K, 0x7F, 0, "check")  # a positive fixint is the ID itself
    p.op(_JEQ_K, _UINT8, 0, "not8")
    p.op(_LD_B_ABS, UDP_HEADER + _ID_AT + 1)
    p.op(_JA, "check")
    p.label("not8")
    p.op(_JEQ_K, _UINT16, 0, "not16")
    p.op(_LD_H_ABS, UDP_HEADER + _ID_AT + 1)
    p.op(_JA, "check")
    p.label("not16")
    p.op(_JEQ_K, _UINT32, 0, "pass")
    p.op(_LD_W_ABS, UDP_HEADER + _ID_AT + 1)
    p.op(_JA, "check")
    p.label("pass")  # not a datagram this program can read: python-can's filter decides
    p.op(_RET_K, _ACCEPT)
    p.label("check")
    p.op(_TAX)
    for value, mask in rules:
        p.op(_TXA)
        p.op(_AND_K, mask)
        p.op(_JEQ_K, value, 0, 1)
        p.op(_RET_K, _ACCEPT)
    p.op(_RET_K, _DROP)
    return p.assemble()


class _SockFprog(ctypes.Structure):
    _fields_ = [("len", ctypes.c_ushort), ("filter", ctypes.c_void_p)]


def attach(bus: Any, filters: Iterable[Mapping[str, Any]]) -> bool:
    """Give ``bus`` (python-can's ``udp_multicast``) the kernel filter of :func:`program`; False where the
    socket is not one (another interface) or the kernel refuses the filter (the caller keeps python-can's)."""
    try:
        fd = bus.fileno()
    except (AttributeError, NotImplementedError, OSError):
        return False
    try:
        code = program(filters)
    except ValueError:  # too many filters for one program: python-can's filter alone
        return False
    buf = ctypes.create_string_buffer(code, len(code))
    prog = _SockFprog(len(code) // 8, ctypes.addressof(buf))
    sock = socket.socket(fileno=socket.dup(fd))  # the same socket: a filter belongs to it, not to the fd
    try:
        if sock.type != socket.SOCK_DGRAM:
            return False
        sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER, bytes(prog))
    except OSError:
        return False
    finally:
        sock.close()
    return True
