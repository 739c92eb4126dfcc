"""The runs behind the paper reproduction: three conditions, the experiments' cases, and stability sweeps.

Conditions:

- ``paper``: ``controller.simulate.simulate_closed_loop``, the continuous-time plant and controller with exact
  states (observers integrated with the plant), as the paper's Simulink model.
- ``ideal_rig``: the HIL rig with quantisation and delays made negligible (2^20 counts per revolution, 10 um cart
  encoder, 100 Mbit/s, no latency or jitter, sensor and firmware at 10 kHz, no DAC step, no force limit in
  reach): it must agree with ``paper``, which shows the rig itself adds no error.
- ``realistic_rig``: the default scenario (4096 counts per revolution, 0.1 mm, 1 Mbit/s with 50 us latency and
  10 us jitter, 1 kHz firmware, 100 N force limit).

The rigs estimate x_dot from the cart encoder. The ideal rig uses the backward difference in every run
(``controller.cart_velocity = "difference"``; at 10 kHz of a 10 um encoder it is the exact x_dot within the
agreement tolerance), so that its tables compare directly with condition 1's exact x_dot. The realistic rig
keeps the firmware's default (``auto``: the differentiator on x when an observer runs). :data:`LIKE_FIRMWARE`
names condition 1 with x_dot from a continuous-time differentiator on x, as the realistic firmware: the report
shows what estimating x_dot that way costs.

Every function here is a plain module-level function of picklable arguments, so the workers of
``hil.batch.engine.Engine`` can run them; a stability limit is a job of one run at a time (:func:`stability_limit_steps`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Generator, Mapping

import numpy as np

from controller.simulate import simulate_closed_loop
from hil.paper.tables import case_metrics, stabilized
from hil.rig.disturbance import HeldSignal, white_noise_samples
from hil.rig.master import run_scenario
from hil.rig.scenario import load_scenario

CONDITIONS = ("paper", "ideal_rig", "realistic_rig")
LIKE_FIRMWARE = "paper_hoicd_x_dot"  # condition 1 with x_dot estimated as the firmware does
RIG_OVERRIDES: dict[str, dict[str, Any]] = {
    "ideal_rig": {
        "sensor.encoder_cpr": 2 ** 20, "sensor.cart_lsb_m": 1e-5, "sensor.period_s": 1e-4,
        "controller.period_s": 1e-4, "bus.bitrate": 100_000_000, "bus.latency_s": 0.0, "bus.jitter_s": 0.0,
        "actuator.dac_lsb_n": 0.0, "actuator.u_max": 300.0, "controller.cart_velocity": "difference",
        "controller.trip_x_m": 5.0,  # the interlock inside the +-5.24 m of the 0.01 mm cart encoder
    },
    "realistic_rig": {},
}
# The observers started at zero ask for up to about 1200 N at start-up (the ESO): in the ideal rig their runs
# get a force range beyond that (16-bit ForceCommand at 0.04 N), since the paper's model has no limit; the
# exact-state runs keep 0.01 N, whose rounding bias moves the cart less.
IDEAL_OBSERVER_FORCE = {"actuator.force_lsb_n": 0.04, "actuator.u_max": 1300.0}
PHI0 = math.pi / 9
NOISE_POWER = 0.01  # the paper's "noise power of 0.01", on the cart force input d (N^2 s)
NOISE_SAMPLE_S = 0.01  # our choice (the paper gives none): 10 ms hold, so the force has a std of 1 N
SEED = 0
REFERENCE_DT = 1e-4  # the reference's output grid: the same as the ideal rig's controller ticks
TRACE_KEYS = ("t", "x", "x_dot", "phi", "phi_dot", "phi_dot_hat", "u")


@dataclass(frozen=True)
class Case:
    """One run of an experiment: a control law, an observer and whether the disturbance is on."""

    experiment: str
    name: str
    law: str
    observer: str
    disturbed: bool = False


EXPERIMENTS: dict[str, tuple[Case, ...]] = {
    "controllers": tuple(Case("controllers", law, law, "none") for law in ("lqr", "ref11", "integrated")),
    "observers": tuple(Case("observers", obs, "integrated", obs) for obs in ("hoicd", "eso")),
    "observers_disturbed": tuple(Case("observers_disturbed", obs, "integrated", obs, True)
                                 for obs in ("hoicd", "eso")),
}


SPREAD_SEEDS = (1, 2, 3, 4)  # with SEED: five realisations of the disturbance, for the spread between seeds


def disturbance_signal(duration_s: float, seed: int = SEED):
    """The disturbance d(t) shared by every condition: the rig's own generator, seed and hold time."""
    return HeldSignal(white_noise_samples(NOISE_POWER, NOISE_SAMPLE_S, duration_s, seed), NOISE_SAMPLE_S)


