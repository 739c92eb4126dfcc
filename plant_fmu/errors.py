"""The plant package's exceptions (the application maps them to messages; see hil.cli.main)."""


class PlantError(Exception):
    """Root of every error the plant package raises on purpose."""


class ConfigError(PlantError, ValueError):
    """A plant parameter, start value or option is invalid."""


class FmuError(PlantError):
    """Building, loading or stepping the plant FMU failed."""


class ToolchainError(PlantError):
    """The C toolchain (plant_fmu.toolchain) failed: no compiler, a compile error, or a build cache that cannot
    be used. The builders above turn it into their own error (FmuError, controller.errors.BuildError)."""
