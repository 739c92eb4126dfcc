"""Sweeps and Monte-Carlo runs on Dask: a spec of scenario keys to vary, one lockstep run per point and seed.

A spec (TOML) names a base scenario and overrides (``scenario``, ``[set]``), a full-factorial ``[grid]``, random
draws (``[sample]``: uniform, normal or log-uniform with bounds, a count and a seed) and ``seeds`` (a count or a
list of ``run.seed`` values). :func:`expand` resolves and validates every run before anything runs; each run is
keyed by a hash of its resolved scenario, which is what ``--resume`` looks for in ``results.csv``.

:class:`Engine` is the one way the project runs many independent jobs: a Dask ``LocalCluster`` of processes with
one thread each (or an existing cluster by its scheduler address), with :class:`PrepareWorker` building the FMU
and designing the gains once per worker. The paper reproduction runs on it too (``hil.paper.reproduce``).
"""
from __future__ import annotations

import contextlib
import hashlib
import io
import itertools
import json
import logging
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Generator, Iterable, Iterator, Mapping, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
from distributed import Client, LocalCluster, WorkerPlugin, as_completed
from scipy import stats

from hil.errors import USER_ERRORS, ConfigError
from hil.rig.scenario import SCHEMA, Scenario, load_scenario

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

SPEC_KEYS = ("scenario", "seeds", "record", "set", "grid", "sample")
DISTRIBUTIONS = {"uniform": ("low", "high"), "normal": ("mean", "std"), "log-uniform": ("low", "high")}
FIXED = {"run.mode": "lockstep", "run.progress": False}  # what a sweep run always is
PARQUET_EVERY_S = 2.0  # results.parquet is rewritten (atomically) at most this often while the sweep runs


# ---- the spec -------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Draw:
    """One sampled key: a distribution and its parameters; ``low``/``high`` bound a normal (truncated)."""

    key: str
    dist: str
    params: Mapping[str, float]


@dataclass(frozen=True)
class Spec:
    """A parsed sweep spec (see the module docstring and docs/sweeps.md)."""

    scenario: str | None = None
    seeds: tuple[int, ...] | int = 1
    record: bool = False
    set: Mapping[str, Any] = field(default_factory=dict)
    grid: Mapping[str, tuple[Any, ...]] = field(default_factory=dict)
    sample_count: int = 0
    sample_seed: int = 0
    sample: tuple[Draw, ...] = ()
    source: str = "spec"

    @property
    def swept(self) -> tuple[str, ...]:
        """The dotted keys that vary from run to run, in the spec's order (grid first)."""
        return tuple(self.grid) + tuple(d.key for d in self.sample)


def load_spec(path: str | Path) -> Spec:
    """Read and check a spec file; paths in it (``scenario``, ``controller.gains``) are relative to its folder."""
    file = Path(path)
    if not file.is_file():
        raise ConfigError(f"sweep spec '{path}' not found")
    try:
        doc = tomllib.loads(file.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"sweep spec {file}: invalid TOML: {exc}") from None
    return parse_spec(doc, base_dir=file.resolve().parent, source=str(file))


