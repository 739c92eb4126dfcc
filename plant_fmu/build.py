"""Build the CartPole FMU from the C sources with the system C compiler, cached by a hash of its sources.

The FMU holds modelDescription.xml, ``sources/`` (the C files, listed in the model description's SourceFiles so
that other tools can rebuild it; the FMI headers come with any FMI importer, e.g. FMPy's ``c-code``) and
``binaries/<platform>/CartPole.<ext>``.

The cache key is the hash of what the FMU is made of (the sources, modelDescription.xml, the FMI headers, the
flags) and the platform; the compiler is not part of it, so a cached FMU is used on a machine without one. Each
cached FMU has a build record beside it (``CartPole-<key>.json``: its sha256, the compiler that built it, the
flags); the FMU's hash is checked against the record before it is used. The zip is byte-reproducible (fixed
member order, times and permissions), so two builds from the same sources with the same compiler are identical.
Warnings are errors only where ``CARTPOLE_HIL_STRICT=1`` (the tests and CI): a user's newer compiler that adds a
warning must not break a first run.
"""
from __future__ import annotations

import shutil
import tempfile
import zipfile
from pathlib import Path

import fmpy

from plant_fmu import toolchain
from plant_fmu.errors import FmuError, ToolchainError

MODEL_IDENTIFIER = "CartPole"
PACKAGE_DIR = Path(__file__).resolve().parent
SOURCE_DIR = PACKAGE_DIR / "c"
MODEL_DESCRIPTION = PACKAGE_DIR / "modelDescription.xml"
CFLAGS = ("-std=c99", "-O2", "-fPIC", "-shared", "-fvisibility=hidden", "-Wall", "-Wextra", "-Wpedantic")
STRICT_CFLAGS = toolchain.STRICT_FLAGS  # added where CARTPOLE_HIL_STRICT=1: the tests and CI
ZIP_TIME = (1980, 1, 1, 0, 0, 0)  # the earliest time a zip can hold: no build time in the FMU


strict = toolchain.strict  # whether warnings are errors (``CARTPOLE_HIL_STRICT=1``)


def _fmi_include_dir() -> Path:
    return Path(fmpy.__file__).resolve().parent / "c-code"


def _sources() -> list[Path]:
    return sorted(SOURCE_DIR.glob("*.c")) + sorted(SOURCE_DIR.glob("*.h"))


_FMI_HEADERS = ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h")


def source_key(include_dir: Path | None = None) -> str:
    """The cache key: a hash of the sources, modelDescription.xml, the FMI headers, the flags and the platform."""
    include_dir = include_dir or _fmi_include_dir()
    return toolchain.cache_key(f"{fmpy.platform}\0{' '.join(CFLAGS)}\0",
                               [*_sources(), MODEL_DESCRIPTION, *(include_dir / n for n in _FMI_HEADERS)])


def _cflags() -> list[str]:
    return [*CFLAGS, *toolchain.strict_flags()]


def _compile(cc: toolchain.Compiler, include_dir: Path, binary: Path) -> None:
    # no build paths in the binary: the same sources give the same bytes wherever they are built
    prefix_map = [f"-ffile-prefix-map={SOURCE_DIR}=sources", f"-ffile-prefix-map={binary.parent}=."]
    cc.compile(sorted(SOURCE_DIR.glob("*.c")), binary, flags=[*_cflags(), *prefix_map],
               includes=[SOURCE_DIR, include_dir], libs=["-lm"], kind="shared", what="FMU")


def _zip_member(zf: zipfile.ZipFile, name: str, data: bytes, mode: int) -> None:
    info = zipfile.ZipInfo(name, date_time=ZIP_TIME)
    info.compress_type = zipfile.ZIP_DEFLATED
    info.create_system = 3  # Unix, so that the permissions below are what readers see
    info.external_attr = (0o100000 | mode) << 16
    zf.writestr(info, data, compresslevel=9)


def _zip(binary: Path, target: Path, platform: str) -> None:
    """Write the FMU byte-reproducibly: fixed member order, times and permissions."""
    with zipfile.ZipFile(target, "w") as zf:
        _zip_member(zf, "modelDescription.xml", MODEL_DESCRIPTION.read_bytes(), 0o644)
        for src in _sources():
            _zip_member(zf, f"sources/{src.name}", src.read_bytes(), 0o644)
        _zip_member(zf, f"binaries/{platform}/{binary.name}", binary.read_bytes(), 0o755)


def build_record(fmu: Path) -> dict:
    """The build record of a cached FMU (sha256, compiler, flags, platform); {} if there is none."""
    return toolchain.build_record(fmu)


def _cached_fmu(force: bool) -> Path:
    include_dir = _fmi_include_dir()
    cached = toolchain.cache_dir(create=True) / f"{MODEL_IDENTIFIER}-{source_key(include_dir)}.fmu"
    if not force and toolchain.verified(cached):
        return cached
    try:
        cc = toolchain.require_compiler()  # only asked for when there is something to build
    except ToolchainError as exc:
        if cached.is_file() and not force:
            raise ToolchainError(f"the cached FMU {cached} does not match its build record ({exc})") from exc
        raise
    with tempfile.TemporaryDirectory(prefix="cartpole-build-") as tmp:
        binary = Path(tmp) / f"{MODEL_IDENTIFIER}{fmpy.sharedLibraryExtension}"
        _compile(cc, include_dir, binary)
        _zip(binary, Path(tmp) / cached.name, fmpy.platform)
        # atomic: concurrent builders never see a half-written FMU
        toolchain.install(Path(tmp) / cached.name, cached,
                          {"compiler": cc.identity(), "cflags": _cflags(), "platform": fmpy.platform})
    return cached


def build_fmu(out: str | Path | None = None, *, force: bool = False) -> Path:
    """Build (or fetch from the cache) the CartPole FMU.

    Parameters
    ----------
    out
        Where to copy the FMU (a file path or an existing directory); ``None`` returns the cached file.
    force
        Rebuild even when the cache holds a verified FMU for the same sources.

    Returns
    -------
    Path
        The FMU file.

    Raises
    ------
    FmuError
        No cached FMU and no C compiler, compilation failed (the message carries the first compiler error line),
        or the cache cannot be used.
    """
    try:
        cached = _cached_fmu(force)
    except ToolchainError as exc:
        raise FmuError(str(exc)) from exc
    if out is None:
        return cached
    target = Path(out)
    if target.is_dir():
        target = target / f"{MODEL_IDENTIFIER}.fmu"
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(cached, target)
    return target.resolve()
