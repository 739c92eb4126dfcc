"""Response metrics shared by the continuous-time reference, the rig and the paper report (ARCHITECTURE.md)."""
from __future__ import annotations

from typing import Sequence

import numpy as np


def settling_time(t: Sequence[float], y: Sequence[float], band: float = 0.02) -> float | None:
    """First time after which |y| stays within `band` times its largest absolute deviation from zero.

    Returns t[0] for an identically zero signal and None if the signal is still outside the band at the end.
    """
    t = np.asarray(t, float)
    a = np.abs(np.asarray(y, float))
    if a.size == 0:
        return None
    peak = a.max()
    if peak == 0.0:
        return float(t[0])
    outside = np.flatnonzero(a > band * peak)
    if outside.size == 0:
        return float(t[0])
    last = outside[-1]
    return None if last == a.size - 1 else float(t[last + 1])


def overshoot(y: Sequence[float]) -> float:
    """The signed value of y at its largest absolute deviation from zero (the cart overshoot of Table 2)."""
    y = np.asarray(y, float)
    return float(y[np.argmax(np.abs(y))])


def undershoot(y: Sequence[float]) -> float:
    """The largest excursion of y to the side opposite y[0] (Table 2's phi undershoot); 0.0 if none."""
    y = np.asarray(y, float)
    side = np.sign(y[0]) if y[0] != 0 else np.sign(y[np.argmax(np.abs(y))])
    opposite = y * side
    low = opposite.min()
    return float(low * side) if low < 0 else 0.0
