"""controller.simulate as the paper's condition 1 uses it: the firmware's x_dot differentiator and held disturbances."""
from __future__ import annotations

import math

import numpy as np
import pytest

from controller.errors import ConfigError
from controller.observers import Hoicd
from controller.simulate import simulate_closed_loop
from hil.rig.disturbance import HeldSignal


def test_cart_velocity_hoicd_matches_the_firmwares_discrete_differentiator_on_the_same_x():
    """The continuous-time HOICD on x against the firmware's discrete Hoicd (exact for inputs linear between
    samples) fed with the simulated x every 0.1 ms: they differ only by the second-order discretisation error."""
    dt = 1e-4
    r = simulate_closed_loop("integrated", "hoicd", phi0=math.pi / 9, duration=2.0, sample_dt=dt,
                             cart_velocity="hoicd")
    assert r["x_dot_hat"][0] == 0.0 and not bool(r["fell"])
    h = Hoicd(dt)
    discrete = np.array([h.update(float(x)) for x in r["x"]])
    scale = float(np.max(np.abs(r["x_dot"])))
    assert np.max(np.abs(discrete - r["x_dot_hat"])) < 1e-5 * scale  # measured 6.5e-7
    # and it differs from the exact x_dot by its start-up transient, then tracks it
    late = r["t"] > 1.0
    assert np.max(np.abs(r["x_dot_hat"] - r["x_dot"])) > 0.1 * scale
    assert np.max(np.abs(r["x_dot_hat"][late] - r["x_dot"][late])) < 5e-3 * scale  # measured 1.3e-3


def test_exact_cart_velocity_is_the_default_and_measured_start_sets_the_differentiator():
    r = simulate_closed_loop("integrated", "eso", phi0=0.2, x0=0.3, duration=0.5, sample_dt=1e-3)
    np.testing.assert_array_equal(r["x_dot_hat"], r["x_dot"])
    z = simulate_closed_loop("integrated", "eso", phi0=0.2, x0=0.3, duration=0.5, sample_dt=1e-3,
                             cart_velocity="hoicd")
    m = simulate_closed_loop("integrated", "eso", phi0=0.2, x0=0.3, duration=0.5, sample_dt=1e-3,
                             cart_velocity="hoicd", observer_init="measured")
    # started at zero, the differentiator sees a 0.3 m step: a large spurious velocity; started at x0, none
    assert np.max(np.abs(z["x_dot_hat"] - z["x_dot"])) > 10 * np.max(np.abs(m["x_dot_hat"] - m["x_dot"]))
    with pytest.raises(ConfigError, match="cart_velocity"):
        simulate_closed_loop("lqr", cart_velocity="fast")


def test_a_held_disturbance_integrated_hold_by_hold_matches_step_limited_integration():
    """The segment-wise integration of a held d (restarting at each jump) against the general path for an
    arbitrary d(t) (steps capped at the 1 ms sample interval) on the same samples: the same trajectory to
    the capped path's own error (below 1e-6 here)."""
    rng = np.random.default_rng(3)
    held = HeldSignal(rng.standard_normal(101) * 2.0, 0.01)
    a = simulate_closed_loop("lqr", phi0=0.2, duration=1.0, d_fn=held)
    b = simulate_closed_loop("lqr", phi0=0.2, duration=1.0, d_fn=lambda t: held(t))
    c = simulate_closed_loop("lqr", phi0=0.2, duration=1.0)
    assert a["t"].shape == b["t"].shape == c["t"].shape
    for key in ("x", "phi", "x_dot", "phi_dot"):
        assert np.max(np.abs(a[key] - b[key])) < 2e-6, key  # measured up to 4.4e-7
    assert np.max(np.abs(a["x"] - c["x"])) > 1e-3  # the disturbance does act
    with pytest.raises(ConfigError, match="d_hold_s"):
        simulate_closed_loop("lqr", duration=0.1, d_fn=held, d_hold_s=0.0)
