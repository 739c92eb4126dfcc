"""The signals that end a run: SIGINT (Ctrl-C), SIGTERM and SIGHUP, none of which may lose a file.

The command line installs one handler for all three (:func:`install`). A signal interrupts what runs as a
``KeyboardInterrupt`` (the loop stops, the files are finished) unless the files are being finished: inside
:func:`deferred` signals are only remembered, however many come, and so are those that come after one has
interrupted and before the files are finished (while the loop unwinds), so a second Ctrl-C, or Ctrl-C held down,
never cuts a file short; once the files are finished the next signal interrupts again. The exit status is 128 +
the first signal's number (130, 143, 129), as a shell reports a process that a signal ended.
"""
from __future__ import annotations

import contextlib
import signal
import threading
from typing import Any, Iterator

TERMINATING: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)

_received: list[int] = []
_deferring = 0
_stopping = False  # a signal has interrupted and its files are not finished yet: later ones are only remembered
_exiting = False  # the process is about to exit with its status decided: signals are only remembered


def _handler(signum: int, frame: Any) -> None:
    global _stopping
    _received.append(signum)
    # one raised while the loop unwinds from the first (before the files are finished in deferred) would lose
    # them: until then later signals are only remembered
    if not _deferring and not _stopping and not _exiting:
        _stopping = True
        raise KeyboardInterrupt(signal.Signals(signum).name)


def install() -> dict[int, Any]:
    """Handle SIGINT, SIGTERM and SIGHUP as above (main thread only); returns the previous handlers."""
    global _stopping, _exiting
    previous: dict[int, Any] = {}
    _received.clear()
    _stopping = _exiting = False
    if threading.current_thread() is threading.main_thread():
        for sig in TERMINATING:
            previous[sig] = signal.signal(sig, _handler)
    return previous


def leave(previous: dict[int, Any], *, exiting: bool) -> None:
    """After a command: restore the previous handlers, or, when the process is about to exit, ignore the
    signals (its status is decided; Python resets its own handlers to the default action while it shuts down,
    and a late Ctrl-C would then kill it with a traceback-less -2 instead of the status). From the call on, a
    signal that was already pending when the handlers change is only remembered as well."""
    global _exiting
    if exiting:
        _exiting = True
    if threading.current_thread() is not threading.main_thread():
        return
    for sig, handler in previous.items():
        signal.signal(sig, signal.SIG_IGN if exiting else handler)


def received() -> int | None:
    """The number of the first terminating signal received since :func:`install` (or :func:`reset`)."""
    return _received[0] if _received else None


def exit_status() -> int | None:
    """128 + the first signal's number, or None when no signal came."""
    first = received()
    return None if first is None else 128 + first


def reset() -> None:
    global _stopping
    _received.clear()
    _stopping = False


@contextlib.contextmanager
def deferred() -> Iterator[list[int]]:
    """Hold the terminating signals while files are finished.

    Where :func:`install` has not been called (the rig used as a library), the handler is put in place for the
    block and the previous ones restored after it; a signal whose previous action was the default one
    (SIGTERM, SIGHUP) is then delivered again, so the process still ends, with its files complete. A SIGINT
    that came is reported in the list the block gets (the library's run then returns as interrupted).
    """
    global _deferring, _stopping
    swapped: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in TERMINATING:
            if signal.getsignal(sig) is not _handler:
                swapped[sig] = signal.signal(sig, _handler)
    before = len(_received)
    late: list[int] = []
    _deferring += 1
    try:
        yield late
    finally:
        _deferring -= 1
        if not _deferring:  # the files are finished: the next signal interrupts again (a next run, a benchmark)
            _stopping = False
        late.extend(_received[before:])
        for sig, previous in swapped.items():
            signal.signal(sig, previous)
        for signum in late:
            if signum in swapped and swapped[signum] == signal.SIG_DFL and signum != signal.SIGINT:
                signal.raise_signal(signum)
