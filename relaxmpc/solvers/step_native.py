"""The SCP step model on compiled kernels, for the paper's distance problem with box limits
(:func:`~relaxmpc.modelling.problems.distance_parts`): the fast path.

The model of J at z, ``m(z + δ) = J(z) + gᵀδ + ½ δᵀHδ``, comes from
:mod:`relaxmpc.kernels.distance` (edge by edge, no Jacobian formed), and the QP is solved in the
step δ, first in closed form when H is positive definite and its unconstrained minimizer is
feasible (then it is the QP's solution). Otherwise:

* ``native-piqp`` (the default): H in block storage on the follower graph, followers in
  minimum-degree order (:mod:`relaxmpc.kernels.blocks`). The step is tried on the previous QP's
  active set, corrected by a few primal-dual active-set steps, and kept when it satisfies the
  QP's optimality conditions (:mod:`relaxmpc.kernels.activeset`); else the compiled
  interior-point method's active set is checked the same way (:mod:`relaxmpc.kernels.interior`);
  only when all of that fails is PIQP called (sparse, H's fixed pattern, set up once per
  shape, updated in place). From a feasible start the whole trust-region iteration then runs
  compiled (:func:`relaxmpc.kernels.blockstep.run_loop`), with the same iterates;
* ``native-daqp``: H dense, the QP in least-distance form on a persistent DAQP workspace (the
  dense reference of the compiled step; small problems).

It is checked against the generic step model (:mod:`relaxmpc.solvers.step_generic`, CVXPY routes)
to 1e-8 in the iterates' objectives.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np
import scipy.sparse as sp

from ..kernels import activeset, blocks, blockstep, dual, interior
from ..kernels import distance as kernels
from ..kernels.activeset import ActiveSetQP
from ..kernels.blocks import BlockLayout, block_layout
from ..qp.daqp_ import DaqpLeastDistanceQP
from ..qp.piqp_ import PiqpStepQP
from . import trust_region
from .trust_region import Step

CURVATURE = {"gauss-newton": kernels.GAUSS_NEWTON, "convexified": kernels.CONVEXIFIED, "newton": kernels.NEWTON}
NATIVE_STEP_BACKENDS = ("native-daqp", "native-piqp")
FEASIBILITY_TOL, ROUNDING_TOL, ACTIVE_TOL = blockstep.FEASIBILITY_TOL, blockstep.ROUNDING_TOL, blockstep.ACTIVE_TOL
DOMINATED = ("dominated", "stopped: this start cannot end below a better start's value")


@dataclass(frozen=True)
class Layout:
    """Shape-only data of the compiled model: edge endpoints, hold matrix, and the Hessian's
    storage (dense: ``lookup`` the row-major slot of each entry; else block storage)."""

    tail: np.ndarray  # follower index of each edge's first robot (-1: the leader)
    head: np.ndarray
    hold: np.ndarray
    lookup: np.ndarray | None  # (n, n) slot of each Hessian entry (dense layouts)
    dense: bool
    pattern: tuple | None = None  # (indices, indptr): H's structural upper triangle (block layouts, for PIQP)
    gather: np.ndarray | None = None  # slot of each pattern entry in the flat block storage
    blocks: BlockLayout | None = None

    @property
    def diagonal(self) -> np.ndarray:
        """Slots of the diagonal entries (dense layouts)."""
        return np.diagonal(self.lookup)


@lru_cache(maxsize=64)
def layout(n_robots: int, edges: tuple, prediction_horizon: int, control_horizon: int, dense: bool) -> Layout:
    """The compiled model's layout for one problem shape: dense (row-major n x n) or block storage
    (:func:`relaxmpc.kernels.blocks.block_layout`)."""
    from ..modelling.models import hold_matrix

    tail, head = kernels.edge_endpoints(edges)
    F, Nc = n_robots - 1, control_horizon
    n = 2 * F * Nc
    hold = hold_matrix(prediction_horizon, control_horizon)
    if dense:
        return Layout(tail, head, hold, np.arange(n * n).reshape(n, n), True, None)
    del F, n
    lay = block_layout(n_robots, edges, Nc)
    pattern, gather = lay.sparse_upper()
    return Layout(tail, head, hold, None, False, pattern, gather, lay)


def supports(problem, parts, backend: str) -> bool:
    """Whether this step model solves ``problem`` on ``backend``."""
    return parts is not None and parts.input_set == "box" and backend in NATIVE_STEP_BACKENDS


class NativeWorkspace:
    """One shape's layout, buffers and step QP."""

    def __init__(self, problem, parts, backend: str, dense: bool | None = None):
        n = problem.n_vars
        if dense is None:  # DAQP (least-distance form) and the model alone: dense; PIQP: blocks
            dense = backend != "native-piqp"
        self.layout = layout(problem.n_robots, parts.edges, problem.prediction_horizon, problem.control_horizon,
                             dense)
        lay = self.layout.blocks
        self.g = np.zeros(n)
        self.n, self.width = n, 2 * problem.n_followers
        if lay is None:
            self.H = np.zeros(n * n)
            self.active_set = None
        else:
            F, b = lay.n_followers, lay.block
            self.diag, self.off = np.zeros((F, b, b)), np.zeros((lay.n_off, b, b))
            self.factor_diag, self.factor_off = np.zeros_like(self.diag), np.zeros_like(self.off)
            self.work = tuple(np.zeros_like(a) for _ in range(2) for a in (self.diag, self.off))  # face, interior
            self.full = lay.full
            self.H = None
            self.active_set = ActiveSetQP(lay, self.width)
        self.paths = dict.fromkeys(blockstep.PATHS, 0)
        self.counts = np.zeros(7, dtype=np.int64)  # step_qp paths, face solves, interior-point iterations
        self.least_distance = backend == "native-daqp"
        self.A = np.zeros((2 * n, n) if self.least_distance else (0, n))  # least-distance data (DAQP)
        self.f = np.zeros(n)
        if self.least_distance:
            self.qp = DaqpLeastDistanceQP(n)
        elif backend == "native-piqp":
            self.qp = PiqpStepQP(n, problem.increment_matrix, self.layout.pattern)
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
        """H's values on the sparse upper pattern (``layout.pattern``; block layouts)."""
        return np.concatenate([self.diag.reshape(-1), self.off.reshape(-1)])[self.layout.gather]

    def sparse_full(self) -> sp.csc_matrix:
        """H (block layout) as a full symmetric CSC matrix."""
        indices, indptr = self.layout.pattern
        upper = sp.csc_matrix((self.sparse_data(), indices, indptr), shape=(self.n, self.n))
        return sp.csc_matrix(upper + sp.triu(upper, 1).T)

    def positive_definite(self) -> bool:
        """Whether the block H is positive definite (its Cholesky factor is then kept)."""
        lay = self.layout.blocks
        np.copyto(self.factor_diag, self.diag)
        np.copyto(self.factor_off, self.off)
        return blocks.cholesky(self.factor_diag, self.factor_off, lay.colptr, lay.rows, lay.slot, self.full)

    def free_step(self) -> np.ndarray:
        """The unconstrained minimizer ``-H⁻¹g`` (after a successful :meth:`positive_definite`)."""
        lay = self.layout.blocks
        x = -lay.to_blocks(self.g)
        blocks.solve(self.factor_diag, self.factor_off, lay.colptr, lay.rows, self.full, x)
        return lay.to_z(x)

    def product(self, x: np.ndarray) -> np.ndarray:
        """H @ x (z order)."""
        if self.layout.dense:
            return self.H.reshape(self.n, self.n) @ x
        lay = self.layout.blocks
        out = np.empty((lay.n_followers, lay.block))
        blocks.product(self.diag, self.off, lay.colptr, lay.rows, lay.structural, lay.to_blocks(x), out)
        return lay.to_z(out)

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
        if self.active_set is not None and out.z is not None:
            self.active_set.remember(out.z, lower[:n], upper[:n], lower[n:], upper[n:])
        return out.z, out

    def block_step(self, definite: bool, upper, lower):
        """Block layouts: the QP's solution by :func:`relaxmpc.kernels.blockstep.step_qp` when H is
        positive definite (None when not, or when every compiled way fails: the caller then
        solves the QP with PIQP)."""
        if not definite:
            return None
        n, lay, qp = self.n, self.layout.blocks, self.active_set
        has_act = qp.active is not None
        act = qp.active if has_act else np.zeros(2 * n, np.int8)
        path, step, act, faces, its = blockstep.step_qp(
            self.diag, self.off, self.factor_diag, self.factor_off, self.g, lower[:n], upper[:n], lower[n:],
            upper[n:], lay.colptr, lay.rows, lay.slot, lay.structural, lay.zindex, lay.position, self.full,
            self.width, act, has_act, *self.work)
        self.counts[5] += faces
        self.counts[6] += its
        if path == blockstep.FAILED:
            return None
        self.counts[path] += 1
        self.paths[blockstep.PATHS[path]] += 1
        qp.active = None if path == blockstep.CLOSED_FORM else act
        return step


