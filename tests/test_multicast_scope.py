"""udp_multicast kept on this machine (bus.multicast_scope = host, bus/canbus.py ``keep_on_host``): the frames
still reach every bus here, python-can's own buses included, and none of them goes out through the network
device; with ``network`` (python-can's own behaviour) every one does, which is what the counter would show if
the host scope stopped working."""
from __future__ import annotations

import time

import can
import pytest

from bus.canbus import UDP_MULTICAST_GROUP, open_bus
from bus.errors import BusError
from hil.realtime.nodes import bus_args
from hil.rig.scenario import load_scenario
from test_two_processes import _free_port, _multicast_works

FRAMES = 300
BATCH = 50


def _default_route_device() -> str | None:
    """The interface of the IPv4 default route (/proc/net/route), where python-can's multicast goes out."""
    try:
        with open("/proc/net/route") as f:
            for line in f.readlines()[1:]:
                fields = line.split()
                if fields[1] == "00000000" and int(fields[3], 16) & 0x2:  # destination 0.0.0.0 via a gateway
                    return fields[0]
    except OSError:
        return None
    return None


def _tx_packets(dev: str) -> int:
    with open("/proc/net/dev") as f:
        for line in f:
            name, _, rest = line.partition(":")
            if name.strip() == dev:
                return int(rest.split()[9])
    raise AssertionError(f"{dev} not in /proc/net/dev")


def _received(bus: can.BusABC, n: int, timeout_s: float = 2.0) -> int:
    got, deadline = 0, time.monotonic() + timeout_s
    while got < n and time.monotonic() < deadline:
        if bus.recv(0.05) is not None:
            got += 1
    return got


@pytest.fixture
def port():
    p = _free_port()
    if not _multicast_works(p):
        pytest.skip("no IP multicast on this machine")
    return p


@pytest.mark.parametrize("scope", ["host", "network"])
def test_host_scope_keeps_every_frame_off_the_network_device(port, scope):
    dev = _default_route_device()
    if dev is None:
        pytest.skip("no default route: there is no network device for the frames to leave by")
    with open_bus("udp_multicast", UDP_MULTICAST_GROUP, None, port=port, multicast_scope=scope) as tx, \
            open_bus("udp_multicast", UDP_MULTICAST_GROUP, None, port=port, multicast_scope=scope) as rx:
        before, received = _tx_packets(dev), 0
        for batch in range(FRAMES // BATCH):  # read as they come: a socket holds a few hundred datagrams
            for i in range(BATCH):
                tx.send(can.Message(arbitration_id=0x100 + i % 16, data=bytes([batch, i]), is_extended_id=False))
            received += _received(rx, BATCH)
        sent_out = _tx_packets(dev) - before
        assert received == FRAMES  # delivered here either way
    if scope == "host":
        assert sent_out < FRAMES // 10, f"{sent_out} packets left by {dev} for {FRAMES} host-only frames"
    else:  # python-can's own: each frame also a packet through the device (other traffic may add a few, and a
        # loaded device drop some before they are counted: 263 of 300 counted beside two CPU hogs)
        assert sent_out >= FRAMES // 2


def test_a_host_bus_and_python_cans_own_bus_hear_each_other(port):
    """A tool that opens python-can's udp_multicast itself (no scope) is still on the rig's bus."""
    with open_bus("udp_multicast", UDP_MULTICAST_GROUP, None, port=port) as ours, \
            can.Bus(interface="udp_multicast", channel=UDP_MULTICAST_GROUP, port=port) as theirs:
        for i in range(20):
            ours.send(can.Message(arbitration_id=0x10, data=bytes([i]), is_extended_id=False))
        assert _received(theirs, 20) == 20
        for i in range(20):
            theirs.send(can.Message(arbitration_id=0x20, data=bytes([i]), is_extended_id=False))
        assert _received(ours, 20) == 20


def test_an_ipv6_group_on_the_host_scope_is_refused_by_name():
    with pytest.raises(BusError, match=r"group 'ff15::1' is IPv6.*bus\.multicast_scope=network"):
        open_bus("udp_multicast", "ff15::1", None, port=_free_port())


def test_the_scenario_key_reaches_the_bus_and_a_bad_scope_is_refused_by_name():
    sc = load_scenario(None, ["bus.interface=udp_multicast", "bus.multicast_scope=network"])
    assert bus_args(sc)[3]["multicast_scope"] == "network"
    assert bus_args(load_scenario(None, ["bus.interface=udp_multicast"]))[3]["multicast_scope"] == "host"
    with pytest.raises(Exception, match=r"bus\.multicast_scope.*'lan'"):
        load_scenario(None, ["bus.multicast_scope=lan"])
