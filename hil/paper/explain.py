"""The report's explanations: why our numbers differ from the paper's, and what the realistic rig changes.

The prose is fixed but every number in it comes from the runs (``metrics``, the extra reference runs and the
design), so the text follows the results when an input changes.
"""
from __future__ import annotations

import math
from typing import Any, Mapping

from controller.observers import Hoicd
from hil.paper import causes, deviations, disturbance, sensitivity
from hil.paper.runs import PHI0
from hil.paper.tables import ERROR_TAIL_S, PAPER_TABLE2, PAPER_TABLE3, PUBLISHED_K, TABLE2_COLUMNS, rel_diff
from hil.rig.scenario import load_scenario
from plant_fmu.reference import PlantParams


def extra_tasks(duration_s: float) -> list[tuple[str, Any, tuple]]:
    """The explanatory runs of the report's deviations and condition 1's seeds, as pool tasks of kind "extra"
    (their results arrive as ``extra_metrics[name]``); the heaviest runs, so they go first."""
    return disturbance.seed_tasks(duration_s) + deviations.tasks(duration_s)


def seed_results(metrics: Mapping[str, Any], extra: Mapping[str, Any],
                 by_seed_realistic: Mapping[str, Mapping[int, Any]]) -> dict[str, Any]:
    """The seed spread and the claims' verdicts per seed under conditions 1 (from ``extra``) and 3."""
    by = {"paper": disturbance.collect_seeds(extra, metrics["paper"]), "realistic_rig": by_seed_realistic}
    return {"seeds_by_condition": {c: disturbance.seed_spread(b) for c, b in by.items()},
            "seed_verdicts": {c: disturbance.seed_verdicts(metrics[c], b) for c, b in by.items()}}


def report_extras(results: Mapping[str, Any], traces: Mapping[str, Any], extra: Mapping[str, Any],
                  gains: Mapping[str, Any], duration_s: float) -> dict[str, Any]:
    """The band sensitivity of every settling time, the LQR column under each cause and the deviations."""
    params = PlantParams()
    sens = sensitivity.all_settling(traces)
    out: dict[str, Any] = {"band_sensitivity": sens,
                           "band_verdicts": {c: sensitivity.band_verdicts(results["metrics"][c], sens[c]) for c in sens},
                           "lqr_causes": causes.lqr_causes(gains, params, duration_s, PHI0),
                           "realistic_u_max_n": load_scenario(None)["actuator.u_max"]}
    out["deviations"] = deviations.deviation_rows({**results, **out}, extra, gains, traces, params, duration_s)
    return out


def _f(v: Any, d: int = 4) -> str:
    return "n/a" if v is None else f"{float(v):.{d}g}"


def _gravity_text(k: list[float], k_dev: float, lqr: Mapping[str, Any], g98: Mapping[str, Any] | None) -> str:
    text = ("**Gravity.** Our LQR gain for g = 9.81 is K = [" + ", ".join(f"{v:.4f}" for v in k) + "], within "
            f"{k_dev:.1e} of the published K")
    if not g98:
        return text + "."
    k98 = g98.get("lqr_K")
    if k98:
        dev98 = max(abs(a - b) for a, b in zip(k98, PUBLISHED_K))
        text += f"; for the text's g = 9.8 it is [{', '.join(f'{v:.4f}' for v in k98)}], {dev98:.1e} away"
        if dev98 > 10 * k_dev:
            text += ", so the published K was computed with g = 9.81"
    paper = PAPER_TABLE2["Settling time (s)"]
    moves, gaps = [], []
    for key, group in (("settling_time_x_s", "Cart position (x_d)"), ("settling_time_phi_s", "Pendulum angle (phi)")):
        a, b = lqr.get(key), g98.get(key)
        if a is not None and b is not None:
            moves.append(abs(b - a) / a)
            gaps.append(abs(a - paper[group]["LQR"]) / paper[group]["LQR"])
    text += (". Redesigning and simulating with g = 9.8 changes the LQR settling times from "
             f"{_f(lqr['settling_time_x_s'])} s to {_f(g98['settling_time_x_s'])} s (x) and from "
             f"{_f(lqr['settling_time_phi_s'])} s to {_f(g98['settling_time_phi_s'])} s (phi)")
    if moves:
        share = max(moves) / min(gaps) if min(gaps) > 0 else math.inf
        text += (f", by at most {100 * max(moves):.2g}%, against gaps of {100 * min(gaps):.0f}-"
                 f"{100 * max(gaps):.0f}% to the published LQR times: "
                 + ("the value of g explains none of them." if share < 0.1 else
                    f"the value of g accounts for up to {100 * share:.0f}% of the smallest gap."))
    return text