def parse_spec(doc: Mapping[str, Any], *, base_dir: Path | None = None, source: str = "spec") -> Spec:
    """A spec from its TOML document (a dict); raises ConfigError naming the key and the value."""
    where = f"sweep spec {source}"
    for key in doc:
        if key not in SPEC_KEYS:
            raise ConfigError(f"{where}: unknown key '{key}' (keys: {', '.join(SPEC_KEYS)})")
    scenario = doc.get("scenario")
    if scenario is not None:
        if not isinstance(scenario, str) or not scenario:
            raise ConfigError(f"{where}: 'scenario' must be a shipped name or a path, got {scenario!r}")
        if base_dir is not None and (base_dir / scenario).is_file():
            scenario = str(base_dir / scenario)
    record = doc.get("record", False)
    if not isinstance(record, bool):
        raise ConfigError(f"{where}: 'record' must be true or false, got {record!r}")
    seeds = _parse_seeds(doc.get("seeds", 1), where)
    sets = _flatten(_table(doc, "set", where))
    if base_dir is not None and isinstance(sets.get("controller.gains"), str) and sets["controller.gains"]:
        gains = Path(sets["controller.gains"])
        if not gains.is_absolute() and (base_dir / gains).is_file():
            sets["controller.gains"] = str(base_dir / gains)
    grid: dict[str, tuple[Any, ...]] = {}
    for key, values in _flatten(_table(doc, "grid", where)).items():
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{where}: [grid] '{key}' must be a non-empty list of values, got {values!r}")
        if len(set(map(repr, values))) != len(values):
            raise ConfigError(f"{where}: [grid] '{key}' repeats a value: {values!r}")
        grid[key] = tuple(values)
    sample = dict(_table(doc, "sample", where))
    count, sample_seed, draws = 0, 0, ()
    if sample:
        count = sample.pop("count", None)
        sample_seed = sample.pop("seed", 0)
        if not isinstance(count, int) or isinstance(count, bool) or count < 1:
            raise ConfigError(f"{where}: [sample] 'count' must be an integer >= 1, got {count!r}")
        if not isinstance(sample_seed, int) or isinstance(sample_seed, bool) or sample_seed < 0:
            raise ConfigError(f"{where}: [sample] 'seed' must be an integer >= 0, got {sample_seed!r}")
        draws = tuple(_parse_draw(k, v, where) for k, v in _flatten(sample, leaf="dist").items())
        if not draws:
            raise ConfigError(f"{where}: [sample] has a count but no key to draw")
    seen: dict[str, str] = {}
    for section, keys in (("set", sets), ("grid", grid), ("sample", [d.key for d in draws])):
        for key in keys:
            if key in seen:
                raise ConfigError(f"{where}: '{key}' is in both [{seen[key]}] and [{section}]")
            seen[key] = section
            if key == "run.seed":
                raise ConfigError(f"{where}: [{section}] 'run.seed' comes from 'seeds' (a count or a list)")
            if key in FIXED and (section != "set" or sets[key] != FIXED[key]):
                raise ConfigError(f"{where}: [{section}] '{key}' cannot vary in a sweep (every run is "
                                  f"{FIXED['run.mode']}, run.progress {FIXED['run.progress']})")
    return Spec(scenario=scenario, seeds=seeds, record=record, set=sets, grid=grid, sample_count=count,
                sample_seed=sample_seed, sample=draws, source=source)


def _table(doc: Mapping[str, Any], name: str, where: str) -> Mapping[str, Any]:
    table = doc.get(name, {})
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: '{name}' must be a [{name}] table, got {table!r}")
    return table


def _flatten(table: Mapping[str, Any], leaf: str | None = None, prefix: str = "") -> dict[str, Any]:
    """``"bus.latency_s" = ...`` and ``[grid.bus] latency_s = ...`` both give the dotted key ``bus.latency_s``."""
    flat: dict[str, Any] = {}
    for key, value in table.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, dict) and (leaf is None or leaf not in value):
            flat.update(_flatten(value, leaf, dotted + "."))
        else:
            flat[dotted] = value
    return flat


def _parse_seeds(seeds: Any, where: str) -> tuple[int, ...] | int:
    if isinstance(seeds, int) and not isinstance(seeds, bool):
        if seeds < 1:
            raise ConfigError(f"{where}: 'seeds' must be a count >= 1 or a list of seeds, got {seeds!r}")
        return seeds
    if (isinstance(seeds, list) and seeds
            and all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds)):
        if len(set(seeds)) != len(seeds):
            raise ConfigError(f"{where}: 'seeds' repeats a seed: {seeds!r}")
        return tuple(seeds)
    raise ConfigError(f"{where}: 'seeds' must be a count >= 1 or a list of seeds >= 0, got {seeds!r}")


