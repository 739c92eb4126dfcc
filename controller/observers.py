"""The paper's velocity observers (Eq. 35-41) as discrete-time filters, and their continuous-time right-hand sides.

Discretisation: both observers are linear in their state, driven by the measurement y (and, for the ESO, by
v = b(phi) u). Between two ticks we take y (and v) as linear in time from the previous sample to the current one
(first-order hold) and solve the linear ODE exactly over the period (matrix exponential of an augmented
matrix). This is exact for piecewise-linear inputs, unconditionally stable (the discrete poles are
exp(p T) for the continuous poles p = -100..-300 rad/s), second-order accurate in T for smooth inputs, and uses
the newest sample without a half-period lag (a zero-order hold would add T/2 of delay).

Timing: ``reset(y0)`` sets the observer state at the time of the first sample; the first ``update`` only
records that sample, later ones advance the state by one period. ``u`` passed to ``Eso.update`` is the force
applied during the period that just ended (the previous command, held by the plant).

The cart velocity is estimated from the cart encoder by a ``Hoicd`` on x (the differentiator needs no model);
see docs/controller-design.md.
"""
from __future__ import annotations

import functools
import hashlib
import json
import math
import platform
from typing import Sequence

import numpy as np

from controller.errors import ConfigError
from plant_fmu.toolchain import ToolchainError, cache_dir, installed_version, replace_atomically


def hoicd_matrices(eps: float, alpha: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of the integral-chain differentiator, x' = A x + B y."""
    a1, a2, a3 = alpha
    a = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-a1 / eps ** 3, -a2 / eps ** 2, -a3 / eps]])
    return a, np.array([[0.0], [0.0], [a1 / eps ** 3]])


