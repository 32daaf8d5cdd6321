"""The SCP step model on compiled kernels, for the paper's distance problem with box limits
(:func:`~relaxmpc.problems.distance_parts`): the fast path.

The model of J at z, ``m(z + δ) = J(z) + gᵀδ + ½ δᵀHδ``, comes from
:mod:`relaxmpc.kernels.distance` (edge by edge, no Jacobian formed), and the QP is solved in the
step δ, first in closed form when H is positive definite and its unconstrained minimizer is
feasible (then it is the QP's solution). Otherwise:

* ``native-daqp`` (the default up to 64 variables): H dense, the QP in least-distance form on a
  persistent DAQP workspace;
* ``native-piqp`` (the default above): H in band storage, followers in reverse Cuthill-McKee
  order (:mod:`relaxmpc.kernels.banded`; for minimally rigid strips the bandwidth does not grow
  with N). The step is tried on the previous QP's active set, corrected by a few primal-dual
  active-set steps, and kept when it satisfies the QP's optimality conditions; only when that
  fails is PIQP called (sparse, H's fixed pattern, set up once per shape, updated in place).

It is checked against the generic step model (:mod:`relaxmpc.solvers.step_generic`, CVXPY routes)
to 1e-8 in the iterates' objectives.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import scipy.sparse as sp

from ..kernels import banded
from ..kernels import distance as kernels
from ..kernels.banded import BandLayout, BandStepSolver, band_layout
from ..qp.daqp_ import DaqpLeastDistanceQP
from ..qp.piqp_ import PiqpStepQP
from .trust_region import Step

CURVATURE = {"gauss-newton": kernels.GAUSS_NEWTON, "convexified": kernels.CONVEXIFIED, "newton": kernels.NEWTON}
NATIVE_STEP_BACKENDS = ("native-daqp", "native-piqp")
FEASIBILITY_TOL = 1e-12
ROUNDING_TOL = 1e-12  # rate-limit excess accepted as rounding (magnitudes are clipped exactly)
ACTIVE_TOL = 1e-9  # a constraint this close to its bound counts as tight


@dataclass(frozen=True)
class Layout:
    """Shape-only data of the compiled model: edge endpoints, hold matrix, Hessian slots."""

    tail: np.ndarray  # follower index of each edge's first robot (-1: the leader)
    head: np.ndarray
    hold: np.ndarray
    lookup: np.ndarray  # (n, n) slot of each Hessian entry in the output array, -1: not stored
    dense: bool
    pattern: tuple | None  # (indices, indptr): H's structural upper triangle (band layouts, for PIQP)
    band: BandLayout | None = None  # band storage (non-dense layouts)

    @property
    def diagonal(self) -> np.ndarray:
        """Slots of the diagonal entries."""
        return np.diagonal(self.lookup)


@lru_cache(maxsize=64)
def layout(n_robots: int, edges: tuple, prediction_horizon: int, control_horizon: int, dense: bool) -> Layout:
    """The compiled model's layout for one problem shape: dense (row-major n x n) or band storage
    (:func:`relaxmpc.kernels.banded.band_layout`, followers coupled by an edge or equal)."""
    from ..models import hold_matrix

    tail, head = kernels.edge_endpoints(edges)
    F, Nc = n_robots - 1, control_horizon
    n = 2 * F * Nc
    hold = hold_matrix(prediction_horizon, control_horizon)
    if dense:
        return Layout(tail, head, hold, np.arange(n * n).reshape(n, n), True, None)
    coupled = np.eye(F, dtype=bool)
    for a, b in edges:
        if a > 0:
            coupled[a - 1, b - 1] = coupled[b - 1, a - 1] = True
    band = band_layout(coupled, Nc)
    return Layout(tail, head, hold, band.lookup, False, band.pattern, band)


def supports(problem, parts, backend: str) -> bool:
    """Whether this step model solves ``problem`` on ``backend``."""
    return parts is not None and parts.input_set == "box" and backend in NATIVE_STEP_BACKENDS


class NativeWorkspace:
    """One shape's layout, buffers and step QP."""

    def __init__(self, problem, parts, backend: str, dense: bool | None = None):
        n = problem.n_vars
        if dense is None:  # DAQP (least-distance form) and the model alone: dense; PIQP: band
            dense = backend != "native-piqp"
        self.layout = layout(problem.n_robots, parts.edges, problem.prediction_horizon, problem.control_horizon,
                             dense)
        band = self.layout.band
        self.H = np.zeros(n * n if self.layout.dense else band.size)
        self.band = BandStepSolver(band, 2 * problem.n_followers) if band else None
        self.g = np.zeros(n)
        self.n, self.width = n, 2 * problem.n_followers
        self.least_distance = backend == "native-daqp"
        self.A = np.zeros((2 * n, n) if self.least_distance else (0, n))  # least-distance data (DAQP)
        self.f = np.zeros(n)
        if self.least_distance:
            self.qp = DaqpLeastDistanceQP(n)
        elif backend == "native-piqp":
            self.qp = PiqpStepQP(n, problem.increment_matrix, None if self.layout.dense else self.layout.pattern)
        else:  # the model alone
            self.qp = None

    @property
    def basis(self) -> np.ndarray:
        """What maps :meth:`solve_step`'s solution to the step (least-distance form; else empty)."""
        return self.A

    def matrix(self) -> np.ndarray:
        """H as a dense array (view for dense layouts)."""
        if self.layout.dense:
            return self.H.reshape(self.n, self.n)
        return self.sparse_full().toarray()

    def sparse_data(self) -> np.ndarray:
        """H's values on the sparse upper pattern (``layout.pattern``; band layouts)."""
        return self.H[self.layout.band.gather]

    def sparse_full(self) -> sp.csc_matrix:
        """H (band layout) as a full symmetric CSC matrix."""
        indices, indptr = self.layout.pattern
        upper = sp.csc_matrix((self.sparse_data(), indices, indptr), shape=(self.n, self.n))
        return sp.csc_matrix(upper + sp.triu(upper, 1).T)

    def positive_definite(self) -> bool:
        """Whether the band H is positive definite (its Cholesky factor is then kept)."""
        return self.band.positive_definite(self.H)

    def solve_step(self, upper, lower):
        """The step QP's solution (None on failure) and the QP result; ``upper``, ``lower`` from
        :func:`~relaxmpc.kernels.distance.step_bounds` (least-distance data already in A, f;
        the solution is then w, and the step ``A[:n] w``: see :attr:`basis`)."""
        n = self.n
        if self.least_distance:
            out = self.qp.solve(self.A, self.f, upper, lower)
            return out.z, out
        H = self.H.reshape(n, n) if self.layout.dense else self.sparse_data()
        out = self.qp.solve(H, self.g, lower[:n], upper[:n], lower[n:], upper[n:])
        if self.band and out.z is not None:
            self.band.remember(out.z, lower[:n], upper[:n], lower[n:], upper[n:])
        return out.z, out

    def band_step(self, definite: bool, upper, lower):
        """Band layouts: the QP's solution without PIQP when H is positive definite and either
        its unconstrained minimizer is feasible or an active set predicted from the previous QP
        (the first time: the constraints tight at z) is optimal after at most a few
        corrections (None otherwise)."""
        if not definite:
            return None
        n, g = self.n, self.g
        lo, hi, dlo, dhi = lower[:n], upper[:n], lower[n:], upper[n:]
        step = self.band.free_step(g)
        Dstep = self.band.rate_rows(step)
        tol = FEASIBILITY_TOL
        if np.all(step <= hi + tol) and np.all(step >= lo - tol) and np.all(Dstep <= dhi + tol) and \
                np.all(Dstep >= dlo - tol):
            self.band.active = None
            return step
        if self.band.active is None:  # no QP solved yet: start from the constraints tight at z
            self.band.remember(np.zeros(n), lo, hi, dlo, dhi)
        return self.band.predicted_step(self.H, g, lo, hi, dlo, dhi)


