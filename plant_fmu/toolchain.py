"""The project's one C toolchain: compiler lookup, flags, compiling, the owner-only build cache, sha256 build
records and atomic installs. The FMU (plant_fmu.build), the C firmware (controller.cbuild, also for the
Cortex-M) and the bus extension (setup.py, at install time) are built through it.

It sits in the lowest package and imports nothing of the project but plant_fmu.errors, so every package may use
it (docs/ARCHITECTURE.md, "Layers and exceptions"). Its errors are :class:`ToolchainError`; each builder turns
them into its own package's error (FmuError, controller.errors.BuildError) with the same text.

- **Compilers** (:class:`Compiler`): the host compiler is ``$CC`` or ``cc``; a cross compiler is named
  (``arm-none-eabi-gcc``) or given as a path, and is the same kind of object: its command, its identity (path and
  version line, for build records) and :meth:`Compiler.compile`, whose output kind is a shared object
  (``"shared"``), an object file (``"object"``) or a linked executable (``"elf"``).
- **Flags**: each builder keeps its own flag tuple (it is part of that builder's cache key); :func:`strict`
  says whether warnings are errors (``CARTPOLE_HIL_STRICT=1``: the tests and CI), :data:`STRICT_FLAGS` is what
  that adds.
- **The cache** (:func:`cache_dir`): ``$CARTPOLE_HIL_CACHE`` or ``~/.cache/cartpole-hil``, created owner-only
  (0700), refused when another user owns it or its group or others may write it, since the shared libraries in
  it are loaded into the process.
- **Build records and installs**: :func:`install` moves a built file into the cache atomically and writes its
  build record beside it (``<stem>.json``: its sha256, the compiler's identity, the flags, the platform);
  :func:`verified` gives the record only when the file's sha256 matches it, so a damaged or replaced file is
  rebuilt (or refused without a compiler), never loaded. :func:`cache_key` hashes what an artifact is made of.
"""
from __future__ import annotations

import contextlib
import functools
import hashlib
import importlib.metadata
import json
import os
import shlex
import shutil
import subprocess
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from plant_fmu.errors import ToolchainError

#: What each output kind needs on the command line (added where the builder's flags do not already hold it).
OUTPUT_KINDS: dict[str, tuple[str, ...]] = {"shared": ("-fPIC", "-shared"), "object": ("-c",), "elf": ()}
STRICT_FLAGS = ("-Werror",)  # added where CARTPOLE_HIL_STRICT=1: the tests and CI
HOST_HINT = "install one or set $CC"


def strict() -> bool:
    """Whether warnings are errors (``CARTPOLE_HIL_STRICT=1``: the tests and CI)."""
    return os.environ.get("CARTPOLE_HIL_STRICT", "").strip() not in ("", "0")


def strict_flags() -> tuple[str, ...]:
    """:data:`STRICT_FLAGS` where :func:`strict`, else nothing."""
    return STRICT_FLAGS if strict() else ()


@dataclass(frozen=True)
class Compiler:
    """A C compiler: the host's (``$CC`` or ``cc``) or a cross compiler, by name on PATH or by path.

    ``command`` is the program and any fixed arguments (``$CC`` may be ``"ccache gcc"``).
    """

    command: tuple[str, ...]

    @property
    def name(self) -> str:
        return self.command[0]

    def identity(self) -> str:
        """Path and version line (asked once per process: every run checks the cache)."""
        return _identity(self.command)

    def compile(self, sources: Sequence[Path | str], out: Path, *, flags: Sequence[str] = (),
                includes: Sequence[Path | str] = (), libs: Sequence[str] = (), kind: str = "shared",
                what: str = "C code") -> Path:
        """Compile (and for ``"shared"`` and ``"elf"``, link) ``sources`` into ``out``.

        The command is ``[*command, *flags, *kind's flags not in flags, -I include..., *sources, -o out, *libs]``
        (``libs`` are what goes after the objects: ``-lm``, a linker script, ``-Wl,...``). ToolchainError names
        the compiler's first error line.
        """
        if kind not in OUTPUT_KINDS:
            raise ToolchainError(f"output kind must be one of {', '.join(OUTPUT_KINDS)}, got {kind!r}")
        extra = [f for f in OUTPUT_KINDS[kind] if f not in flags]
        inc = [a for d in includes for a in ("-I", str(d))]
        cmd = [*self.command, *flags, *extra, *inc, *(str(s) for s in sources), "-o", str(out), *libs]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True)
        except OSError as exc:
            raise ToolchainError(f"compiling the {what} failed: {self.name!r} cannot be run ({exc})") from exc
        if proc.returncode != 0:
            raise ToolchainError(f"compiling the {what} failed: {first_error(proc.stderr or proc.stdout, proc.returncode)}")
        return Path(out)


def first_error(output: str, returncode: int) -> str:
    """The line of a compiler's output that says what failed: its first error, else its first line."""
    lines = output.splitlines()
    line = next((ln for ln in lines if " error: " in ln or ln.startswith("error: ")), None)
    if line is None:
        line = next((ln for ln in lines if "error" in ln), lines[0] if lines else f"exit code {returncode}")
    return line.strip()


@functools.lru_cache(maxsize=8)
def _identity(command: tuple[str, ...]) -> str:
    try:
        out = subprocess.run([*command, "--version"], capture_output=True, text=True, timeout=30).stdout
    except OSError as exc:
        raise ToolchainError(f"no C compiler found: {command[0]!r} cannot be run ({exc})") from exc
    return f"{shutil.which(command[0])} {' '.join(command[1:])} {out.splitlines()[0] if out else ''}"


