"""Errors safeform raises on purpose.

Every error meant for a user says where the problem is (file and field) and, where it
can, how to fix it. The command line turns them into one message and exit code 2.
"""

from __future__ import annotations


class SafeformError(Exception):
    """Base class of the errors safeform raises deliberately."""


class ScenarioError(SafeformError):
    """A scenario file is malformed or describes an impossible problem.

    Attributes:
        path: the scenario file (or ``"<scenario>"`` when it came from a dict).
        field: dotted location of the offending field, e.g. ``limits.v_max``.
        message: what is wrong and, where possible, how to fix it.
    """

    def __init__(self, field: str, message: str, path: str | None = None):
        self.field = field
        self.message = message
        self.path = path
        super().__init__(str(self))

    def with_path(self, path: str) -> "ScenarioError":
        """Return a copy of this error that names ``path`` as the file."""
        return ScenarioError(self.field, self.message, path)

    def __str__(self) -> str:
        where = self.path or "<scenario>"
        return f"{where}: {self.field}: {self.message}" if self.field else f"{where}: {self.message}"


class RunDirError(SafeformError):
    """A run folder is missing, incomplete or corrupt."""


class OutputError(SafeformError):
    """An output file or folder cannot be written (missing parent, no permission...)."""


class UsageError(SafeformError):
    """A command was called with arguments that do not make sense together."""
