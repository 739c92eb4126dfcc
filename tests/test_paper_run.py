"""The paper reproduction end to end in --quick mode: files, every table cell, and condition 1 against 2."""
from __future__ import annotations

import copy
import json
import pytest

from hil.paper_runs import CONDITIONS
from hil.paper_tables import TABLE2_COLUMNS, TABLE2_GROUPS, TABLE2_ROWS, TABLE3_COLUMNS, TABLE3_ROWS


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory):
    from hil.paper import reproduce

    out = tmp_path_factory.mktemp("paper")
    results = reproduce(out, quick=True, workers=2, progress=False)
    return out, results, json.loads((out / "paper.json").read_text())


def test_writes_report_json_figures_and_one_recording_per_experiment(reproduced):
    out, results, _ = reproduced
    for name in ("report.md", "paper.json", "fig5.png", "controllers.rrd", "observers.rrd",
                 "observers_disturbed.rrd"):
        assert (out / name).stat().st_size > 0, name
    for cond in CONDITIONS:
        for fig in (2, 3, 4, 6, 7):
            assert (out / f"fig{fig}_{cond}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = (out / "report.md").read_text()
    for claim in results["claims"]:
        assert claim["claim"] in report


def test_paper_json_has_every_cell_of_tables_2_and_3_for_the_three_conditions(reproduced):
    _, _, doc = reproduced
    t2, t3 = doc["table2"]["conditions"], doc["table3"]["conditions"]
    assert set(t2) == set(t3) == set(CONDITIONS)
    for cond in CONDITIONS:
        for row in TABLE2_ROWS:
            for group in TABLE2_GROUPS:
                for col in TABLE2_COLUMNS:
                    cell = t2[cond][row][group][col]
                    assert cell["paper"] == doc["table2"]["paper"][row][group][col]
                    assert isinstance(cell["ours"], float) or (cond == "realistic_rig" and cell["ours"] is None)
        for row in TABLE3_ROWS:
            for col in TABLE3_COLUMNS:
                cell = t3[cond][row][col]
                assert set(cell) == {"paper", "ours", "rel_diff"}
                assert isinstance(cell["ours"], float) or (cond == "realistic_rig" and cell["ours"] is None)


def test_conditions_1_and_2_agree(reproduced):
    """Each ideal-rig run against condition 1 of the same structure (with an observer: x_dot from a HOICD on
    x, as the firmware). The rig's loop delay is about 1e-4 s (10 kHz sampling, 50 us controller phase, force
    held 100 us): against closed-loop time constants of 0.3 s and observer time constants of 3-10 ms the
    trajectories differ by at most about 1e-3 rad and 1.7e-3 m (a 0.04 N force step adds drift in the observer
    runs), so 2e-3 along the trajectory and 2% on each figure (a settling time is a threshold crossing: the
    most sensitive)."""
    _, _, doc = reproduced
    agreement = doc["agreement_paper_vs_ideal_rig"]
    assert agreement["agree"] is True
    p, i = doc["table2"]["conditions"]["paper"], doc["table2"]["conditions"]["ideal_rig"]
    for row in TABLE2_ROWS:
        for group in TABLE2_GROUPS:
            for col in TABLE2_COLUMNS:
                a, b = p[row][group][col]["ours"], i[row][group][col]["ours"]
                assert b == pytest.approx(a, rel=0.02), (row, group, col)
    like, rig = doc["metrics_paper_hoicd_x_dot"], doc["metrics"]["ideal_rig"]
    for exp in ("observers", "observers_disturbed"):
        for obs in ("hoicd", "eso"):
            for key in ("rms_error", "max_error", "response_s", "settling_time_x_s", "settling_time_phi_s",
                        "overshoot_x_m", "undershoot_phi_rad"):
                assert rig[exp][obs][key] == pytest.approx(like[exp][obs][key], rel=0.02), (exp, obs, key)
            # the ideal rig's force limit stays out of reach of what the observers ask for at start-up
            assert rig[exp][obs]["peak_abs_u_n"] < agreement["runs"][f"{exp}/{obs}"]["u_max_rig_n"]
    for name, run in agreement["runs"].items():
        assert run["max_abs_phi_rad"] <= 2e-3 and run["max_abs_x_m"] <= 2e-3, name


def test_claims_in_json_are_computed_from_the_metrics(reproduced):
    from hil.paper_claims import evaluate

    _, results, doc = reproduced
    assert doc["claims"] == evaluate(doc["metrics"])
    swapped = copy.deepcopy(doc["metrics"])
    for cond in CONDITIONS:
        for exp in ("observers", "observers_disturbed"):
            m = swapped[cond][exp]
            m["hoicd"], m["eso"] = m["eso"], m["hoicd"]
    before = {c["id"]: c["verdicts"] for c in doc["claims"]}
    after = {c["id"]: c["verdicts"] for c in evaluate(swapped)}
    assert before["hoicd_lower_rms"]["paper"] != after["hoicd_lower_rms"]["paper"]


def test_stability_limits_bracket_a_transition(reproduced):
    _, results, _ = reproduced
    for law, sweeps in results["sweeps"].items():
        for key, s in sweeps.items():
            stable = {v for v, ok in s["runs"] if ok}
            unstable = {v for v, ok in s["runs"] if not ok}
            if s["limit"] is not None:
                assert s["limit"] in stable, (law, key)
            if s["first_unstable"] is not None:
                assert s["first_unstable"] in unstable, (law, key)
            assert s["runs"][0][1], (law, key)  # the default scenario's value stabilises every controller
