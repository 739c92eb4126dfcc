"""Verdicts: the ``[expect]`` section of a scenario checked against a run's (or a node's) metrics.

Each key of ``[expect]`` that is set (``stabilized = true``, a bound >= 0) is one expectation; its outcome is
held, failed or skipped (a quantity that side of the rig cannot see, such as the firmware's SAFE entries on
the plant node). A failed expectation is one line of the summary and makes the exit code 1; ``--junit FILE``
writes them as a JUnit XML report, one test case each, which CI systems read.
"""
from __future__ import annotations

import argparse
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from hil.rig.scenario import Scenario

# expect key -> (metrics.json key, what it bounds, unit)
BOUNDS = {
    "settling_time_phi_max_s": ("settling_time_phi_s", "settling time of phi (2%)", "s"),
    "settling_time_x_max_s": ("settling_time_x_s", "settling time of x (2%)", "s"),
    "abs_x_max_m": ("max_abs_x_m", "max |x|", "m"),
    "frames_rejected_max": ("frames_rejected", "frames rejected", ""),
    "safe_entries_max": ("safe_entries", "SAFE entries", ""),
}


@dataclass(frozen=True)
class Outcome:
    """One expectation: ``key`` of [expect], ``status`` ("held", "failed", "skipped") and a one-line message."""

    key: str
    status: str
    message: str

    @property
    def failed(self) -> bool:
        return self.status == "failed"


def check(sc: Scenario, metrics: Mapping[str, Any]) -> list[Outcome]:
    """The outcome of every expectation set in ``sc`` against ``metrics`` (metrics.json of a run or node).

    A metric the side does not report (absent from ``metrics``) makes its expectation skipped; a settling
    time that never came (``None``) fails its bound.
    """
    out: list[Outcome] = []
    if sc["expect.stabilized"]:
        ok = bool(metrics.get("stabilized"))
        why = "" if ok else (" (interrupted)" if metrics.get("interrupted") else
                             " (fell past horizontal)" if metrics.get("fell") else "")
        out.append(Outcome("expect.stabilized", "held" if ok else "failed",
                           f"expect.stabilized: {'stabilized' if ok else 'not stabilized'}{why}"))
    for key, (metric, what, unit) in BOUNDS.items():
        bound = sc[f"expect.{key}"]
        if bound == -1:
            continue
        name = f"expect.{key}"
        limit = f"{bound:g}{' ' + unit if unit else ''}"
        present, value = _metric(metrics, metric)
        if not present:
            out.append(Outcome(name, "skipped", f"{name}: {what} not observable on this side"))
            continue
        if value is None:
            out.append(Outcome(name, "failed", f"{name}: {what} never came, bound {limit}"))
            continue
        ok = value <= bound
        shown = f"{value:.4g}{' ' + unit if unit else ''}" if isinstance(value, float) else f"{value}"
        out.append(Outcome(name, "held" if ok else "failed",
                           f"{name}: {what} {shown} {'<=' if ok else '>'} {limit}"))
    return out


def _metric(m: Mapping[str, Any], name: str) -> tuple[bool, Any]:
    """(present, value) of a metric; a run's metrics.json gives |x| and SAFE entries under other names."""
    if name in m:
        return True, m[name]
    if name == "max_abs_x_m" and "overshoot_x_m" in m:
        return True, None if m["overshoot_x_m"] is None else abs(m["overshoot_x_m"])
    if name == "safe_entries" and "timeouts" in m.get("firmware", {}):
        return True, m["firmware"]["timeouts"]
    return False, None


def failed_lines(outcomes: list[Outcome]) -> list[str]:
    """The summary's lines: one per failed expectation."""
    return [f"FAILED {o.message}" for o in outcomes if o.failed]


def junit_path(text: str) -> Path:
    """``--junit FILE``, checked before anything runs (argparse type): a file name whose folder exists or can be
    created and is writable, so that the verdict is never lost after a run."""
    if not text.strip():
        raise argparse.ArgumentTypeError("must name a file, got an empty name")
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a folder, not a file")
    folder = path.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir() or not os.access(folder, os.W_OK) or str(path.resolve()).startswith(("/proc/", "/sys/")):
        raise argparse.ArgumentTypeError(f"{text!r} cannot be written ({folder} is not a writable folder)")
    return path


def write_junit(path: Path, outcomes: list[Outcome], *, suite: str, time_s: float = 0.0) -> None:
    """A JUnit XML report: one testsuite ``suite``, one testcase per expectation."""
    failures = sum(o.failed for o in outcomes)
    skipped = sum(o.status == "skipped" for o in outcomes)
    root = ET.Element("testsuites", name="cartpole-hil", tests=str(len(outcomes)), failures=str(failures))
    ts = ET.SubElement(root, "testsuite", name=suite, tests=str(len(outcomes)), failures=str(failures),
                       errors="0", skipped=str(skipped), time=f"{time_s:.3f}")
    for o in outcomes:
        case = ET.SubElement(ts, "testcase", classname=suite, name=o.key, time="0")
        if o.failed:
            ET.SubElement(case, "failure", message=o.message, type="expectation").text = o.message
        elif o.status == "skipped":
            ET.SubElement(case, "skipped", message=o.message)
        else:
            ET.SubElement(case, "system-out").text = o.message
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ET.ElementTree(root).write(path, encoding="utf-8", xml_declaration=True)
