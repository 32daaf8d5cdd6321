"""The distance and centroid MPC problems of SPEC §3: data, objective, gradient, constraints.

Both problems share one linear prediction of "features" ``X(k) = S p(k)`` (S = H^T for the
distance problem, S = Cc for the centroid one), affine in the stacked follower inputs ``z``:

    X(k) = X0(k) + (G z)(k),   k = 1..Np,

with ``z = vec(U_F)`` ordered (control step, follower, x/y). They differ in the residual:
``yd - ||X_e(k)||^2`` per edge (distance) or ``yd - X(k)`` (centroid). The objective is

    J(z) = q ||r(z)||^2 + r ||D z - d0||^2                              (SPEC §3)

where ``D z - d0`` stacks the input increments Δu_F(0..Nc-1).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np
import scipy.sparse as sp

from .errors import InvalidInputError
from .formation import Formation, Graph

INPUT_SETS = ("box", "norm")


def _array(name: str, value, shape: tuple[int | None, ...]) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(name, f"must be numeric ({exc})") from None
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
        want = " x ".join("?" if s is None else str(s) for s in shape)
        raise InvalidInputError(name, f"must have shape {want}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(name, "contains NaN or infinite values")
    return arr


def _positive(name: str, value, integer: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InvalidInputError(name, f"must be a number, got {value!r}") from None
    if not np.isfinite(v) or v <= 0:
        raise InvalidInputError(name, f"must be positive and finite, got {value!r}")
    if integer and v != int(v):
        raise InvalidInputError(name, f"must be an integer, got {value!r}")
    return int(v) if integer else v


DENSE_PREDICTION_MAX = 40_000  # entries of G below which dense products beat sparse ones


@dataclass(frozen=True)
class _Structure:
    """Shape-only matrices, computed once per (kind, N, edges, Np, Nc) and shared."""

    features: np.ndarray  # S (rows x N): H^T or Cc
    hold: np.ndarray  # M (Np x Nc)
    prediction: sp.csr_matrix  # G / Te
    prediction_dense: np.ndarray | None
    increments: sp.csr_matrix  # D
    increments_dense: np.ndarray | None
    jacobian_pattern: tuple  # (indptr, cols, coef / Te, feature index) of the distance Jacobian
    jacobian_dense_map: np.ndarray | None  # G / Te as (residuals, 2, n) for dense Jacobians


@lru_cache(maxsize=256)
def _structure(key: tuple) -> _Structure:
    kind, N, edges, Np, Nc = key
    if kind == "distance":
        S = Graph(N, edges).incidence().T
    else:
        S = np.eye(N) - np.ones((N, N)) / N
    k = np.arange(1, Np + 1)[:, None]
    M = (k > np.arange(Nc)[None, :]).astype(float)
    M[:, -1] = np.maximum(0, k[:, 0] - (Nc - 1))
    G = sp.csr_matrix(sp.kron(sp.csr_matrix(M), sp.kron(sp.csr_matrix(S[:, 1:]), sp.eye(2))))
    G_dense = G.toarray() if G.shape[0] * G.shape[1] <= DENSE_PREDICTION_MAX else None
    D = sp.csr_matrix(sp.kron(sp.eye(Nc) - sp.eye(Nc, k=-1), sp.eye(2 * (N - 1))))
    # Row (k, e, d) of G touches only columns of coordinate d, so row (k, e) of the distance
    # Jacobian, -2 sum_d x_{e,d}(k) G_(k,e,d), holds G's entries with no overlap: its pattern
    # is G's, fixed per shape; only the values change with z.
    Gc = G.tocoo()
    rows = Gc.row // 2
    order = np.lexsort((Gc.col, rows))
    n_res = G.shape[0] // 2
    indptr = np.searchsorted(rows[order], np.arange(n_res + 1))
    pattern = (indptr, Gc.col[order], -2.0 * Gc.data[order], Gc.row[order])
    D_dense = D.toarray() if G_dense is not None else None
    G3 = None if G_dense is None else G_dense.reshape(n_res, 2, G.shape[1])
    for a in (M, S, G_dense, D_dense, G3):
        if a is not None:
            a.flags.writeable = False
    return _Structure(S, M, G, G_dense, D, D_dense, pattern, G3)


class RigidityWarning(UserWarning):
    """The formation graph is not infinitesimally rigid: the formation is not locally unique."""


@lru_cache(maxsize=1024)
def _formation_report(n_robots: int, edges: tuple, distances: tuple) -> tuple[str | None, str | None]:
    formation = Formation(Graph(n_robots, edges), np.array(distances))
    realizable = formation.check_realizable()
    if not realizable.ok:
        return realizable.message, None
    rigid = formation.check_rigid(realizable.details["positions"])
    return None, None if rigid.ok else rigid.message


def check_formation(n_robots: int, edges: tuple, distances: tuple, require_rigid: bool = False) -> None:
    """Realizability is required; rigidity gives a :class:`RigidityWarning`, or an error when
    ``require_rigid`` (results are cached per formation, so the closed loop checks once)."""
    import warnings

    unrealizable, not_rigid = _formation_report(n_robots, edges, distances)
    if unrealizable:
        raise InvalidInputError("desired_distances", unrealizable)
    if not_rigid:
        if require_rigid:
            raise InvalidInputError("edges", not_rigid)
        warnings.warn(not_rigid, RigidityWarning, stacklevel=3)


@dataclass(frozen=True, eq=False)
class MPCProblem:
    """Common data of both MPC problems (SPEC §3), all in the leader frame R.

    Parameters
    ----------
    positions : (N, 2) current positions, row 0 the leader.
    previous_inputs : (N, 2) inputs applied at t-1 (the leader's row is not used).
    leader_inputs : (Np, 2) predicted leader inputs over the horizon.
    prediction_horizon, control_horizon : Np and Nc (Nc <= Np).
    sample_time : Te in seconds.
    q, r : tracking and input-rate weights (Q = q I, R = r I).
    v_lim, a_lim : input magnitude (m/s) and rate (m/s^2) limits; per step ``a_lim * Te``.
    input_set : "box" (componentwise, the paper's) or "norm" (per-robot Euclidean norms).
    initial_guess : optional (Nc, N-1, 2) start for iterative solvers.
    """

    positions: np.ndarray
    previous_inputs: np.ndarray
    leader_inputs: np.ndarray
    prediction_horizon: int = 20
    control_horizon: int = 4
    sample_time: float = 0.05
    q: float = 1.0
    r: float = 0.05
    v_lim: float = 5.0
    a_lim: float = 15.0
    input_set: str = "box"
    initial_guess: np.ndarray | None = None

    kind = "abstract"

    def __post_init__(self) -> None:
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass)
        Np = _positive("horizon.prediction", self.prediction_horizon, integer=True)
        Nc = _positive("horizon.control", self.control_horizon, integer=True)
        if Nc > Np:
            raise InvalidInputError("horizon.control", f"Nc = {Nc} exceeds Np = {Np}")
        set_("prediction_horizon", Np)
        set_("control_horizon", Nc)
        for name, key in (("sample_time", "sample_time"), ("weights.q", "q"), ("weights.r", "r"),
                          ("limits.v_lim", "v_lim"), ("limits.a_lim", "a_lim")):
            set_(key, _positive(name, getattr(self, key)))
        p = _array("positions", self.positions, (None, 2))
        if len(p) < 2:
            raise InvalidInputError("positions", "needs a leader and at least one follower")
        set_("positions", p)
        N = len(p)
        set_("previous_inputs", _array("previous_inputs", self.previous_inputs, (N, 2)))
        set_("leader_inputs", _array("leader_inputs", self.leader_inputs, (Np, 2)))
        if self.input_set not in INPUT_SETS:
            raise InvalidInputError("input_set", f"must be one of {INPUT_SETS}, got {self.input_set!r}")
        if self.initial_guess is not None:
            set_("initial_guess", _array("initial_guess", self.initial_guess, (Nc, N - 1, 2)))
        self._check_previous_inputs()

    def _check_previous_inputs(self) -> None:
        # Δu_F(0) = u_F(0) - u_F(t-1) must fit the rate limit with u_F(0) in the input set;
        # that is possible iff u_F(t-1) lies within the input set grown by a_lim*Te.
        prev = self.previous_inputs[1:]
        slack = self.v_lim + self.a_lim * self.sample_time
        size = np.abs(prev) if self.input_set == "box" else np.linalg.norm(prev, axis=1)
        bad = np.argwhere(size > slack * (1 + 1e-12))
        if bad.size:
            i = int(bad[0][0]) + 1
            raise InvalidInputError(
                f"previous_inputs[{i}]",
                f"{self.previous_inputs[i].tolist()} lies more than a_lim*Te outside the "
                f"{self.input_set} input set of radius v_lim = {self.v_lim}: the first rate "
                "constraint is infeasible",
            )

    # ------------------------------------------------------------------ sizes
    @property
    def n_robots(self) -> int:
        return len(self.positions)

    @property
    def n_followers(self) -> int:
        return self.n_robots - 1

    @property
    def n_vars(self) -> int:
        return self.control_horizon * self.n_followers * 2

    @property
    def rate_limit(self) -> float:
        """Per-step bound on the input change, ``a_lim * Te``."""
        return self.a_lim * self.sample_time

    @property
    def input_shape(self) -> tuple[int, int, int]:
        return (self.control_horizon, self.n_followers, 2)

    # ------------------------------------------------------------------ prediction model
    @cached_property
    def _structure_data(self) -> _Structure:
        return _structure(self._structure_key())

    def _structure_key(self) -> tuple:
        return (self.kind, self.n_robots, self._structure(), self.prediction_horizon, self.control_horizon)

    @property
    def _hold(self) -> np.ndarray:
        return self._structure_data.hold

    @cached_property
    def prediction_matrix(self) -> sp.csr_matrix:
        """G: z -> stacked features X(1..Np), shape (Np * rows * 2, n_vars)."""
        return self.sample_time * self._structure_data.prediction

    @cached_property
    def _prediction_dense(self) -> np.ndarray | None:
        dense = self._structure_data.prediction_dense
        return None if dense is None else self.sample_time * dense

    @cached_property
    def free_features(self) -> np.ndarray:
        """X0(k), k = 1..Np (Np, rows, 2): the features with all follower inputs zero."""
        S = self._structure_data.features
        leader_travel = self.sample_time * np.cumsum(self.leader_inputs, axis=0)  # after k steps
        P = np.repeat(self.positions[None], self.prediction_horizon, axis=0)
        P[:, 0, :] += leader_travel
        return np.einsum("rn,knd->krd", S, P)

    @property
    def increment_matrix(self) -> sp.csr_matrix:
        """D (n x n) with ``D z - d0`` = Δu_F(0..Nc-1)."""
        return self._structure_data.increments

    @property
    def _D(self):
        """D, dense when the problem is small (faster products), else sparse."""
        dense = self._structure_data.increments_dense
        return self._structure_data.increments if dense is None else dense

    @cached_property
    def increment_offset(self) -> np.ndarray:
        """d0: the previous follower inputs in the first block, zero elsewhere."""
        d0 = np.zeros(self.n_vars)
        d0[: 2 * self.n_followers] = self.previous_inputs[1:].ravel()
        return d0

    def features(self, z: np.ndarray) -> np.ndarray:
        """X(1..Np) for stacked inputs z, shape (Np, rows, 2)."""
        G = self._prediction_dense
        Gz = (G if G is not None else self.prediction_matrix) @ z
        return self.free_features + Gz.reshape(self.free_features.shape)

    # ------------------------------------------------------------------ objective
    def residuals(self, z: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def residual_jacobian(self, z: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _flat(self, inputs) -> np.ndarray:
        z = np.asarray(inputs, dtype=float)
        if z.size != self.n_vars:
            raise InvalidInputError(
                "inputs", f"must have {self.input_shape} = {self.n_vars} entries, got {z.shape}"
            )
        return z.reshape(-1)

    def increments(self, inputs) -> np.ndarray:
        """Δu_F(0..Nc-1), shape (Nc, N-1, 2)."""
        z = self._flat(inputs)
        return (self._D @ z - self.increment_offset).reshape(self.input_shape)

    def objective(self, inputs) -> float:
        """J of SPEC §3 for inputs of shape (Nc, N-1, 2) (or flat)."""
        z = self._flat(inputs)
        res = self.residuals(z)
        inc = self._D @ z - self.increment_offset
        return float(self.q * res @ res + self.r * inc @ inc)

    def residuals_from_features(self, X: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def jacobian_from_features(self, X: np.ndarray):
        """d r / d z at the point whose features are X: dense for small problems, else CSR with
        the shape's fixed pattern."""
        raise NotImplementedError

    def gradient(self, inputs) -> np.ndarray:
        """dJ/dU, same shape as ``inputs``."""
        shape = np.shape(inputs)
        z = self._flat(inputs)
        res = self.residuals(z)
        inc = self._D @ z - self.increment_offset
        g = 2 * self.q * (self.residual_jacobian(z).T @ res) + 2 * self.r * (self._D.T @ inc)
        return np.asarray(g).reshape(shape)

    def constraint_violation(self, inputs) -> float:
        """Largest violation of the input and rate constraints (0 when feasible)."""
        z = self._flat(inputs)
        dz = self._D @ z - self.increment_offset
        if self.input_set == "box":
            size_u, size_du = np.abs(z), np.abs(dz)
        else:
            size_u, size_du = np.hypot(z[0::2], z[1::2]), np.hypot(dz[0::2], dz[1::2])
        return float(max(0.0, size_u.max() - self.v_lim, size_du.max() - self.rate_limit))

    def interior_point(self) -> np.ndarray:
        """A strictly feasible input sequence: the previous inputs scaled by α and held.

        ``|α u|`` < v_lim and ``(1-α)|u|`` < a_lim Te hold for α between ``1 - a_lim Te/|u|`` and
        ``v_lim/|u|`` (per component for "box", per robot for "norm"), an interval that is not empty
        exactly when the problem is feasible (checked at construction).
        """
        prev = self.previous_inputs[1:]
        size = np.abs(prev) if self.input_set == "box" else np.linalg.norm(prev, axis=1)
        size = np.maximum(size, 1e-300)
        low = float(np.max(np.maximum(0.0, 1.0 - self.rate_limit / size)))
        high = float(np.min(np.minimum(1.0, self.v_lim / size)))
        alpha = 0.5 * (low + high)
        return np.repeat((alpha * prev)[None], self.control_horizon, axis=0).reshape(-1)

    def repair(self, z: np.ndarray) -> np.ndarray:
        """Pull a nearly feasible point into the feasible set.

        Returns ``z_c + θ (z - z_c)`` with z_c = :meth:`interior_point` and the largest θ in [0, 1]
        that satisfies every constraint (closed form per box row or cone). Solvers stop a little
        outside active constraints (conic interior points by ~1e-7 on badly scaled problems); this
        moves them inside without a projection QP and leaves feasible points unchanged.
        """
        z = np.asarray(z, dtype=float).reshape(-1)
        if self.constraint_violation(z) == 0.0:
            return z
        zc = self.interior_point()
        d = z - zc
        D, d0 = self._D, self.increment_offset
        pairs = ((zc, d, self.v_lim), (D @ zc - d0, D @ d, self.rate_limit))
        theta = 1.0
        for p, q, limit in pairs:
            if self.input_set == "box":
                for sign in (1.0, -1.0):
                    grow = sign * q > 0
                    if np.any(grow):
                        theta = min(theta, float(np.min((limit - sign * p[grow]) / (sign * q[grow]))))
            else:
                P, Q = p.reshape(-1, 2), q.reshape(-1, 2)
                a = np.sum(Q * Q, axis=1)
                b = np.sum(P * Q, axis=1)
                c = np.sum(P * P, axis=1) - limit**2  # < 0: z_c strictly inside
                moving = a > 0
                roots = (-b[moving] + np.sqrt(b[moving] ** 2 - a[moving] * c[moving])) / a[moving]
                if roots.size:
                    theta = min(theta, float(np.min(roots)))
        theta = max(0.0, theta * (1.0 - 1e-14))
        return zc + theta * d

    def default_guess(self) -> np.ndarray:
        """The instance's initial guess, else the previous follower inputs held (Nc, N-1, 2)."""
        if self.initial_guess is not None:
            return self.initial_guess.copy()
        return np.repeat(self.previous_inputs[1:][None], self.control_horizon, axis=0)

    def shape_key(self) -> tuple:
        """Everything that fixes the structure of the optimization problem (not its data)."""
        return (self.kind, self.n_robots, self._structure(), self.prediction_horizon,
                self.control_horizon, self.input_set)

    def _structure(self) -> tuple:
        return ()

    def replace(self, **changes) -> MPCProblem:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True, eq=False)
class DistanceMPC(MPCProblem):
    """Distance-based MPC (SPEC §3): squared edge lengths track ``yd = d*^2``; nonconvex."""

    edges: tuple = ()
    desired_distances: np.ndarray = None  # type: ignore[assignment]
    require_rigid: bool = False

    kind = "distance"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.desired_distances is None:
            raise InvalidInputError("desired_distances", "is required for a distance problem")
        edges = tuple(tuple(e) for e in self.edges) if len(self.edges) else ()
        formation = Formation(Graph(self.n_robots, edges), self.desired_distances)
        object.__setattr__(self, "edges", formation.graph.edges)
        object.__setattr__(self, "desired_distances", formation.distances)
        check_formation(formation.graph.n_robots, formation.graph.edges, tuple(formation.distances),
                        self.require_rigid)

    @classmethod
    def from_formation(cls, formation: Formation, **data) -> DistanceMPC:
        return cls(edges=formation.graph.edges, desired_distances=formation.distances, **data)

    @cached_property
    def graph(self) -> Graph:
        return Graph(self.n_robots, self.edges)

    def _structure(self) -> tuple:
        return self.edges

    @property
    def n_residuals(self) -> int:
        return self.prediction_horizon * len(self.edges)

    @cached_property
    def _squared_targets(self) -> np.ndarray:
        return self.desired_distances**2

    def residuals(self, z: np.ndarray) -> np.ndarray:
        return self.residuals_from_features(self.features(z))

    def residuals_from_features(self, X: np.ndarray) -> np.ndarray:
        return (self._squared_targets[None, :] - np.einsum("ked,ked->ke", X, X)).reshape(-1)

    def jacobian_from_features(self, X: np.ndarray):
        G3 = self._structure_data.jacobian_dense_map
        if G3 is not None:
            return (-2.0 * self.sample_time) * np.einsum("ad,adn->an", X.reshape(-1, 2), G3)
        return self._jacobian_csr(X)

    def _jacobian_csr(self, X: np.ndarray) -> sp.csr_matrix:
        indptr, cols, coef, feature_index = self._structure_data.jacobian_pattern
        values = (self.sample_time * coef) * X.reshape(-1)[feature_index]
        return sp.csr_matrix((values, cols, indptr), shape=(self.n_residuals, self.n_vars))

    def residual_jacobian_sparse(self, z: np.ndarray) -> sp.csr_matrix:
        """d r / d z as CSR with a pattern fixed by the problem shape (explicit zeros kept)."""
        return self._jacobian_csr(self.features(z))

    def residual_jacobian(self, z: np.ndarray) -> np.ndarray:
        """d r / d z (Np*m x n): row (k, e) is ``-2 x_e(k)^T G_(k,e)``."""
        return self.residual_jacobian_sparse(z).toarray()


@dataclass(frozen=True, eq=False)
class CentroidMPC(MPCProblem):
    """Centroid-position MPC (SPEC §3): positions relative to the centroid track
    ``yd = Cc P*``; a convex QP."""

    desired_positions: np.ndarray = None  # type: ignore[assignment]

    kind = "centroid"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.desired_positions is None:
            raise InvalidInputError("desired_positions", "is required for a centroid problem")
        object.__setattr__(
            self, "desired_positions",
            _array("desired_positions", self.desired_positions, (self.n_robots, 2)),
        )

    @classmethod
    def from_formation(cls, formation: Formation, **data) -> CentroidMPC:
        if formation.positions is None:
            raise InvalidInputError("desired_positions", "the formation has no realizing positions")
        return cls(desired_positions=formation.positions, **data)

    @cached_property
    def targets(self) -> np.ndarray:
        """yd = Cc P* (N x 2)."""
        return self._structure_data.features @ self.desired_positions

    @property
    def n_residuals(self) -> int:
        return self.prediction_horizon * self.n_robots * 2

    def residuals(self, z: np.ndarray) -> np.ndarray:
        return self.residuals_from_features(self.features(z))

    def residuals_from_features(self, X: np.ndarray) -> np.ndarray:
        return (self.targets[None] - X).reshape(-1)

    def jacobian_from_features(self, X: np.ndarray):
        dense = self._prediction_dense
        return -dense if dense is not None else -self.prediction_matrix

    def residual_jacobian_sparse(self, z: np.ndarray | None = None) -> sp.csr_matrix:
        """The constant Jacobian ``-G`` (the residual is affine)."""
        return -self.prediction_matrix

    def residual_jacobian(self, z: np.ndarray | None = None) -> np.ndarray:
        return -self.prediction_matrix.toarray()
