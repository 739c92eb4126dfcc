"""The `cartpole-hil` command line.

Each subcommand lives in a module that provides ``add_arguments(parser)`` and ``run(args) -> int``; this module
imports only the selected command's module, which is what keeps start-up fast, so every module imports its
dependencies at the top. The exceptions buy start-up time and say so where they are: cvxpy (seconds to import)
is imported only when gains must be designed, not when they come from the cache. This module only dispatches
and turns the project's errors into one ``error: ...`` line and an exit code, in one place:

    0 success; 1 an expectation of the run failed (the run's verdict, mapped by the command); 2 bad input;
    3 an I/O error (a full disk, a permission), naming the file; 130 / 143 / 129 after SIGINT / SIGTERM / SIGHUP
    (the files are finished first, see hil.rig.signals).
"""
from __future__ import annotations

import argparse
import atexit
import importlib
import os
import sys
import threading
from typing import NoReturn, Sequence

from bus import pycan
from hil.errors import USER_ERRORS, OutputError
from hil.rig import signals

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_IO = 0, 1, 2, 3

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "build-fmu": ("plant_fmu.cli", "build the CartPole FMI 2.0 FMU (cached by a hash of its sources)"),
    "simulate": ("plant_fmu.cli_simulate", "simulate the FMU alone (free swing or forced) and print the final state"),
    "design": ("controller.cli", "design the LQR, T-S fuzzy PDC and ref [11] gains and write gains.json"),
    "run": ("hil.cli.run", "run a HIL scenario: plant FMU, CAN bus and controller firmware together"),
    "plant": ("hil.cli.nodes", "run the plant node alone in real time on a python-can bus"),
    "controller": ("hil.cli.nodes", "run the controller node alone in real time on a python-can bus"),
    "bus-analysis": ("hil.cli.analysis", "worst-case response times of the rig's messages on its bus, with the "
                     "restbus (CAN schedulability analysis, Davis et al. 2007)"),
    "view": ("hil.cli.view", "open a run's recording.rrd in the rerun viewer"),
    "sweep": ("hil.cli.sweep", "run a sweep or Monte-Carlo study of scenario keys on Dask (results table, plots)"),
    "compare": ("hil.outputs.compare", "compare runs: metrics side by side, where their traces first differ, one viewer"),
    "paper": ("hil.paper.cli", "reproduce the paper's tables and figures and write report.md"),
    "bench": ("hil.bench.cli", "run a benchmark: fmu, controller, bus, rig, realtime, pil, soak, startup or sweep"),
}


class _Parser(argparse.ArgumentParser):
    """Usage errors as one ``error: ...`` line (with the command's name) and exit code 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"error: {self.prog}: {message} (see {self.prog} --help)\n")


def build_parser(selected: str | None = None) -> argparse.ArgumentParser:
    """Build the parser; only the selected command's module is imported (keeps start-up fast)."""
    parser = _Parser(
        prog="cartpole-hil",
        description="Virtual hardware-in-the-loop rig for an inverted pendulum on a cart.",
    )
    parser.add_argument("--debug", action="store_true", help="show the full traceback on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module_name, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module_name, _command=name)
        # also after the command (`run --debug`); SUPPRESS keeps a --debug given before it
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                       help="show the full traceback on errors")
        if name == selected:
            module = importlib.import_module(module_name)
            add = getattr(module, f"add_arguments_{_ident(name)}", None) or module.add_arguments
            add(p)
    return parser


def _ident(name: str) -> str:
    return name.replace("-", "_")


def _selected_command(argv: Sequence[str]) -> str | None:
    for token in argv:
        if token in COMMANDS:
            return token
        if not token.startswith("-"):
            return None
    return None


#: Commands whose process ends without the interpreter's teardown once they are done (:func:`_end_process`).
FAST_EXIT = frozenset({"run"})


