"""Build the C firmware (controller/c/) as a shared library with the system C compiler, cached like the FMU.

The cache key is a hash of the sources, the flags, the precision and the platform, not of the compiler: a cached
library loads on a machine without a compiler. Beside each library the cache keeps the SHA-256 of its bytes; a
library whose bytes do not match is rebuilt (or refused where there is no compiler), never loaded.

Floating point: ``-ffp-contract=off`` (no fused multiply-add) and no ``-ffast-math``, so that every operation
rounds as the Python firmware's does; the double build is bit-identical to it (tests/test_cfirmware.py).
"""
from __future__ import annotations

import hashlib
import os
import platform
import shlex
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from controller.errors import BuildError

SOURCE_DIR = Path(__file__).resolve().parent / "c"
CORE_SOURCES = ("cfw.c",)
HEADERS = ("cfw.h",)
PRECISIONS = ("double", "float")
HOST_FLAGS = ("-std=c99", "-O2", "-fPIC", "-shared", "-ffp-contract=off", "-fno-fast-math", "-Wall", "-Wextra",
              "-Wpedantic", "-Werror")
#: The microcontroller build: a Cortex-M4F with its single-precision FPU.
ARM_CC = "arm-none-eabi-gcc"
ARM_FLAGS = ("-std=c99", "-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16", "-O2", "-Wall",
             "-Wextra", "-ffp-contract=off")
LIB_SUFFIX = ".dll" if sys.platform == "win32" else (".dylib" if sys.platform == "darwin" else ".so")


def cache_dir() -> Path:
    """The build cache: ``$CARTPOLE_HIL_CACHE`` or ``~/.cache/cartpole-hil``, the FMU's (plant_fmu.cache): created
    owner-only, refused (BuildError) when it belongs to another user, since the libraries in it are loaded."""
    from plant_fmu.cache import cache_dir as shared_cache_dir
    from plant_fmu.errors import FmuError

    try:
        return shared_cache_dir(create=True)
    except FmuError as exc:
        raise BuildError(str(exc)) from exc


def precision_flags(precision: str) -> tuple[str, ...]:
    if precision not in PRECISIONS:
        raise BuildError(f"C firmware precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    return () if precision == "double" else ("-DFW_FLOAT=float",)


def compiler() -> list[str] | None:
    """The host C compiler (``$CC`` or ``cc``), or None when there is none."""
    cc = shlex.split(os.environ.get("CC", "").strip() or "cc")
    return cc if shutil.which(cc[0]) else None


def _source_paths(extra: tuple[Path, ...] = ()) -> list[Path]:
    return [SOURCE_DIR / n for n in (*CORE_SOURCES, *HEADERS)] + list(extra)


def source_hash(precision: str, extra: tuple[Path, ...] = ()) -> str:
    """Hash of what the library is built from: sources, flags, precision, platform."""
    h = hashlib.sha256()
    h.update(" ".join((*HOST_FLAGS, *precision_flags(precision))).encode())
    h.update(f"{sys.platform} {platform.machine()}".encode())
    for path in _source_paths(extra):
        h.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def file_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def run_compiler(cmd: list[str], what: str) -> None:
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True)
    except OSError as exc:
        raise BuildError(f"compiling the {what} failed: {cmd[0]!r} cannot be run ({exc})") from exc
    if proc.returncode != 0:
        lines = (proc.stderr or proc.stdout).splitlines()
        first = next((ln for ln in lines if " error: " in ln or ln.startswith("error: ")),
                     lines[0] if lines else f"exit code {proc.returncode}")
        raise BuildError(f"compiling the {what} failed: {first.strip()}")


def build_library(precision: str = "double", *, force: bool = False, name: str = "cfw",
                  extra_sources: tuple[Path, ...] = ()) -> Path:
    """The C firmware as a shared library (from the cache when its hash checks out).

    Parameters
    ----------
    precision : "double" (bit-identical to the Python firmware) or "float" (``-DFW_FLOAT=float``).
    force : rebuild even when the cache holds a good library.
    name, extra_sources : another library over the same core (the bench harness adds its own C file).

    Raises
    ------
    BuildError
        No cached library and no compiler, a cached library whose hash does not match and no compiler to
        rebuild it, or a compile error (its first line).
    """
    key = source_hash(precision, extra_sources)
    lib = cache_dir() / f"{name}-{precision}-{key}{LIB_SUFFIX}"
    digest = lib.with_name(lib.name + ".sha256")
    if not force and lib.is_file() and digest.is_file():
        if digest.read_text().strip() == file_sha256(lib):
            return lib
        reason = f"the cached C firmware {str(lib)!r} does not match its SHA-256"
    else:
        reason = f"the C firmware is not built yet (cache {str(lib.parent)!r})"
    cc = compiler()
    if cc is None:
        name = (shlex.split(os.environ.get("CC", "").strip()) or ["cc"])[0]
        raise BuildError(f"{reason} and no C compiler was found: {name!r} is not on PATH (install one or set $CC)")
    with tempfile.TemporaryDirectory(prefix="cartpole-cfw-", dir=lib.parent) as tmp:
        out = Path(tmp) / lib.name
        sources = [str(SOURCE_DIR / n) for n in CORE_SOURCES] + [str(p) for p in extra_sources]
        run_compiler([*cc, *HOST_FLAGS, *precision_flags(precision), "-I", str(SOURCE_DIR), *sources,
                       "-o", str(out), "-lm"], "C firmware")
        tmp_digest = Path(tmp) / digest.name
        tmp_digest.write_text(file_sha256(out) + "\n")
        os.replace(out, lib)  # atomic: a concurrent builder never sees half a library
        os.replace(tmp_digest, digest)
    return lib


def cross_compile(out_dir: Path, precision: str = "float") -> Path:
    """Compile the core for the Cortex-M4F (an object file); BuildError with the first warning or error.

    Warnings are errors here: the core must build clean at -Wall -Wextra.
    """
    if not shutil.which(ARM_CC):
        raise BuildError(f"no cross compiler: {ARM_CC!r} is not on PATH (Debian package gcc-arm-none-eabi)")
    out = Path(out_dir) / f"cfw-cortex-m4-{precision}.o"
    run_compiler([ARM_CC, *ARM_FLAGS, "-Werror", *precision_flags(precision), "-I", str(SOURCE_DIR), "-c",
                   str(SOURCE_DIR / CORE_SOURCES[0]), "-o", str(out)], "firmware core for the Cortex-M4")
    return out
