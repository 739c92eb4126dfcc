"""Restbus simulation (bus.restbus): the plan read from a real DBC, the checks before a run, and the frames on
the channel model checked against the CAN log they leave (release times, arbitration, bus load)."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import can
import pytest

from bus.errors import ConfigError
from bus.restbus import arbitration_key, load_plan, resolve_dbc, shipped_dbc_dir
from bus.timing import IFS_BITS, frame_bits, worst_case_bits
from hil.rig.master import run_scenario
from hil.rig.scenario import load_scenario

FORD = shipped_dbc_dir() / "ford_lincoln_base_pt.dbc"


def _cycle_times_from_text(path: Path) -> dict[int, float]:
    """GenMsgCycleTime per frame ID read from the DBC text with a regular expression (not cantools)."""
    text = path.read_text(encoding="utf-8", errors="replace")
    out = {}
    for dbc_id, value in re.findall(r'^BA_ "GenMsgCycleTime" BO_ (\d+) (\d+);', text, flags=re.M):
        if int(value) > 0:
            out[int(dbc_id) & 0x1FFFFFFF] = int(value) / 1e3
    return out


def test_the_plan_has_every_periodic_message_of_the_dbc_at_its_cycle_time():
    plan = load_plan(FORD, fd_as_classic=True)
    expected = _cycle_times_from_text(FORD)
    assert len(expected) == 150
    assert {m.frame_id: m.period_s for m in plan.messages} == expected
    assert all(m.offset_s == 0.0 for m in plan.messages)  # phase zero
    keys = [arbitration_key(m.frame_id, m.extended) for m in plan.messages]
    assert keys == sorted(keys)
    # 37% of a 1 Mbit/s bus at worst-case stuffing (every message has 8 bytes: 135 bits)
    assert plan.offered_load(1_000_000) == pytest.approx(sum(135 / p for p in expected.values()) / 1e6)
    assert 0.36 < plan.offered_load(1_000_000) < 0.38


def test_nodes_exclude_and_phases():
    everyone = load_plan(FORD, fd_as_classic=True)
    abs_only = load_plan(FORD, nodes=["ABS_ESC"], fd_as_classic=True)
    text = FORD.read_text(encoding="utf-8", errors="replace")
    abs_ids = {int(i) for i in re.findall(r"^BO_ (\d+) \w+: \d+ ABS_ESC\b", text, flags=re.M)}
    assert {m.frame_id for m in abs_only.messages} == abs_ids & set(_cycle_times_from_text(FORD))
    assert {m.sender for m in abs_only.messages} == {"ABS_ESC"}
    fewer = load_plan(FORD, exclude=["TorqueDataEngFlags", 0x217], fd_as_classic=True)
    assert {m.frame_id for m in everyone.messages} - {m.frame_id for m in fewer.messages} == {0x200, 0x217}
    a = load_plan(FORD, phase="random", seed=3, fd_as_classic=True)
    b = load_plan(FORD, phase="random", seed=3, fd_as_classic=True)
    c = load_plan(FORD, phase="random", seed=4, fd_as_classic=True)
    assert [m.offset_s for m in a.messages] == [m.offset_s for m in b.messages]
    assert [m.offset_s for m in a.messages] != [m.offset_s for m in c.messages]
    assert all(0.0 <= m.offset_s < m.period_s for m in a.messages)


def test_initial_payload_places_each_start_value():
    """GenSigStartValue (raw) of every signal, placed where cantools decodes it back."""
    import cantools

    db = cantools.database.load_file(str(FORD), strict=False)
    plan = load_plan(FORD, fd_as_classic=True)
    checked = 0
    for m in plan.messages:
        msg = db.get_message_by_frame_id(m.frame_id)
        if msg.is_multiplexed() or not any(s.raw_initial for s in msg.signals):
            continue
        decoded = msg.decode(m.initial, decode_choices=False, scaling=False)
        for s in msg.signals:
            assert decoded[s.name] == (s.raw_initial or 0), (m.name, s.name)
        checked += 1
    assert checked > 20


def test_extended_frames_arbitrate_after_base_frames_of_their_base_id():
    assert arbitration_key(0x100, False) < arbitration_key(0x100 << 18, True) < arbitration_key(0x101, False)
    assert arbitration_key(0x100 << 18 | 1, True) > arbitration_key(0x100 << 18, True)
    assert worst_case_bits(8, extended=True) == 160  # Davis et al. 2007, eq. 1: 54 + 64 + 13 + 29


def _write_dbc(path: Path, body: str) -> Path:
    path.write_text('VERSION ""\n\nNS_ :\n\nBS_:\n\nBU_: ECU1 ECU2\n\n' + body + """
