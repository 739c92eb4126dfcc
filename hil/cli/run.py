"""`cartpole-hil run [SCENARIO] [--set K=V]... [--out DIR]`: the main job."""
from __future__ import annotations

import argparse
import datetime as _dt
from pathlib import Path
from typing import Any, Mapping

from hil.outputs.recording_process import RecordingProcess
from hil.realtime.rt import refusals

# The rig (hil.rig.scenario, master, expect; hil.outputs.rundir) is imported where a run starts, in the functions
# below, not here: the parser (`run --help`, a usage error) needs none of it, and it pulls in numpy, scipy,
# python-can, cantools and FMPy, about a second (docs/ARCHITECTURE.md, "Start-up").


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", nargs="?", default=None,
                   help="a scenario TOML file or the name of a shipped example (see --list); default: defaults")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a scenario key (repeatable), e.g. --set bus.latency_s=0.002")
    p.add_argument("--out", type=_out_dir, default=None,
                   help="output folder (default logs/<timestamp>/): new, empty, or one that holds a run (with "
                        "--overwrite)")
    p.add_argument("--list", action="store_true", help="list the shipped example scenarios and every key")
    p.add_argument("--show", action="store_true", help="print the resolved scenario and exit")
    p.add_argument("--quiet", action="store_true", help="no progress bar and no summary")
    p.add_argument("--overwrite", action="store_true",
                   help="allow --out to name a folder that holds a run: its files are removed first")
    p.add_argument("--junit", type=junit_path, default=None, metavar="FILE",
                   help="write the [expect] verdict as a JUnit XML report (one test case per expectation)")


def junit_path(text: str) -> Path:
    """``--junit``'s check (hil.rig.expect.junit_path), imported only when the option is given (see above)."""
    from hil.rig.expect import junit_path as check

    return check(text)


def _out_dir(text: str) -> Path:
    if not text.strip():
        raise argparse.ArgumentTypeError("must name a folder, got an empty name")
    return Path(text)


def begin(args: argparse.Namespace) -> None:
    """Start the recording's process (hil.cli.main calls this before it imports python-can): it imports rerun
    while this one imports the rig and runs it; the run ends it when the scenario writes no recording
    (hil.outputs.recording_process)."""
    if not (args.list or args.show):
        args.recording_process = RecordingProcess.start()


def run(args: argparse.Namespace) -> int:
    if args.list or args.show:
        return _list_or_show(args)
    if not hasattr(args, "recording_process"):  # called without begin()
        begin(args)
    recording = args.recording_process
    try:
        return _run(args, recording)
    finally:
        if recording is not None:
            recording.cancel()


def _list_or_show(args: argparse.Namespace) -> int:
    from hil.rig.scenario import SCHEMA, example_names, load_scenario  # the rig: see the note at the top

    if args.list:
        print("shipped scenarios:", ", ".join(example_names()))
        for section, keys in SCHEMA.items():
            for key, spec in keys.items():
                rule = f"  [{spec.rule}{' ' + spec.unit if spec.unit else ''}]" if spec.rule else ""
                print(f"  {section}.{key} = {spec.default!r}{rule}  {spec.help}")
        return 0
    print(load_scenario(args.scenario, args.overrides).to_toml(), end="")
    return 0


def _run(args: argparse.Namespace, recording: RecordingProcess | None) -> int:
    from hil.rig.scenario import load_scenario  # the rig: see the note at the top

    scenario = load_scenario(args.scenario, args.overrides)  # validated before anything runs
    out = args.out or Path("logs") / _dt.datetime.now().strftime("%Y%m%d-%H%M%S-%f")
    if scenario["run.mode"] == "realtime" and scenario["controller.firmware"].startswith("qemu-"):
        if recording is not None:
            recording.cancel()  # the target's run writes its files itself
        return _run_realtime_pil(args, scenario, out)
    from hil.outputs import rundir as outputs  # the rig: see the note at the top
    from hil.rig.master import run_scenario

    with outputs.claim_out_dir(out, overwrite=args.overwrite):  # locked until the files are finished
        result = run_scenario(scenario, out, progress=(not args.quiet) and scenario["run.progress"],
                              recording_process=recording)
        outcomes = verdict(scenario, result.metrics, args.junit, suite=f"run {scenario.source}")
    if not args.quiet:
        print(summary(result.metrics, scenario, outcomes))
    print(f"wrote {out}")
    return 130 if result.interrupted else exit_code(outcomes)


