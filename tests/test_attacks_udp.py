"""The attacks on the real-time nodes: plant and controller as two processes over udp_multicast, and an attacker
process that joins the group. Without SecOC the forged ForceCommand frames take the cart and the pendulum falls
(the plant's expect.stabilized fails; the controller sees only the fall); with SecOC each attack is refused and both
nodes stay stabilized."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bus.canbus import UDP_MULTICAST_GROUP
from hil.outputs.recorder import read_trace
from conftest import skip_if_the_host_starved
from test_two_processes import _free_port, _multicast_works

KEY_HEX = "5e6f708192a3b4c5d6e7f8091a2b3c4d"
# the attacker answers each genuine ForceCommand from 3 s to 7 s after the first (tests/attacker.py): 4,000 frames
# on an idle host, 1,100-2,900 seen here under load; fewer than this and the attack did not really take place
ATTACK_FROM_S, ATTACK_TO_S = 3.0, 7.0
MIN_FORGED = 500
HERE = Path(__file__).resolve().parent


def _node(side: str, port: int, out: Path, extra: list[str]) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "hil.cli", side, "--out", str(out), "--set", "bus.interface=udp_multicast",
           "--set", f"bus.port={port}", "--set", "run.duration_s=9", "--set", "run.wait_s=60",
           "--set", "expect.stabilized=true", *extra]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _attacked(tmp_path: Path, kind: str, secoc: bool, replay_log: str = "", key: Path | None = None) -> dict:
    port = _free_port()
    if not _multicast_works(port):
        pytest.skip("no IP multicast on this machine's loopback (udp_multicast cannot connect two processes)")
    extra: list[str] = []
    tmp_path.mkdir(parents=True, exist_ok=True)
    if secoc:
        key = key or tmp_path / "secoc.key"
        if not key.exists():
            key.write_text(KEY_HEX)
            os.chmod(key, 0o600)
        extra = ["--set", "bus.fd=true", "--set", "bus.secoc=true", "--set", f"bus.secoc_key_file={key}"]
    attacker = subprocess.Popen([sys.executable, str(HERE / "attacker.py"), "--port", str(port), "--group",
                                 UDP_MULTICAST_GROUP, "--kind", kind, "--replay-log", replay_log],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    plant = _node("plant", port, tmp_path / "plant", extra)
    time.sleep(0.5)
    controller = _node("controller", port, tmp_path / "controller", extra)
    out = {side: p.communicate(timeout=180) for side, p in (("plant", plant), ("controller", controller))}
    forged = int(attacker.communicate(timeout=60)[0].strip() or 0)
    m = {side: json.loads((tmp_path / side / "metrics.json").read_text()) for side in ("plant", "controller")}
    return {"rc": {"plant": plant.returncode, "controller": controller.returncode}, "metrics": m,
            "forged": forged, "out": out}


@pytest.mark.slow  # three processes, 9 s in real time each
def test_without_secoc_the_attacker_process_takes_the_cart(tmp_path):
    r = _attacked(tmp_path, "forged", secoc=False)
    plant = r["metrics"]["plant"]
    assert r["forged"] > MIN_FORGED
    # the plant applied the attacker's +100 N (so the fall below is the attack's doing, not a stalled host's)
    trace = read_trace(tmp_path / "plant" / "trace.csv")
    during = (trace["t"] > ATTACK_FROM_S + 0.2) & (trace["t"] < ATTACK_TO_S - 0.2)
    assert during.any() and np.max(trace["u_applied"][during]) == pytest.approx(100.0)
    assert r["rc"]["plant"] == 1 and plant["stabilized"] is False  # the pendulum fell
    # the controller only saw the pendulum fall: every frame it sent was taken for what it was
    assert r["metrics"]["controller"]["stabilized"] is False and "secoc" not in r["metrics"]["controller"]


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["forged", "random_mac", "other_key", "bit_flip", "replay"])
def test_with_secoc_the_attacker_process_is_refused(tmp_path, kind):
    replay_log = ""
    key = tmp_path / "secoc.key"
    if kind == "replay":  # an earlier run's log, under the same key file (the nodes keep their FVs beside it)
        earlier = _attacked(tmp_path / "earlier", "random_mac", secoc=True, key=key)
        assert earlier["rc"] == {"plant": 0, "controller": 0}
        replay_log = str(tmp_path / "earlier" / "controller" / "can.blf")
    r = _attacked(tmp_path, kind, secoc=True, replay_log=replay_log, key=key)
    plant = r["metrics"]["plant"]
    assert r["forged"] > MIN_FORGED
    secoc = plant["secoc"]["plant"]
    # every forged frame the plant received was refused; on a loaded host the plant's socket drops some of the
    # attacker's datagrams (and genuine ones) while its loop is held up, so the count is a share, not all
    refused = secoc["mac_failed"] + secoc["freshness_failed"]
    assert MIN_FORGED / 2 < refused <= r["forged"] + 5
    assert secoc["ok"] > 8000
    # and the attacker's +100 N was never applied: the force stayed the controller's while the attack lasted
    trace = read_trace(tmp_path / "plant" / "trace.csv")
    during = (trace["t"] > ATTACK_FROM_S + 0.2) & (trace["t"] < ATTACK_TO_S - 0.2)
    assert during.any() and np.max(np.abs(trace["u_applied"][during])) < 50.0
    # the verdict last: only it depends on the loops keeping time (a host stall longer than the firmware's
    # timeout is a SAFE entry, and the controller then reports not stabilized)
    if r["rc"] != {"plant": 0, "controller": 0}:
        skip_if_the_host_starved(r["metrics"].values())
    assert r["rc"] == {"plant": 0, "controller": 0}, r["out"]
    assert plant["stabilized"] is True
