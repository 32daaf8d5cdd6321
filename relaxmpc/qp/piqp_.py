"""PIQP (proximal interior point) through its own API, dense for small QPs and sparse beyond,
set up once per shape and updated in place."""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp

from ..errors import UnsupportedProblemError
from . import QP, QPResult, dense

DENSE_MAX_VARS = 120
STATUS = {"PIQP_SOLVED": "optimal", "PIQP_MAX_ITER_REACHED": "max_iterations",
          "PIQP_PRIMAL_INFEASIBLE": "infeasible", "PIQP_DUAL_INFEASIBLE": "infeasible"}


def configure(solver) -> None:
    """Set the project's PIQP tolerances (1e-10 absolute, 1e-11 relative), iteration cap and quiet
    output on a solver.
    """
    s = solver.settings
    s.eps_abs, s.eps_rel = 1e-10, 1e-11
    s.eps_duality_gap_abs, s.eps_duality_gap_rel = 1e-10, 1e-11
    s.max_iter = 500
    s.verbose = False


def load(solver, make, P, c, G, h_l, h_u, x_l, x_u):
    """``solver`` updated in place with a QP of its shape, or (None) ``make()`` set up with it."""
    if solver is None:
        solver = make()
        configure(solver)
        solver.setup(P, c, None, None, G, h_l, h_u, x_l, x_u)
    else:
        solver.update(P=P, c=c, G=G, h_l=h_l, h_u=h_u, x_l=x_l, x_u=x_u)
    return solver


def run(solver, start: float, n_vars: int) -> QPResult:
    """Solve a set-up PIQP solver and map its result (the first ``n_vars`` entries of x)."""
    status = solver.solve()
    result = solver.result
    wall = time.perf_counter() - start
    mapped = STATUS.get(status.name, "solver_error")
    z = np.array(result.x[:n_vars]) if mapped in ("optimal", "max_iterations") else None
    return QPResult(z, mapped, int(result.info.iter), float(result.info.run_time) or wall,
                    "" if mapped == "optimal" else status.name, wall_time=wall)


def _pattern(M: sp.spmatrix) -> tuple:
    return (M.shape, M.indptr.tobytes(), M.indices.tobytes())


class PiqpRoute:
    """A QP with bounds and general rows on PIQP: dense up to ``DENSE_MAX_VARS`` variables, else
    sparse (PIQP's sparse interface reads the upper triangle of P). The solver is updated in place
    while the sparsity patterns stay the same."""

    def __init__(self):
        import piqp

        self.piqp = piqp
        self.solver = None
        self.key = None

    def solve(self, qp: QP) -> QPResult:
        """Solve a box/linear :class:`~relaxmpc.qp.QP` with PIQP (dense or sparse, set up once per
        structure and updated in place): a :class:`~relaxmpc.qp.QPResult`.
        """
        if qp.cones is not None:
            raise UnsupportedProblemError("native-piqp", ["second-order cones (input_set 'norm')"])
        start = time.perf_counter()
        n = qp.n
        if n <= DENSE_MAX_VARS:
            P = np.asfortranarray(dense(qp.P))
            G = np.asfortranarray(np.zeros((0, n)) if qp.A is None else dense(qp.A))
            key = ("dense", n, G.shape)
            make = self.piqp.DenseSolver
        else:
            P = sp.triu(sp.csc_matrix(qp.P), format="csc")
            P.sort_indices()
            G = sp.csc_matrix((0, n)) if qp.A is None else sp.csc_matrix(qp.A)
            G.sort_indices()
            key = ("sparse", _pattern(P), _pattern(G))
            make = self.piqp.SparseSolver
        h_l = np.zeros(0) if qp.A is None else qp.l
        h_u = np.zeros(0) if qp.A is None else qp.u
        if key != self.key:
            self.solver, self.key = None, key
        self.solver = load(self.solver, make, P, qp.q, G, h_l, h_u, qp.lb, qp.ub)
        return run(self.solver, start, n)


class PiqpStepQP:
    """The SCP step QP in P-form on PIQP (dense, or sparse with H's fixed upper-triangular pattern
    given by ``pattern = (indices, indptr)``); set up once, updated in place."""

    def __init__(self, n_vars: int, increments: sp.csr_matrix, pattern=None):
        import piqp

        self.piqp, self.n, self.pattern = piqp, n_vars, pattern
        self.D = sp.csc_matrix(increments) if pattern is not None else increments.toarray()
        self.solver = None

    def solve(self, H, g, lo, hi, dlo, dhi) -> QPResult:
        """Solve the step QP in P-form with the given Hessian values, gradient and bounds: a
        :class:`~relaxmpc.qp.QPResult` whose ``z`` is the step."""
        start = time.perf_counter()
        n = self.n
        P = (sp.csc_matrix((H, *self.pattern), shape=(n, n)) if self.pattern is not None
             else np.asfortranarray(H))
        make = self.piqp.SparseSolver if self.pattern is not None else self.piqp.DenseSolver
        if self.solver is None:
            self.solver = load(None, make, P, g, self.D, dlo, dhi, lo, hi)
        else:
            self.solver.update(P=P, c=g, h_l=dlo, h_u=dhi, x_l=lo, x_u=hi)
        return run(self.solver, start, n)