def verdict(sc: Any, metrics: Mapping[str, Any], junit: Path | None, *, suite: str) -> list[Any]:
    """Check the scenario's [expect] section against the metrics; with ``junit``, write the JUnit report."""
    from hil.rig import expect  # the rig: see the note at the top

    outcomes = expect.check(sc, metrics)
    if junit is not None:
        expect.write_junit(junit, outcomes, suite=suite, time_s=metrics.get("wall_time_s") or 0.0)
    return outcomes


def exit_code(outcomes: list[Any]) -> int:
    """1 when an expectation failed, else 0 (after every file is written; hil.cli.main maps the signals that came to
    130 / 143 / 129 and errors to 2 / 3)."""
    return 1 if any(o.failed for o in outcomes) else 0


def fmt(v: Any, unit: str = "", digits: int = 4) -> str:
    if v is None:
        return "never"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.{digits}g}{unit}"
    return f"{v}{unit}"


def _firmware_state(fw: Mapping[str, Any]) -> str:
    state = str(fw.get("state", "?")).upper()
    if fw.get("trips"):
        state += f" (interlock trip on {fw['fault_reason']} at t = {fw['fault_time_s']:.4g} s)"
    elif fw.get("arm_refusals"):
        state += f" ({fw['arm_refusals']} ticks refused to arm outside the arm envelope)"
    return state


def header(sc: Any, side: str = "run") -> str:
    """What ran: scenario, law, observer, mode and bus."""
    realtime = side != "run" or sc["run.mode"] == "realtime"
    if side == "run" and not (realtime and (sc["bus.interface"] != "virtual" or sc["bus.channel"])):
        bus = "channel model" + (" on a private virtual bus" if realtime else "")
    else:
        bus = f"{sc['bus.interface']} {sc['bus.channel'] or '(default channel)'}"
    return (f"{side} {sc.source}: law {sc['controller.law']}, observer {sc['controller.observer']}, "
            f"{'real time' if realtime else 'lockstep'}, bus {bus}")


def timing_rows(m: Mapping[str, Any]) -> list[tuple[str, str]]:
    """Real time only: lateness percentiles, the share of ticks over 0.5 ms late, the scheduling used."""
    if m.get("lateness_p50_s") is None:
        return []
    def us(v: float) -> str:
        return f"{v * 1e3:.3g} ms" if abs(v) >= 1e-3 else f"{v * 1e6:.3g} us"

    rows = [("lateness p50 / p99 / max",
             f"{us(m['lateness_p50_s'])} / {us(m['lateness_p99_s'])} / {us(m['lateness_max_s'])}"),
            ("ticks over 0.5 ms late", f"{100 * m['late_fraction_0p5ms']:.3g} % ({m['deadline_misses']})")]
    if m.get("actuation_delay_p50_s") is not None:
        rows.append(("actuation delay p50 / p99 / max", f"{us(m['actuation_delay_p50_s'])} / "
                     f"{us(m['actuation_delay_p99_s'])} / {us(m['actuation_delay_max_s'])}"))
    setup = m.get("realtime_setup") or {}
    if setup:
        cpu = setup.get("cpu")
        refused = "; ".join(refusals(setup))
        idle = setup.get("idle_latency_us")
        rows.append(("scheduling", f"{setup.get('scheduler', 'normal')}"
                     f"{'' if cpu is None else f', CPU {cpu}'}"
                     f"{'' if idle is None else ', idle CPUs poll' if idle == 0 else f', wake-up <= {idle} us'}"
                     f"{'  (' + refused + ')' if refused else ''}"))
    rows += health_rows(m.get("realtime_health"))
    if m.get("log_overflows"):
        rows.append(("CAN log frames lost (pipe full)", str(m["log_overflows"])))
    return rows


