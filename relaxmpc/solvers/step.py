"""The one SCP step model: the structured evaluation of any problem
(``relaxmpc.evaluation.program``) and one QP route (:mod:`relaxmpc.qp`), behind the
trust-region protocol of :mod:`relaxmpc.solvers.trust_region`.

At the current point z, the model of the merit ``J + μ Σ max(g, 0)`` is

    m(δ) = J(z) + gᵀδ + ½ δᵀHδ + μ Σ_r max(0, g_r(z) + ∇g_r(z)ᵀδ)

with H in block storage on the follower layout: the cost parts' Gauss-Newton, convexified or
Newton model (see :class:`~relaxmpc.solvers.scp.SCPSettings`), the Newton model stiffened along
the tight input limits or damped until it is positive definite. The step QP minimizes it over
the input limits (bounds and rate rows, or cones for the norm set) and the trust region
``|δ| <= Δ``, the constraint rows soft (slack variables, exact penalty μ), rows that cannot come
near active within the trust region left out. When every part is compiled and the route is a
block route, the whole iteration runs compiled (``relaxmpc.kernels.loop``); otherwise this
class drives it from Python with the same rules.
"""

from __future__ import annotations

from dataclasses import replace
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp

from ..evaluation.program import LayoutChanged, program_of
from ..kernels import chain, evaluate, jit, loop
from ..kernels.evaluate import CONVEXIFIED, GAUSS_NEWTON, NEWTON
from ..qp import BlockMatrix, StepQP, get_solver
from ..qp.form import SLACK_CURVATURE
from ..qp.routes import ROUTES
from . import trust_region
from .start import project_start
from .trust_region import Step

CURVATURE = {"gauss-newton": GAUSS_NEWTON, "convexified": CONVEXIFIED, "newton": NEWTON}
ROUNDING_TOL = loop.ROUNDING_TOL
DOMINATED = ("dominated", "stopped: this start cannot end below a better start's value")
PATH_KEYS = ("closed_form_steps", "active_set_steps", "dual_steps", "interior_polished_steps", "interior_steps",
             "penalty_steps")
PATH_ROUTES = ("block-activeset", "block-activeset", "block-dual", "block-ipm", "block-ipm", "block-ipm")  # by path


def cone_data(program, z: np.ndarray):
    """The norm set's cones in the step δ: ``||z_i + δ_i|| <= v`` and ``||Δu_i + (Dδ)_i|| <= rate``."""
    p = program.problem
    lim = program.limits
    n = p.n_vars
    D = p.increment_matrix
    inc = D @ z - p.increment_offset
    M = sp.vstack([sp.eye(n, format="csr"), D], format="csr")
    rho = np.concatenate(lim.cone_limits(p))
    return M, np.concatenate([z, inc]), rho


class Settled(NamedTuple):
    """Where the compiled loop ended: the point's J, constraint violation and merit."""

    z: np.ndarray
    J: float
    violation: float
    merit: float


