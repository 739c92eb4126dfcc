"""Shared fixtures: the CartPole FMU built once per test session."""
from __future__ import annotations

import os
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def fmu_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The CartPole FMU, built from the sources into a fresh cache (as on a clean machine) once per session."""
    from plant_fmu.build import build_fmu

    cache = tmp_path_factory.mktemp("fmu-cache")
    old = os.environ.get("CARTPOLE_HIL_CACHE")
    os.environ["CARTPOLE_HIL_CACHE"] = str(cache)
    try:
        return build_fmu()
    finally:
        if old is None:
            del os.environ["CARTPOLE_HIL_CACHE"]
        else:
            os.environ["CARTPOLE_HIL_CACHE"] = old