def _settling_alternatives(paper_metrics: Mapping[str, Any]) -> list[str]:
    lines = ["| controller | x: 2% (ours) | x: 5% | x: published | phi: 2% (ours) | phi: 5% | phi: published |",
             "|---|---|---|---|---|---|---|"]
    for col, law in TABLE2_COLUMNS.items():
        m = paper_metrics["controllers"][law]
        lines.append(f"| {col} | {_f(m['settling_time_x_s'])} | {_f(m.get('settling_time_x_5pct_s'))} | "
                     f"{PAPER_TABLE2['Settling time (s)']['Cart position (x_d)'][col]} | "
                     f"{_f(m['settling_time_phi_s'])} | {_f(m.get('settling_time_phi_5pct_s'))} | "
                     f"{PAPER_TABLE2['Settling time (s)']['Pendulum angle (phi)'][col]} |")
    return lines


def _lqr_verdict(lqr: Mapping[str, Any]) -> str:
    paper = PAPER_TABLE2["Settling time (s)"]
    ours = [lqr.get(k) for k in ("settling_time_x_s", "settling_time_x_5pct_s", "settling_time_phi_s",
                                  "settling_time_phi_5pct_s")]
    pub = [paper["Cart position (x_d)"]["LQR"]] * 2 + [paper["Pendulum angle (phi)"]["LQR"]] * 2
    if any(v is None for v in ours):
        return "Some LQR settling times are undefined (the signal leaves the band at the end of the run)."
    faster = [o < p for o, p in zip(ours, pub)]
    if all(faster):
        return ("Our LQR, with the very gain the paper published, settles faster than the published LQR times "
                "with either band, so the published times do not come from this plant and this K with a 2% or "
                "5% band around zero. Each other suggested cause is tested in [The LQR column under each "
                "suggested cause](#lqr).")
    if not any(faster):
        return "Our LQR settles more slowly than the published times under either band."
    return "Our LQR settling times bracket the published ones depending on the band: the criterion matters."


def explain(metrics: Mapping[str, Any], extra: Mapping[str, Any], gains: Mapping[str, Any]) -> dict[str, Any]:
    """Numbers and text of the "why we differ" section.

    Parameters
    ----------
    metrics : ``metrics[condition][experiment][case]``.
    extra : metrics of the explanatory reference runs (``g_9_8``, ``measured_init_hoicd``, ``measured_init_eso``).
    gains : the design document used by every condition.
    """
    ref = metrics["paper"]
    k = gains["lqr"]["K"]
    k_dev = max(abs(a - b) for a, b in zip(k, PUBLISHED_K))
    lqr, g98 = ref["controllers"]["lqr"], extra.get("g_9_8")
    di = gains["design_inputs"]
    text = [_gravity_text(k, k_dev, lqr, g98), "",
        "**Settling criterion.** The paper does not say how it measured settling. With the same trajectories, "
        "a 5% band instead of 2% gives (condition 1):",
        "",
        *_settling_alternatives(ref),
        "",
        _lqr_verdict(lqr),
        "",
        "**The LMI region (Table 1 is missing).** The T-S fuzzy gains depend on the premise-variable box, which "
        f"we derived from |phi| <= {math.degrees(di['phi_max']):.0f} deg and |phi_dot| <= {di['phi_dot_max']:g} "
        "rad/s (z1 in [" + ", ".join(f"{v:.4f}" for v in gains['ts']['bounds']['z1']) + "], z4 in [" +
        ", ".join(f"{v:.3f}" for v in gains["ts"]["bounds"]["z4"]) + "]), solved with "
        f"{di['solver']}, a decay rate of {di['decay_rate']:g} and, since the LMIs alone are homogeneous, a "
        "certified invariant ellipsoid in the region with a bound on the PDC force, maximising log det S "
        "(docs/controller-design.md). Any feasible point is as valid as another, and the integrated and ref [11] "
        "rows of Table 2 depend on the point: our integrated controller is not the paper's (docs/controller-design.md "
        "tabulates the slowest closed-loop pole and the settling times over several regions and decay "
        "rates). Whether the paper's ordering of the controllers in Table 2 comes from the method or from its "
        "unpublished gains cannot be decided without Table 1.",
        "",
    ]
    text += _observer_init_text(ref, extra)
    text += [
        "",
        "**Minimum errors.** The minimum of |error| over a run is the value at the sample nearest to a zero "
        "crossing of the error: it depends on the sample grid, not on the observer (the paper's "
        f"{PAPER_TABLE3['The minimum error (high-order)']['Without disturbance']:.2g} and "
        f"{PAPER_TABLE3['The minimum error (extended)']['Without disturbance']:.2g} are as arbitrary as ours), "
        "so these rows are reported without a relative difference (n/a in Table 3) "
        "and excluded from every comparison.",
    ]
    return {"text": text, "lqr_K": list(k), "lqr_K_max_deviation_from_published": k_dev,
            "g_9_8_lqr": g98, "observer_init_measured": {o: extra.get(f"measured_init_{o}") for o in ("hoicd", "eso")}}


