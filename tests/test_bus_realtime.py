"""RealtimeLink over python-can's virtual interface: latencies matched per frame, lost frames expired and counted."""
from __future__ import annotations

import itertools
import os
import time

import can
import pytest

from bus.canbus import RealtimeLink

_names = itertools.count()


def _link(**kwargs) -> RealtimeLink:
    return RealtimeLink("virtual", f"rt-test-{os.getpid()}-{next(_names)}", **kwargs)


def _frame(data: bytes = bytes(7)) -> can.Message:
    return can.Message(arbitration_id=0x100, data=data, is_extended_id=False)


def _lose(link: RealtimeLink, node: str) -> None:
    """Take the frame waiting on ``node``'s bus off it, as a driver overrun would."""
    assert link.bus(node).recv(1.0) is not None


def test_identical_payloads_in_flight_get_their_own_latency() -> None:
    with _link() as link:
        sends = []
        for _ in range(3):  # the same frame three times, 5 ms apart, none collected yet
            sends.append(time.time())
            link.send("plant", 0.0, _frame())
            time.sleep(5e-3)
        got = link.advance(0.0)
        assert [d.receiver for d in got] == ["controller"] * 3
        for d, t_send in zip(got, sends):  # the virtual bus stamps a frame when it is sent
            assert 0.0 <= d.latency < 2e-3
            assert d.msg.timestamp == pytest.approx(t_send, abs=2e-3)
        assert link.channel.frames_dropped == 0


def test_lost_frames_expire_and_are_counted() -> None:
    link = _link(expiry_s=0.05)
    try:
        link.send("plant", 0.0, _frame(b"\x01" * 7))
        _lose(link, "controller")
        assert link.advance(0.0) == [] and link.channel.frames_dropped == 0  # not yet: it may still come
        time.sleep(0.06)
        assert link.advance(0.0) == [] and link.channel.frames_dropped == 1
        # the same payload again: its latency is its own, not the lost frame's
        link.send("plant", 0.0, _frame(b"\x01" * 7))
        (d,) = link.advance(0.0) or [None]
        assert d is not None and 0.0 <= d.latency < 2e-3
        link.send("controller", 0.0, can.Message(arbitration_id=0x110, data=bytes(4), is_extended_id=False))
        _lose(link, "plant")
        link.send("plant", 0.0, _frame(b"\x02" * 7))  # in flight at shutdown: arrived, so delivered
    finally:
        link.shutdown()
    stats = link.channel
    assert stats.frames_dropped == 2 and stats.frames_sent == 4
    assert stats.frames_delivered + stats.frames_dropped == stats.frames_sent
    link.shutdown()  # twice is harmless and counts nothing again
    assert stats.frames_dropped == 2
