"""Verdicts: [expect] checked against metrics, the JUnit report, and the exit code of a fallen run."""
from __future__ import annotations

import json
import subprocess
import sys
import xml.etree.ElementTree as ET

import pytest

from hil.errors import ConfigError
from hil.rig.expect import check, write_junit
from hil.rig.scenario import example_names, load_scenario

RUN = {"stabilized": True, "fell": False, "interrupted": False, "settling_time_phi_s": 3.2,
       "settling_time_x_s": None, "overshoot_x_m": -0.9, "frames_rejected": 4, "firmware": {"timeouts": 1}}


def _outcomes(*overrides: str, metrics=RUN) -> dict[str, tuple[str, str]]:
    return {o.key: (o.status, o.message) for o in check(load_scenario(None, list(overrides)), metrics)}


def test_nothing_is_expected_by_default():
    assert _outcomes() == {}


def test_each_bound_holds_or_fails_against_its_metric():
    got = _outcomes("expect.stabilized=true", "expect.settling_time_phi_max_s=3.0", "expect.abs_x_max_m=0.9",
                    "expect.frames_rejected_max=4", "expect.safe_entries_max=0", "expect.settling_time_x_max_s=9")
    assert got["expect.stabilized"][0] == "held"
    assert got["expect.settling_time_phi_max_s"] == ("failed", "expect.settling_time_phi_max_s: settling time "
                                                     "of phi (2%) 3.2 s > 3 s")
    assert got["expect.abs_x_max_m"][0] == "held"  # |x| from the signed overshoot: 0.9 <= 0.9
    assert got["expect.frames_rejected_max"][0] == "held"
    assert got["expect.safe_entries_max"] == ("failed", "expect.safe_entries_max: SAFE entries 1 > 0")
    assert got["expect.settling_time_x_max_s"] == ("failed", "expect.settling_time_x_max_s: settling time of x "
                                                   "(2%) never came, bound 9 s")


def test_a_fallen_run_fails_stabilized_and_a_side_that_cannot_see_a_quantity_skips_it():
    plant = {"stabilized": False, "fell": True, "interrupted": False, "max_abs_x_m": 3.0, "frames_rejected": 0}
    got = _outcomes("expect.stabilized=true", "expect.safe_entries_max=0", "expect.abs_x_max_m=1", metrics=plant)
    assert got["expect.stabilized"] == ("failed", "expect.stabilized: not stabilized (fell past horizontal)")
    assert got["expect.safe_entries_max"][0] == "skipped"
    assert got["expect.abs_x_max_m"][0] == "failed"


def test_bounds_are_validated():
    with pytest.raises(ConfigError, match=r"'expect.abs_x_max_m' must be in \[0, 1000\], or -1 for no bound, got -0.5"):
        load_scenario(None, ["expect.abs_x_max_m=-0.5"])


def test_junit_report_has_one_case_per_expectation(tmp_path):
    outcomes = check(load_scenario(None, ["expect.stabilized=true", "expect.safe_entries_max=0",
                                          "expect.frames_rejected_max=10"]), RUN)
    write_junit(tmp_path / "r.xml", outcomes, suite="run defaults", time_s=1.5)
    root = ET.parse(tmp_path / "r.xml").getroot()
    (suite,) = root.findall("testsuite")
    assert (suite.get("tests"), suite.get("failures"), suite.get("skipped")) == ("3", "1", "0")
    cases = {c.get("name"): c for c in suite.findall("testcase")}
    assert set(cases) == {"expect.stabilized", "expect.safe_entries_max", "expect.frames_rejected_max"}
    assert cases["expect.safe_entries_max"].find("failure").get("message") == "expect.safe_entries_max: SAFE entries 1 > 0"
    assert cases["expect.stabilized"].find("failure") is None


def test_a_fallen_run_exits_1_naming_the_failed_expectation(tmp_path):
    """A motor too weak to catch the pendulum: every file is written, the summary names what failed, exit 1."""
    out = tmp_path / "fell"
    res = subprocess.run([sys.executable, "-m", "hil.cli", "run", "--out", str(out), "--junit", str(tmp_path / "j.xml"),
                          "--set", "run.duration_s=2", "--set", "run.progress=false", "--set", "actuator.u_max=2",
                          "--set", "record.rerun=false", "--set", "expect.stabilized=true",
                          "--set", "expect.safe_entries_max=0"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 1, res.stderr
    lines = res.stdout.splitlines()
    assert lines[0] == "run defaults: law integrated, observer hoicd, lockstep, bus channel model"
    assert "  FAILED expect.stabilized: not stabilized (fell past horizontal)" in lines
    assert not any("safe_entries" in line and "FAILED" in line for line in lines)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["fell"] is True and (out / "trace.csv").exists() and (out / "can.blf").exists()
    failures = ET.parse(tmp_path / "j.xml").getroot().iter("failure")
    assert [f.get("message") for f in failures] == ["expect.stabilized: not stabilized (fell past horizontal)"]


@pytest.mark.slow  # seven 10 s lockstep runs
@pytest.mark.parametrize("name", example_names())
def test_shipped_scenarios_meet_their_expectations(name):
    from hil.rig.master import run_scenario

    sc = load_scenario(name, ["run.progress=false"])
    outcomes = check(sc, run_scenario(sc, None, record=False).metrics)
    assert len(outcomes) >= 4 and [o.message for o in outcomes if o.status != "held"] == []


@pytest.mark.parametrize("junit, why", [("", "empty name"), ("/proc/verdict.xml", "cannot be written"),
                                        (".", "is a folder")])
def test_a_junit_file_that_cannot_be_written_is_refused_before_the_run(tmp_path, junit, why):
    out = tmp_path / "never"
    res = subprocess.run([sys.executable, "-m", "hil.cli", "run", "--junit", junit, "--out", str(out)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and len(res.stderr.splitlines()) == 1 and why in res.stderr, res.stderr
    assert not out.exists()  # refused before anything ran