def _parse_draw(key: str, value: Any, where: str) -> Draw:
    name = f"{where}: [sample] '{key}'"
    if not isinstance(value, dict):
        raise ConfigError(f"{name} must be a table such as {{ dist = \"uniform\", low = 0, high = 1 }}, got {value!r}")
    value = dict(value)
    dist = value.pop("dist", None)
    if dist not in DISTRIBUTIONS:
        raise ConfigError(f"{name}: 'dist' must be one of {', '.join(DISTRIBUTIONS)}, got {dist!r}")
    allowed = set(DISTRIBUTIONS[dist]) | ({"low", "high"} if dist == "normal" else set())
    for k, v in value.items():
        if k not in allowed:
            raise ConfigError(f"{name}: unknown field '{k}' for dist = \"{dist}\" (fields: {', '.join(sorted(allowed))})")
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
            raise ConfigError(f"{name}: '{k}' must be a finite number, got {v!r}")
    for k in DISTRIBUTIONS[dist]:
        if k not in value:
            raise ConfigError(f"{name}: dist = \"{dist}\" needs '{k}'")
    params = {k: float(v) for k, v in value.items()}
    low, high = params.get("low", -math.inf), params.get("high", math.inf)
    if not low < high:
        raise ConfigError(f"{name}: 'low' ({low!r}) must be below 'high' ({high!r})")
    if dist == "log-uniform" and low <= 0:
        raise ConfigError(f"{name}: log-uniform needs 'low' > 0, got {low!r}")
    if dist == "normal" and params["std"] <= 0:
        raise ConfigError(f"{name}: 'std' must be > 0, got {params['std']!r}")
    section, _, k = key.partition(".")
    kind = SCHEMA.get(section, {}).get(k)
    if kind is not None and kind.kind not in (int, float):
        raise ConfigError(f"{name}: only numeric keys can be sampled ('{key}' is {kind.kind.__name__})")
    return Draw(key, dist, params)


# ---- expansion ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Run:
    """One run of a sweep: its index, swept values, seed, resolved scenario and its hash."""

    index: int
    values: Mapping[str, Any]
    seed: int
    scenario: Scenario
    hash: str


def draw_samples(spec: Spec) -> list[dict[str, Any]]:
    """The sampled points (``spec.sample_count`` dicts), reproducible from ``spec.sample_seed``."""
    if not spec.sample:
        return [{}]
    rng = np.random.default_rng(spec.sample_seed)
    columns = {}
    for d in spec.sample:
        p = d.params
        if d.dist == "uniform":
            v = rng.uniform(p["low"], p["high"], spec.sample_count)
        elif d.dist == "log-uniform":
            v = np.exp(rng.uniform(math.log(p["low"]), math.log(p["high"]), spec.sample_count))
        else:  # a normal, truncated to [low, high]
            a = (p.get("low", -math.inf) - p["mean"]) / p["std"]
            b = (p.get("high", math.inf) - p["mean"]) / p["std"]
            v = stats.truncnorm.rvs(a, b, loc=p["mean"], scale=p["std"], size=spec.sample_count, random_state=rng)
        section, _, k = d.key.partition(".")
        integer = SCHEMA.get(section, {}).get(k) is not None and SCHEMA[section][k].kind is int
        columns[d.key] = [int(round(x)) if integer else float(x) for x in v]
    return [{k: col[i] for k, col in columns.items()} for i in range(spec.sample_count)]


