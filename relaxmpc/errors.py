"""The project's exceptions, so that no backend's own exceptions leak out of the public API."""

from __future__ import annotations


class RelaxmpcError(Exception):
    """Base class of every error raised by relaxmpc."""


class InvalidInputError(RelaxmpcError, ValueError):
    """Bad input data; ``field`` names the offending field.

    Parameters
    ----------
    field : str
        The field, option or file entry at fault (e.g. ``"limits.v_lim"``).
    problem : str
        What is wrong with it, in one short sentence.
    """

    def __init__(self, field: str, problem: str):
        self.field = field
        self.problem = problem
        super().__init__(f"{field}: {problem}")


class ResourceLimitError(InvalidInputError):
    """A request whose estimated memory or time exceeds a documented limit
    (see :data:`relaxmpc.limits.LIMITS`); raised before anything is allocated."""


class UnsupportedProblemError(RelaxmpcError):
    """A method, QP route or relaxation that cannot honour a part of the problem it was given.

    Parameters
    ----------
    solver : str
        The method, route or relaxation that refuses.
    parts : list of str
        What it cannot honour, one phrase each (e.g. ``"cost term 'bearing'"``).
    """

    def __init__(self, solver: str, parts: list[str]):
        self.solver = solver
        self.parts = list(parts)
        super().__init__(f"{solver!r} cannot honour this problem: {'; '.join(self.parts)}")


class SolverNotFoundError(RelaxmpcError):
    """A method, backend or relaxation that is unknown or whose package is not installed."""


class SolverError(RelaxmpcError):
    """A solver failed in a way that cannot be reported as a result status."""


class AccuracyWarning(UserWarning):
    """A backend ended 'optimal_inaccurate'; says what relaxmpc does with that answer."""
