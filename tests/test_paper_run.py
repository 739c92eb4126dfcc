"""The paper reproduction end to end in --quick mode: files, every table cell, and condition 1 against 2."""
from __future__ import annotations

import copy
import json
import pytest

from hil.paper_runs import CONDITIONS
from hil.paper_tables import TABLE2_COLUMNS, TABLE2_GROUPS, TABLE2_ROWS, TABLE3_COLUMNS, TABLE3_ROWS

# Rows whose value depends on the sample grid rather than on the system (see the report): never compared.
GRID_ROWS = ("The minimum error (high-order)", "The minimum error (extended)")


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
    """The ideal rig samples at 10 kHz with a 50 us controller phase and holds the force for 100 us: an
    effective loop delay of about 1e-4 s against closed-loop time constants of 0.3 s and more, and observers
    discretised exactly (first-order hold), so trajectories should agree to about 1e-3 of their size (phi0 =
    0.35 rad, x up to 0.9 m), and figures of merit to a few percent: a settling time is a threshold crossing,
    which moves by (signal difference) / (slope) and is the most sensitive figure."""
    _, results, doc = reproduced
    assert doc["agreement_paper_vs_ideal_rig"]["agree"] is True
    p, i = doc["table2"]["conditions"]["paper"], doc["table2"]["conditions"]["ideal_rig"]
    for row in TABLE2_ROWS:
        for group in TABLE2_GROUPS:
            for col in TABLE2_COLUMNS:
                a, b = p[row][group][col]["ours"], i[row][group][col]["ours"]
                assert b == pytest.approx(a, rel=0.05, abs=0.02), (row, group, col)
    p, i = doc["table3"]["conditions"]["paper"], doc["table3"]["conditions"]["ideal_rig"]
    for row in TABLE3_ROWS:
        if row in GRID_ROWS:
            continue
        for col in TABLE3_COLUMNS:
            a, b = p[row][col]["ours"], i[row][col]["ours"]
            assert b == pytest.approx(a, rel=0.05, abs=0.01), (row, col)
    for run in doc["agreement_paper_vs_ideal_rig"]["runs"].values():
        assert run["max_abs_phi_rad"] <= 5e-3 and run["max_abs_x_m"] <= 5e-3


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