def expand(spec: Spec) -> list[Run]:
    """Every run of the spec, each scenario resolved and validated (a bad key or value refuses the sweep).

    Order: grid points (the first key varies slowest), then sample draws (the same draws at every grid point),
    then seeds. ``seeds = N`` means run.seed = s0, s0 + 1, ..., s0 + N - 1 with s0 the base scenario's run.seed.
    """
    from controller.design import load_gains
    from hil.rig.wiring import codec_config

    where = f"sweep spec {spec.source}"
    try:
        base = load_scenario(spec.scenario, {**spec.set, **FIXED})
    except ConfigError as exc:
        raise ConfigError(f"{where}: [set]/scenario: {exc}") from None
    seeds = spec.seeds if isinstance(spec.seeds, tuple) else \
        tuple(base["run.seed"] + i for i in range(spec.seeds))
    samples = draw_samples(spec)
    runs: list[Run] = []
    by_hash: dict[str, int] = {}
    checked: set[tuple] = set()
    gains_digests: dict[str, str] = {}
    for point in itertools.product(*spec.grid.values()):
        grid_values = dict(zip(spec.grid, point))
        for drawn in samples:
            values = {**grid_values, **drawn}
            for seed in seeds:
                try:
                    sc = base.with_overrides({**values, "run.seed": seed})
                    scaling = tuple(sc[k] for k in ("sensor.encoder_cpr", "sensor.cart_lsb_m", "actuator.force_lsb_n",
                                                    "bus.max_counter_delta", "actuator.u_max", "plant.track_limit"))
                    if scaling not in checked:  # the frame scaling must cover the run, as the rig checks
                        codec_config(sc)
                        checked.add(scaling)
                    if sc["controller.gains"] and ("gains", sc["controller.gains"]) not in checked:
                        try:  # a gains file must be a valid one
                            load_gains(sc["controller.gains"])
                        except USER_ERRORS as exc:
                            raise ConfigError(f"scenario key 'controller.gains' ({sc['controller.gains']!r}): "
                                              f"{exc}") from None
                        checked.add(("gains", sc["controller.gains"]))
                except USER_ERRORS as exc:
                    if not values:
                        raise ConfigError(f"{where}: [set]/scenario: {exc}") from None
                    section = "grid/sample" if spec.grid and drawn else "sample" if drawn else "grid"
                    raise ConfigError(f"{where}: [{section}] {_describe(values)}: {exc}") from None
                digest = scenario_hash(sc, gains_digests)
                if digest in by_hash:
                    raise ConfigError(f"{where}: runs {by_hash[digest]} and {len(runs)} have the same scenario "
                                      f"({_describe(values)}, seed {seed})")
                by_hash[digest] = len(runs)
                runs.append(Run(len(runs), values, seed, sc, digest))
    return runs


def _describe(values: Mapping[str, Any]) -> str:
    return ", ".join(f"{k} = {v!r}" for k, v in values.items()) or "the base scenario"


def scenario_hash(sc: Scenario, gains_digests: dict[str, str] | None = None) -> str:
    """A short hash of a resolved scenario; a gains file counts by its content, not its path."""
    values = sc.as_dict()
    path = values["controller"]["gains"]
    if path:
        cache = gains_digests if gains_digests is not None else {}
        if path not in cache:
            cache[path] = hashlib.sha256(Path(path).read_bytes()).hexdigest()
        values["controller"]["gains"] = cache[path]
    text = json.dumps(values, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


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
        from controller.design import DesignConfig, cached_design
        from hil.rig.master import run_scenario
        from plant_fmu.build import build_fmu
        from plant_fmu.reference import PlantParams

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
    from hil.rig.master import run_scenario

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
    from plant_fmu.build import build_fmu
    from plant_fmu.wrapper import FmuPlant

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


class Engine:
    """A Dask client on a LocalCluster of processes (one thread each) or on an existing cluster.

    Parameters
    ----------
    scheduler : address of an existing scheduler (``tcp://host:8786``); None starts a LocalCluster.
    workers : processes of the LocalCluster (default: one per core).
    plants : plant parameter sets whose gains each worker designs once (``{}`` = the default plant).
    """

    def __init__(self, *, scheduler: str | None = None, workers: int | None = None,
                 plants: Sequence[Mapping[str, float]] = ({},)) -> None:
        if workers is not None and workers < 1:
            raise ConfigError(f"--workers must be >= 1, got {workers}")
        if scheduler is not None and workers is not None:
            raise ConfigError("--workers starts a local cluster; with --scheduler the cluster has its own workers")
        self.scheduler = scheduler
        self.workers = workers or default_workers()
        self.plants = plants
        self.cluster: LocalCluster | None = None
        self.client: Client | None = None

    def __enter__(self) -> "Engine":
        # the workers inherit this process's environment (the FMU and design cache folder among it)
        try:
            if self.scheduler is None:
                self.cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1, processes=True,
                                            # no dashboard; its HTTP server (health checks) on a free
                                            # local port, not on 8787, which a real cluster may hold
                                            dashboard_address="127.0.0.1:0", scheduler_kwargs={"dashboard": False},
                                            silence_logs=logging.ERROR)
                self.client = Client(self.cluster)
            else:
                self.client = Client(self.scheduler, timeout=10)
        except OSError as exc:
            self.close()
            raise ConfigError(f"--scheduler {self.scheduler}: cannot connect: {exc}") from None
        self.client.register_plugin(PrepareWorker(self.plants))
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()
        self.client = self.cluster = None

    @property
    def n_workers(self) -> int:
        assert self.client is not None
        return len(self.client.scheduler_info(n_workers=-1)["workers"])

    def map_unordered(self, fn: Callable, items: Iterable[Any], *, keys: Iterable[str] | None = None,
                      return_exceptions: bool = False) -> Iterator[tuple[Any, Any]]:
        """Run ``fn(item)`` for every item on the cluster; yields ``(item, result)`` as they finish.

        With ``return_exceptions`` a task that fails (such as one that killed every worker it was given:
        Dask's KilledWorker) yields its exception as the result instead of raising it.
        """
        assert self.client is not None
        items = list(items)
        keys = list(keys) if keys is not None else [None] * len(items)
        futures = {self.client.submit(fn, item, key=key, pure=False) if key else
                   self.client.submit(fn, item, pure=False): item for item, key in zip(items, keys)}
        for fut in as_completed(futures):
            item = futures.pop(fut)
            try:
                result = fut.result()
            except Exception as exc:
                if not return_exceptions:
                    raise
                result = exc
            fut.release()
            yield item, result

    def drive(self, jobs: Sequence[Generator[tuple, Any, Any]]) -> Iterator[tuple[int, Any]]:
        """Run jobs that each ask for one task at a time: a job yields ``(fn, *args)``, receives its result and
        yields the next, until it returns its value. Yields ``(job index, value)`` as jobs finish; the tasks of
        all jobs share the cluster (a bisection is such a job; a single task is a job of one step)."""
        assert self.client is not None
        pending = as_completed()
        owner = {}

        def submit(i: int, task: tuple) -> None:
            fut = self.client.submit(task[0], *task[1:], pure=False)
            owner[fut.key] = i
            pending.add(fut)

        for i, job in enumerate(jobs):
            submit(i, next(job))
        for fut in pending:
            i = owner.pop(fut.key)
            result = fut.result()
            fut.release()
            try:
                submit(i, jobs[i].send(result))
            except StopIteration as stop:
                yield i, stop.value


