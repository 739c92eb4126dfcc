"""report.md and paper.json from the results of :func:`hil.paper.reproduce`.

Every number and verdict in the report comes from ``results``; the prose only explains how to read them.
"""
from __future__ import annotations

from typing import Any, Mapping

from controller.metrics import SETTLED_PHI_RAD, STABLE_PHI_RAD, STABLE_WINDOW_S
from hil.paper.causes import CELLS, causes_lines
from hil.paper.claims import CONFIRMED, NO_DIFFERENCE, NOT_CONFIRMED, SIGNIFICANCE
from hil.paper.deviations import deviation_lines
from hil.paper.disturbance import ERROR_FIGURES, seed_lines, seed_verdict_lines
from hil.paper.runs import CONDITIONS, to_jsonable
from hil.paper.sensitivity import STEP, flagged, sensitivity_lines
from hil.paper.tables import (
    PAPER_TABLE2,
    PAPER_TABLE3,
    SETTLING_BAND,
    STABLE_X_M,
    TABLE2_COLUMNS,
    TABLE2_GROUPS,
    TABLE2_ROWS,
    TABLE3_COLUMNS,
    TABLE3_ROWS,
)
from hil.rig.scenario import load_scenario

# Column names: the published value, then each condition by what it is (paper.json keeps the keys of CONDITIONS).
COND_TITLES = {"paper": "1 continuous-time model", "ideal_rig": "2 ideal rig", "realistic_rig": "3 realistic rig"}
PUBLISHED = "published"
FLAG = "†"  # a settling time that one excursion crossing the band decides (section "settling")


def paper_json(results: Mapping[str, Any]) -> dict[str, Any]:
    """The paper.json document: tables 2 and 3 under the paper's row and column names, per condition."""
    return to_jsonable({
        "table2": {"rows": list(TABLE2_ROWS), "groups": list(TABLE2_GROUPS), "columns": list(TABLE2_COLUMNS),
                   "paper": PAPER_TABLE2, "conditions": results["tables"]["table2"]},
        "table3": {"rows": list(TABLE3_ROWS), "columns": list(TABLE3_COLUMNS), "paper": PAPER_TABLE3,
                   "conditions": results["tables"]["table3"]},
        "claims": results["claims"],
        "agreement_paper_vs_ideal_rig": results["agreement"],
        "x_dot_cost_paper": results["x_dot_cost"],
        "stability_limits": results["sweeps"],
        "seed_spread": results["seeds_by_condition"],
        "seed_verdicts": results["seed_verdicts"],
        "band_sensitivity": results["band_sensitivity"],
        "band_verdicts": results["band_verdicts"],
        "lqr_causes": results["lqr_causes"],
        "deviations": results["deviations"],
        "disturbance_effect": {k: v for k, v in results["disturbance"].items() if k != "text"},
        "rms_windows": results["gaps"]["rms_windows"],
        "explanations": results["extras"],
        "metrics": results["metrics"],
        "settings": results["settings"],
    })


def _num(v: Any, digits: int = 4) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, bool):
        return str(v)
    v = float(v)
    if v != 0 and (abs(v) < 1e-3 or abs(v) >= 1e5):
        return f"{v:.3e}"
    return f"{v:.{digits}g}"


def _pct(v: Any) -> str:
    return "n/a" if v is None else f"{100 * float(v):+.1f}%"


def _cells_table(header: str, cells: list[tuple[str, dict[str, dict]]],
                 flagged: Any = None) -> list[str]:
    """Rows of (label, {condition: cell}) as a markdown table: the published value, then ours and the difference
    per condition; ``flagged(label, condition)`` marks a value with FLAG."""
    cols = " | ".join(f"{COND_TITLES[c]} | diff" for c in CONDITIONS)
    lines = [f"| {header} | {PUBLISHED} | {cols} |", "|---" * (2 + 2 * len(CONDITIONS)) + "|"]
    for label, by_cond in cells:
        paper = next(iter(by_cond.values()))["paper"]
        parts = " | ".join(f"{_num(by_cond[c]['ours'])}{FLAG if flagged and flagged(label, c) else ''} | "
                           f"{_pct(by_cond[c]['rel_diff'])}" for c in CONDITIONS)
        lines.append(f"| {label} | {_num(paper)} | {parts} |")
    return lines


