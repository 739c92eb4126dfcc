"""`cartpole-hil view DIR [--web [--port N]]`: open a run's recording (with its blueprint) in the rerun viewer.

The native viewer needs a display; ``--web`` serves rerun's web viewer on localhost instead (a server, CI or an
SSH session: forward the port, open the printed URL) until Ctrl-C. :func:`serve_web` is shared with
``cartpole-hil compare``, which opens several recordings in one viewer.
"""
from __future__ import annotations

import argparse
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.parse
from pathlib import Path
from typing import Sequence

from hil.errors import ConfigError

DEFAULT_WEB_PORT = 9090
START_TIMEOUT_S = 60.0  # the web viewer's HTTP port must answer within this long


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("path", type=Path, help="a run folder (with recording.rrd) or an .rrd file")
    add_viewer_arguments(p)


def add_viewer_arguments(p: argparse.ArgumentParser) -> None:
    """--web, --port and --print-command (also used by ``compare``)."""
    p.add_argument("--web", action="store_true",
                   help="serve rerun's web viewer on localhost and print its URL (no display needed); Ctrl-C stops")
    p.add_argument("--port", type=int, default=None, metavar="N",
                   help=f"with --web: the web viewer's HTTP port on 127.0.0.1 (default {DEFAULT_WEB_PORT})")
    p.add_argument("--print-command", action="store_true", help="print the viewer command instead of running it")


def recording_path(path: Path) -> Path:
    """The .rrd of a run folder or an .rrd file itself."""
    rrd = path / "recording.rrd" if path.is_dir() else path
    if not rrd.is_file():
        raise ConfigError(f"no recording at '{rrd}' (give a run folder or an .rrd file)")
    return rrd


def rerun_executable() -> list[str]:
    exe = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    return [exe] if Path(exe).exists() else [sys.executable, "-m", "rerun"]


def viewer_command(path: Path) -> list[str]:
    """The native viewer's command for one run folder or .rrd file."""
    return [*rerun_executable(), str(recording_path(path))]


def web_command(rrds: Sequence[Path], web_port: int, grpc_port: int) -> list[str]:
    """rerun serving its web viewer on 127.0.0.1:web_port and the recordings on gRPC port grpc_port."""
    return [*rerun_executable(), "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web_port),
            "--port", str(grpc_port), *(str(r) for r in rrds)]


def web_url(web_port: int, grpc_port: int) -> str:
    """The page to open: the web viewer, told where its recordings are served."""
    source = urllib.parse.quote(f"rerun+http://localhost:{grpc_port}/proxy", safe="")
    return f"http://127.0.0.1:{web_port}/?url={source}"


def has_display() -> bool:
    """Whether a native window can open: on Linux and the BSDs an X11 or Wayland display must be set."""
    if sys.platform == "darwin" or sys.platform.startswith("win"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def check_port(port: int) -> int:
    if isinstance(port, bool) or not 1 <= port <= 65535:
        raise ConfigError(f"--port must be a TCP port 1..65535, got {port!r}")
    if not _port_free(port):
        raise ConfigError(f"--port {port}: the port is in use on 127.0.0.1 (choose another with --port N)")
    return port


def free_port(avoid: int = 0) -> int:
    """A TCP port that nothing listens on right now (asked from the kernel)."""
    while True:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port != avoid:
            return port


def _port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _wait_listening(proc: subprocess.Popen, port: int, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise ConfigError(f"the web viewer (rerun) exited with code {proc.returncode} before serving "
                              f"port {port}")
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.settimeout(0.5)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise ConfigError(f"the web viewer (rerun) did not serve port {port} within {START_TIMEOUT_S:.0f} s")


def stop(proc: subprocess.Popen, timeout_s: float = 5.0) -> None:
    """End the viewer and its children: SIGTERM to its process group, SIGKILL to what is left after
    ``timeout_s``. The wheel's ``rerun`` script runs the viewer binary as a child, which a signal to the script
    alone would leave running."""
    if not hasattr(os, "killpg"):
        proc.terminate()
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        return
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            break
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            proc.poll()  # reap the script once it exits
            try:
                os.killpg(proc.pid, 0)
            except ProcessLookupError:
                proc.wait()
                return
            time.sleep(0.05)
    proc.wait()


def start_web(rrds: Sequence[Path], web_port: int = DEFAULT_WEB_PORT) -> tuple[subprocess.Popen, str]:
    """Start rerun's web viewer for ``rrds``; returns the process once the page is served, and its URL."""
    check_port(web_port)
    grpc_port = free_port(avoid=web_port)
    proc = subprocess.Popen(web_command(rrds, web_port, grpc_port), stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=hasattr(os, "killpg"))  # its own group: stop() ends all of it
    try:
        _wait_listening(proc, web_port, START_TIMEOUT_S)
        _wait_listening(proc, grpc_port, START_TIMEOUT_S)
    except BaseException:
        stop(proc)
        raise
    return proc, web_url(web_port, grpc_port)


def serve_web(rrds: Sequence[Path], web_port: int = DEFAULT_WEB_PORT) -> int:
    """Serve the web viewer until Ctrl-C (or until rerun exits); 0 when stopped with Ctrl-C (the CLI then
    exits with the signal's status, hil.rig.signals)."""
    proc, url = start_web(rrds, web_port)
    print(f"serving the rerun web viewer: open {url}", flush=True)
    print("press Ctrl-C to stop", flush=True)
    try:
        code = proc.wait()
    except KeyboardInterrupt:
        stop(proc)
        print("stopped", file=sys.stderr)
        return 0
    return code


def open_viewer(rrds: Sequence[Path], *, web: bool, port: int | None, print_command: bool) -> int:
    """Open ``rrds`` in one viewer: natively, or served to a browser with ``web`` (on ``port``)."""
    if port is not None and not web:
        raise ConfigError(f"--port {port} is the web viewer's port: add --web")
    if web:
        port = DEFAULT_WEB_PORT if port is None else port
        if print_command:
            check_port(port)
            print(" ".join(web_command(rrds, port, free_port(avoid=port))))
            return 0
        return serve_web(rrds, port)
    cmd = [*rerun_executable(), *(str(r) for r in rrds)]
    if print_command:
        print(" ".join(cmd))
        return 0
    if not has_display():
        raise ConfigError("no display for the native viewer (DISPLAY and WAYLAND_DISPLAY are unset): "
                          "add --web to serve the viewer to a browser on this machine or over SSH port forwarding")
    return subprocess.call(cmd)


def run(args: argparse.Namespace) -> int:
    return open_viewer([recording_path(args.path)], web=args.web, port=args.port, print_command=args.print_command)
