"""OSQP (operator splitting, ADMM) through its own API, with solution polishing; bounds become
identity rows (OSQP has no separate variable bounds). First-order: accurate to its tolerances
after polishing, slower than the interior-point and active-set routes on these QPs."""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp

from ..errors import UnsupportedProblemError
from .form import QPResult, as_library_qp, quiet_native_output

STATUS = {1: "optimal", 2: "optimal_inaccurate", 3: "infeasible", 4: "infeasible", 5: "solver_error",
          6: "solver_error", 7: "max_iterations", 8: "time_limit", 9: "solver_error", 10: "solver_error",
          11: "solver_error"}
SETTINGS = dict(verbose=False, eps_abs=1e-10, eps_rel=1e-10, eps_prim_inf=1e-12, eps_dual_inf=1e-12,
                max_iter=40000, polishing=True, polish_refine_iter=10)
INF = 1e30


class OsqpRoute:
    """A QP with bounds and general rows on OSQP, set up afresh for each QP."""

    def __init__(self):
        import osqp

        self.osqp = osqp
        self.solver = None

    def solve(self, step_qp) -> QPResult:
        """Solve a :class:`~relaxmpc.qp.StepQP` (or a :class:`~relaxmpc.qp.QP`) with OSQP: a
        :class:`~relaxmpc.qp.QPResult`."""
        qp, n_out = as_library_qp(step_qp)
        if qp.cones is not None:
            raise UnsupportedProblemError("osqp", ["second-order cones (input_set 'norm')"])
        start = time.perf_counter()
        n = qp.n
        P = sp.triu(sp.csc_matrix(qp.P), format="csc")
        parts = [sp.eye(n, format="csc")]
        lows, ups = [qp.lb], [qp.ub]
        if qp.A is not None:
            parts.append(sp.csc_matrix(qp.A))
            lows.append(qp.l)
            ups.append(qp.u)
        A = sp.vstack(parts, format="csc")
        lower = np.clip(np.concatenate(lows), -INF, INF)
        upper = np.clip(np.concatenate(ups), -INF, INF)
        # set up afresh for every QP: an update in place keeps the previous data's scaling, rho and
        # warm start, and the route object is shared by every problem of one shape in the process,
        # so the status of a QP depended on what was solved before it
        self.solver = self.osqp.OSQP()
        self.solver.setup(P, np.asarray(qp.q, dtype=float), A, lower, upper, **SETTINGS)
        with quiet_native_output():
            res = self.solver.solve(raise_error=False)
        wall = time.perf_counter() - start
        status = STATUS.get(int(res.info.status_val), "solver_error")
        z = np.array(res.x[:n_out]) if status in ("optimal", "optimal_inaccurate", "max_iterations") else None
        if z is not None and not np.all(np.isfinite(z)):
            z, status = None, "solver_error"
        return QPResult(z, status, int(res.info.iter), float(res.info.solve_time), "" if status == "optimal"
                        else str(res.info.status), wall_time=wall, route="osqp")
