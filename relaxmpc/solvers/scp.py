"""Sequential convex programming: convex QP models of J in a trust region (SCvx rules).

At the iterate z, the model of J is a convex quadratic, exact at z: the Gauss-Newton model (the
residuals linearized, ``q ||r(z) + J_r(z) δ||² + r ||D(z + δ) - d0||²`` for the paper's problem),
or the exact Hessian of J where that keeps the QP convex (the default, "newton"). Each iteration
minimizes the model over the input limits and the box ``|δ| <= Δ``, then compares the actual
decrease of J with the predicted one: the step is rejected when their ratio is below rho0, the
radius shrinks below rho1 and grows above rho2 (:mod:`relaxmpc.solvers.trust_region`).

One loop over one step model (:mod:`~relaxmpc.solvers.step`) for every problem and every QP route:
the paper's problem and its extensions alike, the whole iteration compiled when every part of
the problem is (``relaxmpc.kernels.loop``). A start outside the input limits is first projected
onto them, so that every iterate satisfies them.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np

from ..errors import InvalidInputError
from ..kernels import jit
from ..qp import default_route
from . import trust_region
from .result import SolveResult
from .start import project_start
from .step import StructuredStep

MODELS = ("gauss-newton", "convexified", "newton")
LOCAL_RADIUS = 0.1  # default initial trust radius from the given start, relative to v_lim


def _check(name: str, value, kind: str, low=None, high=None, strict_low: bool = False, allow_none: bool = False):
    """Validate one setting (type and range), naming it."""
    if value is None and allow_none:
        return
    if kind == "int":
        ok = isinstance(value, (int, np.integer)) and not isinstance(value, bool)
    else:
        ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    if not ok:
        raise InvalidInputError(name, f"must be {'an integer' if kind == 'int' else 'a number'}, got {value!r}"[:120])
    if kind == "float" and math.isnan(value):
        raise InvalidInputError(name, "must not be NaN")
    if low is not None and (value <= low if strict_low else value < low):
        raise InvalidInputError(name, f"must be {'>' if strict_low else '>='} {low}, got {value!r}")
    if high is not None and value > high:
        raise InvalidInputError(name, f"must be <= {high}, got {value!r}")


@dataclass(frozen=True)
class SCPSettings:
    """Trust-region SCP settings.

    Attributes
    ----------
    model : {"newton", "gauss-newton", "convexified"}
        "newton" (the default): the exact Hessian when it is positive definite, else stiffened
        along the input limits tight at the iterate (which leaves the QP's solution unchanged
        while they stay active); the negative curvature of too-short edges scaled by 1, 0.5,
        0.25 in turn until one of them is positive definite; else the convexified model.
        "gauss-newton": linearized residuals alone (method ``scp-gn``; linear convergence on
        large-residual steps). "convexified": Gauss-Newton plus the positive-semidefinite part of
        the residual curvature (for distances: the exact Hessian of edges that are too long).
        Every model gives a convex QP and the ratio test is on the true J.
    max_iterations : int
        Iteration limit per start (status ``max_iterations``).
    initial_radius : float, optional
        Trust radius at the start (m/s, infinity norm on the inputs). Default: ``0.1 v_lim`` for
        a single start (``starts=1``, the closed loop's warm start and ``scp-local``), which keeps
        the method in that start's basin (on the transient family the whole box, ``v_lim``, cost
        35 % more time and jumped basins more often), and ``v_lim`` for every start of a
        multi-start call, whose purpose is to explore (on the steady comparison set a small first
        radius lowered the three-start reach from 99.6 % to 99.2 %).
    max_radius : float, optional
        The radius's cap (m/s, default ``2 v_lim``).
    min_radius : float
        The method stops (optimal: no decrease possible) when the radius falls below it.
    rho0 : float
        Ratio test: a step whose actual-to-predicted decrease ratio is below it is rejected.
    rho1 : float
        Below it the radius shrinks.
    rho2 : float
        Above it (at the radius) the radius grows.
    shrink : float
        Factor of a shrinking radius.
    grow : float
        Factor of a growing radius.
    tol_decrease : float
        Stop when the predicted decrease is below ``tol_decrease * max(1, J)`` ...
    tol_step : float
        ... and the step below ``tol_step`` (m/s).
    starts : int
        SCP runs from ``starts`` distinct points of :func:`start_points` (the given start, zero,
        the previous inputs held, then seeded random points of the input box) and keeps the best.
        The closed loop uses 1 (its warm start).
    seed : int
        Seed of the random starts.
    time_limit : float
        Seconds for the whole call (status ``time_limit`` when reached).
    penalty : float
        Exact-penalty weight of constraints other than the input limits, relative to
        ``max(1, J(start))``.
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
    time_limit: float = math.inf
    penalty: float = 1e3

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise InvalidInputError("scp.model", f"must be one of {MODELS}, got {self.model!r}")
        _check("scp.max_iterations", self.max_iterations, "int", 1)
        _check("scp.starts", self.starts, "int", 1, 1000)
        _check("scp.seed", self.seed, "int", 0)
        for name in ("rho0", "rho1", "rho2", "shrink", "grow", "tol_decrease", "tol_step", "min_radius", "penalty"):
            _check(f"scp.{name}", getattr(self, name), "float", 0)
            if not math.isfinite(getattr(self, name)):
                raise InvalidInputError(f"scp.{name}", "must be finite")
        for name in ("initial_radius", "max_radius"):
            _check(f"scp.{name}", getattr(self, name), "float", 0, strict_low=True, allow_none=True)
            if getattr(self, name) is not None and not math.isfinite(getattr(self, name)):
                raise InvalidInputError(f"scp.{name}", "must be finite")
        _check("scp.time_limit", self.time_limit, "float", 0, strict_low=True)
        if not 0 <= self.rho0 < self.rho1 < self.rho2 <= 1:
            raise InvalidInputError("scp.rho", "need 0 <= rho0 < rho1 < rho2 <= 1")
        if not 0 < self.shrink < 1 < self.grow:
            raise InvalidInputError("scp.shrink/grow", "need 0 < shrink < 1 < grow")


