"""The FMU archive, its model description and the builder (cache, compiler errors, CLI)."""
from __future__ import annotations

import hashlib
import shutil
import stat
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest

from plant_fmu import build
from plant_fmu.errors import FmuError

VARIABLES = {"m_p": "kg", "m_c": "kg", "l": "m", "g": "m/s2", "b_cart": "N.s/m", "b_pivot": "N.m.s/rad",
             "x0": "m", "x_dot0": "m/s", "phi0": "rad", "phi_dot0": "rad/s", "u": "N", "d": "N", "x": "m",
             "x_dot": "m/s", "phi": "rad", "phi_dot": "rad/s", "track_limit": "m", "max_step": "s"}


def test_validate_fmu_reports_no_problem(fmu_path: Path) -> None:
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(fmu_path)) == []


def test_model_description_declares_both_interfaces_and_documents_variables(fmu_path: Path) -> None:
    from fmpy import read_model_description

    md = read_model_description(str(fmu_path))
    assert md.fmiVersion == "2.0"
    assert md.coSimulation.modelIdentifier == md.modelExchange.modelIdentifier == "CartPole"
    assert md.coSimulation.canGetAndSetFMUstate and md.modelExchange.canGetAndSetFMUstate
    assert md.coSimulation.canHandleVariableCommunicationStepSize
    by_name = {v.name: v for v in md.modelVariables}
    for name, unit in VARIABLES.items():
        assert by_name[name].unit == unit, name
        assert by_name[name].description, name
    assert {v.name for v in md.modelVariables if v.causality == "input"} == {"u", "d"}
    assert [by_name[n].causality for n in ("x", "x_dot", "phi", "phi_dot", "at_stop")] == ["output"] * 5
    assert [float(by_name[n].start) for n in ("m_p", "m_c", "l", "g", "b_cart", "b_pivot")] == [
        0.2, 1.0, 1.0, 9.81, 0.0, 0.0]
    assert [d.variable.name for d in md.derivatives] == ["der(x)", "der(x_dot)", "der(phi)", "der(phi_dot)"]
    assert md.numberOfEventIndicators == 2


def test_archive_holds_sources_and_binary_and_exports_only_fmi2_symbols(fmu_path: Path, tmp_path: Path) -> None:
    with zipfile.ZipFile(fmu_path) as zf:
        names = set(zf.namelist())
        zf.extract("binaries/linux64/CartPole.so", tmp_path)
    assert {"modelDescription.xml", "sources/fmi2_framework.c", "sources/cartpole.c", "sources/model.h",
            "binaries/linux64/CartPole.so"} <= names
    if not shutil.which("nm"):
        pytest.skip("nm not available")
    out = subprocess.run(["nm", "-D", "--defined-only", str(tmp_path / "binaries/linux64/CartPole.so")],
                         capture_output=True, text=True, check=True).stdout
    symbols = [line.split()[-1] for line in out.splitlines() if line.split()[1] in "TtDdBbRr"]
    assert symbols and all(s.startswith("fmi2") for s in symbols), symbols
    assert "fmi2DoStep" in symbols and "fmi2GetDerivatives" in symbols and len(symbols) == 44


def test_cache_hit_force_and_out(monkeypatch: pytest.MonkeyPatch, tmp_path: Path, fmu_path: Path) -> None:
    monkeypatch.setenv("CARTPOLE_HIL_CACHE", str(fmu_path.parent))
    before = fmu_path.stat().st_mtime_ns
    assert build.build_fmu() == fmu_path and fmu_path.stat().st_mtime_ns == before  # cached: not rebuilt
    copied = build.build_fmu(tmp_path)
    assert copied == (tmp_path / "CartPole.fmu").resolve() and copied.read_bytes() == fmu_path.read_bytes()
    other = tmp_path / "fresh"
    monkeypatch.setenv("CARTPOLE_HIL_CACHE", str(other))
    first = build.build_fmu()
    mtime = first.stat().st_mtime_ns
    assert build.build_fmu(force=True) == first and first.stat().st_mtime_ns >= mtime
    assert first.parent == other


