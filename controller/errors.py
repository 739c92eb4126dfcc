"""The controller package's exceptions (the application maps them to messages; see hil.cli.main)."""


class ControllerError(Exception):
    """Root of every error the controller package raises on purpose."""


class ConfigError(ControllerError, ValueError):
    """A control law, observer, firmware option or gains document is invalid."""


class DesignError(ControllerError):
    """Controller design failed (for example infeasible LMIs)."""


class BuildError(ControllerError):
    """The C firmware could not be built or loaded (no compiler, a compile error, a damaged cached library)."""


class FirmwareError(ControllerError):
    """The C firmware refused its parameters, or was used after another instance took over its image."""