def _table2_lines(t2: Mapping[str, Any], sens: Mapping[str, Any] | None = None) -> list[str]:
    keys = {}
    for row in TABLE2_ROWS:
        for group, sig in TABLE2_GROUPS.items():
            for col, law in TABLE2_COLUMNS.items():
                keys[f"{row}, {group}, {col}"] = (f"controllers/{law}", sig) if row == TABLE2_ROWS[0] else None
    cells = [(label, {c: t2[c][row][group][col] for c in CONDITIONS}) for label, (row, group, col) in
             ((f"{r}, {g}, {c}", (r, g, c)) for r in TABLE2_ROWS for g in TABLE2_GROUPS for c in TABLE2_COLUMNS)]

    def is_flagged(label: str, cond: str) -> bool:
        return bool(sens) and keys[label] is not None and flagged(sens, cond, *keys[label])

    return _cells_table("Table 2 cell", cells, is_flagged)


def _table3_lines(t3: Mapping[str, Any]) -> list[str]:
    cells = [(f"{row}, {col}", {c: t3[c][row][col] for c in CONDITIONS}) for row in TABLE3_ROWS
             for col in TABLE3_COLUMNS]
    return _cells_table("Table 3 cell", cells)


def _threshold_text(results: Mapping[str, Any]) -> str:
    def seed_max(cond: str) -> float | None:
        figs = results["seeds_by_condition"][cond]["figures"]
        seed = [figs[f][o]["spread"] for f in ERROR_FIGURES for o in ("hoicd", "eso")]
        return None if None in seed else max(seed)

    rig = [r["max_rel_cell"] for r in results["agreement"]["runs"].values() if r["max_rel_cell"] is not None]
    return (f"A claimed ordering (a < b) is measured only when the two figures differ by at least "
            f"{SIGNIFICANCE:.0%} of the larger; below that the verdict is **{NO_DIFFERENCE}**, and a claim "
            "made of several comparisons takes the weakest part's verdict (not confirmed, then undecided, then no "
            f"measurable difference, then confirmed). Why {SIGNIFICANCE:.0%}: the seed of the disturbance moves the "
            f"RMS and maximum errors by up to {_pct_plain(seed_max('paper'))} under condition 1 and "
            f"{_pct_plain(seed_max('realistic_rig'))} under condition 3 (section [Seeds](#seeds)), and the ideal rig "
            f"moves the figures of merit from condition 1 by up to {_pct_plain(max(rig) if rig else None)} (the "
            "agreement check above): a smaller difference between two runs says nothing about the controllers or "
            "the observers.")


def _pct_plain(v: Any) -> str:
    return "n/a" if v is None else f"{100 * float(v):.2g}%"


def _claims_lines(claims: list[dict[str, Any]]) -> list[str]:
    head = " | ".join(COND_TITLES[c] for c in CONDITIONS)
    lines = [f"| claim of the paper | {head} |", "|---" * (1 + len(CONDITIONS)) + "|"]
    for cl in claims:
        lines.append(f"| {cl['claim']} | " + " | ".join(f"**{cl['verdicts'][c]}**" for c in CONDITIONS) + " |")
    lines += ["", "Evidence (the numbers each verdict compared):", ""]
    for cl in claims:
        lines.append(f"- `{cl['id']}`")
        lines += [f"  - {COND_TITLES[c]}: {cl['evidence'][c]}" for c in CONDITIONS]
    return lines


def _sweep_lines(sweeps: Mapping[str, Any]) -> list[str]:
    lines = ["| controller (+ observer) | largest bus latency that still stabilises | first failing | coarsest encoder "
             "(counts/rev) that still stabilises | first failing |", "|---|---|---|---|---|"]
    for law, s in sweeps.items():
        lat, enc = s["bus.latency_s"], s["sensor.encoder_cpr"]
        ms = (lambda v: "n/a" if v is None else f"{1e3 * v:g} ms")
        lines.append(f"| {law} | {ms(lat['limit'])} | {ms(lat['first_unstable'])} | {_num(enc['limit'])} | "
                     f"{_num(enc['first_unstable'])} |")
    return lines