def test_no_compiler_is_one_line_error(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("CC", "/nonexistent/cc")
    monkeypatch.setenv("CARTPOLE_HIL_CACHE", str(tmp_path))
    with pytest.raises(FmuError, match=r"^no C compiler found: '/nonexistent/cc'"):
        build.build_fmu()


def test_compile_error_reports_first_error_line(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    src = tmp_path / "c"
    shutil.copytree(build.SOURCE_DIR, src)
    (src / "cartpole.c").write_text((src / "cartpole.c").read_text() + "\nstatic int unused_fn(void) { return 0; }\n")
    monkeypatch.setattr(build, "SOURCE_DIR", src)
    monkeypatch.setenv("CARTPOLE_HIL_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("CARTPOLE_HIL_STRICT", "1")
    with pytest.raises(FmuError, match=r"compiling the FMU failed: .*cartpole.c.*unused_fn"):
        build.build_fmu()  # -Werror (tests and CI) turns the unused-function warning into the error
    # a user's build only warns: the same sources build
    monkeypatch.setenv("CARTPOLE_HIL_STRICT", "0")
    assert zipfile.ZipFile(build.build_fmu()).testzip() is None


def test_cached_fmu_is_used_without_a_compiler_and_checked_against_its_record(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path, fmu_path: Path) -> None:
    cache = tmp_path / "cache"
    cache.mkdir(mode=0o700)
    cached = cache / fmu_path.name
    shutil.copyfile(fmu_path, cached)
    shutil.copyfile(fmu_path.with_suffix(".json"), cached.with_suffix(".json"))
    monkeypatch.setenv("CARTPOLE_HIL_CACHE", str(cache))
    monkeypatch.setenv("CC", "/nonexistent/cc")
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))  # no cc anywhere
    assert build.build_fmu() == cached  # no compiler needed for a verified cached FMU
    record = build.build_record(cached)
    assert record["sha256"] == hashlib.sha256(cached.read_bytes()).hexdigest() and "cc" in record["compiler"]
    # one flipped byte: the FMU no longer matches its record, is not used, and cannot be rebuilt here
    data = bytearray(cached.read_bytes())
    data[len(data) // 2] ^= 0xFF
    cached.write_bytes(bytes(data))
    with pytest.raises(FmuError, match=r"cached FMU .* does not match its build record .*no C compiler"):
        build.build_fmu()
    # with a compiler it is rebuilt, and then matches again
    monkeypatch.undo()
    monkeypatch.setenv("CARTPOLE_HIL_CACHE", str(cache))
    assert build.build_fmu().read_bytes() == fmu_path.read_bytes()


def test_two_builds_give_a_byte_identical_fmu_in_an_owner_only_cache(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path, fmu_path: Path) -> None:
    monkeypatch.setenv("CARTPOLE_HIL_CACHE", str(tmp_path / "a" / "cache"))
    first = build.build_fmu()
    assert stat.S_IMODE(first.parent.stat().st_mode) == 0o700
    assert first.read_bytes() == fmu_path.read_bytes()  # a different folder, another time: the same bytes
    with zipfile.ZipFile(first) as zf:
        assert {i.date_time for i in zf.infolist()} == {(1980, 1, 1, 0, 0, 0)}
        assert zf.namelist()[0] == "modelDescription.xml"


def test_fmpy_compiles_the_source_fmu_into_a_binary_that_simulates_identically(
        fmu_path: Path, tmp_path: Path) -> None:
    from fmpy import simulate_fmu
    from fmpy.build import build_platform_binary

    if not shutil.which("cmake"):
        pytest.skip("FMPy's compile step needs cmake, which is not installed")
    unzipped = tmp_path / "source-fmu"
    with zipfile.ZipFile(fmu_path) as zf:
        zf.extractall(unzipped)
    shutil.rmtree(unzipped / "binaries")  # a source-only FMU
    (tmp_path / "build").mkdir()
    build_platform_binary(unzipped, build_dir=tmp_path / "build")
    assert (unzipped / "binaries" / "linux64" / "CartPole.so").is_file()
    kwargs = dict(stop_time=2.0, output_interval=1e-3, start_values={"phi0": 0.4, "track_limit": 0.05},
                  output=["x", "x_dot", "phi", "phi_dot"])
    ours = simulate_fmu(str(fmu_path), **kwargs)
    rebuilt = simulate_fmu(str(unzipped), **kwargs)
    for name in kwargs["output"]:
        assert np.allclose(rebuilt[name], ours[name], rtol=0, atol=1e-12), name
    assert np.abs(ours["x"]).max() == pytest.approx(0.05)  # the run reaches the end stop


def test_cli_prints_path_last_and_errors_exit_2(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture,
                                                fmu_path: Path, tmp_path: Path) -> None:
    from hil.cli.main import main

    monkeypatch.setenv("CARTPOLE_HIL_CACHE", str(fmu_path.parent))
    assert main(["build-fmu", "--out", str(tmp_path / "x.fmu")]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1] == str((tmp_path / "x.fmu").resolve())
    monkeypatch.setenv("CC", "no-such-compiler-xyz")
    assert main(["build-fmu", "--force"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: no C compiler found")


def test_simulate_command_prints_final_state(capsys: pytest.CaptureFixture, fmu_path: Path) -> None:
    from hil.cli.main import main

    assert main(["simulate", "--fmu", str(fmu_path), "--phi0", "0.3", "--duration", "0.5"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert out[-1].startswith("final (cs, t = 0.5 s): x = ")
    assert main(["simulate", "--fmu", str(fmu_path), "--duration", "-1"]) == 2
    assert capsys.readouterr().err.strip() == "error: --duration = -1.0 must be a finite number > 0"


def test_archive_sources_rebuild_on_their_own(fmu_path: Path, tmp_path: Path) -> None:
    from fmpy import read_model_description

    md = read_model_description(str(fmu_path))
    with zipfile.ZipFile(fmu_path) as zf:
        zf.extractall(tmp_path)
    (config,) = md.buildConfigurations  # from the SourceFiles elements
    sources = [str(tmp_path / "sources" / f) for s in config.sourceFileSets for f in s.sourceFiles]
    assert sorted(Path(s).name for s in sources) == ["cartpole.c", "fmi2_framework.c"]
    include = Path(build._fmi_include_dir())
    cc = shutil.which("cc") or pytest.skip("no C compiler")
    subprocess.run([cc, *build.CFLAGS, "-I", str(include), *sources, "-o", str(tmp_path / "rebuilt.so"), "-lm"],
                   check=True, capture_output=True)
    assert (tmp_path / "rebuilt.so").stat().st_size > 0
