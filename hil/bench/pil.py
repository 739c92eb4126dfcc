"""`cartpole-hil bench pil`: a lockstep processor-in-the-loop run against the same run on the host's C firmware.

Prints the wall time of a PIL run (the C firmware on QEMU's mps2-an386, over python-can's slcan driver) and of
its SIL twin (the host build, same precision) with their ratio, the per-tick round trip over the link (p50 /
p99 / max), the start-up of the target (QEMU to the firmware's parameters taken) and the instructions per tick
the target counted; then real-time PIL (the target ticking on its SysTick, the plant node on the wall clock)
at each period tried, faster ones than the rig accepts included: the target's ticks, those lost (SysTick
interrupts merged while QEMU was descheduled) and those that found no new encoder frame (a frame late or lost on
the link), against the 0.1 % the rig's limit (hil.rig.scenario.PIL_REALTIME_MIN_PERIOD_S) is set by.
"""
from __future__ import annotations

import argparse
import time

from hil.rig.master import run_scenario
from hil.rig.scenario import Scenario, load_scenario

TWINS = {"qemu-m4-float": "c-float", "qemu-m4": "c"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=float, default=10.0, help="simulated seconds of each run (default 10)")
    p.add_argument("--firmware", choices=[*TWINS, "both"], default="qemu-m4-float",
                   help="the PIL firmware to time (default qemu-m4-float; both: each precision)")
    p.add_argument("--realtime-s", type=float, default=60.0, help="length of each real-time run (0 = skip)")
    p.add_argument("--periods", default="0.001,0.0015,0.002,0.003",
                   help="sensor and controller periods of the real-time runs, comma-separated seconds")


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
    if args.realtime_s > 0:
        for period in (float(v) for v in args.periods.split(",")):
            _realtime(period, args.realtime_s)
    with open("/proc/loadavg") as f:
        print(f"load average after: {' '.join(f.read().split()[:3])}")
    return 0


def _realtime(period: float, duration: float) -> None:
    """One real-time PIL run at a period, the rig's limit on it lifted (the scenario built past validation)."""
    from hil.rig.pil import run_realtime

    base = load_scenario(None, ["run.mode=realtime", "controller.firmware=qemu-m4-float", f"run.duration_s={duration}",
                                "run.spin_s=0", "run.idle_latency_us=-1", "record.rerun=false",
                                "controller.timeout_s=0.05", "actuator.watchdog_s=0.05", "run.progress=false",
                                "sensor.period_s=0.005", "controller.period_s=0.005"])
    values = base.as_dict()
    values["sensor"]["period_s"] = values["controller"]["period_s"] = period
    with open("/proc/loadavg") as f:
        load = " ".join(f.read().split()[:3])
    try:
        m = run_realtime(Scenario(values, "bench"), None).metrics
    except ConnectionError as exc:  # the link gave up (a target that stopped answering)
        print(f"real-time PIL, {period * 1e3:g} ms, {duration:g} s: {exc.strerror}; load {load}")
        return
    p = m["pil_realtime"]
    steal = (m.get("realtime_setup") or {}).get("cpu_steal_s")
    print(f"real-time PIL, {period * 1e3:g} ms, {duration:g} s: {p['ticks']} target ticks, {p['ticks_lost']} lost, "
          f"{p['ticks_without_new_frame']} without a new frame: {100 * p['late_or_lost_fraction']:.3f} % late or lost "
          f"(<= 0.1 % holds); EncoderAngle sent {m['frames_sent']}, ForceCommand received {m['frames_received']}; "
          f"STOP answered after {p['stop_answer_s'] * 1e3:.1f} ms (a backlog on the link delays it); "
          f"stabilized {m['stabilized']}; load {load}, steal {steal if steal is None else f'{steal:.3f} s'}")