def task(fn: Callable, *args: Any) -> Generator[tuple, Any, Any]:
    """A job of :meth:`Engine.drive` that runs one task and returns its result."""
    return (yield (fn, *args))


def default_workers() -> int:
    """One worker per core this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover (not Linux)
        return os.cpu_count() or 1


# ---- results --------------------------------------------------------------------------------------------------

def _arrow_type(value: Any) -> pa.DataType:
    if isinstance(value, bool):
        return pa.bool_()
    if isinstance(value, int):
        return pa.int64()
    if isinstance(value, str):
        return pa.string()
    return pa.float64()  # floats, and metrics that are None when a run never settles


def results_schema(spec: Spec, runs: Sequence[Run], metric_example: Mapping[str, Any]) -> pa.Schema:
    """The columns: run, hash, each swept key by its dotted name, seed, metrics.json's scalars, error, times."""
    fields = [pa.field("run", pa.int64()), pa.field("hash", pa.string())]
    for key in spec.swept:
        section, _, k = key.partition(".")
        kind = SCHEMA[section][k].kind
        fields.append(pa.field(key, {bool: pa.bool_(), int: pa.int64(), float: pa.float64(), str: pa.string()}[kind]))
    fields.append(pa.field("seed", pa.int64()))
    taken = {f.name for f in fields} | {"error", "wall_time_s", "task_time_s"}
    fields += [pa.field(k, _arrow_type(v)) for k, v in metric_example.items() if k not in taken]
    fields += [pa.field("error", pa.string()), pa.field("wall_time_s", pa.float64()),
               pa.field("task_time_s", pa.float64())]
    return pa.schema(fields)


