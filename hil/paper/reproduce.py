"""Reproduce the paper end to end: every experiment under three conditions, then tables, claims, report.

``reproduce(out_dir)`` runs the cases of :data:`hil.paper.runs.EXPERIMENTS` under each of
:data:`hil.paper.runs.CONDITIONS`, the stability sweeps on the realistic rig and a few reference runs that
explain the differences from the published numbers, on the Dask workers of ``hil.batch.engine.Engine``; then it writes ``report.md``,
``paper.json``, the figures and one rerun recording per experiment.
"""
from __future__ import annotations

import inspect
import json
import math
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
from tqdm import tqdm

from controller.design import DesignConfig, cached_design
from hil.batch.engine import Engine, task
from hil.paper import explain as paper_explain
from hil.paper import gaps as paper_gaps
from hil.paper import runs
from hil.paper.claims import evaluate
from hil.paper.disturbance import disturbance_effect, seed_spread
from hil.paper.explain import extra_tasks
from hil.paper.figures import paper_figures
from hil.paper.record import write_recording
from hil.paper.report import paper_json, render_report
from hil.paper.tables import (
    RESPONSE_BAND,
    RESPONSE_DWELL_S,
    TABLE2_COLUMNS,
    case_metrics,
    table2,
    table3,
)
from hil.rig.scenario import load_scenario
from plant_fmu.build import build_fmu
from plant_fmu.reference import PlantParams

LAWS = tuple(TABLE2_COLUMNS.values())
# Swept on the realistic rig: the Table 2 controllers (backward differences) and the integrated one with each
# observer, since a differentiating estimator is what a coarse encoder hurts most.
SWEPT = tuple((law, "none") for law in LAWS) + (("integrated", "hoicd"), ("integrated", "eso"))
FULL = {"duration_s": 10.0,
        "bus.latency_s": tuple([50e-6] + [round(k * 1e-3, 6) for k in range(1, 201)]),
        "sensor.encoder_cpr": tuple(2 ** k for k in range(12, 1, -1))}
QUICK = {"duration_s": 7.0,
         "bus.latency_s": tuple([50e-6] + [round(k * 20e-3, 6) for k in range(1, 6)]),
         "sensor.encoder_cpr": (4096, 256, 16, 4)}
# Conditions 1 and 2 must agree this closely, each ideal-rig run against the tabulated condition 1 run. The
# trajectories within 1% of the run's largest |phi| and |x| (measured: up to about 0.6%, in the differentiator's
# run, whose 280 N start-up is the fastest transient; it halves at 20 kHz, FINE_PERIOD_S, so it is the rig's
# first-order sampling error, about one 0.1 ms tick of delay, not a rig error); every figure of Tables 2 and 3
# within 2% (measured: up to about 1%; a settling time, a threshold crossing, is the most sensitive).
AGREEMENT_TOL = {"phi_rel": 0.01, "x_rel": 0.01, "cell_rel": 0.02}
FINE_PERIOD_S = 5e-5  # the convergence check: the disturbance-free observer runs again at 20 kHz


def _sweep_name(law: str, observer: str) -> str:
    return law if observer == "none" else f"{law}+{observer}"


def _paper_g98(case: runs.Case, duration_s: float) -> tuple[str, dict]:
    """The text's g = 9.8 (plant and design) for the LQR case of Table 2, under condition 1, and its LQR gain."""
    params = PlantParams(g=9.8)
    m = case_metrics(runs.run_case("paper", case, duration_s, params=params))
    m["lqr_K"] = [float(v) for v in cached_design(DesignConfig(params=params))["lqr"]["K"]]
    return "g_9_8", m


def _paper_measured_init(case: runs.Case, duration_s: float) -> tuple[str, dict]:
    """An observer started at the first measurement instead of zero, under condition 1."""
    return f"measured_init_{case.name}", case_metrics(
        runs.run_case("paper", case, duration_s, observer_init="measured"))


def _realistic_unlimited(case: runs.Case, duration_s: float) -> tuple[str, dict]:
    """An observer case on the realistic rig with the ideal rig's observer force range instead of its limit."""
    return f"unlimited_{case.name}", case_metrics(
        runs.run_case("realistic_rig", case, duration_s, **runs.IDEAL_OBSERVER_FORCE))