def _agreement_lines(agr: Mapping[str, Any]) -> list[str]:
    lines = ["| run | max abs diff phi (rad) | max abs diff x (m) | largest relative difference of a figure | "
             "peak force asked, condition 1 / ideal rig / its limit (N) | within |", "|---" * 6 + "|"]
    for name, a in agr["runs"].items():
        rel = "n/a" if a["max_rel_cell"] is None else f"{100 * a['max_rel_cell']:.2g}% ({a['worst_cell']})"
        lines.append(f"| {name} | {a['max_abs_phi_rad']:.2e} | {a['max_abs_x_m']:.2e} | {rel} | "
                     f"{a['peak_abs_u_n_reference']:.0f} / {a['peak_abs_u_n_rig']:.0f} / {a['u_max_rig_n']:.0f} | "
                     f"{a['within']} |")
    tol = agr["tolerances"]
    runs_ = list(agr["runs"].items())
    share = {k: max(runs_, key=lambda r: r[1][f"max_abs_{k}"] / r[1][f"tol_{k}"]) for k in ("phi_rad", "x_m")}
    cells = [r["max_rel_cell"] for _, r in runs_ if r["max_rel_cell"] is not None]
    lines += ["", "Every ideal-rig run is compared with the condition 1 run of the tables: the rig estimates x_dot "
              "by the backward difference of its 10 um cart encoder at 10 kHz (`controller.cart_velocity` = "
              "difference) and phi_dot, in Table 2 runs, by that of its angle encoder.",
              "",
              f"Tolerances, the same for every run: {100 * tol['phi_rel']:g}% of the run's largest |phi| and "
              f"{100 * tol['x_rel']:g}% of its largest |x| along the trajectory, {100 * tol['cell_rel']:g}% on every "
              "figure of Tables 2 and 3 (minimum errors excluded), and condition 1's peak force below the ideal "
              "rig's force limit (so that the limit never acts). Measured, as a share of the tolerance: phi at most "
              + "; x at most ".join(f"{r[f'max_abs_{k}']:.2g} {u} of {r[f'tol_{k}']:.2g} ({r[f'max_abs_{k}'] / r[f'tol_{k}']:.2g}, "
                                   f"{name})" for k, u in (("phi_rad", "rad"), ("x_m", "m")) for name, r in [share[k]])
              + f"; figures at most {100 * max(cells):.2g}% ({max(cells) / tol['cell_rel']:.2g})."]
    conv = [(name, r) for name, r in runs_ if "convergence" in r]
    if conv:
        lines += ["", _convergence_text(agr, conv)]
    lines += ["", f"Verdict: **{'agree' if agr['agree'] else 'DISAGREE'}**."]
    return lines


def _convergence_text(agr: Mapping[str, Any], conv: list[tuple[str, Any]]) -> str:
    """The observer runs again at the fine tick: which part of the difference is the sampling, which is not."""
    ts, f_ms = agr["transient_s"], 1e3 * agr["fine_period_s"]

    def ratio(r: Mapping[str, Any], part: str, k: str) -> float:
        c = r["convergence"]
        return c["coarse"][part][k] / c["fine"][part][k] if c["fine"][part][k] > 0 else float("inf")

    parts = []
    for name, r in conv:
        c = r["convergence"]
        parts.append(f"{name}: over [0, {ts:g}] s phi {c['coarse']['transient']['phi']:.2g} -> "
                     f"{c['fine']['transient']['phi']:.2g} rad (/{ratio(r, 'transient', 'phi'):.3g}), x "
                     f"{c['coarse']['transient']['x']:.2g} -> {c['fine']['transient']['x']:.2g} m "
                     f"(/{ratio(r, 'transient', 'x'):.3g}); after {ts:g} s x {c['coarse']['rest']['x']:.2g} -> "
                     f"{c['fine']['rest']['x']:.2g} m")
    first = all(1.6 <= ratio(r, "transient", k) <= 2.5 for _, r in conv for k in ("phi", "x"))
    lsb = max(r["force_lsb_n"] for _, r in conv)
    bound = 0.5 * lsb / abs(agr["lqr_k_x"])
    stuck = [(name, r) for name, r in conv if ratio(r, "rest", "x") < 1.6]  # not halving: not the sampling
    rest = max((r["convergence"][lab]["rest"]["x"] for _, r in stuck for lab in ("coarse", "fine")), default=0.0)
    text = (f"The disturbance-free observer runs again with sensor and firmware every {f_ms:g} ms instead of 0.1 ms: "
            + "; ".join(parts) + ". ")
    text += ("Over the start-up transient, where the differences peak, halving the tick halves them: they are the "
             "first-order sampling error of the rig's discrete loop (an effective delay of about one tick; the "
             "differentiator's run, with the faster start-up, shows it most), converging to condition 1, not an "
             "error the rig adds. " if first else
             "Over the start-up transient the differences do not halve with the tick: part of them is not sampling. ")
    if not stuck:
        return text + f"After {ts:g} s the cart differences halve too."
    text += (f"After {ts:g} s the cart differences of {', '.join(n for n, _ in stuck)} do not scale with the tick; "
             f"they stay below {rest:.2g} m, within "
             f"the {bound:.2g} m that the force command's {lsb:g} N step can cause (a rounding bias of at most half a "
             f"step, against the LQR's cart gain |K_x| = {abs(agr['lqr_k_x']):.3g} N/m)." if rest <= bound else
             f"After {ts:g} s the cart differences (up to {rest:.2g} m) exceed what the {lsb:g} N force step can "
             f"explain ({bound:.2g} m).")
    return text


