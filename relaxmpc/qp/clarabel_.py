"""Clarabel (interior point, conic) through its own API: bounds, general rows and the
second-order cones of the "norm" input set."""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp

from .form import QP, QPResult, as_library_qp

STATUS = {"Solved": "optimal", "AlmostSolved": "optimal_inaccurate", "MaxIterations": "max_iterations",
          "MaxTime": "time_limit", "PrimalInfeasible": "infeasible", "AlmostPrimalInfeasible": "infeasible"}


def settings(clarabel):
    """Clarabel settings for the project's QPs: tolerances 1e-10, no presolve, quiet."""
    s = clarabel.DefaultSettings()
    s.verbose = False
    s.tol_gap_abs = s.tol_gap_rel = s.tol_feas = 1e-10
    s.tol_ktratio = 1e-8
    s.presolve_enable = False
    return s


class ClarabelRoute:
    """Any :class:`~relaxmpc.qp.QP` on Clarabel, on a solver built for each QP (see its ``solve``)."""

    def __init__(self):
        import clarabel

        self.clarabel = clarabel
        self.solver = None

    def _conic_form(self, qp: QP):
        cl = self.clarabel
        n = qp.n
        blocks, rhs, cones = [], [], []
        I = sp.eye(n, format="csr")
        eq_rows = np.zeros(0, dtype=bool)
        if qp.A is not None:
            A = sp.csr_matrix(qp.A)
            eq_rows = np.isfinite(qp.l) & np.isfinite(qp.u) & (qp.l == qp.u)
            if np.any(eq_rows):
                blocks.append(A[np.flatnonzero(eq_rows)])
                rhs.append(qp.u[eq_rows])
                cones.append(cl.ZeroConeT(int(eq_rows.sum())))
        ineq, ineq_rhs = [], []
        up, lo = np.isfinite(qp.ub), np.isfinite(qp.lb)
        ineq += [I[np.flatnonzero(up)], -I[np.flatnonzero(lo)]]
        ineq_rhs += [qp.ub[up], -qp.lb[lo]]
        if qp.A is not None:
            A = sp.csr_matrix(qp.A)
            rows_u = np.isfinite(qp.u) & ~eq_rows
            rows_l = np.isfinite(qp.l) & ~eq_rows
            ineq += [A[np.flatnonzero(rows_u)], -A[np.flatnonzero(rows_l)]]
            ineq_rhs += [qp.u[rows_u], -qp.l[rows_l]]
        count = sum(b.shape[0] for b in ineq)
        if count:
            blocks += ineq
            rhs += ineq_rhs
            cones.append(cl.NonnegativeConeT(count))
        if qp.cones is not None:
            M, e, rho = qp.cones
            M = sp.csr_matrix(M)
            for c in range(len(rho)):
                blocks.append(sp.vstack([sp.csr_matrix((1, n)), -M[2 * c:2 * c + 2]]))
                rhs.append(np.concatenate([[rho[c]], e[2 * c:2 * c + 2]]))
                cones.append(cl.SecondOrderConeT(3))
        Ac = sp.csc_matrix(sp.vstack(blocks)) if blocks else sp.csc_matrix((0, n))
        Ac.sort_indices()
        b = np.concatenate(rhs) if rhs else np.zeros(0)
        return Ac, b, cones

    def solve(self, step_qp) -> QPResult:
        """Solve a :class:`~relaxmpc.qp.StepQP` (or a :class:`~relaxmpc.qp.QP`) with Clarabel
        (cones allowed); the answer depends on this QP only, never on the QPs solved before."""
        qp, n_out = as_library_qp(step_qp)
        start = time.perf_counter()
        P = sp.triu(sp.csc_matrix(qp.P), format="csc")
        P.sort_indices()
        Ac, b, cones = self._conic_form(qp)
        # A fresh solver every time. Clarabel's in-place update keeps the equilibration scaling of
        # the data it was built with, and the route object is shared by every problem of one
        # shape in the process, so updates made an answer depend on what was solved before (a
        # norm-set SCP that failed only after other tests); building costs no measurable time
        # here (N = 3 and N = 20 norm-set SCP solves: the same CPU time within noise).
        self.solver = self.clarabel.DefaultSolver(P, qp.q, Ac, b, cones, settings(self.clarabel))
        sol = self.solver.solve()
        wall = time.perf_counter() - start
        name = str(sol.status)
        mapped = STATUS.get(name, "solver_error")
        z = np.array(sol.x[:n_out]) if mapped in ("optimal", "optimal_inaccurate", "max_iterations") else None
        return QPResult(z, mapped, int(sol.iterations), float(sol.solve_time), "" if mapped == "optimal" else name,
                        wall_time=wall, route="clarabel")
