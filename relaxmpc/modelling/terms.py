"""Cost terms of an MPC problem, all in frame R over the follower inputs.

A term is either

* **least-squares** (:class:`~relaxmpc.LeastSquaresCost`): ``weight * ||r(trajectory)||²`` with residuals r and
  their Jacobian. Every SCP model can use it (Gauss-Newton needs nothing more; a term may add its
  residual curvature for the Newton model), and so can IPOPT (a CasADi expression, or a callback);
* **smooth** (:class:`~relaxmpc.SmoothCost`): a value with its gradient and, optionally, its Hessian;
* **l1** (:class:`~relaxmpc.L1Cost`): ``weight * Σ_i |r_i(trajectory)|``, nonsmooth but convex in r. The SCP
  methods take it exactly, by slack variables in each step QP (``s >= ±(r + J δ)``, cost
  ``weight * Σ s``), and IPOPT by slack variables in its NLP; methods that need a smooth objective
  refuse it by name.

Derivatives are given with respect to the predicted *positions* of every robot ``(Np, N, 2)``
(flattened ``(k, i, d)``), the follower *states* ``(Np, F, nx)`` and the *inputs* z; the problem
chains them through its prediction model (:meth:`relaxmpc.MPCProblem.position_jacobian`).

Built in: :class:`~relaxmpc.DistanceTracking` (the paper's distance objective, SPEC §3),
:class:`~relaxmpc.CentroidTracking` (the centroid objective), :class:`~relaxmpc.AbsoluteTracking` (Table III's
absolute formalism: each robot at a position fixed to the leader), :class:`~relaxmpc.BearingTracking`
(orientation of chosen edges), :class:`~relaxmpc.InputRate`, :class:`~relaxmpc.InputMagnitude` and
:class:`~relaxmpc.L1Effort` (the l1 norm of the inputs or of their changes); user terms through
:class:`~relaxmpc.LeastSquaresTerm`, :class:`~relaxmpc.SmoothTerm` and :class:`~relaxmpc.L1Term`, or by subclassing
the base classes.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import scipy.sparse as sp

from ..errors import InvalidInputError
from ..registry import Registry


@dataclass
class TermJacobian:
    """Derivatives of a term's residuals (or constraint values), each part optional.

    Attributes
    ----------
    positions : array or sparse matrix, shape (m, Np*N*2)
        Derivative w.r.t. the predicted positions of every robot (the leader's columns are
        ignored: its motion is data).
    states : array or sparse matrix, shape (m, Np*F*nx)
        Derivative w.r.t. the follower states.
    inputs : array or sparse matrix, shape (m, n_vars)
        Derivative w.r.t. the inputs z.
    """

    positions: object = None
    states: object = None
    inputs: object = None


@dataclass
class TermGradient:
    """A smooth term's gradient, in the same parts as :class:`~relaxmpc.TermJacobian` (1-D arrays)."""

    positions: np.ndarray | None = None
    states: np.ndarray | None = None
    inputs: np.ndarray | None = None


def edge_pairs(field: str, edges) -> tuple:
    """``edges`` as a tuple of integer pairs ``(i, j)``, or an error naming ``field``."""
    out = []
    try:
        items = list(edges)
    except TypeError:
        raise InvalidInputError(field, f"must be a list of (i, j) pairs, got {edges!r}"[:100]) from None
    for index, edge in enumerate(items):
        if isinstance(edge, (str, bytes)) or not hasattr(edge, "__len__") or len(edge) != 2 or \
                not all(isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_)) for v in edge):
            raise InvalidInputError(f"{field}[{index}]", f"must be a pair of robot indices, got {edge!r}"[:100])
        out.append((int(edge[0]), int(edge[1])))
    return tuple(out)


def _weight(name: str, value) -> float:
    try:
        w = float(value)
    except (TypeError, ValueError):
        raise InvalidInputError(name, f"must be a number, got {value!r}") from None
    if isinstance(value, bool) or not np.isfinite(w) or w < 0:
        raise InvalidInputError(name, f"must be non-negative and finite, got {value!r}")
    return w


class CostTerm:
    """Base of every cost term.

    Attributes a term declares (class attributes): ``kind`` (its registry name), ``form``
    (``"least-squares"`` or ``"smooth"``), ``affine`` (residuals affine in positions, states and
    inputs: with an affine model the whole problem is then a QP), ``needs`` (which parts of the
    trajectory it reads) and ``fixed_sparsity`` (its :meth:`structure_key` fixes which followers
    its Jacobian couples, so the structured evaluation probes that pattern once per key, not once
    per problem).
    """

    kind = "term"
    form = "least-squares"
    affine = False
    fixed_sparsity = False
    needs: frozenset = frozenset({"positions"})
    weight: float = 1.0

    def check(self, problem) -> None:
        """Raise :class:`~relaxmpc.errors.InvalidInputError` if the term does not fit ``problem``."""

    def structure_key(self) -> tuple:
        """What fixes the shape of the term's contribution (not its data)."""
        return (self.kind, id(self))

    def parameters(self) -> np.ndarray:
        """The term's data as a vector (the CasADi reference takes it as parameters)."""
        return np.zeros(0)

    def describe(self) -> str:
        """A short human-readable name, used in messages and refusals."""
        return f"cost term {self.kind!r}"

    def value(self, trajectory) -> float:
        """The term's contribution to J at a trajectory."""
        raise NotImplementedError


