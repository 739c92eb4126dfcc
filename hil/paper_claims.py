"""The paper's claims, each turned into a test on the figures of merit of one condition's runs.

A claim's verdict is computed, never written down: ``evaluate(metrics)`` takes ``metrics[experiment][case]``
(as built by :func:`hil.paper_tables.case_metrics`) and returns True (confirmed), False (not confirmed) or None
(undecidable: a figure is missing, for example a signal that never settles), with the numbers it compared.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Mapping

Metrics = Mapping[str, Mapping[str, Mapping[str, object]]]
ABOUT = 0.25  # "about 5.5 s": within 25%
SIMILAR = 0.25  # "similar" settling times: differ by less than 25% of the larger


@dataclass(frozen=True)
class Claim:
    id: str
    text: str
    test: Callable[[Metrics], tuple[bool | None, str]]


def _get(m: Metrics, exp: str, case: str, key: str) -> float | None:
    value = m[exp][case].get(key)
    return None if value is None else float(value)  # type: ignore[arg-type]


def _fmt(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.4g}"


def _all(parts: list[tuple[bool | None, str]]) -> tuple[bool | None, str]:
    verdicts = [p[0] for p in parts]
    verdict = False if False in verdicts else (None if None in verdicts else True)
    return verdict, "; ".join(p[1] for p in parts)


def _less(a: float | None, b: float | None, what: str) -> tuple[bool | None, str]:
    if a is None or b is None:
        return None, f"{what}: {_fmt(a)} vs {_fmt(b)}"
    text = f"{what}: {_fmt(a)} {'<' if a < b else '>='} {_fmt(b)}"
    if _fmt(a) == _fmt(b) and a != b and a != 0:  # equal to 4 digits: say by how little they differ
        text += f" (differ by {(b - a) / abs(a):+.1e} relative)"
    return a < b, text


def _integrated_fastest(signal: str) -> Callable[[Metrics], tuple[bool | None, str]]:
    def test(m: Metrics) -> tuple[bool | None, str]:
        key = f"settling_time_{signal}_s"
        mine = _get(m, "controllers", "integrated", key)
        return _all([_less(mine, _get(m, "controllers", other, key), f"{signal} settling integrated vs {other}")
                     for other in ("lqr", "ref11")])
    return test


def _hoicd_lower(stat: str) -> Callable[[Metrics], tuple[bool | None, str]]:
    def test(m: Metrics) -> tuple[bool | None, str]:
        return _all([_less(_get(m, exp, "hoicd", stat), _get(m, exp, "eso", stat), f"{stat} {exp} hoicd vs eso")
                     for exp in ("observers", "observers_disturbed")])
    return test


def _eso_faster(m: Metrics) -> tuple[bool | None, str]:
    return _less(_get(m, "observers", "eso", "response_s"), _get(m, "observers", "hoicd", "response_s"),
                 "response time eso vs hoicd")


def _eso_larger_excursions(m: Metrics) -> tuple[bool | None, str]:
    parts = []
    for exp in ("observers", "observers_disturbed"):
        for key in ("overshoot_x_m", "undershoot_phi_rad"):
            h, e = _get(m, exp, "hoicd", key), _get(m, exp, "eso", key)
            parts.append(_less(None if h is None else abs(h), None if e is None else abs(e),
                               f"|{key}| {exp} hoicd vs eso"))
    return _all(parts)


def _disturbance_increases_errors(m: Metrics) -> tuple[bool | None, str]:
    return _all([_less(_get(m, "observers", obs, stat), _get(m, "observers_disturbed", obs, stat),
                       f"{stat} {obs} without vs with")
                 for obs in ("hoicd", "eso") for stat in ("rms_error", "max_error")])


def _both_stabilise_with_disturbance(m: Metrics) -> tuple[bool | None, str]:
    flags = {obs: bool(m["observers_disturbed"][obs]["stabilized"]) for obs in ("hoicd", "eso")}
    return all(flags.values()), ", ".join(f"{obs} stabilised: {flag}" for obs, flag in flags.items())


def _settle_near_published(m: Metrics) -> tuple[bool | None, str]:
    parts: list[tuple[bool | None, str]] = []
    for exp in ("observers", "observers_disturbed"):
        for obs in ("hoicd", "eso"):
            for signal, target in (("x", 5.5), ("phi", 4.0)):
                v = _get(m, exp, obs, f"settling_time_{signal}_s")
                ok = None if v is None else abs(v - target) <= ABOUT * target
                parts.append((ok, f"{signal} {exp} {obs}: {_fmt(v)} s vs about {target} s"))
    return _all(parts)


def _observers_similar_settling(m: Metrics) -> tuple[bool | None, str]:
    parts: list[tuple[bool | None, str]] = []
    for exp in ("observers", "observers_disturbed"):
        for signal in ("x", "phi"):
            h = _get(m, exp, "hoicd", f"settling_time_{signal}_s")
            e = _get(m, exp, "eso", f"settling_time_{signal}_s")
            ok = None if h is None or e is None else abs(h - e) < SIMILAR * max(h, e)
            parts.append((ok, f"{signal} {exp}: hoicd {_fmt(h)} s, eso {_fmt(e)} s"))
    return _all(parts)


def _integrated_stable(m: Metrics) -> tuple[bool | None, str]:
    runs = [("controllers", "integrated"), ("observers", "hoicd"), ("observers", "eso")]
    flags = [bool(m[exp][case]["stabilized"]) for exp, case in runs]
    return all(flags), ", ".join(f"{exp}/{case}: {flag}" for (exp, case), flag in zip(runs, flags))


CLAIMS: tuple[Claim, ...] = (
    Claim("integrated_fastest_x", "The integrated controller settles the cart faster than LQR and ref [11] "
          "(Table 2)", _integrated_fastest("x")),
    Claim("integrated_fastest_phi", "The integrated controller settles the angle faster than LQR and ref [11] "
          "(Table 2)", _integrated_fastest("phi")),
    Claim("integrated_stable", "The integrated controller stabilises the pendulum from phi0 = pi/9 "
          "(Eq. 33-34; checked numerically, with exact states and with each observer)", _integrated_stable),
    Claim("hoicd_lower_rms", "The differentiator has a lower RMS error than the ESO, without and with "
          "disturbance (Table 3)", _hoicd_lower("rms_error")),
    Claim("hoicd_lower_peak", "The differentiator has a lower peak error than the ESO, without and with "
          "disturbance (Table 3)", _hoicd_lower("max_error")),
    Claim("eso_faster", "The ESO responds faster than the differentiator (0.08 s vs 0.4 s)", _eso_faster),
    Claim("eso_larger_excursions", "With the ESO the cart overshoot and the angle undershoot are larger than "
          "with the differentiator, without and with disturbance", _eso_larger_excursions),
    Claim("disturbance_increases_errors", "With disturbance the RMS and maximum observer errors increase",
          _disturbance_increases_errors),
    Claim("stable_with_disturbance", "With disturbance both observers still stabilise the pendulum",
          _both_stabilise_with_disturbance),
    Claim("settling_about_5_5_and_4", "With either observer the cart settles after about 5.5 s and the angle "
          f"after about 4 s, without and with disturbance (within {ABOUT:.0%})", _settle_near_published),
    Claim("observers_similar_settling", "The settling times with the two observers are similar "
          f"(within {SIMILAR:.0%})", _observers_similar_settling),
)


def verdict_word(verdict: bool | None) -> str:
    return {True: "confirmed", False: "not confirmed", None: "undecided"}[verdict]


def evaluate(metrics_by_condition: Mapping[str, Metrics]) -> list[dict[str, object]]:
    """Every claim with its verdict and evidence under each condition.

    Returns
    -------
    list of ``{"id", "claim", "verdicts": {condition: "confirmed" | "not confirmed" | "undecided"},
    "evidence": {condition: str}}``.
    """
    out = []
    for claim in CLAIMS:
        results = {cond: claim.test(m) for cond, m in metrics_by_condition.items()}
        out.append({"id": claim.id, "claim": claim.text,
                    "verdicts": {c: verdict_word(v) for c, (v, _) in results.items()},
                    "evidence": {c: text for c, (_, text) in results.items()}})
    return out
