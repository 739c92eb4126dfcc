"""Attacks on the rig's CAN bus by a third node on the channel model (lockstep): forged ForceCommand frames with a
valid E2E CRC and the next counter, FD frames with a random MAC, a replay of an earlier run's log, a valid MAC
under another key, bit flips. Without SecOC the first one takes the cart over and the pendulum falls; with
SecOC every one is refused, the genuine controller keeps control and the run stays stabilized."""
from __future__ import annotations

import os
import random
from pathlib import Path

import can
import pytest
from rerun.chunk import RrdReader

import attacker
import bus.channel
from hil.outputs.recorder import SECOC_BURSTS, SECOC_LOG
from hil.rig.master import run_scenario
from hil.rig.scenario import load_scenario
from test_streamed_outputs import _read_all

KEY_HEX = "3c9d2e7f0a1b4c5d6e7f8091a2b3c4d5"
T_FROM, T_TO = 3.0, 7.0  # +100 N from t = 3 s for 4 s


def _key(tmp_path: Path) -> Path:
    path = tmp_path / "secoc.key"
    path.write_text(KEY_HEX + "\n")
    os.chmod(path, 0o600)
    return path


def _attacked_run(fmu_path, tmp_path, monkeypatch, forge, *, secoc: bool, duration: float = 9.0, name="run",
                  t_to: float = T_TO, **options):
    link = attacker.attack_link(forge, T_FROM, t_to, **options)
    monkeypatch.setattr(bus.channel, "LockstepLink", link)  # the master imports it when it builds the rig
    keys = ["bus.fd=true", "bus.secoc=true", f"bus.secoc_key_file={_key(tmp_path)}"] if secoc else []
    sc = load_scenario(None, ["run.progress=false", f"run.duration_s={duration}", *keys])
    r = run_scenario(sc, tmp_path / name, fmu_path=fmu_path)
    return r, link.last.channel.forged


def test_without_secoc_a_forged_force_command_takes_the_cart_and_the_pendulum_falls(fmu_path, tmp_path,
                                                                                      monkeypatch):
    r, forged = _attacked_run(fmu_path, tmp_path, monkeypatch, attacker.plain_forgery, secoc=False)
    m = r.metrics
    assert forged == 4000
    assert m["stabilized"] is False and m["fell"] is True
    # the plant took the forged frames and refused the genuine ones as out of sequence
    e2e = m["ioboard"]["e2e_status"]
    assert e2e["repeated"] + e2e["wrongsequence"] > 3000
    u = r.trace["u_applied"]
    t = r.trace["t"]
    during = [ui for ti, ui in zip(t, u) if T_FROM + 0.1 < ti < T_FROM + 0.5]
    assert max(during) == pytest.approx(100.0)  # the attacker's force, not the controller's


def _assert_refused_and_stable(r, forged: int) -> None:
    m = r.metrics
    assert forged == 4000
    assert m["stabilized"] is True and not m["fell"]
    plant = m["secoc"]["plant"]
    assert plant["mac_failed"] + plant["freshness_failed"] == forged
    assert plant["ok"] >= 8990  # every genuine command (but the last ones in flight at the end)
    assert plant["bursts"] == 0  # genuine frames come between the forged ones: no run of 3 failures
    assert m["watchdog_trips"] == 0
    assert m["firmware"]["state"] == "run"


@pytest.mark.parametrize("kind", ["forged", *(pytest.param(k, marks=pytest.mark.slow)  # about 1 s each
                                              for k in ("random_mac", "other_key", "bit_flip"))])
def test_with_secoc_every_attack_is_refused_and_the_controller_keeps_control(fmu_path, tmp_path, monkeypatch,
                                                                             kind):
    rng = random.Random(kind)
    forge = {"forged": attacker.plain_forgery, "random_mac": attacker.random_mac_forgery(rng),
             "other_key": attacker.other_key_forgery(), "bit_flip": attacker.bit_flip_forgery(rng)}[kind]
    r, forged = _attacked_run(fmu_path, tmp_path, monkeypatch, forge, secoc=True)
    _assert_refused_and_stable(r, forged)


