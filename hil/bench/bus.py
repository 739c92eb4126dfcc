"""`cartpole-hil bench bus`: codec per frame pair, channel overhead per frame, python-can virtual bus cost, and
the cost of wire faults on a whole run.

All figures come from one run; ratios compare against cantools' own encode/decode measured alongside, and the
faulty runs against the same run without faults. Target (fault confinement): a 10 s `hard` run at
bus.bit_error_rate = 0.1 within 3x the wall time of the same run at 0.
"""
from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable

import can

from bus.channel import Channel, ChannelConfig, LockstepLink
from bus.codec import EncoderRx, EncoderTx, ForceRx, ForceTx, FrameLayout
from bus.dbc import load_database
from bus.timing import frame_bits
from hil.rig.master import run_scenario
from hil.rig.scenario import load_scenario


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", type=int, default=20_000, help="frames (or frame pairs) per measurement")
    parser.add_argument("--duration", type=float, default=10.0, help="simulated seconds of the faulty-bus runs")
    parser.add_argument("--repeat", type=int, default=3, help="rounds of the faulty-bus runs (best is kept)")


def _per_call_us(fn: Callable[[int], None], n: int, repeat: int = 3) -> float:
    """Best of ``repeat`` runs of ``fn(n)``, in microseconds per iteration."""
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn(n)
        best = min(best, time.perf_counter() - t0)
    return best / n * 1e6