def _x_dot_cost_lines(cost: Mapping[str, Any]) -> list[str]:
    if not cost:
        return []
    keys = ("rms_error", "max_error", "overshoot_x_m", "undershoot_phi_rad", "settling_time_x_s", "settling_time_phi_s")
    lines = ["What estimating x_dot costs (condition 1 with the exact x_dot, as the tables, against condition 1 "
             "with x_dot from a differentiator on x started at zero, as the realistic firmware does with an observer):",
             "", "| run | max abs diff phi (rad) | max abs diff x (m) | " + " | ".join(f"{k}: exact / estimated"
                                                                          for k in keys) + " |",
             "|---" * (3 + len(keys)) + "|"]
    for name, c in cost.items():
        lines.append(f"| {name} | {c['max_abs_phi_rad']:.2g} | {c['max_abs_x_m']:.2g} | " + " | ".join(
            f"{_num(c['figures'][k]['exact'])} / {_num(c['figures'][k]['hoicd_x_dot'])}" for k in keys) + " |")
    return lines


def _observer_force(results: Mapping[str, Any]) -> float:
    m = results["metrics"]["paper"]
    return max(float(m[e][o]["peak_abs_u_n"]) for e in ("observers", "observers_disturbed") for o in ("hoicd", "eso"))


def _stabilised_text() -> str:
    return (f"over the last {STABLE_WINDOW_S:g} s |phi| <= {STABLE_PHI_RAD:g} rad, and either <= "
            f"{SETTLED_PHI_RAD:g} rad or with a smaller peak than over the {STABLE_WINDOW_S:g} s before, as in "
            f"metrics.json (`controller.metrics.is_stabilized`), and |x| <= {STABLE_X_M:g} m: the paper's "
            "controllers regulate the cart to x_d = 0, so a cart running away has not been stabilised")


def _defaults_text() -> str:
    sc = load_scenario(None)
    return (f"{sc['sensor.encoder_cpr']} counts/rev, {sc['sensor.cart_lsb_m'] * 1e3:g} mm cart encoder, "
            f"{sc['bus.bitrate'] / 1e6:g} Mbit/s, {sc['bus.latency_s'] * 1e6:g} us latency, "
            f"{sc['bus.jitter_s'] * 1e6:g} us jitter, sensor every {sc['sensor.period_s'] * 1e3:g} ms, firmware "
            f"every {sc['controller.period_s'] * 1e3:g} ms, {sc['actuator.u_max']:g} N force limit, "
            f"{sc['actuator.dac_lsb_n']:g} N DAC")


SUMMARY_CLOSE = 0.10  # the summary counts a cell as reproduced within 10% of the published value
SUMMARY_MAX_LINES = 15
K_MATCH = 5e-4  # the LQR gain reproduces the published one when every entry agrees to its printed 4 decimals


def _anchor(name: str) -> str:
    return f'<a id="{name}"></a>'


def _claim_ids(claims: list[dict[str, Any]], verdict: str, cond: str = "paper") -> list[str]:
    return [c["id"] for c in claims if c["verdicts"][cond] == verdict]


def _close_cells(results: Mapping[str, Any], cond: str = "paper") -> tuple[int, int]:
    """Compared cells of Tables 2 and 3 within SUMMARY_CLOSE of the published value, and all compared cells."""
    t2, t3 = results["tables"]["table2"][cond], results["tables"]["table3"][cond]
    rels = [t2[r][g][c]["rel_diff"] for r in TABLE2_ROWS for g in TABLE2_GROUPS for c in TABLE2_COLUMNS]
    rels += [t3[r][c]["rel_diff"] for r in TABLE3_ROWS for c in TABLE3_COLUMNS]
    rels = [v for v in rels if v is not None]
    return sum(abs(v) <= SUMMARY_CLOSE for v in rels), len(rels)