class Results:
    """results.csv appended (and flushed) as runs finish; results.parquet rewritten atomically from all rows."""

    def __init__(self, out: Path, schema: pa.Schema, *, resume: bool) -> None:
        self.out, self.schema = out, schema
        self.csv_path, self.parquet_path = out / "results.csv", out / "results.parquet"
        self.rows: list[dict[str, Any]] = []
        self._rewrite = False  # resumed from a results.csv with other columns (another version's metrics)
        if resume and self.csv_path.exists():
            table = read_results(self.csv_path, schema)
            self.rows = [{name: row.get(name) for name in schema.names} for row in table.to_pylist()]
            self._rewrite = table.column_names != schema.names and self.csv_path.stat().st_size > 0
        elif self.csv_path.exists():
            raise ConfigError(f"--out {out} already holds a sweep (pass --resume to run only its missing rows)")
        self._file = None
        self._last_parquet = 0.0

    @property
    def done(self) -> set[str]:
        return {r["hash"] for r in self.rows}

    def __enter__(self) -> "Results":
        if self._rewrite:  # the rows kept, in this sweep's columns (new ones empty), before any line is appended
            tmp = self.csv_path.with_suffix(".csv.tmp")
            pacsv.write_csv(self.table(), tmp)
            os.replace(tmp, self.csv_path)
        fresh = not self.csv_path.exists() or self.csv_path.stat().st_size == 0
        self._file = open(self.csv_path, "a", newline="")
        if fresh:
            self._file.write(",".join(_csv_quote(n) for n in self.schema.names) + "\n")
            self._file.flush()
        return self

    def add(self, row: Mapping[str, Any]) -> None:
        row = {name: row.get(name) for name in self.schema.names}
        self.rows.append(row)
        self._file.write(_csv_line(pa.Table.from_pylist([row], schema=self.schema)))
        self._file.flush()
        os.fsync(self._file.fileno())
        if time.monotonic() - self._last_parquet > PARQUET_EVERY_S:
            self.write_parquet()

    def table(self) -> pa.Table:
        return pa.Table.from_pylist(sorted(self.rows, key=lambda r: r["run"]), schema=self.schema)

    def write_parquet(self) -> None:
        tmp = self.parquet_path.with_suffix(".parquet.tmp")
        pq.write_table(self.table(), tmp)
        os.replace(tmp, self.parquet_path)
        self._last_parquet = time.monotonic()

    def __exit__(self, *exc: Any) -> None:
        self._file.close()
        self.write_parquet()
        if exc[0] is None:  # complete: the CSV in run order too (same spec, same table but for the times)
            tmp = self.csv_path.with_suffix(".csv.tmp")
            pacsv.write_csv(self.table(), tmp)
            os.replace(tmp, self.csv_path)


def _csv_quote(name: str) -> str:
    return f'"{name}"'


def _csv_line(table: pa.Table) -> str:
    buf = io.BytesIO()
    pacsv.write_csv(table, buf, pacsv.WriteOptions(include_header=False))
    return buf.getvalue().decode()


def read_results(path: str | Path, schema: pa.Schema | None = None) -> pa.Table:
    """results.csv back as a table (with the sweep's schema, its types are exact)."""
    convert = pacsv.ConvertOptions(column_types=dict(zip(schema.names, schema.types)) if schema else None,
                                   strings_can_be_null=True)
    return pacsv.read_csv(path, convert_options=convert)


# ---- the sweep ------------------------------------------------------------------------------------------------

@dataclass
class SweepOutcome:
    out: Path
    total: int
    ran: int
    skipped: int
    failed: int
    table: pa.Table
    interrupted: bool = False
    loop_wall_s: float = 0.0  # from the first submission to the last row written


