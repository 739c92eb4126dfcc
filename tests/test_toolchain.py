"""The C toolchain (plant_fmu.toolchain) on its own: compiler lookup, the three output kinds (checked in the ELF
header the compiler wrote, and by running or loading the result), the first error line, the owner-only cache,
build records and atomic installs; and the builders' cache keys, rebuilt here by hand from what each is
documented to hash (so moving them onto the toolchain kept their meaning)."""
from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import sys
from pathlib import Path

import fmpy
import pytest

from controller import cbuild
from controller.errors import BuildError
from plant_fmu import build, toolchain
from plant_fmu.errors import PlantError, ToolchainError

HAVE_CC = toolchain.find_compiler() is not None
needs_cc = pytest.mark.skipif(not HAVE_CC, reason="no host C compiler")
ET_REL, ET_EXEC, ET_DYN = 1, 2, 3


def _elf_type(path: Path) -> int:
    """e_type of an ELF file, read from its header (ELF magic, then e_type at offset 16 in the file's byte
    order)."""
    head = path.read_bytes()[:18]
    assert head[:4] == b"\x7fELF", head[:4]
    return int.from_bytes(head[16:18], "little" if head[5] == 1 else "big")


@needs_cc
def test_the_three_output_kinds(tmp_path):
    src = tmp_path / "k.c"
    src.write_text("#include <stdio.h>\nint twice(int x) { return 2 * x; }\n"
                   "int main(void) { printf(\"%d\\n\", twice(21)); return 0; }\n")
    cc = toolchain.require_compiler()
    so = cc.compile([src], tmp_path / "k.so", flags=["-O1"], kind="shared", what="test")
    obj = cc.compile([src], tmp_path / "k.o", kind="object", what="test")
    exe = cc.compile([src], tmp_path / "k.elf", kind="elf", what="test")
    assert _elf_type(so) == ET_DYN and _elf_type(obj) == ET_REL and _elf_type(exe) in (ET_EXEC, ET_DYN)
    assert ctypes.CDLL(str(so)).twice(4) == 8
    assert subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout == "42\n"
    with pytest.raises(ToolchainError, match="output kind must be one of shared, object, elf, got 'hex'"):
        cc.compile([src], tmp_path / "k.hex", kind="hex")


@needs_cc
def test_a_compiler_by_path_and_with_arguments_is_the_same_kind_of_compiler(tmp_path, monkeypatch):
    """A cross compiler is named or given by path, as the host's is by $CC (which may carry arguments)."""
    path = shutil.which(toolchain.compiler_command()[0])
    assert toolchain.find_compiler(path).command == (path,)
    monkeypatch.setenv("CC", f"{path} -std=c99")
    cc = toolchain.require_compiler()
    assert cc.command == (path, "-std=c99") and path in cc.identity()
    src = tmp_path / "a.c"
    src.write_text("int f(void) { return 1; }\n")
    assert _elf_type(cc.compile([src], tmp_path / "a.o", kind="object")) == ET_REL


def test_a_missing_compiler_is_named_with_how_to_get_it(tmp_path, monkeypatch):
    with pytest.raises(ToolchainError, match=r"^no C compiler found: 'arm-none-eabi-nothing' is not on PATH "
                                             r"\(Debian package x\)$"):
        toolchain.require_compiler("arm-none-eabi-nothing", hint="Debian package x")
    monkeypatch.setenv("CC", str(tmp_path / "no-cc"))
    assert toolchain.find_compiler() is None
    with pytest.raises(ToolchainError, match=r"no-cc' is not on PATH \(install one or set \$CC\)"):
        toolchain.require_compiler()
    assert issubclass(ToolchainError, PlantError)  # one `error:` line, exit 2 (hil.errors.USER_ERRORS)


@needs_cc
def test_a_compile_error_is_its_first_error_line(tmp_path):
    src = tmp_path / "bad.c"
    src.write_text("int ok(void) { return 0; }\nint broken(void) { return undefined_name; }\n")
    with pytest.raises(ToolchainError) as info:
        toolchain.require_compiler().compile([src], tmp_path / "bad.o", kind="object", what="test code")
    message = str(info.value)
    assert message.startswith("compiling the test code failed: ") and "bad.c:2:" in message
    assert "error: " in message and "undefined_name" in message and "\n" not in message