def summary_lines(results: Mapping[str, Any]) -> list[str]:
    """At most SUMMARY_MAX_LINES lines: what reproduces, what does not and why, each with a link to its section."""
    claims = results["claims"]
    ok, bad, flat = (_claim_ids(claims, v) for v in (CONFIRMED, NOT_CONFIRMED, NO_DIFFERENCE))
    close, total = _close_cells(results)
    lc = results["lqr_causes"]
    best = max(len(r["reproduced"]) for r in lc["rows"])
    w = results["gaps"]["rms_windows"]
    dist = results["disturbance"]
    sens = results["band_sensitivity"]["paper"]
    flagged = [f"{run} {sig}" for run, sigs in sens.items() for sig, v in sigs.items() if v["flagged"]]
    band_claims = results["band_verdicts"]["paper"]["changing"]
    seed_claims = results["seed_verdicts"]["paper"]["changing"]
    agr = results["agreement"]
    rig = [r["max_rel_cell"] for r in agr["runs"].values() if r["max_rel_cell"] is not None]
    changed = [c["id"] for c in claims if c["verdicts"]["paper"] != c["verdicts"]["realistic_rig"]]
    ids = lambda xs: ", ".join(f"`{x}`" for x in xs) or "none"  # noqa: E731
    kdev = results["extras"]["lqr_K_max_deviation_from_published"]
    lines = [
        f"- **Reproduces** under condition 1 (the paper's continuous-time model): {len(ok)} of {len(claims)} claims "
        f"({ids(ok)}); " + (f"the published LQR gain (within {kdev:.1e}); " if kdev < K_MATCH else "")
        + f"{close} of {total} compared cells of Tables 2 and 3 within "
        f"{100 * SUMMARY_CLOSE:g}% ([claims](#claims), [Table 2](#table-2), [Table 3](#table-3)).",
        f"- **Does not reproduce**: {ids(bad)}" + (f"; no measurable difference for {ids(flat)}" if flat else "")
        + " ([claims](#claims)).",
        f"- **LQR column**: the paper's own gain, yet no suggested cause (settling band, force limit, linear plant, "
        f"horizon) brings more than {best} of its {len(CELLS)} cells within {100 * lc['tolerance']:g}% ([causes](#lqr)).",
        "- **Integrated and ref [11] columns**: Table 1 is missing and ref [11] is our reconstruction, so both "
        "controllers are ours, not the paper's ([deviations](#deviations)).",
        f"- **Table 3's RMS rows**: each row matches some RMS window, no window both (ESO/differentiator ratio "
        f"{w['ratio_min']:.3g}-{w['ratio_max']:.3g} against {w['paper_ratio']:.3g}); the paper starts the observers "
        "at zero too, so that does not explain it ([RMS rows](#rms)).",
        f"- **Disturbance column**: the paper's noise power moves Table 3 by at most {100 * dist['largest']['paper']:.2g}% "
        "(condition 1)" + (f"; the paper's ESO RMS rise would need about {dist['power_factor']:.2g} times it"
                           if dist.get("power_factor") else "") + " ([disturbance](#disturbance)).",
        f"- **Band-decided values**: {len(flagged)} condition 1 settling times turn on one excursion crossing the band "
        f"({', '.join(flagged) or 'none'}); a {100 * STEP:g}% narrower or wider band changes {ids(band_claims)} "
        "([settling](#settling)).",
        f"- **Seeds**: under condition 1 the disturbance's seed changes the verdict of {ids(seed_claims)} ([seeds](#seeds)).",
        f"- **The rig**: conditions 1 and 2 {'agree' if agr['agree'] else 'DISAGREE'} (figures within "
        f"{100 * max(rig):.2g}%) ([agreement](#agreement)); the realistic rig changes {ids(changed)} "
        "([realistic rig](#realistic)).",
        f"- **Every deviation from the paper**, with its measured effect: {len(results['deviations'])} rows "
        "([deviations](#deviations)).",
    ]
    return lines[:SUMMARY_MAX_LINES]


