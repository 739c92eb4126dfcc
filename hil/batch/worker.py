"""What runs in a Dask worker process: :class:`PrepareWorker` (the FMU built and loaded, the gains designed, once
per worker) and :func:`execute_run`, the task of one sweep run, which returns its results row."""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
from distributed import WorkerPlugin

from controller.design import DesignConfig, cached_design
from hil.batch.spec import FIXED
from hil.rig.master import run_scenario
from hil.rig.scenario import Scenario, load_scenario
from plant_fmu.build import build_fmu
from plant_fmu.reference import PlantParams
from plant_fmu.wrapper import FmuPlant


# ---- workers --------------------------------------------------------------------------------------------------

class PrepareWorker(WorkerPlugin):
    """Once per worker process: build (or find in the cache) the FMU and load one instance of it, which every
    run on the worker resets and reuses, and design the gains of the given plants.

    On a remote cluster the FMU is built on each machine from its own installed sources (cached by their hash),
    so the machines need the same project version, not a shared file system.
    """

    name = "cartpole-hil-prepare"

    def __init__(self, plants: Sequence[Mapping[str, float]] = ({},)) -> None:
        self.plants = [dict(p) for p in plants]

    def setup(self, worker: Any) -> None:
        _WORKER["fmu_path"] = build_fmu()
        for plant in self.plants:
            cached_design(DesignConfig(params=PlantParams(**plant)))
        # a 2 ms run: loads the FMU instance the runs reuse and imports what a run needs, before the first one
        warm = load_scenario(None, {"run.duration_s": 2e-3, **FIXED})
        run_scenario(warm, None, record=False, plant=_worker_plant())

    def teardown(self, worker: Any) -> None:
        plant = _WORKER.pop("plant", None)
        if plant is not None:
            plant.close()


_WORKER: dict[str, Any] = {}  # what PrepareWorker left in this worker process


def execute_run(payload: Mapping[str, Any]) -> dict[str, Any]:
    """Worker task: one lockstep run; returns its row (metrics flattened; an error becomes the ``error`` text)."""
    t0 = time.perf_counter()
    row: dict[str, Any] = {**_identity(payload), "error": None}
    out = Path(payload["out"]) if payload.get("out") else None
    try:
        sc = Scenario(payload["scenario"], payload["source"])
        result = run_scenario(sc, out, record=out is not None, plant=_worker_plant())
        row.update(flatten_metrics(result.metrics))
    except Exception as exc:  # a failing run is a row with its error, never a failed sweep
        row["error"] = f"{type(exc).__name__}: {exc}"
        row["wall_time_s"] = time.perf_counter() - t0
        plant = _WORKER.pop("plant", None)  # the FMU may be in its error state: the next run loads a fresh one
        if plant is not None:
            plant.close()
    row["task_time_s"] = time.perf_counter() - t0
    return row


def _identity(payload: Mapping[str, Any]) -> dict[str, Any]:
    """The columns of a row that say which run it is."""
    return {"run": payload["run"], "hash": payload["hash"], **payload["values"], "seed": payload["seed"]}


def _worker_plant() -> Any:
    """This worker's FMU instance, loaded on first use and reset by each run (fmi2Reset)."""
    if "plant" not in _WORKER:
        _WORKER["plant"] = FmuPlant(_WORKER.get("fmu_path") or build_fmu())
    return _WORKER["plant"]


def flatten_metrics(metrics: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """metrics.json's scalars by dotted name (``firmware.crc_errors``); lists are left out."""
    flat: dict[str, Any] = {}
    for key, value in metrics.items():
        if isinstance(value, Mapping):
            flat.update(flatten_metrics(value, f"{prefix}{key}."))
        elif value is None or isinstance(value, (bool, int, float, str, np.generic)):
            flat[f"{prefix}{key}"] = value.item() if isinstance(value, np.generic) else value
    return flat
