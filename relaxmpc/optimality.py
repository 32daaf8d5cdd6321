"""First-order optimality of a candidate answer: active constraints and the KKT residual."""

from __future__ import annotations

import numpy as np
from scipy.optimize import nnls

from .problems import MPCProblem


def constraint_gradients(problem: MPCProblem, inputs, active_tol: float = 1e-5):
    """Gradients (rows) of the constraints ``g_i(z) <= 0`` active at ``inputs`` (within
    ``active_tol``), for the "box" or "norm" input set of SPEC §3."""
    z = np.asarray(inputs, dtype=float).reshape(-1)
    n = z.size
    D = problem.increment_matrix.toarray()
    inc = D @ z - problem.increment_offset
    rows = []
    if problem.input_set == "box":
        eye = np.eye(n)
        for values, jac, limit in ((z, eye, problem.v_lim), (inc, D, problem.rate_limit)):
            for sign in (1.0, -1.0):
                for j in np.flatnonzero(sign * values - limit >= -active_tol):
                    rows.append(sign * jac[j])
    else:
        for values, jac, limit in ((z, np.eye(n), problem.v_lim), (inc, D, problem.rate_limit)):
            pairs = values.reshape(-1, 2)
            norms = np.linalg.norm(pairs, axis=1)
            for kf in np.flatnonzero(norms - limit >= -active_tol):
                unit = pairs[kf] / max(norms[kf], 1e-300)
                rows.append(unit @ jac[2 * kf : 2 * kf + 2])
    return np.array(rows).reshape(-1, n)


def stationarity_residual(problem: MPCProblem, inputs, active_tol: float = 1e-5) -> float:
    """``min_{λ >= 0} ||∇J(z) + Σ λ_i ∇g_i(z)||_inf`` over the active constraints, relative to
    ``max(1, ||∇J||_inf)``: zero at a KKT point (the projected gradient).

    Constraints within ``active_tol`` of their bound count as active: solvers stop up to ~1e-6
    inside a bound (SCP's step tolerance), where the multiplier is still needed.
    """
    grad = problem.gradient(np.asarray(inputs, dtype=float)).reshape(-1)
    G = constraint_gradients(problem, inputs, active_tol)
    if len(G) == 0:
        res = grad
    else:
        lam, _ = nnls(G.T, -grad, maxiter=50 * G.shape[0])
        res = grad + G.T @ lam
    return float(np.max(np.abs(res)) / max(1.0, np.max(np.abs(grad))))
