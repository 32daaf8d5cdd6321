"""The cost terms a robot's local problem adds to the built-in ones: distances to neighbours whose
predicted trajectories are known data, an input-rate term weighted per follower, and the ADMM
proximal term. Each is an ordinary least-squares :class:`~relaxmpc.modelling.terms.CostTerm`
(residuals, sparse Jacobian, curvature, CasADi residuals), so every SCP method and IPOPT take it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..errors import InvalidInputError
from ..modelling.terms import LeastSquaresCost, TermJacobian


def _positive(name: str, value) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise InvalidInputError(name, f"must be a number, got {value!r}") from None
    if not np.isfinite(out) or out <= 0:
        raise InvalidInputError(name, f"must be positive and finite, got {value!r}")
    return out


@dataclass(frozen=True, eq=False)
class NeighbourDistances(LeastSquaresCost):
    """``weight * Σ_k Σ_a (d_a² - ||p_f(k) - n_a(k)||²)²``: robot ``robot`` keeps its distances to
    neighbours whose positions ``n_a(k)`` over the horizon are known (their communicated plans).

    Parameters
    ----------
    trajectories : array (Np, A, 2)
        The neighbours' predicted positions at k = 1..Np, frame R (m).
    distances : array (A,)
        Desired distances d_a (m).
    robot : int
        The robot of the problem that keeps the distances (a follower, >= 1).
    weight : float
        q in SPEC §3.
    """

    trajectories: np.ndarray = None  # type: ignore[assignment]
    distances: np.ndarray = None  # type: ignore[assignment]
    robot: int = 1
    weight: float = 1.0

    kind = "neighbour-distances"
    fixed_sparsity = True
    affine = False
    needs = frozenset({"positions"})

    def __post_init__(self) -> None:
        T = np.asarray(self.trajectories, dtype=float)
        d = np.asarray(self.distances, dtype=float).reshape(-1)
        if T.ndim != 3 or T.shape[2] != 2 or T.shape[1] != d.size or not d.size:
            raise InvalidInputError("neighbours.trajectories", f"needs shape (Np, {d.size}, 2), got {T.shape}")
        if not np.all(np.isfinite(T)):
            raise InvalidInputError("neighbours.trajectories", "must be finite")
        if not np.all(np.isfinite(d)) or np.any(d <= 0):
            raise InvalidInputError("neighbours.distances", "must be positive and finite")
        object.__setattr__(self, "trajectories", T)
        object.__setattr__(self, "distances", d)
        object.__setattr__(self, "weight", _positive("neighbours.weight", self.weight))
        object.__setattr__(self, "squared_targets", d**2)

    def check(self, problem) -> None:
        if not 1 <= int(self.robot) < problem.n_robots:
            raise InvalidInputError("neighbours.robot", f"must be a follower of the {problem.n_robots} robots")
        if len(self.trajectories) != problem.prediction_horizon:
            raise InvalidInputError("neighbours.trajectories", f"needs Np = {problem.prediction_horizon} rows")

    def describe(self) -> str:
        return f"cost term {self.kind!r} ({self.distances.size} neighbours)"

    def structure_key(self) -> tuple:
        return (self.kind, self.trajectories.shape, int(self.robot))

    def parameters(self) -> np.ndarray:
        return np.concatenate([self.squared_targets, self.trajectories.reshape(-1), [self.weight]])

    def _vectors(self, trajectory) -> np.ndarray:
        return trajectory.positions[:, self.robot, None, :] - self.trajectories  # (Np, A, 2)

    def residuals(self, trajectory) -> np.ndarray:
        X = self._vectors(trajectory)
        return (self.squared_targets[None, :] - np.einsum("kad,kad->ka", X, X)).reshape(-1)

    def _columns(self, N: int, Np: int) -> np.ndarray:
        return ((np.arange(Np)[:, None] * N + self.robot) * 2 + np.arange(2)[None, :])  # (Np, 2)

    def jacobian(self, trajectory) -> TermJacobian:
        X = self._vectors(trajectory)
        Np, A = X.shape[:2]
        N = trajectory.problem.n_robots
        cols = np.repeat(self._columns(N, Np)[:, None, :], A, axis=1).reshape(-1)
        rows = np.repeat(np.arange(Np * A), 2)
        J = sp.csr_matrix((-2.0 * X.reshape(-1), (rows, cols)), shape=(Np * A, Np * N * 2))
        return TermJacobian(positions=J)

    def curvature(self, trajectory, residuals, convex_only: bool):
        # ∇²r_ka = -2 I2 on the robot's block at step k, scaled by r_ka
        Np, A = len(trajectory.positions), self.distances.size
        lam = residuals.reshape(Np, A)
        if convex_only:
            lam = np.minimum(lam, 0.0)
        N = trajectory.problem.n_robots
        cols = self._columns(N, Np).reshape(-1)
        vals = np.repeat(-2.0 * lam.sum(axis=1), 2)
        return sp.csr_matrix((vals, (cols, cols)), shape=(Np * N * 2, Np * N * 2))

    def casadi_residuals(self, sym, params):
        import casadi as ca

        A, Np = self.distances.size, sym.prediction_horizon
        cols = self._columns(sym.n_robots, Np)
        out = []
        for k in range(Np):
            p = sym.positions[cols[k].tolist()]
            for a in range(A):
                base = A + (k * A + a) * 2
                dx, dy = p[0] - params[base], p[1] - params[base + 1]
                out.append(params[a] - dx**2 - dy**2)
        return ca.vertcat(*out)

    def casadi_weight(self, params):
        """The weight q as read from the CasADi parameter vector."""
        return params[-1]


@dataclass(frozen=True, eq=False)
class FollowerInputRate(LeastSquaresCost):
    """``Σ_f w_f Σ_k ||Δu_f(k)||²``: the input-rate term with one weight per follower (zero allowed:
    a robot's copies of its neighbours' inputs carry none of their rate cost)."""

    weights: tuple = ()

    kind = "follower-input-rate"
    fixed_sparsity = True  # its structure key fixes which followers it couples (none)
    affine = True
    needs = frozenset({"inputs"})
    weight = 1.0

    def __post_init__(self) -> None:
        w = np.asarray(self.weights, dtype=float).reshape(-1)
        if not w.size or not np.all(np.isfinite(w)) or np.any(w < 0):
            raise InvalidInputError("input-rate.weights", "must be finite and non-negative, one per follower")
        object.__setattr__(self, "weights", w)

    def check(self, problem) -> None:
        if self.weights.size != problem.n_followers:
            raise InvalidInputError("input-rate.weights", f"needs {problem.n_followers} weights")

    def structure_key(self) -> tuple:
        return (self.kind, self.weights.size)

    def parameters(self) -> np.ndarray:
        return self.weights.copy()

    def _scale(self, problem) -> np.ndarray:
        return np.tile(np.repeat(np.sqrt(self.weights), problem.n_inputs), problem.control_horizon)

    def residuals(self, trajectory) -> np.ndarray:
        return self._scale(trajectory.problem) * trajectory.increments.reshape(-1)

    def jacobian(self, trajectory) -> TermJacobian:
        problem = trajectory.problem
        return TermJacobian(inputs=sp.diags(self._scale(problem)) @ problem.increment_matrix)

    def curvature(self, trajectory, residuals, convex_only: bool):
        return 0

    def casadi_residuals(self, sym, params):
        return None


@dataclass(frozen=True, eq=False)
class InputProximal(LeastSquaresCost):
    """``weight * ||z - reference||²`` on the stacked inputs (the ADMM augmented term,
    ``weight = ρ/2``, ``reference = z̄ - y/ρ``)."""

    reference: np.ndarray = None  # type: ignore[assignment]
    weight: float = 1.0

    kind = "input-proximal"
    fixed_sparsity = True
    affine = True
    needs = frozenset({"inputs"})

    def __post_init__(self) -> None:
        ref = np.asarray(self.reference, dtype=float).reshape(-1)
        if not np.all(np.isfinite(ref)):
            raise InvalidInputError("proximal.reference", "must be finite")
        object.__setattr__(self, "reference", ref)
        object.__setattr__(self, "weight", _positive("proximal.weight", self.weight))

    def check(self, problem) -> None:
        if self.reference.size != problem.n_vars:
            raise InvalidInputError("proximal.reference", f"needs {problem.n_vars} values")

    def structure_key(self) -> tuple:
        return (self.kind, self.reference.size)

    def parameters(self) -> np.ndarray:
        return np.concatenate([self.reference, [self.weight]])

    def residuals(self, trajectory) -> np.ndarray:
        return trajectory.inputs.reshape(-1) - self.reference

    def jacobian(self, trajectory) -> TermJacobian:
        return TermJacobian(inputs=sp.eye(self.reference.size, format="csr"))

    def curvature(self, trajectory, residuals, convex_only: bool):
        return 0

    def casadi_residuals(self, sym, params):
        return sym.inputs - params[: self.reference.size]

    def casadi_weight(self, params):
        """The weight as read from the CasADi parameter vector."""
        return params[-1]
