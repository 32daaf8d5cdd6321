"""DAQP (dense dual active set) through its own API: the fastest route for small QPs, exact to
rounding where interior-point routes stop at their tolerance."""

from __future__ import annotations

import time

import numpy as np

from ..errors import UnsupportedProblemError
from . import QP, QPResult, dense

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

    def solve(self, qp: QP) -> QPResult:
        """Solve a box/linear :class:`~relaxmpc.qp.QP` with DAQP (dense active set, warm-started from
        the previous active set): a :class:`~relaxmpc.qp.QPResult`.
        """
        if qp.cones is not None:
            raise UnsupportedProblemError("native-daqp", ["second-order cones (input_set 'norm')"])
        start = time.perf_counter()
        H = dense(qp.P)
        A = np.zeros((0, qp.n)) if qp.A is None else np.ascontiguousarray(dense(qp.A))
        upper = qp.ub if qp.A is None else np.concatenate([qp.ub, qp.u])
        lower = qp.lb if qp.A is None else np.concatenate([qp.lb, qp.l])
        known = self.sense is not None and len(self.sense) == len(upper)
        sense = self.sense if known else np.zeros(len(upper), dtype=np.int32)
        x, _, flag, info = self.daqp.solve(H, qp.q, A, upper, lower, sense.copy(), **TOLERANCES)
        if int(flag) < 0 and known:  # a stale active set: solve cold
            x, _, flag, info = self.daqp.solve(H, qp.q, A, upper, lower, **TOLERANCES)
        wall = time.perf_counter() - start
        status = STATUS.get(int(flag), "solver_error")
        if status == "optimal":
            self.sense = (np.abs(np.asarray(info["lam"])) > 0).astype(np.int32)
        z = np.array(x) if status in ("optimal", "max_iterations") else None
        return QPResult(z, status, int(info["iterations"]), float(info["solve_time"]) + float(info["setup_time"]),
                        "" if status == "optimal" else f"exitflag {flag}", wall_time=wall)


class DaqpLeastDistanceQP:
    """The SCP step QP as a least-distance problem, ``min ½|w|² + fᵀw`` s.t. ``lower <= A w <= upper``
    (see :func:`relaxmpc.kernels.distance.least_distance`), on a persistent DAQP workspace.

    DAQP works on this form internally; giving it the factorized problem keeps its Hessian
    constant (I), so an update only replaces A, f and the bounds and starts from the previous
    active set."""

    def __init__(self, n_vars: int):
        import daqp

        self.daqp, self.n = daqp, n_vars
        self.model = None

    def _setup(self, A, f, upper, lower):
        self.model = self.daqp.Model()
        self.model.setup(np.eye(self.n), f, A, upper, lower)
        self.model.settings = dict(TOLERANCES)

    def solve(self, A, f, upper, lower) -> QPResult:
        """Solve the least-distance step QP with the given data, from the previous active set: a
        :class:`~relaxmpc.qp.QPResult` whose ``z`` is w."""
        if self.model is None:
            self._setup(A, f, upper, lower)
        else:
            self.model.update(A=A, f=f, bupper=upper, blower=lower)
        w, _, flag, info = self.model.solve()
        if flag < 0:  # a stale active set: solve cold
            self._setup(A, f, upper, lower)
            w, _, flag, info = self.model.solve()
        status = STATUS.get(int(flag), "solver_error")
        solve_time = info["solve_time"] + info["setup_time"]
        if status == "optimal":
            return QPResult(w, status, info["iterations"], solve_time, wall_time=solve_time)
        w = w if status == "max_iterations" else None
        return QPResult(w, status, int(info["iterations"]), solve_time, f"exitflag {flag}", wall_time=solve_time)