def _observer_init_text(ref: Mapping[str, Any], extra: Mapping[str, Any]) -> list[str]:
    lines = ["**Observer initial state.** Both observers start at zero while phi(0) = pi/9, as in the paper. "
             "Started at the first measurement instead (condition 1):", "",
             "| observer | RMS error, zero start | RMS error, measured start | max error, zero start | "
             "max error, measured start |", "|---|---|---|---|---|"]
    for obs in ("hoicd", "eso"):
        z, m = ref["observers"][obs], extra.get(f"measured_init_{obs}") or {}
        lines.append(f"| {obs} | {_f(z.get('rms_error'))} | {_f(m.get('rms_error'))} | {_f(z.get('max_error'))} | "
                     f"{_f(m.get('max_error'))} |")
    cut = {}
    for stat in ("max_error", "rms_error"):
        cut[stat] = [-(rel_diff((extra.get(f"measured_init_{o}") or {}).get(stat), ref["observers"][o].get(stat))
                       or 0.0) for o in ("hoicd", "eso")]
    peak = cut["max_error"]
    if min(peak) >= 0.9:
        verdict = "nearly all of each peak error of Table 3 is the observers' start-up transient from zero."
    elif min(peak) >= 0.5:
        verdict = "most of each peak error of Table 3 is the observers' start-up transient from zero."
    else:
        verdict = "the peak errors of Table 3 are not mainly a start-up transient."
    lines += ["", f"Starting at the measurement cuts the peak error by {_share(peak[0])} (hoicd) and "
              f"{_share(peak[1])} (eso), and the RMS error by {_share(cut['rms_error'][0])} and "
              f"{_share(cut['rms_error'][1])}: {verdict}"]
    return lines


def _share(r: float) -> str:
    """A reduction as a percentage with the digits that tell 99% from 99.9% (e.g. 94%, 99.96%)."""
    if not 0 < r < 1:
        return f"{100 * r:.0f}%"
    return f"{100 * r:.{max(0, -math.floor(math.log10(1 - r)) - 2)}f}%"


