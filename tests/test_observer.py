"""Observers: discrete filters against their continuous-time solution, and accuracy against Table 3."""
import json
import math
import subprocess
import sys

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from controller.design import cached_design
from controller.observers import Eso, Hoicd, eso_input_gain, eso_rhs, hoicd_rhs
from controller.simulate import simulate_closed_loop
from controller.errors import ConfigError


def test_defaults_have_the_papers_poles():
    from controller.observers import eso_matrices, hoicd_matrices

    a, b = hoicd_matrices(0.01, (1, 3, 3))
    # (s + 100)^3 = s^3 + 300 s^2 + 3e4 s + 1e6; a triple root's eigenvalues are ill-conditioned, so compare the
    # characteristic polynomial tightly and the poles loosely
    np.testing.assert_allclose(np.poly(a), [1.0, 300.0, 3e4, 1e6], rtol=1e-9)
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(a).real), [-100, -100, -100], rtol=1e-3)
    # unit DC gain from y to xh1 (the steady state of a constant input is xh = [y, 0, 0])
    np.testing.assert_allclose(-np.linalg.solve(a, b).ravel(), [1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(eso_matrices(0.01, (6, 11, 6))[0]).real),
                               [-300, -200, -100], rtol=1e-9)


def _signal(t):
    return 0.3 * math.sin(2.0 * t) + 0.1 * math.cos(7.0 * t)


def _continuous(rhs, t_end, extra=None):
    sol = solve_ivp(lambda t, s: rhs(s, _signal(t), t), (0, t_end), [0.0, 0.0, 0.0], rtol=1e-10, atol=1e-12,
                    dense_output=True)
    return sol.sol


@pytest.mark.parametrize("period_s", [1e-3, 5e-3])
def test_discrete_filters_match_continuous_solution(period_s):
    t_end = 1.0
    u = 2.0
    ref_h = _continuous(lambda s, y, t: hoicd_rhs(s, y), t_end)
    ref_e = _continuous(lambda s, y, t: eso_rhs(s, y, eso_input_gain(y, 0.2, 1.0, 1.0) * u), t_end)
    h, e = Hoicd(period_s), Eso(period_s)
    worst_h = worst_e = 0.0
    for k in range(int(round(t_end / period_s)) + 1):
        t = k * period_s
        wh, we = h.update(_signal(t)), e.update(_signal(t), u)
        worst_h = max(worst_h, abs(wh - ref_h(t)[1]))
        worst_e = max(worst_e, abs(we - ref_e(t)[1]))
    # exact for piecewise-linear input, so the error is second order in the period (measured 1.1e-5 and
    # 5.9e-5 at 1 ms, 25 times more at 5 ms) against transients of size 10..60 in xh2
    assert worst_h < 3e-5 * (period_s / 1e-3) ** 2
    assert worst_e < 1.5e-4 * (period_s / 1e-3) ** 2


def test_differentiator_is_exact_after_transient_for_a_ramp():
    h = Hoicd(1e-3)
    h.reset(0.0)
    for k in range(2000):
        w = h.update(0.5 * k * 1e-3)
    assert w == pytest.approx(0.5, abs=1e-9)


def test_eso_uses_physical_input_gain_sign():
    # phi_ddot = (... - u cos phi) / (l D): a push along +x accelerates the pendulum backwards
    assert eso_input_gain(0.0, 0.2, 1.0, 1.0) == pytest.approx(-1.0)
    assert eso_input_gain(math.pi / 3, 0.2, 1.0, 1.0) == pytest.approx(-0.5 / 1.15)


def test_reset_and_validation():
    h = Hoicd(1e-3)
    h.reset(0.4)
    assert h.update(0.4) == 0.0 and h.state == (0.4, 0.0, 0.0)
    with pytest.raises(ConfigError, match="eps"):
        Hoicd(1e-3, eps=0.0)
    with pytest.raises(ConfigError, match="beta"):
        Eso(1e-3, beta=(6, 11))


@pytest.fixture(scope="module")
def errors():
    gains = cached_design()  # the rig's default design, from the build cache (solved once)
    out = {}
    for observer in ("hoicd", "eso"):
        r = simulate_closed_loop("integrated", observer, gains=gains, duration=10.0)
        e = r["phi_dot_hat"] - r["phi_dot"]
        out[observer] = (float(np.sqrt(np.mean(e ** 2))), float(np.abs(e).max()))
        out[observer, "peaks"] = (float(np.abs(r["phi"]).max()), float(np.abs(r["phi_dot"]).max()))
    out["region"] = gains["design_inputs"]["phi_max"], gains["design_inputs"]["phi_dot_max"]
    return out


