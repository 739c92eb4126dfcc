"""Design: LQR against the paper, LMI solution independently checked, T-S model exactness, gains file."""
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from controller import fuzzy
from controller.design import (
    DesignConfig,
    cached_design,
    check_pdc_solution,
    design,
    load_gains,
    save_gains,
    validate_gains,
)
from controller.errors import ConfigError, DesignError
from plant_fmu.reference import PlantParams, derivatives


@pytest.fixture(scope="module")
def solved_cache(tmp_path_factory):
    """cached_design() of the default config into an empty cache: it solves (design()'s own document) and writes
    the gains file; the document and the folder. The cache tests start from copies of the folder."""
    cache = tmp_path_factory.mktemp("design-cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("CARTPOLE_HIL_CACHE", str(cache))
        return cached_design(DesignConfig()), cache


@pytest.fixture(scope="module")
def doc(solved_cache):
    """The default design (solved once for this module)."""
    return solved_cache[0]


@pytest.fixture(scope="module")
def decay1():
    """The design for decay rate 1/s (solved once for this module)."""
    return design(DesignConfig(decay_rate=1.0))


def _copy_of(solved_cache, tmp_path, monkeypatch):
    """A fresh copy of the solved cache folder (tmp_path/cache), made the cache."""
    cache = tmp_path / "cache"
    shutil.copytree(solved_cache[1], cache)
    monkeypatch.setenv("CARTPOLE_HIL_CACHE", str(cache))
    return cache


def test_lqr_gain_matches_paper_with_g_981(doc):
    np.testing.assert_allclose(doc["lqr"]["K"], [-7.0711, -8.6224, -62.6499, -19.2600], atol=5e-5)


def test_lqr_gain_with_g_98():
    from controller.design import linearize_plant, lqr_gain

    k = lqr_gain(*linearize_plant(PlantParams(g=9.8)), np.diag([50.0, 1, 50, 1]), 1.0)
    np.testing.assert_allclose(k, [-7.0711, -8.6248, -62.6143, -19.2590], atol=5e-5)


def _rule_matrices(doc):
    p = PlantParams(**doc["plant"])
    z_min = [doc["ts"]["bounds"][f"z{i}"][0] for i in range(1, 5)]
    z_max = [doc["ts"]["bounds"][f"z{i}"][1] for i in range(1, 5)]
    mats = [fuzzy.ts_matrices(fuzzy.corner(m, z_min, z_max), p) for m in range(16)]
    return p, z_min, z_max, mats


def test_lmi_solution_passes_independent_check(doc):
    _, _, _, mats = _rule_matrices(doc)
    s = np.array(doc["ts"]["S"])
    f = np.array(doc["ts"]["F"])
    h = [f[m:m + 1] @ s for m in range(16)]
    check_pdc_solution([a for a, _ in mats], [b for _, b in mats], s, h, 0.0)
    assert np.linalg.eigvalsh(s).min() > 0
    # the check is not vacuous: a destabilising gain on one rule is rejected
    h_bad = list(h)
    h_bad[5] = -h_bad[5]
    with pytest.raises(DesignError, match="block"):
        check_pdc_solution([a for a, _ in mats], [b for _, b in mats], s, h_bad, 0.0)


def test_every_rule_closed_loop_is_hurwitz(doc):
    _, _, _, mats = _rule_matrices(doc)
    for m, (a, b) in enumerate(mats):
        f = np.array(doc["ts"]["F"][m]).reshape(1, 2)
        assert np.linalg.eigvals(a - b @ f).real.max() < 0, m
    p = PlantParams(**doc["plant"])
    z_min = [doc["ref11"]["bounds"][f"z{i}"][0] for i in range(1, 5)]
    z_max = [doc["ref11"]["bounds"][f"z{i}"][1] for i in range(1, 5)]
    for m in range(16):
        a, b = fuzzy.ts4_matrices(fuzzy.corner(m, z_min, z_max), p)
        k = np.array(doc["ref11"]["F"][m]).reshape(1, 4)
        assert np.linalg.eigvals(a - b @ k).real.max() < 0, m


def test_decay_rate_is_certified(decay1):
    _, _, _, mats = _rule_matrices(decay1)
    for m, (a, b) in enumerate(mats):
        f = np.array(decay1["ts"]["F"][m]).reshape(1, 2)
        assert np.linalg.eigvals(a - b @ f).real.max() < -1.0 + 1e-6


def test_weights_nonnegative_sum_to_one_and_model_exact(doc):
    p, z_min, z_max, mats = _rule_matrices(doc)
    phi_max, phi_dot_max = doc["design_inputs"]["phi_max"], doc["design_inputs"]["phi_dot_max"]
    u = 3.0
    for phi in np.linspace(-phi_max, phi_max, 21):
        for phi_dot in np.linspace(-phi_dot_max, phi_dot_max, 11):
            z = fuzzy.premises(phi, phi_dot, p.m_p, p.m_c, p.l)
            w = fuzzy.weights(fuzzy.memberships(z, z_min, z_max))
            assert w.min() >= 0 and abs(w.sum() - 1) < 1e-12
            a = sum(wm * am for wm, (am, _) in zip(w, mats))
            b = sum(wm * bm for wm, (_, bm) in zip(w, mats))
            # the blended T-S model reproduces the nonlinear phi_ddot of the reference plant exactly
            phi_ddot = (a @ [phi, phi_dot] + b.ravel() * u)[1]
            assert phi_ddot == pytest.approx(derivatives(0.0, 0.0, phi, phi_dot, u, 0.0, p)[3], abs=1e-10)
            assert fuzzy.blend16(list(range(16)), *fuzzy.memberships(z, z_min, z_max)) == pytest.approx(
                float(w @ np.arange(16)))


def test_ref11_model_is_exact(doc):
    p = PlantParams(**doc["plant"])
    z_min, z_max = fuzzy.premise_bounds(p, 0.7, 3.0)
    for phi, phi_dot, u in [(0.3, -1.0, 2.0), (-0.6, 2.5, -5.0), (1e-12, 0.5, 1.0)]:
        z = fuzzy.premises(phi, phi_dot, p.m_p, p.m_c, p.l)
        w = fuzzy.weights(fuzzy.memberships(z, z_min, z_max))
        mats = [fuzzy.ts4_matrices(fuzzy.corner(m, z_min, z_max), p) for m in range(16)]
        xdot = sum(wm * (am @ [0.0, 0.0, phi, phi_dot] + bm.ravel() * u) for wm, (am, bm) in zip(w, mats))
        np.testing.assert_allclose(xdot, derivatives(0.0, 0.0, phi, phi_dot, u, 0.0, p), atol=1e-10)


def test_infeasible_lmis_name_region_and_decay_rate():
    with pytest.raises(DesignError, match=r"region .*decay rate 1000"):
        design(DesignConfig(decay_rate=1000.0))


@pytest.mark.parametrize("kwargs, field", [({"phi_max": 2.0}, "phi_max"), ({"phi_dot_max": -1.0}, "phi_dot_max"),
                                           ({"decay_rate": -0.1}, "decay_rate"), ({"solver": "MOSEK"}, "solver"),
                                           ({"lqr_M": (1.0, 2.0)}, "lqr_M")])
def test_config_is_validated(kwargs, field):
    with pytest.raises(ConfigError, match=field):
        DesignConfig(**kwargs)


def test_gains_file_round_trip_and_validation(doc, tmp_path):
    path = tmp_path / "gains.json"
    save_gains(doc, path)
    assert load_gains(path)["lqr"]["K"] == doc["lqr"]["K"]
    bad = json.loads(path.read_text())
    bad["ts"]["F"][3] = [1.0]
    path.write_text(json.dumps(bad))
    with pytest.raises(ConfigError, match=r"ts\.F"):
        load_gains(path)
    bad["ts"]["F"][3] = doc["ts"]["F"][3]
    del bad["ref11"]
    with pytest.raises(ConfigError, match="ref11"):
        validate_gains(bad)
    path.write_text("{not json")
    with pytest.raises(ConfigError, match="gains file"):
        load_gains(path)


def test_cached_design_keyed_by_config(solved_cache, decay1, tmp_path, monkeypatch):
    """The solve into an empty cache wrote one file named by the config's digest; the same config then reads it
    back (no solve) as the document solved; another config is solved (here design() returns that config's own
    document, solved by the decay1 fixture) and written beside it."""
    import controller.design as d

    first, _ = solved_cache
    cache = _copy_of(solved_cache, tmp_path, monkeypatch)
    cfg = DesignConfig()
    files = list(cache.glob("gains-*.json"))
    assert len(files) == 1 and cfg.digest() in files[0].name
    solved = []
    monkeypatch.setattr(d, "design", lambda c: solved.append(c) or decay1)
    assert cached_design(cfg) == first and solved == []
    other_cfg = DesignConfig(decay_rate=1.0)
    other = cached_design(other_cfg)
    assert solved == [other_cfg] and other["version"] != first["version"]
    assert len(list(cache.glob("gains-*.json"))) == 2 and cached_design(other_cfg) == decay1 and len(solved) == 1


def test_block_check_is_independent_of_the_constraint_builder(monkeypatch):
    # a wrong block formula in the cvxpy constraints (here +B H instead of -B H) must not pass the check
    import controller.design as d

    right_blocks = d._blocks

    def wrong_blocks(a_list, b_list, s, h_list, alpha):
        return right_blocks(a_list, [-b for b in b_list], s, h_list, alpha)

    monkeypatch.setattr(d, "_blocks", wrong_blocks)
    with pytest.raises(DesignError, match="rejected: block"):
        d.design()


def _lyapunov_reference(p, z_min, z_max, s, f, alpha, z):
    """Loop version from the fuzzy module: max eigenvalue of A_cl' P + P A_cl + 2 alpha P at z."""
    a, b = fuzzy.ts_matrices(z, p)
    w = fuzzy.weights(fuzzy.memberships(z, z_min, z_max))
    acl = a - b @ (w @ f).reshape(1, 2)
    pm = np.linalg.inv(s)
    return np.linalg.eigvalsh(acl.T @ pm + pm @ acl + 2 * alpha * pm).max()


def test_lyapunov_decreases_on_the_blended_closed_loop_with_margin(doc):
    from controller.design import check_lyapunov

    p, z_min, z_max, _ = _rule_matrices(doc)
    s, f = np.array(doc["ts"]["S"]), np.array(doc["ts"]["F"])
    worst = check_lyapunov(p, z_min, z_max, s, f, 0.0, n_points=20000)
    # lmi_margin = 1e-3 (relative to tr S) leaves about -7e-3 (1e-7 leaves -7e-7): a margin, not rounding
    assert worst < -1e-3
    rng = np.random.default_rng(1)
    span = np.subtract(z_max, z_min)
    ref = max(_lyapunov_reference(p, z_min, z_max, s, f, 0.0, list(z_min + span * rng.random(4))) for _ in range(300))
    assert worst >= ref - 1e-9  # the vectorised check finds at least the loop's worst point
    # not vacuous: halving the angle gains leaves the pendulum unstabilised somewhere in the box
    with pytest.raises(DesignError, match="not decreasing"):
        check_lyapunov(p, z_min, z_max, s, f * [0.5, 1.0], 0.0, n_points=2000)


def test_decay_rate_certified_by_lyapunov_check(decay1):
    from controller.design import check_lyapunov

    p, z_min, z_max, _ = _rule_matrices(decay1)
    s, f = np.array(decay1["ts"]["S"]), np.array(decay1["ts"]["F"])
    assert check_lyapunov(p, z_min, z_max, s, f, 1.0) < 0
    with pytest.raises(DesignError, match="not decreasing"):
        check_lyapunov(p, z_min, z_max, s, f, 3.0)


def test_source_digest_covers_the_code_that_shapes_the_gains(tmp_path, monkeypatch):
    import sys

    from controller.design import DESIGN_MODULES, source_digest

    assert {"controller.design", "controller.fuzzy", "plant_fmu.reference"} <= set(DESIGN_MODULES)
    # a one-byte change in a copy of fuzzy.py (imported under another name) changes the digest
    fake = tmp_path / "fuzzy_copy.py"
    fake.write_bytes(Path(fuzzy.__file__).read_bytes())
    monkeypatch.syspath_prepend(str(tmp_path))
    before = source_digest(("fuzzy_copy",), ())
    fake.write_bytes(fake.read_bytes() + b"#")
    source_digest.cache_clear()
    sys.modules.pop("fuzzy_copy", None)
    assert source_digest(("fuzzy_copy",), ()) != before
    source_digest.cache_clear()


def test_cached_design_keyed_by_design_sources(solved_cache, tmp_path, monkeypatch):
    """The gains file of the solve is named by the design sources' digest too: edited design code (another
    digest) solves again (design() here returns the solved document: what is checked is that it is called)."""
    import controller.design as d

    cache = _copy_of(solved_cache, tmp_path, monkeypatch)
    cfg = DesignConfig()
    first = d.cached_design(cfg)
    assert first == solved_cache[0] and first["design_sources"] == d.source_digest()
    # edited design code (another digest) must not reuse the gains solved by the old code
    monkeypatch.setattr(d, "source_digest", lambda: "0123456789abcdef")
    solved = []
    monkeypatch.setattr(d, "design", lambda c: solved.append(c) or first)
    d.cached_design(cfg)
    assert solved == [cfg] and len(list(cache.glob("gains-*.json"))) == 2
    d.cached_design(cfg)
    assert solved == [cfg]


def test_design_command_writes_the_gains_the_rig_uses(solved_cache, tmp_path, monkeypatch) -> None:
    """`cartpole-hil design` with no options designs for the rig's default region, so its gains.json reruns the
    default scenario with the same gains (the rig's from a cache holding this module's solve of the default
    config: the command solves on its own)."""
    import json

    from hil.cli.main import main

    _copy_of(solved_cache, tmp_path, monkeypatch)
    from hil.rig.scenario import load_scenario
    from hil.rig.wiring import gains_for

    assert main(["design", "--out", str(tmp_path / "gains.json")]) == 0
    written = json.loads((tmp_path / "gains.json").read_text())
    used = gains_for(load_scenario(None))
    assert written["design_inputs"] == used["design_inputs"]  # region 12 rad/s, not the 4 rad/s it once had
    assert np.allclose(written["ts"]["F"], used["ts"]["F"], rtol=1e-6, atol=1e-6)
    assert np.allclose(written["lqr"]["K"], used["lqr"]["K"], rtol=0, atol=1e-9)


def test_an_infeasible_design_names_the_scenario_keys_that_made_it_so():
    """A 1000 kg pendulum on the default cart: no T-S PDC gains for the default region. The rig's error names
    the scenario keys away from their defaults (plant.m_p, plant.b_cart), not the others, with the LMI region."""
    from hil.errors import ConfigError as ScenarioError
    from hil.rig.scenario import load_scenario
    from hil.rig.wiring import DESIGN_KEYS, gains_for

    sc = load_scenario(None, ["plant.m_p=1000", "plant.b_cart=1.0"])
    with pytest.raises(ScenarioError) as err:
        gains_for(sc)
    msg = str(err.value)
    assert msg.startswith("scenario keys plant.m_p = 1000.0, plant.b_cart = 1.0 (the plant the gains are designed for): ")
    assert "T-S PDC LMIs are infeasible for region |phi| <= 0.785398 rad" in msg and "controller.gains" in msg
    assert not any(f"plant.{k} " in msg for k in DESIGN_KEYS if k not in ("m_p", "b_cart"))
