"""The bus model's per-frame integer work in C (``bus/c/fastbus.c``): stuff-bit counts and the E2E CRC-8.

A CPython extension, ``bus._fastbus``, built when the project is installed (setup.py's build_ext calls
:func:`build` with the project's toolchain, plant_fmu.toolchain): an editable install puts it beside this file,
a wheel in the package. It is optional: where the install could not build it (no C compiler, no Python
development headers, a compile error: ``pip install -v`` shows the reason), or with ``CARTPOLE_HIL_PURE_PYTHON=1``,
:func:`module` is None and the callers keep their Python versions, which give the same integers
(tests/test_bus_fast.py). No run compiles anything for the bus, so no run needs ``Python.h``.
"""
from __future__ import annotations

import importlib
import os
import sysconfig
import warnings
from pathlib import Path
from types import ModuleType

from bus.errors import ConfigError
from plant_fmu import toolchain
from plant_fmu.errors import ToolchainError

SOURCE = Path(__file__).resolve().parent / "c" / "fastbus.c"
MODULE = "bus._fastbus"  # its PyInit__fastbus
FLAGS = ("-std=c99", "-O2", "-fPIC", "-shared", "-Wall", "-Wextra", "-fno-strict-aliasing")
_STATE: dict[str, object] = {}


def disabled() -> bool:
    """``CARTPOLE_HIL_PURE_PYTHON=1`` (or true, yes, on): the Python versions only (to compare, or to debug
    them); empty, 0, false, no or off leave the extension on."""
    value = os.environ.get("CARTPOLE_HIL_PURE_PYTHON", "").strip().lower()
    if value in ("", "0", "false", "no", "off"):
        return False
    if value in ("1", "true", "yes", "on"):
        return True
    raise ConfigError(f"environment variable CARTPOLE_HIL_PURE_PYTHON must be 1 or 0 (true/false, yes/no, "
                      f"on/off), got {value!r}")


def build(out: Path) -> Path:
    """Compile the extension into ``out`` (its file name ends in this interpreter's extension suffix) with the
    host C compiler against this interpreter's headers; warnings are errors where ``CARTPOLE_HIL_STRICT=1``.

    ToolchainError: no compiler, no ``Python.h``, or a compile error (its first line)."""
    cc = toolchain.require_compiler()
    include = sysconfig.get_paths()["include"]
    if not (Path(include) / "Python.h").is_file():
        raise ToolchainError(f"the bus extension cannot be built: no Python.h in {include!r} (install the Python "
                             f"development headers)")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    try:
        cc.compile([SOURCE], tmp, flags=[*FLAGS, *toolchain.strict_flags()], includes=[include], kind="shared",
                   what="bus extension")
        os.replace(tmp, out)  # atomic: a process importing it never sees half a module
    finally:
        tmp.unlink(missing_ok=True)
    return out


def module() -> ModuleType | None:
    """The installed extension, or None when it is disabled or was not built at install time (the reason is in
    :func:`unavailable_reason`)."""
    if "module" in _STATE:
        return _STATE["module"]  # type: ignore[return-value]
    mod: ModuleType | None = None
    reason = None
    if disabled():
        reason = "CARTPOLE_HIL_PURE_PYTHON is set"
    else:
        try:
            mod = importlib.import_module(MODULE)  # by name: an optional module, absent where it was not built
        except ImportError as exc:  # the Python versions do the same work, slower: said once, and in provenance
            reason = f"not built at install time ({exc})"
            warnings.warn(f"the bus model's C extension is not available ({reason}); its Python versions run "
                          f"instead, the same results, about a sixth slower (reinstall with a C compiler and "
                          f"the Python development headers to build it)", RuntimeWarning, stacklevel=2)
    _STATE["module"], _STATE["reason"] = mod, reason
    return mod


def description() -> str:
    """What runs the per-frame integer work, for provenance: the extension, or the Python versions and why."""
    return "C extension (bus/c/fastbus.c)" if module() is not None else f"Python ({unavailable_reason()})"


def unavailable_reason() -> str | None:
    """Why :func:`module` is None (None when it is loaded or was not asked for yet)."""
    return _STATE.get("reason")  # type: ignore[return-value]
