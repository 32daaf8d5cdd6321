"""FATROP (CasADi) on the staged formulation of the MPC: multiple shooting with the states as
variables, so that FATROP's optimal-control structure detection applies.

Stage k = 0..Np has the state ``x_k = (follower states, u_{k-1})`` (the previous input is carried
so that the rate limit and the input-rate cost are stage-local) and, for k < Np, the control
``u_k``. Dynamics ``x_{k+1} = (f(states_k, u_k), u_k)``; path constraints: the input limits and
``|u_k - u_{k-1}| <= rate`` for k < Nc, and the hold ``u_k = u_{k-1}`` for k >= Nc. Every built-in
cost term is a sum over steps of a function of that step's positions (and inputs), so the
objective is stage-separable. Variables are ordered ``x_0, u_0, x_1, u_1, ..., x_Np``. Extra
constraints and the "norm" input set are refused (see ``FATROP_CAPABILITIES``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from functools import lru_cache
from typing import ClassVar

import numpy as np

from ..errors import InvalidInputError
from ..modelling.capabilities import Capabilities
from . import nlp
from .nlp import SymbolicTrajectory, _Holder
from .result import SolveResult

STAGEWISE_COSTS = {"distance", "centroid", "absolute", "bearing", "input-rate", "input-magnitude"}
# Only the input limits become stage-wise path constraints here; FATROP stops without success on the
# norm input set's quadratic rows (seen on random problems, where IPOPT converges), so box only.
FATROP_CAPABILITIES = Capabilities(
    costs=STAGEWISE_COSTS, forms={"least-squares"}, constraints={"input-limits"}, input_sets={"box"},
    requires_casadi=True,
    why={"costs": "FATROP's staged NLP takes only built-in least-squares terms whose residuals are stage-local; "
                  "a user term has no stage layout: use 'ipopt'",
         "constraints": "only the input limits become FATROP's stage-wise path constraints: use 'ipopt'",
         "input_set": "FATROP stops without success on the norm set's quadratic rows: use 'ipopt'"})


@dataclass(frozen=True)
class FatropSettings:
    """FATROP settings; ``structure`` is "staged" (the formulation above, structure detection on)
    or "general" (the same NLP as IPOPT's, without structure). There is no ``time_limit``:
    FATROP has no time option and CasADi calls no iteration callback for it."""

    tol: float = 1e-10
    max_iterations: int = 3000
    structure: str = "staged"
    no_time_limit: ClassVar[str] = ("FATROP has no time option, and CasADi calls no iteration callback for it; "
                                    "bound it with max_iterations")

    def __post_init__(self) -> None:
        if self.structure not in ("staged", "general"):
            raise InvalidInputError("fatrop.structure", f"must be 'staged' or 'general', got {self.structure!r}")
        if isinstance(self.max_iterations, bool) or not isinstance(self.max_iterations, int) or self.max_iterations < 1:
            raise InvalidInputError("fatrop.max_iterations", f"must be a positive integer, got {self.max_iterations!r}")
        if isinstance(self.tol, bool) or not isinstance(self.tol, (int, float)) or not self.tol > 0:
            raise InvalidInputError("fatrop.tol", f"must be positive, got {self.tol!r}")


@lru_cache(maxsize=16)
def _staged(key, holder):
    ca = nlp.casadi()
    problem = holder.problem
    tol, max_iterations = key[1], key[2]
    N, F, Np, Nc = problem.n_robots, problem.n_followers, problem.prediction_horizon, problem.control_horizon
    nu, nx, model = problem.n_inputs, problem.model.state_dim, problem.model
    p = ca.MX.sym("p", len(nlp.parameters(problem)))
    # parameters as in relaxmpc.solvers.nlp
    o = 2 * N
    o += F * nu
    uL = p[o:o + 2 * Np]
    o += 2 * Np
    Te = p[o]
    o += 1
    drift = p[o:o + 2 * N]
    o += 2 * N + F * nx
    term_offset = o
    P0 = p[0:2]
    w, g, lbg_kind = [], [], []
    xs, us = [], []
    width_x = F * nx + F * nu
    for k in range(Np + 1):
        xk = ca.MX.sym(f"x{k}", width_x)
        xs.append(xk)
        w.append(xk)
        if k < Np:
            uk = ca.MX.sym(f"u{k}", F * nu)
            us.append(uk)
            w.append(uk)
    lim = problem.input_limits
    for k in range(Np):
        states, prev, u = xs[k][:F * nx], xs[k][F * nx:], us[k]
        nxt = []
        for f in range(F):
            s = model.casadi_step(states[f * nx:(f + 1) * nx], u[f * nu:(f + 1) * nu], Te)
            shift = Te * drift[2 * (f + 1):2 * (f + 2)]
            nxt.append(ca.vertcat(s[0:2] + shift, s[2:]) if nx > 2 else s + shift)
        g.append(xs[k + 1] - ca.vertcat(*nxt, u))  # gap-closing form x_{k+1} - f(x_k, u_k)
        lbg_kind.append(("eq", F * nx + F * nu))
        if k < Nc:
            if lim is not None:
                g.append(u - prev)
                lbg_kind.append(("rate", F * nu))
        else:
            g.append(u - prev)
            lbg_kind.append(("eq", F * nu))
    # the whole trajectory in the layouts of SymbolicTrajectory, from stage variables
    leader = []
    pos = P0
    for k in range(Np):
        pos = pos + Te * (uL[2 * k:2 * k + 2] + drift[0:2])
        leader.append(pos)
    positions, states_all = [], []
    for k in range(1, Np + 1):
        positions.append(leader[k - 1])
        for f in range(F):
            positions.append(xs[k][f * nx:f * nx + 2])
            states_all.append(xs[k][f * nx:(f + 1) * nx])
    inputs = ca.vertcat(*us[:Nc])
    increments = ca.vertcat(*[us[k] - xs[k][F * nx:] for k in range(Nc)])
    sym = SymbolicTrajectory(ca.vertcat(*positions), ca.vertcat(*states_all), inputs, increments, N, Np, Nc,
                             problem)
    J = 0
    offset = term_offset
    for term in problem.costs:
        size = len(term.parameters())
        params = p[offset:offset + size]
        offset += size
        J = J + term.casadi_weight(params) * ca.sumsqr(term.casadi_residuals(sym, params))
    nlp_dict = {"x": ca.vertcat(*w), "p": p, "f": J, "g": ca.vertcat(*g)}
    equality = [kind == "eq" for kind, size in lbg_kind for _ in range(size)]
    options = {"print_time": 0, "fatrop.print_level": 0, "fatrop.tol": tol, "fatrop.max_iter": max_iterations,
               "structure_detection": "auto", "equality": equality, "expand": True}
    solver = ca.nlpsol("relaxmpc_fatrop_staged", "fatrop", nlp_dict, options)
    return solver, lbg_kind, width_x


def _staged_bounds(problem, lbg_kind, width_x):
    F, Np, nu = problem.n_followers, problem.prediction_horizon, problem.n_inputs
    lim = problem.input_limits
    x0 = np.concatenate([problem.initial_states.ravel(), problem.previous_inputs[1:].ravel()])
    lbw, ubw = [], []
    for k in range(Np + 1):
        if k == 0:
            lbw.append(x0)
            ubw.append(x0)
        else:
            lbw.append(np.full(width_x, -np.inf))
            ubw.append(np.full(width_x, np.inf))
        if k < Np:
            if lim is not None:
                lower, upper, _ = lim.rows(F)
                lbw.append(lower.reshape(-1))
                ubw.append(upper.reshape(-1))
            else:
                lbw.append(np.full(F * nu, -np.inf))
                ubw.append(np.full(F * nu, np.inf))
    lbg, ubg = [], []
    for kind, size in lbg_kind:
        if kind == "eq":
            lbg.append(np.zeros(size))
            ubg.append(np.zeros(size))
        else:  # rate rows
            rho = lim.rows(F)[2].reshape(-1)
            lbg.append(-rho)
            ubg.append(rho)
    return np.concatenate(lbw), np.concatenate(ubw), np.concatenate(lbg), np.concatenate(ubg)


def _staged_start(problem, z0: np.ndarray, width_x: int) -> np.ndarray:
    """The stage variables for the input sequence z0 (states by forward simulation)."""
    F, Np, Nc, nu = problem.n_followers, problem.prediction_horizon, problem.control_horizon, problem.n_inputs
    U = z0.reshape(Nc, F, nu)
    t = problem.predict(z0)
    out = []
    prev = problem.previous_inputs[1:]
    for k in range(Np + 1):
        states = problem.initial_states if k == 0 else t.states[k - 1]
        out.append(np.concatenate([states.ravel(), prev.ravel()]))
        if k < Np:
            u = U[min(k, Nc - 1)]
            out.append(u.ravel())
            prev = u
    return np.concatenate(out)


def _inputs_from_stages(problem, w: np.ndarray, width_x: int) -> np.ndarray:
    F, Nc, nu = problem.n_followers, problem.control_horizon, problem.n_inputs
    stride = width_x + F * nu
    return np.concatenate([w[k * stride + width_x:k * stride + width_x + F * nu] for k in range(Nc)])


def solve_fatrop(problem, request) -> SolveResult:
    """FATROP on the staged formulation (or, with ``structure="general"``, on IPOPT's NLP)."""
    settings = request.settings
    wall = time.perf_counter()
    p = nlp.parameters(problem)
    if settings.structure == "general":
        built = nlp.build(problem, "fatrop", settings.tol, settings.max_iterations)
        solver = built.solver
        lbx, ubx, lbg, ubg = nlp.bounds(problem)
        x0 = request.initial_guess
    else:
        solver, kinds, width_x = _staged((problem.shape_key(), settings.tol, settings.max_iterations),
                                         _Holder(problem))
        lbx, ubx, lbg, ubg = _staged_bounds(problem, kinds, width_x)
        x0 = _staged_start(problem, request.initial_guess, width_x)
    start = time.perf_counter()
    out = solver(x0=x0, p=p, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    elapsed = time.perf_counter() - start
    stats = solver.stats()
    w = np.array(out["x"]).reshape(-1)
    z = w if settings.structure == "general" else _inputs_from_stages(problem, w, width_x)
    status = "optimal" if stats.get("success") else "solver_error"
    if not np.all(np.isfinite(z)) or problem.constraint_violation(z) > 1e-6:
        status = "solver_error"
    history = [float(v) for v in stats.get("iterations", {}).get("obj", [])]
    return SolveResult(status, math.nan, z.reshape(problem.input_shape), int(stats.get("iter_count", len(history))),
                       elapsed, solver=f"casadi-fatrop-{settings.structure}", wall_time=time.perf_counter() - wall,
                       message=str(stats.get("return_status")),
                       history=[{"iteration": k, "objective": v} for k, v in enumerate(history)])
