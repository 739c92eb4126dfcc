"""`cartpole-hil bench pil`: a lockstep processor-in-the-loop run against the same run on the host's C firmware.

Prints the wall time of a PIL run (the C firmware on QEMU's mps2-an386, over python-can's slcan driver) and of
its SIL twin (the host build, same precision) with their ratio, the per-tick round trip over the link (p50 /
p99 / max), the start-up of the target (QEMU to the firmware's parameters taken) and the instructions per tick
the target counted. Real-time PIL is not implemented (the rig refuses it), so there is no lateness to measure.
"""
from __future__ import annotations

import argparse
import time

from hil.rig.master import run_scenario
from hil.rig.scenario import load_scenario

TWINS = {"qemu-m4-float": "c-float", "qemu-m4": "c"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=float, default=10.0, help="simulated seconds of each run (default 10)")
    p.add_argument("--firmware", choices=[*TWINS, "both"], default="qemu-m4-float",
                   help="the PIL firmware to time (default qemu-m4-float; both: each precision)")


def _timed(firmware: str, duration: float) -> tuple[float, dict]:
    sc = load_scenario(None, ["run.progress=false", f"run.duration_s={duration}", f"controller.firmware={firmware}",
                              "controller.sil_compare=false"])
    t0 = time.perf_counter()
    res = run_scenario(sc, None, record=False)
    return time.perf_counter() - t0, res.metrics


def run(args: argparse.Namespace) -> int:
    with open("/proc/loadavg") as f:
        load = f.read().split()[:3]
    print(f"load average before: {' '.join(load)}")
    _timed("c-float", 0.1)  # warm the caches (design, FMU, images)
    for pil in (TWINS if args.firmware == "both" else [args.firmware]):
        sil = TWINS[pil]
        t_pil, m = _timed(pil, args.duration)
        t_sil, _ = _timed(sil, args.duration)
        tg = m["target"]
        ticks = tg["ticks"]
        print(f"{pil}: {args.duration:g} s lockstep, {ticks} ticks")
        print(f"  wall time, PIL run:                 {t_pil:8.2f} s   ({m['setup_time_s']:.2f} s of it before the "
              f"loop: QEMU, link, parameters)")
        print(f"  wall time, SIL twin ({sil}):{' ' * (9 - len(sil))}  {t_sil:8.2f} s   PIL / SIL {t_pil / t_sil:6.1f} x")
        print(f"  round trip per tick p50 / p99 / max: {tg['round_trip_p50_s'] * 1e3:.2f} / "
              f"{tg['round_trip_p99_s'] * 1e3:.2f} / {tg['round_trip_max_s'] * 1e3:.2f} ms "
              f"({args.duration / t_pil:.3f} x real time)")
        print(f"  instructions per tick max / mean:   {tg['instructions_per_tick_max']} / "
              f"{tg['instructions_per_tick_mean']:.0f} (+-{tg['instructions_resolution']}; at 168 MHz and one "
              f"instruction a cycle {tg['instructions_per_tick_max'] / 168e6 * 1e6:.1f} us of a "
              f"{m['controller_ticks'] and 1e3 * args.duration / m['controller_ticks']:.3g} ms tick)")
        print(f"  image text / data / bss / stack max: {tg['text_bytes']} / {tg['data_bytes']} / {tg['bss_bytes']} / "
              f"{tg['stack_bytes_max']} B")
    print("real-time PIL: not implemented (run.mode = realtime with a qemu firmware is refused; docs/pil.md)")
    with open("/proc/loadavg") as f:
        print(f"load average after: {' '.join(f.read().split()[:3])}")
    return 0
