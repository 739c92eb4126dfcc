"""`cartpole-hil bench bus`: codec per frame pair, channel overhead per frame, python-can virtual bus cost, and
the cost of wire faults on a whole run.

All figures come from one run; ratios compare against cantools' own encode/decode measured alongside, and the
faulty runs against the same run without faults. Target (fault confinement): a 10 s `hard` run at
bus.bit_error_rate = 0.1 within 3x the wall time of the same run at 0. SecOC: protect and verify per frame in
Python (bus.secoc) and in the C firmware (a tick with one secured EncoderAngle received, against the same tick
without SecOC); target: a default run on CAN FD with SecOC within 1.3x the wall time of the default run, as the
loop alone and as the whole `cartpole-hil run` process (the verdict is on the best round: the least disturbed).
"""
from __future__ import annotations

import argparse
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import can

from bus.channel import Channel, ChannelConfig, LockstepLink
from bus.codec import EncoderRx, EncoderTx, ForceRx, ForceTx, FrameLayout
from bus.secoc import SecOCConfig, SecOCKey
from bus.dbc import load_database
from bus.timing import frame_bits
from controller.cfirmware import CFirmware
from controller.design import DesignConfig, cached_design
from controller.firmware import Firmware
from hil.rig.master import run_scenario
from hil.rig.scenario import load_scenario


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", type=int, default=20_000, help="frames (or frame pairs) per measurement")
    parser.add_argument("--duration", type=float, default=10.0, help="simulated seconds of the faulty-bus runs")
    parser.add_argument("--repeat", type=int, default=5, help="rounds of the faulty-bus runs and the SecOC runs")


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


#: A key for the benchmark only (its figures do not depend on the key).
_BENCH_KEY = SecOCKey(bytes(range(16)))


def _secoc_python(n: int) -> tuple[float, float]:
    """Python's SecOC per frame: protect (FV, AES-CMAC, padding) and verify (freshness, AES-CMAC) of a
    ForceCommand."""
    layout = FrameLayout.load()
    sec = SecOCConfig(key=_BENCH_KEY)
    pdu = ForceTx(layout).pack(1.0, 0)
    tx = sec.tx("ForceCommand", layout.force_dlc)
    frames = [tx.protect(pdu) for _ in range(n)]
    def protect(k: int) -> None:
        sender = sec.tx("ForceCommand", layout.force_dlc)
        for _ in range(k):
            sender.protect(pdu)

    def verify(k: int) -> None:
        rx = sec.rx("ForceCommand", layout.force_dlc)
        for i in range(k):
            rx.verify(frames[i])
    return _per_call_us(protect, n), _per_call_us(verify, n)


def _secoc_firmware(cls: type, n: int, **kw) -> float:
    """Per tick of ``cls`` (Firmware or CFirmware) with SecOC, less the same without: one EncoderAngle verified
    and one ForceCommand protected (a ControllerStatus every 100 ticks too)."""
    gains = cached_design(DesignConfig())
    layout = FrameLayout.load()

    def per_tick(secoc: SecOCConfig | None) -> float:
        enc = EncoderTx(layout)
        sender = secoc.tx("EncoderAngle", layout.encoder_dlc) if secoc is not None else None
        frames = [enc.pack(0.01 * (i % 50), 0.0) for i in range(n)]
        if sender is not None:
            frames = [sender.protect(f) for f in frames]

        def loop(k: int) -> None:
            fw = cls(gains, clock=lambda: 0.0, secoc=secoc, **kw)
            for i in range(k):
                fw.receive(layout.encoder_id, frames[i], i * 1e-3)
                fw.tick(i * 1e-3 + 5e-4)
        return _per_call_us(loop, n)

    return per_tick(SecOCConfig(key=_BENCH_KEY)) - per_tick(None)


def _run_ratio(duration: float, repeat: int, key_file: str) -> tuple[list[float], list[float]]:
    """Loop wall times of the default run without files in ``repeat`` interleaved rounds: classical CAN, and
    CAN FD with SecOC."""
    plain = load_scenario(None, ["run.progress=false", f"run.duration_s={duration}"])
    secured = load_scenario(None, ["run.progress=false", f"run.duration_s={duration}", "bus.fd=true",
                                   "bus.secoc=true", f"bus.secoc_key_file={key_file}"])
    for sc in (plain, secured):
        run_scenario(sc.with_overrides({"run.duration_s": 0.1}), None, record=False)  # warm the caches
    walls: tuple[list[float], list[float]] = ([], [])
    for _ in range(repeat):
        for i, sc in enumerate((plain, secured)):
            walls[i].append(run_scenario(sc, None, record=False).metrics["wall_time_s"])
    return walls


def _process_ratio(repeat: int, key_file: str, tmp: Path) -> tuple[list[float], list[float]]:
    """Wall times of the whole default `cartpole-hil run` process, files and all, in ``repeat`` alternating
    rounds: classical CAN, and CAN FD with SecOC."""
    secured = ["--set", "bus.fd=true", "--set", "bus.secoc=true", "--set", f"bus.secoc_key_file={key_file}"]
    walls: tuple[list[float], list[float]] = ([], [])
    for k in range(repeat):
        for i, extra in enumerate(([], secured)):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "hil.cli", "run", "--quiet", "--out", str(tmp / f"run-{k}-{i}"),
                            *extra], check=True, stdout=subprocess.DEVNULL)
            walls[i].append(time.perf_counter() - t0)
    return walls


def _ratio_line(what: str, walls: tuple[list[float], list[float]]) -> str:
    plain, secured = walls
    best, median = min(secured) / min(plain), statistics.median(secured) / statistics.median(plain)
    return (f"{what}: classical CAN {min(plain) * 1e3:.1f} ms best, {statistics.median(plain) * 1e3:.1f} ms "
            f"median; CAN FD + SecOC {min(secured) * 1e3:.1f} ms, {statistics.median(secured) * 1e3:.1f} ms; "
            f"{best:.3f}x best, {median:.3f}x median (target <= 1.3x): {'ok' if best <= 1.3 else 'MISSED'}")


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
    protect, verify = _secoc_python(n)
    py_tick = _secoc_firmware(Firmware, max(n // 4, 1000))
    c_tick = _secoc_firmware(CFirmware, n)
    print(f"SecOC, per frame in Python: protect {protect:.2f} us, verify {verify:.2f} us (AES-128-CMAC, "
          f"cryptography); per firmware tick (one verified, one protected): Python +{py_tick:.2f} us, "
          f"C firmware +{c_tick:.2f} us (its own AES and CMAC, through ctypes)")
    rounds = max(int(args.repeat), 1)
    with tempfile.TemporaryDirectory(prefix="cartpole-bench-") as tmp:
        key = Path(tmp) / "secoc.key"
        key.write_text("000102030405060708090a0b0c0d0e0f\n")
        os.chmod(key, 0o600)
        loop = _run_ratio(args.duration, rounds, str(key))
        whole = _process_ratio(rounds, str(key), Path(tmp))
    print(_ratio_line(f"default scenario, {args.duration:g} s lockstep without files, loop wall time "
                      f"({rounds} interleaved rounds)", loop))
    print(_ratio_line(f"default `cartpole-hil run` (10 s, recording and logs), process wall time ({rounds} "
                      f"alternating rounds)", whole))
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
