"""CAN schedulability analysis (bus.analysis, Davis, Burns, Bril, Lukkien 2007): a hand-computed example, and
the bound against the channel model: never exceeded over random phases, reached under critical-instant phasing."""
from __future__ import annotations

import functools
import json
import random
import subprocess
import sys

import pytest

from bus.analysis import AnalysedMessage, delivery_bound_s, response_times
from bus.channel import Channel, ChannelConfig, data_frame
from bus.restbus import arbitration_key, load_plan, shipped_dbc_dir
from bus.timing import IFS_BITS, frame_bits, worst_case_bits
from hil.rig.scenario import load_scenario
from hil.rig.wiring import bus_analysis, rig_messages

FORD = shipped_dbc_dir() / "ford_lincoln_base_pt.dbc"


def test_the_example_of_davis_et_al_by_hand():
    """Davis et al. 2007, Section 3.2's example: A, B, C in priority order, each frame 125 bits (1 ms at
    125 kbit/s, tau = 8 us), periods 2.5, 3.5 and 3.5 ms, no jitter.

    A: lp = {B, C}: B_A = 1 ms. Busy period t = 1 + ceil(t / 2.5) * 1: from 1 -> 2 -> 2. Q_A = ceil(2 / 2.5) = 1.
       w(0) = B_A = 1 (no higher priority), R_A = 1 + 1 = 2 ms.
    B: B_B = C_C = 1. Busy period t = 1 + ceil(t / 2.5) + ceil(t / 3.5): 1 -> 3 -> 4 -> 5 -> 5; Q_B = ceil(5 / 3.5) = 2.
       q = 0: w = 1 + ceil((w + 0.008) / 2.5): 1 -> 2 -> 2; R = 2 + 1 = 3.
       q = 1: w = 1 + 1 + ceil((w + 0.008) / 2.5): 2 -> 3 -> 4 -> 4; R = 4 - 3.5 + 1 = 1.5.  R_B = 3 ms.
    C: lowest priority, B_C = 0. Busy period t = ceil(t / 2.5) + ceil(t / 3.5) + ceil(t / 3.5):
       1 -> 3 -> 4 -> 6 -> 7 -> 7; Q_C = ceil(7 / 3.5) = 2.
       q = 0: w = ceil((w + 0.008) / 2.5) + ceil((w + 0.008) / 3.5): 0 -> 2 -> 2; R = 2 + 1 = 3.
       q = 1: w = 1 + ceil((w + 0.008) / 2.5) + ceil((w + 0.008) / 3.5): 1 -> 3 -> 4 -> 5 -> 6 -> 6;
       R = 6 - 3.5 + 1 = 3.5.  R_C = 3.5 ms, from the second instance: the original analysis (q = 0 only) gave
       3 ms, the flaw the paper refutes.
    """
    msgs = [AnalysedMessage("A", 1, 2.5e-3, 125), AnalysedMessage("B", 2, 3.5e-3, 125),
            AnalysedMessage("C", 3, 3.5e-3, 125)]
    r = response_times(msgs, 125_000)
    assert r["A"].wcrt_s == pytest.approx(2e-3, abs=1e-12) and r["A"].blocking_s == pytest.approx(1e-3)
    assert r["A"].busy_period_s == pytest.approx(2e-3) and r["A"].instances == 1
    assert r["B"].wcrt_s == pytest.approx(3e-3, abs=1e-12) and r["B"].instances == 2 and r["B"].worst_instance == 0
    assert r["B"].busy_period_s == pytest.approx(5e-3)
    assert r["C"].blocking_s == 0.0 and r["C"].busy_period_s == pytest.approx(7e-3) and r["C"].instances == 2
    assert r["C"].wcrt_s == pytest.approx(3.5e-3, abs=1e-12) and r["C"].worst_instance == 1
    # the worst instance's interference: w(1) - B - q C = 6 - 0 - 1 = 5 ms, A's frames queued at 0, 2.5 and 5 ms
    # (ceil(6.008 / 2.5) = 3) and B's at 0 and 3.5 ms (ceil(6.008 / 3.5) = 2)
    assert r["C"].interference_s == pytest.approx(5e-3)


