"""The continuous-time closed loop used as the paper's condition: reference plant + law (+ observer ODEs).

No bus, no sampling: the law sees the exact x and phi, either the exact phi_dot (observer "none") or the
observer's estimate xh2, and either the exact x_dot (``cart_velocity="exact"``, the paper's model) or the
estimate of a second differentiator on x (``"hoicd"``, the firmware's structure: controller/firmware.py). The
observer ODEs (controller.observers) are integrated with the plant by solve_ivp (RK45, rtol 1e-9,
atol 1e-11). A held (piecewise-constant) disturbance is integrated hold by hold, so that no step straddles a
jump; any other d(t) limits the step to the sample interval. The run stops early if the pendulum falls
(|phi| >= pi/2).
"""
from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np
from scipy.integrate import solve_ivp

from controller import observers as obs
from controller.design import DesignConfig, cached_design
from controller.errors import ConfigError
from controller.laws import OBSERVER_INITS, OBSERVERS, check_choice, make_law
from plant_fmu import reference

CART_VELOCITIES = ("exact", "hoicd")


def simulate_closed_loop(law: str, observer: str = "none", *, gains: dict[str, Any] | None = None,
                         phi0: float = math.pi / 9, x0: float = 0.0, duration: float = 10.0,
                         d_fn: Callable[[float], float] | None = None, params=None,
                         observer_init: str = "zero", sample_dt: float = 1e-3,
                         cart_velocity: str = "exact", d_hold_s: float | None = None) -> dict[str, np.ndarray]:
    """Simulate the closed loop from [x0, 0, phi0, 0] and sample it every `sample_dt`.

    Parameters
    ----------
    law, observer : one of controller.laws.LAWS / OBSERVERS.
    gains : a gains document; default ``cached_design()`` for `params`.
    d_fn : disturbance force d(t) in N (added by the reference plant); None for none.
    d_hold_s : hold time of a piecewise-constant `d_fn` (constant on [k h, (k+1) h)); default
        ``d_fn.sample_s`` when it has one (hil.rig.disturbance.HeldSignal), else `d_fn` is taken as continuous.
    params : PlantParams of the simulated plant (default the paper's values).
    observer_init : "zero" (the paper: xh = 0) or "measured" (xh1 = phi0, the rest 0); also the start of the
        cart-velocity differentiator (xh1 = x0).
    cart_velocity : "exact" (the law gets x_dot) or "hoicd" (the law gets the estimate of a continuous-time
        ``hoicd_rhs`` on x, as the firmware runs a ``Hoicd`` on the cart encoder).

    Returns
    -------
    dict with arrays t, x, x_dot, x_dot_hat, phi, phi_dot, phi_dot_hat, u, and ``fell`` (a 0-d bool array).
    """
    check_choice("controller.observer", observer, OBSERVERS)
    check_choice("observer_init", observer_init, OBSERVER_INITS)
    check_choice("cart_velocity", cart_velocity, CART_VELOCITIES)
    if not (duration > 0 and sample_dt > 0):
        raise ConfigError(f"duration and sample_dt must be positive, got {duration!r}, {sample_dt!r}")
    if d_hold_s is None and d_fn is not None:
        d_hold_s = getattr(d_fn, "sample_s", None)
    if d_hold_s is not None and not (math.isfinite(d_hold_s) and d_hold_s > 0):
        raise ConfigError(f"d_hold_s must be positive, got {d_hold_s!r}")
    p = params or reference.PlantParams()
    if gains is None:
        gains = cached_design(DesignConfig(params=p))
    u_of = make_law(law, gains)
    gp = gains["plant"]
    m_p, m_c, l = gp["m_p"], gp["m_c"], gp["l"]
    d_now = [0.0]  # the held disturbance of the current segment
    d_of = d_fn if d_fn is not None and d_hold_s is None else (lambda t: d_now[0])

    # State: plant [x, x_dot, phi, phi_dot], then the phi observer (3), then the x differentiator (3).
    iv = 4 + (3 if observer != "none" else 0)  # first state of the x differentiator

    def control(s: np.ndarray) -> tuple[float, float, float]:
        w = s[5] if observer != "none" else s[3]
        v = s[iv + 1] if cart_velocity == "hoicd" else s[1]
        return u_of(s[0], v, s[2], w), w, v

    def rhs(t: float, s: np.ndarray) -> list[float]:
        u = control(s)[0]
        dx = list(reference.derivatives(s[0], s[1], s[2], s[3], u, d_of(t), p))
        if observer == "hoicd":
            dx += obs.hoicd_rhs(s[4:7], s[2])
        elif observer == "eso":
            dx += obs.eso_rhs(s[4:7], s[2], obs.eso_input_gain(s[2], m_p, m_c, l) * u)
        if cart_velocity == "hoicd":
            dx += obs.hoicd_rhs(s[iv:iv + 3], s[0])
        return dx

    def fallen(t: float, s: np.ndarray) -> float:
        return math.pi / 2 - abs(s[2])

    fallen.terminal = True
    s0 = [x0, 0.0, phi0, 0.0]
    if observer != "none":
        s0 += [phi0 if observer_init == "measured" else 0.0, 0.0, 0.0]
    if cart_velocity == "hoicd":
        s0 += [x0 if observer_init == "measured" else 0.0, 0.0, 0.0]
    t_eval = np.arange(0.0, duration + sample_dt / 2, sample_dt)
    t_end = float(t_eval[-1])
    if d_fn is None or d_hold_s is None:
        bounds = np.array([0.0, t_end])
    else:  # restart at every hold boundary: each segment's right-hand side is smooth
        bounds = np.append(np.arange(0.0, t_end - d_hold_s * 1e-6, d_hold_s), t_end)
    max_step = sample_dt if d_fn is not None and d_hold_s is None else np.inf
    # Each output time goes to the segment it starts in (the last segment keeps the end point); every segment
    # also evaluates its end, the next one's initial state.
    seg_of = np.minimum(np.searchsorted(bounds, t_eval + 1e-9 * sample_dt, side="right") - 1, len(bounds) - 2)
    ts, ys, fell = [], [], False
    state = s0
    for k in range(len(bounds) - 1):
        t0, t1 = float(bounds[k]), float(bounds[k + 1])
        if d_fn is not None and d_hold_s is not None:
            d_now[0] = float(d_fn(0.5 * (t0 + t1)))
        pts = np.clip(t_eval[seg_of == k], t0, t1)
        last = k == len(bounds) - 2
        sol = solve_ivp(rhs, (t0, t1), state, t_eval=pts if last else np.append(pts, t1), rtol=1e-9, atol=1e-11,
                        events=fallen, max_step=max_step)
        if sol.status == 1 or last:
            ts.append(sol.t)
            ys.append(sol.y)
            fell = sol.status == 1
            break
        ts.append(sol.t[:-1])
        ys.append(sol.y[:, :-1])
        state = sol.y[:, -1]
    t = np.concatenate(ts)
    y = np.concatenate(ys, axis=1)
    u_est = np.array([control(y[:, i]) for i in range(y.shape[1])]).reshape(-1, 3)
    return {"t": t, "x": y[0], "x_dot": y[1], "x_dot_hat": u_est[:, 2], "phi": y[2], "phi_dot": y[3],
            "phi_dot_hat": u_est[:, 1], "u": u_est[:, 0], "fell": np.array(fell)}


def stabilizes(law: str, phi0: float, *, gains: dict[str, Any] | None = None, duration: float = 20.0,
               tol_phi: float = 1e-3, tol_x: float = 1e-2) -> bool:
    """True when the law brings [0, 0, phi0, 0] (exact states) to |phi| < tol_phi and |x| < tol_x by `duration`.

    For "ts" only phi is judged: the PDC law acts on [phi, phi_dot] and leaves the cart drifting.
    """
    r = simulate_closed_loop(law, gains=gains, phi0=phi0, duration=duration, sample_dt=0.01)
    x_ok = law == "ts" or abs(r["x"][-1]) < tol_x
    return bool(not r["fell"] and abs(r["phi"][-1]) < tol_phi and x_ok and np.all(np.isfinite(r["x"])))


def region_of_attraction(law: str, *, gains: dict[str, Any] | None = None, hi: float = math.pi / 2,
                         tol: float = 1e-3) -> float:
    """Largest phi0 (rad, phi_dot0 = 0) the law stabilises, by bisection on [0, hi] (assumes one interval)."""
    lo = 0.0
    while hi - lo > tol:
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if stabilizes(law, mid, gains=gains) else (lo, mid)
    return lo
