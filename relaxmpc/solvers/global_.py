"""Global solvers as reference methods: the distance MPC (SPEC §3) as a nonconvex QCQP, solved to
proven global optimality by Gurobi (``gurobipy``, extra ``gurobi``) or SCIP (``PySCIPOpt``, extra
``scip``).

The QCQP is built from the problem's terms (distance tracking, input rate and input magnitude;
single-integrator followers, box input limits), so it is the problem the user gave:

- the edge vectors are affine in the inputs, ``x_e(k) = c_e(k) + M_e(k) z`` (the prediction of
  SPEC §3, with the leader's predicted motion and any drift in ``c``);
- each squared-length residual ``s_e(k) = ||x_e(k)||² - d_e²`` of the first ``Nc`` steps is a
  variable with one nonconvex quadratic equality;
- over the held-input tail (``k >= Nc``) the vectors move linearly, ``M_e(k) = A_e + (k - Nc) B_e``,
  so every tail residual is affine in three quadratics of the inputs, ``‖A_e z‖²``, ``A_e z · B_e z``
  and ``‖B_e z‖²`` (three equalities per edge instead of one per step: the formulation that lets
  the solvers prove optimality in seconds rather than time out);
- the objective ``Σ w s² + r ||Δu||² + m ||u||²`` is a convex quadratic of those (SCIP: through an
  epigraph variable, its objective being linear).

A result is ``optimal`` only when ``(J - LB) / |J| <= gap`` is proven, with J the problem's own
objective evaluated exactly at the returned inputs (repaired into the limits) and LB the solver's
dual bound; otherwise ``time_limit`` (the incumbent, its J and the bound in ``stats``). The dual
bounds are also registered as relaxations (``rm.bound(problem, "gurobi")``): a floating-point bound
of a spatial branch and bound at feasibility tolerance ``feasibility_tol``, not an exact
certificate. Gurobi's pip-installed licence is size-limited (2000 variables and constraints): a
problem beyond it is refused by name, before solving.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from ..errors import UnsupportedProblemError
from ..modelling.capabilities import GLOBAL_QCQP
from ..relaxations.result import relative_gap
from .result import SolveResult

CAPABILITIES = GLOBAL_QCQP
GUROBI_SIZE_LIMIT = 2000  # variables and constraints of the pip-installed (size-limited) licence


@dataclass(frozen=True)
class GlobalSettings:
    """Settings of the global solvers.

    Attributes
    ----------
    gap : float
        Relative gap ``(J - LB) / |J|`` to prove (default 1e-4), J evaluated exactly.
    time_limit : float
        Seconds (default 120); the model's build is counted.
    threads : int
        Solver threads (default 1).
    feasibility_tol : float
        The solvers' feasibility tolerance on the quadratic equalities (default 1e-9).
    tail : bool
        Write the held-input tail through three quadratics per edge (default True); False writes
        one equality per step.
    """

    gap: float = 1e-4
    time_limit: float = 120.0
    threads: int = 1
    feasibility_tol: float = 1e-9
    tail: bool = True


@dataclass
class QCQP:
    """The distance MPC as data for a QCQP modeller (see the module docstring).

    Attributes
    ----------
    lower : array, shape (n,)
        Input lower bounds.
    upper : array, shape (n,)
        Input upper bounds.
    D : array, shape (n, n); d0 : array, shape (n,); rate : array, shape (n,)
        Rate rows: ``-rate <= D z - d0 <= rate``.
    head : list of tuple
        ``(c (2,), M (2, n), d², weight)`` of each residual with its own equality.
    tails : list of tuple
        ``(A (2, n), B (2, n), [(t, c (2,)), ...], d², weight)`` per edge: the tail residuals
        ``||c + A z + t B z||² - d²``.
    rate_weight : float
        Weight of ``||Δu||²``.
    magnitude_weight : float
        Weight of ``||u||²``.
    """

    lower: np.ndarray
    upper: np.ndarray
    D: np.ndarray
    d0: np.ndarray
    rate: np.ndarray
    head: list
    tails: list
    rate_weight: float
    magnitude_weight: float

    @property
    def n(self) -> int:
        """The number of inputs."""
        return len(self.lower)

    def size(self) -> tuple[int, int]:
        """(variables, constraints) of the model the solvers build."""
        n_vars = self.n + len(self.head) + 3 * len(self.tails)
        n_cons = 2 * self.n + len(self.head) + 3 * len(self.tails)  # rate rows both ways, the equalities
        return n_vars, n_cons

    def objective(self, z: np.ndarray) -> float:
        """J at z from this data (checked against the problem's own objective in the tests)."""
        total = 0.0
        for c, M, d2, w in self.head:
            x = c + M @ z
            total += w * (x @ x - d2) ** 2
        for A, B, steps, d2, w in self.tails:
            for t, c in steps:
                x = c + A @ z + t * (B @ z)
                total += w * (x @ x - d2) ** 2
        inc = self.D @ z - self.d0
        return float(total + self.rate_weight * inc @ inc + self.magnitude_weight * z @ z)

    def bounds(self, M: np.ndarray, c: np.ndarray | None = None) -> np.ndarray:
        """Interval bound of ``|c + M z|`` per row over the input box."""
        reach = np.abs(M) @ np.maximum(np.abs(self.lower), np.abs(self.upper))
        return reach + (0.0 if c is None else np.abs(c))


def qcqp_of(problem, tail: bool = True) -> QCQP:
    """The QCQP data of a distance MPC (the module docstring's formulation)."""
    unsupported = CAPABILITIES.unsupported(problem)
    if unsupported or not hasattr(problem, "prediction_matrix"):
        raise UnsupportedProblemError("gurobi/scip", unsupported or ["a problem without the distance MPC's edges"])
    Np, Nc, m, n = problem.prediction_horizon, problem.control_horizon, len(problem.edges), problem.n_vars
    G = problem.prediction_matrix.toarray().reshape(Np, m, 2, n)
    free = np.asarray(problem.free_features, dtype=float)  # (Np, m, 2), k = 1..Np
    d2 = np.asarray(problem.squared_targets, dtype=float)
    weights = {}
    for term in problem.costs:
        weights[term.kind] = weights.get(term.kind, 0.0) + term.weight
    w = weights.get("distance", 0.0)
    lower, upper, rate = problem.input_limits.tiled(problem)
    D = problem.increment_matrix.toarray()
    head, tails = [], []
    first_tail = Nc - 1  # index of k = Nc: from there on the held input moves every edge linearly
    for e in range(m):
        use_tail = tail and Np - first_tail >= 3
        last_head = first_tail if use_tail else Np
        for k in range(last_head):
            head.append((free[k, e], G[k, e], d2[e], w))
        if use_tail:
            A = G[first_tail, e]
            B = G[first_tail + 1, e] - A
            steps = []
            for k in range(first_tail, Np):
                t = k - first_tail
                if not np.allclose(G[k, e], A + t * B, rtol=0, atol=1e-12):
                    raise UnsupportedProblemError("gurobi/scip", ["a prediction that is not linear over the "
                                                                  "held-input tail"])
                steps.append((t, free[k, e]))
            tails.append((A, B, steps, d2[e], w))
    return QCQP(np.asarray(lower, float), np.asarray(upper, float), D, np.asarray(problem.increment_offset, float),
                np.asarray(rate, float), head, tails, weights.get("input-rate", 0.0),
                weights.get("input-magnitude", 0.0))


# ---------------------------------------------------------------------------- Gurobi
def _gurobi_model(data: QCQP, settings: GlobalSettings, time_left: float):
    import gurobipy as gp
    from gurobipy import GRB

    env = gp.Env(empty=True)
    env.setParam("OutputFlag", 0)
    env.start()
    model = gp.Model("relaxmpc-distance-mpc", env=env)
    model.Params.NonConvex = 2
    model.Params.Threads = settings.threads
    model.Params.TimeLimit = max(time_left, 1e-3)
    model.Params.MIPGap = settings.gap / 2
    model.Params.MIPGapAbs = 1e-12
    model.Params.FeasibilityTol = max(settings.feasibility_tol, 1e-9)
    n = data.n
    z = model.addMVar(n, lb=data.lower, ub=data.upper, name="z")
    inc = data.D @ z - data.d0
    model.addConstr(inc <= data.rate)
    model.addConstr(inc >= -data.rate)
    objective = gp.QuadExpr()
    for c, M, d2, w in data.head:
        reach = data.bounds(M, c)
        s = model.addVar(lb=-d2, ub=float(reach @ reach) - d2)
        x = c + M @ z
        model.addConstr(s == x @ x - d2)
        objective += w * s * s
    for A, B, steps, d2, w in data.tails:
        a_reach, b_reach = data.bounds(A), data.bounds(B)
        alpha = model.addVar(lb=0.0, ub=float(a_reach @ a_reach))
        gamma = model.addVar(lb=0.0, ub=float(b_reach @ b_reach))
        beta = model.addVar(lb=-float(a_reach @ b_reach), ub=float(a_reach @ b_reach))
        Az, Bz = A @ z, B @ z
        model.addConstr(alpha == Az @ Az)
        model.addConstr(beta == Az @ Bz)
        model.addConstr(gamma == Bz @ Bz)
        for t, c in steps:
            s = float(c @ c) - d2 + 2 * (c @ A) @ z + 2 * t * (c @ B) @ z + alpha + 2 * t * beta + t * t * gamma
            objective += w * s * s
    if data.rate_weight:
        objective += data.rate_weight * (inc @ inc)
    if data.magnitude_weight:
        objective += data.magnitude_weight * (z @ z)
    model.setObjective(objective, GRB.MINIMIZE)
    return model, z


def solve_gurobi(problem, request) -> SolveResult:
    """Gurobi (NonConvex = 2) on the QCQP; see the module docstring."""
    import gurobipy as gp

    settings: GlobalSettings = request.settings
    started = time.perf_counter()
    data = qcqp_of(problem, settings.tail)
    n_vars, n_cons = data.size()
    limit = min(settings.time_limit, request.deadline - started) if math.isfinite(request.deadline) \
        else settings.time_limit
    try:
        model, z = _gurobi_model(data, settings, limit - (time.perf_counter() - started))
        model.Params.Seed = 0
        z.Start = np.clip(request.initial_guess, data.lower, data.upper)
        model.optimize()
    except gp.GurobiError as exc:
        if getattr(exc, "errno", None) == 10010 or "size-limited" in str(exc):
            raise UnsupportedProblemError("gurobi", [
                f"a problem this size ({n_vars} variables, {n_cons} constraints) under the size-limited licence "
                f"({GUROBI_SIZE_LIMIT} of each); a full Gurobi licence is needed"]) from None
        raise
    return _finish(problem, request, started, "gurobi", model.SolCount > 0 and z.X, model.ObjBound,
                   model.Status == 9, int(model.NodeCount), model.Runtime)


# ---------------------------------------------------------------------------- SCIP
def _scip_model(data: QCQP, settings: GlobalSettings, time_left: float):
    from pyscipopt import Model, quicksum

    model = Model("relaxmpc-distance-mpc")
    model.hideOutput()
    model.setParam("limits/time", max(time_left, 1e-3))
    model.setParam("limits/gap", settings.gap / 2)
    model.setParam("limits/absgap", 1e-12)
    model.setParam("numerics/feastol", max(settings.feasibility_tol, 1e-9))
    model.setParam("parallel/maxnthreads", settings.threads)
    model.setParam("randomization/randomseedshift", 0)
    n = data.n
    z = [model.addVar(lb=float(data.lower[j]), ub=float(data.upper[j])) for j in range(n)]

    def lin(row, const=0.0):
        return quicksum(float(row[j]) * z[j] for j in np.flatnonzero(row)) + float(const)

    incs = [lin(data.D[i], -data.d0[i]) for i in range(n)]
    for i in range(n):
        model.addCons(incs[i] <= float(data.rate[i]))
        model.addCons(incs[i] >= -float(data.rate[i]))
    squares = []
    aux = []  # (variable, its value at a given z): to hand SCIP a complete start
    for c, M, d2, w in data.head:
        reach = data.bounds(M, c)
        s = model.addVar(lb=-float(d2), ub=float(reach @ reach) - float(d2))
        x = [lin(M[i], c[i]) for i in range(2)]
        model.addCons(s == x[0] * x[0] + x[1] * x[1] - float(d2))  # the squared distance, written in the inputs
        squares.append((w, s))
        aux.append((s, lambda v, c=c, M=M, d2=d2: float((c + M @ v) @ (c + M @ v) - d2)))
    for A, B, steps, d2, w in data.tails:
        a_reach, b_reach = data.bounds(A), data.bounds(B)
        alpha = model.addVar(lb=0.0, ub=float(a_reach @ a_reach))
        gamma = model.addVar(lb=0.0, ub=float(b_reach @ b_reach))
        beta = model.addVar(lb=-float(a_reach @ b_reach), ub=float(a_reach @ b_reach))
        Az, Bz = [lin(A[i]) for i in range(2)], [lin(B[i]) for i in range(2)]
        model.addCons(alpha == Az[0] * Az[0] + Az[1] * Az[1])
        model.addCons(beta == Az[0] * Bz[0] + Az[1] * Bz[1])
        model.addCons(gamma == Bz[0] * Bz[0] + Bz[1] * Bz[1])
        aux += [(alpha, lambda v, A=A: float((A @ v) @ (A @ v))), (beta, lambda v, A=A, B=B: float((A @ v) @ (B @ v))),
                (gamma, lambda v, B=B: float((B @ v) @ (B @ v)))]
        for t, c in steps:
            s = lin(2 * (c @ A) + 2 * t * (c @ B), float(c @ c) - float(d2)) + alpha + 2 * t * beta + t * t * gamma
            squares.append((w, s))
    epigraph = model.addVar(lb=0.0, ub=None)
    expr = quicksum(float(w) * s * s for w, s in squares)
    if data.rate_weight:
        expr += float(data.rate_weight) * quicksum(v * v for v in incs)
    if data.magnitude_weight:
        expr += float(data.magnitude_weight) * quicksum(v * v for v in z)
    model.addCons(epigraph >= expr)
    model.setObjective(epigraph, "minimize")
    aux.append((epigraph, lambda v: data.objective(v)))
    return model, z, aux


def solve_scip(problem, request) -> SolveResult:
    """SCIP (spatial branch and bound) on the QCQP; see the module docstring."""
    settings: GlobalSettings = request.settings
    started = time.perf_counter()
    data = qcqp_of(problem, settings.tail)
    limit = min(settings.time_limit, request.deadline - started) if math.isfinite(request.deadline) \
        else settings.time_limit
    model, z, aux = _scip_model(data, settings, limit - (time.perf_counter() - started))
    start = model.createSol()
    z0 = np.clip(request.initial_guess, data.lower, data.upper)
    for var, value in zip(z, z0):
        model.setSolVal(start, var, float(value))
    for var, value in aux:
        model.setSolVal(start, var, value(z0))
    model.addSol(start, free=True)  # a start (checked by SCIP when it starts solving)
    model.optimize()
    solution = model.getBestSol() if model.getNSols() else None
    zs = None if solution is None else np.array([model.getSolVal(solution, v) for v in z])
    return _finish(problem, request, started, "scip", zs, model.getDualbound(), model.getStatus() == "timelimit",
                   int(model.getNNodes()), model.getSolvingTime())


# ---------------------------------------------------------------------------- shared
def _finish(problem, request, started, solver, z, dual_bound, timed_out, nodes, solver_time) -> SolveResult:
    settings: GlobalSettings = request.settings
    elapsed = time.perf_counter() - started
    if z is None or z is False:
        U = np.full(problem.input_shape, np.nan)
        return SolveResult("time_limit" if timed_out else "solver_error", math.nan, U, nodes, elapsed,
                           solver=solver, message=f"{solver} found no feasible point",
                           stats={"lower_bound": float(dual_bound), "gap": math.inf, "nodes": nodes})
    z = problem.repair(np.asarray(z, dtype=float))  # the solver's point, a hair outside active bounds
    J = problem.objective(z)
    gap = relative_gap(J, float(dual_bound))
    proven = math.isfinite(gap) and gap <= settings.gap
    status = "optimal" if proven else ("time_limit" if timed_out else "max_iterations")
    message = (f"proven: J = {J:.10g}, dual bound {dual_bound:.10g}, relative gap {gap:.2e}" if proven else
               f"not proven within the limits: J = {J:.10g}, dual bound {dual_bound:.10g}, gap {gap:.2e}")
    return SolveResult(status, J, z.reshape(problem.input_shape), nodes, elapsed, solver=solver,
                       message=message, stats={"lower_bound": float(dual_bound), "gap": gap, "nodes": nodes,
                                               "solver_time": float(solver_time)})


def bound_with(method: str):
    """A relaxation function ``(problem, solver) -> BoundResult`` from a global method's dual bound."""

    def bound(problem, solver: str = "default"):
        from ..relaxations.result import BoundResult
        from . import solve

        result = solve(problem, method=method)
        lb = float(result.stats.get("lower_bound", -math.inf))
        certified = math.isfinite(lb)
        return BoundResult(lb if certified else -math.inf, "optimal" if result.status == "optimal" else "inaccurate",
                           result.solve_time, certified, method, method, primal_objective=result.objective,
                           dual_objective=lb, accuracy={"gap": result.stats.get("gap", math.inf),
                                                        "nodes": result.stats.get("nodes", 0)},
                           candidate=result.inputs if np.all(np.isfinite(result.inputs)) else None,
                           candidate_objective=result.objective,
                           message="an exact lower bound (rational arithmetic) of relaxmpc's branch and bound"
                           if result.stats.get("exact") else "a floating-point dual bound of a spatial branch and "
                           "bound (feasibility tolerance 1e-9), not an exact certificate")

    return bound