def scenario_overrides(condition: str, case: Case, duration_s: float, seed: int = SEED,
                       **extra: Any) -> dict[str, Any]:
    """The scenario keys of a rig condition for one case (``extra`` wins, e.g. a swept latency)."""
    over: dict[str, Any] = {
        "run.duration_s": duration_s, "run.seed": seed, "run.progress": False, "plant.phi0": PHI0,
        "controller.law": case.law, "controller.observer": case.observer, "controller.observer_init": "zero",
        "disturbance.kind": "white" if case.disturbed else "none",
        "disturbance.power": NOISE_POWER, "disturbance.sample_s": NOISE_SAMPLE_S,
    }
    over.update(RIG_OVERRIDES[condition])
    if condition == "ideal_rig" and case.observer != "none":
        over.update(IDEAL_OBSERVER_FORCE)
    over.update(extra)
    return over


def run_case(condition: str, case: Case, duration_s: float, seed: int = SEED, **extra: Any) -> dict[str, np.ndarray]:
    """Run one case under one condition and return its trace (``TRACE_KEYS``, one row per sample or tick).

    ``seed`` is the disturbance's; ``extra`` are scenario overrides for the rig conditions, or ``observer_init``
    / ``params`` / ``cart_velocity`` for ``paper``; ``LIKE_FIRMWARE`` is ``paper`` with ``cart_velocity="hoicd"``.
    """
    if condition == LIKE_FIRMWARE:
        return _run_reference(case, duration_s, seed, cart_velocity="hoicd", **extra)
    if condition == "paper":
        return _run_reference(case, duration_s, seed, **extra)

    result = run_scenario(load_scenario(None, scenario_overrides(condition, case, duration_s, seed, **extra)),
                          None, record=False)
    tr = result.trace
    trace = {k: np.asarray(tr[k], float) for k in TRACE_KEYS if k != "u"}
    trace["u"] = np.asarray(tr["u_applied"], float)
    return trace


def _run_reference(case: Case, duration_s: float, seed: int, observer_init: str = "zero", params: Any = None,
                   cart_velocity: str = "exact") -> dict[str, np.ndarray]:
    out = simulate_closed_loop(
        case.law, case.observer, phi0=PHI0, x0=0.0, duration=duration_s, params=params,
        d_fn=disturbance_signal(duration_s, seed) if case.disturbed else None, observer_init=observer_init,
        sample_dt=REFERENCE_DT, cart_velocity=cart_velocity)
    return {k: np.asarray(out[k], float) for k in TRACE_KEYS}


def run_and_measure(condition: str, case: Case, duration_s: float) -> tuple[str, Case, dict, dict]:
    """Pool task: run a case and return ``(condition, case, metrics, trace)``."""
    trace = run_case(condition, case, duration_s)
    return condition, case, case_metrics(trace), trace


def measure_seed(condition: str, case: Case, duration_s: float, seed: int) -> tuple[str, int, dict]:
    """Pool task: the metrics of a case with another seed of the disturbance, ``(case name, seed, metrics)``."""
    return case.name, seed, case_metrics(run_case(condition, case, duration_s, seed))


def stabilises(law: str, duration_s: float, observer: str = "none", **overrides: Any) -> bool:
    """Whether ``law`` with ``observer`` ("none": backward differences) stabilises from pi/9 on the realistic rig."""
    case = Case("sweep", law, law, observer)
    return stabilized(run_case("realistic_rig", case, duration_s, **overrides))


def stabilises_at(law: str, duration_s: float, observer: str, key: str, value: Any) -> bool:
    """Engine task: :func:`stabilises` with one scenario key set."""
    return stabilises(law, duration_s, observer, **{key: value})


def stability_limit_steps(law: str, key: str, candidates: tuple[float, ...] | list[float], duration_s: float,
                          observer: str = "none") -> Generator[tuple, bool, dict[str, Any]]:
    """Bisection for the last of ``candidates`` (ordered from benign to harsh) that still stabilises.

    A job of ``hil.batch.engine.Engine.drive``: yields each run it needs as ``(stabilises_at, *args)`` and receives
    whether it stabilised. Assumes one transition from stable to unstable along the list (checked at both ends).
    Returns ``{"law", "observer", "key", "limit", "first_unstable", "runs": [[value, stable], ...]}``; ``limit``
    is None when even the first candidate fails and ``first_unstable`` None when even the last succeeds.
    """
    runs: list[list[Any]] = []

    def probe(i: int) -> tuple:
        return (stabilises_at, law, duration_s, observer, key, candidates[i])

    def result(limit: Any, first_unstable: Any) -> dict[str, Any]:
        return {"law": law, "observer": observer, "key": key, "limit": limit, "first_unstable": first_unstable,
                "runs": runs}

    lo, hi = 0, len(candidates) - 1
    stable = yield probe(lo)
    runs.append([candidates[lo], stable])
    if not stable:
        return result(None, candidates[lo])
    stable = yield probe(hi)
    runs.append([candidates[hi], stable])
    if stable:
        return result(candidates[hi], None)
    while hi - lo > 1:  # invariant: candidates[lo] stable, candidates[hi] unstable
        mid = (lo + hi) // 2
        stable = yield probe(mid)
        runs.append([candidates[mid], stable])
        if stable:
            lo = mid
        else:
            hi = mid
    return result(candidates[lo], candidates[hi])


def to_jsonable(value: Any) -> Any:
    """numpy scalars and arrays to plain Python, recursively (for paper.json)."""
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