START_NAMES = ("given", "zero", "held")


def start_points(problem, given: np.ndarray, count: int, seed: int = 0) -> list[tuple[str, np.ndarray]]:
    """``count`` distinct deterministic starts, named: the given one, zero, the previous inputs
    held, then seeded random points of the input box (a duplicate is replaced by the next
    point). Starts outside the input limits are projected onto them when they are run."""
    held = np.repeat(problem.previous_inputs[1:][None], problem.control_horizon, axis=0).reshape(-1)
    candidates = list(zip(START_NAMES, [given.reshape(-1), np.zeros(problem.n_vars), held]))
    rng = None
    unique: list[tuple[str, np.ndarray]] = []
    drawn = 0
    while len(unique) < count:
        if candidates:
            name, p = candidates.pop(0)
        else:
            if rng is None:
                rng = np.random.default_rng(seed)
                lim = problem.input_limits
                if lim is not None and lim.set == "box":
                    lo, hi = lim.tiled(problem)[:2]
                elif lim is not None:
                    lo, hi = np.full(problem.n_vars, -lim.v_lim), np.full(problem.n_vars, lim.v_lim)
                else:
                    lo, hi = np.full(problem.n_vars, -1.0), np.ones(problem.n_vars)
            drawn += 1
            name, p = f"random {drawn}", rng.uniform(lo, hi)
        if not any(np.array_equal(p, q) for _, q in unique):
            unique.append((name, p))
    return unique


def _v_lim(problem) -> float:
    lim = problem.input_limits
    return 1.0 if lim is None else lim.v_lim


def solve_scp(problem, request) -> SolveResult:
    """Minimize J by trust-region SCP from ``request.initial_guess`` (and more starts when
    ``settings.starts > 1``, for nonconvex problems)."""
    settings = request.settings
    if settings.starts > 1 and not problem.is_quadratic():  # a convex problem needs one start
        return _best_of_starts(problem, request)
    return _single(problem, request, request.initial_guess)