def _tasks(settings: dict[str, Any]) -> list[tuple[str, Callable, tuple]]:
    """(kind, function, args) of every run, heaviest first so that two workers finish together."""
    d = settings["duration_s"]
    tasks: list[tuple[str, Callable, tuple]] = []
    disturbed = runs.EXPERIMENTS["observers_disturbed"]  # the reference's slowest runs (about 5 s each)
    tasks += [("case", runs.run_and_measure, ("paper", case, d)) for case in disturbed]
    for cond in ("ideal_rig", "paper", "realistic_rig"):
        for exp, cases in runs.EXPERIMENTS.items():
            if not (cond == "paper" and exp == "observers_disturbed"):
                tasks += [("case", runs.run_and_measure, (cond, case, d)) for case in cases]
    tasks += [("case", runs.run_and_measure, (runs.LIKE_FIRMWARE, case, d)) for case in runs.EXPERIMENTS["observers"]]
    tasks += [("seed", runs.measure_seed, ("realistic_rig", case, d, seed))
              for case in runs.EXPERIMENTS["observers_disturbed"] for seed in runs.SPREAD_SEEDS]
    for law, observer in SWEPT:
        for key in ("bus.latency_s", "sensor.encoder_cpr"):
            tasks.append(("sweep", runs.stability_limit_steps, (law, key, settings[key], d, observer)))
    lqr = runs.EXPERIMENTS["controllers"][0]
    tasks.append(("extra", _paper_g98, (lqr, d)))
    tasks += [("extra", _paper_measured_init, (case, d)) for case in runs.EXPERIMENTS["observers"]]
    tasks += [("extra", _realistic_unlimited, (case, d)) for case in runs.EXPERIMENTS["observers"]]
    tasks += [("fine", _ideal_fine, (case, d)) for case in runs.EXPERIMENTS["observers"]]
    return extra_tasks(d) + tasks


def _execute(tasks: list[tuple[str, Callable, tuple]], workers: int, progress: bool) -> list[tuple[str, Any]]:
    """Every task on the sweep engine's workers; a generator function (a bisection) is a job of several runs."""
    jobs = [fn(*args) if inspect.isgeneratorfunction(fn) else task(fn, *args) for _, fn, args in tasks]
    bar = tqdm(total=len(tasks), desc="paper", unit="run", disable=not progress, dynamic_ncols=True)
    out: list[tuple[str, Any]] = []
    try:
        with Engine(workers=workers) as engine:
            for i, result in engine.drive(jobs):
                out.append((tasks[i][0], result))
                bar.update()
        return out
    finally:
        bar.close()


def _max_abs_diff(ref: dict, rig: dict, key: str, t_range: tuple[float, float] = (-math.inf, math.inf)) -> float:
    keep = (ref["t"] >= t_range[0]) & (ref["t"] <= t_range[1])
    return float(np.max(np.abs(np.interp(ref["t"][keep], rig["t"], rig[key]) - ref[key][keep])))


TRANSIENT_S = 2.0  # the convergence check splits the run: the start-up transient, and the rest


def _figure_gaps(m_ref: dict, m: dict) -> dict[str, float]:
    """Relative difference of every compared figure of merit (``_COMPARED``) defined in both runs."""
    rel = {}
    for key in _COMPARED:
        a, b = m_ref.get(key), m.get(key)
        if isinstance(a, float) and isinstance(b, float) and a != 0:
            rel[key] = abs(b - a) / abs(a)
    return rel


def _ideal_fine(case: runs.Case, duration_s: float) -> tuple[str, dict]:
    """An ideal-rig run with sensor and firmware at ``FINE_PERIOD_S``: its trace, for the convergence check."""
    fine = {"sensor.period_s": FINE_PERIOD_S, "controller.period_s": FINE_PERIOD_S}
    return f"{case.experiment}/{case.name}", runs.run_case("ideal_rig", case, duration_s, **fine)


