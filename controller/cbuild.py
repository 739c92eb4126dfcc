"""Build the C firmware (controller/c/) through the project's toolchain (plant_fmu.toolchain): a shared library
with the host C compiler, cached like the FMU, and the Cortex-M4F object with the cross compiler.

The cache key is a hash of the sources, the flags, the precision and the platform, not of the compiler: a cached
library loads on a machine without a compiler. Beside each library its build record (``<stem>.json``) holds the
SHA-256 of its bytes, the compiler and the flags; a library whose bytes do not match is rebuilt (or refused where
there is no compiler), never loaded.

Floating point: ``-ffp-contract=off`` (no fused multiply-add) and no ``-ffast-math``, so that every operation
rounds as the Python firmware's does; the double build is bit-identical to it (tests/test_cfirmware.py).
"""
from __future__ import annotations

import platform
import sys
import tempfile
from pathlib import Path

from controller.errors import BuildError
from plant_fmu import toolchain
from plant_fmu.errors import ToolchainError

SOURCE_DIR = Path(__file__).resolve().parent / "c"
CORE_SOURCES = ("cfw.c",)
HEADERS = ("cfw.h",)
PRECISIONS = ("double", "float")
HOST_FLAGS = ("-std=c99", "-O2", "-fPIC", "-shared", "-ffp-contract=off", "-fno-fast-math", "-Wall", "-Wextra",
              "-Wpedantic", "-Werror")
#: The microcontroller build: a Cortex-M4F with its single-precision FPU.
ARM_CC = "arm-none-eabi-gcc"
ARM_HINT = "Debian package gcc-arm-none-eabi"
ARM_FLAGS = ("-std=c99", "-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16", "-O2", "-Wall",
             "-Wextra", "-ffp-contract=off")
LIB_SUFFIX = ".dll" if sys.platform == "win32" else (".dylib" if sys.platform == "darwin" else ".so")


def cache_dir() -> Path:
    """The build cache (plant_fmu.toolchain.cache_dir, the FMU's): created owner-only, refused (BuildError)
    when it belongs to another user or others may write it, since the libraries in it are loaded."""
    try:
        return toolchain.cache_dir(create=True)
    except ToolchainError as exc:
        raise BuildError(str(exc)) from exc


def precision_flags(precision: str) -> tuple[str, ...]:
    if precision not in PRECISIONS:
        raise BuildError(f"C firmware precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    return () if precision == "double" else ("-DFW_FLOAT=float",)


def compiler() -> toolchain.Compiler | None:
    """The host C compiler (``$CC`` or ``cc``), or None when there is none."""
    return toolchain.find_compiler()


def _source_paths(extra: tuple[Path, ...] = ()) -> list[Path]:
    return [SOURCE_DIR / n for n in (*CORE_SOURCES, *HEADERS)] + list(extra)


def source_hash(precision: str, extra: tuple[Path, ...] = ()) -> str:
    """Hash of what the library is built from: sources, flags, precision, platform."""
    flags = " ".join((*HOST_FLAGS, *precision_flags(precision)))
    return toolchain.cache_key(f"{flags}{sys.platform} {platform.machine()}", _source_paths(extra))


def file_sha256(path: Path) -> str:
    return toolchain.sha256_file(path)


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
    if not force and toolchain.verified(lib):
        return lib
    if lib.is_file() and not force:
        reason = f"the cached C firmware {str(lib)!r} does not match its SHA-256"
    else:
        reason = f"the C firmware is not built yet (cache {str(lib.parent)!r})"
    try:
        cc = toolchain.require_compiler()
    except ToolchainError as exc:
        raise BuildError(f"{reason} and {exc}") from exc
    flags = [*HOST_FLAGS, *precision_flags(precision)]
    sources = [SOURCE_DIR / n for n in CORE_SOURCES] + [Path(p) for p in extra_sources]
    try:
        with tempfile.TemporaryDirectory(prefix="cartpole-cfw-", dir=lib.parent) as tmp:
            out = cc.compile(sources, Path(tmp) / lib.name, flags=flags, includes=[SOURCE_DIR], libs=["-lm"],
                             kind="shared", what="C firmware")
            toolchain.install(out, lib, {"compiler": cc.identity(), "flags": flags,
                                         "platform": f"{sys.platform} {platform.machine()}"})
    except ToolchainError as exc:
        raise BuildError(str(exc)) from exc
    return lib


def cross_compile(out_dir: Path, precision: str = "float") -> Path:
    """Compile the core for the Cortex-M4F (an object file); BuildError with the first warning or error.

    Warnings are errors here: the core must build clean at -Wall -Wextra.
    """
    try:
        cc = toolchain.require_compiler(ARM_CC, hint=ARM_HINT)
        return cc.compile([SOURCE_DIR / CORE_SOURCES[0]], Path(out_dir) / f"cfw-cortex-m4-{precision}.o",
                          flags=[*ARM_FLAGS, *toolchain.STRICT_FLAGS, *precision_flags(precision)],
                          includes=[SOURCE_DIR], kind="object", what="firmware core for the Cortex-M4")
    except ToolchainError as exc:
        raise BuildError(str(exc)) from exc
