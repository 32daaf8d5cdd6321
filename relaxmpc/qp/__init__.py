"""QP routes: one convex QP form, solved by DAQP, PIQP or Clarabel through their own APIs, or by
CVXPY (the readable reference); one file per route.

The form every route takes (:class:`QP`)::

    minimize    ½ xᵀ P x + qᵀ x          (or ||F x + f||², when ``factor`` is given)
    subject to  lb <= x <= ub,   l <= A x <= u,   ||M_c x + e_c||₂ <= ρ_c  (2-row cones)

Routes declare what they accept (cones, size) and are built once per QP shape in a workspace, so
that a solver set up for one shape is updated in place for the next QP of that shape.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from ..errors import SolverNotFoundError, UnsupportedProblemError
from ..registry import Registry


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
        """Whether the solver returned a solution it calls optimal (possibly inaccurate)."""
        return self.z is not None and self.status in ("optimal", "optimal_inaccurate")


@dataclass
class QP:
    """A convex QP in the form of the module docstring.

    ``P`` is the full symmetric Hessian (dense array or sparse matrix); ``A`` dense or sparse
    (or None); ``cones`` is ``(M, e, rho)`` with M of shape ``(2c, n)``, or None; ``factor`` an
    optional ``(F, f)`` with ``P = 2 FᵀF`` and ``q = 2 Fᵀf`` (a least-squares objective, which
    the CVXPY route then states as it is). Infinite bounds are allowed.
    """

    P: Any
    q: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    A: Any = None
    l: np.ndarray | None = None  # noqa: E741
    u: np.ndarray | None = None
    cones: tuple | None = None
    factor: tuple | None = None

    @property
    def n(self) -> int:
        """The number of variables."""
        return len(self.q)

    @property
    def m(self) -> int:
        """The number of linear constraint rows."""
        return 0 if self.A is None else self.A.shape[0]

    @property
    def n_cones(self) -> int:
        """The number of second-order cones."""
        return 0 if self.cones is None else len(self.cones[2])

    def signature(self) -> tuple:
        """What fixes a compiled problem: sizes, which bounds are finite, sparsity kind."""
        return (self.n, self.m, self.n_cones, None if self.factor is None else self.factor[0].shape[0],
                np.isfinite(self.lb).tobytes(), np.isfinite(self.ub).tobytes(),
                b"" if self.l is None else np.isfinite(self.l).tobytes(),
                b"" if self.u is None else np.isfinite(self.u).tobytes(), sp.issparse(self.P))

    def violation(self, x: np.ndarray) -> float:
        """Largest violation of the constraints at x (relative to the bounds' scale)."""
        worst = max(0.0, float(np.max(x - self.ub, initial=0.0)), float(np.max(self.lb - x, initial=0.0)))
        if self.A is not None:
            Ax = self.A @ x
            worst = max(worst, float(np.max(Ax - self.u, initial=0.0)), float(np.max(self.l - Ax, initial=0.0)))
        if self.cones is not None:
            M, e, rho = self.cones
            v = (M @ x + e).reshape(-1, 2)
            worst = max(worst, float(np.max(np.linalg.norm(v, axis=1) - rho, initial=0.0)))
        return worst


@dataclass(frozen=True)
class Route:
    """A registered QP route: how to build it and what it accepts."""

    name: str
    factory: Any
    cones: bool
    description: str
    reference: bool = False

    def unsupported(self, needs_cones: bool) -> list[str]:
        """What this route cannot solve among the QP's features (empty when it can)."""
        return ["second-order cones (input_set 'norm')"] if needs_cones and not self.cones else []


ROUTES: Registry = Registry("backend")
"""QP routes by name (``backend=`` of :func:`relaxmpc.solve`)."""


def _daqp(*args):
    from .daqp_ import DaqpRoute

    return DaqpRoute()


def _piqp(*args):
    from .piqp_ import PiqpRoute

    return PiqpRoute()


def _clarabel(*args):
    from .clarabel_ import ClarabelRoute

    return ClarabelRoute()


def _cvxpy(solver: str):
    def make(*args):
        from .cvxpy_ import CvxpyRoute

        return CvxpyRoute(solver)

    return make


ROUTES.register("native-daqp", Route("native-daqp", _daqp, False, "DAQP, dense dual active set (small QPs)"))
ROUTES.register("native-piqp", Route("native-piqp", _piqp, False, "PIQP proximal interior point, dense or sparse"))
ROUTES.register("native-clarabel", Route("native-clarabel", _clarabel, True, "Clarabel interior point, with cones"))
ROUTES.register("cvxpy-clarabel", Route("cvxpy-clarabel", _cvxpy("clarabel"), True, "CVXPY + Clarabel (reference)",
                                        reference=True))
ROUTES.register("cvxpy-piqp", Route("cvxpy-piqp", _cvxpy("piqp"), False, "CVXPY + PIQP (reference)", reference=True))
ROUTES.register("cvxpy-osqp", Route("cvxpy-osqp", _cvxpy("osqp"), False, "CVXPY + OSQP (reference)", reference=True))

BACKENDS = tuple(ROUTES.names())
SMALL_QP_VARS = 64  # DAQP's dense active set up to here, PIQP beyond (README, "Benchmark")


def default_backend(input_set: str, n_vars: int = 0) -> str:
    """The fastest correct route by size: DAQP for small box QPs, PIQP beyond; cones need Clarabel."""
    if input_set != "box":
        return "native-clarabel"
    return "native-daqp" if n_vars <= SMALL_QP_VARS else "native-piqp"


def available_backends() -> list[str]:
    """The registered QP route names."""
    return ROUTES.names()


def check_backend(name: str, needs_cones: bool = False) -> Route:
    """The route called ``name``, refusing what it cannot solve."""
    if name not in ROUTES:
        raise SolverNotFoundError(f"unknown backend {name!r}; available: {', '.join(ROUTES.names())}")
    route = ROUTES[name]
    parts = route.unsupported(needs_cones)
    if parts:
        raise UnsupportedProblemError(name, parts)
    return route


_SHARED: dict = {}


def get_route(name: str, key: tuple, workspace: dict | None = None):
    """The solver object of route ``name`` for QPs of shape ``key``, built once and kept in
    ``workspace`` (default: a process-wide store), so that it is updated in place."""
    store = _SHARED if workspace is None else workspace
    full = ("qp-route", name, key)
    if full not in store:
        if store is _SHARED and len(_SHARED) >= 128:
            _SHARED.clear()
        store[full] = check_backend(name).factory()
    return store[full]


def dense(matrix) -> np.ndarray:
    """A sparse or dense matrix as a dense float array."""
    return matrix.toarray() if sp.issparse(matrix) else np.asarray(matrix, dtype=float)
