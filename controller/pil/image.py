"""The processor-in-the-loop image: the C firmware core with the mps2-an386 board support (controller/c/bsp/),
cross-compiled for the Cortex-M4F into an ELF file by the project's toolchain (plant_fmu.toolchain, output kind
"elf"), cached and verified like the host library (controller.cbuild).

The cache key is a hash of the sources, the flags and the precision; beside each image its build record
(``<stem>.json``) keeps its SHA-256, and an image whose bytes do not match is rebuilt (or refused where there is
no cross compiler), never run. ``image_sizes`` reads text, data, bss and the stack from the ELF's section headers (as ``arm-none-eabi-size``
counts them, the stack section apart).
"""
from __future__ import annotations

import shutil
import struct
import tempfile
from dataclasses import dataclass
from pathlib import Path

from controller import cbuild
from controller.errors import BuildError
from plant_fmu import toolchain
from plant_fmu.errors import ToolchainError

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
    flags = " ".join((*IMAGE_FLAGS, *LINK_FLAGS, *LIBS, *cbuild.precision_flags(precision)))
    return toolchain.cache_key(flags, _sources())


def missing_toolchain() -> str | None:
    """Why the image cannot be built here (the Debian package to install), or None."""
    if shutil.which(cbuild.ARM_CC) is None:
        return f"{cbuild.ARM_CC!r} is not on PATH (Debian package {CROSS_PACKAGE})"
    return None


def _image_path(precision: str) -> Path:
    return cbuild.cache_dir() / f"pil-m4-{precision}-{image_hash(precision)}.elf"


def cached_image(precision: str) -> Path | None:
    """The cached image of a precision when its SHA-256 checks out, else None."""
    elf = _image_path(precision)
    return elf if toolchain.verified(elf) else None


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
    elf = _image_path(precision)
    why = missing_toolchain()
    if why is not None:
        raise BuildError(f"the Cortex-M4 image is not built yet (cache {str(elf.parent)!r}) and {why}")
    flags = [*IMAGE_FLAGS, *cbuild.precision_flags(precision), "-T", str(BSP_DIR / LINKER_SCRIPT), *LINK_FLAGS]
    sources = [cbuild.SOURCE_DIR / n for n in cbuild.CORE_SOURCES] + [BSP_DIR / n for n in BSP_SOURCES]
    try:
        cc = toolchain.require_compiler(cbuild.ARM_CC, hint=f"Debian package {CROSS_PACKAGE}")
        with tempfile.TemporaryDirectory(prefix="cartpole-pil-", dir=elf.parent) as tmp:
            out = cc.compile(sources, Path(tmp) / elf.name, flags=flags, includes=[cbuild.SOURCE_DIR], libs=LIBS,
                             kind="elf", what="Cortex-M4 image")
            # atomic: a concurrent builder never sees half an image
            toolchain.install(out, elf, {"compiler": cc.identity(), "flags": [*flags, *LIBS], "platform": CPU})
    except ToolchainError as exc:
        if "math.h" in str(exc) or "string.h" in str(exc) or "cannot find -l" in str(exc):
            raise BuildError(f"{exc} (Debian package {LIBC_PACKAGE})") from exc
        raise BuildError(str(exc)) from exc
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
