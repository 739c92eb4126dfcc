"""What a run was made with: package versions, the FMU's sha256, the gains' hash and whether the bus model's C
extension ran (metrics.json, scenario.toml).

Two runs with the same scenario, seed and provenance give a byte-identical trace.csv; a difference here is the
first thing to look at when they do not.
"""
from __future__ import annotations

import functools
import hashlib
import json
import platform
from pathlib import Path
from typing import Any, Mapping

from bus import fast
from plant_fmu.toolchain import installed_version, sha256_file

# The distributions whose version can change a run's numbers or files (clarabel: cvxpy's LMI solver).
PACKAGES = ("cartpole-hil", "python-can", "cantools", "fmpy", "cvxpy", "clarabel", "numpy", "scipy", "rerun-sdk",
            "pyarrow")


@functools.lru_cache(maxsize=1)
def package_versions() -> dict[str, str]:
    """Installed version of each of :data:`PACKAGES` ("not installed" where absent)."""
    out = {"python": platform.python_version()}
    for name in PACKAGES:
        out[name] = installed_version(name) or "not installed"
    return out


#: Entries of a gains document that say how it was made, not what the gains are: the solver's wall time and the
#: digest of the design's source files (a refactor of the design code that gives the same gains keeps the hash).
GAINS_HASH_EXCLUDES = ("solve_time_s", "design_sources")


def gains_hash(gains: Mapping[str, Any]) -> str:
    """sha256 of the gains document in canonical JSON (sorted keys, no spaces), without
    :data:`GAINS_HASH_EXCLUDES`."""
    doc = {k: v for k, v in gains.items() if k not in GAINS_HASH_EXCLUDES}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


@functools.lru_cache(maxsize=8)
def _fmu_hash(path: str, mtime_ns: int, size: int) -> str:
    return sha256_file(Path(path))


def provenance(fmu_path: Path, gains: Mapping[str, Any]) -> dict[str, Any]:
    """The ``provenance`` entry of metrics.json."""
    st = Path(fmu_path).stat()
    return {"versions": package_versions(), "fmu_sha256": _fmu_hash(str(fmu_path), st.st_mtime_ns, st.st_size),
            "gains_sha256": gains_hash(gains),
            # the stuff bits and E2E CRC: the C extension or the Python versions (the same results either way)
            "bus_extension": fast.description()}


def toml_header(prov: Mapping[str, Any]) -> str:
    """Comment lines for the top of scenario.toml (comments, so that the file still loads as a scenario)."""
    versions = ", ".join(f"{k} {v}" for k, v in prov["versions"].items())
    return (f"# made with {versions}\n# fmu sha256 {prov['fmu_sha256']}\n# gains sha256 {prov['gains_sha256']}\n")