def _agreement(metrics: dict, traces: dict, duration_s: float, fine: dict) -> dict[str, Any]:
    """Condition 2 against condition 1, run by run: trajectories on the reference grid, the figures of merit,
    and whether the ideal rig's force limit is out of reach of the force condition 1 asks for; ``fine`` holds
    the traces of some runs at ``FINE_PERIOD_S``, whose differences show how the rig's converge with the tick."""
    agr: dict[str, Any] = {"runs": {}, "tolerances": AGREEMENT_TOL, "fine_period_s": FINE_PERIOD_S,
                           "transient_s": TRANSIENT_S, "lqr_k_x": float(cached_design()["lqr"]["K"][0])}
    cases_by_name = {(c.experiment, c.name): c for cs in runs.EXPERIMENTS.values() for c in cs}
    for exp, cases in traces["paper"].items():
        for case, ref in cases.items():
            rig, m_rig, m_ref = traces["ideal_rig"][exp][case], metrics["ideal_rig"][exp][case], metrics["paper"][exp][case]
            rel = _figure_gaps(m_ref, m_rig)
            worst = max(rel, key=rel.get) if rel else None
            run = {"max_abs_phi_rad": _max_abs_diff(ref, rig, "phi"), "max_abs_x_m": _max_abs_diff(ref, rig, "x"),
                   "tol_phi_rad": AGREEMENT_TOL["phi_rel"] * float(np.max(np.abs(ref["phi"]))),
                   "tol_x_m": AGREEMENT_TOL["x_rel"] * float(np.max(np.abs(ref["x"]))),
                   "max_rel_cell": rel.get(worst) if worst else None, "worst_cell": worst,
                   "peak_abs_u_n_reference": m_ref["peak_abs_u_n"], "peak_abs_u_n_rig": m_rig["peak_abs_u_n"],
                   "u_max_rig_n": runs.scenario_overrides("ideal_rig", cases_by_name[exp, case],
                                                           duration_s)["actuator.u_max"]}
            if f"{exp}/{case}" in fine:
                run["convergence"] = {
                    label: {part: {k: _max_abs_diff(ref, tr, k, span) for k in ("phi", "x")}
                            for part, span in (("transient", (0.0, TRANSIENT_S)), ("rest", (TRANSIENT_S, math.inf)))}
                    for label, tr in (("coarse", rig), ("fine", fine[f"{exp}/{case}"]))}
                run["force_lsb_n"] = runs.scenario_overrides("ideal_rig", cases_by_name[exp, case],
                                                             duration_s)["actuator.force_lsb_n"]
            run["within"] = bool(run["max_abs_phi_rad"] <= run["tol_phi_rad"]
                                 and run["max_abs_x_m"] <= run["tol_x_m"]
                                 and (worst is None or rel[worst] <= AGREEMENT_TOL["cell_rel"])
                                 and run["peak_abs_u_n_reference"] < run["u_max_rig_n"])
            agr["runs"][f"{exp}/{case}"] = run
    agr["agree"] = all(r["within"] for r in agr["runs"].values())
    return agr


def _x_dot_cost(metrics: dict, traces: dict, like: dict) -> dict[str, Any]:
    """Condition 1 with x_dot from a differentiator on x (as the realistic firmware) against the exact x_dot."""
    out: dict[str, Any] = {}
    for exp, cases in like["traces"].items():
        for case, est in cases.items():
            exact, m_exact, m_est = traces["paper"][exp][case], metrics["paper"][exp][case], like["metrics"][exp][case]
            out[f"{exp}/{case}"] = {"max_abs_phi_rad": _max_abs_diff(exact, est, "phi"),
                                    "max_abs_x_m": _max_abs_diff(exact, est, "x"),
                                    "figures": {k: {"exact": m_exact.get(k), "hoicd_x_dot": m_est.get(k)}
                                                for k in _COMPARED},
                                    "relative": _figure_gaps(m_exact, m_est)}
    return out


# The figures of Tables 2 and 3 (and the 5% settling times). Not compared: the minimum error and the final
# |phi|, which depend on the sample grid and the last sample, and the peak force, which is the first tick's
# (the rig applies no force until its first controller tick).
_COMPARED = ("settling_time_x_s", "settling_time_phi_s", "settling_time_x_5pct_s", "settling_time_phi_5pct_s",
             "overshoot_x_m", "undershoot_phi_rad", "rms_error", "max_error", "response_s")


