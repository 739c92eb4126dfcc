"""Processor-in-the-loop against software-in-the-loop: a PIL run's trace beside its SIL twin's.

The twin is the same scenario with the host build of the same C firmware (``qemu-m4`` -> ``c``,
``qemu-m4-float`` -> ``c-float``), run in lockstep in this process (a second or two for 10 s). Per trace column
metrics.json ``sil_difference`` gives where the PIL trace first departs from the twin's (tick and time) and the
largest difference over the run; ``identical`` says whether the two traces are equal bit for bit. Where they
differ the arithmetic did: docs/pil.md explains what (the soft-float and FPU operations are IEEE 754 and
correctly rounded on both sides; newlib's sin and cos and their single-precision sinf / cosf are not glibc's).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import numpy as np

from hil.outputs.recorder import TRACE_COLUMNS
from hil.rig.scenario import Scenario

SIL_TWIN = {"qemu-m4": "c", "qemu-m4-float": "c-float"}


def sil_difference(scenario: Scenario, trace: Mapping[str, np.ndarray], *, fmu_path: Path | None) -> dict[str, Any]:
    """metrics.json ``sil_difference`` of a PIL run: its trace against its SIL twin's, column by column."""
    from hil.outputs.compare import divergence
    from hil.rig.master import run_scenario

    twin_fw = SIL_TWIN[scenario["controller.firmware"]]
    twin = run_scenario(scenario.with_overrides({"controller.firmware": twin_fw, "run.progress": False}), None,
                        record=False, fmu_path=fmu_path)
    ref, t = twin.trace, twin.trace["t"]
    divs, _ = divergence(ref, trace) if t.size and trace["t"].size else ([], False)
    columns: dict[str, Any] = {}
    for d in divs:
        first = None if d.first_t is None else int(np.searchsorted(t, d.first_t))
        columns[d.column] = {"first_tick": first, "first_t_s": d.first_t, "max_abs": d.max_abs,
                             "max_t_s": None if d.first_t is None else d.max_t}
    same = t.size == trace["t"].size and all(  # bit for bit, as trace.csv writes them (-0 is not 0)
        np.array_equal(np.asarray(ref[c], dtype=float).view(np.uint64),
                       np.asarray(trace[c], dtype=float).view(np.uint64)) for c in TRACE_COLUMNS)
    return {"against": twin_fw, "identical": bool(same), "ticks": int(t.size), "columns": columns,
            "settling_time_phi_s": twin.metrics["settling_time_phi_s"],
            "settling_time_x_s": twin.metrics["settling_time_x_s"]}


def realtime_metrics(period_s: float, ticks: int, lost: int, counters: Mapping[str, Any], drain_s: float,
                     **extra: Any) -> dict[str, Any]:
    """metrics.json ``pil_realtime`` of a target that ticked on its own SysTick: its ``ticks``, the ticks it
    ``lost``, the ticks that found no new encoder frame (its E2E ``nonewdata``, from the firmware's
    ``counters``) and their share, and how long its STOP answer took (``drain_s``); ``extra`` keys beside."""
    stale = counters["e2e_status"]["nonewdata"] if counters["e2e_status"] else None
    return {"period_s": period_s, "ticks": ticks, "ticks_lost": lost, "ticks_without_new_frame": stale, **extra,
            "stop_answer_s": drain_s,  # over a round trip: frames still queued on the link at the end
            "late_or_lost_fraction": ((lost + (stale or 0)) / (ticks + lost)) if ticks + lost else None}


def run_realtime(scenario: Scenario, out_dir: Path | None, *, fmu_path: Path | None = None) -> Any:
    """Real-time PIL: the target ticks on its own SysTick at controller.period_s (QEMU without -icount), the
    plant node runs on the wall clock and talks to it over the slcan link (hil.realtime.nodes.run_plant_node).

    Returns the plant node's result, its metrics with ``target`` and ``pil_realtime`` (the target's ticks, the
    ticks lost, the ticks that found no new encoder frame, and their share), written to metrics.json.
    """
    from hil.outputs import files
    from hil.outputs.recorder import write_metrics
    from hil.realtime.nodes import run_plant_node
    from hil.rig.wiring import make_firmware

    fw = make_firmware(scenario, lambda: 0.0)
    try:
        fw.start_realtime(scenario["controller.period_s"], scenario["controller.phase"])
        res = run_plant_node(scenario, fw.bus, out_dir=out_dir, fmu_path=fmu_path)
        ticks, lost = fw.stop_realtime()
        counters = fw.counters()
        m = res.metrics
        m["firmware"] = counters
        m["target"] = fw.target_metrics()
        m["pil_realtime"] = realtime_metrics(scenario["controller.period_s"], ticks, lost, counters, fw.rt_drain_s,
                                             force_commands_received=m["frames_received"])
    finally:
        fw.close()
    if out_dir is not None:
        files.write_atomic(Path(out_dir) / "metrics.json", lambda tmp: write_metrics(tmp, m))
    return res