def workspace_key(problem, backend: str) -> tuple:
    return ("scp-native", problem.shape_key(), backend)


_prepare_dense_step, _advance = kernels.prepare_dense_step, kernels.advance
_SHARED: dict = {}
kernels.warm_up()  # at import: the first timed solve should not load the compiled kernels
banded.warm_up()


def get_workspace(problem, parts, backend: str, workspace: dict | None) -> NativeWorkspace:
    key = workspace_key(problem, backend)
    store = workspace if workspace is not None else _SHARED
    if key not in store:
        if workspace is None and len(_SHARED) >= 64:
            _SHARED.clear()
        store[key] = NativeWorkspace(problem, parts, backend)
    return store[key]


def band_model(ws: NativeWorkspace, problem, parts, z, X, res, inc, curvature: int) -> bool:
    """Fill ``ws.H``, ``ws.g`` (band layout) with the model at z, chosen as
    :func:`~relaxmpc.kernels.distance.prepare_dense_step` chooses it for dense layouts: the Newton
    model when its Hessian is positive definite, else with the constraints tight at z stiffened,
    else the convexified model. Returns whether the H left is positive definite (its Cholesky
    factor is then kept)."""
    lay, H, g = ws.layout, ws.H, ws.g
    args = (X, res, inc, lay.hold, lay.tail, lay.head, parts.q, parts.r, problem.sample_time)
    kernels.model(*args, curvature, lay.lookup, H, g)
    if curvature != kernels.NEWTON:
        return ws.positive_definite()
    if ws.positive_definite():
        return True
    weight = max(1.0, float(np.max(np.abs(H[lay.diagonal]))))
    if kernels.stiffen_active(z, inc, parts.v_lim, parts.rate_limit, ws.width, ACTIVE_TOL, weight,
                              lay.lookup, H) and ws.positive_definite():
        return True
    kernels.model(*args, kernels.CONVEXIFIED, lay.lookup, H, g)
    return ws.positive_definite()