class LeastSquaresCost(CostTerm):
    """``weight * ||r(trajectory)||²``; subclasses implement ``residuals`` and
    ``jacobian``, and may implement ``curvature`` (Newton model) and
    ``casadi_residuals`` (IPOPT without a callback)."""

    form = "least-squares"

    def residuals(self, trajectory) -> np.ndarray:
        """The residuals r (1-D) at a trajectory; the term adds ``weight * ||r||^2`` to J."""
        raise NotImplementedError

    def jacobian(self, trajectory) -> TermJacobian:
        """The derivatives of ``residuals`` as a :class:`~relaxmpc.TermJacobian`."""
        raise NotImplementedError

    def curvature(self, trajectory, residuals: np.ndarray, convex_only: bool):
        """``Σ_i r_i ∇²r_i`` w.r.t. the positions (sparse, ``(Np*N*2)²``), only the positive
        semidefinite part when ``convex_only``; 0 when there is none; None when unknown: the
        SCP model then forms it by differences of the Jacobian where the term's residuals
        depend on the positions alone and couple few followers
        (``relaxmpc.evaluation.differences``), and is Gauss-Newton in the term otherwise."""
        return None

    def casadi_residuals(self, sym, params):
        """The residuals as a CasADi expression of a :class:`~relaxmpc.solvers.nlp.SymbolicTrajectory`
        and the parameter vector of ``parameters``; None when unknown (a callback is used)."""
        return None

    def value(self, trajectory) -> float:
        """``weight * ||r||^2``."""
        r = self.residuals(trajectory)
        return float(self.weight * (r @ r))


class SmoothCost(CostTerm):
    """A term given by value, gradient and (optionally) Hessian; subclasses implement
    ``value`` and ``gradient``, and may implement ``hessian``."""

    form = "smooth"

    def gradient(self, trajectory) -> TermGradient:
        """The gradient of ``value`` as a :class:`~relaxmpc.TermGradient` (parts: positions,
        states, inputs).
        """
        raise NotImplementedError

    def hessian(self, trajectory):
        """Dict of Hessian blocks keyed by part pairs, e.g. ``{("positions", "positions"): H}``;
        None when unknown (the SCP model then uses none for this term)."""
        return None

    def casadi_value(self, sym, params):
        """A CasADi expression of the value for IPOPT, or None (then IPOPT evaluates the term through a
        callback).
        """
        return None


class L1Cost(CostTerm):
    """``weight * Σ_i |r_i(trajectory)|``; subclasses implement ``residuals`` and ``jacobian`` (as
    :class:`LeastSquaresCost`'s).

    Nonsmooth where a residual is zero, which is what makes it useful (an l1 effort leaves inputs
    exactly at zero). The SCP methods take it exactly: each step QP gets two rows per residual,
    ``±(r + J_z δ) <= s`` with ``s >= 0`` and cost ``weight * Σ s`` (the slack-variable form of
    ``|r + J_z δ|``), and the trust-region test measures the true ``|r|``; IPOPT takes it with
    slack variables in its NLP. Methods that need a smooth objective (FATROP, SLSQP, the exact QP,
    the relaxations) refuse it by name.
    """

    form = "l1"

    def residuals(self, trajectory) -> np.ndarray:
        """The residuals r (1-D) whose absolute values the term sums."""
        raise NotImplementedError

    def casadi_residuals(self, sym, params):
        """The residuals as a CasADi expression (None: IPOPT evaluates them through a callback);
        IPOPT takes the term by slack variables too (``-s <= r <= s``, cost ``weight * Σ s``)."""
        return None

    def casadi_weight(self, params):
        """The term's weight as read from the CasADi parameter vector (its first parameter)."""
        return params[0]

    def jacobian(self, trajectory) -> TermJacobian:
        """The derivatives of ``residuals`` as a :class:`~relaxmpc.TermJacobian`."""
        raise NotImplementedError

    def value(self, trajectory) -> float:
        """``weight * Σ |r|``."""
        return float(self.weight * np.sum(np.abs(self.residuals(trajectory))))


# ---------------------------------------------------------------------------- index helpers
@lru_cache(maxsize=256)
def _edge_columns(N: int, Np: int, edges: tuple) -> tuple[np.ndarray, np.ndarray]:
    """Flat position indices of each edge's endpoints ``(Np, m, 2)``: tail (a) and head (b)."""
    a = np.array([e[0] for e in edges])
    b = np.array([e[1] for e in edges])
    k = np.arange(Np)[:, None, None]
    d = np.arange(2)[None, None, :]
    tail = (k * N + a[None, :, None]) * 2 + d
    head = (k * N + b[None, :, None]) * 2 + d
    for arr in (tail, head):
        arr.flags.writeable = False
    return tail, head


def _edge_vectors(trajectory, edges: tuple) -> np.ndarray:
    P = trajectory.positions
    a = [e[0] for e in edges]
    b = [e[1] for e in edges]
    return P[:, b, :] - P[:, a, :]  # (Np, m, 2)


def _check_edges(problem, edges, where: str) -> None:
    N = problem.n_robots
    for e in edges:
        if len(e) != 2 or not all(0 <= int(v) < N for v in e) or e[0] == e[1]:
            raise InvalidInputError(where, f"edge {tuple(e)} does not join two of the {N} robots")


