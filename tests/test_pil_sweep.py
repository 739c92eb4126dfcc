"""Processor-in-the-loop in a sweep: a grid over controller.firmware runs the Cortex-M4F target in QEMU on a Dask
worker like any other run; its row equals the host C firmware's row (the same code, the same double arithmetic:
a lockstep PIL run is deterministic) and adds the target's columns."""
from __future__ import annotations

import math
import shutil

import pytest

from controller.pil import image
from controller.pil.target import QEMU
from hil.batch.spec import load_spec
from hil.batch.sweep import run_sweep

pytestmark = pytest.mark.skipif(
    shutil.which(QEMU) is None or image.missing_toolchain() is not None,
    reason="needs qemu-system-arm and gcc-arm-none-eabi with libnewlib-arm-none-eabi (Debian packages)")
# wall-clock figures and the target's own columns differ between the two rows by nature
DIFFER = ("wall_time_s", "task_time_s", "real_time_factor", "setup_time_s", "hash", "run", "controller.firmware")


@pytest.mark.slow  # a Dask worker and a QEMU target
def test_a_sweep_over_the_firmware_runs_the_target_and_matches_the_host_build(tmp_path):
    spec = tmp_path / "spec.toml"
    spec.write_text('seeds = 1\n[set]\n"run.duration_s" = 0.5\n[grid]\n"controller.firmware" = ["c", "qemu-m4"]\n')
    res = run_sweep(load_spec(spec), tmp_path / "out", workers=1, progress=False)
    assert res.failed == 0
    host, target = sorted(res.table.to_pylist(), key=lambda r: r["controller.firmware"] != "c")
    assert target["controller.firmware"] == "qemu-m4" and target["target.board"] == "mps2-an386"
    assert host["target.board"] is None
    same = [k for k in host if not k.startswith(("target.", "sil_difference", "provenance", "realtime"))
            and k not in DIFFER]
    assert len(same) > 30
    for k in same:
        a, b = host[k], target[k]
        assert a == b or (isinstance(a, float) and math.isnan(a) and math.isnan(b)), k
