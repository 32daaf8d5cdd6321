"""Shor and Shor-RLT relaxations of the distance MPC (CVXPY; certified from Clarabel's dual).

Every squared distance is quadratic in the inputs, ``y_a(z) = c_a + 2 b_aᵀ z + zᵀ Q_a z`` with
``x_a = x0_a + G_a z``, ``b_a = G_aᵀ x0_a`` and ``Q_a = G_aᵀ G_a``; with ``Z = z zᵀ`` it is linear in
``(z, Z)``. Relaxing ``Z = z zᵀ`` to ``W = [1 zᵀ; z Z] ⪰ 0`` (Shor) turns J into a convex quadratic of
the lifted variables whose minimum is a lower bound on J over the feasible set: any feasible z
gives the feasible lifted point ``(z, z zᵀ)`` with the same objective.

- ``"shor"``: the lift with the linear input and rate constraints on z (and, for the "norm"
  input set, ``trace(Z_kf) <= v²`` from ``||u||² <= v²``);
- ``"shor-rlt"``: plus the reformulation-linearization cuts: for every pair of linear constraints
  ``g_i = β_i - α_iᵀ z >= 0`` the product ``g_i g_j >= 0``, linear in (z, Z) ("box" input set).

The reported ``lower_bound`` is the solver's *dual* objective (plus CVXPY's constant offset); it is
marked ``certified`` only when the solver reports optimal with primal and dual residuals and the
duality gap below tolerance.
"""

from __future__ import annotations

import time

import numpy as np

from ..modelling.problems import DistanceMPC
from .certify import conic_dual_bound
from .result import BoundResult


def _lifted_outputs(problem: DistanceMPC, z, Z):
    """Squared distances y_a (all a) as CVXPY expressions linear in (z, Z)."""
    import cvxpy as cp

    G3 = problem.prediction_matrix.toarray().reshape(-1, 2, problem.n_vars)  # includes Te
    X0 = problem.free_features.reshape(-1, 2)
    G2 = G3.reshape(-1, problem.n_vars)  # rows (a, d)
    b = np.einsum("ad,adn->an", X0, G3)
    c = np.sum(X0 * X0, axis=1)
    quad_rows = cp.sum(cp.multiply(G2 @ Z, G2), axis=1)  # g_(a,d)ᵀ Z g_(a,d)
    pair = np.kron(np.eye(len(c)), np.ones((1, 2)))  # sums the two coordinates of each residual
    return c + 2 * b @ z + pair @ quad_rows


def _linear_constraints(problem: DistanceMPC):
    """(α, β) with the box and rate constraints as ``β - α z >= 0``."""
    n = problem.n_vars
    D = problem.increment_matrix.toarray()
    d0, v, rate = problem.increment_offset, problem.v_lim, problem.rate_limit
    alpha = np.vstack([np.eye(n), -np.eye(n), D, -D])
    beta = np.concatenate([np.full(n, v), np.full(n, v), rate + d0, rate - d0])
    return alpha, beta


def project(problem: DistanceMPC, z: np.ndarray) -> np.ndarray:
    """The feasible point nearest to z (a small QP), for the relaxation's candidate."""
    import cvxpy as cp

    var = cp.Variable(problem.n_vars)
    D = problem.increment_matrix.toarray()
    inc = D @ var - problem.increment_offset
    if problem.input_set == "box":
        cons = [cp.abs(var) <= problem.v_lim, cp.abs(inc) <= problem.rate_limit]
    else:
        cons = [cp.norm(cp.reshape(var, (-1, 2), order="C"), 2, axis=1) <= problem.v_lim,
                cp.norm(cp.reshape(inc, (-1, 2), order="C"), 2, axis=1) <= problem.rate_limit]
    from ..qp.cvxpy_ import solve_quietly

    solve_quietly(cp.Problem(cp.Minimize(cp.sum_squares(var - z)), cons), "the projection of a relaxation's point",
                  "the point is repaired and checked before it is used", solver=cp.CLARABEL)
    return problem.repair(np.asarray(var.value))