# ---------------------------------------------------------------------------- built-in terms
@dataclass(frozen=True, eq=False)
class DistanceTracking(LeastSquaresCost):
    """Squared distances track their targets (SPEC §3, the paper's Eq. 6):
    ``r_(k,e) = d*_e² - ||p_j(k) - p_i(k)||²`` for edges ``(i, j)``, k = 1..Np.

    Parameters
    ----------
    edges : sequence of (i, j)
        The formation graph's edges.
    distances : array (m,)
        Desired distances d*_e in metres.
    weight : float
        q in SPEC §3.
    """

    edges: tuple = ()
    distances: np.ndarray = None  # type: ignore[assignment]
    weight: float = 1.0

    kind = "distance"
    affine = False
    needs = frozenset({"positions"})

    def __post_init__(self) -> None:
        edges = edge_pairs("distance.edges", self.edges)
        try:
            d = np.asarray(self.distances, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            raise InvalidInputError("distance.distances", "must be numbers") from None
        if d.size != len(edges) or not len(edges):
            raise InvalidInputError("distance.distances", f"needs one distance per edge ({len(edges)} edges, "
                                                          f"{d.size} distances)")
        if not np.all(np.isfinite(d)) or np.any(d <= 0):
            raise InvalidInputError("distance.distances", "must be positive and finite")
        object.__setattr__(self, "edges", edges)
        object.__setattr__(self, "distances", d)
        object.__setattr__(self, "weight", _weight("weights.q", self.weight))
        object.__setattr__(self, "squared_targets", d**2)

    def check(self, problem) -> None:
        _check_edges(problem, self.edges, "edges")

    def structure_key(self) -> tuple:
        return ("distance", self.edges)

    def parameters(self) -> np.ndarray:
        return np.concatenate([self.squared_targets, [self.weight]])

    def residuals(self, trajectory) -> np.ndarray:
        X = _edge_vectors(trajectory, self.edges)
        return (self.squared_targets[None, :] - np.einsum("ked,ked->ke", X, X)).reshape(-1)

    def jacobian(self, trajectory) -> TermJacobian:
        X = _edge_vectors(trajectory, self.edges)  # (Np, m, 2)
        Np, m = X.shape[:2]
        tail, head = _edge_columns(trajectory.problem.n_robots, Np, self.edges)
        rows = np.repeat(np.arange(Np * m), 4)
        cols = np.concatenate([tail.reshape(-1, 2), head.reshape(-1, 2)], axis=1).reshape(-1)
        vals = np.concatenate([2.0 * X.reshape(-1, 2), -2.0 * X.reshape(-1, 2)], axis=1).reshape(-1)
        n_pos = Np * trajectory.problem.n_robots * 2
        return TermJacobian(positions=sp.csr_matrix((vals, (rows, cols)), shape=(Np * m, n_pos)))

    def curvature(self, trajectory, residuals, convex_only: bool):
        # ∇²r_ke = -2 (s_e s_eᵀ ⊗ I2): -2 on (a,a), (b,b), +2 on (a,b), (b,a); scaled by r_ke
        Np, m = len(trajectory.positions), len(self.edges)
        lam = residuals.reshape(Np, m)
        if convex_only:
            lam = np.minimum(lam, 0.0)
        tail, head = _edge_columns(trajectory.problem.n_robots, Np, self.edges)
        t, h = tail.reshape(-1, 2), head.reshape(-1, 2)
        w = np.repeat(lam.reshape(-1), 2)
        rows = np.concatenate([t.ravel(), h.ravel(), t.ravel(), h.ravel()])
        cols = np.concatenate([t.ravel(), h.ravel(), h.ravel(), t.ravel()])
        vals = np.concatenate([-2.0 * w, -2.0 * w, 2.0 * w, 2.0 * w])
        n_pos = Np * trajectory.problem.n_robots * 2
        return sp.csr_matrix((vals, (rows, cols)), shape=(n_pos, n_pos))

    def casadi_residuals(self, sym, params):
        m = len(self.edges)
        tail, head = _edge_columns(sym.n_robots, sym.prediction_horizon, self.edges)
        X = sym.positions[head.reshape(-1).tolist()] - sym.positions[tail.reshape(-1).tolist()]
        squared = X[0::2] ** 2 + X[1::2] ** 2
        import casadi as ca

        return ca.repmat(params[:m], sym.prediction_horizon, 1) - squared

    def casadi_weight(self, params):
        """The weight q as read from the CasADi parameter vector."""
        return params[len(self.edges)]


@lru_cache(maxsize=128)
def _centering_jacobian(N: int, Np: int) -> sp.csr_matrix:
    Cc = np.eye(N) - np.ones((N, N)) / N
    J = sp.csr_matrix(-sp.kron(sp.eye(Np), np.kron(Cc, np.eye(2))))
    J.sort_indices()
    return J


@dataclass(frozen=True, eq=False)
class CentroidTracking(LeastSquaresCost):
    """Positions relative to the fleet centroid track ``Cc P*`` (SPEC §3, the paper's Eq. 10):
    ``r(k) = (Cc ⊗ I2)(vec P* - vec P(k))`` with ``Cc = I - 11ᵀ/N``; affine.

    Parameters
    ----------
    desired_positions : array (N, 2)
        P* in frame R (any origin).
    weight : float
        q in SPEC §3.
    """

    desired_positions: np.ndarray = None  # type: ignore[assignment]
    weight: float = 1.0

    kind = "centroid"
    affine = True
    needs = frozenset({"positions"})

    def __post_init__(self) -> None:
        P = np.asarray(self.desired_positions, dtype=float)
        if P.ndim != 2 or P.shape[1] != 2 or not np.all(np.isfinite(P)):
            raise InvalidInputError("desired_positions", f"must be a finite N x 2 array, got shape {P.shape}")
        object.__setattr__(self, "desired_positions", P)
        object.__setattr__(self, "weight", _weight("weights.q", self.weight))
        N = len(P)
        object.__setattr__(self, "targets", (np.eye(N) - np.ones((N, N)) / N) @ P)

    def check(self, problem) -> None:
        if len(self.desired_positions) != problem.n_robots:
            raise InvalidInputError("desired_positions", f"must be {problem.n_robots} x 2, got "
                                                         f"{self.desired_positions.shape}")

    def structure_key(self) -> tuple:
        return ("centroid", len(self.desired_positions))

    def parameters(self) -> np.ndarray:
        return np.concatenate([self.targets.reshape(-1), [self.weight]])

    def residuals(self, trajectory) -> np.ndarray:
        P = trajectory.positions
        centred = P - P.mean(axis=1, keepdims=True)
        return (self.targets[None] - centred).reshape(-1)

    def jacobian(self, trajectory) -> TermJacobian:
        N, Np = trajectory.problem.n_robots, trajectory.problem.prediction_horizon
        return TermJacobian(positions=_centering_jacobian(N, Np))

    def curvature(self, trajectory, residuals, convex_only: bool):
        return 0  # affine: no curvature

    def casadi_residuals(self, sym, params):
        import casadi as ca

        N, Np = sym.n_robots, sym.prediction_horizon
        J = _centering_jacobian(N, Np)
        return ca.repmat(params[: 2 * N], Np, 1) + ca.mtimes(ca.DM(sp.csc_matrix(J)), sym.positions)

    def casadi_weight(self, params):
        """The weight q as read from the CasADi parameter vector."""
        return params[2 * len(self.desired_positions)]


@dataclass(frozen=True, eq=False)
class AbsoluteTracking(LeastSquaresCost):
    """Each follower tracks a position fixed to the leader in frame R (Table III's absolute
    formalism: shape, scale, position and orientation regulated):
    ``r_i(k) = p_0(k) + (P*_i - P*_0) - p_i(k)``; affine.

    Parameters
    ----------
    desired_positions : array (N, 2)
        The formation in frame R; row 0 is the leader's place.
    weight : float
    """

    desired_positions: np.ndarray = None  # type: ignore[assignment]
    weight: float = 1.0

    kind = "absolute"
    affine = True
    needs = frozenset({"positions"})

    def __post_init__(self) -> None:
        P = np.asarray(self.desired_positions, dtype=float)
        if P.ndim != 2 or P.shape[1] != 2 or len(P) < 2 or not np.all(np.isfinite(P)):
            raise InvalidInputError("desired_positions", f"must be a finite N x 2 array, got shape {P.shape}")
        object.__setattr__(self, "desired_positions", P)
        object.__setattr__(self, "weight", _weight("weights.q", self.weight))
        object.__setattr__(self, "offsets", P[1:] - P[0])

    def check(self, problem) -> None:
        if len(self.desired_positions) != problem.n_robots:
            raise InvalidInputError("desired_positions", f"must be {problem.n_robots} x 2, got "
                                                         f"{self.desired_positions.shape}")

    def structure_key(self) -> tuple:
        return ("absolute", len(self.desired_positions))

    def parameters(self) -> np.ndarray:
        return np.concatenate([self.offsets.reshape(-1), [self.weight]])

    def residuals(self, trajectory) -> np.ndarray:
        P = trajectory.positions
        return (P[:, :1, :] + self.offsets[None] - P[:, 1:, :]).reshape(-1)

    def jacobian(self, trajectory) -> TermJacobian:
        return TermJacobian(positions=_absolute_jacobian(trajectory.problem.n_robots,
                                                         trajectory.problem.prediction_horizon))

    def curvature(self, trajectory, residuals, convex_only: bool):
        return 0

    def casadi_residuals(self, sym, params):
        import casadi as ca

        N, Np = sym.n_robots, sym.prediction_horizon
        J = _absolute_jacobian(N, Np)
        return ca.repmat(params[: 2 * (N - 1)], Np, 1) + ca.mtimes(ca.DM(sp.csc_matrix(J)), sym.positions)

    def casadi_weight(self, params):
        """The weight q as read from the CasADi parameter vector."""
        return params[2 * (len(self.desired_positions) - 1)]


@lru_cache(maxsize=128)
def _absolute_jacobian(N: int, Np: int) -> sp.csr_matrix:
    """d r / d positions for :class:`~relaxmpc.AbsoluteTracking`: +I on the leader, -I on the follower."""
    block = np.zeros(((N - 1) * 2, N * 2))
    for f in range(N - 1):
        for d in range(2):
            block[2 * f + d, d] = 1.0
            block[2 * f + d, 2 * (f + 1) + d] = -1.0
    J = sp.csr_matrix(sp.kron(sp.eye(Np), block))
    J.sort_indices()
    return J


@dataclass(frozen=True, eq=False)
class BearingTracking(LeastSquaresCost):
    """The bearing of chosen edges tracks a direction of frame R:
    ``r_e(k) = x_e(k) - ||x_e(k)|| b_e`` (2 residuals per edge and step; zero exactly when x_e
    points along the unit vector b_e, and ``||r|| = 2 ||x|| sin(Δθ/2)``), which removes the
    rotational freedom that distances leave.

    Parameters
    ----------
    edges : sequence of (i, j)
        Edges whose direction ``x_e = p_j - p_i`` is regulated.
    bearings : array (m, 2), optional
        Desired directions (normalized here); or
    angles_deg : sequence of float, optional
        Desired directions as angles in degrees from the x-axis of frame R.
    weight : float
    """

    edges: tuple = ()
    bearings: np.ndarray | None = None
    angles_deg: tuple | None = None
    weight: float = 1.0

    kind = "bearing"
    affine = False
    needs = frozenset({"positions"})

    def __post_init__(self) -> None:
        edges = edge_pairs("bearing.edges", self.edges)
        if not edges:
            raise InvalidInputError("bearing.edges", "at least one edge is required")
        if self.bearings is None:
            if self.angles_deg is None:
                raise InvalidInputError("bearing.bearings", "give bearings (unit vectors) or angles_deg")
            ang = np.deg2rad(np.asarray(self.angles_deg, dtype=float).reshape(-1))
            b = np.column_stack([np.cos(ang), np.sin(ang)])
        else:
            b = np.asarray(self.bearings, dtype=float).reshape(-1, 2)
        if len(b) != len(edges) or not np.all(np.isfinite(b)):
            raise InvalidInputError("bearing.bearings", f"needs one finite direction per edge ({len(edges)})")
        norm = np.linalg.norm(b, axis=1, keepdims=True)
        if np.any(norm <= 0):
            raise InvalidInputError("bearing.bearings", "directions must be non-zero")
        object.__setattr__(self, "edges", edges)
        object.__setattr__(self, "bearings", b / norm)
        object.__setattr__(self, "weight", _weight("bearing.weight", self.weight))

    @classmethod
    def from_formation(cls, formation, edges=None, weight: float = 1.0) -> BearingTracking:
        """Bearings of ``edges`` (default: the formation's edges from the leader) as drawn in
        the formation's positions (frame R)."""
        if formation.positions is None:
            raise InvalidInputError("formation", "has no positions to read bearings from")
        edges = tuple(edges) if edges is not None else tuple(e for e in formation.graph.edges if 0 in e)
        P = formation.positions
        return cls(edges=edges, bearings=np.array([P[b] - P[a] for a, b in edges]), weight=weight)

    def check(self, problem) -> None:
        _check_edges(problem, self.edges, "bearing.edges")

    def structure_key(self) -> tuple:
        return ("bearing", self.edges)

    def parameters(self) -> np.ndarray:
        return np.concatenate([self.bearings.reshape(-1), [self.weight]])

    def residuals(self, trajectory) -> np.ndarray:
        X = _edge_vectors(trajectory, self.edges)
        length = np.linalg.norm(X, axis=2, keepdims=True)
        return (X - length * self.bearings[None]).reshape(-1)

    def jacobian(self, trajectory) -> TermJacobian:
        X = _edge_vectors(trajectory, self.edges)  # (Np, m, 2)
        Np, m = X.shape[:2]
        length = np.maximum(np.linalg.norm(X, axis=2, keepdims=True), 1e-12)
        unit = X / length
        # d r / d x = I - b x̂ᵀ (2 x 2 per edge and step)
        Jx = np.eye(2)[None, None] - self.bearings[None, :, :, None] * unit[:, :, None, :]
        tail, head = _edge_columns(trajectory.problem.n_robots, Np, self.edges)
        rows = np.repeat(np.arange(Np * m * 2), 4).reshape(Np, m, 2, 4)
        cols = np.concatenate([np.broadcast_to(tail[:, :, None, :], (Np, m, 2, 2)),
                               np.broadcast_to(head[:, :, None, :], (Np, m, 2, 2))], axis=3)
        vals = np.concatenate([-Jx, Jx], axis=3)
        n_pos = Np * trajectory.problem.n_robots * 2
        return TermJacobian(positions=sp.csr_matrix((vals.ravel(), (rows.ravel(), cols.ravel())),
                                                    shape=(Np * m * 2, n_pos)))

    def casadi_residuals(self, sym, params):
        import casadi as ca

        m = len(self.edges)
        tail, head = _edge_columns(sym.n_robots, sym.prediction_horizon, self.edges)
        X = sym.positions[head.reshape(-1).tolist()] - sym.positions[tail.reshape(-1).tolist()]
        length = ca.sqrt(X[0::2] ** 2 + X[1::2] ** 2 + 1e-24)
        b = ca.repmat(params[: 2 * m], sym.prediction_horizon, 1)
        return _interleave(ca, X[0::2] - length * b[0::2], X[1::2] - length * b[1::2])

    def casadi_weight(self, params):
        """The term's weight as read from the CasADi parameter vector."""
        return params[2 * len(self.edges)]


def _interleave(ca, a, b):
    """``[a0, b0, a1, b1, ...]`` for two CasADi column vectors of equal length."""
    return ca.reshape(ca.horzcat(a, b).T, -1, 1)


@dataclass(frozen=True, eq=False)
class InputRate(LeastSquaresCost):
    """``weight * Σ_k ||Δu_F(k)||²`` with ``Δu_F(0) = u_F(0) - u_F(t-1)`` (SPEC §3; r); affine."""

    weight: float = 0.05

    kind = "input-rate"
    affine = True
    needs = frozenset({"inputs"})

    def __post_init__(self) -> None:
        object.__setattr__(self, "weight", _weight("weights.r", self.weight))

    def structure_key(self) -> tuple:
        return ("input-rate",)

    def parameters(self) -> np.ndarray:
        return np.array([self.weight])

    def residuals(self, trajectory) -> np.ndarray:
        return trajectory.increments.reshape(-1)

    def jacobian(self, trajectory) -> TermJacobian:
        return TermJacobian(inputs=trajectory.problem.increment_matrix)

    def curvature(self, trajectory, residuals, convex_only: bool):
        return 0

    def casadi_residuals(self, sym, params):
        return sym.increments

    def casadi_weight(self, params):
        """The weight r as read from the CasADi parameter vector."""
        return params[0]


@dataclass(frozen=True, eq=False)
class InputMagnitude(LeastSquaresCost):
    """``weight * Σ_k ||u_F(k)||²`` over the control horizon; affine."""

    weight: float = 0.01

    kind = "input-magnitude"
    affine = True
    needs = frozenset({"inputs"})

    def __post_init__(self) -> None:
        object.__setattr__(self, "weight", _weight("input-magnitude.weight", self.weight))

    def structure_key(self) -> tuple:
        return ("input-magnitude",)

    def parameters(self) -> np.ndarray:
        return np.array([self.weight])

    def residuals(self, trajectory) -> np.ndarray:
        return trajectory.inputs.reshape(-1).copy()

    def jacobian(self, trajectory) -> TermJacobian:
        return TermJacobian(inputs=sp.eye(trajectory.problem.n_vars, format="csr"))

    def curvature(self, trajectory, residuals, convex_only: bool):
        return 0

    def casadi_residuals(self, sym, params):
        return sym.inputs

    def casadi_weight(self, params):
        """The term's weight as read from the CasADi parameter vector."""
        return params[0]


@dataclass(frozen=True, eq=False)
class L1Effort(L1Cost):
    """``weight * Σ_k Σ_i |u_i(k)|`` over the control horizon (``on="inputs"``, a fuel-like effort
    that leaves inputs exactly at zero), or the same on the increments ``Δu`` (``on="increments"``:
    inputs that change at few steps); affine in the inputs.
    """

    weight: float = 0.01
    on: str = "inputs"

    kind = "l1-effort"
    affine = True
    needs = frozenset({"inputs"})

    def __post_init__(self) -> None:
        object.__setattr__(self, "weight", _weight("l1-effort.weight", self.weight))
        if self.on not in ("inputs", "increments"):
            raise InvalidInputError("l1-effort.on", f"must be 'inputs' or 'increments', got {self.on!r}")

    def structure_key(self) -> tuple:
        return ("l1-effort", self.on)

    def parameters(self) -> np.ndarray:
        return np.array([self.weight])

    def describe(self) -> str:
        return f"cost term 'l1-effort' (on {self.on})"

    def residuals(self, trajectory) -> np.ndarray:
        source = trajectory.inputs if self.on == "inputs" else trajectory.increments
        return np.asarray(source, dtype=float).reshape(-1).copy()

    def jacobian(self, trajectory) -> TermJacobian:
        p = trajectory.problem
        if self.on == "inputs":
            return TermJacobian(inputs=sp.eye(p.n_vars, format="csr"))
        return TermJacobian(inputs=sp.csr_matrix(p.increment_matrix))

    def casadi_residuals(self, sym, params):
        return sym.inputs if self.on == "inputs" else sym.increments


# ---------------------------------------------------------------------------- user terms
# what a term given by residual_function and jacobian_function shares (the least-squares and the
# l1 one), assigned as methods of both classes


def _check_functions(term, what: str) -> None:
    if not callable(term.residual_function) or not callable(term.jacobian_function):
        raise InvalidInputError(f"{term.name}", f"{what} needs callable residuals and jacobian")
    object.__setattr__(term, "weight", _weight(f"{term.name}.weight", term.weight))


def _weight_parameters(self) -> np.ndarray:
    """The term's data for the CasADi reference: its weight."""
    return np.array([self.weight])


def _function_residuals(self, trajectory) -> np.ndarray:
    """The residuals ``residual_function(trajectory)``, as a 1-D float array."""
    return np.asarray(self.residual_function(trajectory), dtype=float).reshape(-1)


def _function_jacobian(self, trajectory) -> TermJacobian:
    """``jacobian_function(trajectory)`` as a :class:`~relaxmpc.TermJacobian`."""
    out = self.jacobian_function(trajectory)
    return TermJacobian(**out) if isinstance(out, dict) else out


@dataclass(frozen=True, eq=False)
class LeastSquaresTerm(LeastSquaresCost):
    """A user least-squares term from two functions.

    Parameters
    ----------
    residual_function : callable
        ``residual_function(trajectory) -> r`` (1-D array; see :class:`~relaxmpc.modelling.models.Trajectory`).
    jacobian_function : callable
        ``jacobian_function(trajectory) -> TermJacobian`` (or a dict with keys ``positions``,
        ``states``, ``inputs``).
    weight : float
    name : str
        Shown in messages and results.
    affine : bool
        Whether the residuals are affine in positions, states and inputs.
    casadi_function : callable, optional
        ``casadi_function(sym) -> expression`` (see :class:`~relaxmpc.solvers.nlp.SymbolicTrajectory`);
        without it IPOPT evaluates the term through a callback (first derivatives only, so with a
        limited-memory Hessian).
    curvature_function : callable, optional
        ``curvature_function(trajectory, r, convex_only) -> C`` (sparse, ``(Np*N*2)²``): the
        residual curvature ``Σ_i r_i ∇²r_i`` in the positions, only its positive semidefinite part
        when ``convex_only`` (see :meth:`~relaxmpc.modelling.terms.LeastSquaresCost.curvature`).
        The SCP model adds its positive semidefinite part to the Gauss-Newton one. Without it
        the model forms that part by finite differences where the Jacobian has a positions
        part only and no group of coupled follower-position coordinates per step exceeds
        ``relaxmpc.evaluation.differences.MAX_BLOCK`` coordinates: six residual calls for
        groups of two (a term on edges from the leader), else one ``jacobian_function`` call
        per coordinate of the largest group. Otherwise the model is Gauss-Newton in this term,
        which converges slowly where its residuals are large.
    """

    residual_function: Callable = None  # type: ignore[assignment]
    jacobian_function: Callable = None  # type: ignore[assignment]
    weight: float = 1.0
    name: str = "least-squares"
    affine: bool = False
    casadi_function: Callable | None = None
    curvature_function: Callable | None = None
    needs: frozenset = field(default=frozenset({"positions", "states", "inputs"}))

    kind = "least-squares"
    parameters = _weight_parameters
    residuals = _function_residuals
    jacobian = _function_jacobian

    def __post_init__(self) -> None:
        _check_functions(self, "a least-squares term")

    def describe(self) -> str:
        return f"cost term {self.name!r}"

    def structure_key(self) -> tuple:
        return ("least-squares", id(self))

    def curvature(self, trajectory, residuals, convex_only: bool):
        if self.curvature_function is None:
            return None
        return self.curvature_function(trajectory, residuals, convex_only)

    def casadi_residuals(self, sym, params):
        return None if self.casadi_function is None else self.casadi_function(sym)

    def casadi_weight(self, params):
        """The term's weight as read from the CasADi parameter vector."""
        return params[0]


@dataclass(frozen=True, eq=False)
class PairTerm(LeastSquaresCost):
    """A user least-squares term on pairs of robots, written on the vectors between them: the
    residuals of ``x_e(k) = p_b(k) - p_a(k)`` for pairs ``e = (a, b)`` at every step, vectorized
    over steps and pairs. The structured SCP step assembles it with the compiled edge kernel,
    as it does the built-in distance and bearing terms, so it costs about what they cost.

    Parameters
    ----------
    pairs : sequence of (a, b)
        Robot pairs (robot 0 the leader).
    residual_function : callable
        ``residual_function(X) -> r``: X of shape ``(Np, m, 2)`` (frame R), r of shape
        ``(Np, m)`` or ``(Np, m, p)``.
    jacobian_function : callable
        ``jacobian_function(X) -> ∂r/∂x``, shape ``(Np, m, p, 2)`` (or ``(Np, m, 2)`` for p = 1).
    weight : float
    name : str
    casadi_function : callable, optional
        ``casadi_function(sym) -> expression`` for IPOPT (else a callback is used).
    hessian_function : callable, optional
        ``hessian_function(X) -> ∇²r``, shape ``(Np, m, p, 2, 2)`` (or ``(Np, m, 2, 2)`` for
        p = 1): the residuals' second derivatives in x. Without it the SCP model takes them by
        forward differences of ``jacobian_function`` (two more calls per model, steps of
        ``sqrt(eps) max(1, |x|)``). The model adds the positive semidefinite part of
        ``Σ_q r_q ∇²r_q`` per pair and step to the Gauss-Newton part (none with
        ``model="gauss-newton"``); it shapes the step only, the trust-region test is on the true J.
    """

    pairs: tuple = ()
    residual_function: Callable = None  # type: ignore[assignment]
    jacobian_function: Callable = None  # type: ignore[assignment]
    weight: float = 1.0
    name: str = "pair"
    casadi_function: Callable | None = None
    hessian_function: Callable | None = None

    kind = "pair"
    affine = False
    needs = frozenset({"positions"})

    def __post_init__(self) -> None:
        if not callable(self.residual_function) or not callable(self.jacobian_function):
            raise InvalidInputError(f"{self.name}", "a pair term needs callable residuals and jacobian")
        pairs = tuple((int(a), int(b)) for a, b in self.pairs)
        if not pairs:
            raise InvalidInputError(f"{self.name}.pairs", "at least one pair of robots is required")
        object.__setattr__(self, "pairs", pairs)
        object.__setattr__(self, "weight", _weight(f"{self.name}.weight", self.weight))

    def describe(self) -> str:
        return f"cost term {self.name!r}"

    def check(self, problem) -> None:
        _check_edges(problem, self.pairs, f"{self.name}.pairs")

    def structure_key(self) -> tuple:
        return ("pair", id(self))

    def parameters(self) -> np.ndarray:
        return np.array([self.weight])

    def pairs_for(self, problem) -> tuple:
        """The robot pairs of this term for a problem."""
        return self.pairs

    def pair_residuals(self, X: np.ndarray) -> np.ndarray:
        """The residuals (Np, m[, p]) at the pair vectors X (Np, m, 2)."""
        return np.asarray(self.residual_function(X), dtype=float)

    def pair_jacobian(self, X: np.ndarray) -> np.ndarray:
        """∂r/∂x (Np, m, p, 2) at the pair vectors X."""
        return np.asarray(self.jacobian_function(X), dtype=float)

    def pair_hessian(self, X: np.ndarray, p: int) -> np.ndarray | None:
        """∇²r (Np, m, p, 2, 2) at the pair vectors X from ``hessian_function``; None without one
        (the SCP model then takes it by differences of the Jacobian)."""
        if self.hessian_function is None:
            return None
        Np, m = X.shape[:2]
        Hr = np.asarray(self.hessian_function(X), dtype=float)
        if Hr.shape not in ((Np, m, p, 2, 2),) + (((Np, m, 2, 2),) if p == 1 else ()):
            raise InvalidInputError(f"{self.name}.hessian_function", f"must return shape {(Np, m, p, 2, 2)}, "
                                                                     f"got {Hr.shape}")
        return Hr.reshape(Np, m, p, 2, 2)

    def residuals(self, trajectory) -> np.ndarray:
        return self.pair_residuals(_edge_vectors(trajectory, self.pairs)).reshape(-1)

    def jacobian(self, trajectory) -> TermJacobian:
        X = _edge_vectors(trajectory, self.pairs)
        r = self.pair_residuals(X)
        Np, m = X.shape[:2]
        p = 1 if r.ndim == 2 else r.shape[2]
        Jx = self.pair_jacobian(X).reshape(Np, m, p, 2)
        tail, head = _edge_columns(trajectory.problem.n_robots, Np, self.pairs)  # (Np, m, 2)
        rows = np.broadcast_to(np.arange(Np * m * p).reshape(Np, m, p, 1), (Np, m, p, 2))
        cols_h = np.broadcast_to(head[:, :, None, :], (Np, m, p, 2))
        cols_t = np.broadcast_to(tail[:, :, None, :], (Np, m, p, 2))
        n_pos = Np * trajectory.problem.n_robots * 2
        J = sp.csr_matrix((np.concatenate([Jx.ravel(), -Jx.ravel()]),
                           (np.concatenate([rows.ravel(), rows.ravel()]),
                            np.concatenate([cols_h.ravel(), cols_t.ravel()]))), shape=(Np * m * p, n_pos))
        return TermJacobian(positions=J)

    def casadi_residuals(self, sym, params):
        return None if self.casadi_function is None else self.casadi_function(sym)

    def casadi_weight(self, params):
        """The term's weight as read from the CasADi parameter vector."""
        return params[0]


@dataclass(frozen=True, eq=False)
class SmoothTerm(SmoothCost):
    """A user term from its value, gradient and optional Hessian.

    Parameters
    ----------
    value_function : callable
        ``value_function(trajectory) -> float``.
    gradient_function : callable
        ``gradient_function(trajectory) -> TermGradient`` (or a dict of parts).
    hessian_function : callable, optional
        ``hessian_function(trajectory) -> dict`` of blocks keyed by part pairs, e.g.
        ``{("inputs", "inputs"): H}``; its positive semidefinite part enters the SCP model.
    name : str
    casadi_function : callable, optional
        ``casadi_function(sym) -> scalar expression`` for IPOPT.
    """

    value_function: Callable = None  # type: ignore[assignment]
    gradient_function: Callable = None  # type: ignore[assignment]
    hessian_function: Callable | None = None
    name: str = "smooth"
    casadi_function: Callable | None = None
    needs: frozenset = field(default=frozenset({"positions", "states", "inputs"}))

    kind = "smooth"

    def __post_init__(self) -> None:
        if not callable(self.value_function) or not callable(self.gradient_function):
            raise InvalidInputError(f"{self.name}", "a smooth term needs callable value and gradient")

    def describe(self) -> str:
        return f"cost term {self.name!r}"

    def value(self, trajectory) -> float:
        return float(self.value_function(trajectory))

    def gradient(self, trajectory) -> TermGradient:
        out = self.gradient_function(trajectory)
        return TermGradient(**out) if isinstance(out, dict) else out

    def hessian(self, trajectory):
        return None if self.hessian_function is None else self.hessian_function(trajectory)

    def casadi_value(self, sym, params):
        return None if self.casadi_function is None else self.casadi_function(sym)


@dataclass(frozen=True, eq=False)
class L1Term(L1Cost):
    """A user l1 term ``weight * Σ |r(trajectory)|`` from two functions (as
    :class:`LeastSquaresTerm`'s): the SCP methods take it exactly by slack variables.

    Parameters
    ----------
    residual_function : callable
        ``residual_function(trajectory) -> r`` (1-D array).
    jacobian_function : callable
        ``jacobian_function(trajectory) -> TermJacobian`` (or a dict with keys ``positions``,
        ``states``, ``inputs``).
    weight : float
    name : str
        Shown in messages and results.
    affine : bool
        Whether the residuals are affine in positions, states and inputs.
    """

    residual_function: Callable = None  # type: ignore[assignment]
    jacobian_function: Callable = None  # type: ignore[assignment]
    weight: float = 1.0
    name: str = "l1"
    affine: bool = False
    needs: frozenset = field(default=frozenset({"positions", "states", "inputs"}))

    kind = "l1"
    parameters = _weight_parameters
    residuals = _function_residuals
    jacobian = _function_jacobian

    def __post_init__(self) -> None:
        _check_functions(self, "an l1 term")

    def describe(self) -> str:
        return f"cost term {self.name!r} (l1)"


COSTS: Registry = Registry("cost term")
"""Cost terms by name (configuration files build them with ``kind = NAME``)."""
for _cls in (DistanceTracking, CentroidTracking, AbsoluteTracking, BearingTracking, InputRate, InputMagnitude,
             LeastSquaresTerm, PairTerm, SmoothTerm, L1Effort, L1Term):
    COSTS.register(_cls.kind, _cls)
