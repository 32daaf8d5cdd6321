"""The compiled QP routes on the block layout: ``block-activeset``, ``block-dual``, ``block-ipm``
and their chain ``block`` (``relaxmpc.kernels.chain``), exact or polished to exactness, on the
step QP's block Hessian.

They take soft rows "hard first": the rows' hard solution is the penalty QP's solution exactly when
it exists with every row multiplier at most the penalty μ (the slack's cost slope at zero). When
it does not (a linearization the trust region cannot meet, or a row not worth its penalty), the
routes with the interior-point method (``block``, ``block-ipm``) solve the penalty QP itself
(``relaxmpc.kernels.chain``, path PENALTY); where that fails too, or the Hessian is not positive
definite, the route declines and the chain hands the QP to its fallback (PIQP), which solves the
penalty QP with slack variables.
"""

from __future__ import annotations

import time

import numpy as np

from ..kernels import chain
from .form import QPResult, StepQP
from .routes import ROUTES, get_solver

ROUTE_OF_PATH = {chain.CLOSED_FORM: "block-activeset", chain.ACTIVE_SET: "block-activeset",
                 chain.DUAL: "block-dual", chain.INTERIOR_POLISHED: "block-ipm", chain.INTERIOR: "block-ipm",
                 chain.PENALTY: "block-ipm"}


_NO_ACTIVE_ROWS = np.zeros(0, np.int8)
SKIP_AFTER = 2  # consecutive declines from violated soft rows after which the fallback goes first ...
MAX_SKIP = 16  # ... for 1, 2, 4, ... QPs (at most this many) before the next compiled attempt