def reproduce(out_dir: Path, *, quick: bool = False, workers: int = 2, progress: bool = True) -> dict[str, Any]:
    """Run everything, write report.md, paper.json, figures and recordings into ``out_dir``; return the results.

    Parameters
    ----------
    out_dir : folder to write into (created).
    quick : shorter runs and coarser sweeps (for tests): same structure, rougher numbers.
    workers : worker processes of the Dask local cluster (``hil.batch.engine.Engine``).
    progress : show a progress bar on stderr.
    """
    wall0 = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    settings: dict[str, Any] = dict(QUICK if quick else FULL)
    build_fmu()  # build and cache once here, so that the workers do not race to do it
    cached_design()

    metrics: dict[str, Any] = {c: {e: {} for e in runs.EXPERIMENTS} for c in runs.CONDITIONS}
    traces: dict[str, Any] = {c: {e: {} for e in runs.EXPERIMENTS} for c in runs.CONDITIONS}
    sweeps: dict[str, dict[str, Any]] = {_sweep_name(law, obs): {} for law, obs in SWEPT}
    extra_metrics: dict[str, Any] = {}
    fine: dict[str, Any] = {}
    by_seed: dict[str, dict[int, Any]] = {c.name: {} for c in runs.EXPERIMENTS["observers_disturbed"]}
    like: dict[str, Any] = {"metrics": {e: {} for e in runs.EXPERIMENTS}, "traces": {e: {} for e in runs.EXPERIMENTS}}
    for kind, res in _execute(_tasks(settings), workers, progress):
        if kind == "case":
            cond, case, m, tr = res
            m_to, tr_to = (like["metrics"], like["traces"]) if cond == runs.LIKE_FIRMWARE else (metrics[cond], traces[cond])
            m_to[case.experiment][case.name] = m
            tr_to[case.experiment][case.name] = tr
        elif kind == "fine":
            fine[res[0]] = res[1]
        elif kind == "seed":
            by_seed[res[0]][res[1]] = res[2]
        elif kind == "sweep":
            sweeps[_sweep_name(res["law"], res["observer"])][res["key"]] = res
        else:
            extra_metrics[res[0]] = res[1]

    for obs, m in metrics["realistic_rig"]["observers_disturbed"].items():
        by_seed[obs][runs.SEED] = m
    tables = {"table2": {c: table2(metrics[c]["controllers"]) for c in runs.CONDITIONS},
              "table3": {c: table3(metrics[c]) for c in runs.CONDITIONS}}
    results: dict[str, Any] = {
        "metrics": metrics, "tables": tables, "claims": evaluate(metrics), "sweeps": sweeps,
        "agreement": _agreement(metrics, traces, settings["duration_s"], fine),
        "x_dot_cost": _x_dot_cost(metrics, traces, like),
    }
    results["seeds"] = seed_spread(by_seed)
    results.update(paper_explain.seed_results(metrics, extra_metrics, by_seed))
    results["disturbance"] = disturbance_effect(metrics, runs.NOISE_POWER, runs.NOISE_SAMPLE_S)
    results["extras"] = paper_explain.explain(metrics, extra_metrics, cached_design())
    results["realistic_text"] = paper_explain.realistic_changes(results)
    windows = paper_gaps.rms_windows(traces["paper"]["observers"])
    u_max = load_scenario(None)["actuator.u_max"]
    results["gaps"] = {"rms_windows": windows, "rms_text": paper_gaps.rms_window_lines(
        windows, metrics["paper"]["observers"], extra_metrics.get("eso_printed_sign")), "text": [
        *paper_gaps.observer_pair_lines(metrics["paper"], extra_metrics, metrics["realistic_rig"], u_max,
                                        runs.IDEAL_OBSERVER_FORCE["actuator.u_max"]), "",
        paper_gaps.similar_margin_text(metrics, results["seeds_by_condition"]), "",
        paper_gaps.response_noise_text(traces["realistic_rig"]["observers"], results["seeds"])]}
    results["extras"]["unlimited_force_realistic"] = {o: extra_metrics.get(f"unlimited_{o}") for o in ("hoicd", "eso")}
    results.update(paper_explain.report_extras(results, traces, extra_metrics, cached_design(), settings["duration_s"]))
    for exp in runs.EXPERIMENTS:
        write_recording(out_dir / f"{exp}.rrd", exp, {c: traces[c][exp] for c in runs.CONDITIONS})
    paper_figures(traces, out_dir, settings["duration_s"])
    settings.update(quick=quick, workers=workers, phi0=runs.PHI0, seed=runs.SEED, noise_power=runs.NOISE_POWER,
                    noise_sample_s=runs.NOISE_SAMPLE_S, reference_dt=runs.REFERENCE_DT,
                    ideal_overrides=runs.RIG_OVERRIDES["ideal_rig"],
                    ideal_observer_force=runs.IDEAL_OBSERVER_FORCE, response_band=RESPONSE_BAND,
                    response_dwell_s=RESPONSE_DWELL_S, wall_time_s=time.perf_counter() - wall0)
    results["settings"] = settings
    (out_dir / "paper.json").write_text(json.dumps(paper_json(results), indent=1, allow_nan=False))
    (out_dir / "report.md").write_text(render_report(results))
    return results
