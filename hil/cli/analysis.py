"""`cartpole-hil bus-analysis [SCENARIO] [--set K=V]... [--json FILE]`: the worst-case response time of each of
the rig's messages on the scenario's bus, the restbus included (bus.analysis: Davis, Burns, Bril, Lukkien 2007)."""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

# The analysis and the scenario are imported in run, not here: the parser (--help, a usage error) needs neither,
# and the scenario pulls in numpy, python-can and cantools, about a second.


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", nargs="?", default=None,
                   help="a scenario TOML file or the name of a shipped example; default: defaults")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a scenario key (repeatable), e.g. --set bus.bitrate=500000")
    p.add_argument("--json", type=Path, default=None, metavar="FILE",
                   help="also write {message: {period_s, frame_bits, blocking_s, interference_s, wcrt_s, ...}}")


def _us(seconds: float) -> str:
    return "unbounded" if math.isinf(seconds) else f"{seconds * 1e6:.1f}"


def run(args: argparse.Namespace) -> int:
    from bus.analysis import delivery_bound_s  # the analysis and the rig: see the note at the top
    from hil.outputs import files
    from hil.rig.scenario import load_scenario
    from hil.rig.wiring import bus_analysis, restbus_plan, rig_messages

    sc = load_scenario(args.scenario, args.overrides)
    plan = restbus_plan(sc)
    result = bus_analysis(sc, plan)
    bitrate, latency, jitter = sc["bus.bitrate"], sc["bus.latency_s"], sc["bus.jitter_s"]
    ids = {name: can_id for name, can_id, _, _ in rig_messages(sc)}
    rest = f"restbus {plan.dbc.name}: {len(plan.messages)} messages, {plan.offered_load(bitrate):.1%} of the bus" \
        if plan is not None else "no restbus"
    print(f"bus {bitrate} bit/s, {rest}; frames at worst-case stuffing (Davis et al. 2007, times in us)")
    print(f"{'message':<18}{'id':>7}{'period':>10}{'bits':>6}{'C':>8}{'blocking':>10}{'interference':>14}"
          f"{'bound R':>10}{'delivery':>10}")
    doc = {}
    for name, r in result.items():
        d = delivery_bound_s(r, bitrate, latency, jitter)
        print(f"{name:<18}{ids[name]:>#7x}{_us(r.period_s):>10}{r.frame_bits:>6}{_us(r.transmission_s):>8}"
              f"{_us(r.blocking_s):>10}{_us(r.interference_s):>14}{_us(r.wcrt_s):>10}{_us(d):>10}")
        doc[name] = {**r.as_dict(), "delivery_bound_s": d}
    print("bound R: queued to the end of the frame's inter-frame space; delivery: the channel model's latest "
          "delivery (R less the 3-bit IFS, plus bus.latency_s and bus.jitter_s)")
    if args.json is not None:
        finite = {name: {k: (None if isinstance(v, float) and math.isinf(v) else v) for k, v in d.items()}
                  for name, d in doc.items()}  # an unbounded response time (an overloaded bus) is null
        files.write_text_atomic(args.json, json.dumps(finite, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0
