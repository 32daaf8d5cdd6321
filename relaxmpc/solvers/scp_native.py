"""The trust-region SCP of :mod:`relaxmpc.solvers.scp` on compiled model evaluations and step QPs
in P-form (the fast path for distance problems with box inputs).

The iteration is the same as :func:`~relaxmpc.solvers.scp.solve_scp`'s (same model, ratio test,
radius updates, stopping rule and history), but the model of J at z,

    m(z + δ) = J(z) + gᵀδ + ½ δᵀHδ,

comes from :mod:`relaxmpc.backends.kernels` (edge by edge, no Jacobian formed), and the QP is
solved in the step δ, first in closed form when H is positive definite and its unconstrained
minimizer is feasible (then it is the QP's solution). Otherwise:

* ``native-daqp`` (the default up to 64 variables): H dense, the QP in least-distance form on a
  persistent DAQP workspace;
* ``native-piqp`` (the default above): H in band storage, followers in reverse Cuthill-McKee
  order (:mod:`relaxmpc.backends.banded`; for minimally rigid strips the bandwidth does not grow
  with N). The step is tried on the previous QP's active set, corrected by a few primal-dual
  active-set steps, and kept when it satisfies the QP's optimality conditions; only when that
  fails is PIQP called (sparse, H's fixed pattern, set up once per shape, updated in place).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import scipy.sparse as sp

from ..backends import banded, kernels
from ..backends.banded import BandLayout, BandStepSolver, band_layout
from ..backends.native import DaqpLeastDistanceQP, PiqpStepQP
from ..problems import DistanceMPC
from . import trust_region
from .result import SolveResult

CURVATURE = {"gauss-newton": kernels.GAUSS_NEWTON, "convexified": kernels.CONVEXIFIED, "newton": kernels.NEWTON}
NATIVE_STEP_BACKENDS = ("native-daqp", "native-piqp")
FEASIBILITY_TOL = 1e-12
ROUNDING_TOL = 1e-12  # rate-limit excess accepted as rounding (magnitudes are clipped exactly)
ACTIVE_TOL = 1e-9  # a constraint this close to its bound counts as tight


@dataclass(frozen=True)
class _Layout:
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
def layout(structure_key: tuple, dense: bool) -> _Layout:
    """The compiled model's layout for one problem shape: dense (row-major n x n) or band storage
    (:func:`relaxmpc.backends.banded.band_layout`, followers coupled by an edge or equal)."""
    from ..problems import _structure

    _, N, edges, Np, Nc = structure_key
    st = _structure(structure_key)
    tail = np.array([a - 1 for a, _ in edges], dtype=np.int64)
    head = np.array([b - 1 for _, b in edges], dtype=np.int64)
    F = N - 1
    n = 2 * F * Nc
    hold = np.array(st.hold, dtype=float)
    if dense:
        return _Layout(tail, head, hold, np.arange(n * n).reshape(n, n), True, None)
    coupled = np.eye(F, dtype=bool)
    for a, b in edges:
        if a > 0:
            coupled[a - 1, b - 1] = coupled[b - 1, a - 1] = True
    band = band_layout(coupled, Nc)
    return _Layout(tail, head, hold, band.lookup, False, band.pattern, band)


def supports(problem, backend: str) -> bool:
    """Whether the fast path solves this problem on this backend."""
    return isinstance(problem, DistanceMPC) and problem.input_set == "box" and backend in NATIVE_STEP_BACKENDS


class _Workspace:
    """One shape's layout, buffers and step QP."""

    def __init__(self, problem: DistanceMPC, backend: str, dense: bool | None = None):
        from .qp import residual_qp_shape

        n = problem.n_vars
        key = problem._structure_key()
        if dense is None:  # DAQP (least-distance form) and the model alone: dense; PIQP: band
            dense = backend != "native-piqp"
        self.layout = layout(key, dense)
        band = self.layout.band
        self.H = np.zeros(n * n if self.layout.dense else band.size)
        self.band = BandStepSolver(band, 2 * problem.n_followers) if band else None
        self.g = np.zeros(n)
        self.n, self.width = n, 2 * problem.n_followers
        shape = residual_qp_shape(problem, trust_region=True)
        self.least_distance = backend == "native-daqp"
        # least-distance data (DAQP only; empty otherwise)
        self.A = np.zeros((2 * n, n) if self.least_distance else (0, n))
        self.f = np.zeros(n)
        if self.least_distance:
            self.qp = DaqpLeastDistanceQP(shape)
        elif backend == "native-piqp":
            self.qp = PiqpStepQP(shape, None if self.layout.dense else self.layout.pattern)
        else:  # the model alone (dense), for the residual-form QP routes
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
        :func:`~relaxmpc.backends.kernels.step_bounds` (least-distance data already in A, f;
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


def workspace_key(problem: DistanceMPC, backend: str) -> tuple:
    return ("scp-native", problem.shape_key(), backend)


def _workspace(problem: DistanceMPC, backend: str, workspace: dict | None) -> _Workspace:
    key = workspace_key(problem, backend)
    store = workspace if workspace is not None else _SHARED
    if key not in store:
        if workspace is None and len(_SHARED) >= 64:
            _SHARED.clear()
        store[key] = _Workspace(problem, backend)
    return store[key]


_SHARED: dict = {}
kernels.warm_up()  # at import: the first timed solve should not load the compiled kernels
banded.warm_up()


def band_model(ws: _Workspace, problem: DistanceMPC, z, X, res, inc, curvature: int) -> bool:
    """Fill ``ws.H``, ``ws.g`` (band layout) with the model at z, chosen as
    :func:`~relaxmpc.backends.kernels.prepare_dense_step` chooses it for dense layouts: the Newton
    model when its Hessian is positive definite, else with the constraints tight at z stiffened,
    else the convexified model. Returns whether the H left is positive definite (its Cholesky
    factor is then kept)."""
    lay, H, g = ws.layout, ws.H, ws.g
    args = (X, res, inc, lay.hold, lay.tail, lay.head, problem.q, problem.r, problem.sample_time)
    kernels.model(*args, curvature, lay.lookup, H, g)
    if curvature != kernels.NEWTON:
        return ws.positive_definite()
    if ws.positive_definite():
        return True
    weight = max(1.0, float(np.max(np.abs(H[lay.diagonal]))))
    if kernels.stiffen_active(z, inc, problem.v_lim, problem.rate_limit, ws.width, ACTIVE_TOL, weight,
                              lay.lookup, H) and ws.positive_definite():
        return True
    kernels.model(*args, kernels.CONVEXIFIED, lay.lookup, H, g)
    return ws.positive_definite()


def dense_model(problem: DistanceMPC, z: np.ndarray, curvature: int) -> tuple[np.ndarray, np.ndarray]:
    """The model's dense Hessian and gradient at z, chosen as the fast path chooses it (for the QP
    routes that take the residual form; see :func:`~relaxmpc.solvers.scp.solve_scp`)."""
    ws = _workspace(problem, "model-only", None)
    lay, n = ws.layout, problem.n_vars
    free = problem.free_features
    X, res, inc = np.empty_like(free), np.empty(free.shape[:2]), np.empty(n)
    q, r, Te = problem.q, problem.r, problem.sample_time
    kernels.objective(z, free, lay.hold, lay.tail, lay.head, problem._squared_targets,
                      problem.previous_inputs[1:].reshape(-1), q, r, Te, X, res, inc)
    upper, lower = np.empty(2 * n), np.empty(2 * n)
    kernels.prepare_dense_step(z, X, res, inc, lay.hold, lay.tail, lay.head, q, r, Te, problem.v_lim,
                               problem.rate_limit, np.inf, curvature, lay.lookup, ws.H, ws.g, upper, lower,
                               ws.A, ws.f, FEASIBILITY_TOL, ACTIVE_TOL, False)
    return ws.matrix().copy(), ws.g.copy()


def solve_scp_native(problem: DistanceMPC, backend: str, settings, initial_guess=None,
                     workspace: dict | None = None) -> SolveResult:
    """One SCP run from one start (``settings.starts`` is handled by the caller)."""
    start = time.perf_counter()
    ws = _workspace(problem, backend, workspace)
    lay = ws.layout
    curvature = CURVATURE[settings.model]
    n, width = ws.n, ws.width
    q, r, Te, v, rate = problem.q, problem.r, problem.sample_time, problem.v_lim, problem.rate_limit
    free = problem.free_features
    targets = problem._squared_targets
    previous = problem.previous_inputs[1:].reshape(-1)
    hold, tail, head = lay.hold, lay.tail, lay.head

    def evaluate(z, X, res, inc):
        return kernels.objective(z, free, hold, tail, head, targets, previous, q, r, Te, X, res, inc)

    z = (problem.default_guess() if initial_guess is None else np.asarray(initial_guess, float)).reshape(-1).copy()
    X, res, inc = np.empty_like(free), np.empty(free.shape[:2]), np.empty(n)
    X_new, res_new, inc_new = np.empty_like(X), np.empty_like(res), np.empty_like(inc)
    radius = settings.initial_radius or v
    max_radius = settings.max_radius or 2.0 * v
    feasible = kernels.box_violation(z, previous, v, rate, width) <= 1e-9
    J = evaluate(z, X, res, inc)
    history: list[dict] = [trust_region.record(0, J, radius)]
    qp_iterations, qp_time, closed_form = 0, 0.0, 0
    status, message = trust_region.unfinished(settings)
    H, g = ws.H, ws.g
    upper, lower = np.empty(2 * n), np.empty(2 * n)
    verified_before = ws.band.verified if ws.band else 0
    no_basis = ws.A[:0]
    if ws.band:  # no active set carried over from another solve: each call stands alone
        ws.band.active = None
    for iteration in range(1, settings.max_iterations + 1):
        used_radius = radius if feasible else v + float(np.max(np.abs(z))) + 1.0
        if lay.dense:
            _, _, inside, step = kernels.prepare_dense_step(
                z, X, res, inc, hold, tail, head, q, r, Te, v, rate, used_radius, curvature,
                lay.lookup, H, g, upper, lower, ws.A, ws.f, FEASIBILITY_TOL, ACTIVE_TOL, ws.least_distance)
        else:
            kernels.step_bounds(z, inc, v, rate, used_radius, upper, lower)
            definite = band_model(ws, problem, z, X, res, inc, curvature)
            step = ws.band_step(definite, upper, lower)
            inside = step is not None
        if inside:
            closed_form += 1
        else:
            step, out = ws.solve_step(upper, lower)
            qp_iterations += out.iterations
            qp_time += out.solve_time
            if step is None:
                if not feasible:  # restart once from a strictly feasible point
                    z = problem.interior_point()
                    J = evaluate(z, X, res, inc)
                    feasible = True
                    history.append(trust_region.record(iteration, J, used_radius, step=np.nan))
                    continue
                status, message = trust_region.qp_failed(out, iteration)
                break
        if lay.dense:
            z_new, step, predicted, step_size, violation, J_new = kernels.advance(
                z, step, no_basis if inside else ws.basis, H, g, v, rate, free, hold, tail, head, targets,
                previous, q, r, Te, X_new, res_new, inc_new)
        else:
            z_new = np.clip(z + step, -v, v)
            step = z_new - z
            predicted = -float(g @ step + 0.5 * step @ ws.band.product(H, step))
            step_size = float(np.max(np.abs(step)))
            violation = kernels.box_violation(z_new, previous, v, rate, width)
            J_new = None
        if violation > ROUNDING_TOL:  # the QP solution left the feasible set by more than rounding
            z_new = problem.repair(z_new)
            step = z_new - z
            Hs = ws.matrix() @ step if lay.dense else ws.band.product(H, step)
            predicted = -float(g @ step + 0.5 * step @ Hs)
            step_size = float(np.max(np.abs(step)))
            J_new = None
        if trust_region.converged(settings, feasible, predicted, step_size, J):
            status, message = trust_region.CONVERGED
            history.append(trust_region.record(iteration, J, used_radius, step_size, predicted, accepted=False))
            break
        if J_new is None:
            J_new = evaluate(z_new, X_new, res_new, inc_new)
        actual = J - J_new
        accepted, radius = trust_region.ratio_test(settings, feasible, predicted, actual, radius, step_size,
                                                   max_radius)
        history.append(trust_region.record(iteration, J_new if accepted else J, used_radius, step_size, predicted,
                                            actual, accepted))
        if accepted:
            z, J = z_new, J_new
            X, X_new, res, res_new, inc, inc_new = X_new, X, res_new, res, inc_new, inc
            feasible = True
        if radius < settings.min_radius:
            status, message = trust_region.COLLAPSED
            break
    U = z.reshape(problem.input_shape)
    return SolveResult(status, float(J), U, len(history) - 1, qp_time, method="scp", solver=backend,
                       qp_iterations=qp_iterations, wall_time=time.perf_counter() - start, message=message,
                       history=history, stats={"settings": settings, "closed_form_steps": closed_form,
                                                        "active_set_steps": (ws.band.verified - verified_before
                                                                             if ws.band else 0)})
