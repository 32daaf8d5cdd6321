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


@dataclass(frozen=True)
class QPShape:
    """What fixes the compiled problem: sizes, the input set and whether there is a trust region."""

    n_residuals: int
    n_vars: int
    n_followers: int
    control_horizon: int
    input_set: str
    trust_region: bool


BACKENDS = ("native-daqp", "native-piqp", "native-clarabel", "cvxpy-clarabel", "cvxpy-piqp", "cvxpy-osqp")
# The fastest correct route by size (see the benchmark in the README): DAQP's dense active set for
# small box-constrained QPs, PIQP on the condensed QP beyond (dense up to 120 variables, then sparse);
# input_set "norm" needs cones (Clarabel).
SMALL_QP_VARS = 64


def default_backend(input_set: str, n_vars: int = 0) -> str:
    if input_set != "box":
        return "native-clarabel"
    return "native-daqp" if n_vars <= SMALL_QP_VARS else "native-piqp"



def available_backends() -> list[str]:
    return list(BACKENDS)


def get_qp(shape, backend: str, workspace: dict | None = None):
    """The compiled residual QP for ``shape`` on ``backend``, built once and reused.

    With a ``workspace`` dict the QP lives there instead of the process-wide cache, so that a
    closed-loop run does not depend on what was solved before it (a solver updated in place
    rounds differently from a fresh one).
    """
    if workspace is None:
        return _shared_qp(shape, backend)
    key = (shape, backend)
    if key not in workspace:
        workspace[key] = _build_qp(shape, backend)
    return workspace[key]


@lru_cache(maxsize=64)
def _shared_qp(shape, backend: str):
    return _build_qp(shape, backend)


def _build_qp(shape, backend: str):
    if backend not in BACKENDS:
        raise SolverNotFoundError(f"unknown backend {backend!r}; available: {', '.join(BACKENDS)}")
    route, _, solver = backend.partition("-")
    if route == "cvxpy":
        from .cvxpy_ import CvxpyResidualQP

        return CvxpyResidualQP(shape, solver)
    if route == "native":
        from .native import ClarabelResidualQP, DaqpResidualQP, PiqpResidualQP

        return {"piqp": PiqpResidualQP, "clarabel": ClarabelResidualQP, "daqp": DaqpResidualQP}[solver](shape)
    raise SolverNotFoundError(f"unknown backend {backend!r}")  # pragma: no cover
