"""Exception types raised by bilevel.

Every error a user can trigger with bad input is a ``ValueError`` subclass that names the
offending field; every lower-level failure is a :class:`SolverError` carrying the status.
"""

from __future__ import annotations


class BilevelError(Exception):
    """Base class of all errors raised on purpose by bilevel."""


class InvalidInputError(BilevelError, ValueError):
    """Bad user input. ``field`` names the offending input, the message says what is allowed."""

    def __init__(self, field: str, message: str):
        self.field = field
        super().__init__(f"{field}: {message}")


class InvalidProgramError(InvalidInputError):
    """A :class:`~bilevel.ConeProgram` whose data is inconsistent (shape, cone, finiteness)."""


class ConfigError(InvalidInputError):
    """A configuration value (TOML study or mapping) that is unknown, mistyped or out of range."""


class PluginNotFound(BilevelError, LookupError):
    """A name that is not in a registry (contact model, solver backend, optimizer)."""

    def __init__(self, kind: str, name: str, available: list[str], hint: str = ""):
        self.kind = kind
        self.name = name
        self.available = list(available)
        msg = f"unknown {kind} {name!r}; available: {', '.join(sorted(available)) or '(none)'}"
        if hint:
            msg += f". {hint}"
        super().__init__(msg)

    def __str__(self) -> str:  # LookupError would otherwise repr() the message
        return self.args[0]


class BrokenPluginError(PluginNotFound):
    """A plugin that is installed but cannot be used: its import failed or it is not what its
    registry expects. ``where`` names the distribution and the entry point."""

    def __init__(self, kind: str, name: str, where: str, reason: str, available: list[str]):
        self.where = where
        self.reason = reason
        super().__init__(kind, name, available)
        self.args = (f"{kind} {name!r} ({where}) {reason}",)


class BilevelWarning(UserWarning):
    """Something a user should know about that does not stop the command."""


class PluginWarning(BilevelWarning):
    """A plugin is ignored (e.g. it has the name of a built-in) or cannot be read."""


class SolverNotFound(PluginNotFound):
    """An unknown or not-installed lower-level solver backend."""

    def __init__(self, name: str, available: list[str], hint: str = "",
                 not_installed: bool = False):
        super().__init__("solver", name, available, hint)
        if not_installed:
            self.args = (f"solver {name!r} is not installed; installed: "
                         f"{', '.join(sorted(available)) or '(none)'}. {hint}",)


class SolverError(BilevelError, RuntimeError):
    """The lower-level cone program was not solved to the required accuracy.

    Attributes
    ----------
    status : str
        The :class:`~bilevel.Status` value reported by the backend (or ``"inaccurate"``
        when refinement could not reach the KKT tolerance).
    backend_status : str
        The backend's own reason, as it reported it ('' if none).
    """

    def __init__(self, status: str, message: str = "", backend_status: str = ""):
        self.status = str(status)
        self.backend_status = str(backend_status)
        super().__init__(message or f"lower-level solve failed with status {self.status!r}")