def eso_matrices(eps: float, beta: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of the ESO, x' = A x + B [y, v] with v = b u."""
    b1, b2, b3 = beta
    a = np.array([[-b1 / eps, 1.0, 0.0], [-b2 / eps ** 2, 0.0, 1.0], [-b3 / eps ** 3, 0.0, 0.0]])
    return a, np.array([[b1 / eps, 0.0], [b2 / eps ** 2, 1.0], [b3 / eps ** 3, 0.0]])


def hoicd_rhs(xh: Sequence[float], y: float, eps: float = 0.01, alpha: Sequence[float] = (1, 3, 3)) -> list[float]:
    """Continuous-time right-hand side of the differentiator (Eq. 35-37)."""
    e = xh[0] - y
    return [xh[1], xh[2], -alpha[0] / eps ** 3 * e - alpha[1] / eps ** 2 * xh[1] - alpha[2] / eps * xh[2]]


def eso_rhs(xh: Sequence[float], y: float, v: float, eps: float = 0.01, beta: Sequence[float] = (6, 11, 6)) -> list[float]:
    """Continuous-time right-hand side of the ESO (Eq. 38-41) with v = b(phi) u."""
    e = xh[0] - y
    return [xh[1] - beta[0] / eps * e, v + xh[2] - beta[1] / eps ** 2 * e, -beta[2] / eps ** 3 * e]


def eso_input_gain(phi: float, m_p: float, m_c: float, l: float) -> float:
    """b = -cos(phi) / (l D): the gain of u on phi_ddot (docs/paper.md; the paper prints it with a + sign)."""
    c = math.cos(phi)
    return -c / (l * (m_p * (1.0 - c * c) + m_c))


def foh_discretize(a: np.ndarray, b: np.ndarray, period_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact discretisation for inputs linear over the period: x1 = Phi x0 + G0 u0 + G1 u1."""
    n, m = b.shape
    big = np.zeros((n + 2 * m, n + 2 * m))
    big[:n, :n] = a * period_s
    big[:n, n:n + m] = b * period_s
    big[n:n + m, n + m:] = np.eye(m)
    # here, not at the top: scipy.linalg is a sixth of a second of a run's start-up, and a run finds the
    # coefficients of its observers in the cache (_cached) once they were computed on this machine
    from scipy.linalg import expm

    e = expm(big)
    phi, gam, lam = e[:n, :n], e[:n, n:n + m], e[:n, n + m:]
    return phi, gam - lam, lam


def _check(period_s: float, eps: float, coeffs: Sequence[float], name: str) -> None:
    if not (math.isfinite(period_s) and period_s > 0):
        raise ConfigError(f"observer period_s must be positive, got {period_s!r}")
    if not (math.isfinite(eps) and eps > 0):
        raise ConfigError(f"observer eps must be positive, got {eps!r}")
    if len(coeffs) != 3 or any(not (math.isfinite(c) and c > 0) for c in coeffs):
        raise ConfigError(f"observer {name} must be 3 positive numbers, got {coeffs!r}")


def _flat(*arrays: np.ndarray) -> tuple[float, ...]:
    return tuple(float(v) for arr in arrays for v in np.asarray(arr).ravel())


@functools.lru_cache(maxsize=1)  # the module, the versions and the machine do not change in a process
def _source_key() -> str:
    """What the coefficients depend on besides their arguments: this module's code, scipy's and numpy's
    versions and the machine (a cache shared between machines must not hand one's doubles to another)."""
    versions = [f"{name}={installed_version(name) or '-'}" for name in ("scipy", "numpy")]
    with open(__file__, "rb") as f:
        code = f.read()
    return hashlib.sha256(code + "\0".join(["", *versions, platform.machine(), platform.node()]).encode()).hexdigest()


def _cached(kind: str, period_s: float, eps: float, coeffs: tuple[float, ...], n: int, compute) -> tuple[float, ...]:
    """The coefficients from the build cache (plant_fmu.toolchain.cache_dir, owner-only), computed and stored
    there the first time: the same doubles (JSON keeps a double exactly), without importing scipy in every run.
    A missing, unreadable or malformed entry is computed again; a cache that cannot be used is left alone."""
    key = json.dumps([kind, repr(period_s), repr(eps), [repr(c) for c in coeffs], type(period_s).__name__,
                      _source_key()])
    try:
        folder = cache_dir(create=True)
    except ToolchainError:
        return compute()
    path = folder / f"observer-{hashlib.sha256(key.encode()).hexdigest()[:32]}.json"
    try:
        with open(path, encoding="utf-8") as f:
            entry = json.load(f)
        values = entry["coefficients"]
        if entry.get("key") == key and len(values) == n and all(isinstance(v, float) and math.isfinite(v)
                                                               for v in values):
            return tuple(values)
    except (OSError, ValueError, KeyError, TypeError):
        pass
    values = compute()
    entry = json.dumps({"key": key, "coefficients": list(values)})
    try:
        replace_atomically(path, lambda tmp: tmp.write_text(entry, encoding="utf-8"))
    except OSError:
        pass
    return values


def _hoicd(period_s: float, eps: float, alpha: tuple[float, ...]) -> tuple[float, ...]:
    phi, g0, g1 = foh_discretize(*hoicd_matrices(eps, alpha), period_s)
    return _flat(phi, g0, g1)  # 9 + 3 + 3


def _eso(period_s: float, eps: float, beta: tuple[float, ...]) -> tuple[float, ...]:
    phi, g0, g1 = foh_discretize(*eso_matrices(eps, beta), period_s)
    return _flat(phi, g0[:, 0], g1[:, 0], g0[:, 1], g1[:, 1])  # columns of g0/g1: measurement y, then v = b u


# The filters' coefficients by their exact arguments (typed: 1 and 1.0 are different keys): a sweep builds the
# same observers for every run, and the matrix exponential (with the BLAS threads it wakes) is most of a
# firmware's construction; across processes they come from the build cache (_cached).
@functools.lru_cache(maxsize=64, typed=True)
def hoicd_coefficients(period_s: float, eps: float, alpha: tuple[float, ...]) -> tuple[float, ...]:
    """Phi (3x3, row-major), G0 and G1 of the differentiator discretised over ``period_s``."""
    return _cached("hoicd", period_s, eps, alpha, 15, lambda: _hoicd(period_s, eps, alpha))


@functools.lru_cache(maxsize=64, typed=True)
def eso_coefficients(period_s: float, eps: float, beta: tuple[float, ...]) -> tuple[float, ...]:
    """Phi (3x3, row-major), G0 and G1 of y, G0 and G1 of v = b u of the ESO discretised over ``period_s``."""
    return _cached("eso", period_s, eps, beta, 21, lambda: _eso(period_s, eps, beta))


class Hoicd:
    """High-order integral-chain differentiator (default: triple pole at -1/eps = -100 rad/s)."""

    __slots__ = ("period_s", "eps", "alpha", "_m", "_x1", "_x2", "_x3", "_y", "_primed")

    def __init__(self, period_s: float, eps: float = 0.01, alpha: Sequence[float] = (1, 3, 3)) -> None:
        _check(period_s, eps, alpha, "alpha")
        self.period_s, self.eps, self.alpha = period_s, eps, tuple(alpha)
        self._m = hoicd_coefficients(period_s, eps, self.alpha)
        self.reset(0.0)

    def reset(self, y0: float = 0.0) -> None:
        """Start at xh = [y0, 0, 0] (the paper starts at zero)."""
        self._x1, self._x2, self._x3, self._y, self._primed = float(y0), 0.0, 0.0, 0.0, False

    @property
    def state(self) -> tuple[float, float, float]:
        return self._x1, self._x2, self._x3

    @property
    def coefficients(self) -> tuple[float, ...]:
        """The discrete filter: Phi (3x3, row-major), then G0 and G1 of y (15 floats; the C firmware's too)."""
        return self._m

    def update(self, y: float, u: float = 0.0) -> float:
        """Take the sample y, return the derivative estimate xh2 (u is ignored)."""
        if not self._primed:
            self._y, self._primed = y, True
            return self._x2
        p0, p1, p2, p3, p4, p5, p6, p7, p8, g0, g1, g2, h0, h1, h2 = self._m
        x1, x2, x3, y0 = self._x1, self._x2, self._x3, self._y
        self._x1 = p0 * x1 + p1 * x2 + p2 * x3 + g0 * y0 + h0 * y
        self._x2 = p3 * x1 + p4 * x2 + p5 * x3 + g1 * y0 + h1 * y
        self._x3 = p6 * x1 + p7 * x2 + p8 * x3 + g2 * y0 + h2 * y
        self._y = y
        return self._x2


class Eso:
    """Extended state observer (default poles -100, -200, -300 rad/s) with input gain b = -cos(phi)/(l D)."""

    __slots__ = ("period_s", "eps", "beta", "m_p", "m_c", "l", "_m", "_x1", "_x2", "_x3", "_y", "_b", "_primed")

    def __init__(self, period_s: float, eps: float = 0.01, beta: Sequence[float] = (6, 11, 6), *,
                 m_p: float = 0.2, m_c: float = 1.0, l: float = 1.0) -> None:
        _check(period_s, eps, beta, "beta")
        if not (m_p > 0 and m_c > 0 and l > 0):
            raise ConfigError(f"Eso plant parameters must be positive, got m_p={m_p!r}, m_c={m_c!r}, l={l!r}")
        self.period_s, self.eps, self.beta = period_s, eps, tuple(beta)
        self.m_p, self.m_c, self.l = float(m_p), float(m_c), float(l)
        self._m = eso_coefficients(period_s, eps, self.beta)
        self.reset(0.0)

    def reset(self, y0: float = 0.0) -> None:
        """Start at xh = [y0, 0, 0] (the paper starts at zero)."""
        self._x1, self._x2, self._x3, self._y, self._b, self._primed = float(y0), 0.0, 0.0, 0.0, 0.0, False

    @property
    def state(self) -> tuple[float, float, float]:
        return self._x1, self._x2, self._x3

    @property
    def coefficients(self) -> tuple[float, ...]:
        """The discrete filter: Phi (3x3, row-major), G0 and G1 of y, G0 and G1 of v = b u (21 floats)."""
        return self._m

    def update(self, y: float, u: float = 0.0) -> float:
        """Take the sample y and the force u held over the last period; return the phi_dot estimate xh2."""
        c = math.cos(y)
        b_new = -c / (self.l * (self.m_p * (1.0 - c * c) + self.m_c))
        if not self._primed:
            self._y, self._b, self._primed = y, b_new, True
            return self._x2
        (p0, p1, p2, p3, p4, p5, p6, p7, p8, g0, g1, g2, h0, h1, h2, k0, k1, k2, j0, j1, j2) = self._m
        x1, x2, x3, y0 = self._x1, self._x2, self._x3, self._y
        v0 = self._b * u  # b(phi) u is linear in time between samples too (u held, b at both ends)
        v1 = b_new * u
        self._x1 = p0 * x1 + p1 * x2 + p2 * x3 + g0 * y0 + h0 * y + k0 * v0 + j0 * v1
        self._x2 = p3 * x1 + p4 * x2 + p5 * x3 + g1 * y0 + h1 * y + k1 * v0 + j1 * v1
        self._x3 = p6 * x1 + p7 * x2 + p8 * x3 + g2 * y0 + h2 * y + k2 * v0 + j2 * v1
        self._y, self._b = y, b_new
        return self._x2



class BackwardDifference:
    """(y_k - y_(k-1)) / T: the firmware's derivative when no observer is selected (0 on the first sample)."""

    __slots__ = ("period_s", "_y", "_primed", "_d")

    def __init__(self, period_s: float) -> None:
        if not (math.isfinite(period_s) and period_s > 0):
            raise ConfigError(f"observer period_s must be positive, got {period_s!r}")
        self.period_s = period_s
        self.reset(0.0)

    def reset(self, y0: float = 0.0) -> None:
        self._y, self._primed, self._d = float(y0), False, 0.0

    def update(self, y: float, u: float = 0.0) -> float:
        if self._primed:
            self._d = (y - self._y) / self.period_s
        self._y, self._primed = y, True
        return self._d