def _codec(n: int) -> tuple[float, float]:
    layout = FrameLayout.load()
    etx, erx, ftx, frx = EncoderTx(layout), EncoderRx(layout), ForceTx(layout), ForceRx(layout)

    def ours(k: int) -> None:
        for i in range(k):
            erx.unpack(etx.pack(0.001 * (i & 1023), 1e-4 * i))
            frx.unpack(ftx.pack(0.01 * (i & 4095), 0))

    db = load_database()
    enc, frc = db.get_message_by_name("EncoderAngle"), db.get_message_by_name("ForceCommand")

    def reference(k: int) -> None:  # cantools alone, without counter or CRC computation
        for i in range(k):
            enc.decode(enc.encode({"Crc": 0, "AliveCounter": i % 15, "EndStop": 0,
                                   "PhiAngle": 0.001 * (i & 1023), "CartPosition": 1e-4 * (i & 4095)},
                                  strict=False))
            frc.decode(frc.encode({"Crc": 0, "AliveCounter": i % 15, "Mode": 0, "Force": 0.01 * (i & 4095)},
                                  strict=False))

    return _per_call_us(ours, n), _per_call_us(reference, max(n // 4, 1000))


def _channel(n: int) -> tuple[float, float, float]:
    layout = FrameLayout.load()
    etx, ftx = EncoderTx(layout), ForceTx(layout)
    enc = [can.Message(arbitration_id=layout.encoder_id, data=etx.pack(0.001 * (i % 50), 0.0),
                       is_extended_id=False) for i in range(n)]
    frc = [can.Message(arbitration_id=layout.force_id, data=ftx.pack(0.01 * (i % 50), 0), is_extended_id=False)
           for i in range(n)]

    def run(cfg: ChannelConfig) -> Callable[[int], None]:
        """A controller that answers each frame when it arrives: the look-ahead answers next_event_time."""
        def loop(k: int) -> None:
            ch = Channel(cfg)
            for i in range(k // 2):
                t = i * 1e-3
                ch.pop_due(t)
                ch.submit(t, enc[i], "plant")
                t_rx = ch.next_event_time()
                if t_rx < t + 1e-3:
                    ch.pop_due(t_rx)
                    ch.submit(t_rx, frc[i], "controller")
                ch.next_event_time()
        return loop

    def ticks(cfg: ChannelConfig) -> Callable[[int], None]:
        """As the master: frames at the sensor and controller ticks, next_event_time told the next tick."""
        def loop(k: int) -> None:
            ch = Channel(cfg)
            for i in range(k // 2):
                for t, msg, node, t_next in ((i * 1e-3, enc[i], "plant", i * 1e-3 + 0.5e-3),
                                             (i * 1e-3 + 0.5e-3, frc[i], "controller", (i + 1) * 1e-3)):
                    ch.submit(t, msg, node)
                    while (t_rx := ch.next_event_time(t_next)) <= t_next:
                        ch.pop_due(t_rx)
        return loop

    data = enc[0].data
    bits_us = _per_call_us(lambda k: [frame_bits(0x100, data) for _ in range(k)], n)
    faults = ChannelConfig(jitter_s=20e-6, drop_rate=0.01, burst_drop_rate=0.001, bit_error_rate=1e-4,
                           payload_fault_rate=0.01)
    clean, faulty = _per_call_us(run(ChannelConfig()), n), _per_call_us(run(faults), n)
    tick_clean, tick_faulty = _per_call_us(ticks(ChannelConfig()), n), _per_call_us(ticks(faults), n)
    return clean, faulty, bits_us, tick_clean, tick_faulty


def _faulty_runs(duration: float, repeat: int, rates: tuple[float, ...]) -> dict[float, tuple[float, dict]]:
    """Loop wall time of the `hard` scenario (no files) at each bit error rate, best of ``repeat`` interleaved
    rounds, and the metrics of the last round."""
    base = load_scenario("hard", ["run.progress=false", f"run.duration_s={duration}"])
    run_scenario(base.with_overrides({"run.duration_s": 0.1}), None, record=False)  # warm the caches
    best: dict[float, tuple[float, dict]] = {r: (math.inf, {}) for r in rates}
    for _ in range(repeat):
        for rate in rates:
            m = run_scenario(base.with_overrides({"bus.bit_error_rate": rate}), None, record=False).metrics
            if m["wall_time_s"] < best[rate][0]:
                best[rate] = (m["wall_time_s"], m)
    return best


def _hop_costs(tx, rx, msg, n: int) -> tuple[float, float]:
    def hop(k: int) -> None:
        for _ in range(k):
            tx.send(msg)
            rx.recv(0)

    def empty(k: int) -> None:
        for _ in range(k):
            rx.recv(0)

    return _per_call_us(hop, n), _per_call_us(empty, n)


def _virtual_bus(n: int) -> tuple[float, float, float]:
    """The lockstep link's buses, and python-can's stock virtual bus for comparison."""
    msg = can.Message(arbitration_id=0x100, data=bytes(7), is_extended_id=False)
    with LockstepLink() as link:
        hop, empty = _hop_costs(link.bus("plant"), link.bus("controller"), msg, n)
    with can.Bus(interface="virtual", channel="bench-stock") as tx, \
            can.Bus(interface="virtual", channel="bench-stock") as rx:
        stock, _ = _hop_costs(tx, rx, msg, n)
    return hop, empty, stock


def run(args: argparse.Namespace) -> int:
    n = max(int(args.frames), 1000)
    ours, cantools_pair = _codec(n)
    print(f"codec, EncoderAngle + ForceCommand packed and unpacked: {ours:7.2f} us per pair "
          f"(budget 8 us; cantools encode+decode without counter/CRC {cantools_pair:.2f} us, "
          f"ratio {cantools_pair / ours:.2f}x)")
    clean, faulty, bits_us, tick_clean, tick_faulty = _channel(n)
    print(f"channel, per frame (submit, next_event_time, pop_due) at the rig's ticks: {tick_clean:7.2f} us clean, "
          f"{tick_faulty:.2f} us with jitter/loss/faults; answering each frame on arrival (look-ahead): "
          f"{clean:.2f} us, {faulty:.2f} us (frame_bits alone {bits_us:.2f} us; the Message built per frame is "
          f"not counted)")
    hop, empty, stock = _virtual_bus(n)
    print(f"python-can virtual bus (lockstep link), send + recv(0) of one frame: {hop:7.2f} us; empty recv(0) "
          f"{empty:.2f} us (hop / channel model {hop / clean:.2f}x)")
    print(f"python-can stock virtual bus, send + recv(0) of one frame:          {stock:7.2f} us "
          f"(stock / lockstep link {stock / hop:.2f}x: the per-receiver deep copy and queue.Queue)")
    per_ms = 2 * (ours / 2 + tick_clean + hop)
    print(f"bus share of one 1 ms control period (2 frames): {per_ms:.1f} us "
          f"= {per_ms / 1000 * 100:.1f}% of real time; at 25x real time the period has {1000 / 25:.0f} us")
    rates = (0.0, 2e-5, 1e-3, 0.02, 0.1)
    runs = _faulty_runs(args.duration, max(int(args.repeat), 1), rates)
    t0 = runs[0.0][0]
    print(f"hard scenario, {args.duration:g} s lockstep without files, loop wall time by bus.bit_error_rate "
          f"(best of {args.repeat}):")
    for rate in rates:
        wall, m = runs[rate]
        nodes = m.get("can_nodes") or {}
        off = ", ".join(f"{n} bus-off {v['bus_off_count']}x" for n, v in nodes.items())
        print(f"  {rate:<7g} {wall * 1e3:8.1f} ms  {wall / t0:5.2f}x of 0   retransmissions {m['retransmissions']:6d}"
              f"  delivered {m['frames_delivered']:6d}  {off}")
    ratio = runs[0.1][0] / t0
    print(f"bit error rate 0.1 / 0: {ratio:.2f}x (target <= 3x): {'ok' if ratio <= 3.0 else 'MISSED'}")
    return 0