def realistic_changes(results: Mapping[str, Any]) -> list[str]:
    """Sentences with numbers: condition 3 against condition 1 for the tables and the claims."""
    sc = load_scenario(None)
    cpr, u_max = sc["sensor.encoder_cpr"], sc["actuator.u_max"]
    m1, m3 = results["metrics"]["paper"], results["metrics"]["realistic_rig"]

    def force(a: Mapping[str, Any], b: Mapping[str, Any]) -> str:
        limited = " (the force limit)" if b["peak_abs_u_n"] >= u_max * (1 - 1e-9) else ""
        return f"peak |u| {_f(a['peak_abs_u_n'], 3)} -> {_f(b['peak_abs_u_n'], 3)} N{limited}"

    lines = ["Condition 1 -> condition 3:", ""]
    for law in TABLE2_COLUMNS.values():
        a, b = m1["controllers"][law], m3["controllers"][law]
        lines.append(f"- {law}, no observer: settling x {_f(a['settling_time_x_s'])} -> {_f(b['settling_time_x_s'])} s, "
                     f"phi {_f(a['settling_time_phi_s'])} -> {_f(b['settling_time_phi_s'])} s, cart overshoot "
                     f"{_f(a['overshoot_x_m'])} -> {_f(b['overshoot_x_m'])} m, {force(a, b)}, stabilised: "
                     f"{b['stabilized']} (final |phi| {_f(b['final_abs_phi_rad'], 3)} rad).")
    for exp, what in (("observers", "without disturbance"), ("observers_disturbed", "with disturbance")):
        for obs in ("hoicd", "eso"):
            a, b = m1[exp][obs], m3[exp][obs]
            change = rel_diff(b.get("rms_error"), a.get("rms_error"))
            lines.append(f"- integrated + {obs}, {what}: RMS error {_f(a.get('rms_error'))} -> "
                         f"{_f(b.get('rms_error'))} rad/s ({'n/a' if change is None else f'{100 * change:+.1f}%'}), "
                         f"max error {_f(a.get('max_error'))} -> {_f(b.get('max_error'))} rad/s, RMS error over "
                         f"the last {ERROR_TAIL_S:g} s {_f(a.get('tail_rms_error'), 3)} -> "
                         f"{_f(b.get('tail_rms_error'), 3)} rad/s, response {_f(a.get('response_s'))} -> "
                         f"{_f(b.get('response_s'))} s, {force(a, b)}.")
    q, eps = 2 * math.pi / cpr, Hoicd(1e-3).eps
    floors = [m3["observers"][o].get("tail_rms_error") for o in ("hoicd", "eso")]
    floors1 = [m1["observers"][o].get("tail_rms_error") for o in ("hoicd", "eso")]
    transient = all((m3[e][o].get("tail_rms_error") or 0.0) < 0.5 * (m3[e][o].get("rms_error") or 0.0)
                    for e in ("observers", "observers_disturbed") for o in ("hoicd", "eso"))
    asks = max(float(m1[e][o]["peak_abs_u_n"]) for e in ("observers", "observers_disturbed") for o in ("hoicd", "eso"))
    lines += ["", f"At {cpr} counts/rev the angle quantum is q = {q:.2e} rad. An observer with time constant "
              f"eps = {eps:g} s differentiates it into velocity noise of up to about q / eps = {q / eps:.2g} rad/s. "
              f"The RMS error over the last {ERROR_TAIL_S:g} s, after the start-up transient, measures that floor: "
              f"{_f(floors[0], 3)} rad/s (hoicd) and {_f(floors[1], 3)} rad/s (eso) without disturbance, against "
              f"{_f(floors1[0], 3)} and {_f(floors1[1], 3)} rad/s under condition 1, which has no quantisation. "
              + ("The whole-run RMS error is still dominated by the start-up transient (its last "
                 f"{ERROR_TAIL_S:g} s RMS is less than half of it in every observer run). " if transient else
                 f"In some observer run the last {ERROR_TAIL_S:g} s RMS is half the whole-run RMS error or more: "
                 "the noise floor, not the start-up transient, sets it. ")
              + "At 1 kHz the firmware also runs the observers in discrete time, the force is held for a period "
              f"plus the bus delay, and the motor driver limits it to {u_max:g} N, while the observer runs ask for "
              f"up to {asks:.0f} N at start-up under condition 1.", ""]
    changed = [c for c in results["claims"] if c["verdicts"]["paper"] != c["verdicts"]["realistic_rig"]]
    if changed:
        lines.append("Claims whose verdict changes from condition 1 to condition 3: " + "; ".join(
            f"`{c['id']}` ({c['verdicts']['paper']} -> {c['verdicts']['realistic_rig']})" for c in changed) + ".")
    else:
        lines.append("No claim changes its verdict between condition 1 and condition 3.")
    return lines