def _single(problem, request, z0: np.ndarray, local: bool = True, incumbent=None) -> SolveResult:
    """One SCP run from z0 (``local``: the default radius keeps it in z0's basin; ``incumbent``:
    ``(z, J)`` of a better earlier start, which lets the compiled loop stop a start that cannot
    beat it)."""
    settings = request.settings
    start = time.perf_counter()
    route = request.backend or default_route(problem.input_set == "norm")
    model = StructuredStep(problem, route, settings.model, settings.penalty, request.workspace)
    z0 = np.asarray(z0, dtype=float).reshape(-1)
    v = _v_lim(problem)
    radius = settings.initial_radius or (LOCAL_RADIUS * v if local else v)
    max_radius = settings.max_radius or 2.0 * v
    if model.can_run_compiled(request.deadline):  # the start's projection too
        outcome, projected = model.run_compiled(z0, settings, radius, max_radius, incumbent, request.deadline)
    else:
        z0, projected = project_start(problem, z0, request.workspace)
        outcome = trust_region.run(model, z0, settings, radius, max_radius, model._unbounded, request.deadline)
    U = outcome.z.reshape(problem.input_shape)
    status, message = outcome.status, outcome.message
    point = model.current
    violation = point.violation if point is not None else 0.0
    if status == "optimal" and violation > 1e-6:
        status = "solver_error"
        message = (f"stopped at a stationary point of the exact penalty where the constraints are violated by "
                   f"{violation:.3g} (no certificate that they cannot be met)")
    elapsed = time.perf_counter() - start
    jit.mark_compiled("scp")
    stats = {"settings": settings, **model.stats(), "qp_time": outcome.qp_time, "start_projected": projected}
    result = SolveResult(status, np.nan, U, len(outcome.history) - 1, elapsed, solver=model.last_route or route,
                         qp_iterations=outcome.qp_iterations, wall_time=elapsed, message=message,
                         history=outcome.history, stats=stats)
    J = outcome.objective
    if math.isfinite(J) and status != "dominated":
        # J from the structured evaluation of every part at an iterate within the input limits
        # (the same function as the problem's own J: a test compares them), and its violation
        result.objective = float(J)
        result._verified = violation <= 1e-6 or status != "optimal"
    # within the box and rate limits to 1e-12 absolute: within them relative to each limit too
    result._within = model.within_limits
    return result


@lru_cache(maxsize=64)
def _one_start(settings: SCPSettings) -> SCPSettings:
    return replace(settings, starts=1)


def _best_of_starts(problem, request) -> SolveResult:
    """Best of single-start SCP runs from :func:`start_points` (ties: the earlier start). The
    given start runs first and exactly as ``scp-local`` does (same first radius, nothing to stop
    it), so the result is never worse than ``scp-local`` from that start; the others explore
    (first radius ``v_lim``) and one that cannot end below the best so far is stopped early
    (status ``dominated``). Iterations and times are totals, the history is the best run's, and
    ``stats["starts"]`` says what each start reached."""
    settings = request.settings
    single = replace(request, settings=_one_start(settings))
    start = time.perf_counter()
    results, incumbent, reached = [], None, []
    for index, (name, z0) in enumerate(start_points(problem, request.initial_guess, settings.starts, settings.seed)):
        given = index == 0
        result = _single(problem, single, z0, local=given, incumbent=None if given else incumbent)
        if not math.isfinite(result.objective):
            result.objective = problem.objective(result.inputs)
        results.append(result)
        reached.append({"start": name, "status": result.status, "objective": float(result.objective),
                        "iterations": result.iterations, "projected": bool(result.stats.get("start_projected"))})
        if result.status == "time_limit":
            break
        if result.status == "optimal" and (incumbent is None or result.objective < incumbent[1]):
            incumbent = (result.inputs.reshape(-1), result.objective)
    best = min(results, key=lambda r: (r.status != "optimal", r.objective))
    best.iterations = sum(r.iterations for r in results)
    best.qp_iterations = sum(r.qp_iterations for r in results)
    best.solve_time = time.perf_counter() - start
    best.wall_time = best.solve_time
    best.stats = {**best.stats, "settings": settings, "starts": reached,
                  "objectives": [r.objective for r in results]}
    return best