def run_sweep(spec: Spec, out: Path, *, scheduler: str | None = None, workers: int | None = None,
              resume: bool = False, progress: bool = True, engine: Engine | None = None) -> SweepOutcome:
    """Validate every run, run the missing ones on Dask, write results, plots and summary.md into ``out``.

    ``engine``: an Engine already started (its workers are used as they are); by default one is started for
    the sweep (``scheduler``, ``workers``) and closed at the end.
    """
    from hil.batch.plots import write_report
    from hil.rig.master import run_scenario

    runs = expand(spec)  # everything that can refuse the spec, before anything runs or is written
    probe = run_scenario(runs[0].scenario.with_overrides({"run.duration_s": 2e-3}), None, record=False)
    schema = results_schema(spec, runs, flatten_metrics(probe.metrics))
    out = Path(out)
    results = Results(out, schema, resume=resume)
    known = {r.hash for r in runs}
    stale = [h for h in results.done if h not in known]
    if stale:
        raise ConfigError(f"--resume: {results.csv_path} holds {len(stale)} runs that are not in this spec "
                          f"(another spec wrote it: choose another --out)")
    todo = [r for r in runs if r.hash not in results.done]
    payloads = [_payload(r, out if spec.record else None) for r in todo]
    failed = sum(1 for r in results.rows if r["error"])
    interrupted = False
    loop_wall = 0.0
    with contextlib.ExitStack() as stack:
        if engine is None and todo:  # the cluster is up (or reached) before anything is written
            engine = stack.enter_context(Engine(scheduler=scheduler, workers=workers, plants=_plants(runs)))
        out.mkdir(parents=True, exist_ok=True)
        (out / "sweep.toml").write_text(spec_toml(spec))
        bar = _bar(len(runs), len(runs) - len(todo), failed, progress)
        try:
            with results:
                loop0 = time.perf_counter()
                if todo:
                    keys = [f"run-{p['hash']}" for p in payloads]
                    for payload, row in engine.map_unordered(execute_run, payloads, keys=keys,
                                                             return_exceptions=True):
                        if isinstance(row, Exception):  # the run took its workers down with it
                            row = {**_identity(payload), "error": f"{type(row).__name__}: {row}"}
                        results.add(row)
                        failed += bool(row["error"])
                        if bar is not None:
                            bar.set_postfix_str(f"failed {failed}", refresh=False)
                            bar.update()
                loop_wall = time.perf_counter() - loop0
        except KeyboardInterrupt:
            interrupted = True
        finally:
            if bar is not None:
                bar.close()
    table = results.table()
    if not interrupted:
        write_report(out, spec, table)
    return SweepOutcome(out, len(runs), len(todo), len(runs) - len(todo), failed, table, interrupted, loop_wall)


def _plants(runs: Sequence[Run]) -> list[dict[str, float]]:
    """The base run's plant (for its gains), or nothing to design when the run brings its own gains file."""
    from hil.rig.wiring import reference_params

    sc = runs[0].scenario
    if sc["controller.gains"]:
        return []
    p = reference_params(sc)
    return [{k: getattr(p, k) for k in ("m_p", "m_c", "l", "g", "b_cart", "b_pivot")}]


def _payload(run: Run, out: Path | None) -> dict[str, Any]:
    return {"run": run.index, "hash": run.hash, "values": dict(run.values), "seed": run.seed,
            "scenario": run.scenario.as_dict(), "source": run.scenario.source,
            "out": str(out / "runs" / f"run-{run.index:05d}-{run.hash[:8]}") if out is not None else None}


def _bar(total: int, done: int, failed: int, progress: bool) -> Any:
    if not progress:
        return None
    from tqdm import tqdm

    bar = tqdm(total=total, initial=done, unit="run", desc="sweep", dynamic_ncols=True,
               bar_format="{l_bar}{bar}| {n}/{total} runs{postfix} [{elapsed}<{remaining}, {rate_fmt}]")
    bar.set_postfix_str(f"failed {failed}")
    return bar


def spec_toml(spec: Spec) -> str:
    """The spec as resolved (paths absolute), written beside the results."""
    import tomli_w

    doc: dict[str, Any] = {"seeds": list(spec.seeds) if isinstance(spec.seeds, tuple) else spec.seeds,
                           "record": spec.record}
    if spec.scenario:
        doc["scenario"] = spec.scenario
    if spec.set:
        doc["set"] = dict(spec.set)
    if spec.grid:
        doc["grid"] = {k: list(v) for k, v in spec.grid.items()}
    if spec.sample:
        doc["sample"] = {"count": spec.sample_count, "seed": spec.sample_seed,
                         **{d.key: {"dist": d.dist, **d.params} for d in spec.sample}}
    return f"# resolved sweep spec (source: {spec.source})\n" + tomli_w.dumps(doc)

