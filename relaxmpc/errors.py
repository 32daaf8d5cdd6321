"""The project's exceptions, so that no backend's own exceptions leak out of the public API."""

from __future__ import annotations


class RelaxmpcError(Exception):
    """Base class of every error raised by relaxmpc."""


class InvalidInputError(RelaxmpcError, ValueError):
    """Bad input data; ``field`` names the offending field."""

    def __init__(self, field: str, problem: str):
        self.field = field
        self.problem = problem
        super().__init__(f"{field}: {problem}")


class SolverNotFoundError(RelaxmpcError):
    """A method or backend that is unknown or whose package is not installed."""


class SolverError(RelaxmpcError):
    """A solver failed in a way that cannot be reported as a result status."""
