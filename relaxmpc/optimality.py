"""First-order optimality of a candidate answer: active constraints and the KKT residual."""

from __future__ import annotations

import numpy as np
from scipy.optimize import nnls

from .modelling.constraints import InputLimits


def constraint_gradients(problem, inputs, active_tol: float = 1e-5) -> np.ndarray:
    """Gradients (rows) of the constraints ``g_i(z) <= 0`` active at ``inputs`` (within
    ``active_tol``): the input limits ("box" rows or "norm" cones) and every other constraint."""
    z = np.asarray(inputs, dtype=float).reshape(-1)
    n = z.size
    D = problem.increment_matrix.toarray()
    inc = D @ z - problem.increment_offset
    rows = []
    lim = problem.input_limits
    if lim is not None and lim.set == "box":
        lo, hi, rho = lim.tiled(problem)
        eye = np.eye(n)
        for j in np.flatnonzero(z - hi >= -active_tol):
            rows.append(eye[j])
        for j in np.flatnonzero(lo - z >= -active_tol):
            rows.append(-eye[j])
        for j in np.flatnonzero(inc - rho >= -active_tol):
            rows.append(D[j])
        for j in np.flatnonzero(-rho - inc >= -active_tol):
            rows.append(-D[j])
    elif lim is not None:
        v, rho = lim.cone_limits(problem)
        for values, jac, limit in ((z, np.eye(n), v), (inc, D, rho)):
            pairs = values.reshape(-1, 2)
            norms = np.linalg.norm(pairs, axis=1)
            for kf in np.flatnonzero(norms - limit >= -active_tol):
                unit = pairs[kf] / max(norms[kf], 1e-300)
                rows.append(unit @ jac[2 * kf: 2 * kf + 2])
    others = [c for c in problem.constraints if not isinstance(c, InputLimits)]
    if others:
        t = problem.predict(z)
        for con in others:
            values = con.values(t)
            active = np.flatnonzero(values >= -active_tol)
            if active.size:
                G = problem.chain(t, con.jacobian(t)).toarray()
                rows.extend(G[active])
    return np.array(rows).reshape(-1, n)


def stationarity_residual(problem, inputs, active_tol: float = 1e-5) -> float:
    """``min_{λ >= 0} ||∇J(z) + Σ λ_i ∇g_i(z)||_inf`` over the active constraints, relative to
    ``max(1, ||∇J||_inf)``: zero at a KKT point (the projected gradient).

    Constraints within ``active_tol`` of their bound count as active: solvers stop up to ~1e-6
    inside a bound (SCP's step tolerance), where the multiplier is still needed. NaN for a problem
    with an l1 term (J has no gradient where a residual is zero).
    """
    if problem.nonsmooth_terms():
        return float("nan")  # J is nonsmooth: no gradient to project
    grad = np.asarray(problem.gradient(np.asarray(inputs, dtype=float))).reshape(-1)
    G = constraint_gradients(problem, inputs, active_tol)
    if len(G) == 0:
        res = grad
    else:
        lam, _ = nnls(G.T, -grad, maxiter=50 * G.shape[0])
        res = grad + G.T @ lam
    return float(np.max(np.abs(res)) / max(1.0, np.max(np.abs(grad))))