class NativeDistanceStep:
    """The step-model protocol of :mod:`relaxmpc.solvers.trust_region` on the compiled kernels."""

    def __init__(self, problem, parts, backend: str, model: str, workspace: dict | None):
        ws = get_workspace(problem, parts, backend, workspace)
        self.problem, self.parts, self.ws = problem, parts, ws
        lay = ws.layout
        self.curvature = CURVATURE[model]
        n = ws.n
        self.free = parts.free_features
        self.targets = parts.squared_targets
        self.previous = np.ascontiguousarray(problem.previous_inputs[1:].reshape(-1))
        self.X, self.res, self.inc = np.empty_like(self.free), np.empty(self.free.shape[:2]), np.empty(n)
        self.X_new, self.res_new, self.inc_new = np.empty_like(self.X), np.empty_like(self.res), np.empty(n)
        self.upper, self.lower = np.empty(2 * n), np.empty(2 * n)
        self.no_basis = ws.A[:0]
        self.closed_form = 0
        self.verified_before = ws.band.verified if ws.band else 0
        if ws.band:  # no active set carried over from another solve: each call stands alone
            ws.band.active = None
        self.Te = problem.sample_time
        self.z = None
        self.z_new = None
        del lay

    def _evaluate(self, z, X, res, inc) -> float:
        p, lay = self.parts, self.ws.layout
        return kernels.objective(z, self.free, lay.hold, lay.tail, lay.head, self.targets, self.previous, p.q, p.r,
                                 self.problem.sample_time, X, res, inc)

    def start(self, z0):
        self.z = np.ascontiguousarray(z0, dtype=float).copy()
        p = self.parts
        feasible = kernels.box_violation(self.z, self.previous, p.v_lim, p.rate_limit, self.ws.width) <= 1e-9
        return self._evaluate(self.z, self.X, self.res, self.inc), feasible

    def restart(self):
        self.z = self.problem.interior_point()
        return self._evaluate(self.z, self.X, self.res, self.inc), self.z

    def step(self, radius: float, feasible: bool) -> Step:
        ws, p, lay = self.ws, self.parts, self.ws.layout
        z = self.z
        H, g, upper, lower = ws.H, ws.g, self.upper, self.lower
        v, rate, Te = p.v_lim, p.rate_limit, self.Te
        qp_iterations, qp_time = 0, 0.0
        if lay.dense:
            _, _, inside, step = _prepare_dense_step(
                z, self.X, self.res, self.inc, lay.hold, lay.tail, lay.head, p.q, p.r, Te, v, rate, radius,
                self.curvature, lay.lookup, H, g, upper, lower, ws.A, ws.f, FEASIBILITY_TOL, ACTIVE_TOL,
                ws.least_distance)
        else:
            kernels.step_bounds(z, self.inc, v, rate, radius, upper, lower)
            definite = band_model(ws, self.problem, p, z, self.X, self.res, self.inc, self.curvature)
            step = ws.band_step(definite, upper, lower)
            inside = step is not None
        if inside:
            self.closed_form += 1
        else:
            step, out = ws.solve_step(upper, lower)
            qp_iterations, qp_time = out.iterations, out.solve_time
            if step is None:
                return Step(None, qp_iterations=qp_iterations, qp_time=qp_time, failure=out)
        J_new = None
        if lay.dense:
            z_new, step, predicted, size, violation, J_new = _advance(
                z, step, self.no_basis if inside else ws.A, H, g, v, rate, self.free, lay.hold, lay.tail,
                lay.head, self.targets, self.previous, p.q, p.r, Te, self.X_new, self.res_new, self.inc_new)
        else:
            z_new = np.clip(z + step, -v, v)
            step = z_new - z
            predicted = -float(g @ step + 0.5 * step @ ws.band.product(H, step))
            size = float(np.max(np.abs(step)))
            violation = kernels.box_violation(z_new, self.previous, v, rate, ws.width)
        if violation > ROUNDING_TOL:  # the QP solution left the feasible set by more than rounding
            z_new = self.problem.repair(z_new)
            step = z_new - z
            Hs = ws.matrix() @ step if lay.dense else ws.band.product(H, step)
            predicted = -float(g @ step + 0.5 * step @ Hs)
            size = float(np.max(np.abs(step)))
            J_new = None
        self.z_new = z_new
        return Step(z_new, size, predicted, J_new, qp_iterations, qp_time)

    def evaluate(self) -> float:
        return self._evaluate(self.z_new, self.X_new, self.res_new, self.inc_new)

    def accept(self) -> None:
        self.z = self.z_new
        self.X, self.X_new, self.res, self.res_new, self.inc, self.inc_new = (
            self.X_new, self.X, self.res_new, self.res, self.inc_new, self.inc)

    def stats(self) -> dict:
        ws = self.ws
        return {"closed_form_steps": self.closed_form,
                "active_set_steps": ws.band.verified - self.verified_before if ws.band else 0}
