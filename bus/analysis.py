"""Worst-case response times of CAN messages: the revised schedulability analysis of Davis, Burns, Bril and
Lukkien, "Controller Area Network (CAN) schedulability analysis: refuted, revisited and revised", Real-Time
Systems 35 (2007), Section 3.3 (equations 3 to 9 there).

Model: fixed-priority non-preemptive scheduling of frames on one bus; the lower the arbitration key
(:func:`bus.restbus.arbitration_key`) the higher the priority; every node queues its frames by priority and
enters its highest-priority one into arbitration (as :class:`bus.channel.Channel` does); message ``m`` is
queued at most once per period ``T_m``, up to a queueing jitter ``J_m`` after its period starts; no errors.
``C_m`` is its longest transmission time, the frame at worst-case stuffing with the 3-bit inter-frame space
(:func:`bus.timing.worst_case_bits`), ``tau`` one bit time. For message ``m``:

* blocking: ``B_m = max(C_k, k in lp(m))``, the longest lower-priority frame (one may have just started);
* the level-m busy period: ``t_m = B_m + sum(ceil((t_m + J_k) / T_k) C_k, k in hp(m) and m)``, from
  ``t_m = C_m``;
* the instances in it: ``Q_m = ceil((t_m + J_m) / T_m)``;
* for each instance ``q = 0 .. Q_m - 1`` the queueing delay
  ``w_m(q) = B_m + q C_m + sum(ceil((w_m(q) + J_k + tau) / T_k) C_k, k in hp(m))``, from ``B_m + q C_m``;
* its response time ``R_m(q) = J_m + w_m(q) - q T_m + C_m``; the bound ``R_m = max_q R_m(q)``.

All of it is computed in exact rational numbers of bit times (periods given in seconds are taken as the
nearest fraction with a denominator of at most 1e9), so a ceiling never falls on the wrong side of an integer.
The bound is measured from the queueing of the frame to the end of its inter-frame space; the channel model
delivers a frame ``IFS_BITS`` earlier (at the end of its EOF) plus the receiver's latency and jitter
(:func:`delivery_bound_s`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction
from typing import Iterable

from bus.errors import ConfigError
from bus.timing import IFS_BITS, fd_worst_case_phase_bits

#: A busy period longer than this many bit times is taken as unbounded (the bus is overloaded).
MAX_BUSY_BITS = 10 ** 10


@dataclass(frozen=True)
class AnalysedMessage:
    """A message of the analysis: its priority (lower key = higher priority), period, frame length in bits
    (the inter-frame space included; a CAN FD frame's in bit times of the nominal rate, a fraction where its data
    phase is faster: :func:`fd_frame_bit_times`) and queueing jitter."""

    name: str
    key: int
    period_s: float
    frame_bits: int | Fraction
    jitter_s: float = 0.0


@dataclass(frozen=True)
class ResponseTime:
    """The analysis of one message; times in seconds (``math.inf`` where the busy period does not end)."""

    name: str
    period_s: float
    frame_bits: int | float  # in nominal bit times (a CAN FD frame's: a fraction)
    transmission_s: float  # C_m
    blocking_s: float  # B_m
    interference_s: float  # of the worst instance: w_m(q) - B_m - q C_m
    busy_period_s: float  # t_m
    instances: int  # Q_m
    worst_instance: int  # the q giving R_m
    wcrt_s: float  # R_m

    def as_dict(self) -> dict:
        return {"period_s": self.period_s, "frame_bits": self.frame_bits, "transmission_s": self.transmission_s,
                "blocking_s": self.blocking_s, "interference_s": self.interference_s,
                "busy_period_s": self.busy_period_s, "instances": self.instances,
                "worst_instance": self.worst_instance, "wcrt_s": self.wcrt_s}


def fd_frame_bit_times(length: int, bitrate: int, data_bitrate: int) -> Fraction:
    """A CAN FD frame of ``length`` bytes at worst-case stuffing (bit rate switch on, the inter-frame space
    included) in bit times of the nominal ``bitrate``: its nominal-rate bits plus its data-phase bits scaled by
    ``bitrate / data_bitrate`` (:func:`bus.timing.fd_worst_case_phase_bits`)."""
    nominal, fast = fd_worst_case_phase_bits(length)
    return nominal + Fraction(fast * bitrate, data_bitrate)


def _bits(seconds: float, bitrate: int) -> Fraction:
    return Fraction(seconds).limit_denominator(10 ** 9) * bitrate


def response_times(messages: Iterable[AnalysedMessage], bitrate: int,
                   names: Iterable[str] | None = None) -> dict[str, ResponseTime]:
    """Worst-case response time of every message (or of the ``names`` given) on a ``bitrate`` bus.

    Raises
    ------
    ConfigError
        Two messages with one key (one priority), a period or length that is not positive.
    """
    msgs = sorted(messages, key=lambda m: m.key)
    for a, b in zip(msgs, msgs[1:]):
        if a.key == b.key:
            raise ConfigError(f"messages {a.name!r} and {b.name!r} have the same identifier: CAN needs one "
                              f"sender per identifier")
    for m in msgs:
        if not (m.period_s > 0 and m.frame_bits > 0 and m.jitter_s >= 0):
            raise ConfigError(f"message {m.name!r}: period {m.period_s!r} s and length {m.frame_bits!r} bits must "
                              f"be positive, jitter {m.jitter_s!r} s at least 0")
    wanted = set(names) if names is not None else None
    T = [_bits(m.period_s, bitrate) for m in msgs]
    J = [_bits(m.jitter_s, bitrate) for m in msgs]
    C = [Fraction(m.frame_bits) for m in msgs]
    # exact, in integers: every quantity in units of 1/D bit, D the common denominator (1 for classical frames
    # at whole-bit periods; an FD frame's data phase brings a small one), which Fraction arithmetic would redo
    # at every step
    D = math.lcm(*(x.denominator for x in (*T, *J, *C)))
    Ti, Ji, Ci = ([int(x * D) for x in xs] for xs in (T, J, C))
    out = {}
    for i, m in enumerate(msgs):
        if wanted is not None and m.name not in wanted:
            continue
        out[m.name] = _one(i, m, Ti, Ji, Ci, D, bitrate)
    return out


def _cdiv(a: int, b: int) -> int:
    return -((-a) // b)


def _one(i: int, m: AnalysedMessage, T: list[int], J: list[int], C: list[int], D: int,
         bitrate: int) -> ResponseTime:
    """Davis et al. (2007), eqs. 5-9, for message ``i`` of the priority-ordered lists (in 1/D bit units)."""
    s = 1.0 / bitrate

    def sec(x: int) -> float:  # the same float as the exact rational's
        return float(Fraction(x, D)) * s

    B = max(C[i + 1:], default=0)
    hp = range(i)
    t = C[i]
    limit = MAX_BUSY_BITS * D
    while True:  # the level-m busy period
        nxt = B + sum(_cdiv(t + J[k], T[k]) * C[k] for k in range(i + 1))
        if nxt == t or nxt > limit:
            break
        t = nxt
    if nxt > limit:
        return ResponseTime(m.name, m.period_s, _number(Fraction(C[i], D)), sec(C[i]), sec(B), math.inf, math.inf,
                            0, 0, math.inf)
    Q = _cdiv(t + J[i], T[i])
    best, best_q, best_w = None, 0, 0
    for q in range(Q):
        w = B + q * C[i]
        while True:
            nxt = B + q * C[i] + sum(_cdiv(w + J[k] + D, T[k]) * C[k] for k in hp)  # + one bit time (tau_bit)
            if nxt == w:
                break
            w = nxt
        r = J[i] + w - q * T[i] + C[i]
        if best is None or r > best:
            best, best_q, best_w = r, q, w
    return ResponseTime(m.name, m.period_s, _number(Fraction(C[i], D)), sec(C[i]), sec(B),
                        sec(best_w - B - best_q * C[i]), sec(t), Q, best_q, sec(best))


def _number(x: Fraction) -> int | float:
    return int(x) if x.denominator == 1 else float(x)


def delivery_bound_s(r: ResponseTime, bitrate: int, latency_s: float, jitter_s: float) -> float:
    """The latest the channel model delivers the message after its queueing: the end of its EOF (the bound less
    the inter-frame space) plus the receive latency and its jitter bound."""
    return r.wcrt_s - IFS_BITS / bitrate + latency_s + jitter_s
