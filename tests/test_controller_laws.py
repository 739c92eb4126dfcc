"""Control laws and the continuous-time closed loop (exact states, reference plant, no bus)."""
import math

import numpy as np
import pytest

from controller import fuzzy
from controller.design import cached_design
from controller.laws import LAWS, OBSERVERS, make_law
from controller.metrics import overshoot, settling_time, undershoot
from controller.simulate import simulate_closed_loop
from controller.errors import ConfigError
from plant_fmu.reference import PlantParams


@pytest.fixture(scope="module")
def gains():
    return cached_design()  # the rig's default design, from the build cache (solved once)


def test_unknown_law_is_a_config_error(gains):
    with pytest.raises(ConfigError, match="'pid'"):
        make_law("pid", gains)


def test_laws_against_numpy_pdc(gains):
    p = PlantParams(**gains["plant"])
    b = gains["ts"]["bounds"]
    z_min, z_max = [b[f"z{i}"][0] for i in range(1, 5)], [b[f"z{i}"][1] for i in range(1, 5)]
    k, f, f11 = np.array(gains["lqr"]["K"]), np.array(gains["ts"]["F"]), np.array(gains["ref11"]["F"])
    laws = {name: make_law(name, gains) for name in LAWS}
    for state in [(0.1, -0.2, 0.3, 0.5), (-0.4, 0.3, -0.6, 3.0), (0.0, 0.0, 1.2, -9.0)]:
        x = np.array(state)
        z = fuzzy.premises(state[2], state[3], p.m_p, p.m_c, p.l)
        w = fuzzy.weights(fuzzy.memberships(z, z_min, z_max))  # clipped to the box, as in the law
        u_lqr = -k @ x
        u_ts = -(w @ f) @ x[2:]
        assert laws["lqr"](*state) == pytest.approx(u_lqr, rel=1e-12)
        assert laws["ts"](*state) == pytest.approx(u_ts, rel=1e-12)
        assert laws["integrated"](*state) == pytest.approx(u_ts + u_lqr, rel=1e-12)
        assert laws["ref11"](*state) == pytest.approx(-(w @ f11) @ x, rel=1e-12)


def test_metrics_closed_form():
    t = np.linspace(0.0, 10.0, 100001)
    y = 0.5 * np.exp(-2.0 * t)
    assert settling_time(t, y) == pytest.approx(math.log(50.0) / 2.0, abs=2e-4)
    assert settling_time(t, y, band=0.05) == pytest.approx(math.log(20.0) / 2.0, abs=2e-4)
    assert settling_time(t, np.ones_like(t)) is None
    y2 = np.exp(-t) * np.cos(3 * t)
    assert overshoot(-y2) == pytest.approx(-1.0)
    assert undershoot(y2) == pytest.approx(float(y2.min()))
    assert undershoot(np.exp(-t)) == 0.0


@pytest.mark.parametrize("law", LAWS)
@pytest.mark.parametrize("observer", OBSERVERS)
def test_each_law_stabilises_from_pi_over_9(gains, law, observer):
    r = simulate_closed_loop(law, observer, gains=gains, duration=10.0)
    assert not r["fell"] and r["t"][-1] == pytest.approx(10.0)
    tail = r["t"] > 8.0
    assert np.abs(r["phi"][tail]).max() < 1e-2
    if law != "ts":  # the PDC law acts on [phi, phi_dot] only: the cart keeps drifting
        assert np.abs(r["x"][tail]).max() < 5e-2
    if observer == "none":
        assert settling_time(r["t"], r["phi"]) is not None


def test_lqr_free_of_observer_matches_linear_response(gains):
    # a small start angle: the nonlinear loop follows the linear closed loop expm((A - B K) t) x0
    from scipy.linalg import expm

    from controller.design import linearize_plant

    a, b = linearize_plant(PlantParams())
    k = np.array(gains["lqr"]["K"]).reshape(1, 4)
    r = simulate_closed_loop("lqr", gains=gains, phi0=1e-3, duration=3.0, sample_dt=0.5)
    for i, t in enumerate(r["t"]):
        expect = expm((a - b @ k) * t) @ [0.0, 0.0, 1e-3, 0.0]
        assert r["phi"][i] == pytest.approx(expect[2], abs=1e-8)
        assert r["x"][i] == pytest.approx(expect[0], abs=1e-8)


def test_written_out_laws_equal_the_composed_ones_to_the_bit(gains):
    """The laws run the memberships, blend16 and the LQR term written out (with first-level differences
    precomputed): the result is the composition of the plain functions, bit for bit, on random states
    (inside and outside the design box, phi near and at 0, non-finite values)."""
    from controller.laws import _premise_fn, blend16_table, lerp_table

    rng = np.random.default_rng(32)
    k0, k1, k2, k3 = (float(v) for v in gains["lqr"]["K"])
    columns = {sec: [tuple(float(r[j]) for r in gains[sec]["F"]) for j in range(n)]
               for sec, n in (("ts", 2), ("ref11", 4))}
    mem = {sec: _premise_fn(gains, sec) for sec in columns}

    def reference(name, x, x_dot, phi, phi_dot):
        u_lqr = -(k0 * x + k1 * x_dot + k2 * phi + k3 * phi_dot)
        if name == "lqr":
            return u_lqr
        sec = "ref11" if name == "ref11" else "ts"
        t = mem[sec](phi, phi_dot)
        c = [fuzzy.blend16(col, *t) for col in columns[sec]]
        if sec == "ref11":
            return -(c[0] * x + c[1] * x_dot + c[2] * phi + c[3] * phi_dot)
        u_ts = -(c[0] * phi + c[1] * phi_dot)
        return u_ts + u_lqr if name == "integrated" else u_ts

    laws = {name: make_law(name, gains) for name in LAWS}
    states = [tuple(float(v) for v in rng.normal(size=4) * rng.choice([1e-12, 1e-3, 0.1, 1.0, 10.0], size=4))
              for _ in range(3000)]
    states += [(0.0, 0.0, 0.0, 0.0), (0.1, 0.0, 1e-9, 2.0), (0.0, 0.1, -1e-9, -3.0), (1.0, -1.0, math.pi, 50.0),
               (0.0, 0.0, math.nan, 0.0), (math.inf, 0.0, 0.1, 0.0), (0.0, 0.0, 0.2, -math.inf)]
    for name, law in laws.items():
        for state in states:
            got, want = law(*state), reference(name, *state)
            assert got == want or (math.isnan(got) and math.isnan(want)), (name, state, got, want)
    for _ in range(200):  # blend16_table against blend16 on random coefficients and weights
        c, t = rng.normal(size=16) * 10.0 ** rng.integers(-3, 4), rng.uniform(0, 1, size=4)
        assert blend16_table(lerp_table(c), *t) == fuzzy.blend16(tuple(float(v) for v in c), *t)
