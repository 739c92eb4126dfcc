"""The rig's exceptions, and the one list of exception roots the CLI turns into ``error: ...`` lines.

Each package owns its exception tree (plant_fmu.errors, bus.errors, controller.errors, and this module for the
rig), as python-can and cantools own theirs. The packages are layered plant_fmu, bus, controller, hil (with
hil.paper and hil.bench on top); each imports only those below it, so there is no cycle
(tests/test_import_graph.py checks it; docs/ARCHITECTURE.md, "Layers and exceptions"). The C toolchain's
ToolchainError is a PlantError, since the toolchain sits in the lowest package. :data:`USER_ERRORS` is the one
place that collects the roots.
"""
from bus.errors import BusError
from controller.errors import ControllerError
from plant_fmu.errors import PlantError


class HilError(Exception):
    """Root of every error the rig package raises on purpose."""


class ConfigError(HilError, ValueError):
    """A scenario key, command-line option or configuration value is invalid."""


# Bad input or a failed part: one `error:` line, exit code 2.
USER_ERRORS: tuple[type[Exception], ...] = (PlantError, BusError, ControllerError, HilError)


class OutputError(HilError):
    """A run's files cannot be written (disk full, permission, a file where a folder should be): exit code 3."""
