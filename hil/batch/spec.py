"""Sweep specs: parsing and checking, expansion into runs (grid, samples, seeds), the hash that keys each run.

A spec (TOML) names a base scenario and overrides (``scenario``, ``[set]``), a full-factorial ``[grid]``, random
draws (``[sample]``: uniform, normal or log-uniform with bounds, a count and a seed) and ``seeds`` (a count or a
list of ``run.seed`` values). :func:`expand` resolves and validates every run before anything runs; each run is
keyed by a hash of its resolved scenario, which is what ``--resume`` looks for in ``results.csv``.
"""
from __future__ import annotations

import hashlib
import itertools
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import tomli_w
from scipy import stats

from controller.design import load_gains
from hil.errors import USER_ERRORS, ConfigError
from hil.rig.scenario import SCHEMA, Scenario, load_scenario
from hil.rig.wiring import codec_config

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

SPEC_KEYS = ("scenario", "seeds", "record", "set", "grid", "sample")
DISTRIBUTIONS = {"uniform": ("low", "high"), "normal": ("mean", "std"), "log-uniform": ("low", "high")}
FIXED = {"run.mode": "lockstep", "run.progress": False}  # what a sweep run always is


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


def spec_toml(spec: Spec) -> str:
    """The spec as resolved (paths absolute), written beside the results."""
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