@pytest.mark.parametrize("observer", ["hoicd", "eso"])
def test_default_region_covers_the_observer_runs_with_margin(errors, observer):
    # observers started at zero kick the true phi_dot to about 9 rad/s: the default T-S region must contain
    # the whole run, 25 % to spare on both axes
    phi_max, phi_dot_max = errors["region"]
    peak_phi, peak_phi_dot = errors[observer, "peaks"]
    assert peak_phi_dot > 5.0  # the kick is there (the exact-state run stays below 1.5 rad/s)
    assert 1.25 * peak_phi <= phi_max and 1.25 * peak_phi_dot <= phi_dot_max


def test_observer_errors_against_table_3(errors):
    (rms_h, max_h), (rms_e, max_e) = errors["hoicd"], errors["eso"]
    # Table 3 without disturbance: max 10.89 (differentiator), 47.64 (ESO); the peak comes from starting the
    # observers at zero while phi(0) = pi/9, so it is reproduced within 25 %
    assert max_h == pytest.approx(10.89, rel=0.25)
    assert max_e == pytest.approx(47.64, rel=0.25)
    # the paper does not state the RMS window; over our 10 s both are below Table 3 (2.16, 6.58), same order
    assert 0.1 * 2.1564 < rms_h < 2.1564 and 0.1 * 6.5751 < rms_e < 6.5751
    assert rms_h < rms_e and max_h < max_e


def test_cached_coefficients_equal_a_fresh_discretisation():
    """The coefficient cache (keyed on the exact arguments) returns what foh_discretize computes now, on random
    periods, time constants and gains, and a second observer gets the same numbers."""
    from controller.observers import (Eso, Hoicd, _flat, eso_coefficients, eso_matrices, foh_discretize,
                                      hoicd_coefficients, hoicd_matrices)

    rng = np.random.default_rng(6)
    for _ in range(20):
        period, eps = float(rng.uniform(1e-4, 1e-2)), float(rng.uniform(1e-3, 0.1))
        coeffs = tuple(float(c) for c in rng.uniform(0.5, 12.0, size=3))
        phi, g0, g1 = foh_discretize(*hoicd_matrices(eps, coeffs), period)
        assert hoicd_coefficients(period, eps, coeffs) == _flat(phi, g0, g1)
        assert Hoicd(period, eps, coeffs).coefficients == Hoicd(period, eps, list(coeffs)).coefficients == \
            _flat(phi, g0, g1)
        phi, g0, g1 = foh_discretize(*eso_matrices(eps, coeffs), period)
        fresh = _flat(phi, g0[:, 0], g1[:, 0], g0[:, 1], g1[:, 1])
        assert eso_coefficients(period, eps, coeffs) == fresh
        assert Eso(period, eps, coeffs).coefficients == fresh


def _fresh_hoicd(period, eps, alpha):
    from controller.observers import _flat, foh_discretize, hoicd_matrices

    return _flat(*foh_discretize(*hoicd_matrices(eps, alpha), period))


def test_coefficients_come_back_from_the_build_cache_as_the_same_doubles(tmp_path, monkeypatch):
    """Computed once, stored in the build cache, read back by the next process (the lru cache cleared here):
    the doubles foh_discretize gives, bit for bit; a damaged, foreign or non-finite entry is computed again."""
    from controller import observers

    monkeypatch.setenv("CARTPOLE_HIL_CACHE", str(tmp_path))
    args = (1e-3, 0.01, (1.0, 3.0, 3.0))
    observers.hoicd_coefficients.cache_clear()
    first = observers.hoicd_coefficients(*args)
    (entry,) = tmp_path.glob("observer-*.json")
    observers.hoicd_coefficients.cache_clear()
    assert observers.hoicd_coefficients(*args) == first == _fresh_hoicd(*args)
    stored = json.loads(entry.read_text())
    for damaged in ("{not json", json.dumps({**stored, "key": "another"}),
                    json.dumps({**stored, "coefficients": stored["coefficients"][:-1]}),
                    json.dumps({**stored, "coefficients": [float("nan")] * 15})):
        entry.write_text(damaged)
        observers.hoicd_coefficients.cache_clear()
        assert observers.hoicd_coefficients(*args) == first
        assert json.loads(entry.read_text()) == stored  # written again, whole
    observers.hoicd_coefficients.cache_clear()


def test_a_firmware_built_from_the_warm_cache_imports_no_scipy(fmu_path):
    """The start-up claim (docs/ARCHITECTURE.md): once the gains and the observers' coefficients are cached, a
    process that builds the default rig never imports scipy (a sixth of a second); the first one may."""
    code = ("import sys; from hil.rig.master import Rig; from hil.rig.scenario import load_scenario; "
            f"Rig(load_scenario(None, ['controller.observer=eso']), fmu_path={str(fmu_path)!r}).close(); "
            f"Rig(load_scenario(None, []), fmu_path={str(fmu_path)!r}).close(); "
            "print('scipy' in sys.modules)")
    runs = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
            for _ in range(2)]
    assert runs[1] == ["False"], runs
