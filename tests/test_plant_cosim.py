"""Co-Simulation through FmuPlant against solve_ivp on the reference equations and closed forms."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from plant_fmu.reference import PlantParams, energy, rhs, rk4_step
from plant_fmu.wrapper import FmuPlant

TIGHT = dict(method="DOP853", rtol=1e-12, atol=1e-12)
OTHER = dict(m_p=0.5, m_c=2.0, l=0.6, g=9.7, b_cart=0.3, b_pivot=0.02)


def test_free_swing_matches_solve_ivp(fmu_path: Path) -> None:
    p = PlantParams()
    ts = np.arange(1, 5001) * 1e-3
    ref = solve_ivp(rhs(p), (0.0, 5.0), [0.0, 0.0, 0.3, 0.0], t_eval=ts, **TIGHT).y.T
    with FmuPlant(fmu_path, start={"phi0": 0.3}) as plant:
        got = []
        for _ in ts:
            plant.do_step(1e-3)
            got.append(plant.read())
        assert plant.time == pytest.approx(5.0, abs=1e-12)
    err = np.max(np.abs(np.array(got) - ref))
    assert err < 1e-6, err
    assert abs(np.array(got)[:, 2]).max() > 3.0  # it really fell and swung through


def test_energy_drift_over_10s(fmu_path: Path) -> None:
    p = PlantParams()
    e0 = energy(0.0, 0.3, 0.0, p)
    drift = 0.0
    with FmuPlant(fmu_path, start={"phi0": 0.3}) as plant:
        for _ in range(10000):
            plant.do_step(1e-3)
            _, v, phi, w = plant.read()
            drift = max(drift, abs(energy(v, phi, w, p) - e0) / abs(e0))
    assert drift < 1e-6, drift


def test_cs_step_is_the_reference_rk4_bit_for_bit_with_variable_steps(fmu_path: Path) -> None:
    p = PlantParams(**OTHER)
    steps = [3e-4, 1.7e-3, 1e-3, 2.5e-3, 1e-5, 4e-3] * 20
    y = (0.1, -0.2, 0.4, 0.3)
    with FmuPlant(fmu_path, params=OTHER, start={"x": 0.1, "x_dot": -0.2, "phi": 0.4, "phi_dot": 0.3}) as plant:
        for k, h in enumerate(steps):
            u, d = math.sin(k), 0.5 * math.cos(3 * k)
            plant.set_inputs(u, d)
            plant.do_step(h)
            y = rk4_step(y, u, d, h, p)
            assert plant.read() == y


def _zoh_reference(p: PlantParams, y0: list[float], h: float, n: int, u_of, d_of) -> np.ndarray:
    """solve_ivp segment by segment with the inputs held over each communication step (the FMU's contract)."""
    out, y = [], np.array(y0, dtype=float)
    for k in range(n):
        u, d = u_of(k * h), d_of(k * h)
        y = solve_ivp(rhs(p, lambda t: u, lambda t: d), (k * h, (k + 1) * h), y, **TIGHT).y[:, -1]
        out.append(y)
    return np.array(out)


def test_forced_case_other_parameters(fmu_path: Path) -> None:
    p = PlantParams(**OTHER)
    h, n = 5e-3, 600  # 3 s; 5 sub-steps of 1 ms per communication step
    u_of = lambda t: 2.0 * math.sin(2 * math.pi * 0.8 * t)  # noqa: E731
    d_of = lambda t: 0.0 if t < 1.0 - 1e-9 else -1.5  # noqa: E731
    y0 = [0.2, 0.0, 0.1, -0.3]
    ref = _zoh_reference(p, y0, h, n, u_of, d_of)
    with FmuPlant(fmu_path, params=OTHER, start=dict(zip(("x0", "x_dot0", "phi0", "phi_dot0"), y0))) as plant:
        got = []
        for k in range(n):
            plant.set_inputs(u_of(k * h), d_of(k * h))
            plant.do_step(h)
            got.append(plant.read())
    err = np.max(np.abs(np.array(got) - ref))
    assert err < 1e-6, err


def _hanging_period(fmu_path: Path, params: dict[str, float], n: int = 4000, h: float = 1e-3) -> float:
    """Mean period of small oscillations about the hanging position, from upward zero crossings."""
    with FmuPlant(fmu_path, params=params, start={"phi0": math.pi + 0.01}) as plant:
        prev, crossings = 0.01, []
        for k in range(1, n + 1):
            plant.do_step(h)
            dev = plant.read()[2] - math.pi
            if prev < 0.0 <= dev:
                crossings.append((k - 1) * h + h * prev / (prev - dev))
            prev = dev
    return (crossings[-1] - crossings[0]) / (len(crossings) - 1)


@pytest.mark.parametrize("params", [{}, {"m_p": 0.8, "m_c": 0.5, "l": 0.4, "g": 3.7}])
def test_parameters_change_the_oscillation_period_as_the_equations_say(fmu_path: Path, params: dict) -> None:
    p = PlantParams(**params)
    # linearised about phi = pi with a free cart: omega^2 = g (m_c + m_p) / (l m_c)
    expected = 2 * math.pi / math.sqrt(p.g * (p.m_c + p.m_p) / (p.l * p.m_c))
    assert _hanging_period(fmu_path, params) == pytest.approx(expected, rel=1e-4)


def test_horizontal_momentum_is_conserved_and_force_accelerates_the_cart(fmu_path: Path) -> None:
    p = PlantParams(m_p=0.5, m_c=2.0, l=0.6)
    params = {"m_p": 0.5, "m_c": 2.0, "l": 0.6}
    momentum = lambda v, phi, w: (p.m_c + p.m_p) * v + p.m_p * p.l * math.cos(phi) * w  # noqa: E731
    with FmuPlant(fmu_path, params=params, start={"phi0": 0.5, "x_dot0": 0.3}) as plant:
        m0 = momentum(0.3, 0.5, 0.0)
        for _ in range(2000):
            plant.do_step(1e-3)
            _, v, phi, w = plant.read()
            assert momentum(v, phi, w) == pytest.approx(m0, abs=1e-10)
        # a force F changes the momentum at the rate F (impulse-momentum), whatever the pendulum does
        plant.set_inputs(1.5, 0.5)
        plant.do_step(0.25)
        _, v, phi, w = plant.read()
        assert momentum(v, phi, w) == pytest.approx(m0 + 2.0 * 0.25, abs=1e-10)


@pytest.mark.parametrize("b_cart,b_pivot", [(0.4, 0.0), (0.0, 0.05), (0.2, 0.03)])
def test_friction_dissipates_energy_by_its_power(fmu_path: Path, b_cart: float, b_pivot: float) -> None:
    p = PlantParams(b_cart=b_cart, b_pivot=b_pivot)
    h = 1e-3
    with FmuPlant(fmu_path, params={"b_cart": b_cart, "b_pivot": b_pivot}, start={"phi0": 0.3}) as plant:
        y = (0.0, 0.0, 0.3, 0.0)
        e0, dissipated = energy(0.0, 0.3, 0.0, p), 0.0
        power = lambda s: p.b_cart * s[1] ** 2 + p.b_pivot * s[3] ** 2  # noqa: E731
        for _ in range(3000):
            plant.do_step(h)
            y_new = plant.read()
            dissipated += 0.5 * h * (power(y) + power(y_new))  # trapezoid over the step
            y = y_new
            e = energy(y[1], y[2], y[3], p)
            assert e <= e0 + 1e-12  # never gains energy
    assert e0 - e == pytest.approx(dissipated, rel=1e-4)
    assert e0 - e > 0.05 * abs(e0)
