"""The bus model's per-frame integer work in C (``bus/c/fastbus.c``): stuff-bit counts and the E2E CRC-8.

A CPython extension built with the system C compiler against this interpreter's headers on first use, and cached
like the FMU and the C firmware (``$CARTPOLE_HIL_CACHE`` or ``~/.cache/cartpole-hil``; the key hashes the source,
the flags, the interpreter's ABI tag and the platform; a cached module whose SHA-256 does not match is rebuilt,
never loaded). Without a compiler or the headers, or with ``CARTPOLE_HIL_PURE_PYTHON=1``, :func:`module` is None
and the callers keep their Python versions, which give the same integers (tests/test_bus_fast.py).
"""
from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import os
import platform
import sys
import sysconfig
import tempfile
import warnings
from pathlib import Path
from types import ModuleType

from bus.errors import ConfigError

SOURCE = Path(__file__).resolve().parent / "c" / "fastbus.c"
MODULE = "bus._fastbus"  # its PyInit__fastbus; loaded from the cache, not from the package
FLAGS = ("-std=c99", "-O2", "-fPIC", "-shared", "-Wall", "-Wextra", "-Werror", "-fno-strict-aliasing")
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


def _suffix() -> str:
    return importlib.machinery.EXTENSION_SUFFIXES[0]


def module_path() -> Path:
    """Where the built module is cached (its name carries the hash of what it is built from)."""
    from controller.cbuild import cache_dir

    h = hashlib.sha256()
    h.update(" ".join(FLAGS).encode())
    h.update(f"{sys.platform} {platform.machine()} {sys.implementation.cache_tag} {_suffix()}".encode())
    h.update(SOURCE.read_bytes())
    return cache_dir() / f"_fastbus-{h.hexdigest()[:16]}{_suffix()}"


def build(*, force: bool = False) -> Path:
    """The extension, from the cache when its SHA-256 checks out; BuildError (controller.errors) when it cannot
    be built: no compiler, no Python headers, or a compile error (its first line)."""
    from controller.cbuild import run_compiler, compiler, file_sha256
    from controller.errors import BuildError

    lib = module_path()
    digest = lib.with_name(lib.name + ".sha256")
    if not force and lib.is_file() and digest.is_file() and digest.read_text().strip() == file_sha256(lib):
        return lib
    cc = compiler()
    if cc is None:
        raise BuildError("the bus extension cannot be built: no C compiler ($CC or cc) on PATH")
    include = sysconfig.get_paths()["include"]
    if not (Path(include) / "Python.h").is_file():
        raise BuildError(f"the bus extension cannot be built: no Python.h in {include!r} (install the Python "
                         f"development headers)")
    with tempfile.TemporaryDirectory(prefix="cartpole-fastbus-", dir=lib.parent) as tmp:
        out = Path(tmp) / lib.name
        run_compiler([*cc, *FLAGS, "-I", include, str(SOURCE), "-o", str(out)], "bus extension")
        tmp_digest = Path(tmp) / digest.name
        tmp_digest.write_text(file_sha256(out) + "\n")
        os.replace(out, lib)  # atomic: a concurrent builder (another sweep worker) never sees half a module
        os.replace(tmp_digest, digest)
    return lib


def module() -> ModuleType | None:
    """The loaded extension (built on first use), or None when it is disabled or cannot be built (the reason is
    in :func:`unavailable_reason`)."""
    if "module" in _STATE:
        return _STATE["module"]  # type: ignore[return-value]
    mod: ModuleType | None = None
    reason = None
    if disabled():
        reason = "CARTPOLE_HIL_PURE_PYTHON is set"
    else:
        try:
            path = build()
            loader = importlib.machinery.ExtensionFileLoader(MODULE, str(path))
            spec = importlib.util.spec_from_file_location(MODULE, str(path), loader=loader)
            assert spec is not None
            mod = importlib.util.module_from_spec(spec)
            loader.exec_module(mod)
        except Exception as exc:  # the Python versions do the same work, slower: said once, and in provenance
            mod, reason = None, f"{type(exc).__name__}: {exc}"
            warnings.warn(f"the bus model's C extension is not available ({reason}); its Python versions run "
                          f"instead, the same results, about a sixth slower", RuntimeWarning, stacklevel=2)
    _STATE["module"], _STATE["reason"] = mod, reason
    return mod


def description() -> str:
    """What runs the per-frame integer work, for provenance: the extension, or the Python versions and why."""
    return "C extension (bus/c/fastbus.c)" if module() is not None else f"Python ({unavailable_reason()})"


def unavailable_reason() -> str | None:
    """Why :func:`module` is None (None when it is loaded or was not asked for yet)."""
    return _STATE.get("reason")  # type: ignore[return-value]
