"""A sweep's results columns are the union of what its runs give: a grid that turns the restbus on in some runs
has the restbus columns (empty in the others), whichever run comes first."""
from __future__ import annotations

from pathlib import Path

from hil.batch.results import results_schema
from hil.batch.spec import expand, load_spec
from hil.batch.sweep import _metric_columns
from hil.rig.master import run_scenario


def _spec(tmp_path: Path, dbcs: str) -> Path:
    path = tmp_path / "spec.toml"
    path.write_text(f'scenario = "restbus_ford"\nseeds = 1\n[set]\n"run.duration_s" = 0.01\n'
                    f'[grid]\n"restbus.dbc" = {dbcs}\n"bus.bitrate" = [1000000, 800000]\n')
    return path


def test_the_columns_are_the_union_over_the_runs_whichever_comes_first(tmp_path):
    for dbcs in ('["", "ford_lincoln_base_pt"]', '["ford_lincoln_base_pt", ""]'):
        spec = load_spec(_spec(tmp_path, dbcs))
        runs = expand(spec)
        names = results_schema(spec, runs, _metric_columns(runs)).names
        # the restbus run's own metrics, flattened as the results flatten them
        with_restbus = next(r for r in runs if r.values["restbus.dbc"])
        own = run_scenario(with_restbus.scenario.with_overrides({"run.duration_s": 2e-3}), None,
                           record=False).metrics
        assert own["restbus"]["messages"] == 149
        assert {"restbus.messages", "restbus.frames_sent"} <= set(names), dbcs
        assert len(names) == len(set(names))
