"""Error types shared by every lunarsim package.

Every user-facing error derives from :class:`LunarsimError`; the CLI turns it into one
message and exit status 2 (``--debug`` shows the traceback). Subclasses also derive from the
matching built-in so callers can catch ``ValueError`` / ``OSError`` as usual (the SpiceyPy
habit).
"""

from __future__ import annotations

from typing import Any


class LunarsimError(Exception):
    """Base class of every error lunarsim reports to a user."""


class ConfigError(LunarsimError, ValueError):
    """A scenario/configuration value is invalid (names the field path and value)."""


class InputError(LunarsimError, ValueError):
    """A file, array or argument handed to lunarsim is invalid."""


class BackendError(LunarsimError, RuntimeError):
    """The rendering backend (Mitsuba/drjit) cannot be used as requested."""


class OutputError(LunarsimError, OSError):
    """An output cannot be written (unwritable directory, full disk, existing dataset)."""


class Interrupted(LunarsimError):
    """The user interrupted a run (Ctrl-C); the message says what was kept and how to go on.
    The CLI prints it as one line and exits with status 130."""


def bad_value(name: str, value: Any, allowed: str, *, cls: type[LunarsimError] = InputError):
    """Build the standard "<name> = <value>: expected <allowed>" error.

    Parameters
    ----------
    name : str
        Field, argument or layer name as the user knows it.
    value : Any
        The offending value (shown with ``repr``).
    allowed : str
        What would be accepted.
    cls : type, optional
        Error class to instantiate.
    """
    return cls(f"{name} = {value!r}: expected {allowed}")