BA_DEF_ BO_  "GenMsgCycleTime" INT 0 65535;
BA_DEF_DEF_  "GenMsgCycleTime" 0;
""" + "".join(f'BA_ "GenMsgCycleTime" BO_ {i} 10;\n' for i in re.findall(r"^BO_ (\d+)", body, flags=re.M)))
    return path


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("sets, words", [
    (["restbus.exclude=[]"], ["ford_lincoln_base_pt.dbc", "TorqueDataEngFlags", "0x200", "ControllerStatus"]),
    (["restbus.nodes=['NoSuchEcu']"], ["ford_lincoln_base_pt.dbc", "'NoSuchEcu'", "ABS_ESC"]),
    (["bus.bitrate=500000"], ["ford_lincoln_base_pt.dbc", "149 periodic messages", "bus.allow_overload"]),
    (["restbus.fd_as_classic=false"], ["ford_lincoln_base_pt.dbc", "CAN FD", "restbus.fd_as_classic"]),
    (["restbus.exclude=['TorqueDataEngFlags', 'NoSuchMessage']"], ["'NoSuchMessage'", "restbus.exclude"]),
    (["restbus.payload=ones"], ["restbus.payload", "'ones'"]),
])
def test_bad_restbus_refused_by_name_before_anything_runs(cli, tmp_path, sets, words):
    out = tmp_path / "run"
    r = cli("run", "restbus_ford", *[a for s in sets for a in ("--set", s)], "--out", str(out))
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    for w in words:
        assert w in lines[0]
    assert not out.exists()


def test_a_dbc_that_does_not_parse_and_a_long_message_are_refused(cli, tmp_path):
    bad = tmp_path / "bad.dbc"
    bad.write_text('VERSION ""\nBO_ 12 Broken: 8 ECU1\n SG_ X : 0|8@1+ (1,0) [0|0] "" ECU2\nBO_ oops\n')
    with pytest.raises(ConfigError, match=r"restbus DBC '.*bad\.dbc' does not parse"):
        load_plan(bad)
    long = _write_dbc(tmp_path / "long.dbc", "BO_ 300 Long: 12 ECU1\n SG_ X : 0|8@1+ (1,0) [0|0] \"\" ECU2\n")
    with pytest.raises(ConfigError, match=r"long\.dbc.*'Long' \(0x12c\) has 12 bytes"):
        load_plan(long)
    r = cli("run", "--set", f"restbus.dbc={str(bad)!r}", "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "does not parse" in r.stderr


def test_resolve_dbc_takes_files_and_shipped_names(tmp_path):
    assert resolve_dbc("ford_lincoln_base_pt") == FORD
    with pytest.raises(ConfigError, match="'nope' not found"):
        resolve_dbc("nope")


# -- the channel model against the CAN log ----------------------------------------------------------------------

def _run(tmp_path, name, **sets):
    base = {"run.duration_s": 0.3, "run.progress": False, "bus.jitter_s": 0.0, "record.rerun": False}
    sc = load_scenario("restbus_ford", {**base, **sets})
    out = tmp_path / name
    res = run_scenario(sc, out)
    return sc, res, list(can.BLFReader(str(out / "can.blf")))


@pytest.mark.parametrize("phase, payload, seed", [("zero", "zero", 0), ("random", "random", 5)])
def test_every_restbus_frame_leaves_at_its_release_or_when_it_wins_the_bus(tmp_path, phase, payload, seed):
    """From the log alone: each frame's start on the wire (its logged time less the latency of an Rx frame and
    its exact length, bus.timing) is the release offset + k * period of its k-th frame when the bus was idle
    then, else the end of the frame before it (the bus busy throughout), and every frame that started while it
    waited had a lower ID: arbitration bit for bit. Exact to 2 ns (BLF stores nanoseconds)."""
    sc, res, log = _run(tmp_path, phase, **{"restbus.phase": phase, "restbus.payload": payload, "run.seed": seed})
    plan = load_plan(FORD, exclude=["TorqueDataEngFlags"], phase=phase, seed=seed, payload=payload,
                     fd_as_classic=True)
    bitrate, latency = sc["bus.bitrate"], sc["bus.latency_s"]
    frames = []
    for msg in log:
        assert not msg.is_error_frame
        eof = msg.timestamp - (latency if msg.is_rx else 0.0)
        bits = frame_bits(msg.arbitration_id, bytes(msg.data), extended=msg.is_extended_id)
        frames.append((eof - (bits - IFS_BITS) / bitrate, eof + IFS_BITS / bitrate, msg.arbitration_id))
    frames.sort()
    by_id = {m.frame_id: m for m in plan.messages}
    seen: dict[int, int] = {}
    ns = 2e-9
    waited = 0
    for i, (start, end, can_id) in enumerate(frames):
        if i:
            assert start >= frames[i - 1][1] - ns  # one frame at a time
        m = by_id.get(can_id)
        if m is None:
            continue
        k = seen.get(can_id, 0)
        seen[can_id] = k + 1
        release = m.offset_s + k * m.period_s
        assert start >= release - ns, (m.name, k)
        if start > release + ns:
            waited += 1
            assert abs(start - frames[i - 1][1]) < ns, (m.name, k, start, frames[i - 1])
            j = i - 1
            while j >= 0 and frames[j][0] >= release - ns:
                assert frames[j][2] <= can_id, (m.name, k, hex(frames[j][2]))  # equal: its own earlier instance
                j -= 1
    # every release of the run is in the log, but those whose frame was still queued or on the wire at the end
    t_end = sc["run.duration_s"]
    for m in plan.messages:
        n = sum(1 for k in range(int(t_end / m.period_s) + 2) if m.offset_s + k * m.period_s < t_end)
        assert n - 1 <= seen.get(m.frame_id, 0) <= n, m.name
    assert waited > 10  # the phasing made frames wait
    assert res.metrics["restbus"]["messages"] == 149
    assert res.metrics["restbus"]["frames_sent"] >= sum(seen.values())
    # bus_load: the frames of the log, their exact length over the run (those still in flight at the end aside)
    busy = sum(end - start for start, end, _ in frames)
    in_flight = 2 * worst_case_bits(8) / bitrate
    assert res.metrics["bus_load"] * t_end == pytest.approx(busy, abs=in_flight)
    assert res.metrics["bus_load"] > 0.45


def test_restbus_frames_share_the_faults_and_fault_confinement(tmp_path):
    sc, res, log = _run(tmp_path, "ber", **{"bus.bit_error_rate": 2e-4, "run.seed": 2, "run.duration_s": 0.2})
    plan_ids = {m.frame_id for m in load_plan(FORD, exclude=["TorqueDataEngFlags"], fd_as_classic=True).messages}
    errors = [m for m in log if m.is_error_frame]
    assert any(m.arbitration_id in plan_ids for m in errors)  # restbus frames hit by bit errors, seen by the log
    nodes = res.metrics["can_nodes"]
    assert {"PCM", "ABS_ESC", "IPMA_ADAS"} <= set(nodes)
    assert sum(nodes[n]["tx_errors"] for n in res.metrics["restbus"]["nodes"]) > 0
    assert res.metrics["retransmissions"] > 0


def test_no_restbus_no_new_keys(tmp_path):
    sc = load_scenario(None, {"run.duration_s": 0.05, "run.progress": False})
    res = run_scenario(sc, None, record=False)
    assert "restbus" not in res.metrics and "latency_by_message" not in res.metrics


@pytest.mark.parametrize("phase, seed, sets", [
    ("random", 1, {}), ("random", 7, {"bus.jitter_s": 2e-5}), ("zero", 3, {}),
    ("random", 4, {"bus.bitrate": 500000, "restbus.nodes": ["ABS_ESC", "IPMA_ADAS", "PSCM"]}),
])
def test_measured_latencies_within_the_bound_of_the_analysis(phase, seed, sets):
    sc = load_scenario("restbus_ford", {"run.duration_s": 0.4, "run.progress": False, "run.seed": seed,
                                        "restbus.phase": phase, **sets})
    res = run_scenario(sc, None, record=False)
    lat = res.metrics["latency_by_message"]
    assert set(lat) == {"EncoderAngle", "ForceCommand", "ControllerStatus"}
    for name, d in lat.items():
        assert d["frames"] > 0
        assert d["max_s"] <= d["bound_s"], (name, d)


@pytest.mark.slow
def test_realtime_restbus_over_udp_multicast_read_back_by_another_process(tmp_path):
    """A real-time run on udp_multicast with the restbus in its own process; a separate process reads the CAN
    log back: every restbus message of the chosen nodes is there, about duration / period times."""
    out = tmp_path / "rt"
    r = _cli("run", "restbus_ford", "--set", "run.mode=realtime", "--set", "bus.interface=udp_multicast",
             "--set", "bus.port=43791", "--set", "run.duration_s=2", "--set", "restbus.nodes=['ABS_ESC', 'PSCM']",
             "--set", "expect.stabilized=false", "--set", "expect.settling_time_phi_max_s=-1",  # 2 s: not settled
             "--quiet", "--out", str(out))
    assert r.returncode == 0, r.stderr
    code = ("import can, collections, json, sys; f = [m for m in can.BLFReader(sys.argv[1]) if not m.is_error_frame]; "
            "print(json.dumps([collections.Counter(m.arbitration_id for m in f), [m.timestamp for m in f], "
            "sorted({m.arbitration_id for m in f if not m.is_rx})]))")
    read = subprocess.run([sys.executable, "-c", code, str(out / "can.blf")], capture_output=True, text=True,
                          timeout=60)
    counts, times, sent = __import__("json").loads(read.stdout)
    counts = {int(k): v for k, v in counts.items()}
    plan = load_plan(FORD, nodes=["ABS_ESC", "PSCM"], exclude=["TorqueDataEngFlags"], fd_as_classic=True)
    # the writer process logged the restbus from its own socket, in time order with the rig's frames; the
    # controller sent only its own (ForceCommand, ControllerStatus): the restbus frames are received ones
    assert times == sorted(times)
    assert sent == [0x110, 0x200]  # bus/cartpole.dbc: ForceCommand, ControllerStatus
    for m in plan.messages:
        expected = 2.0 / m.period_s
        assert counts.get(m.frame_id, 0) >= min(1, int(expected)) and counts.get(m.frame_id, 0) <= expected + 2, \
            (m.name, counts.get(m.frame_id), expected)
    fast = [m for m in plan.messages if m.period_s <= 0.02]
    assert sum(counts[m.frame_id] for m in fast) >= 0.8 * sum(2.0 / m.period_s for m in fast)
    metrics = __import__("json").loads((out / "metrics.json").read_text())
    assert metrics["restbus"]["messages"] == len(plan.messages) and metrics["restbus"]["frames_sent"] > 0
    assert metrics["realtime_setup"]["writer"]["logs_from_its_own_bus"] == {"interface": "udp_multicast",
                                                                            "ids": len(plan.messages)}
