"""The emulated board: QEMU's mps2-an386 running a PIL image, its UART on a local TCP port.

``QemuTarget(elf)`` starts ``qemu-system-arm`` with the UART0 serial on ``tcp:127.0.0.1:PORT`` (a free port the
kernel picks, so two runs at once never share one) and, in lockstep, ``-icount shift=0,sleep=off`` (one instruction per
virtual nanosecond: the target's timers count instructions, not host time). The process dies with the rig on
every exit path: ``close`` (terminate, then kill), a context manager, and the kernel's parent-death signal
(prctl PR_SET_PDEATHSIG) for a rig that is killed outright. It keeps normal scheduling in real time too:
under SCHED_FIFO its threads stalled the UART (an answer to INIT took over 2 s). It runs in its own session, so a Ctrl-C at the
terminal reaches the rig, which then ends the run and the target in order.
"""
from __future__ import annotations

import ctypes
import os
import shutil
import signal
import socket
import subprocess
import tempfile
from pathlib import Path

from controller.errors import BuildError

QEMU = "qemu-system-arm"
QEMU_PACKAGE = "qemu-system-arm"
MACHINE = "mps2-an386"
PR_SET_PDEATHSIG = 1


def missing_qemu() -> str | None:
    """Why no target can be started here (the Debian package to install), or None."""
    if shutil.which(QEMU) is None:
        return f"{QEMU!r} is not on PATH (Debian package {QEMU_PACKAGE})"
    return None


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now (the kernel's pick)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _die_with_parent() -> None:  # runs in the child between fork and exec
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() == 1:  # the parent died before prctl took effect
        os._exit(1)


class QemuTarget:
    """One QEMU process running ``elf`` on mps2-an386; ``port`` is its UART's TCP port on 127.0.0.1."""

    def __init__(self, elf: Path, *, icount: bool = True) -> None:
        why = missing_qemu()
        if why is not None:
            raise BuildError(f"no target for processor-in-the-loop: {why}")
        self.elf = Path(elf)
        self.port = free_port()
        self.icount = icount
        self._log = tempfile.TemporaryFile()
        cmd = [QEMU, "-machine", MACHINE, "-display", "none", "-monitor", "none", "-nodefaults",
               "-serial", f"tcp:127.0.0.1:{self.port},server=on,wait=off,nodelay=on", "-kernel", str(self.elf)]
        if icount:
            cmd += ["-icount", "shift=0,sleep=off"]  # sleep=on stalls the UART for seconds when idle
        self.command = cmd
        self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT,
                                     start_new_session=True, preexec_fn=_die_with_parent, close_fds=True)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def output(self) -> str:
        """What QEMU printed (its errors), for a message."""
        self._log.seek(0)
        return self._log.read().decode(errors="replace").strip()

    def close(self) -> None:
        """End the process (SIGTERM, then SIGKILL after 2 s); safe to call twice."""
        if self.proc.poll() is None:
            self.proc.terminate()
            os.kill(self.proc.pid, signal.SIGCONT)  # a stopped process acts on SIGTERM only once continued
            try:
                self.proc.wait(2.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()

    def __enter__(self) -> "QemuTarget":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