def test_an_overloaded_bus_has_no_bound():
    r = response_times([AnalysedMessage("A", 1, 1e-3, 600), AnalysedMessage("B", 2, 1e-3, 600)], 1_000_000)
    assert r["A"].wcrt_s == pytest.approx(1.2e-3)
    assert r["B"].wcrt_s == float("inf")


@functools.lru_cache(maxsize=None)
def _stuffed(can_id: int, dlc: int) -> bytes:
    """A payload with nearly the most stuff bits for this ID: the data field in alternating groups of four equal
    bits (each stuff bit then starts a run of five), the best of its 16 alignments, then bit pairs flipped while
    the frame grows (the ID and the CRC are not free: the worst case of the analysis is not always reachable)."""
    n = 8 * dlc
    if not n:
        return b""
    length = lambda v: frame_bits(can_id, v.to_bytes(dlc, "big"))  # noqa: E731
    pattern = "00001111" * (dlc + 1)
    cands = [int(pattern[s:s + n], 2) for s in range(8)]
    best = max(cands + [v ^ ((1 << n) - 1) for v in cands], key=length)
    cur, improved = length(best), True
    while improved:
        improved = False
        for i in range(n):
            for j in range(i, min(n, i + 6)):
                v = best ^ (1 << i) ^ ((1 << j) if j != i else 0)
                if length(v) > cur:
                    cur, best, improved = length(v), v, True
    return best.to_bytes(dlc, "big")


def _messages(plan, rig, *, lengths):
    """(name, id, sender, period, data, analysis bits) of the rig's and the restbus's messages, each with a payload
    of nearly the most stuff bits; the analysis takes the frames' own lengths or the worst case."""
    out = []
    for name, can_id, dlc, period in rig:
        data = _stuffed(can_id, dlc)
        sender = "plant" if name == "EncoderAngle" else "controller"
        bits = frame_bits(can_id, data) if lengths == "actual" else worst_case_bits(dlc)
        out.append((name, can_id, sender, period, data, bits))
    for m in plan.messages:
        data = _stuffed(m.frame_id, m.dlc)
        bits = frame_bits(m.frame_id, data) if lengths == "actual" else m.worst_case_bits
        out.append((m.name, m.frame_id, m.sender, m.period_s, data, bits))
    return out


def _simulate(msgs, offsets, bitrate, t_end):
    """Every message released at offset + k * period on a clean channel; the largest response time (queueing
    to the end of the frame's EOF) of each."""
    nodes = tuple(dict.fromkeys(s for _, _, s, *_ in msgs))
    ch = Channel(ChannelConfig(bitrate=bitrate, latency_s=0.0, jitter_s=0.0), nodes=nodes)
    releases = []
    for i, (name, can_id, sender, period, data, _) in enumerate(msgs):
        k = 0
        while offsets[i] + k * period < t_end:
            releases.append((offsets[i] + k * period, i))
            k += 1
    releases.sort()
    worst: dict[str, float] = {}
    for t, i in releases:
        name, can_id, sender, _, data, _ = msgs[i]
        ch.submit(t, data_frame(can_id, data, t), sender)
    for d in ch.pop_due(t_end + 1.0):
        name = msgs[[m[1] for m in msgs].index(d.msg.arbitration_id)][0]
        worst[name] = max(worst.get(name, 0.0), d.latency)
    return worst


def _bounds(msgs, bitrate, names=None):
    """The analysis's bound of each message (or of those named), to the end of EOF, as the channel delivers."""
    return _bounds_of(tuple(msgs), bitrate, None if names is None else tuple(names))


@functools.lru_cache(maxsize=None)
def _bounds_of(msgs, bitrate, names):  # the same analysis for several tests: exact fractions, seconds each
    r = response_times([AnalysedMessage(n, arbitration_key(i, False), p, b) for n, i, _, p, _, b in msgs], bitrate,
                       names)
    return {n: x.wcrt_s - IFS_BITS / bitrate for n, x in r.items()}


