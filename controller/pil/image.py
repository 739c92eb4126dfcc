"""The processor-in-the-loop image: the C firmware core with the mps2-an386 board support (controller/c/bsp/),
cross-compiled for the Cortex-M4F into an ELF file, cached and verified like the host library (controller.cbuild).

The cache key is a hash of the sources, the flags and the precision; beside each image the cache keeps its
SHA-256, and an image whose bytes do not match is rebuilt (or refused where there is no cross compiler), never
run. ``image_sizes`` reads text, data, bss and the stack from the ELF's section headers (as ``arm-none-eabi-size``
counts them, the stack section apart).
"""
from __future__ import annotations

import hashlib
import os
import shutil
import struct
import tempfile
from dataclasses import dataclass
from pathlib import Path

from controller import cbuild
from controller.errors import BuildError

BSP_DIR = cbuild.SOURCE_DIR / "bsp"
BSP_SOURCES = ("bsp.c", "slcan.c", "pil.c")
BSP_HEADERS = ("bsp.h", "slcan.h", "pil.h")
LINKER_SCRIPT = "mps2_an386.ld"
BOARD, CPU = "mps2-an386", "cortex-m4f"
CROSS_PACKAGE = "gcc-arm-none-eabi"
LIBC_PACKAGE = "libnewlib-arm-none-eabi"
IMAGE_FLAGS = (*cbuild.ARM_FLAGS, "-Werror", "-ffunction-sections", "-fdata-sections")
LINK_FLAGS = ("-nostartfiles", "-Wl,--gc-sections")
LIBS = ("-lm", "-lc", "-lgcc")


@dataclass(frozen=True)
class ImageSizes:
    """Bytes of the image by kind: code and constants (text), initialised data, zeroed data, the stack."""

    text_bytes: int
    data_bytes: int
    bss_bytes: int
    stack_bytes: int


def _sources() -> list[Path]:
    core = [cbuild.SOURCE_DIR / n for n in (*cbuild.CORE_SOURCES, *cbuild.HEADERS)]
    return core + [BSP_DIR / n for n in (*BSP_SOURCES, *BSP_HEADERS, LINKER_SCRIPT)]


def image_hash(precision: str) -> str:
    h = hashlib.sha256()
    h.update(" ".join((*IMAGE_FLAGS, *LINK_FLAGS, *LIBS, *cbuild.precision_flags(precision))).encode())
    for path in _sources():
        h.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def missing_toolchain() -> str | None:
    """Why the image cannot be built here (the Debian package to install), or None."""
    if shutil.which(cbuild.ARM_CC) is None:
        return f"{cbuild.ARM_CC!r} is not on PATH (Debian package {CROSS_PACKAGE})"
    return None


def cached_image(precision: str) -> Path | None:
    """The cached image of a precision when its SHA-256 checks out, else None."""
    elf = cbuild.cache_dir() / f"pil-m4-{precision}-{image_hash(precision)}.elf"
    digest = elf.with_name(elf.name + ".sha256")
    if elf.is_file() and digest.is_file() and digest.read_text().strip() == cbuild.file_sha256(elf):
        return elf
    return None


def build_image(precision: str = "double", *, force: bool = False) -> Path:
    """The PIL image of a precision (from the cache when its hash checks out).

    Raises
    ------
    BuildError
        No usable cached image and no cross compiler (naming the Debian package), or a compile error or warning
        (its first line).
    """
    if not force:
        elf = cached_image(precision)
        if elf is not None:
            return elf
    elf = cbuild.cache_dir() / f"pil-m4-{precision}-{image_hash(precision)}.elf"
    why = missing_toolchain()
    if why is not None:
        raise BuildError(f"the Cortex-M4 image is not built yet (cache {str(elf.parent)!r}) and {why}")
    digest = elf.with_name(elf.name + ".sha256")
    with tempfile.TemporaryDirectory(prefix="cartpole-pil-", dir=elf.parent) as tmp:
        out = Path(tmp) / elf.name
        sources = [str(cbuild.SOURCE_DIR / n) for n in cbuild.CORE_SOURCES] + [str(BSP_DIR / n) for n in BSP_SOURCES]
        cmd = [cbuild.ARM_CC, *IMAGE_FLAGS, *cbuild.precision_flags(precision), "-I", str(cbuild.SOURCE_DIR),
               "-T", str(BSP_DIR / LINKER_SCRIPT), *LINK_FLAGS, *sources, "-o", str(out), *LIBS]
        try:
            cbuild.run_compiler(cmd, "Cortex-M4 image")
        except BuildError as exc:
            if "math.h" in str(exc) or "string.h" in str(exc) or "cannot find -l" in str(exc):
                raise BuildError(f"{exc} (Debian package {LIBC_PACKAGE})") from exc
            raise
        tmp_digest = Path(tmp) / digest.name
        tmp_digest.write_text(cbuild.file_sha256(out) + "\n")
        os.replace(out, elf)  # atomic: a concurrent builder never sees half an image
        os.replace(tmp_digest, digest)
    return elf


SHF_WRITE, SHF_ALLOC, SHT_NOBITS = 0x1, 0x2, 8


def image_sizes(elf: Path) -> ImageSizes:
    """text / data / bss as arm-none-eabi-size's Berkeley format counts them, with the stack section apart."""
    raw = Path(elf).read_bytes()
    if raw[:4] != b"\x7fELF" or raw[4] != 1 or raw[5] != 1:
        raise BuildError(f"{str(elf)!r} is not a little-endian 32-bit ELF file")
    shoff, = struct.unpack_from("<I", raw, 0x20)
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", raw, 0x2E)
    headers = [struct.unpack_from("<IIIIII", raw, shoff + i * shentsize) for i in range(shnum)]
    names_off = headers[shstrndx][4]
    text = data = bss = stack = 0
    for name_idx, kind, flags, _addr, _offset, size in headers:
        if not flags & SHF_ALLOC:
            continue
        name = raw[names_off + name_idx:raw.index(b"\0", names_off + name_idx)].decode()
        if name == ".stack":
            stack += size
        elif kind == SHT_NOBITS:
            bss += size
        elif flags & SHF_WRITE:
            data += size
        else:
            text += size
    return ImageSizes(text_bytes=text, data_bytes=data, bss_bytes=bss, stack_bytes=stack)
