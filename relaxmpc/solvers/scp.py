"""Sequential convex programming for the distance MPC: convex QP models of J in a trust region.

At the iterate z, the squared distances are linearized, ``r(z + δ) ≈ r(z) + J_r(z) δ``, so
that the Gauss-Newton model of J,

    m(z') = q ||r(z) + J_r(z)(z' - z)||^2 + r ||D z' - d0||^2,

is a convex quadratic, exact at z' = z. The default model adds the residuals' curvature (the
exact Hessian of J) wherever that keeps the QP convex (see :class:`SCPSettings`); the
Gauss-Newton model alone is method ``scp-gn``. Each iteration minimizes m over the input constraints
and the box ``|z' - z| <= Δ``, then compares the actual decrease ``J(z) - J(z')`` with the
predicted one ``m(z) - m(z')`` (SCvx-style): the step is rejected when their ratio is below
rho0, the radius shrinks below rho1 and grows above rho2.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp
from scipy.linalg import solve_triangular

from ..backends import default_backend, get_qp
from ..errors import InvalidInputError
from ..problems import DistanceMPC, MPCProblem
from . import scp_native, trust_region
from .qp import residual_qp_shape
from .result import SolveResult

MODELS = ("gauss-newton", "convexified", "newton")


def curvature_rows(problem: DistanceMPC, residuals: np.ndarray) -> sp.csr_matrix:
    """Rows B with ``q ||B δ||^2`` = the convex part of the second-order term of J.

    The exact Hessian adds ``2q Σ r_ke ∇²r_ke = -4q Σ r_ke G_keᵀ G_ke`` to Gauss-Newton's
    ``2q J_rᵀJ_r``; the terms with ``r_ke < 0`` (edge longer than desired) are PSD and are kept,
    ``B = sqrt(2 max(-r, 0)) G`` row-wise, with G's pattern (explicit zeros kept).
    """
    G = problem.prediction_matrix
    scale = np.repeat(np.sqrt(2.0 * np.maximum(-residuals, 0.0)), 2)
    row_of_entry = np.repeat(np.arange(G.shape[0]), np.diff(G.indptr))
    return sp.csr_matrix((G.data * scale[row_of_entry], G.indices, G.indptr), shape=G.shape)


def _stack_rows(top: sp.csr_matrix, bottom: sp.csr_matrix) -> sp.csr_matrix:
    """``vstack`` that keeps explicit zeros, so the pattern depends on the shape only."""
    indptr = np.concatenate([top.indptr, top.indptr[-1] + bottom.indptr[1:]])
    return sp.csr_matrix((np.concatenate([top.data, bottom.data]),
                          np.concatenate([top.indices, bottom.indices]), indptr),
                         shape=(top.shape[0] + bottom.shape[0], top.shape[1]))


@dataclass(frozen=True)
class SCPSettings:
    """Trust-region SCP settings.

    ``tol_decrease`` is relative to ``max(1, J)``: the method stops as optimal when the QP
    predicts less decrease than that and the step is shorter than ``tol_step`` (m/s).
    ``initial_radius``/``max_radius`` default to v_lim and 2 v_lim (the whole box).
    ``model`` is "newton" (the default: the exact Hessian when it is positive definite, else
    with the constraints tight at the iterate stiffened, else the convexified model; see
    :func:`relaxmpc.backends.kernels.prepare_dense_step`), "gauss-newton" (linearized squared
    distances alone, method ``scp-gn``; it converges linearly on large-residual steps, 3x more
    iterations on the closed loop's problems) or "convexified" (Gauss-Newton plus the
    positive-semidefinite part of the residual curvature: the exact Hessian of the edges that
    are too long, which Gauss-Newton leaves out; see :func:`curvature_rows`). Every model gives
    a convex QP in the trust region, and the ratio test is on the true J, so all three are SCP
    with the same acceptance rule and stopping test; they differ in speed, not in the answer's
    optimality conditions.

    Distance problems with box inputs on ``native-daqp``/``native-piqp`` (the defaults) run on
    :mod:`relaxmpc.solvers.scp_native` (compiled model, P-form step QPs); the CVXPY routes and
    ``native-clarabel`` run the same iteration here, on the residual form of the QP.

    ``starts``: SCP runs from ``starts`` distinct points of :func:`start_points` (the given start,
    zero, the previous inputs held, then seeded random points of the input box) and keeps the
    best answer. The default, 3, reaches the best known value on 99.6 % of
    the generated comparison set where the given start alone reaches 89.6 % (README, "Local
    minima"); the closed loop uses 1, its warm start (see :func:`relaxmpc.sim.simulate`).
    """

    model: str = "newton"
    max_iterations: int = 1000
    initial_radius: float | None = None
    max_radius: float | None = None
    min_radius: float = 1e-9
    rho0: float = 0.01
    rho1: float = 0.25
    rho2: float = 0.75
    shrink: float = 0.5
    grow: float = 2.0
    tol_decrease: float = 1e-12
    tol_step: float = 1e-6
    starts: int = 3
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0 <= self.rho0 < self.rho1 < self.rho2 <= 1:
            raise InvalidInputError("scp.rho", "need 0 <= rho0 < rho1 < rho2 <= 1")
        if not 0 < self.shrink < 1 < self.grow:
            raise InvalidInputError("scp.shrink/grow", "need 0 < shrink < 1 < grow")
        if self.model not in MODELS:
            raise InvalidInputError("scp.model", f"must be one of {MODELS}, got {self.model!r}")
        if self.max_iterations < 1:
            raise InvalidInputError("scp.max_iterations", "must be at least 1")
        if self.starts < 1:
            raise InvalidInputError("scp.starts", f"must be at least 1, got {self.starts}")


def solve_scp(problem: MPCProblem, backend: str | None = None, settings: SCPSettings | None = None,
              initial_guess: np.ndarray | None = None, workspace: dict | None = None) -> SolveResult:
    """Minimize the problem's J by trust-region SCP from ``initial_guess`` (default: the
    problem's :meth:`~relaxmpc.problems.MPCProblem.default_guess`)."""
    settings = settings or SCPSettings()
    if settings.starts > 1 and isinstance(problem, DistanceMPC):  # a convex problem needs one start
        return _best_of_starts(problem, backend, settings, initial_guess, workspace)
    start = time.perf_counter()
    backend = backend or default_backend(problem.input_set, problem.n_vars)
    if scp_native.supports(problem, backend):
        return scp_native.solve_scp_native(problem, backend, settings, initial_guess, workspace)
    shape = residual_qp_shape(problem, trust_region=True)
    distance = isinstance(problem, DistanceMPC)
    convexified = settings.model == "convexified" and distance
    newton = settings.model == "newton" and distance
    if convexified:
        shape = replace(shape, n_residuals=3 * shape.n_residuals)
    elif newton:
        shape = replace(shape, n_residuals=shape.n_vars)
    qp = get_qp(shape, backend, workspace)
    z = (problem.default_guess() if initial_guess is None else np.asarray(initial_guess, float)).reshape(-1)
    D, d0, q, r = problem._D, problem.increment_offset, problem.q, problem.r
    radius = settings.initial_radius or problem.v_lim
    max_radius = settings.max_radius or 2.0 * problem.v_lim
    # From an infeasible start the first QP only has to restore feasibility: no trust region,
    # and its step is accepted whatever J does.
    feasible = problem.constraint_violation(z) <= 1e-9
    X = problem.features(z)  # features of the current iterate, reused for residual and Jacobian
    res = problem.residuals_from_features(X)
    inc = D @ z - d0
    J = float(q * res @ res + r * inc @ inc)
    history: list[dict] = [trust_region.record(0, J, radius)]
    qp_iterations, qp_time = 0, 0.0
    status, message = trust_region.unfinished(settings)
    for iteration in range(1, settings.max_iterations + 1):
        A = problem.jacobian_from_features(X)
        c = res - A @ z
        if convexified:
            B = curvature_rows(problem, res)
            A = _stack_rows(sp.csr_matrix(A), B)
            c = np.concatenate([c, -(B @ z)])
        elif newton:  # ½ δᵀHδ + gᵀδ as ½ ||Lᵀδ + L⁻¹g||² (H = LLᵀ), with r's term inside H
            H, g = scp_native.dense_model(problem, z, scp_native.CURVATURE["newton"])
            L = np.linalg.cholesky(H)
            A = L.T
            c = solve_triangular(L, g, lower=True) - A @ z
        q_model, r_model = (0.5, 0.0) if newton else (q, r)
        lin_old = c + A @ z
        model_old = float(q_model * lin_old @ lin_old + r_model * inc @ inc)  # = J unless Newton's
        # from an infeasible point: a radius that contains the whole feasible set (non-binding)
        used_radius = radius if feasible else problem.v_lim + float(np.max(np.abs(z))) + 1.0
        out = qp.solve(A, c, d0, q_model, r_model, problem.v_lim, problem.rate_limit, center=z, radius=used_radius)
        qp_iterations += out.iterations
        qp_time += out.solve_time
        if not out.success:
            if not feasible:  # restart once from a strictly feasible point
                z = problem.interior_point()
                X = problem.features(z)
                res = problem.residuals_from_features(X)
                inc = D @ z - d0
                J = float(q * res @ res + r * inc @ inc)
                feasible = True
                history.append(trust_region.record(iteration, J, used_radius, step=np.nan))
                continue
            status, message = trust_region.qp_failed(out, iteration)
            break
        z_new = problem.repair(out.z)  # unchanged when already feasible
        lin = c + A @ z_new
        inc_new = D @ z_new - d0
        predicted = model_old - float(q_model * lin @ lin + r_model * inc_new @ inc_new)
        step = float(np.max(np.abs(z_new - z)))
        if trust_region.converged(settings, feasible, predicted, step, J):
            status, message = trust_region.CONVERGED
            history.append(trust_region.record(iteration, J, used_radius, step, predicted, accepted=False))
            break
        X_new = problem.features(z_new)
        res_new = problem.residuals_from_features(X_new)
        J_new = float(q * res_new @ res_new + r * inc_new @ inc_new)
        actual = J - J_new
        accepted, radius = trust_region.ratio_test(settings, feasible, predicted, actual, radius, step,
                                                   max_radius)
        history.append(trust_region.record(iteration, J_new if accepted else J, used_radius, step, predicted,
                                            actual, accepted))
        if accepted:
            z, X, res, J, inc = z_new, X_new, res_new, J_new, inc_new
            feasible = True
        if radius < settings.min_radius:
            status, message = trust_region.COLLAPSED
            break
    U = z.reshape(problem.input_shape)
    n_iter = len(history) - 1
    return SolveResult(status, problem.objective(U), U, n_iter, qp_time, method="scp", solver=backend,
                       qp_iterations=qp_iterations, wall_time=time.perf_counter() - start,
                       message=message, history=history, stats={"settings": settings})


@dataclass(frozen=True)
class ConvexifiedSCPSettings(SCPSettings):
    """SCP with the convexified second-order model (``model="convexified"``)."""

    model: str = "convexified"
    max_iterations: int = 300


def _model_variant(name: str, settings_class: type):
    """:func:`solve_scp` with another default settings class, reported as method ``name``."""

    def solve_variant(problem: MPCProblem, backend: str | None = None, settings=None,
                      initial_guess: np.ndarray | None = None, workspace: dict | None = None) -> SolveResult:
        result = solve_scp(problem, backend, settings or settings_class(), initial_guess, workspace)
        result.method = name
        return result

    solve_variant.__name__ = f"solve_{name.replace('-', '_')}"
    solve_variant.__doc__ = f":func:`solve_scp` with :class:`{settings_class.__name__}`, reported as ``{name}``."
    return solve_variant


solve_scp_convexified = _model_variant("scp-convex", ConvexifiedSCPSettings)


@dataclass(frozen=True)
class NewtonSCPSettings(SCPSettings):
    """SCP with the exact Hessian (``model="newton"``, the default model; ``scp-newton`` names it
    explicitly): an SQP step, quadratic convergence near minima where the Hessian, stiffened
    along the tight constraints, is positive definite."""

    model: str = "newton"


solve_scp_newton = _model_variant("scp-newton", NewtonSCPSettings)


@dataclass(frozen=True)
class GaussNewtonSCPSettings(SCPSettings):
    """SCP on the Gauss-Newton model alone (``scp-gn``): the squared distances linearized about
    the iterate, the paper-style SCP (slower: linear convergence on large residuals)."""

    model: str = "gauss-newton"


solve_scp_gauss_newton = _model_variant("scp-gn", GaussNewtonSCPSettings)


@dataclass(frozen=True)
class LocalSCPSettings(SCPSettings):
    """SCP from the given start alone (``scp-local``): what the closed loop runs, and the
    like-for-like comparison with other local methods started from the same point."""

    starts: int = 1


solve_scp_local = _model_variant("scp-local", LocalSCPSettings)


@dataclass(frozen=True)
class MultiStartSCPSettings(SCPSettings):
    """SCP from six starts: the given start, zero, the previous inputs held and three seeded
    random points of the input box (``scp-multistart``)."""

    starts: int = 6


solve_scp_multistart = _model_variant("scp-multistart", MultiStartSCPSettings)


def start_points(problem: MPCProblem, given: np.ndarray, count: int, seed: int = 0) -> list[np.ndarray]:
    """``count`` distinct deterministic starts: the given one, zero, the previous inputs held,
    then seeded random points of the input box (a duplicate is replaced by the next point)."""
    held = np.repeat(problem.previous_inputs[1:][None], problem.control_horizon, axis=0).reshape(-1)
    candidates = [given.reshape(-1), np.zeros(problem.n_vars), held]
    rng = np.random.default_rng(seed)
    unique: list[np.ndarray] = []
    while len(unique) < count:
        p = candidates.pop(0) if candidates else rng.uniform(-problem.v_lim, problem.v_lim, problem.n_vars)
        if not any(np.array_equal(p, q) for q in unique):
            unique.append(p)
    return unique


def _best_of_starts(problem: MPCProblem, backend: str | None, settings: SCPSettings,
                    initial_guess: np.ndarray | None, workspace: dict | None) -> SolveResult:
    """Best of single-start SCP runs from :func:`start_points` (ties: the earlier start);
    iterations and times are totals, the history is the best run's."""
    single = replace(settings, starts=1)
    given = problem.default_guess() if initial_guess is None else np.asarray(initial_guess, float)
    start = time.perf_counter()
    results = [solve_scp(problem, backend, single, z0, workspace)
               for z0 in start_points(problem, given, settings.starts, settings.seed)]
    best = min(results, key=lambda r: (r.status != "optimal", r.objective))
    best.iterations = sum(r.iterations for r in results)
    best.qp_iterations = sum(r.qp_iterations for r in results)
    best.solve_time = sum(r.solve_time for r in results)
    best.wall_time = time.perf_counter() - start
    best.stats = {**best.stats, "settings": settings, "starts": len(results),
                  "objectives": [r.objective for r in results]}
    return best