class StructuredStep:
    """The step-model protocol for any problem on any route (see the module docstring)."""

    def __init__(self, problem, route: str, model: str, penalty: float, workspace: dict | None):
        self.problem = problem
        self.program = program_of(problem)
        self.route_name = route
        self.route_entry = ROUTES[self.route_name]
        self.workspace = workspace
        self.curvature = CURVATURE[model]
        self.relative_penalty = penalty
        self.mu = penalty
        self.current = self.trial = self.step0 = None
        self.model_counts = {"newton": 0, "damped": 0, "convexified": 0}
        self.route_steps: dict = {}
        self.last_route = ""
        self.compiled_iterations = 0
        self.path_counts = np.zeros(loop.COUNTS, dtype=np.int64)
        self.within_limits = False  # the end point checked within the input limits to rounding, compiled
        self._solver = None
        self._work = None
        jit.announce("scp", "the SCP kernels", "1-2 minutes of CPU")

    # ---------------------------------------------------------------- set-up
    @property
    def solver(self):
        """The route's solver for this problem shape, from the caller's workspace."""
        if self._solver is None:
            key = ("scp", self.problem.shape_key(), id(self.program.layout))
            self._solver = get_solver(self.route_name, key, self.workspace)
        return self._solver

    def _grow_layout(self, pairs) -> None:
        """A user part coupled more followers than its first evaluation showed: rebuild the layout."""
        extra = tuple(sorted(set(self.program.layout.pairs) | set(pairs)))
        self.program = program_of(self.problem, extra)
        self._solver = None
        if self.current is not None:
            self.current = self.program.point(self.current.z, self.mu)

    # ---------------------------------------------------------------- protocol
    def start(self, z0):
        """Start at ``z0`` (within the input limits); the penalty is relative to ``max(1, J)``
        there. Returns ``(merit, feasible)``."""
        z = np.ascontiguousarray(z0, dtype=float).reshape(-1).copy()
        probe = self.program.point(z, 0.0, sensitivities=False)
        self.mu = self.relative_penalty * max(1.0, abs(probe.J))
        self.current = self.program.point(z, self.mu)
        reset = getattr(self.solver, "reset", None)
        if reset is not None:  # each run stands alone (as the compiled loop's does)
            reset()
        return self.current.merit, self.program.limits_violation(z) <= 1e-9

    def restart(self):
        """Move to a strictly feasible point (the input limits' interior point)."""
        z = self.problem.interior_point()
        self.current = self.program.point(z, self.mu)
        return self.current.merit, z

    def evaluate(self) -> float:
        """The merit at the trial point."""
        return self.trial.merit

    def extend(self, tau: float):
        """The trial moved to ``z + tau (trial0 - z)`` when that satisfies the input limits and
        lowers the merit below the trial's; returns the new merit, else None."""
        if self.step0 is None:
            self.step0 = self.trial.z - self.current.z
        z = self.current.z + tau * self.step0
        if self.program.limits_violation(z) > ROUNDING_TOL:
            return None
        point = self.program.point(z, self.mu, sensitivities=False)
        if not point.merit < self.trial.merit:
            return None
        self.trial = point
        return point.merit

    def accept(self) -> None:
        """Make the trial point the current one."""
        t = self.trial
        self.current = t if t.has_S else self.program.point(t.z, self.mu)

    def stats(self) -> dict:
        """Which models were used, and how many steps each route (and each compiled path) took."""
        out = {"newton_steps": self.model_counts["newton"], "damped_steps": self.model_counts["damped"],
               "convexified_steps": self.model_counts["convexified"], "penalty": self.mu,
               "route_steps": dict(self.route_steps), "compiled_iterations": self.compiled_iterations}
        for k, key in enumerate(PATH_KEYS):
            out[key] = int(self.path_counts[k])
        return out

    # ---------------------------------------------------------------- the model
    def model_at(self, point):
        """``(H, g, factor)`` of the chosen model at ``point`` (H positive definite; its block
        Cholesky factor beside it)."""
        while True:
            try:
                return self._model_at(point)
            except LayoutChanged as grown:
                self._grow_layout(grown.pairs)
                point = self.current if point is not None and self.current is not None and \
                    np.array_equal(point.z, self.current.z) else self.program.point(point.z, self.mu)

    def _buffers(self):
        """The model's arrays for the current layout (reused from one iteration to the next)."""
        lay = self.program.layout
        if self._work is None or self._work[0] is not lay:
            F, b, m, n = lay.n_followers, lay.block, lay.n_off, lay.n
            self._work = (lay, BlockMatrix.zeros(lay), np.zeros(n), np.empty((F, b, b)), np.empty((m, b, b)),
                          (np.zeros((F, b, b)), np.zeros((m, b, b)), np.zeros(n), False))
        return self._work[1:]

    def _model_at(self, point):
        prog = self.program
        H, g, fd, fo, user = self._buffers()
        H = BlockMatrix(prog.layout, H.diag, H.off)  # the same buffers, a fresh object for the QP
        if prog.user_costs:
            udiag, uoff, ug, _ = user
            udiag[:] = 0.0
            uoff[:] = 0.0
            ug[:] = 0.0
            point.user_model(BlockMatrix(prog.layout, udiag, uoff), ug, self.curvature)
            user = (udiag, uoff, ug, True)
        definite, kind = loop.choose_model(point.z, point.P, point.S, prog.model, prog.costs, prog.lay, prog.lim,
                                           self.curvature, H.diag, H.off, g, fd, fo, user)
        if not definite:
            _ridge(H, fd, fo, prog.lay)
        self.model_counts[("newton", "damped", "convexified")[kind]] += 1
        return H, g.copy(), (fd, fo)

    def step_qp(self, point, radius: float) -> StepQP:
        """The step QP at ``point`` within ``radius``."""
        prog = self.program
        H, g, factor = self.model_at(point)
        n = prog.n
        z = point.z
        lb, ub, rate = prog.lim
        lo, hi, dlo, dhi = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
        evaluate.step_bounds(z, prog.previous, lb, ub, rate, radius, lo, hi, dlo, dhi)
        rows = upper = origin = None
        cost_weights = None
        if prog.has_rows:
            rows, values, origin = point.rows(lo, hi, loop.SCREEN_TOL)
            upper = -values
            cost_weights = point.cost_weights if point.cost_weights.size else None
            if rows.shape[0] == 0:
                rows = upper = origin = None
        cones = cone_data(prog, z) if prog.cones else None
        return StepQP(H, g, lo, hi, dlo if prog.rate_rows else None, dhi if prog.rate_rows else None,
                      prog.F * prog.nu, rows, upper, True, self.mu, cones, origin, factor, cost_weights)

    def step(self, radius: float, feasible: bool) -> Step:
        """The step QP's solution within ``radius`` at the current point: the trial point, the
        model's predicted decrease and the QP's statistics."""
        point = self.current
        layout = self.program.layout
        qp = self.step_qp(point, radius)
        if self.program.layout is not layout:  # the layout grew while building the model
            point = self.current
            qp = self.step_qp(point, radius)
        out = self.solver.solve(qp)
        if out.route:
            self.route_steps[out.route] = self.route_steps.get(out.route, 0) + 1
            self.last_route = out.route
        if not out.success:
            return Step(None, qp_iterations=out.iterations, qp_time=out.solve_time, failure=out)
        prog = self.program
        lb, ub, rate = prog.lim
        z_new, delta, size, model_value, violation = loop.trial(
            point.z, np.ascontiguousarray(out.z[: prog.n], dtype=float), lb, ub, prog.previous, rate, qp.H.diag,
            qp.H.off, prog.lay, qp.g)
        if prog.cones or violation > ROUNDING_TOL:
            if prog.limits_violation(z_new) > ROUNDING_TOL:
                z_new = self.problem.repair(z_new)
                delta = z_new - point.z
                size = float(np.max(np.abs(delta))) if delta.size else 0.0
                model_value = float(qp.g @ delta + 0.5 * delta @ qp.H.product(delta))
        penalty_now = 0.0
        if qp.n_rows:
            values = -qp.upper
            model_value += qp.slack_cost(np.maximum(0.0, values + qp.rows @ delta))
            penalty_now = qp.slack_cost(np.maximum(0.0, values))
        predicted = penalty_now - model_value
        self.trial, self.step0 = prog.point(z_new, self.mu, sensitivities=False), None
        return Step(z_new, float(size), predicted, self.trial.merit, out.iterations, out.solve_time)

    # ---------------------------------------------------------------- the compiled loop
    def can_run_compiled(self, deadline: float = np.inf) -> bool:
        """Whether the whole iteration can run compiled: every part compiled, a block route, and
        a clock in compiled code if there is a deadline."""
        return (self.program.compiled and self.route_entry.compiled and not self.program.cones
                and (deadline == np.inf or loop.COMPILED_CLOCK))

    def run_compiled(self, z0, settings, radius: float, max_radius: float, incumbent=None,
                     deadline: float = np.inf):
        """``(outcome, projected)``: the iteration in one compiled call
        (``relaxmpc.kernels.loop.solve_from``) from z0, first projected onto the input limits when
        outside them (``projected``), until ``deadline`` (``time.perf_counter`` seconds); where it
        hands over, :func:`~relaxmpc.solvers.trust_region.run` continues from that point with this
        step model."""
        prog = self.program
        z0 = np.ascontiguousarray(z0, dtype=float).reshape(-1)
        tr = (float(settings.min_radius), float(settings.rho0), float(settings.rho1), float(settings.rho2),
              float(settings.shrink), float(settings.grow), float(settings.tol_decrease), float(settings.tol_step),
              int(settings.max_iterations))
        inc_z, inc_J = incumbent if incumbent is not None else (z0, np.inf)
        inc_z = np.ascontiguousarray(inc_z, dtype=float)
        args = (prog.model, prog.costs, prog.rows, prog.prows, prog.irows, prog.lim, prog.lay, self.curvature,
                float(self.relative_penalty), float(SLACK_CURVATURE), tr, float(radius), float(max_radius), inc_z,
                float(inc_J), self.route_entry.methods, chain.DUAL_MAX_VARS, prog.n_compiled_rows, prog.row_nnz,
                prog.row_width, float(deadline))
        end, z, J, M, its, radius, history, counts, projected, mu, worst, excess = loop.solve_from(z0, *args)
        if end == loop.NOT_PROJECTED:  # the projection by another route, then the same call
            z0, projected = project_start(self.problem, z0, self.workspace)
            end, z, J, M, its, radius, history, counts, _, mu, worst, excess = loop.solve_from(z0, *args)
            if end == loop.NOT_PROJECTED:  # a start the compiled check still finds outside: the Python loop
                return trust_region.run(self, z0, settings, radius, max_radius, self._unbounded, deadline), projected
        self.mu = mu
        self._count_compiled(counts, its)
        records = [trust_region.record(int(h[0]), h[1], h[4], h[5], h[2], h[3], h[6] > 0.5)
                   for h in history[:its + 1].tolist()]
        if end == loop.HANDOVER:
            reset = getattr(self.solver, "reset", None)
            if reset is not None:  # the Python loop's route stands alone for this run, as after start()
                reset()
            self.current = prog.point(np.ascontiguousarray(z), self.mu)
            rest = replace(settings, max_iterations=max(1, settings.max_iterations - its))
            outcome = trust_region.run(self, z, rest, radius, max_radius, self._unbounded, deadline, resume=(M, True))
            for h in outcome.history[1:]:
                h["iteration"] += its
            outcome.history = records + outcome.history[1:]
            return outcome, projected
        status, message = {loop.CONVERGED: trust_region.CONVERGED, loop.COLLAPSED: trust_region.COLLAPSED,
                           loop.ITERATION_LIMIT: trust_region.unfinished(settings), loop.DOMINATED: DOMINATED,
                           loop.TIME_LIMIT: trust_region.timed_out(settings)}[end]
        self.current = Settled(z, float(J), float(worst), float(M))
        self.within_limits = excess <= ROUNDING_TOL
        return trust_region.LoopOutcome(z, float(M), status, message, records, 0, 0.0, True, objective=float(J)), \
            projected

    def _count_compiled(self, counts, its: int) -> None:
        """Add one compiled run's steps per path (and so per block route) to the statistics."""
        self.path_counts += counts
        self.compiled_iterations += its
        steps = counts.tolist()
        for path, route in enumerate(PATH_ROUTES):
            if steps[path]:
                self.route_steps[route] = self.route_steps.get(route, 0) + steps[path]
                self.last_route = route
        for key, k in (("convexified", 8), ("newton", 9), ("damped", 10)):
            self.model_counts[key] += steps[k]

    def _unbounded(self, z) -> float:
        lim = self.program.problem.input_limits
        v = 1.0 if lim is None else lim.v_lim
        return v + float(np.max(np.abs(z))) + 1.0


def _ridge(H, fd, fo, lay) -> None:
    """Make H positive definite by a growing multiple of the identity (a last resort)."""
    scale = max(1.0, float(np.max(np.abs(np.diagonal(H.diag, axis1=1, axis2=2))))) if H.diag.size else 1.0
    eye = np.eye(H.diag.shape[1])
    ridge = 1e-9 * scale
    while not chain.factor(H.diag, H.off, fd, fo, lay):
        H.diag += ridge * eye
        ridge *= 10.0
