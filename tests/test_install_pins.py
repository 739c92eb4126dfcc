"""pyproject.toml's dependencies each have an upper bound (its stated policy), and constraints.txt pins an exact
version of each that lies inside its range, read with `packaging` (pip's own requirement parser, an independent
reader of both files)."""
from __future__ import annotations

import sys
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

if sys.version_info >= (3, 11):
    import tomllib
else:
    import tomli as tomllib

ROOT = Path(__file__).resolve().parent.parent


def _requirements() -> list[Requirement]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    reqs = [*project["build-system"]["requires"], *project["project"]["dependencies"],
            *(r for extra in project["project"]["optional-dependencies"].values() for r in extra)]
    return [Requirement(r) for r in reqs]


def _pins() -> dict[str, Version]:
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        line = line.split("#")[0].strip()
        if line:
            req = Requirement(line)
            (spec,) = req.specifier
            assert spec.operator == "==", line
            pins[canonicalize_name(req.name)] = Version(spec.version)
    return pins


def test_every_dependency_has_an_upper_bound():
    unbounded = [str(r) for r in _requirements()
                 if not any(s.operator in ("<", "<=", "~=", "==") for s in r.specifier)]
    assert unbounded == []


def test_the_constraints_pin_every_runtime_dependency_inside_its_range():
    pins = _pins()
    assert "cartpole-hil" not in pins
    for req in _requirements():
        name = canonicalize_name(req.name)
        if name in ("setuptools", "wheel"):  # build requirements: the isolated build's own choice
            continue
        if req.marker is not None and not req.marker.evaluate({"python_version": "3.11"}):
            continue  # tomli: only before 3.11, and the pins are those of CPython 3.11
        assert name in pins, f"{req.name} is not pinned in constraints.txt"
        assert req.specifier.contains(pins[name], prereleases=True), f"{req.name} {pins[name]} outside {req}"


def test_the_installed_versions_are_the_pinned_ones_where_ci_installs_with_them():
    """Where the environment was installed with the constraints (as .ci/run does), each pinned dependency of the
    project is installed at its pin. A developer's environment installed without them may differ: reported, not
    failed, unless CARTPOLE_HIL_STRICT was given (CI)."""
    import os
    from importlib import metadata

    import pytest

    pins = _pins()
    off = []
    for req in _requirements():
        name = canonicalize_name(req.name)
        if name in pins:
            try:
                installed = Version(metadata.version(req.name))
            except metadata.PackageNotFoundError:
                continue
            if installed != pins[name]:
                off.append(f"{req.name} {installed} (pinned {pins[name]})")
    if off and os.environ.get("_CARTPOLE_HIL_STRICT_GIVEN", "").strip() not in ("", "0"):
        pytest.fail(f"installed without constraints.txt? {', '.join(off)}")
    if off:
        pytest.skip(f"this environment was not installed with constraints.txt: {', '.join(off)}")
