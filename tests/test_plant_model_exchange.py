"""Model Exchange: FMPy's CVode on the FMU's derivatives against solve_ivp on the reference equations."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

from plant_fmu.reference import PlantParams, rhs

STATES = ("x", "x_dot", "phi", "phi_dot")


def _cvode(fmu_path: Path, stop_time: float, start: dict, **kw: object) -> tuple[np.ndarray, np.ndarray]:
    from fmpy import simulate_fmu

    r = simulate_fmu(str(fmu_path), fmi_type="ModelExchange", solver="CVode", relative_tolerance=1e-10,
                     output_interval=1e-2, stop_time=stop_time, start_values=start, output=list(STATES), **kw)
    return r["time"], np.column_stack([r[n] for n in STATES])


def test_free_swing_cvode_matches_solve_ivp(fmu_path: Path) -> None:
    t, got = _cvode(fmu_path, 5.0, {"phi0": 0.3})
    ref = solve_ivp(rhs(PlantParams()), (0.0, 5.0), [0.0, 0.0, 0.3, 0.0], t_eval=t, method="DOP853",
                    rtol=1e-12, atol=1e-12).y.T
    assert t[-1] == 5.0 and np.max(np.abs(got - ref)) < 1e-5


def test_forced_cvode_other_parameters(fmu_path: Path) -> None:
    params = dict(m_p=0.5, m_c=2.0, l=0.6, g=9.7, b_cart=0.3, b_pivot=0.02)
    # constant inputs (simulate_fmu's input table would interpolate); u + d enters as one force
    start = {"phi0": 0.2, "x_dot0": 0.1, "u": 1.2, "d": -0.4, **params}
    t, got = _cvode(fmu_path, 3.0, start)
    ref = solve_ivp(rhs(PlantParams(**params), lambda t: 1.2, lambda t: -0.4), (0.0, 3.0), [0.0, 0.1, 0.2, 0.0],
                    t_eval=t, method="DOP853", rtol=1e-12, atol=1e-12).y.T
    assert np.max(np.abs(got - ref)) < 1e-5
