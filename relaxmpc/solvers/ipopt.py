"""The MPC as an NLP in CasADi, solved by IPOPT (exact Hessian) or FATROP: the reference.

The symbolic problem is built once per problem shape (and input set, plugin, tolerances) with
all data as CasADi parameters, and then solved for any instance of that shape.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import scipy.sparse as sp

from ..errors import SolverNotFoundError
from ..problems import CentroidMPC, MPCProblem, _structure
from .result import SolveResult

IPOPT_STATUS = {
    "Solve_Succeeded": "optimal",
    "Solved_To_Acceptable_Level": "optimal",
    "Maximum_Iterations_Exceeded": "max_iterations",
    "Maximum_CpuTime_Exceeded": "max_iterations",
    "Maximum_WallTime_Exceeded": "max_iterations",
    "Infeasible_Problem_Detected": "infeasible",
    "Restoration_Failed": "solver_error",
    "Invalid_Number_Detected": "solver_error",
}


@dataclass(frozen=True)
class IpoptSettings:
    """IPOPT settings. ``starts="best"`` is the best-known mode: the given start, zero and
    ``random_starts`` seeded random points in the input set, keeping the best answer."""

    tol: float = 1e-10
    max_iterations: int = 3000
    starts: str = "given"
    random_starts: int = 8
    seed: int = 0


@dataclass(frozen=True)
class FatropSettings:
    tol: float = 1e-10
    max_iterations: int = 3000


def _casadi():
    try:
        import casadi
    except ImportError:  # pragma: no cover - exercised only without the extra
        raise SolverNotFoundError("CasADi is not installed: pip install 'relaxmpc[ipopt]'") from None
    return casadi


def _dm(ca, matrix):
    return ca.DM(sp.csc_matrix(matrix))


@lru_cache(maxsize=32)
def build_nlp(structure_key: tuple, input_set: str, plugin: str, tol: float, max_iterations: int):
    """A CasADi solver for one problem shape; parameters p = [P0, u_prev_F, u_L, yd, Te, q, r]."""
    ca = _casadi()
    kind, N, edges, Np, Nc = structure_key
    st = _structure(structure_key)
    S = st.features
    n = Nc * (N - 1) * 2
    z = ca.SX.sym("z", n)
    P0 = ca.SX.sym("P0", 2 * N)
    prev = ca.SX.sym("prev", 2 * (N - 1))
    uL = ca.SX.sym("uL", 2 * Np)
    n_targets = len(edges) if kind == "distance" else 2 * N
    yd = ca.SX.sym("yd", n_targets)
    Te, q, r = ca.SX.sym("Te"), ca.SX.sym("q"), ca.SX.sym("r")
    A0 = np.kron(S, np.eye(2))  # vec(P0) -> vec(S P0)
    b0 = np.kron(S[:, :1], np.eye(2))  # leader displacement -> features
    free = ca.mtimes(_dm(ca, np.kron(np.ones((Np, 1)), A0)), P0) + Te * ca.mtimes(
        _dm(ca, np.kron(np.tril(np.ones((Np, Np))), b0)), uL)
    X = free + Te * ca.mtimes(_dm(ca, st.prediction), z)
    if kind == "distance":
        squared = X[0::2] ** 2 + X[1::2] ** 2
        residual = ca.repmat(yd, Np, 1) - squared
    else:
        residual = ca.repmat(yd, Np, 1) - X
    D = _dm(ca, st.increments)
    d0 = ca.vertcat(prev, ca.DM.zeros(n - prev.numel()))
    increments = ca.mtimes(D, z) - d0
    J = q * ca.sumsqr(residual) + r * ca.sumsqr(increments)
    if input_set == "box":
        g = increments
    else:
        g = ca.vertcat(z[0::2] ** 2 + z[1::2] ** 2, increments[0::2] ** 2 + increments[1::2] ** 2)
    nlp = {"x": z, "p": ca.vertcat(P0, prev, uL, yd, Te, q, r), "f": J, "g": g}
    if plugin == "ipopt":
        # bound_relax_factor 0: IPOPT otherwise relaxes the rate constraints by 1e-8 and reports
        # objectives below the exact optimum (seen: 5e-7 below the centroid QP)
        options = {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes", "ipopt.tol": tol,
                   "ipopt.bound_relax_factor": 0.0,
                   "ipopt.max_iter": max_iterations}
    else:
        options = {"print_time": 0, "structure_detection": "none", "fatrop.print_level": 0,
                   "fatrop.tol": tol, "fatrop.max_iter": max_iterations}
    return ca.nlpsol(f"relaxmpc_{plugin}", plugin, nlp, options)


def _parameters(problem: MPCProblem) -> np.ndarray:
    if isinstance(problem, CentroidMPC):
        targets = problem.targets.ravel()
    else:
        targets = problem.desired_distances**2
    return np.concatenate([problem.positions.ravel(), problem.previous_inputs[1:].ravel(),
                           problem.leader_inputs.ravel(), targets,
                           [problem.sample_time, problem.q, problem.r]])


def _bounds(problem: MPCProblem):
    n = problem.n_vars
    if problem.input_set == "box":
        return (np.full(n, -problem.v_lim), np.full(n, problem.v_lim),
                np.full(n, -problem.rate_limit), np.full(n, problem.rate_limit))
    half = n // 2
    return (np.full(n, -np.inf), np.full(n, np.inf), np.full(n, -np.inf),
            np.concatenate([np.full(half, problem.v_lim**2), np.full(half, problem.rate_limit**2)]))


def _one_start(solver, problem, z0, plugin):
    lbx, ubx, lbg, ubg = _bounds(problem)
    start = time.perf_counter()
    out = solver(x0=z0, p=_parameters(problem), lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    elapsed = time.perf_counter() - start
    stats = solver.stats()
    z = np.array(out["x"]).reshape(-1)
    if plugin == "ipopt":
        status = IPOPT_STATUS.get(stats["return_status"], "solver_error")
        message = stats["return_status"]
    else:
        status = "optimal" if stats.get("success") else "solver_error"
        message = str(stats.get("return_status"))
    if not np.all(np.isfinite(z)) or problem.constraint_violation(z) > 1e-6:
        status = "solver_error" if status == "optimal" else status
    history = [float(v) for v in stats.get("iterations", {}).get("obj", [])]
    return z, status, int(stats.get("iter_count", len(history))), elapsed, message, history


def _start_points(problem, z_given, settings) -> list[np.ndarray]:
    if settings.starts == "given":
        return [z_given]
    rng = np.random.default_rng(settings.seed)
    points = [z_given, np.zeros_like(z_given)]
    for _ in range(settings.random_starts):
        z = rng.uniform(-problem.v_lim, problem.v_lim, z_given.size)
        if problem.input_set == "norm":
            pairs = z.reshape(-1, 2)
            pairs *= np.minimum(1.0, problem.v_lim / np.maximum(np.linalg.norm(pairs, axis=1, keepdims=True), 1e-12))
        points.append(z)
    return points


def _solve_nlp(problem, plugin, settings, initial_guess, method):
    if settings.__class__ is IpoptSettings and settings.starts not in ("given", "best"):
        from ..errors import InvalidInputError

        raise InvalidInputError("ipopt.starts", f"must be 'given' or 'best', got {settings.starts!r}")
    wall = time.perf_counter()
    solver = build_nlp(problem._structure_key(), problem.input_set, plugin, settings.tol, settings.max_iterations)
    z_given = (problem.default_guess() if initial_guess is None else np.asarray(initial_guess, float)).reshape(-1)
    starts = _start_points(problem, z_given, settings) if isinstance(settings, IpoptSettings) else [z_given]
    best = None
    total_iter, total_time = 0, 0.0
    for z0 in starts:
        z, status, iters, elapsed, message, history = _one_start(solver, problem, z0, plugin)
        total_iter += iters
        total_time += elapsed
        J = problem.objective(z) if np.all(np.isfinite(z)) else np.inf
        candidate = (status != "optimal", J, z, status, message, history, iters)
        if best is None or candidate[:2] < best[:2]:
            best = candidate
    _, J, z, status, message, history, iters = best
    if not np.all(np.isfinite(z)):
        z = z_given
    U = z.reshape(problem.input_shape)
    return SolveResult(status, problem.objective(U), U, total_iter if len(starts) > 1 else iters, total_time,
                       method=method, solver=f"casadi-{plugin}", wall_time=time.perf_counter() - wall,
                       message=message, history=[{"iteration": k, "objective": v} for k, v in enumerate(history)],
                       stats={"starts": len(starts)})


def solve_ipopt(problem: MPCProblem, backend: str | None = None, settings: IpoptSettings | None = None,
                initial_guess=None, workspace: dict | None = None) -> SolveResult:
    """IPOPT with the exact Hessian from the given start (or the best of several starts)."""
    return _solve_nlp(problem, "ipopt", settings or IpoptSettings(), initial_guess, "ipopt")


def solve_fatrop(problem: MPCProblem, backend: str | None = None, settings: FatropSettings | None = None,
                 initial_guess=None, workspace: dict | None = None) -> SolveResult:
    """CasADi's FATROP plugin on the same NLP (general structure: no stage detection)."""
    return _solve_nlp(problem, "fatrop", settings or FatropSettings(), initial_guess, "fatrop")
