"""Control laws as plain-float functions u = law(x, x_dot, phi, phi_dot), built once from a gains document.

    lqr         u = -K x                                   (Eq. 16)
    ts          u = -sum_m w_m(z) F_m [phi, phi_dot]        (PDC, Eq. 31)
    integrated  u = ts + lqr                               (Eq. 32)
    ref11       u = -sum_m w_m(z) K_m x                     (LQR per rule of our 4-state T-S model)

z is computed from the state estimate and clipped to the design box (docs/paper.md). The returned functions use
only floats and math (no numpy, no lists) so that the firmware can call them every tick.
"""
from __future__ import annotations

import math
from typing import Any, Callable, Sequence

from controller.fuzzy import N_RULES
from controller.errors import ConfigError

LAWS = ("lqr", "ts", "integrated", "ref11")
OBSERVERS = ("none", "hoicd", "eso")
OBSERVER_INITS = ("zero", "measured")


def check_choice(field: str, value: object, choices: tuple[str, ...]) -> None:
    """Refuse a value outside ``choices`` with one line naming the field and the value."""
    if value not in choices:
        raise ConfigError(f"{field} must be one of {', '.join(choices)}, got {value!r}")

Law = Callable[[float, float, float, float], float]


def lerp_table(c: Sequence[float]) -> tuple[float, ...]:
    """The 16 coefficients as :func:`blend16_table` takes them: each first-level pair as its first value and the
    difference to the second, ``(c0, c1 - c0, c2, c3 - c2, ...)``, computed once instead of every call."""
    if len(c) != N_RULES:
        raise ValueError(f"blend16 takes {N_RULES} coefficients, got {len(c)}")
    return tuple(v for i in range(0, N_RULES, 2) for v in (float(c[i]), float(c[i + 1]) - float(c[i])))


def blend16_table(p: Sequence[float], t1: float, t2: float, t3: float, t4: float) -> float:
    """:func:`controller.fuzzy.blend16` of the coefficients whose :func:`lerp_table` is ``p``: the same operations
    on the same doubles (the first-level differences come precomputed), so the same result to the bit."""
    k0, d0, k2, d1, k4, d2, k6, d3, k8, d4, k10, d5, k12, d6, k14, d7 = p
    a0 = k0 + t1 * d0
    a1 = k2 + t1 * d1
    a2 = k4 + t1 * d2
    a3 = k6 + t1 * d3
    a4 = k8 + t1 * d4
    a5 = k10 + t1 * d5
    a6 = k12 + t1 * d6
    a7 = k14 + t1 * d7
    b0 = a0 + t2 * (a1 - a0)
    b1 = a2 + t2 * (a3 - a2)
    b2 = a4 + t2 * (a5 - a4)
    b3 = a6 + t2 * (a7 - a6)
    c0 = b0 + t3 * (b1 - b0)
    c1 = b2 + t3 * (b3 - b2)
    return c0 + t4 * (c1 - c0)


def _premises(gains: dict[str, Any], section: str) -> tuple[float, ...]:
    """The constants of the memberships t1..t4 for the section's bounds: m_p, m_c, l, then per premise z_i its
    lower and upper bound and 1 / (upper - lower)."""
    p = gains["plant"]
    out = [float(p["m_p"]), float(p["m_c"]), float(p["l"])]
    b = gains[section]["bounds"]
    for name in ("z1", "z2", "z3", "z4"):
        lo, hi = map(float, b[name])
        out += [lo, hi, 1.0 / (hi - lo)]
    return tuple(out)


def _premise_fn(gains: dict[str, Any], section: str) -> Callable[[float, float], tuple[float, float, float, float]]:
    """Return (phi, phi_dot) -> memberships t1..t4 (clipped) for the section's bounds."""
    m_p, m_c, l, lo1, hi1, r1, lo2, hi2, r2, lo3, hi3, r3, lo4, hi4, r4 = _premises(gains, section)
    sin, cos = math.sin, math.cos

    def memberships(phi: float, phi_dot: float) -> tuple[float, float, float, float]:
        s = sin(phi)
        z1 = 1.0 / (l * (m_p * s * s + m_c))
        z2 = s / phi if (phi > 1e-9 or phi < -1e-9) else 1.0
        z3 = cos(phi)
        z4 = phi_dot * s
        z1 = lo1 if z1 < lo1 else (hi1 if z1 > hi1 else z1)
        z2 = lo2 if z2 < lo2 else (hi2 if z2 > hi2 else z2)
        z3 = lo3 if z3 < lo3 else (hi3 if z3 > hi3 else z3)
        z4 = lo4 if z4 < lo4 else (hi4 if z4 > hi4 else z4)
        return (z1 - lo1) * r1, (z2 - lo2) * r2, (z3 - lo3) * r3, (z4 - lo4) * r4

    return memberships


