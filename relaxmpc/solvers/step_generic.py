"""The SCP step model for any problem built from terms, on any QP route (the reference and the
extension path).

At the current point z, with the least-squares terms' residuals ``r_i`` and Jacobians ``J_i``
(chained through the prediction model), the smooth terms' gradients and Hessians, and the
constraints other than the input limits linearized (``c(z) + C δ``), the step QP is

    minimize    gᵀδ + ½ δᵀHδ + μ Σ s
    subject to  z + δ within the input limits (box rows, or cones for the "norm" set),
                |δ| <= Δ (trust region),   c(z) + C δ <= s,   s >= 0,

with ``g = ∇J(z)`` and H one of the models of :class:`~relaxmpc.solvers.scp.SCPSettings`:
Gauss-Newton ``2 Σ w_i J_iᵀJ_i`` (plus the PSD part of smooth Hessians); Newton, which adds each
term's residual curvature where the term gives it (exact for the single integrator), stiffened
along the tight input limits or else convexified when indefinite; or convexified. The merit of the
ratio test is J plus the exact penalty ``μ Σ max(c, 0)``, so a linearization that cannot be met
inside the trust region does not stall the method.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp

from ..kernels.distance import DAMPING
from ..modelling.constraints import InputLimits
from ..modelling.terms import LeastSquaresCost, SmoothCost
from ..qp import QP, get_route
from .trust_region import Step

ACTIVE_TOL = 1e-6  # as the compiled step: a limit this close counts as tight (and is stiffened)
ROUNDING_TOL = 1e-12
SLACK_CURVATURE = 1e-8  # makes the slack block strictly convex (DAQP needs a definite Hessian)


def _dense(M) -> np.ndarray:
    return M.toarray() if sp.issparse(M) else np.asarray(M, dtype=float)


def smooth_hessian(problem, trajectory, term) -> np.ndarray | None:
    """A smooth term's Hessian in z (Hessian blocks chained through the prediction; the model's
    own curvature is left out), or None."""
    blocks = term.hessian(trajectory)
    if not blocks:
        return None
    maps = {"positions": lambda: trajectory.position_jacobian(), "states": lambda: trajectory.state_jacobian(),
            "inputs": lambda: sp.eye(problem.n_vars, format="csr")}
    H = np.zeros((problem.n_vars, problem.n_vars))
    for (a, b), block in blocks.items():
        Ja, Jb = maps[a](), maps[b]()
        H += _dense(Ja.T @ sp.csr_matrix(block) @ Jb)
    return 0.5 * (H + H.T)


def psd_part(H: np.ndarray) -> np.ndarray:
    """The positive semidefinite part of a symmetric matrix (negative eigenvalues set to zero)."""
    w, V = np.linalg.eigh(0.5 * (H + H.T))
    return (V * np.maximum(w, 0.0)) @ V.T


def positive_definite(H: np.ndarray) -> bool:
    """Whether a Cholesky factorization of ``H`` succeeds."""
    try:
        la.cholesky(H, lower=True, check_finite=False)
        return True
    except la.LinAlgError:
        return False


class Point:
    """Values (and, on demand, derivatives) of a problem at one input sequence."""

    def __init__(self, problem, z: np.ndarray, soft: list, penalty: float):
        self.problem, self.z = problem, z
        self.trajectory = problem.predict(z)
        t = self.trajectory
        self.blocks = [(term, term.residuals(t)) for term in problem.costs if isinstance(term, LeastSquaresCost)]
        self.smooth = [term for term in problem.costs if isinstance(term, SmoothCost)]
        self.J = float(sum(term.weight * (r @ r) for term, r in self.blocks)
                       + sum(term.value(t) for term in self.smooth))
        self.soft = soft
        self.soft_values = [con.values(t) for con in soft]
        excess = sum(float(np.sum(np.maximum(v, 0.0))) for v in self.soft_values)
        self.penalty_value = penalty * excess
        self.merit = self.J + self.penalty_value
        self.inc = t.increments.reshape(-1)

    def jacobians(self) -> list:
        """The terms' and constraints' Jacobians at this point, with respect to the inputs z."""
        p, t = self.problem, self.trajectory
        return [_dense(p.chain(t, term.jacobian(t))) for term, _ in self.blocks]


class GenericStep:
    """The step-model protocol of :mod:`relaxmpc.solvers.trust_region` for any problem."""

    def __init__(self, problem, backend: str, model: str, penalty: float, workspace: dict | None):
        self.problem = problem
        self.backend = backend
        self.route = get_route(backend, ("scp-generic", problem.shape_key()), workspace)
        self.model = model
        self.limits = problem.input_limits
        self.soft = [c for c in problem.constraints if not isinstance(c, InputLimits)]
        self.relative_penalty = penalty
        self.penalty = penalty
        self.current = self.trial = self.step0 = None
        n = problem.n_vars
        if self.limits is not None and self.limits.set == "box":
            self.lo, self.hi, self.rho = self.limits.tiled(problem)
        else:
            self.lo, self.hi = np.full(n, -np.inf), np.full(n, np.inf)
            self.rho = None if self.limits is None else np.full(n, self.limits.rate[0])
        self.newton_steps = self.damped = self.convexified = 0

    # ------------------------------------------------------------------ protocol
    def _limits_violation(self, z: np.ndarray) -> float:
        if self.limits is None:
            return 0.0
        p = self.problem
        return self.limits.violation(p, z, p.increment_matrix @ z - p.increment_offset)

    def start(self, z0):
        """Start the loop at ``z0``; returns whether the start is feasible."""
        z = np.array(z0, dtype=float).reshape(-1)
        probe = Point(self.problem, z, self.soft, 0.0)
        self.penalty = self.relative_penalty * max(1.0, abs(probe.J))
        self.current = Point(self.problem, z, self.soft, self.penalty)
        return self.current.merit, self._limits_violation(z) <= 1e-9

    def restart(self):
        """Restart from a strictly feasible point (used when the start cannot be made feasible)."""
        z = self.problem.interior_point()
        self.current = Point(self.problem, z, self.soft, self.penalty)
        return self.current.merit, z

    def evaluate(self) -> float:
        """The merit (J, plus the infeasibility while restoring) at the trial point."""
        return self.trial.merit

    def extend(self, tau: float):
        """The trial moved to ``z + tau (trial0 - z)`` when that satisfies the input limits and
        lowers the merit below the trial's; returns the new merit, else None."""
        if self.step0 is None:
            self.step0 = self.trial.z - self.current.z
        z = self.current.z + tau * self.step0
        if self._limits_violation(z) > ROUNDING_TOL:
            return None
        point = Point(self.problem, z, self.soft, self.penalty)
        if not point.merit < self.trial.merit:
            return None
        self.trial = point
        return point.merit

    def accept(self) -> None:
        """Make the trial point the current one."""
        self.current = self.trial

    def stats(self) -> dict:
        """Counts of the model kinds used (Newton, damped, convexified) and QP calls."""
        return {"newton_steps": self.newton_steps, "damped_steps": self.damped,
                "convexified_steps": self.convexified, "penalty": self.penalty}

    # ------------------------------------------------------------------ the model
    def model_of(self, point: Point) -> tuple[np.ndarray, np.ndarray, tuple | None]:
        """``(H, g, factor)`` of the chosen model at ``point`` (factor: the Gauss-Newton least
        squares ``(F, f)`` when H is exactly ``2 FᵀF``)."""
        p, t = self.problem, point.trajectory
        n = p.n_vars
        jacobians = point.jacobians()
        g = np.zeros(n)
        H = np.zeros((n, n))
        for (term, r), J in zip(point.blocks, jacobians):
            g += 2.0 * term.weight * (J.T @ r)
            H += 2.0 * term.weight * (J.T @ J)
        exact_gn = not point.smooth
        for term in point.smooth:
            g += p._smooth_gradient(t, term)
            Hs = smooth_hessian(p, t, term)
            if Hs is not None:
                H += psd_part(Hs)
        factor = None
        if exact_gn and self.model == "gauss-newton":
            F = np.vstack([np.sqrt(term.weight) * J for (term, _), J in zip(point.blocks, jacobians)])
            f = np.concatenate([np.sqrt(term.weight) * r for term, r in point.blocks])
            factor = (F, f)
        if self.model == "gauss-newton":
            return self._definite(H), g, factor
        psd = self._curvature(point, convex_only=True)
        if self.model == "newton":
            exact = self._curvature(point, convex_only=False)
            if exact is not None:
                # then stiffened along the tight input limits; the negative curvature scaled down
                # until the model is convex
                for alpha in DAMPING:
                    Hn = H + (exact if alpha == 1.0 else psd + alpha * (exact - psd))
                    for H_try in (Hn, None):
                        if H_try is None:
                            H_try = Hn + self._stiffening(point.z, point.inc, Hn)
                        if positive_definite(H_try):
                            if alpha == 1.0:
                                self.newton_steps += 1
                            else:
                                self.damped += 1
                            return H_try, g, None
        self.convexified += 1
        return self._definite(H if psd is None else H + psd), g, None

    def _curvature(self, point: Point, convex_only: bool):
        t = point.trajectory
        total = None
        for term, r in point.blocks:
            C = term.curvature(t, r, convex_only)
            if C is None or (not sp.issparse(C) and np.isscalar(C) and C == 0):
                continue
            part = 2.0 * term.weight * sp.csr_matrix(C)
            total = part if total is None else total + part
        if total is None:
            return None
        P = t.position_jacobian()
        return _dense(P.T @ total @ P)

    def _stiffening(self, z, inc, H) -> np.ndarray:
        """``w a aᵀ`` for every input-limit row tight at z (a step that keeps them active has
        ``aᵀδ = 0``, so the QP's solution is unchanged)."""
        n = len(z)
        out = np.zeros((n, n))
        if self.limits is None or self.limits.set != "box":
            return out
        w = max(1.0, float(np.max(np.abs(np.diag(H)))))
        tight = (z >= self.hi - ACTIVE_TOL) | (z <= self.lo + ACTIVE_TOL)
        out[np.diag_indices(n)] += w * tight
        D = _dense(self.problem.increment_matrix)
        rows = np.abs(inc) >= self.rho - ACTIVE_TOL
        if np.any(rows):
            out += w * D[rows].T @ D[rows]
        return out

    @staticmethod
    def _definite(H: np.ndarray) -> np.ndarray:
        if positive_definite(H):
            return H
        return H + 1e-9 * max(1.0, float(np.max(np.abs(np.diag(H))))) * np.eye(len(H))

    # ------------------------------------------------------------------ one step
    def step(self, radius: float, feasible: bool) -> Step:
        """The step QP's solution within ``radius`` (infinity norm) at the current point: the trial
        point, the model's predicted decrease and the QP's status.
        """
        p, point = self.problem, self.current
        z, inc = point.z, point.inc
        n = p.n_vars
        H, g, factor = self.model_of(point)
        lo = np.maximum(self.lo - z, -radius)
        hi = np.minimum(self.hi - z, radius)
        rows_A, rows_l, rows_u = [], [], []
        lim = self.limits
        if lim is not None and lim.set == "box":
            rows_A.append(p.increment_matrix)
            rows_l.append(-self.rho - inc)
            rows_u.append(self.rho - inc)
        soft_J = [_dense(p.chain(point.trajectory, con.jacobian(point.trajectory))) for con in self.soft]
        soft_c = point.soft_values
        m_soft = sum(len(c) for c in soft_c)
        cones = None
        if lim is not None and lim.set == "norm":
            D = p.increment_matrix
            M = sp.vstack([sp.eye(n, format="csr"), D], format="csr")
            e = np.concatenate([z, inc])
            rho = np.concatenate([np.full(n // 2, lim.upper[0]), np.full(n // 2, lim.rate[0])])
            cones = (sp.hstack([M, sp.csr_matrix((M.shape[0], m_soft))], format="csr") if m_soft else M, e, rho)
        if m_soft:
            C = np.vstack(soft_J)
            c0 = np.concatenate(soft_c)
            width = n + m_soft
            A_blocks = [sp.hstack([R, sp.csr_matrix((R.shape[0], m_soft))], format="csr") for R in rows_A]
            A_blocks.append(sp.csr_matrix(np.hstack([C, -np.eye(m_soft)])))
            rows_l.append(np.full(m_soft, -np.inf))
            rows_u.append(-c0)
            P = np.zeros((width, width))
            P[:n, :n] = H
            P[n:, n:] = SLACK_CURVATURE * max(1.0, self.penalty) * np.eye(m_soft)
            q = np.concatenate([g, np.full(m_soft, self.penalty)])
            lb = np.concatenate([lo, np.zeros(m_soft)])
            ub = np.concatenate([hi, np.full(m_soft, np.inf)])
            A = sp.vstack(A_blocks, format="csr")
            factor = None
        else:
            P, q, lb, ub = H, g, lo, hi
            A = sp.vstack(rows_A, format="csr") if rows_A else None
        qp = QP(P, q, lb, ub, A, np.concatenate(rows_l) if rows_l else None,
                np.concatenate(rows_u) if rows_u else None, cones, factor)
        out = self.route.solve(qp)
        if not out.success:
            return Step(None, qp_iterations=out.iterations, qp_time=out.solve_time, failure=out)
        delta = out.z[:n]
        z_new = np.clip(z + delta, self.lo, self.hi)
        if self._limits_violation(z_new) > ROUNDING_TOL:
            z_new = p.repair(z_new)
        delta = z_new - z
        model_value = float(g @ delta + 0.5 * delta @ H @ delta)
        if m_soft:
            slack = np.maximum(0.0, np.concatenate(soft_c) + np.vstack(soft_J) @ delta)
            model_value += self.penalty * float(np.sum(slack))
        predicted = point.penalty_value - model_value
        self.trial, self.step0 = Point(p, z_new, self.soft, self.penalty), None
        return Step(z_new, float(np.max(np.abs(delta))), predicted, self.trial.merit, out.iterations,
                    out.solve_time)