#: The program's processes (and the ones they start) run OpenBLAS with one thread unless the environment says
#: otherwise. OpenBLAS starts a worker per CPU when numpy is imported, and each spins about 0.1 s of CPU before it
#: sleeps; the rig's matrices are a few rows, so the workers never get work, while their spinning takes the other
#: CPU from the process beside the run (its recording's, a node's): 0.09 s of a default run's 0.78 s on this
#: project's 2-CPU machine (docs/ARCHITECTURE.md, "Start-up"). Results do not change: OpenBLAS runs matrices this
#: small on one thread either way.
BLAS_THREADS = {"OPENBLAS_NUM_THREADS": "1"}
#: The names of :data:`BLAS_THREADS` this process set (the ones its environment did not have).
set_by_program: list[str] = []


def main(argv: Sequence[str] | None = None) -> int:
    """The program (``argv`` None: the process exits after it) or one command called in-process."""
    if argv is None:  # before anything imports numpy
        for name, value in BLAS_THREADS.items():
            if name not in os.environ:
                os.environ[name] = value
                set_by_program.append(name)
    code = _command(argv)
    if argv is None and _selected_command(sys.argv[1:]) in FAST_EXIT:
        _end_process(code)
    return code


def _end_process(code: int) -> None:
    """End the process with ``code`` now, without the interpreter's teardown, where nothing is left for it to do.

    The teardown frees every module and object one by one: 60-120 ms after a default run on this project's
    machine, a tenth of the run (docs/ARCHITECTURE.md, "Start-up"). By the time a command returns, its files
    are closed, synced and renamed (hil.outputs.files.write_atomic). The atexit handlers run first, as at a
    normal exit (CPython's ``atexit._run_exitfuncs``), then the standard streams are flushed. A process that
    still has another thread or a multiprocessing child, or a Python without that function, takes the normal
    exit."""
    run_exitfuncs = getattr(atexit, "_run_exitfuncs", None)
    mp = sys.modules.get("multiprocessing")
    if run_exitfuncs is None or threading.active_count() > 1 or (mp is not None and mp.active_children()):
        return
    run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            if stream is not None:  # (None: the process was started with that descriptor closed)
                stream.flush()
        except (OSError, ValueError):  # a closed pipe or stream: nobody to tell
            pass
    os._exit(code)


def _command(argv: Sequence[str] | None) -> int:
    previous = signals.install()
    try:
        try:
            return _main(list(sys.argv[1:] if argv is None else argv))
        except KeyboardInterrupt:  # a signal before the command ran, or while it reported one
            print("interrupted", file=sys.stderr)
            return signals.exit_status() or 130
        finally:
            signals.leave(previous, exiting=argv is None)
    except KeyboardInterrupt:  # one more signal in the lines above, before leave held them: once a signal has
        # interrupted no other one does until files are finished again, so this is the last one
        return signals.exit_status() or 130


def _main(argv: list[str]) -> int:
    parser = build_parser(_selected_command(argv))
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    module = importlib.import_module(args._module)
    begin = getattr(module, "begin", None)
    if begin is not None:  # what the command starts before python-can's import (a tenth of a second)
        begin(args)
    pycan.import_can()  # before the command imports python-can: without asammdf (0.5 s), MF4 logs load it
    runner = getattr(module, f"run_{_ident(args._command)}", None) or module.run
    try:
        code = int(runner(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return signals.exit_status() or 130
    except (OutputError, OSError) as exc:  # before USER_ERRORS: OutputError is a HilError
        if args.debug:
            raise
        print(f"error: {_os_error(exc)}", file=sys.stderr)
        return EXIT_IO
    except USER_ERRORS as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    status = signals.exit_status()  # a signal while the files were finished: they are complete
    return code if status is None else status


def _os_error(exc: BaseException) -> str:
    if isinstance(exc, OSError):
        name = exc.filename if exc.filename is not None else "(unnamed file)"
        return f"{name}: {exc.strerror or exc}"
    return str(exc)


if __name__ == "__main__":
    sys.exit(main())
