"""The build cache shared by the FMU builder, the controller design and the C firmware build.

``$CARTPOLE_HIL_CACHE`` or ``~/.cache/cartpole-hil``. The folder is created owner-only (0700), since it holds
shared libraries that are loaded into the process; a folder that belongs to another user, or that its group or
others may write, is refused.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

from plant_fmu.errors import FmuError


def cache_dir(create: bool = False) -> Path:
    """The cache folder (created owner-only when ``create``; FmuError if it belongs to another user)."""
    env = os.environ.get("CARTPOLE_HIL_CACHE", "").strip()
    path = Path(env).expanduser() if env else Path.home() / ".cache" / "cartpole-hil"
    if create:
        try:
            path.mkdir(mode=0o700, parents=True, exist_ok=True)
            st = path.stat()
        except OSError as exc:
            raise FmuError(f"cannot create the build cache {path}: {exc.strerror or exc}") from exc
        if hasattr(os, "getuid") and st.st_uid != os.getuid():
            raise FmuError(f"the build cache {path} belongs to another user (uid {st.st_uid}); "
                           f"set CARTPOLE_HIL_CACHE to a folder of your own")
        if st.st_mode & 0o022:  # others could put a library of their own in it
            raise FmuError(f"the build cache {path} is writable by its group or by others (mode "
                           f"{st.st_mode & 0o777:03o}); make it owner-only (chmod 700) or set CARTPOLE_HIL_CACHE")
    return path


def sha256_file(path: Path) -> str:
    """The sha256 of a file's bytes, hex."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 16), b""):
            h.update(block)
    return h.hexdigest()
