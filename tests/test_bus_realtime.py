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
        for _ in range(3):  # the same frame three times, 60 ms apart, none collected yet
            sends.append(time.time())
            link.send("plant", 0.0, _frame())
            time.sleep(60e-3)
        got = link.advance(0.0)
        assert [d.receiver for d in got] == ["controller"] * 3
        # the virtual bus stamps a frame when it is sent: matched to the wrong send, a latency would be >= 60 ms;
        # the bound leaves a busy machine 30 ms between two clock readings
        for d, t_send in zip(got, sends):
            assert 0.0 <= d.latency < 30e-3
            assert d.msg.timestamp == pytest.approx(t_send, abs=30e-3)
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
        assert d is not None and 0.0 <= d.latency < 30e-3  # its own send, not the lost frame's 60 ms before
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


def test_a_frame_is_an_event_at_its_reception_time() -> None:
    """wait_until returns as soon as the plant's bus receives a frame; the frame's event is at its own
    timestamp in schedule time, and advance() holds it back until the schedule gets there."""
    with _link() as link:
        origin = time.time()
        link.set_origin(origin)
        assert link.next_event_time() == float("inf")
        t0 = time.perf_counter()
        assert link.wait_until(t0 + 0.05, 0.0) is False  # nothing came: waited for the deadline
        assert time.perf_counter() - t0 >= 0.05
        link.send("controller", 0.0, can.Message(arbitration_id=0x110, data=bytes(4), is_extended_id=False))
        t_sent = time.time()
        t0 = time.perf_counter()
        assert link.wait_until(t0 + 5.0, 0.0) is True
        assert time.perf_counter() - t0 < 1.0  # woken by the frame, not by the deadline
        t_event = link.next_event_time()
        assert t_event == pytest.approx(t_sent - origin, abs=30e-3)  # its own timestamp (a busy machine: 30 ms)
        assert link.advance(t_event - 1e-3) == []  # not yet: the schedule is before its reception
        (d,) = link.advance(t_event)
        assert d.receiver == "plant" and 0.0 <= d.latency < 30e-3
        assert link.next_event_time() == float("inf")