def _run_realtime_pil(args: argparse.Namespace, scenario: Any, out: Path) -> int:
    """Real-time processor-in-the-loop: the plant node against the target ticking on its SysTick (hil.rig.pil)."""
    from hil.outputs import rundir as outputs  # the rig: see the note at the top
    from hil.rig.pil import run_realtime

    with outputs.claim_out_dir(out, overwrite=args.overwrite):
        res = run_realtime(scenario, out)
        m = res.metrics
        outcomes = verdict(scenario, m, args.junit, suite=f"run {scenario.source}")
    if not args.quiet:
        p = m["pil_realtime"]
        rows = [("stabilized", fmt(m["stabilized"])),
                ("settling time x / phi (2%)",
                 f"{fmt(m['settling_time_x_s'], ' s')} / {fmt(m['settling_time_phi_s'], ' s')}"),
                ("EncoderAngle sent / ForceCommand received", f"{m['frames_sent']} / {m['frames_received']}"),
                *pil_realtime_rows(p)]
        tg = m["target"]
        head = (f"run {scenario.source}: law {scenario['controller.law']}, observer {scenario['controller.observer']}, "
                f"real-time processor-in-the-loop: the target ticks on its SysTick, slcan {tg['port']}")
        print("\n".join([head]
                        + table(rows + timing_rows(m) + target_rows(m)) + verdict_lines(outcomes)))
    print(f"wrote {out}")
    return 130 if res.interrupted else exit_code(outcomes)


def pil_realtime_rows(p: Mapping[str, Any]) -> list[tuple[str, str]]:
    """A real-time processor-in-the-loop target's ticks (metrics.json ``pil_realtime``)."""
    return [("target ticks / lost / without a new frame",
             f"{p['ticks']} / {p['ticks_lost']} / {p['ticks_without_new_frame']}"),
            ("late or lost", f"{fmt(p['late_or_lost_fraction'] and 100 * p['late_or_lost_fraction'], ' %')} "
                             f"of ticks (target <= 0.1 %)")]


def target_rows(m: Mapping[str, Any]) -> list[tuple[str, str]]:
    """Processor-in-the-loop only: the target, its image, its stack and what a tick costs it."""
    tg = m.get("target")
    if not tg:
        return []
    rows = [("target", f"{tg['board']} ({tg['cpu']}, {tg['precision']} precision) in QEMU"),
            ("image text / data / bss", f"{tg['text_bytes']} / {tg['data_bytes']} / {tg['bss_bytes']} B"),
            ("stack used at most", f"{fmt(tg['stack_bytes_max'], ' B')} of {tg['stack_bytes']} B")]
    if tg["instructions_per_tick_max"] is not None:
        rows.append(("instructions per tick max / mean",
                     f"{tg['instructions_per_tick_max']} / {tg['instructions_per_tick_mean']:.0f} "
                     f"(+-{tg['instructions_resolution']}, cfw_tick on the target's SysTick)"))
    hf = tg.get("hardfault")
    if hf:
        rows.append(("TARGET HARDFAULT", f"at tick {hf['tick']} (t = {hf['t_s']:.6g} s): pc 0x{hf['pc']:08X}, "
                     f"lr 0x{hf['lr']:08X}, CFSR 0x{hf['cfsr']:08X}, HFSR 0x{hf['hfsr']:08X}, "
                     f"address 0x{hf['fault_address']:08X}; no frames from it since"))
    return rows


def health_rows(h: Mapping[str, Any] | None) -> list[tuple[str, str]]:
    """metrics.json realtime_health as summary rows: the loop's busy fraction and stalls, what the kernel shows
    took its CPU, and the likely cause of a late run, named from those figures (hil.realtime.health)."""
    if not h:
        return []

    def ms(v: float | None) -> str:
        return "not shown" if v is None else f"{v * 1e3:.0f} ms"

    busy = h.get("busy_fraction")
    rows = [("loop busy / stalls", f"{'n/a' if busy is None else f'{100 * busy:.0f} %'} of the wall time; "
             f"{h['stall_clusters']} stall(s), the longest {h['longest_stall_s'] * 1e3:.3g} ms"
             + (f" ({h['spin_backoffs']} spin back-offs below the real-time throttling limit)"
                if h.get("spin_backoffs") else "")),
            ("CPU taken: steal / rt / cgroup", f"{ms(h.get('steal_s'))} / {ms(h.get('rt_throttled_s'))} / "
             f"{ms(h.get('cgroup_throttled_s'))}  (host steal of the loop's CPU, real-time throttling, CPU quota)")]
    if h.get("likely_cause"):
        rows.append(("likely cause of the late ticks", _CAUSE_TEXT.get(h["likely_cause"], h["likely_cause"])))
    return rows


