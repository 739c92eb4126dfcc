"""Model Exchange: FMPy's CVode on the FMU's derivatives against solve_ivp on the reference equations."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

from plant_fmu.reference import PlantParams, rhs

STATES = ("x", "x_dot", "phi", "phi_dot")


def _cvode(fmu_path: Path, stop_time: float, start: dict, **kw: object) -> tuple[np.ndarray, np.ndarray]:
    from fmpy import simulate_fmu

    kw = {"output_interval": 1e-2, **kw}
    r = simulate_fmu(str(fmu_path), fmi_type="ModelExchange", solver="CVode", relative_tolerance=1e-10,
                     stop_time=stop_time, start_values=start, output=list(STATES), **kw)
    return r["time"], np.column_stack([r[n] for n in STATES])


def test_free_swing_cvode_matches_solve_ivp(fmu_path: Path) -> None:
    t, got = _cvode(fmu_path, 5.0, {"phi0": 0.3})
    ref = solve_ivp(rhs(PlantParams()), (0.0, 5.0), [0.0, 0.0, 0.3, 0.0], t_eval=t, method="DOP853",
                    rtol=1e-12, atol=1e-12).y.T
    assert t[-1] == 5.0 and np.max(np.abs(got - ref)) < 1e-5


def test_forced_cvode_sine_on_u_and_step_on_d(fmu_path: Path) -> None:
    """A sine force on u and a step on d, other parameters, through FMPy's input table.

    FMPy's CVode driver applies the input table only at communication points and in the root function, not in the
    right-hand side, so a linearly interpolated sine reaches the derivatives as a hold on CVode's own internal
    steps (at rtol 1e-10 CVode gives up with mxstep). Each sample is therefore a step of the table (a repeated
    time point, which FMPy treats as an input event): the input is then held sample by sample, as in the
    Co-Simulation forced test, and the reference holds it the same way. The d step is one of those steps.
    """
    import math

    params = dict(m_p=0.5, m_c=2.0, l=0.6, g=9.7, b_cart=0.3, b_pivot=0.02)
    h, n = 1e-2, 300
    u_of = lambda t: 2.0 * math.sin(2 * math.pi * 0.8 * t)  # noqa: E731
    d_of = lambda t: 0.0 if t < 1.0 - 1e-9 else -1.5  # noqa: E731
    rows = []
    for k in range(n):
        rows += [(k * h, u_of(k * h), d_of(k * h)), ((k + 1) * h, u_of(k * h), d_of(k * h))]
    table = np.array(rows, dtype=[("time", float), ("u", float), ("d", float)])
    assert table["d"][199] == 0.0 and table["time"][199] == table["time"][200] and table["d"][200] == -1.5
    y0 = [0.0, 0.1, 0.2, 0.0]
    start = dict(zip(("x0", "x_dot0", "phi0", "phi_dot0"), y0))
    t, got = _cvode(fmu_path, n * h, {**start, **params}, input=table, output_interval=h, record_events=False)
    p, y, ref = PlantParams(**params), np.array(y0), [y0]
    for k in range(n):  # solve_ivp segment by segment with the sample held
        u, d = u_of(k * h), d_of(k * h)
        y = solve_ivp(rhs(p, lambda t: u, lambda t: d), (k * h, (k + 1) * h), y, method="DOP853", rtol=1e-12,
                      atol=1e-12).y[:, -1]
        ref.append(y)
    assert np.allclose(t, np.arange(n + 1) * h, rtol=0.0, atol=1e-12)
    assert np.max(np.abs(got - np.array(ref))) < 1e-5
    assert np.ptp(got[:, 0]) > 0.1  # the forces really moved the cart
