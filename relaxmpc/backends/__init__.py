"""QP routes for the residual QP shared by SCP and the centroid QP; ``get_qp`` caches one
compiled problem per (shape, backend)."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..errors import SolverNotFoundError


@dataclass
class QPResult:
    """What a QP route returns: the minimizer (None on failure) and its statistics."""

    z: np.ndarray | None
    status: str
    iterations: int
    solve_time: float
    message: str = ""
    wall_time: float = 0.0

    @property
    def success(self) -> bool:
        return self.z is not None and self.status in ("optimal", "optimal_inaccurate")


BACKENDS = ("native-piqp", "native-clarabel", "cvxpy-clarabel", "cvxpy-piqp", "cvxpy-osqp")
# The fastest correct route (see the benchmark in the README); input_set "norm" needs cones.
DEFAULT_BACKEND = "native-piqp"
DEFAULT_CONIC_BACKEND = "native-clarabel"


def default_backend(input_set: str) -> str:
    return DEFAULT_BACKEND if input_set == "box" else DEFAULT_CONIC_BACKEND


def available_backends() -> list[str]:
    return list(BACKENDS)


@lru_cache(maxsize=64)
def get_qp(shape, backend: str):
    """The compiled residual QP for ``shape`` on ``backend`` (built once, then reused)."""
    if backend not in BACKENDS:
        raise SolverNotFoundError(f"unknown backend {backend!r}; available: {', '.join(BACKENDS)}")
    route, _, solver = backend.partition("-")
    if route == "cvxpy":
        from .cvxpy_ import CvxpyResidualQP

        return CvxpyResidualQP(shape, solver)
    if route == "native":
        from .native import ClarabelResidualQP, PiqpResidualQP

        return PiqpResidualQP(shape) if solver == "piqp" else ClarabelResidualQP(shape)
    raise SolverNotFoundError(f"unknown backend {backend!r}")  # pragma: no cover
