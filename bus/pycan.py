"""python-can without its MF4 support until a log is MF4: what keeps a run's start-up short.

``import can`` runs python-can's ``can/__init__.py``, which imports ``can.io``, whose ``logger`` and ``player``
import ``can.io.mf4``, which does ``try: import asammdf ... except ImportError`` (python-can 4.6). asammdf pulls
in pandas and costs about 0.5 s, most of ``import can``'s 0.6 s, in every process that imports python-can, though
only ``bus.log_format = "mf4"`` uses it. No submodule of python-can can be imported without its package's
``__init__``, so :func:`import_can` imports python-can with asammdf marked as absent (``sys.modules["asammdf"] =
None`` makes that ``import`` raise ImportError, which python-can takes as "MF4 not installed"), then removes the
mark. :func:`enable_mf4` (bus.canlog, for an MF4 log) imports asammdf and re-runs ``can.io.mf4`` so that its
writer and reader find it; the classes keep their identity (``can.MF4Writer`` is still ``can.io.mf4.MF4Writer``),
and their methods read the module's globals, which now hold asammdf.

Only the command line asks for this (hil.cli.main, before anything imports python-can); a program that imports
python-can itself first gets all of it, MF4 included, and :func:`enable_mf4` does nothing there.
"""
from __future__ import annotations

import importlib
import sys
from types import ModuleType


def import_can() -> ModuleType:
    """python-can, imported without asammdf when neither is imported yet (else as it is)."""
    if "can" not in sys.modules and "asammdf" not in sys.modules:
        sys.modules["asammdf"] = None  # type: ignore[assignment]  # an ImportError for python-can's can.io.mf4
        try:
            import can  # noqa: F401  (the module is what is returned below)
        finally:
            if sys.modules.get("asammdf", False) is None:
                del sys.modules["asammdf"]
    return importlib.import_module("can")


def mf4_enabled() -> bool:
    """Whether python-can's MF4 writer and reader have asammdf."""
    from can.io import mf4  # python-can is imported by now (any caller has a bus or a log)

    return mf4.asammdf is not None


def enable_mf4() -> None:
    """Give python-can's MF4 writer and reader their asammdf (once; nothing to do where they have it)."""
    from can.io import mf4  # see mf4_enabled

    if mf4.asammdf is not None:
        return
    import asammdf  # noqa: F401  (about 0.5 s: only for MF4 logs, see the module's docstring)

    writer, reader = mf4.MF4Writer, mf4.MF4Reader
    importlib.reload(mf4)  # its `try: import asammdf` now succeeds and fills the module's globals
    mf4.MF4Writer, mf4.MF4Reader = writer, reader  # one class each, the ones can.io and can.Logger hold
