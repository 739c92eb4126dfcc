"""The bus package's exceptions (the application maps them to messages; see hil.cli.main)."""


class BusError(Exception):
    """Root of every error the bus package raises on purpose: the DBC, codec, channel model or a python-can bus."""


class ConfigError(BusError, ValueError):
    """A bus, codec or channel setting is invalid."""