def _columns(rows: list, n: int) -> list[tuple[float, ...]]:
    return [tuple(float(r[j]) for r in rows) for j in range(n)]


def lqr(gains: dict[str, Any]) -> Law:
    """u = -K x."""
    k0, k1, k2, k3 = (float(v) for v in gains["lqr"]["K"])

    def law(x: float, x_dot: float, phi: float, phi_dot: float) -> float:
        return -(k0 * x + k1 * x_dot + k2 * phi + k3 * phi_dot)

    return law


def ts(gains: dict[str, Any]) -> Law:
    """u = -sum_m w_m(z) F_m [phi, phi_dot] (the gains are blended first: sum w_m F_m)."""
    return _pdc(gains, with_lqr=False)


def integrated(gains: dict[str, Any]) -> Law:
    """Eq. 32: u = u_ts + u_lqr."""
    return _pdc(gains, with_lqr=True)


def _pdc(gains: dict[str, Any], *, with_lqr: bool) -> Law:
    """ts, or ts + lqr, in one function: the memberships, the two blends and the LQR term written out (the
    operations of :func:`_premise_fn`, :func:`controller.fuzzy.blend16` and :func:`lqr`, in their order, without
    the calls: the firmware runs this every tick)."""
    m_p, m_c, l, lo1, hi1, r1, lo2, hi2, r2, lo3, hi3, r3, lo4, hi4, r4 = _premises(gains, "ts")
    p0, p1 = (lerp_table(c) for c in _columns(gains["ts"]["F"], 2))
    k0, k1, k2, k3 = (float(v) for v in gains["lqr"]["K"]) if with_lqr else (0.0,) * 4
    sin, cos = math.sin, math.cos

    def law(x: float, x_dot: float, phi: float, phi_dot: float) -> float:
        s = sin(phi)
        z1 = 1.0 / (l * (m_p * s * s + m_c))
        z2 = s / phi if (phi > 1e-9 or phi < -1e-9) else 1.0
        z3 = cos(phi)
        z4 = phi_dot * s
        t1 = ((lo1 if z1 < lo1 else (hi1 if z1 > hi1 else z1)) - lo1) * r1
        t2 = ((lo2 if z2 < lo2 else (hi2 if z2 > hi2 else z2)) - lo2) * r2
        t3 = ((lo3 if z3 < lo3 else (hi3 if z3 > hi3 else z3)) - lo3) * r3
        t4 = ((lo4 if z4 < lo4 else (hi4 if z4 > hi4 else z4)) - lo4) * r4
        u = -(blend16_table(p0, t1, t2, t3, t4) * phi + blend16_table(p1, t1, t2, t3, t4) * phi_dot)
        return u + -(k0 * x + k1 * x_dot + k2 * phi + k3 * phi_dot) if with_lqr else u

    return law


def ref11(gains: dict[str, Any]) -> Law:
    """u = -sum_m w_m(z) K_m x with one LQR gain per rule of the 4-state T-S model."""
    memberships = _premise_fn(gains, "ref11")
    c0, c1, c2, c3 = (lerp_table(c) for c in _columns(gains["ref11"]["F"], 4))

    def law(x: float, x_dot: float, phi: float, phi_dot: float) -> float:
        t1, t2, t3, t4 = memberships(phi, phi_dot)
        return -(blend16_table(c0, t1, t2, t3, t4) * x + blend16_table(c1, t1, t2, t3, t4) * x_dot
                 + blend16_table(c2, t1, t2, t3, t4) * phi + blend16_table(c3, t1, t2, t3, t4) * phi_dot)

    return law


_FACTORIES = {"lqr": lqr, "ts": ts, "integrated": integrated, "ref11": ref11}


def make_law(name: str, gains: dict[str, Any]) -> Law:
    """The law `name` (one of LAWS) built from a gains document."""
    check_choice("controller.law", name, LAWS)
    return _FACTORIES[name](gains)
