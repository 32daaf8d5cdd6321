"""DAQP (dense dual active set) through its own API: exact to rounding where interior-point routes
stop at their tolerance; dense, so for small QPs."""

from __future__ import annotations

import time

import numpy as np

from ..errors import UnsupportedProblemError
from .form import QPResult, as_library_qp, dense

STATUS = {1: "optimal", 2: "optimal", -1: "infeasible", -2: "solver_error", -3: "solver_error",
          -4: "max_iterations", -6: "solver_error"}
TOLERANCES = {"primal_tol": 1e-12, "dual_tol": 1e-12, "iter_limit": 2000}


class DaqpRoute:
    """A dense QP with bounds and general rows; warm-started from the previous QP's active set
    (consecutive SCP or closed-loop QPs change it little)."""

    def __init__(self):
        import daqp

        self.daqp = daqp
        self.sense = None

    def reset(self) -> None:
        """Forget the previous QP's active set: a new SCP run starts cold, as a fresh process does."""
        self.sense = None

    def solve(self, step_qp) -> QPResult:
        """Solve a :class:`~relaxmpc.qp.StepQP` (or a :class:`~relaxmpc.qp.QP`) with DAQP: a
        :class:`~relaxmpc.qp.QPResult`."""
        qp, n = as_library_qp(step_qp, dense_form=True)
        if qp.cones is not None:
            raise UnsupportedProblemError("daqp", ["second-order cones (input_set 'norm')"])
        start = time.perf_counter()
        H = np.ascontiguousarray(dense(qp.P))
        A = np.zeros((0, qp.n)) if qp.A is None else np.ascontiguousarray(dense(qp.A))
        upper = qp.ub if qp.A is None else np.concatenate([qp.ub, qp.u])
        lower = qp.lb if qp.A is None else np.concatenate([qp.lb, qp.l])
        upper = np.where(np.isfinite(upper), upper, 1e30)
        lower = np.where(np.isfinite(lower), lower, -1e30)
        known = self.sense is not None and len(self.sense) == len(upper)
        sense = self.sense if known else np.zeros(len(upper), dtype=np.int32)
        x, _, flag, info = self.daqp.solve(H, qp.q, A, upper, lower, sense.copy(), **TOLERANCES)
        if int(flag) < 0 and known:  # a stale active set: solve cold
            x, _, flag, info = self.daqp.solve(H, qp.q, A, upper, lower, **TOLERANCES)
        wall = time.perf_counter() - start
        status = STATUS.get(int(flag), "solver_error")
        if status == "optimal":
            self.sense = (np.abs(np.asarray(info["lam"])) > 0).astype(np.int32)
        z = np.array(x[:n]) if status in ("optimal", "max_iterations") else None
        return QPResult(z, status, int(info["iterations"]), float(info["solve_time"]) + float(info["setup_time"]),
                        "" if status == "optimal" else f"exitflag {flag}", wall_time=wall, route="daqp")
