"""The exceptions sitl-formation raises on purpose.

::

    SitlFormationError            (Exception)   base of everything below
    ├── ScenarioError             (ValueError)  a scenario file or override is invalid
    ├── MessageError              (ValueError)  a sim-plane message is malformed (names the field)
    ├── ConfigFileError           (ValueError)  a configuration file is no regular file, or too large
    └── SolverError               (RuntimeError) a solver was misused or produced non-finite values

Each subclasses a builtin too, so ``except ValueError`` still catches a bad scenario.

It imports nothing, so that every layer can raise these.
"""

from __future__ import annotations


class SitlFormationError(Exception):
    """Base class of all errors raised by sitl-formation."""


class ScenarioError(SitlFormationError, ValueError):
    """A scenario is invalid. ``str(err)`` is one line naming the file, the field and the problem."""

    def __init__(self, source: str, field: str, problem: str) -> None:
        self.source = source
        self.field = field
        self.problem = problem
        super().__init__(f"{source}: {field}: {problem}")


class ConfigFileError(SitlFormationError, ValueError):
    """A configuration file a user named cannot be read as one (:mod:`sitl_formation.config.files`):
    ``str(err)`` is one line, the path and the problem."""

    def __init__(self, path: str, problem: str) -> None:
        self.path = path
        self.problem = problem
        super().__init__(f"{path}: {problem}")


class MessageError(SitlFormationError, ValueError):
    """A sim-plane message (:mod:`sitl_formation.messages.sim`) is malformed: ``str(err)`` names the message,
    the field and the problem."""

    def __init__(self, message: str, field: str, problem: str) -> None:
        self.message = message
        self.field = field
        self.problem = problem
        super().__init__(f"{message}: {field}: {problem}")


class SolverError(SitlFormationError, RuntimeError):
    """A solver was given a problem it cannot solve (bad shapes, non-finite data)."""
