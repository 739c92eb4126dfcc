"""`cartpole-hil view DIR --web` in a real headless browser: Chromium (Debian's, with its chromium-driver)
driven by Selenium, rendering with SwiftShader. The dashboard takes about 25 s to draw on an idle 2-core
machine (minutes on a busy one), so the test is slow. Set CARTPOLE_HIL_SCREENSHOT to keep the screenshot."""
from __future__ import annotations

import io
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.parse
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest
import rerun as rr

from hil.cli.view import free_port, start_web, stop
from hil.outputs.recorder import LATENCY, SERIES
from hil.rig.master import run_scenario
from hil.rig.scenario import load_scenario

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
LOAD_TIMEOUT_S = 360.0  # the busy CI machine; the page normally draws in 25 s


def browser_test(f):
    """Slow, and skipped without Chromium and its driver."""
    f = pytest.mark.timeout(900)(f)
    f = pytest.mark.skipif(CHROMIUM is None or CHROMEDRIVER is None,
                           reason="needs Chromium and chromium-driver (Debian: apt-get install chromium "
                                  "chromium-driver)")(f)
    return pytest.mark.slow(f)


STATE = next(s for s in SERIES if s.entity == "/firmware/state")


def _color_mask(img: np.ndarray, color: tuple[int, int, int]) -> np.ndarray:
    """Pixels drawn in ``color`` over the white plot background, anti-aliased ones included: on the segment from
    white to the colour, at least 30% of the way, within 20 levels of it."""
    white = np.array([255.0, 255.0, 255.0])
    towards = white - np.array(color, dtype=float)
    off = white - img[..., :3].astype(float)
    a = off @ towards / (towards @ towards)
    residual = np.linalg.norm(off - a[..., None] * towards, axis=-1)
    return (a > 0.3) & (a < 1.2) & (residual < 20)


def longest_run(mask: np.ndarray) -> int:
    """The longest horizontal run of True pixels in any row of ``mask``, a line drawn across two pixel rows
    counted as one (each row is merged with the one below)."""
    merged = mask[:-1] | mask[1:]
    best = 0
    for row in merged:
        padded = np.concatenate(([0], row.astype(np.int8), [0]))
        edges = np.flatnonzero(np.diff(padded))
        if edges.size:
            best = max(best, int(np.max(edges[1::2] - edges[::2])))
    return best


def recording_drawn(png: bytes) -> bool:
    """Whether the screenshot shows this run's data: the firmware state, 1 (RUN) over the whole run, is a long
    horizontal line in its series colour (neither the loading page nor an empty viewer draws one), and the
    per-frame latency points are there by the thousand pixels."""
    img = (mpimg.imread(io.BytesIO(png), format="png") * 255).astype(np.uint8)
    return longest_run(_color_mask(img, STATE.color)) > 200 and int(_color_mask(img, LATENCY.color).sum()) > 1000


@pytest.fixture(scope="module")
def run_dir(fmu_path, tmp_path_factory):
    out = tmp_path_factory.mktemp("web-run")
    run_scenario(load_scenario(None, ["run.progress=false"]), out, fmu_path=fmu_path)
    return out


def _driver():
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in ("--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--disable-background-networking", "--disable-dev-shm-usage", "--disable-extensions",
                 "--no-first-run", "--window-size=1600,1000"):
        opts.add_argument(flag)
    return webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)


def _screenshot(driver) -> bytes | None:
    """A PNG of the page, or None when the renderer is too busy to answer (SwiftShader on a loaded machine)."""
    from selenium.common.exceptions import TimeoutException

    try:
        return driver.get_screenshot_as_png()
    except TimeoutException:
        return None


def _listening(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.5)
        return s.connect_ex(("127.0.0.1", port)) == 0


@browser_test
def test_view_web_serves_the_dashboard_to_a_real_browser(run_dir, tmp_path):
    port = free_port()
    cli = subprocess.Popen([sys.executable, "-m", "hil.cli", "view", str(run_dir), "--web", "--port", str(port)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    driver = None
    try:
        line = cli.stdout.readline()  # printed once the page is served
        assert line.startswith("serving the rerun web viewer: open http://127.0.0.1:"), line + cli.stderr.read()
        url = line.split("open ", 1)[1].strip()
        parts = urllib.parse.urlsplit(url)
        assert parts.port == port
        grpc = urllib.parse.urlsplit(urllib.parse.parse_qs(parts.query)["url"][0])
        assert grpc.scheme == "rerun+http" and grpc.path == "/proxy" and _listening(grpc.port)

        driver = _driver()
        driver.get(url)
        first = _screenshot(driver)  # the loading page (or, on a fast machine, the dashboard)
        deadline = time.monotonic() + LOAD_TIMEOUT_S
        shot = first
        while shot is None or not recording_drawn(shot):
            assert time.monotonic() < deadline, f"the dashboard did not draw the recording (see {tmp_path})"
            time.sleep(3)
            shot = _screenshot(driver)
            if shot is not None:
                (tmp_path / "last.png").write_bytes(shot)
        time.sleep(3)  # let the last views finish drawing
        shot = _screenshot(driver) or shot
        (tmp_path / "dashboard.png").write_bytes(shot)
        if os.environ.get("CARTPOLE_HIL_SCREENSHOT"):
            Path(os.environ["CARTPOLE_HIL_SCREENSHOT"]).write_bytes(shot)
        assert recording_drawn(shot) and shot != first
    finally:
        if driver is not None:
            driver.quit()
        cli.send_signal(signal.SIGINT)  # Ctrl-C
        try:
            code = cli.wait(timeout=30)
        except subprocess.TimeoutExpired:
            cli.kill()
            raise
    assert code == 130 and "stopped" in cli.stderr.read()  # Ctrl-C's exit status, as for every command
    assert not _listening(port)  # the viewer went with it


@browser_test
def test_the_detector_sees_no_recording_in_an_empty_viewer(tmp_path):
    """The check above fails when the recording does not load: the same viewer with no recording."""
    empty = tmp_path / "empty.rrd"
    rec = rr.RecordingStream("cartpole-hil", recording_id="empty")
    rec.save(str(empty))
    rec.flush()
    proc, url = start_web([empty], free_port())
    driver = _driver()
    try:
        driver.get(url)
        time.sleep(40)
        shot = None
        while shot is None:
            shot = _screenshot(driver)
        (tmp_path / "empty.png").write_bytes(shot)
        assert not recording_drawn(shot)
    finally:
        driver.quit()
        stop(proc)


def _view(*args, env=None):
    return subprocess.run([sys.executable, "-m", "hil.cli", "view", *args], capture_output=True, text=True,
                          timeout=60, env=env)


def test_without_a_display_view_suggests_web(tmp_path):
    rrd = tmp_path / "r.rrd"
    rec = rr.RecordingStream("cartpole-hil", recording_id="r")
    rec.save(str(rrd))
    rec.flush()
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    res = _view(str(rrd), env=env)
    assert res.returncode == 2 and res.stderr.startswith("error: no display") and "--web" in res.stderr
    assert len(res.stderr.splitlines()) == 1
    res = _view(str(rrd), "--port", "9999", env=env)
    assert res.returncode == 2 and res.stderr.startswith("error: --port 9999 is the web viewer's port: add --web")
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        res = _view(str(rrd), "--web", "--port", str(port), env=env)
    assert res.returncode == 2 and res.stderr == f"error: --port {port}: the port is in use on 127.0.0.1 " \
                                                 f"(choose another with --port N)\n"
