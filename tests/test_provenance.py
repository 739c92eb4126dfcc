"""A run records what it was made with: package versions, the FMU's sha256 and the gains' hash."""
from __future__ import annotations

import hashlib
import importlib.metadata
import json

from controller.design import DesignConfig, cached_design
from hil.rig.master import run_scenario
from hil.outputs.provenance import gains_hash
from hil.rig.scenario import load_scenario
from hil.rig.wiring import reference_params


def test_metrics_and_scenario_record_versions_fmu_and_gains(tmp_path, fmu_path) -> None:
    sc = load_scenario(None, ["run.progress=false", "run.duration_s=0.05", "record.rerun=false"])
    run_scenario(sc, tmp_path, fmu_path=fmu_path)
    prov = json.loads((tmp_path / "metrics.json").read_text())["provenance"]
    for name in ("cartpole-hil", "python-can", "cantools", "fmpy", "cvxpy", "clarabel"):
        assert prov["versions"][name] == importlib.metadata.version(name), name
    assert prov["fmu_sha256"] == hashlib.sha256(fmu_path.read_bytes()).hexdigest()
    gains = cached_design(DesignConfig(params=reference_params(sc)))
    what = {k: v for k, v in gains.items() if k not in ("solve_time_s", "design_sources")}  # not how it was made
    canonical = json.dumps(what, sort_keys=True, separators=(",", ":")).encode()
    assert prov["gains_sha256"] == hashlib.sha256(canonical).hexdigest()
    # the solver's wall time and the design code's digest do not change it; any gain does
    assert gains_hash({**gains, "solve_time_s": 99.0, "design_sources": "x"}) == prov["gains_sha256"]
    assert gains_hash({**gains, "lqr": {"K": [v + 1e-12 for v in gains["lqr"]["K"]]}}) != prov["gains_sha256"]
    text = (tmp_path / "scenario.toml").read_text()
    assert f"# fmu sha256 {prov['fmu_sha256']}" in text and f"python-can {prov['versions']['python-can']}" in text
    assert load_scenario(tmp_path / "scenario.toml").as_dict() == sc.as_dict()  # still a scenario that reruns
