"""Takagi-Sugeno premise variables, sector memberships and rule matrices (docs/paper.md, Eq. 17-31).

Premise variables (z4 corrected to phi_dot sin phi, as the derivation needs)::

    z1 = 1 / (l (m_p sin^2 phi + m_c)),  z2 = sin(phi)/phi,  z3 = cos phi,  z4 = phi_dot sin phi

Both the 2-state model of the paper and our 4-state model for ref [11] are multilinear in (z1..z4), so the
16-corner sector model ``sum_m w_m A_m`` equals ``A(z)`` exactly inside the box. Rule ``m`` takes corner
``z_i,max`` when bit ``i`` of ``m`` is set (bit 0 is z1), so the weight of rule ``m`` is the product of
``t_i = h_i^1`` or ``1 - t_i``. The tick uses the plain-float functions; the design uses the numpy ones.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from plant_fmu.reference import PlantParams

N_PREMISES = 4
N_RULES = 16


def premise_bounds(p: PlantParams, phi_max: float, phi_dot_max: float) -> tuple[list[float], list[float]]:
    """Sector bounds of z1..z4 over |phi| <= phi_max (< pi/2), |phi_dot| <= phi_dot_max.

    Returns
    -------
    (z_min, z_max) : two lists of 4 floats.
    """
    s = math.sin(phi_max)
    z_min = [1.0 / (p.l * (p.m_p * s * s + p.m_c)), s / phi_max, math.cos(phi_max), -phi_dot_max * s]
    z_max = [1.0 / (p.l * p.m_c), 1.0, 1.0, phi_dot_max * s]
    return z_min, z_max


def premises(phi: float, phi_dot: float, m_p: float, m_c: float, l: float) -> tuple[float, float, float, float]:
    """z1..z4 at a state (plain floats; z2 is 1 at phi = 0)."""
    s = math.sin(phi)
    z2 = s / phi if abs(phi) > 1e-9 else 1.0
    return 1.0 / (l * (m_p * s * s + m_c)), z2, math.cos(phi), phi_dot * s


def corner(m: int, z_min: Sequence[float], z_max: Sequence[float]) -> list[float]:
    """The z vector at rule m's corner of the box."""
    return [z_max[i] if (m >> i) & 1 else z_min[i] for i in range(N_PREMISES)]


def ts_matrices(z: Sequence[float], p: PlantParams) -> tuple[np.ndarray, np.ndarray]:
    """The paper's 2-state model (x_bar = [phi, phi_dot]) at premise values z."""
    z1, z2, z3, z4 = z
    a = np.array([[0.0, 1.0], [(p.m_c + p.m_p) * p.g * z1 * z2, -p.m_p * p.l * z1 * z3 * z4]])
    b = np.array([[0.0], [-z1 * z3]])
    return a, b


def ts4_matrices(z: Sequence[float], p: PlantParams) -> tuple[np.ndarray, np.ndarray]:
    """Our 4-state T-S model for ref [11] (x = [x, x_dot, phi, phi_dot]) at premise values z.

    From docs/paper.md Eq. 4-5 with 1/D = l z1, sin phi = z2 phi, phi_dot^2 sin phi = z4 phi_dot:
    x_ddot = l z1 (-m_p g z2 z3 phi + m_p l z4 phi_dot + u), phi_ddot = z1 ((m_c+m_p) g z2 phi
    - m_p l z3 z4 phi_dot - z3 u).
    """
    z1, z2, z3, z4 = z
    mp, mc, l, g = p.m_p, p.m_c, p.l, p.g
    a = np.array([
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, -mp * g * l * z1 * z2 * z3, mp * l * l * z1 * z4],
        [0.0, 0.0, 0.0, 1.0],
        [0.0, 0.0, (mc + mp) * g * z1 * z2, -mp * l * z1 * z3 * z4],
    ])
    b = np.array([[0.0], [l * z1], [0.0], [-z1 * z3]])
    return a, b


def memberships(z: Sequence[float], z_min: Sequence[float], z_max: Sequence[float]) -> list[float]:
    """t_i = h_i^1 = (z_i - z_min)/(z_max - z_min), with z clipped to the box."""
    out = []
    for zi, lo, hi in zip(z, z_min, z_max):
        out.append((min(max(zi, lo), hi) - lo) / (hi - lo))
    return out


def weights(t: Sequence[float]) -> np.ndarray:
    """The 16 rule weights w_m = prod_i (t_i if bit i of m else 1 - t_i)."""
    w = np.ones(N_RULES)
    for m in range(N_RULES):
        for i in range(N_PREMISES):
            w[m] *= t[i] if (m >> i) & 1 else 1.0 - t[i]
    return w


def blend16(c: Sequence[float], t1: float, t2: float, t3: float, t4: float) -> float:
    """sum_m w_m c_m by nested linear interpolation (15 lerps, plain floats, no lists)."""
    a0 = c[0] + t1 * (c[1] - c[0])
    a1 = c[2] + t1 * (c[3] - c[2])
    a2 = c[4] + t1 * (c[5] - c[4])
    a3 = c[6] + t1 * (c[7] - c[6])
    a4 = c[8] + t1 * (c[9] - c[8])
    a5 = c[10] + t1 * (c[11] - c[10])
    a6 = c[12] + t1 * (c[13] - c[12])
    a7 = c[14] + t1 * (c[15] - c[14])
    b0 = a0 + t2 * (a1 - a0)
    b1 = a2 + t2 * (a3 - a2)
    b2 = a4 + t2 * (a5 - a4)
    b3 = a6 + t2 * (a7 - a6)
    c0 = b0 + t3 * (b1 - b0)
    c1 = b2 + t3 * (b3 - b2)
    return c0 + t4 * (c1 - c0)
