"""`cartpole-hil bench controller`: us per firmware tick for each law x observer, and the design's wall time.

Each tick is measured three ways in one run: the Python firmware, the C firmware through its ctypes wrapper
(controller.cfirmware, what the rig runs with controller.firmware = "c") and the C firmware bare, in a C loop
(controller/c/bench/cfw_bench.c, compiled with the core at bench time), with the ratios between them.
"""
from __future__ import annotations

import argparse
import ctypes
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bus.codec import EncoderTx, FrameLayout
from controller import cbuild
from controller.cfirmware import CFirmware, Library, make_params
from controller.design import DesignConfig, cached_design, design
from controller.firmware import Firmware
from controller.laws import LAWS, OBSERVERS

TARGET_US = 10.0  # integrated + hoicd


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--ticks", type=int, default=20000, help="ticks per law x observer (default 20000)")
    parser.add_argument("--repeat", type=int, default=3, help="best of N runs (default 3)")


def _tick_us(make, frames, enc_id: int, repeat: int) -> tuple[float, float]:
    """(us per receive + tick, us per receive alone), best of `repeat`, frames fed at the 1 ms period."""
    best_total = best_rx = float("inf")
    n = len(frames)
    for _ in range(repeat):
        fw = make()
        t0 = time.perf_counter()
        for k in range(n):
            t = k * 1e-3
            fw.receive(enc_id, frames[k], t)
            fw.tick(t)
        best_total = min(best_total, (time.perf_counter() - t0) / n)
        fw = make()
        t0 = time.perf_counter()
        for k in range(n):
            fw.receive(enc_id, frames[k], k * 1e-3)
        best_rx = min(best_rx, (time.perf_counter() - t0) / n)
    return best_total * 1e6, best_rx * 1e6


def _bare_c():
    """The bench harness library (the core and cfw_bench.c), built into the cache at first use."""
    harness = cbuild.SOURCE_DIR / "bench" / "cfw_bench.c"
    lib = Library(Path(cbuild.build_library("double", name="cfw-bench", extra_sources=(harness,))), "double")
    fn = lib.dll.cfw_bench
    fn.argtypes = [ctypes.POINTER(lib.types["Params"]), ctypes.c_char_p, ctypes.c_uint32, ctypes.c_uint32,
                   ctypes.c_uint32, ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_double)]
    fn.restype = ctypes.c_int
    return lib, fn


def _bare_tick_us(harness, gains, law: str, observer: str, layout, frames, repeat: int) -> tuple[float, float]:
    """(us per receive + tick, us per receive alone) in the C loop, best of `repeat`."""
    lib, fn = harness
    params = make_params(lib, gains, law=law, observer=observer, period_s=1e-3, layout=layout, u_max=100.0,
                         timeout_s=0.02, rearm_frames=10, status_period_s=0.1, observer_init="zero",
                         x_hoicd=observer != "none")
    total, rx = ctypes.c_double(), ctypes.c_double()
    blob = b"".join(frames)
    rc = fn(ctypes.byref(params), blob, layout.encoder_dlc, len(frames), repeat, ctypes.byref(total),
            ctypes.byref(rx))
    if rc != 0:
        raise RuntimeError(f"the C bench harness refused its parameters ({rc})")
    return total.value * 1e6, rx.value * 1e6


def run(args: argparse.Namespace) -> int:
    layout = FrameLayout.load()
    tx = EncoderTx(layout)
    frames = [tx.pack(0.3 * math.sin(2e-3 * k), 0.1 * math.sin(1e-3 * k)) for k in range(args.ticks)]
    t0 = time.perf_counter()
    gains = design()
    warm = time.perf_counter() - t0
    harness = _bare_c()
    print(f"firmware tick, {args.ticks} ticks, best of {args.repeat} (tick = receive+tick - receive); "
          f"Python, C through ctypes (the rig's), C bare (a C loop):")
    print(f"{'law':<11}{'observer':<9}{'py us':>8}{'rx us':>7}{'x lqr/none':>11}{'ctypes us':>10}{'rx us':>7}"
          f"{'bare us':>9}{'rx us':>7}{'py/ctypes':>10}{'py/bare':>9}")
    base = None
    result = {}
    for law in LAWS:
        for observer in OBSERVERS:
            total, rx = _tick_us(lambda: Firmware(gains, law=law, observer=observer, clock=lambda: 0.0), frames,
                                 layout.encoder_id, args.repeat)
            c_total, c_rx = _tick_us(lambda: CFirmware(gains, law=law, observer=observer, clock=lambda: 0.0),
                                     frames, layout.encoder_id, args.repeat)
            b_total, b_rx = _bare_tick_us(harness, gains, law, observer, layout, frames, args.repeat)
            tick, c_tick, b_tick = total - rx, c_total - c_rx, b_total - b_rx
            base = base or tick
            result[(law, observer)] = tick
            print(f"{law:<11}{observer:<9}{tick:8.2f}{rx:7.2f}{tick / base:11.2f}{c_tick:10.3f}{c_rx:7.3f}"
                  f"{b_tick:9.4f}{b_rx:7.4f}{tick / c_tick:10.1f}{tick / b_tick:9.0f}")
    ih = result[("integrated", "hoicd")]
    print(f"integrated + hoicd: {ih:.2f} us per tick (target <= {TARGET_US:g} us): "
          f"{'met' if ih <= TARGET_US else 'NOT met'}")
    code = "import time; t=time.perf_counter(); from controller.design import design; design(); " \
           "print(time.perf_counter()-t)"
    cold = float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                check=True).stdout.strip())
    with tempfile.TemporaryDirectory() as tmp:
        old = os.environ.get("CARTPOLE_HIL_CACHE")
        os.environ["CARTPOLE_HIL_CACHE"] = tmp
        try:
            cached_design(DesignConfig())
            t0 = time.perf_counter()
            cached_design(DesignConfig())
            hit = time.perf_counter() - t0
        finally:
            if old is None:
                del os.environ["CARTPOLE_HIL_CACHE"]
            else:
                os.environ["CARTPOLE_HIL_CACHE"] = old
    print(f"design: cold (new process, imports included) {cold:.3f} s, in process {warm:.3f} s, "
          f"cached {hit * 1e3:.2f} ms (cold/cached x{cold / hit:.0f})")
    return 0