def render_report(results: Mapping[str, Any]) -> str:
    """The whole report.md."""
    s, ex = results["settings"], results["extras"]
    lines = [
        "# Reproduction of \"An Integrated Controller For Stabilizing An Inverted Pendulum\"",
        "",
        *summary_lines(results),
        "",
        f"Generated by `cartpole-hil paper{' --quick' if s['quick'] else ''}` in {s['wall_time_s']:.0f} s "
        f"({s['workers']} worker processes). Runs of {s['duration_s']:g} s from phi0 = pi/9; "
        f"settling time = first time after which the signal stays within {100 * SETTLING_BAND:g}% of its largest "
        "absolute deviation from zero (docs/ARCHITECTURE.md). The paper's equations, parameters and published "
        "numbers: docs/paper.md.",
        "",
        _anchor("conditions"),
        "## Conditions",
        "",
        f"Tables name the published value **{PUBLISHED}** and each condition by what it is:",
        "",
        f"1. **{COND_TITLES['paper'].split(' ', 1)[1]}** (`paper` in paper.json): the continuous-time plant and controller "
        f"(`controller.simulate`, RK45, rtol 1e-9, sampled every {s['reference_dt'] * 1e3:g} ms). The law gets the "
        "exact x, x_dot and phi, and phi_dot either exact (Table 2) or from the observer, whose equations are "
        "integrated with the plant (Table 3). This is the paper's model: every table, figure and claim below uses "
        "it. A variant with x_dot estimated as the realistic firmware does (a differentiator on x) shows what that "
        "estimate costs.",
        f"2. **{COND_TITLES['ideal_rig'].split(' ', 1)[1]}** (`ideal_rig`): the full HIL rig (FMU, I/O board, CAN codec and channel, "
        "firmware) with " + ", ".join(f"`{k}` = {v}" for k, v in s["ideal_overrides"].items())
        + "; in runs with an observer " + ", ".join(f"`{k}` = {v}" for k, v in s["ideal_observer_force"].items())
        + f" (the observers started at zero ask for up to {_observer_force(results):.0f} N under condition 1, "
        "and the paper's model has no limit).",
        f"3. **{COND_TITLES['realistic_rig'].split(' ', 1)[1]}** (`realistic_rig`): the default scenario (" + _defaults_text() + ").",
        "",
        "In Table 2 runs the firmware has no observer: condition 1 uses the exact phi_dot and x_dot, the rigs "
        "backward differences of the measured angle and cart position (the firmware's `none`). Disturbance (Table 3, "
        f"column 2): band-limited white noise of noise power {s['noise_power']} N^2 s added to the cart force (input "
        f"d of the FMU), held for {s['noise_sample_s'] * 1e3:g} ms (Simulink convention: variance = power / sample "
        f"time, so a standard deviation of {(s['noise_power'] / s['noise_sample_s']) ** 0.5:.3g} N), seed "
        f"{s['seed']}; every condition sees the same samples (`hil.rig.disturbance.white_noise_samples`). The "
        "paper states neither where the noise enters nor its sample time: both are our choice.",
        "",
        _anchor("deviations"),
        "## Deviations from the paper",
        "",
        "Every place where the reproduction does not follow the paper's text: corrections, values the paper "
        "leaves out, conflicts inside the paper and our additions, each with its effect as measured here.",
        "",
        *deviation_lines(results["deviations"]),
        "",
        _anchor("table-2"),
        "## Table 2: controllers (Fig. 2)",
        "",
        "Condition 1 with exact states. After each condition's value, its relative difference from the "
        f"published one, (ours - published) / |published|. {FLAG}: a settling time that one excursion crossing the "
        "band decides (section [Settling times and the band](#settling)). Figures: `fig2_<condition>.png` (angle "
        "and angular velocity) and `fig2x_<condition>.png` (cart position, for the cart cells), with every run's "
        "settling band dotted and its settling time dashed.",
        "",
        *_table2_lines(results["tables"]["table2"], results["band_sensitivity"]),
        "",
        _anchor("table-3"),
        "## Table 3: observers (Fig. 3-7)",
        "",
        "RMS, maximum and minimum of |phi_dot_hat - phi_dot| (rad/s) over the run (minimum over t > 0: at t = 0 "
        "both are zero). The response time is ours: the first time after the error's peak from which the error "
        f"stays within {100 * s['response_band']:g}% of the peak |phi_dot| for {s['response_dwell_s']:g} s; the "
        f"paper gives {_num(PAPER_TABLE3['Response time (high-order) (s)']['Without disturbance'])} s and "
        f"{_num(PAPER_TABLE3['Response time (extended) (s)']['Without disturbance'])} s in its text. "
        "Condition 1 with the exact x_dot; differences as in Table 2, "
        "except for the minimum errors (n/a: a property of the sample grid, see \"Minimum errors\" below). Figs. 4 "
        "and 7 plot each observer's estimate against the true phi_dot of its own run.",
        "",
        *_table3_lines(results["tables"]["table3"]),
        "",
        _anchor("why"),
        "## Why our numbers differ from the paper's",
        "",
        *ex["text"],
        "",
        _anchor("lqr"),
        "### The LQR column under each suggested cause",
        "",
        "Condition 1's model with one thing changed at a time (`hil.paper.causes`); after each value its "
        "difference from the published one:",
        "",
        *causes_lines(results["lqr_causes"]),
        "",
        _anchor("settling"),
        "### Settling times and the band",
        "",
        *sensitivity_lines(results["band_sensitivity"], COND_TITLES),
        "",
        _band_verdict_text(results["band_verdicts"]),
        "",
        _anchor("rms"),
        "### Table 3's RMS rows",
        "",
        *results["gaps"]["rms_text"],
        "",
        _anchor("disturbance"),
        "### The disturbance column",
        "",
        *results["disturbance"]["text"],
        "",
        "### The observers",
        "",
        *results["gaps"]["text"],
        "",
        _anchor("agreement"),
        "## Condition 1 against condition 2: does the rig add error?",
        "",
        *_agreement_lines(results["agreement"]),
        "",
        *_x_dot_cost_lines(results["x_dot_cost"]),
        "",
        _anchor("claims"),
        "## The paper's claims",
        "",
        _threshold_text(results),
        "",
        *_claims_lines(results["claims"]),
        "",
        _anchor("seeds"),
        "### Seeds",
        "",
    ]
    for cond in ("paper", "realistic_rig"):
        no, name = COND_TITLES[cond].split(" ", 1)
        title = f"Condition {no} ({name})"
        lines += [*seed_lines(results["seeds_by_condition"][cond], title), "",
                  seed_verdict_lines(results["seed_verdicts"][cond], title), ""]
    lines += [
        _anchor("realistic"),
        "## What the realistic rig changes",
        "",
        *results["realistic_text"],
        "",
        "Stability limits on the realistic rig (everything else at its default; without an observer the firmware "
        "uses backward differences of the encoders, so a coarse encoder becomes a noisy velocity; stabilised: "
        + _stabilised_text() + "). Latency is added to "
        "every frame in each direction, so the loop delay grows by twice the value; bisection over a grid, "
        "assuming a single transition from stable to unstable:",
        "",
        *_sweep_lines(results["sweeps"]),
        "",
        "## Files",
        "",
        "- `paper.json`: the tables under the paper's row and column names for each condition, the claims with "
        "their verdicts, the stability limits, the deviations, the LQR causes, the band sensitivity, the seeds and "
        "every run's metrics.",
        "- `fig2_<condition>.png` ... `fig7_<condition>.png`, `fig5.png`: the paper's figures; "
        "`fig2x_<condition>.png`: the cart position of Table 2's runs.",
        "- `controllers.rrd`, `observers.rrd`, `observers_disturbed.rrd`: one rerun recording per experiment, "
        "entities `/<condition>/<case>/<signal>` (`cartpole-hil view FILE` or `rerun FILE`).",
        "",
    ]
    return "\n".join(lines)


def _band_verdict_text(bv: Mapping[str, Any]) -> str:
    """Which claims a 10% narrower or wider settling band changes, per condition."""
    parts = []
    for cond, v in bv.items():
        if v["changing"]:
            parts.append(f"{COND_TITLES[cond]}: " + "; ".join(
                f"`{cid}` (" + ", ".join(f"{k} band: {x}" for k, x in v["verdicts"][cid].items()) + ")"
                for cid in v["changing"]))
        else:
            parts.append(f"{COND_TITLES[cond]}: none")
    return (f"Claims whose verdict a band {100 * STEP:g}% narrower or wider changes (every settling time of the "
            "tables recomputed with that band): " + "; ".join(parts) + ".")
