"""The report's explanations: why our numbers differ from the paper's, and what the realistic rig changes.

The prose is fixed but every number in it comes from the runs (``metrics``, the extra reference runs and the
design), so the text follows the results when an input changes.
"""
from __future__ import annotations

import math
from typing import Any, Mapping

from hil.paper_tables import PAPER_TABLE2, TABLE2_COLUMNS, rel_diff

PUBLISHED_K = (-7.0711, -8.6224, -62.6499, -19.2600)


def _f(v: Any, d: int = 4) -> str:
    return "n/a" if v is None else f"{float(v):.{d}g}"


def _settling_alternatives(paper_metrics: Mapping[str, Any]) -> list[str]:
    lines = ["| controller | x: 2% (ours) | x: 5% | x: paper | phi: 2% (ours) | phi: 5% | phi: paper |",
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
                "under either band: those cannot come from this plant and this K with a band around zero; a "
                "band relative to the initial value, another horizon or an unstated actuator limit could "
                "explain them, and the paper gives no way to tell.")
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
    text = [
        "**Gravity.** Our LQR gain for g = 9.81 is K = [" + ", ".join(f"{v:.4f}" for v in k) + "], within "
        f"{k_dev:.1e} of the published K (the text's g = 9.8 does not give it). Redesigning and simulating with "
        "g = 9.8 changes the LQR settling times from "
        f"{_f(lqr['settling_time_x_s'])} s to {_f(g98 and g98['settling_time_x_s'])} s (x) and from "
        f"{_f(lqr['settling_time_phi_s'])} s to {_f(g98 and g98['settling_time_phi_s'])} s (phi): g explains "
        "none of the gaps in Table 2.",
        "",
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
        "(controller/DESIGN.md). Any feasible point is as valid as another, and the integrated and ref [11] "
        "rows of Table 2 depend on the point: our integrated controller is not the paper's. In ours the PDC "
        "term stiffens the angle loop and slows the cart mode (DESIGN.md tabulates the slowest pole and the "
        "settling times over several regions and decay rates), so the ordering of Table 2 is a property of "
        "the particular gains, not of the method.",
        "",
    ]
    text += _observer_init_text(ref, extra)
    text += [
        "",
        "**Minimum errors.** The minimum of |error| over a run is the value at the sample nearest to a zero "
        "crossing of the error: it depends on the sample grid, not on the observer (the paper's 1.8e-9 and "
        "4.1e-7 are as arbitrary as ours), so these rows are reported but excluded from every comparison.",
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
    drop = [rel_diff((extra.get(f"measured_init_{o}") or {}).get("max_error"), ref["observers"][o].get("max_error"))
            for o in ("hoicd", "eso")]
    if all(d is not None and d < -0.5 for d in drop):
        lines += ["", "Starting at the measurement removes more than half of each peak error: the peaks of "
                  "Table 3 are the observers' start-up transient from the zero initial state."]
    else:
        lines += ["", "Starting at the measurement does not remove most of the peak errors: they are not only "
                  "a start-up transient."]
    return lines


def realistic_changes(results: Mapping[str, Any]) -> list[str]:
    """Sentences with numbers: condition 3 against condition 1 for the tables and the claims."""
    m1, m3 = results["metrics"]["paper"], results["metrics"]["realistic_rig"]
    lines = []
    for law in TABLE2_COLUMNS.values():
        a, b = m1["controllers"][law], m3["controllers"][law]
        lines.append(f"- {law}: settling x {_f(a['settling_time_x_s'])} -> {_f(b['settling_time_x_s'])} s, "
                     f"phi {_f(a['settling_time_phi_s'])} -> {_f(b['settling_time_phi_s'])} s, cart overshoot "
                     f"{_f(a['overshoot_x_m'])} -> {_f(b['overshoot_x_m'])} m, peak |u| {_f(a['peak_abs_u_n'], 3)} -> "
                     f"{_f(b['peak_abs_u_n'], 3)} N, stabilised: {b['stabilized']} "
                     f"(final |phi| {_f(b['final_abs_phi_rad'], 3)} rad).")
    for exp in ("observers", "observers_disturbed"):
        for obs in ("hoicd", "eso"):
            a, b = m1[exp][obs], m3[exp][obs]
            change = rel_diff(b.get("rms_error"), a.get("rms_error"))
            lines.append(f"- {obs} ({exp}): RMS error {_f(a.get('rms_error'))} -> {_f(b.get('rms_error'))} "
                         f"({'n/a' if change is None else f'{100 * change:+.0f}%'}), max error "
                         f"{_f(a.get('max_error'))} -> {_f(b.get('max_error'))}, peak |u| "
                         f"{_f(a['peak_abs_u_n'], 3)} -> {_f(b['peak_abs_u_n'], 3)} N, RMS error over the last 2 s "
                         f"{_f(a.get('tail_rms_error'), 3)} -> {_f(b.get('tail_rms_error'), 3)}, response "
                         f"{_f(a.get('response_s'))} -> {_f(b.get('response_s'))} s.")
    from hil.scenario import load_scenario

    sc = load_scenario(None)
    cpr, u_max = sc["sensor.encoder_cpr"], sc["actuator.u_max"]
    q = 2 * math.pi / cpr
    asks = max(float(m1[e][o]["peak_abs_u_n"]) for e in ("observers", "observers_disturbed") for o in ("hoicd", "eso"))
    lines += ["", f"At {cpr} counts/rev the angle quantum is {q:.2e} rad; an observer differentiates it, so its "
              "estimate carries quantisation noise of the order of q / (observer time constant): the RMS error "
              "over the last 2 s (after the transient) is that floor, which the continuous-time model does not "
              "have; the start-up transient still dominates the whole-run RMS error. At 1 kHz the firmware also "
              "runs the observers in discrete time, the control is held for a period plus the bus delay, and the "
              f"motor driver limits the force to {u_max:g} N, while the observer runs ask for up to {asks:.0f} N at "
              "start-up under condition 1.", ""]
    changed = [c for c in results["claims"] if c["verdicts"]["paper"] != c["verdicts"]["realistic_rig"]]
    if changed:
        lines.append("Claims whose verdict changes from condition 1 to condition 3: " + "; ".join(
            f"`{c['id']}` ({c['verdicts']['paper']} -> {c['verdicts']['realistic_rig']})" for c in changed) + ".")
    else:
        lines.append("No claim changes its verdict between condition 1 and condition 3.")
    return lines
