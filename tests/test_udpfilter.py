"""The kernel acceptance filter of python-can's udp_multicast bus (bus/udpfilter.py): what the kernel passes is
what python-can's own filter accepts (python-can's matching as the reference), datagrams it cannot read are
passed, and a node's bus on a restbus takes only the rig's frames from the kernel."""
from __future__ import annotations

import random
import time

import can
import pytest

from bus import udpfilter
from bus.canbus import UDP_MULTICAST_GROUP, set_acceptance_filters
from test_two_processes import _free_port, _multicast_works

FILTERS = [{"can_id": 0x100, "can_mask": 0x7FF, "extended": False},
           {"can_id": 0x101, "can_mask": 0x7FF, "extended": False},
           {"can_id": 0x200, "can_mask": 0x7FF},
           {"can_id": 0x05, "can_mask": 0x7FF},  # a positive fixint in msgpack
           {"can_id": 0xA0, "can_mask": 0x7F0},  # a uint8, masked: 0xA0..0xAF
           {"can_id": 0x18DA00F1, "can_mask": 0x1FFFFFFF}]  # a uint32 (extended)


@pytest.fixture()
def pair():
    port = _free_port()
    if not _multicast_works(port):
        pytest.skip("no IP multicast on this machine's loopback")
    with can.Bus(interface="udp_multicast", channel=UDP_MULTICAST_GROUP, port=port) as tx, \
            can.Bus(interface="udp_multicast", channel=UDP_MULTICAST_GROUP, port=port) as rx:
        yield tx, rx


def _drain(bus: can.BusABC) -> list[can.Message]:
    got = []
    while (msg := bus.recv(0.3)) is not None:
        got.append(msg)
    return got


def test_the_kernel_passes_what_python_cans_filter_accepts(pair):
    tx, rx = pair
    assert udpfilter.attach(rx, FILTERS)  # the kernel filter alone: python-can's own is not set on rx
    rng = random.Random(3)
    ids = [0x100, 0x101, 0x200, 0x05, 0x04, 0x7F, 0x80, 0xFF, 0xA0, 0xA3, 0xAF, 0xB0, 0x1FF, 0x7FF, 0x0,
           0x18DA00F1, 0x18DA00F2, 0xFFFF, 0x10000]
    accepted = [0x100, 0x101, 0x200, 0x05, *range(0xA0, 0xB0)]
    ids += [rng.choice(accepted) if rng.random() < 0.3 else rng.randrange(0x800) for _ in range(400)]
    sent = []
    for i, can_id in enumerate(ids):
        msg = can.Message(timestamp=time.time(), arbitration_id=can_id, data=bytes([i & 0xFF] * (i % 9)),
                          is_extended_id=can_id > 0x7FF, is_fd=i % 5 == 0)
        tx.send(msg)
        sent.append(msg)
    with can.Bus(interface="virtual", channel="udpfilter-reference") as ref:  # python-can's matching
        ref.set_filters([{k: v for k, v in f.items() if k != "extended"} for f in FILTERS])
        expect = [m.arbitration_id for m in sent if ref._matches_filters(m)]
    got = [m.arbitration_id for m in _drain(rx)]
    assert 20 < len(expect) < len(sent) / 2  # the test sends both kinds
    assert got == expect


def test_a_datagram_the_filter_cannot_read_is_passed_to_python_can(pair):
    """An integer timestamp shifts every field after it: the kernel cannot read the ID there and passes the
    datagram; python-can's own filter (set by set_acceptance_filters) still refuses it."""
    tx, rx = pair
    assert udpfilter.attach(rx, FILTERS)
    tx.send(can.Message(timestamp=0, arbitration_id=0x333, data=b"\x01", is_extended_id=False))
    assert [m.arbitration_id for m in _drain(rx)] == [0x333]
    assert set_acceptance_filters(rx, FILTERS)
    tx.send(can.Message(timestamp=0, arbitration_id=0x333, data=b"\x01", is_extended_id=False))
    tx.send(can.Message(timestamp=0, arbitration_id=0x100, data=b"\x02", is_extended_id=False))
    assert [m.arbitration_id for m in _drain(rx)] == [0x100]


def test_without_the_kernel_filter_every_frame_reaches_the_socket(pair):
    """The same traffic as a restbus makes it: python-can's filter alone hands the loop only the rig's frames,
    but every datagram is still received and unpacked in Python (counted here below python-can's filter)."""
    tx, rx = pair
    rx.set_filters(FILTERS)  # python-can's filter only
    seen = 0
    inner = rx._recv_internal

    def counting(timeout):
        nonlocal seen
        msg, filtered = inner(timeout)
        seen += msg is not None
        return msg, filtered

    rx._recv_internal = counting
    for can_id in [0x300 + k for k in range(50)] + [0x100]:
        tx.send(can.Message(timestamp=time.time(), arbitration_id=can_id, data=b"\x00", is_extended_id=False))
    assert [m.arbitration_id for m in _drain(rx)] == [0x100] and seen == 51
    seen = 0
    assert udpfilter.attach(rx, FILTERS)  # now the kernel drops the 50 before they reach the socket
    for can_id in [0x300 + k for k in range(50)] + [0x100]:
        tx.send(can.Message(timestamp=time.time(), arbitration_id=can_id, data=b"\x00", is_extended_id=False))
    assert [m.arbitration_id for m in _drain(rx)] == [0x100] and seen == 1


def test_other_interfaces_keep_python_cans_filter():
    with can.Bus(interface="virtual", channel="udpfilter-virtual") as bus:
        assert not set_acceptance_filters(bus, FILTERS)
        assert bus.filters == FILTERS
