"""PIQP (proximal interior point) through its own API, dense for small QPs and sparse beyond,
set up once per structure and updated in place."""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp

from ..errors import UnsupportedProblemError
from .form import QPResult, as_library_qp, dense

DENSE_MAX_VARS = 120
# PIQP's dual infeasibility means an unbounded QP: with the SCP's positive definite models that is a
# numerical failure, not infeasibility
STATUS = {"PIQP_SOLVED": "optimal", "PIQP_MAX_ITER_REACHED": "max_iterations",
          "PIQP_PRIMAL_INFEASIBLE": "infeasible", "PIQP_DUAL_INFEASIBLE": "solver_error"}


def configure(solver) -> None:
    """The project's PIQP tolerances (1e-10 absolute, 1e-11 relative), iteration cap, quiet."""
    s = solver.settings
    s.eps_abs, s.eps_rel = 1e-10, 1e-11
    s.eps_duality_gap_abs, s.eps_duality_gap_rel = 1e-10, 1e-11
    s.max_iter = 500
    s.verbose = False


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

    def reset(self) -> None:
        """Drop the solver: a new SCP run sets it up afresh (an update in place keeps the previous
        data's scaling, and the next run's steps differed from a fresh run's at 1e-12)."""
        self.solver, self.key = None, None

    def solve(self, step_qp) -> QPResult:
        """Solve a :class:`~relaxmpc.qp.StepQP` (or a :class:`~relaxmpc.qp.QP`) with PIQP: a
        :class:`~relaxmpc.qp.QPResult`."""
        qp, n_out = as_library_qp(step_qp)
        if qp.cones is not None:
            raise UnsupportedProblemError("piqp", ["second-order cones (input_set 'norm')"])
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
        if key != self.key or self.solver is None:
            self.solver = make()
            configure(self.solver)
            self.solver.setup(P, qp.q, None, None, G, h_l, h_u, qp.lb, qp.ub)
            self.key = key
        else:
            self.solver.update(P=P, c=qp.q, G=G, h_l=h_l, h_u=h_u, x_l=qp.lb, x_u=qp.ub)
        status = self.solver.solve()
        result = self.solver.result
        wall = time.perf_counter() - start
        mapped = STATUS.get(status.name, "solver_error")
        z = np.array(result.x[:n_out]) if mapped in ("optimal", "max_iterations") else None
        return QPResult(z, mapped, int(result.info.iter), float(result.info.run_time) or wall,
                        "" if mapped == "optimal" else status.name, wall_time=wall, route="piqp")
