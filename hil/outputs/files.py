"""Writing a run's files safely: never through a symbolic link, each file complete or absent.

A file is written under a temporary name created afresh (``O_CREAT | O_EXCL | O_NOFOLLOW``: it cannot be a
link someone left there), flushed to the disk and renamed into place; the rename replaces whatever had the name
(a link is replaced, not followed). An OS error becomes one :class:`~hil.errors.OutputError` naming the file
and the reason, and the temporary file is removed.
"""
from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Callable, Iterator

from bus.errors import BusError
from hil.errors import OutputError

_NEW = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0)


def reason(exc: BaseException) -> str:
    """The OS's words for an error (``No space left on device``), or the error's text."""
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror
    cause = exc.__cause__
    if isinstance(cause, OSError) and cause.strerror:
        return cause.strerror
    return str(exc)


@contextlib.contextmanager
def naming(path: Path, doing: str = "cannot write") -> Iterator[None]:
    """Turn an OS error (or a BusError caused by one, from the CAN log and DBC writers) into an OutputError."""
    try:
        yield
    except OSError as exc:
        raise OutputError(f"{doing} {path}: {reason(exc)}") from exc
    except BusError as exc:
        if not isinstance(exc.__cause__, OSError):
            raise
        raise OutputError(f"{doing} {path}: {reason(exc)}") from exc


def create_new(path: Path) -> None:
    """Create ``path`` as a new empty regular file; refused if anything (a file, a link) already has the name."""
    with naming(path, "cannot create"):
        os.close(os.open(path, _NEW, 0o644))


def temporary_name(path: Path, pid: int | None = None) -> Path:
    """The name :func:`write_atomic` writes ``path`` under in process ``pid`` (default: this one)."""
    return path.with_name(f".{path.name}.tmp-{os.getpid() if pid is None else pid}")


def fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(folder: Path) -> None:
    """Make the renames in ``folder`` durable (best effort: some file systems refuse a folder's fsync)."""
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def write_atomic(path: Path, write: Callable[[Path], object]) -> Path:
    """Write ``path`` with ``write(temporary_path)``, then rename it into place; OutputError naming ``path``."""
    path = Path(path)
    with naming(path):
        tmp = start_atomic(path)
        try:
            write(tmp)
            finish_atomic(path)
        except BaseException:
            discard_atomic(path)
            raise
    return path


def start_atomic(path: Path) -> Path:
    """The temporary name :func:`write_atomic` writes ``path`` under, created afresh and empty (a file of the same
    name left by a killed process of the same id removed first; unlink never follows a link). A file written over
    time (a recording streamed while its run goes) goes into place with :func:`finish_atomic`. OSError as it comes:
    callers name the file (:func:`naming`)."""
    tmp = temporary_name(path)
    with contextlib.suppress(FileNotFoundError):
        os.unlink(tmp)
    os.close(os.open(tmp, _NEW, 0o644))
    return tmp


def finish_atomic(path: Path) -> None:
    """The temporary file of :func:`start_atomic` flushed to the disk and renamed to ``path``."""
    tmp = temporary_name(path)
    fsync_file(tmp)
    os.replace(tmp, path)


def discard_atomic(path: Path) -> None:
    """The temporary file of :func:`start_atomic` removed, if it is there."""
    with contextlib.suppress(OSError):
        os.unlink(temporary_name(path))


def write_text_atomic(path: Path, text: str) -> Path:
    def write(tmp: Path) -> None:
        with open(tmp, "w", encoding="utf-8", newline="") as f:
            f.write(text)

    return write_atomic(path, write)