def workspace_key(problem, backend: str) -> tuple:
    """The key of a problem's native workspace: its shape and the QP route."""
    return ("scp-native", problem.shape_key(), backend)


_prepare_dense_step, _advance = kernels.prepare_dense_step, kernels.advance
_SHARED: dict = {}
kernels.warm_up()  # at import: the first timed solve should not load the compiled kernels
blocks.warm_up()
activeset.warm_up()
interior.warm_up()
dual.warm_up()
blockstep.warm_up()


def get_workspace(problem, parts, backend: str, workspace: dict | None) -> NativeWorkspace:
    """The native workspace for ``problem`` (block layout, compiled buffers, QP solvers), from
    ``workspace`` (the caller's own) or a shared bounded store.
    """
    key = workspace_key(problem, backend)
    store = workspace if workspace is not None else _SHARED
    if key not in store:
        if workspace is None and len(_SHARED) >= 64:
            _SHARED.clear()
        store[key] = NativeWorkspace(problem, parts, backend)
    return store[key]


def block_model(ws: NativeWorkspace, problem, parts, z, X, res, inc, curvature: int) -> bool:
    """Fill ``ws.diag``, ``ws.off``, ``ws.g`` (block layout) with the model at z
    (:func:`relaxmpc.kernels.blockstep.choose_model`, as :func:`~relaxmpc.kernels.distance.prepare_dense_step`
    chooses it for dense layouts). Returns whether the H left is positive definite (its Cholesky
    factor is then kept)."""
    lay = ws.layout
    bl = lay.blocks
    return blockstep.choose_model(X, res, inc, z, lay.hold, lay.tail, lay.head, parts.q, parts.r, problem.sample_time,
                                  curvature, parts.v_lim, parts.rate_limit, bl.position, bl.edge_slot, bl.colptr,
                                  bl.rows, bl.slot, ws.diag, ws.off, ws.g, ws.factor_diag, ws.factor_off, ws.full)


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
        self.previous = np.array(problem.previous_inputs[1:].reshape(-1))  # writeable: the kernels' warm-up types
        self.X, self.res, self.inc = np.empty_like(self.free), np.empty(self.free.shape[:2]), np.empty(n)
        self.X_new, self.res_new, self.inc_new = np.empty_like(self.X), np.empty_like(self.res), np.empty(n)
        self.X_ext, self.res_ext, self.inc_ext = np.empty_like(self.X), np.empty_like(self.res), np.empty(n)
        self.step0 = None
        self.upper, self.lower = np.empty(2 * n), np.empty(2 * n)
        self.no_basis = ws.A[:0]
        self.closed_form = 0
        self.verified_before = ws.active_set.verified if ws.active_set else 0
        self.paths_before = dict(ws.paths)
        self.compiled_iterations = 0
        if ws.active_set:  # no active set carried over from another solve: each call stands alone
            ws.active_set.active = None
        self.Te = problem.sample_time
        self.z = None
        self.z_new = None
        del lay

    def _evaluate(self, z, X, res, inc) -> float:
        p, lay = self.parts, self.ws.layout
        return kernels.objective(z, self.free, lay.hold, lay.tail, lay.head, self.targets, self.previous, p.q, p.r,
                                 self.problem.sample_time, X, res, inc)

    def start(self, z0):
        """Start the loop at ``z0``; returns whether the start is feasible."""
        self.z = np.ascontiguousarray(z0, dtype=float).copy()
        p = self.parts
        feasible = kernels.box_violation(self.z, self.previous, p.v_lim, p.rate_limit, self.ws.width) <= 1e-9
        return self._evaluate(self.z, self.X, self.res, self.inc), feasible

    def restart(self):
        """Restart from a strictly feasible point."""
        self.z = self.problem.interior_point()
        return self._evaluate(self.z, self.X, self.res, self.inc), self.z

    def step(self, radius: float, feasible: bool) -> Step:
        """The step QP's solution within ``radius`` at the current point (compiled model, block-sparse
        or dense route).
        """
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
            definite = block_model(ws, self.problem, p, z, self.X, self.res, self.inc, self.curvature)
            step = ws.block_step(definite, upper, lower)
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
            predicted = -float(g @ step + 0.5 * step @ ws.product(step))
            size = float(np.max(np.abs(step)))
            violation = kernels.box_violation(z_new, self.previous, v, rate, ws.width)
        if violation > ROUNDING_TOL:  # the QP solution left the feasible set by more than rounding
            z_new = self.problem.repair(z_new)
            step = z_new - z
            Hs = ws.product(step)
            predicted = -float(g @ step + 0.5 * step @ Hs)
            size = float(np.max(np.abs(step)))
            J_new = None
        self.z_new, self.J_new, self.step0 = z_new, J_new, None
        return Step(z_new, size, predicted, J_new, qp_iterations, qp_time)

    def evaluate(self) -> float:
        """J at the trial point (compiled)."""
        self.J_new = self._evaluate(self.z_new, self.X_new, self.res_new, self.inc_new)
        return self.J_new

    def extend(self, tau: float):
        """The trial moved to ``z + tau (trial0 - z)`` (trial0 the QP's trial point) when that
        satisfies the input limits and lowers J below the trial's; returns the new J, else None."""
        p = self.parts
        if self.step0 is None:  # (J_new: from the step, or from evaluate())
            self.step0 = self.z_new - self.z
        z = self.z + tau * self.step0
        if kernels.box_violation(z, self.previous, p.v_lim, p.rate_limit, self.ws.width) > ROUNDING_TOL:
            return None
        X, res, inc = self.X_ext, self.res_ext, self.inc_ext
        J = self._evaluate(z, X, res, inc)
        if not J < self.J_new:
            return None
        self.z_new, self.J_new = z, J
        self.X_new, self.X_ext, self.res_new, self.res_ext, self.inc_new, self.inc_ext = (
            X, self.X_new, res, self.res_new, inc, self.inc_new)
        return J

    def accept(self) -> None:
        """Make the trial point the current one."""
        self.z = self.z_new
        self.X, self.X_new, self.res, self.res_new, self.inc, self.inc_new = (
            self.X_new, self.X, self.res_new, self.res, self.inc_new, self.inc)

    def run_compiled(self, z0, settings, radius: float, max_radius: float, unbounded_radius, incumbent=None):
        """The whole trust-region iteration in one compiled call
        (:func:`relaxmpc.kernels.blockstep.run_loop`) for block layouts from a feasible start, or
        None (the caller runs :func:`~relaxmpc.solvers.trust_region.run`). Where the compiled
        step hands over, the Python loop continues from that point. ``incumbent``: ``(z, J)`` of
        the best earlier start of a multi-start call; the run stops (status ``dominated``) once it
        cannot end below it (:func:`~relaxmpc.kernels.blockstep.run_loop`)."""
        ws, p = self.ws, self.parts
        lay = ws.layout
        if lay.dense or lay.blocks is None:
            return None
        z0 = np.ascontiguousarray(z0, dtype=float).reshape(-1)
        bl = lay.blocks
        history = np.empty((settings.max_iterations + 1, 7))
        feasible = kernels.box_violation(z0, self.previous, p.v_lim, p.rate_limit, ws.width) <= 1e-9
        end, z, J, its, radius = blockstep.run_loop(
            z0, self.free, lay.hold, lay.tail, lay.head, self.targets, self.previous, p.q, p.r, self.Te, p.v_lim,
            p.rate_limit, self.curvature, bl.position, bl.edge_slot, bl.colptr, bl.rows, bl.slot, bl.structural,
            bl.zindex, ws.full, ws.diag, ws.off, ws.factor_diag, ws.factor_off, *ws.work, ws.g, radius, max_radius,
            settings.min_radius, settings.rho0, settings.rho1, settings.rho2, settings.shrink, settings.grow,
            settings.tol_decrease, settings.tol_step, settings.max_iterations, history, ws.counts,
            *(incumbent if incumbent is not None else (z0, np.inf)))
        for k, name in enumerate(blockstep.PATHS):
            ws.paths[name] = int(ws.counts[k])
        records = [{"iteration": int(h[0]), "objective": h[1], "predicted": h[2], "actual": h[3], "radius": h[4],
                    "step": h[5], "accepted": h[6] > 0.5} for h in history[:its + 1].tolist()]
        self.compiled_iterations = its
        if end == blockstep.HANDOVER:
            if its == 0 and not feasible:
                return None  # the Python loop's restart from an interior point, from the start
            rest = replace(settings, max_iterations=max(1, settings.max_iterations - its))
            outcome = trust_region.run(self, z, rest, radius, max_radius, unbounded_radius)
            for h in outcome.history[1:]:
                h["iteration"] += its
            outcome.history = records + outcome.history[1:]
            return outcome
        status, message = {blockstep.CONVERGED: trust_region.CONVERGED, blockstep.COLLAPSED: trust_region.COLLAPSED,
                           blockstep.ITERATION_LIMIT: trust_region.unfinished(settings),
                           blockstep.DOMINATED: DOMINATED}[end]
        self.z = z
        return trust_region.LoopOutcome(z, float(J), status, message, records, 0, 0.0, True)

    def stats(self) -> dict:
        """Counts of the step paths taken (closed form, active set, interior point, dual, QP fallback)."""
        ws = self.ws
        return {"closed_form_steps": self.closed_form, "compiled_iterations": self.compiled_iterations,
                "active_set_steps": ws.active_set.verified - self.verified_before if ws.active_set else 0,
                **{f"{k}_steps": v - self.paths_before[k] for k, v in ws.paths.items() if k != "closed_form"}}