_NO_ROWS = (np.zeros(1, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros(0), np.zeros(0, np.int64),
            np.zeros(0, np.int8))


def _f64(a) -> np.ndarray:
    """A C-contiguous float64 array (no copy when it already is one)."""
    if isinstance(a, np.ndarray) and a.dtype == np.float64 and a.flags.c_contiguous:
        return a
    return np.ascontiguousarray(a, dtype=float)


class BlockRoute:
    """One compiled route (or the chain) for QPs of one layout, warm-started from the previous
    QP's working set."""

    def __init__(self, name: str):
        entry = ROUTES[name]
        self.name, self.methods, self.fallback = name, entry.methods, entry.fallback
        self.act = None
        self.ract_by_origin = _NO_ACTIVE_ROWS  # the last QP's active rows, indexed by origin
        self.work = None
        self.fallback_store: dict = {}
        self.declined = 0  # consecutive QPs with violated soft rows this route declined
        self.skipping = 0  # QPs the fallback takes first before the next compiled attempt

    def reset(self) -> None:
        """Forget the previous QP's working set and the fallback's solvers (a new SCP run starts
        without a prediction, and its answer does not depend on the runs before it)."""
        self.act = None
        self.ract_by_origin = _NO_ACTIVE_ROWS
        self.declined = self.skipping = 0
        self.fallback_store.clear()

    def _work(self, layout):
        if self.work is None or self.work[0] is not layout:
            F, b, m, n = layout.n_followers, layout.block, layout.n_off, layout.n
            layt = (layout.zindex, layout.block_of, layout.local_of, layout.position, layout.colptr, layout.rows,
                    layout.slot, layout.structural)
            self.work = (layout, layt, np.empty((F, b, b)), np.empty((F, b, b)), np.empty((F, b, b)),
                         np.empty((m, b, b)), np.empty((m, b, b)), np.empty((m, b, b)), np.full(n, np.inf),
                         np.full(n, -np.inf), np.zeros(2 * n, np.int8))
            self.act = None
        return self.work[1:]

    def solve(self, qp: StepQP) -> QPResult:
        """Solve the step QP (its rows' ``origin`` map the warm start across QPs whose screened
        rows differ); declined QPs go to the fallback route, if any."""
        start = time.perf_counter()
        if qp.cones is not None:
            return self._decline(qp, start, "second-order cones")
        if qp.cost_rows:
            return self._decline(qp, start, "an l1 cost term's rows (never hard)")
        violated = qp.n_rows > 0 and qp.soft and bool(np.any(qp.upper < 0.0))
        if not violated:
            self.declined = self.skipping = 0
        elif self.skipping > 0 and self.fallback is not None:
            # the last compiled attempts at QPs from violated rows failed: while the rows stay
            # violated, the fallback takes the next ones first, then a compiled attempt again
            # (the penalty and the linearization move, and the attempts that fail are the
            # expensive ones: each skip doubles the next, up to MAX_SKIP)
            self.skipping -= 1
            return self._decline(qp, start, "violated soft rows, as in the previous QPs", count=False)
        lay = qp.H.layout
        layt, fdiag, rdiag, kdiag, foff, roff, koff, inf, minus_inf, no_act = self._work(lay)
        H = qp.H
        if qp.factor is not None:
            fdiag, foff = qp.factor
        elif not chain.factor(H.diag, H.off, fdiag, foff, layt):
            return self._decline(qp, start, "the Hessian is not positive definite")
        n = qp.n
        dlo = minus_inf if qp.dlo is None else qp.dlo
        dhi = inf if qp.dhi is None else qp.dhi
        if qp.n_rows:
            R = qp.rows.tocsr()
            rind, ridx = R.indptr.astype(np.int64), R.indices.astype(np.int64)
            rdat, ru = np.ascontiguousarray(R.data, dtype=float), np.ascontiguousarray(qp.upper, dtype=float)
            origin = np.arange(ru.size) if qp.origin is None else np.asarray(qp.origin, dtype=np.int64)
            known = self.ract_by_origin
            ract = np.zeros(origin.size, np.int8)
            inside = origin < known.size
            ract[inside] = known[origin[inside]]
        else:
            rind, ridx, rdat, ru, origin, ract = _NO_ROWS
        nr = ru.size
        has_act = self.act is not None and self.act.size == 2 * n
        act = self.act if has_act else no_act
        path, step, act2, ract2, rmult, faces, its = chain.step_qp(
            H.diag, H.off, fdiag, foff, layt, _f64(qp.g), _f64(qp.lo), _f64(qp.hi), _f64(dlo), _f64(dhi), qp.width,
            rind, ridx, rdat, ru, act, ract, has_act, rdiag, roff, kdiag, koff, self.methods, chain.DUAL_MAX_VARS,
            True, float(qp.penalty) if nr and qp.soft else np.inf, float(qp.slack_curvature))
        if path == chain.FAILED:
            return self._decline(qp, start, "every compiled method failed", faces + its, count=violated)
        self.declined = self.skipping = 0
        self.act = None if path == chain.CLOSED_FORM else act2
        if nr:
            known = np.zeros(int(origin.max()) + 1, np.int8)
            known[origin] = ract2
            self.ract_by_origin = known
        wall = time.perf_counter() - start
        return QPResult(step, "optimal", int(faces + its), wall, wall_time=wall, route=ROUTE_OF_PATH[path])

    def _decline(self, qp: StepQP, start: float, why: str, iterations: int = 0, count: bool = False) -> QPResult:
        self.act = None
        if count:
            self.declined += 1
            if self.declined >= SKIP_AFTER:
                self.skipping = min(2 ** (self.declined - SKIP_AFTER), MAX_SKIP)
        if self.fallback is None:
            wall = time.perf_counter() - start
            return QPResult(None, "solver_error", iterations, wall, f"{self.name} declined: {why}", wall_time=wall,
                            route=self.name)
        solver = get_solver(self.fallback, ("fallback", qp.n, qp.n_rows), self.fallback_store)
        out = solver.solve(qp)
        out.iterations += iterations
        if not out.message and not out.success:
            out.message = f"{self.name} declined ({why}); {self.fallback}: {out.status}"
        return out
