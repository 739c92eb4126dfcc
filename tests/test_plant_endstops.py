"""The finite track: impacts and releases at the end stops, CS and ME, against an event-driven solve_ivp model."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from plant_fmu.reference import PlantParams, derivatives, rhs
from plant_fmu.wrapper import FmuPlant

P = PlantParams()
L, U = 0.3, 0.25
Y0 = [0.0, 0.0, math.pi + 0.4, 0.0]  # swinging below the cart, pushed gently towards +L
TIGHT = dict(method="DOP853", rtol=1e-12, atol=1e-12, dense_output=True)


def _hybrid_reference(t_end: float) -> tuple[list, list]:
    """Piecewise solution: free cart (Eq. 5), or cart held at a stop (pendulum on a fixed pivot)."""
    segments, switches = [], []
    t, y, stop = 0.0, list(Y0), 0
    while t < t_end:
        if stop == 0:
            events = [lambda t, y: L - y[0], lambda t, y: L + y[0]]
            f = rhs(P, lambda t: U)
        else:
            # held while the cart, if it were free at rest, would accelerate into the stop
            events = [lambda t, y, s=stop: s * derivatives(y[0], 0.0, y[2], y[3], U, 0.0, P)[1]]
            f = lambda t, y: [0.0, 0.0, y[3], P.g * math.sin(y[2]) / P.l]  # noqa: E731
        for e in events:
            e.terminal, e.direction = True, -1
        sol = solve_ivp(f, (t, t_end), y, events=events, **TIGHT)
        segments.append((t, sol.t[-1], sol.sol))
        t, y = sol.t[-1], list(sol.y[:, -1])
        if sol.status != 1:
            break
        if stop == 0:  # impact: angular momentum about the pivot m_p l (cos(phi) x_dot + l phi_dot) is kept
            side = 1 if y[0] > 0 else -1
            p_phi = P.m_p * P.l * (math.cos(y[2]) * y[1] + P.l * y[3])
            y = [side * L, 0.0, y[2], p_phi / (P.m_p * P.l * P.l)]
            held = side * derivatives(y[0], 0.0, y[2], y[3], U, 0.0, P)[1] >= 0.0
            stop = side if held else 0
        else:
            stop = 0
        switches.append((t, stop))
    return segments, switches


def _evaluate(segments: list, ts: np.ndarray) -> np.ndarray:
    out = []
    for t in ts:
        for a, b, s in segments:
            if a <= t <= b:
                out.append(s(t))
                break
    return np.array(out)


@pytest.fixture(scope="module")
def reference() -> tuple[list, list]:
    return _hybrid_reference(4.0)


def test_reference_scenario_has_impacts_and_releases(reference: tuple[list, list]) -> None:
    _, switches = reference
    # an impact the cart bounces off (free at rest), one that holds it, and a release
    assert [s for _, s in switches] == [0, 1, 0]


def test_cs_follows_the_hybrid_reference(fmu_path: Path, reference: tuple[list, list]) -> None:
    segments, switches = reference
    ts, got, at_stop = np.arange(1, 4001) * 1e-3, [], []
    with FmuPlant(fmu_path, params={"track_limit": L}, start=dict(zip(("x", "x_dot", "phi", "phi_dot"), Y0))) as plant:
        plant.set_inputs(U)
        for _ in ts:
            plant.do_step(1e-3)
            got.append(plant.read())
            at_stop.append(plant.at_stop)
            x, v = got[-1][:2]
            assert abs(x) <= L and (not at_stop[-1] or (abs(x) == L and v == 0.0))
    got = np.array(got)
    ref = _evaluate(segments, ts)
    # away from the switching instants the trajectories agree tightly; at them, the state jumps
    near = np.zeros(len(ts), bool)
    for t_sw, _ in switches:
        near |= np.abs(ts - t_sw) <= 1e-3
    assert np.max(np.abs(got - ref)[~near]) < 1e-6
    expected_stop = np.array([any(a < t <= b for a, b in _held_intervals(switches)) for t in ts])
    assert np.mean(np.array(at_stop) == expected_stop) > 0.99


def _held_intervals(switches: list) -> list[tuple[float, float]]:
    out, start = [], None
    for t, s in switches:
        if s != 0 and start is None:
            start = t
        elif s == 0 and start is not None:
            out.append((start, t))
            start = None
    if start is not None:
        out.append((start, math.inf))
    return out


def test_me_follows_the_hybrid_reference(fmu_path: Path, reference: tuple[list, list]) -> None:
    from fmpy import simulate_fmu

    segments, switches = reference
    r = simulate_fmu(str(fmu_path), fmi_type="ModelExchange", solver="CVode", relative_tolerance=1e-10,
                     output_interval=1e-2, stop_time=4.0, record_events=False,
                     start_values={"track_limit": L, "u": U, **dict(zip(("x0", "x_dot0", "phi0", "phi_dot0"), Y0))},
                     output=["x", "x_dot", "phi", "phi_dot", "at_stop"])
    ts = r["time"]
    got = np.column_stack([r[n] for n in ("x", "x_dot", "phi", "phi_dot")])
    near = np.zeros(len(ts), bool)
    for t_sw, _ in switches:
        near |= np.abs(ts - t_sw) <= 1e-3
    assert np.max(np.abs(got - _evaluate(segments, ts))[~near]) < 1e-4
    assert np.all(np.abs(r["x"]) <= L * (1 + 1e-9))
    assert r["at_stop"].max() == 1.0 and r["at_stop"].min() == 0.0
