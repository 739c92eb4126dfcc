"""The restbus with the plant and controller nodes as two processes over udp_multicast: the plant node sends the
vehicle's traffic from a process of its own, both nodes' buses pass only the rig's frames, the loop stays
stabilized, and a third listener on the group (this test) hears every restbus message at its rate."""
from __future__ import annotations

import json
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import can
import pytest

from bus.canbus import UDP_MULTICAST_GROUP
from bus.restbus import load_plan, resolve_dbc
from conftest import skip_if_the_host_starved
from test_two_processes import _free_port, _multicast_works

DURATION_S = 8.0
NODES = ["ABS_ESC", "PSCM"]


def _node(side: str, port: int, out: Path) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "hil.cli", side, "restbus_ford", "--out", str(out), "--set",
           "bus.interface=udp_multicast", "--set", f"bus.port={port}", "--set", f"run.duration_s={DURATION_S}",
           "--set", "run.wait_s=30", "--set", f"restbus.nodes={NODES!r}", "--set", "expect.stabilized=true",
           # a host stall of the plant's loop longer than the firmware timeout is a SAFE entry (the lockstep
           # scenario expects none): not what this test is about, so only stabilized is expected here
           "--set", "expect.safe_entries_max=-1"]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.slow  # two node processes and the restbus process, 8 s in real time
def test_the_plant_node_sends_the_restbus_and_both_nodes_stay_stabilized(tmp_path):
    port = _free_port()
    if not _multicast_works(port):
        pytest.skip("no IP multicast on this machine's loopback (udp_multicast cannot connect two processes)")
    heard: Counter = Counter()
    with can.Bus(interface="udp_multicast", channel=UDP_MULTICAST_GROUP, port=port) as listener:
        plant = _node("plant", port, tmp_path / "plant")
        time.sleep(0.5)
        controller = _node("controller", port, tmp_path / "controller")
        while plant.poll() is None or controller.poll() is None:
            msg = listener.recv(0.1)
            if msg is not None:
                heard[msg.arbitration_id] += 1
        out = {"plant": plant.communicate(), "controller": controller.communicate()}
    m = {side: json.loads((tmp_path / side / "metrics.json").read_text()) for side in ("plant", "controller")}
    plan = load_plan(resolve_dbc("ford_lincoln_base_pt"), nodes=NODES, exclude=["TorqueDataEngFlags"],
                     fd_as_classic=True)
    assert m["plant"]["restbus"]["messages"] == len(plan.messages)
    sent = m["plant"]["restbus"]["frames_sent"]
    # the restbus runs from the plant node's start (once its process has opened the bus, about a second) to
    # the node's end: nine tenths of the run's length of every message at least, and its rate (a loaded host
    # delays the process's start)
    assert sent >= 0.9 * sum(DURATION_S / msg.period_s for msg in plan.messages)
    for msg in plan.messages:  # the listener heard each one at its rate over the run
        assert heard[msg.frame_id] >= int(0.9 * DURATION_S / msg.period_s) - 1, (msg.name, heard[msg.frame_id])
    # the nodes' CAN logs hold the rig's frames only: their buses passed nothing else
    restbus_ids = {msg.frame_id for msg in plan.messages}
    with can.BLFReader(str(tmp_path / "controller" / "can.blf")) as reader:
        assert not {f.arbitration_id for f in reader} & restbus_ids
    # the verdict last: only it depends on the loops keeping time
    if plant.returncode != 0 or controller.returncode != 0:
        skip_if_the_host_starved(m.values())
    assert plant.returncode == 0 and controller.returncode == 0, out
    assert m["plant"]["stabilized"] and m["controller"]["stabilized"]