def compiler_command(name: str | None = None) -> tuple[str, ...]:
    """The command of a compiler: ``name`` (a program on PATH, a path, or a command with arguments), or the
    host's when None (``$CC``, else ``cc``)."""
    spec = name if name is not None else (os.environ.get("CC", "").strip() or "cc")
    command = tuple(shlex.split(spec))
    if not command:
        raise ToolchainError(f"a compiler name must not be empty, got {spec!r}")
    return command


def find_compiler(name: str | None = None) -> Compiler | None:
    """The compiler ``name`` (None: the host's, ``$CC`` or ``cc``), or None when it is not on PATH."""
    command = compiler_command(name)
    return Compiler(command) if shutil.which(command[0]) else None


def require_compiler(name: str | None = None, *, hint: str = HOST_HINT) -> Compiler:
    """:func:`find_compiler`, or ToolchainError naming the program and ``hint`` (how to get it)."""
    cc = find_compiler(name)
    if cc is None:
        raise ToolchainError(f"no C compiler found: {compiler_command(name)[0]!r} is not on PATH ({hint})")
    return cc


def cache_dir(create: bool = False) -> Path:
    """The build cache, ``$CARTPOLE_HIL_CACHE`` or ``~/.cache/cartpole-hil`` (created owner-only when
    ``create``; ToolchainError when it cannot be, when another user owns it, or when its group or others may
    write it)."""
    env = os.environ.get("CARTPOLE_HIL_CACHE", "").strip()
    path = Path(env).expanduser() if env else Path.home() / ".cache" / "cartpole-hil"
    if create:
        try:
            path.mkdir(mode=0o700, parents=True, exist_ok=True)
            st = path.stat()
        except OSError as exc:
            raise ToolchainError(f"cannot create the build cache {path}: {exc.strerror or exc}") from exc
        if hasattr(os, "getuid") and st.st_uid != os.getuid():
            raise ToolchainError(f"the build cache {path} belongs to another user (uid {st.st_uid}); "
                                 f"set CARTPOLE_HIL_CACHE to a folder of your own")
        if st.st_mode & 0o022:  # others could put a library of their own in it
            raise ToolchainError(f"the build cache {path} is writable by its group or by others (mode "
                                 f"{st.st_mode & 0o777:03o}); make it owner-only (chmod 700) or set "
                                 f"CARTPOLE_HIL_CACHE")
    return path


def sha256_file(path: Path) -> str:
    """The sha256 of a file's bytes, hex."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 16), b""):
            h.update(block)
    return h.hexdigest()


def cache_key(header: str, files: Iterable[Path], *, named: bool = True) -> str:
    """16 hex digits of the sha256 of ``header`` then each file (``name NUL bytes NUL`` when ``named``, else its
    bytes alone): what a cached artifact is made of. The header carries the flags and the platform."""
    h = hashlib.sha256()
    h.update(header.encode())
    for path in files:
        path = Path(path)
        h.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0" if named else path.read_bytes())
    return h.hexdigest()[:16]


@functools.lru_cache(maxsize=None)
def installed_version(name: str) -> str | None:
    """The installed version of distribution ``name`` (None where it is not installed), for cache keys and a
    run's provenance: ``importlib.metadata.version(name)``'s answer, read from the ``Version:`` line of the
    distribution's metadata headers. ``version()`` parses the whole file as e-mail (with the package's long
    description): about 1 ms a package, a third of a default run's set-up for the 17 it reads."""
    try:
        dist = importlib.metadata.distribution(name)
    except importlib.metadata.PackageNotFoundError:
        return None
    text = dist.read_text("METADATA") or dist.read_text("PKG-INFO") or ""
    for line in text.splitlines():
        if not line:  # the end of the headers
            break
        if line.startswith("Version:"):
            return line[len("Version:"):].strip()
    return dist.version  # an unusual file: the e-mail parser's answer


def replace_atomically(path: Path, write: Callable[[Path], object]) -> None:
    """A cache entry written whole: ``write(temporary)`` beside ``path``, then renamed over it, so that a reader in
    another process finds the old entry or the new one, never half of one; the temporary file goes when writing
    fails. OSError as it comes (a cache that cannot be written is the caller's to give up on)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def record_path(artifact: Path) -> Path:
    """Where an artifact's build record is: ``<stem>.json`` beside it."""
    return Path(artifact).with_suffix(".json")


def build_record(artifact: Path) -> dict:
    """The build record of a cached artifact (sha256, compiler, flags, platform); {} if there is none."""
    try:
        record = json.loads(record_path(artifact).read_text())
    except (OSError, ValueError):
        return {}
    return record if isinstance(record, dict) else {}


def verified(artifact: Path) -> dict | None:
    """The artifact's build record when the artifact exists and its sha256 matches the record, else None."""
    artifact = Path(artifact)
    if not artifact.is_file():
        return None
    record = build_record(artifact)
    return record if record and record.get("sha256") == sha256_file(artifact) else None


def install(built: Path, target: Path, record: dict) -> Path:
    """Move ``built`` to ``target`` atomically (a concurrent builder or reader never sees half a file), then
    write its build record: ``record`` plus the file's sha256. ``built`` may be anywhere; it is consumed."""
    built, target = Path(built), Path(target)
    tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
    if built.parent.resolve() == target.parent.resolve():
        os.replace(built, tmp)
    else:
        shutil.copyfile(built, tmp)  # another file system: copied beside the target, then renamed
        shutil.copymode(built, tmp)
        built.unlink()
    full = {"sha256": sha256_file(tmp), **{k: v for k, v in record.items() if k != "sha256"}}
    tmp_record = target.with_name(f".{target.stem}.{os.getpid()}.json.tmp")
    tmp_record.write_text(json.dumps(full, indent=1) + "\n")
    os.replace(tmp, target)
    os.replace(tmp_record, record_path(target))
    return target