_CAUSE_TEXT = {
    "host steal": "host steal: the hypervisor ran something else on the loop's CPU (a busy host; on a VM, "
                  "polling or spinning CPUs invite it: try run.idle_latency_us = -1, run.spin_s = 0)",
    "cgroup CPU quota": "the cgroup's CPU quota: the process used up its share of the accounting period",
    "real-time throttling": "real-time throttling: SCHED_FIFO ran its sched_rt_runtime_us of the period and "
                            "was stopped for the rest of it",
    "the loop's own work": "the loop's own work: it was busy nearly all the time (a faster rate than this "
                           "machine keeps, or spinning: lower run.spin_s)",
    "not shown by the counters": "not shown by the counters (wake-up latency, or stalls shorter than the steal "
                                 "counter's 10 ms ticks)",
}


def verdict_lines(outcomes: list[Any]) -> list[str]:
    """One line per failed expectation, after a count."""
    if not outcomes:
        return ["  expectations: none set (add an [expect] section to the scenario)"]
    failed = [o for o in outcomes if o.failed]
    held = sum(o.status == "held" for o in outcomes)
    skipped = len(outcomes) - held - len(failed)
    lines = [f"  expectations: {held} held, {len(failed)} failed" + (f", {skipped} skipped" if skipped else "")]
    return lines + [f"  FAILED {o.message}" for o in failed]


def table(rows: list[tuple[str, str]]) -> list[str]:
    width = max(len(k) for k, _ in rows)
    return [f"  {k.ljust(width)}  {v}" for k, v in rows]


def summary(m: Mapping[str, Any], scenario: Any = None, outcomes: list[Any] | None = None) -> str:
    """The short table printed at the end of a run: what ran, the results, the verdict."""
    head = [header(scenario)] if scenario is not None else []
    if m.get("interrupted"):
        head.append(f"  interrupted at t = {m['sim_time_s']:.3f} s")
    rows = [
        ("stabilized", fmt(m["stabilized"])),
        ("settling time x / phi (2%)", f"{fmt(m['settling_time_x_s'], ' s')} / {fmt(m['settling_time_phi_s'], ' s')}"),
        ("overshoot x / undershoot phi", f"{fmt(m['overshoot_x_m'], ' m')} / {fmt(m['undershoot_phi_rad'], ' rad')}"),
        ("final |phi|", fmt(m["final_abs_phi_rad"], " rad")),
        ("observer error rms / max", f"{fmt(m['observer_rms_error'])} / {fmt(m['observer_max_error'])} rad/s"),
        ("frames sent / delivered", f"{m['frames_sent']} / {m['frames_delivered']}"),
        ("frames dropped / rejected", f"{m['frames_dropped']} / {m['frames_rejected']}"),
        ("firmware CRC / counter errors, timeouts",
         f"{m['firmware']['crc_errors']} / {m['firmware']['counter_errors']} / {m['firmware']['timeouts']}"
         f"   (driver watchdog trips {m['watchdog_trips']})"),
        ("firmware state at the end", _firmware_state(m["firmware"])),
        ("bus load", f"{100 * m['bus_load']:.1f} %"),
        ("latency mean / max", f"{fmt(m['latency_mean_s'] and m['latency_mean_s'] * 1e6, ' us')} / "
                               f"{fmt(m['latency_max_s'] and m['latency_max_s'] * 1e6, ' us')}"),
        ("real-time factor", f"{fmt(m['real_time_factor'], 'x', 3)} ({fmt(m['wall_time_s'], ' s', 3)} wall)"),
    ] + timing_rows(m) + target_rows(m)
    tail = verdict_lines(outcomes) if outcomes is not None else []
    return "\n".join(head + table(rows) + tail)
