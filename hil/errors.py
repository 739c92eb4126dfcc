"""The project's exception tree; the CLI turns any of these into one `error: ...` line and exit code 2."""


class CartpoleError(Exception):
    """Root of every error cartpole-hil raises on purpose."""


class ConfigError(CartpoleError, ValueError):
    """A scenario key, command-line option or configuration value is invalid."""


class FmuError(CartpoleError):
    """Building, loading or stepping the plant FMU failed."""


class BusError(CartpoleError):
    """The DBC, the codec, the channel model or a python-can bus is misconfigured or failed."""


class DesignError(CartpoleError):
    """Controller design failed (for example infeasible LMIs)."""