def bound_shor(problem: DistanceMPC, relaxation: str = "shor-rlt", solver: str = "clarabel") -> BoundResult:
    """Lower-bound the distance MPC's J by the Shor (or Shor-RLT) relaxation; see the module docstring."""
    import cvxpy as cp  # here, not at import: CVXPY is the slowest part of starting relaxmpc

    n = problem.n_vars
    W = cp.Variable((n + 1, n + 1), symmetric=True)
    z, Z = W[1:, 0], W[1:, 1:]
    y = _lifted_outputs(problem, z, Z)
    targets = np.tile(problem.desired_distances**2, problem.prediction_horizon)
    D = problem.increment_matrix.toarray()
    increments = D @ z - problem.increment_offset
    objective = cp.Minimize(problem.q * cp.sum_squares(targets - y) + problem.r * cp.sum_squares(increments))
    constraints = [W >> 0, W[0, 0] == 1]
    if problem.input_set == "box":
        alpha, beta = _linear_constraints(problem)
        constraints.append(alpha @ z <= beta)
        if relaxation == "shor-rlt":
            az = cp.reshape(alpha @ z, (len(beta), 1), order="C")
            products = (np.outer(beta, beta) - beta[:, None] @ cp.reshape(alpha @ z, (1, len(beta)), order="C")
                        - az @ beta[None, :] + alpha @ Z @ alpha.T)
            upper = np.triu_indices(len(beta))
            constraints.append(products[upper] >= 0)
    else:
        for kf in range(n // 2):
            block = slice(2 * kf, 2 * kf + 2)
            constraints.append(cp.trace(Z[block, block]) <= problem.v_lim**2)
            constraints.append(cp.norm(z[block]) <= problem.v_lim)
        constraints.append(cp.norm(cp.reshape(increments, (-1, 2), order="C"), 2, axis=1) <= problem.rate_limit)
    prob = cp.Problem(objective, constraints)
    start = time.perf_counter()
    accuracy, dual, primal = {}, np.nan, np.nan
    try:
        if solver == "clarabel":
            proof = conic_dual_bound(prob)
            primal, dual, accuracy = proof.primal, proof.lower_bound, proof.accuracy
        else:
            from ..qp.cvxpy_ import solve_quietly

            solve_quietly(prob, "a Shor relaxation (SCS)", "its bound is reported optimal_inaccurate and is not "
                          "counted as a certificate", solver=cp.SCS, eps=1e-9, max_iters=100000)
            primal = float(prob.value) if prob.value is not None else np.nan
            accuracy = {"solver_status": prob.status}
    except (cp.SolverError, ValueError) as exc:
        return BoundResult(-np.inf, "solver_error", time.perf_counter() - start, False, relaxation, solver,
                           message=str(exc))
    elapsed = time.perf_counter() - start
    if solver == "clarabel":
        # the certificate rule (relaxmpc.relaxations.certify): here |z| <= v_lim, |Z| <= v_lim^2,
        # so a dual residual eps moves the bound by ~eps * v_lim^2, negligible at these tolerances
        certified, lower = proof.certified, proof.lower_bound
    else:  # SCS: a primal value, not a rigorous bound
        certified, lower = False, primal
    status = "optimal" if prob.status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) else "solver_error"
    if status == "optimal" and not certified:
        status = "inaccurate"
    candidate = cand_j = None
    if z.value is not None:
        candidate = project(problem, np.asarray(z.value)).reshape(problem.input_shape)
        cand_j = problem.objective(candidate)
    return BoundResult(float(max(lower, 0.0)) if np.isfinite(lower) else -np.inf, status, elapsed, certified,
                       relaxation, solver, primal_objective=primal, dual_objective=dual, accuracy=accuracy,
                       candidate=candidate, candidate_objective=np.nan if cand_j is None else cand_j,
                       message="" if certified else "not certified: solve inaccurate or not a dual bound")
