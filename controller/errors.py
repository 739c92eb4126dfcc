"""The controller package's exceptions (the application maps them to messages; see hil.cli.main), and
:func:`shown`, the text of a bad value in their messages."""
import re

_LONG_INTEGER = re.compile(r"\d{25,}")  # a float's text has at most 17 significant digits


def shown(text: str, limit: int = 60) -> str:
    """``text`` (a value as the message shows it) cut to at most ``limit`` characters and ``, ...``, the cut
    between two items of a list (at a ``", "``), never inside a number; an integer of more than 24 digits is
    told by its length (``<400 digits>``)."""
    text = _LONG_INTEGER.sub(lambda m: f"<{len(m.group())} digits>", text)
    if len(text) <= limit:
        return text
    cut = text.rfind(", ", 0, limit - 3)
    if cut > 0:
        return text[:cut] + ", ..."
    return text[:limit - 3] + "..."  # one long item (text, not a number): cut inside it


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
