"""Documented resource limits, checked before anything is allocated.

Every request is sized before work starts: a problem's fleet, horizons and variables, a solve's
memory (estimated for the method and route about to run, :mod:`relaxmpc.solvers.memory`), a
file's size, a sweep's number of cases. What exceeds a limit raises
:class:`~relaxmpc.errors.ResourceLimitError` (exit code 2 on the command line) naming the field
and the limit. The limits are overridable: in Python with
:func:`~relaxmpc.set_limits` (or the :func:`limits` context manager), on the command line and in worker
processes with the environment variable ``RELAXMPC_LIMITS``, e.g.
``RELAXMPC_LIMITS="max_robots=5000,max_memory_gb=16"``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
from dataclasses import dataclass

from .errors import InvalidInputError, ResourceLimitError


@dataclass
class Limits:
    """The limits (defaults in brackets).

    Attributes
    ----------
    max_robots : int
        Fleet size N [1000].
    max_prediction_horizon : int
        Np [5000].
    max_variables : int
        Decision variables ``Nc (N-1) nu`` [20000].
    max_memory_gb : float
        Estimated memory a solve (or a bound) adds, in GiB [4], by the measured model of the method
        and route that is about to run (:mod:`relaxmpc.solvers.memory`).
    max_file_mb : float
        Size of an instance, scenario or sweep file read from disk, in MiB [64].
    max_sweep_cases : int
        Cases in one sweep [100000].
    max_duration_steps : int
        Samples of one closed-loop run (duration / Te) [1000000].
    """

    max_robots: int = 1000
    max_prediction_horizon: int = 5000
    max_variables: int = 20000
    max_memory_gb: float = 4.0
    max_file_mb: float = 64.0
    max_sweep_cases: int = 100_000
    max_duration_steps: int = 1_000_000


LIMITS = Limits()
"""The limits in force (see :class:`Limits`)."""


def _parse_env(text: str) -> dict:
    out = {}
    names = {f.name: f.type for f in dataclasses.fields(Limits)}
    for item in filter(None, (part.strip() for part in text.split(","))):
        key, _, value = item.partition("=")
        key = key.strip()
        if key not in names:
            raise InvalidInputError("RELAXMPC_LIMITS", f"unknown limit {key!r}; known: {', '.join(names)}")
        try:
            out[key] = int(value) if names[key] in ("int", int) else float(value)
        except ValueError:
            raise InvalidInputError("RELAXMPC_LIMITS", f"{key} must be a number, got {value!r}") from None
        if not (out[key] > 0 and out[key] < float("inf")):  # NaN and inf would disable the check
            raise InvalidInputError("RELAXMPC_LIMITS", f"{key} must be a positive finite number, got {value!r}")
    return out


def set_limits(**changes) -> Limits:
    """Change limits in this process (names of :class:`Limits`); returns the previous values."""
    previous = dataclasses.replace(LIMITS)
    names = {f.name for f in dataclasses.fields(Limits)}
    for key, value in changes.items():
        if key not in names:
            raise InvalidInputError("limits", f"unknown limit {key!r}; known: {', '.join(sorted(names))}")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value < float("inf"):
            raise InvalidInputError(f"limits.{key}", f"must be a positive number, got {value!r}")
        setattr(LIMITS, key, value)
    return previous


@contextlib.contextmanager
def limits(**changes):
    """Temporarily changed limits (a context manager around :func:`~relaxmpc.set_limits`)."""
    previous = set_limits(**changes)
    try:
        yield LIMITS
    finally:
        for f in dataclasses.fields(Limits):
            setattr(LIMITS, f.name, getattr(previous, f.name))


def apply_environment() -> None:
    """Read ``RELAXMPC_LIMITS`` (called at import and by the command line)."""
    text = os.environ.get("RELAXMPC_LIMITS", "")
    if text:
        for key, value in _parse_env(text).items():
            setattr(LIMITS, key, value)


def check_problem_size(n_robots: int, prediction_horizon: int, control_horizon: int, n_inputs: int = 2,
                       n_states: int = 2) -> None:
    """Refuse a problem beyond the limits (before any array is built)."""
    if n_robots > LIMITS.max_robots:
        raise ResourceLimitError("positions", f"{n_robots} robots exceed the limit of {LIMITS.max_robots} "
                                              "(relaxmpc.limits.set_limits or RELAXMPC_LIMITS)")
    if prediction_horizon > LIMITS.max_prediction_horizon:
        raise ResourceLimitError("horizon.prediction", f"Np = {prediction_horizon} exceeds the limit of "
                                                       f"{LIMITS.max_prediction_horizon}")
    n = control_horizon * (n_robots - 1) * n_inputs
    if n > LIMITS.max_variables:
        raise ResourceLimitError("horizon.control", f"{n} decision variables exceed the limit of "
                                                    f"{LIMITS.max_variables}")
    # memory depends on the method and route: relaxmpc.solvers.memory checks it before each solve


def check_steps(steps: int, field: str = "duration") -> None:
    """Refuse a closed loop with more samples than the limit."""
    if steps > LIMITS.max_duration_steps:
        raise ResourceLimitError(field, f"{steps} samples exceed the limit of {LIMITS.max_duration_steps}")


try:
    apply_environment()
except InvalidInputError as _exc:  # at import: one line, the defaults kept (the command line exits 2 on it)
    import sys

    if not getattr(sys.modules.get("relaxmpc"), "_command_line", False):  # the CLI says it itself (exit 2)
        print(f"relaxmpc: warning: {_exc}; the default limits apply", file=sys.stderr)