@pytest.mark.slow  # two 9 s runs
def test_with_secoc_a_replay_of_an_earlier_runs_log_is_refused(fmu_path, tmp_path, monkeypatch):
    keys = ["bus.fd=true", "bus.secoc=true", f"bus.secoc_key_file={_key(tmp_path)}"]
    earlier = run_scenario(load_scenario(None, ["run.progress=false", "run.duration_s=9", *keys]),
                           tmp_path / "earlier", fmu_path=fmu_path)
    assert earlier.metrics["stabilized"]
    with can.BLFReader(str(tmp_path / "earlier" / "can.blf")) as reader:
        frames = [bytes(f.data) for f in reader if f.arbitration_id == attacker.FORCE_ID and not f.is_rx]
    # from t = 3 s on: the recorded frames of the same moments, valid MACs under the same key
    r, forged = _attacked_run(fmu_path, tmp_path, monkeypatch, attacker.replay(frames[3000:]), secoc=True)
    _assert_refused_and_stable(r, forged)


def test_with_secoc_a_flood_of_forgeries_is_reported_as_bursts(fmu_path, tmp_path, monkeypatch):
    rng = random.Random(7)
    r, forged = _attacked_run(fmu_path, tmp_path, monkeypatch, attacker.random_mac_forgery(rng), secoc=True,
                              copies=3)
    m = r.metrics
    assert forged == 12000 and m["stabilized"] is True
    plant = m["secoc"]["plant"]
    assert plant["mac_failed"] + plant["freshness_failed"] == forged
    assert plant["bursts"] == 4000 and plant["longest_burst_frames"] == 3  # three refused after each genuine one
    assert plant["first_burst_s"] == pytest.approx(T_FROM, abs=2e-3)


def test_with_secoc_a_stream_of_forgeries_alone_is_no_command(fmu_path, tmp_path, monkeypatch):
    """The attacker destroys the genuine commands for 0.5 s and sends its own: the driver applies none of them,
    its watchdog zeroes the force (a denial of service SecOC cannot prevent, but no forged force is applied)."""
    rng = random.Random(8)
    r, forged = _attacked_run(fmu_path, tmp_path, monkeypatch, attacker.random_mac_forgery(rng), secoc=True,
                              duration=4.0, t_to=T_FROM + 0.5, jam=True)
    m = r.metrics
    plant = m["secoc"]["plant"]
    assert forged == 500 and m["watchdog_trips"] >= 1
    t, u = r.trace["t"], r.trace["u_applied"]
    watchdog = 0.02
    during = [ui for ti, ui in zip(t, u) if T_FROM + watchdog + 2e-3 < ti < T_FROM + 0.5]
    assert during and all(ui == 0.0 for ui in during)  # no force while only forged frames arrive
    assert max(abs(ui) for ti, ui in zip(t, u) if T_FROM <= ti < T_FROM + 0.5) < 50.0  # never the attacker's
    # 500 genuine frames lost in a row, more than the freshness window (64): the receiver is out of step and
    # synchronises by search (bus/secoc.py): the first genuine frame after the jam finds the FV, the second one is
    # accepted, and the controller has the cart again (docs/security.md)
    assert plant["mac_failed"] + plant["freshness_failed"] == forged + 1
    assert plant["bursts"] == 1 and plant["longest_burst_frames"] == forged + 1
    # the burst in the recording: one point at its start, its length, and a warning line there
    got = _read_all(tmp_path / "run" / "recording.rrd", [SECOC_BURSTS.entity])
    ns, frames = got[SECOC_BURSTS.entity]
    assert list(frames) == [forged + 1] and abs(ns[0] * 1e-9 - plant["first_burst_s"]) < 1e-6
    text = RrdReader(str(tmp_path / "run" / "recording.rrd")).stream().collect().reader("sim_time") \
        .select(f"{SECOC_LOG}:TextLog:text").to_arrow_table().to_pylist()
    lines = [row[f"{SECOC_LOG}:TextLog:text"] for row in text if row[f"{SECOC_LOG}:TextLog:text"]]
    assert len(lines) == 1 and f"{forged + 1} ForceCommand frames refused in a row" in lines[0][0]
    after = [ui for ti, ui in zip(t, u) if T_FROM + 0.5 + 5e-3 < ti]
    assert after and sum(ui != 0.0 for ui in after) > 0.9 * len(after)
    # it leans by about 0.1 rad meanwhile, and is upright again by the end of the run (0.5 s later)
    assert abs(m["undershoot_phi_rad"]) < 0.3 and m["final_abs_phi_rad"] < 0.02
