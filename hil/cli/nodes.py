"""`cartpole-hil plant` and `cartpole-hil controller`: one side of the rig alone, in real time, on a CAN bus.

Both take the same scenario files and ``--set`` keys as `run` and write a run folder. Two processes on one
machine without root, over python-can's udp_multicast (either may start first):

    cartpole-hil plant --set bus.interface=udp_multicast --out logs/plant &
    cartpole-hil controller --set bus.interface=udp_multicast --out logs/controller
"""
from __future__ import annotations

import argparse
import datetime as _dt
from pathlib import Path

from hil.cli.run import (exit_code, header, junit_path, pil_realtime_rows, table, target_rows, timing_rows,
                         verdict, verdict_lines)

# The rig (the scenario, the run folder, the nodes) is imported in _run, not here, as in hil/cli/run.py: the
# parser (--help, a usage error) needs none of it, and it pulls in numpy, python-can, cantools and FMPy.


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", nargs="?", default=None, help="scenario TOML file or shipped example name")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a scenario key (bus.interface, bus.channel, run.duration_s, ...)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default logs/<timestamp>-<side>/)")
    p.add_argument("--junit", type=junit_path, default=None, metavar="FILE",
                   help="write the [expect] verdict as a JUnit XML report (one test case per expectation)")
    p.add_argument("--quiet", action="store_true", help="no summary")
    p.add_argument("--overwrite", action="store_true", help="allow --out to name a folder that holds a run")


add_arguments_plant = _common
add_arguments_controller = _common


def _run(args: argparse.Namespace, side: str) -> int:
    from hil.outputs import rundir as outputs  # the rig: see the note at the top
    from hil.realtime import nodes
    from hil.rig.scenario import load_scenario

    sc = load_scenario(args.scenario, args.overrides)
    nodes.refuse_in_process_bus(sc)
    out = args.out or Path("logs") / f"{_dt.datetime.now().strftime('%Y%m%d-%H%M%S-%f')}-{side}"
    # locked until the files are finished; refused when it holds another run or foreign files
    with outputs.claim_out_dir(out, overwrite=args.overwrite), nodes.open_scenario_bus(sc) as bus:
        runner = nodes.run_plant_node if side == "plant" else nodes.run_controller_node
        res = runner(sc, bus, out_dir=out)
    m = res.metrics
    outcomes = verdict(sc, m, args.junit, suite=f"{side} {sc.source}")
    if not args.quiet:
        lines = [header(sc, side)]
        if m["interrupted"]:
            lines.append(f"  interrupted at t = {m['sim_time_s']:.3f} s")
        rows = [("stabilized" + (" (as measured)" if side == "controller" else ""), "yes" if m["stabilized"] else "no"),
                ("waited for the other side", "-" if m["wait_s"] is None else f"{m['wait_s']:.3f} s"),
                ("max |x|", "-" if m["max_abs_x_m"] is None else f"{m['max_abs_x_m']:.4g} m"),
                ("frames sent / received / rejected",
                 f"{m['frames_sent']} / {m['frames_received']} / {m['frames_rejected']}")]
        if side == "plant":
            rows.append(("driver watchdog trips", str(m["watchdog_trips"])))
        else:
            rows.append(("SAFE entries", str(m["safe_entries"])))
        p = m.get("pil_realtime")
        if p:  # a processor-in-the-loop target behind the node (docs/pil.md)
            rows += [*pil_realtime_rows(p),
                     ("frames to / from the target", f"{p['frames_to_target']} / {p['frames_from_target']}")]
        print("\n".join(lines + table(rows + timing_rows(m) + target_rows(m)) + verdict_lines(outcomes)))
    print(f"wrote {out}")
    return 130 if res.interrupted else exit_code(outcomes)


def run_plant(args: argparse.Namespace) -> int:
    return _run(args, "plant")


def run_controller(args: argparse.Namespace) -> int:
    return _run(args, "controller")