def test_first_error_prefers_an_error_line():
    out = "a.c: In function 'f':\na.c:3:1: warning: unused\na.c:4:2: error: expected ';'\nnote: x\n"
    assert toolchain.first_error(out, 1) == "a.c:4:2: error: expected ';'"
    assert toolchain.first_error("ld: cannot find -lfoo\n", 1) == "ld: cannot find -lfoo"
    assert toolchain.first_error("", 4) == "exit code 4"


def test_install_is_atomic_and_a_changed_file_is_not_verified(tmp_path):
    cache = tmp_path / "cache"
    cache.mkdir()
    built = tmp_path / "work" / "lib.so"
    built.parent.mkdir()
    built.write_bytes(b"\x7fELF pretend library")
    target = toolchain.install(built, cache / "lib-0123.so", {"compiler": "cc 12", "flags": ["-O2"]})
    assert sorted(p.name for p in cache.iterdir()) == ["lib-0123.json", "lib-0123.so"]  # no temporary left
    assert not built.exists()
    record = toolchain.verified(target)
    assert record == {"sha256": hashlib.sha256(b"\x7fELF pretend library").hexdigest(), "compiler": "cc 12",
                      "flags": ["-O2"]}
    target.write_bytes(b"\x7fELF another library")
    assert toolchain.verified(target) is None
    (cache / "lib-0123.json").write_text("not json")
    assert toolchain.build_record(target) == {} and toolchain.verified(target) is None
    assert toolchain.verified(cache / "absent.so") is None


def test_a_cache_folder_others_may_write_is_refused(monkeypatch, tmp_path):
    shared = tmp_path / "cache"
    shared.mkdir()
    shared.chmod(0o777)
    monkeypatch.setenv("CARTPOLE_HIL_CACHE", str(shared))
    with pytest.raises(ToolchainError, match="writable by its group or by others"):
        toolchain.cache_dir(create=True)
    with pytest.raises(BuildError, match="writable by its group or by others"):
        cbuild.build_library("double")
    assert not list(shared.iterdir())
    fresh = tmp_path / "fresh" / "cache"
    monkeypatch.setenv("CARTPOLE_HIL_CACHE", str(fresh))
    assert toolchain.cache_dir(create=True) == fresh and fresh.stat().st_mode & 0o777 == 0o700


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() != 0, reason="needs root to give a folder away")
def test_a_cache_folder_of_another_user_is_never_loaded_from(monkeypatch, tmp_path):
    """The shared libraries of the cache are loaded into the process: a folder another user owns is refused."""
    foreign = tmp_path / "cache"
    foreign.mkdir(mode=0o700)
    os.chown(foreign, 1, 1)
    monkeypatch.setenv("CARTPOLE_HIL_CACHE", str(foreign))
    with pytest.raises(BuildError, match="belongs to another user"):
        cbuild.build_library("double")
    assert not list(foreign.iterdir())


def _named(h, paths):
    for p in paths:
        h.update(p.name.encode() + b"\0" + p.read_bytes() + b"\0")


def test_the_fmu_key_hashes_what_it_always_did():
    """sha256 of "platform NUL flags NUL", then each source, modelDescription.xml and the three FMI headers as
    name NUL bytes NUL; its first 16 hex digits (docs/build.md)."""
    inc = Path(fmpy.__file__).resolve().parent / "c-code"
    h = hashlib.sha256(f"{fmpy.platform}\0{' '.join(build.CFLAGS)}\0".encode())
    src = build.PACKAGE_DIR / "c"
    _named(h, [*sorted(src.glob("*.c")), *sorted(src.glob("*.h")), build.PACKAGE_DIR / "modelDescription.xml",
               *(inc / n for n in ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h"))])
    assert build.source_key() == h.hexdigest()[:16]


@pytest.mark.parametrize("precision", cbuild.PRECISIONS)
def test_the_c_firmware_key_hashes_what_it_always_did(precision):
    flags = [*cbuild.HOST_FLAGS, *(() if precision == "double" else ("-DFW_FLOAT=float",))]
    h = hashlib.sha256(" ".join(flags).encode() + f"{sys.platform} {platform.machine()}".encode())
    _named(h, [cbuild.SOURCE_DIR / "cfw.c", cbuild.SOURCE_DIR / "cfw.h"])
    assert cbuild.source_hash(precision) == h.hexdigest()[:16]