@pytest.fixture(scope="module")
def setup():
    sc = load_scenario("restbus_ford")
    plan = load_plan(FORD, exclude=["TorqueDataEngFlags"], fd_as_classic=True)
    return sc, plan, rig_messages(sc)


# One seed in the README's test command, the other three in the slow set (about 15 s each on one core).
@pytest.mark.parametrize("seed", [0, *(pytest.param(s, marks=pytest.mark.slow) for s in (1, 2, 3))])
def test_no_response_time_exceeds_its_bound_over_random_phases(setup, seed):
    sc, plan, rig = setup
    for bitrate in (1_000_000, 500_000):
        msgs = _messages(plan, rig, lengths="worst")
        rng = random.Random(seed)
        offsets = [rng.random() * m[3] for m in msgs]
        worst = _simulate(msgs, offsets, bitrate, 0.3)
        bound = _bounds(msgs, bitrate)
        for name, w in worst.items():
            assert w <= bound[name] + 1e-12, (bitrate, name, w, bound[name])


@pytest.mark.parametrize("target", ["EncoderAngle", "ForceCommand", "ControllerStatus"])
@pytest.mark.parametrize("lengths", ["actual", "worst"])
def test_critical_instant_reaches_the_bound(setup, target, lengths):
    """Every higher-priority message released together with the target, 1 ns after the longest lower-priority
    frame: the target's largest response time is the bound (with the frames' own lengths, to the nanosecond;
    with the analysis's worst-case stuffing, within 10% (2 to 8% here): the payloads stuff nearly as much as an ID and a CRC allow)."""
    sc, plan, rig = setup
    bitrate = sc["bus.bitrate"]
    msgs = _messages(plan, rig, lengths="actual")
    keys = {m[0]: arbitration_key(m[1], False) for m in msgs}
    lower = [i for i, m in enumerate(msgs) if keys[m[0]] > keys[target]]
    blocker = max(lower, key=lambda i: frame_bits(msgs[i][1], msgs[i][4]), default=None)
    eps = 1e-9
    offsets = []
    for i, m in enumerate(msgs):
        if keys[m[0]] <= keys[target]:
            offsets.append(eps)
        elif i == blocker:
            offsets.append(0.0)
        else:
            offsets.append(0.02 + m[3] / 2)  # out of the way: after the busy period
    worst = _simulate(msgs, offsets, bitrate, 0.02)
    bound = _bounds(_messages(plan, rig, lengths=lengths), bitrate, [target])[target]
    measured = worst[target] + eps  # from the start of the critical instant
    assert measured <= bound + 1e-12
    if lengths == "actual":
        assert measured == pytest.approx(bound, abs=2e-9)
    else:
        assert measured >= 0.90 * bound, (measured, bound)
        print(f"{target}: critical instant {measured * 1e6:.1f} us, bound {bound * 1e6:.1f} us "
              f"({measured / bound:.1%})")


def test_bus_analysis_command_prints_and_writes_the_bounds(tmp_path):
    out = tmp_path / "a.json"
    r = subprocess.run([sys.executable, "-m", "hil.cli", "bus-analysis", "restbus_ford", "--set",
                        "bus.bitrate=500000", "--json", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    doc = json.loads(out.read_text())
    sc = load_scenario("restbus_ford", {"bus.bitrate": 500000})
    expected = bus_analysis(sc)
    assert set(doc) == {"EncoderAngle", "ForceCommand", "ControllerStatus"}
    for name, r_ in expected.items():
        assert doc[name]["wcrt_s"] == r_.wcrt_s
        assert doc[name]["frame_bits"] == r_.frame_bits
        assert doc[name]["delivery_bound_s"] == delivery_bound_s(r_, 500000, sc["bus.latency_s"], sc["bus.jitter_s"])
        assert f"{r_.wcrt_s * 1e6:.1f}" in r.stdout
