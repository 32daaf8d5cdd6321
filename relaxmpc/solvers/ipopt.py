"""IPOPT (CasADi, exact Hessian) on the NLP built from the problem's parts: the reference every
method is compared with (:mod:`relaxmpc.solvers.nlp`)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from ..errors import InvalidInputError
from ..modelling.capabilities import Capabilities
from ..modelling.terms import SmoothCost
from . import nlp
from .result import SolveResult

IPOPT_STATUS = {
    "Solve_Succeeded": "optimal",
    "Solved_To_Acceptable_Level": "optimal",
    "Maximum_Iterations_Exceeded": "max_iterations",
    "Maximum_CpuTime_Exceeded": "time_limit",
    "Maximum_WallTime_Exceeded": "time_limit",
    "Infeasible_Problem_Detected": "infeasible",
    "Restoration_Failed": "solver_error",
    "Invalid_Number_Detected": "solver_error",
}


def _smooth_terms_have_expressions(problem) -> list[str]:
    """Smooth terms need a CasADi expression (IPOPT's callbacks carry first derivatives of
    least-squares residuals only)."""
    from ..modelling.terms import SmoothTerm

    out = []
    for t in problem.costs:
        if isinstance(t, SmoothTerm) and t.casadi_function is None or \
                isinstance(t, SmoothCost) and not isinstance(t, SmoothTerm) and \
                type(t).casadi_value is SmoothCost.casadi_value:
            out.append(f"{t.describe()} without a CasADi expression (give casadi_function)")
    return out


IPOPT_CAPABILITIES = Capabilities(requires_casadi=True, forms={"least-squares", "smooth", "l1"},
                                  check=_smooth_terms_have_expressions)
"""l1 terms by slack variables in the NLP (:mod:`relaxmpc.solvers.nlp`)."""


@dataclass(frozen=True)
class IpoptSettings:
    """IPOPT settings. ``starts="best"`` is the best-known mode: the given start, zero and
    ``random_starts`` seeded random points in the input set, keeping the best answer."""

    tol: float = 1e-10
    max_iterations: int = 3000
    starts: str = "given"
    random_starts: int = 8
    seed: int = 0
    time_limit: float = math.inf

    def __post_init__(self) -> None:
        if self.starts not in ("given", "best"):
            raise InvalidInputError("ipopt.starts", f"must be 'given' or 'best', got {self.starts!r}")
        for name in ("max_iterations", "random_starts", "seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < (1 if name == "max_iterations" else 0):
                raise InvalidInputError(f"ipopt.{name}", f"must be a non-negative integer, got {value!r}")
        for name in ("tol", "time_limit"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
                raise InvalidInputError(f"ipopt.{name}", f"must be positive, got {value!r}")


def start_points(problem, z_given, settings) -> list[np.ndarray]:
    """The given start, then (best-known mode) zero and seeded random points of the input set."""
    if settings.starts == "given":
        return [z_given]
    rng = np.random.default_rng(settings.seed)
    points = [z_given, np.zeros_like(z_given)]
    lim = problem.input_limits
    lo, hi = lim.tiled(problem)[:2] if lim is not None else (-np.ones(z_given.size), np.ones(z_given.size))
    for _ in range(settings.random_starts):
        z = rng.uniform(lo, hi)
        if lim is not None and lim.set == "norm":
            pairs = z.reshape(-1, 2)
            v = lim.cone_limits(problem)[0][:, None]
            pairs *= np.minimum(1.0, v / np.maximum(np.linalg.norm(pairs, axis=1, keepdims=True), 1e-12))
        points.append(z)
    return points


def raw_call(problem, z0: np.ndarray, tol: float = 1e-8, max_iterations: int = 3000):
    """The bare CasADi solver call for ``problem`` from ``z0``, as a function of no arguments (for
    timing against the wrapper: the NLP is built here, before the call)."""
    built = nlp.build(problem, "ipopt", tol, max_iterations)
    built.bind(problem)
    lbx, ubx, lbg, ubg = nlp.bounds(problem)
    p = nlp.parameters(problem)
    solver = built.solver

    x0 = nlp.start(problem, z0)

    def call():
        return solver(x0=x0, p=p, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)

    call.solver = solver
    return call


def _one_start(built, problem, z0, p, bounds_, deadline=math.inf):
    lbx, ubx, lbg, ubg = bounds_
    start = time.perf_counter()
    out = built.solver(x0=nlp.start(problem, z0), p=p, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    elapsed = time.perf_counter() - start
    stats = built.solver.stats()
    z = nlp.inputs(problem, out["x"])
    status = IPOPT_STATUS.get(stats["return_status"], "solver_error")
    message = stats["return_status"]
    if message == "User_Requested_Stop" and time.perf_counter() > deadline:  # the deadline callback
        status = "time_limit"
    if not np.all(np.isfinite(z)) or problem.constraint_violation(z) > 1e-6:
        status = "solver_error" if status == "optimal" else status
    history = [float(v) for v in stats.get("iterations", {}).get("obj", [])]
    return z, status, int(stats.get("iter_count", len(history))), elapsed, message, history


def solve_ipopt(problem, request) -> SolveResult:
    """IPOPT with the exact Hessian (limited-memory when a part is a callback) from the given start,
    or the best of several starts."""
    settings = request.settings
    wall = time.perf_counter()
    z_given = request.initial_guess
    # the deadline was fixed before the build: its time counts, and it is bounded by the limit
    built = nlp.build(problem, "ipopt", settings.tol, settings.max_iterations, request.deadline)
    if built is None or time.perf_counter() > request.deadline:
        return SolveResult("time_limit", math.nan, z_given.reshape(problem.input_shape), 0, 0.0,
                           solver="casadi-ipopt", wall_time=time.perf_counter() - wall,
                           message=f"time limit of {settings.time_limit:g} s reached while building the NLP "
                                   "(the build completes in the background and is kept for the next call)",
                           stats={"starts": 0})
    built.bind(problem, request.deadline)
    bounds_ = nlp.bounds(problem)
    p = nlp.parameters(problem)
    starts = start_points(problem, z_given, settings)
    best = None
    total_iter, total_time = 0, 0.0
    for z0 in starts:
        z, status, iters, elapsed, message, history = _one_start(built, problem, z0, p, bounds_, request.deadline)
        total_iter += iters
        total_time += elapsed
        J = problem.objective(z) if np.all(np.isfinite(z)) else np.inf
        candidate = (status != "optimal", J, z, status, message, history, iters)
        if best is None or candidate[:2] < best[:2]:
            best = candidate
        if request.deadline < math.inf and time.perf_counter() > request.deadline:
            break
    _, J, z, status, message, history, iters = best
    if not np.all(np.isfinite(z)):
        z = z_given
    U = z.reshape(problem.input_shape)
    return SolveResult(status, math.nan, U, total_iter if len(starts) > 1 else iters, total_time,
                       solver="casadi-ipopt", wall_time=time.perf_counter() - wall, message=message,
                       history=[{"iteration": k, "objective": v} for k, v in enumerate(history)],
                       stats={"starts": len(starts), "callbacks": built.uses_callbacks})
