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


def _hybrid_reference(t_end: float, y0: list[float] = Y0,
                      u_steps: tuple[tuple[float, float], ...] = ((0.0, U),)) -> tuple[list, list]:
    """Piecewise solution: free cart (Eq. 5), or cart held at a stop (pendulum on a fixed pivot).

    u is piecewise constant: ``u_steps`` lists (time from which it holds, value). At an input change the held cart
    is released at once if the new free acceleration at rest points away from the stop.
    """
    segments, switches = [], []
    t, y, stop = 0.0, list(y0), 0
    u_at = lambda t: [v for t0, v in u_steps if t0 <= t][-1]  # noqa: E731
    rest_acc = lambda y, u: derivatives(y[0], 0.0, y[2], y[3], u, 0.0, P)[1]  # noqa: E731
    while t < t_end:
        u = u_at(t)
        t_stop = min([t0 for t0, _ in u_steps if t0 > t] + [t_end])
        if stop == 0:
            events = [lambda t, y: L - y[0], lambda t, y: L + y[0]]
            f = rhs(P, lambda t, u=u: u)
        else:
            # held while the cart, if it were free at rest, would accelerate into the stop
            events = [lambda t, y, s=stop, u=u: s * rest_acc(y, u)]
            f = lambda t, y: [0.0, 0.0, y[3], P.g * math.sin(y[2]) / P.l]  # noqa: E731
        for e in events:
            e.terminal, e.direction = True, -1
        sol = solve_ivp(f, (t, t_stop), y, events=events, **TIGHT)
        segments.append((t, sol.t[-1], sol.sol))
        t, y = sol.t[-1], list(sol.y[:, -1])
        if sol.status != 1:
            if t < t_end and stop != 0 and stop * rest_acc(y, u_at(t)) < 0.0:  # the new input pulls it off
                stop = 0
                switches.append((t, stop))
            continue
        if stop == 0:  # impact: angular momentum about the pivot m_p l (cos(phi) x_dot + l phi_dot) is kept
            side = 1 if y[0] > 0 else -1
            p_phi = P.m_p * P.l * (math.cos(y[2]) * y[1] + P.l * y[3])
            y = [side * L, 0.0, y[2], p_phi / (P.m_p * P.l * P.l)]
            held = side * rest_acc(y, u) >= 0.0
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


def _assert_follows(got: np.ndarray, ts: np.ndarray, segments: list, switches: list) -> np.ndarray:
    """Away from the switching instants the trajectories agree tightly (at them, the state jumps); returns
    when the reference holds the cart at a stop, for the caller's at_stop check."""
    ref = _evaluate(segments, ts)
    near = np.zeros(len(ts), bool)
    for t_sw, _ in switches:
        near |= np.abs(ts - t_sw) <= 1e-3
    assert np.max(np.abs(got - ref)[~near]) < 1e-6
    return np.array([any(a < t <= b for a, b in _held_intervals(switches)) for t in ts])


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
    expected_stop = _assert_follows(got, ts, segments, switches)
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


REVERSE = ((0.0, 2.0), (1.5, -5.0))  # pushed into the +L stop and held there, then pulled back hard
Y0_HANGING = [0.0, 0.0, math.pi + 0.1, 0.0]


def test_cs_releases_when_a_new_input_pulls_the_held_cart_off_the_stop(fmu_path: Path) -> None:
    segments, switches = _hybrid_reference(3.0, Y0_HANGING, REVERSE)
    # held at +L before the reversal, released exactly at it, then held at -L
    assert [s for t, s in switches if t < 1.5] == [1] and (1.5, 0) in switches and switches[-1][1] == -1
    ts, got, at_stop = np.arange(1, 3001) * 1e-3, [], []
    with FmuPlant(fmu_path, params={"track_limit": L},
                  start=dict(zip(("x", "x_dot", "phi", "phi_dot"), Y0_HANGING))) as plant:
        for k in range(len(ts)):
            plant.set_inputs([v for t0, v in REVERSE if t0 <= k * 1e-3 + 1e-12][-1])
            plant.do_step(1e-3)
            got.append(plant.read())
            at_stop.append(plant.at_stop)
    got = np.array(got)
    expected_stop = _assert_follows(got, ts, segments, switches)
    assert np.mean(np.array(at_stop) == expected_stop) > 0.99
    assert not at_stop[1500] and got[1600, 0] < L - 0.01  # 0.1 s after the reversal it is on its way
