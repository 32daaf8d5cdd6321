"""Constraints of an MPC problem, all of the form ``g(trajectory) <= 0``.

* :class:`~relaxmpc.InputLimits`: the input and rate limits of SPEC §3, as a box (per input component,
  possibly asymmetric) or as per-robot Euclidean norms (second-order cones);
* :class:`~relaxmpc.LinearInputConstraint`: ``lower <= A z <= upper`` on the stacked inputs;
* :class:`~relaxmpc.LinearPositionConstraint`: linear in the predicted positions, so linear in the inputs
  when the model is affine (e.g. :class:`~relaxmpc.BearingCone`, orientation constraints in the spirit of the
  paper's reference [6]);
* :class:`~relaxmpc.NonlinearConstraint`: a function with its Jacobian (e.g. :class:`~relaxmpc.MinimumDistance`),
  linearized inside the trust region at every SCP step.

Constraints other than the input limits enter each SCP step with a non-negative slack and an exact
(l1) penalty, so that a linearization that cannot be met inside the trust region does not stall
the method; an answer that still violates them is never reported ``optimal``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from ..errors import InvalidInputError
from ..registry import Registry
from .terms import TermJacobian, _check_edges, _edge_columns, _edge_vectors

INPUT_SETS = ("box", "norm")


def input_increments(problem, z: np.ndarray) -> np.ndarray:
    """The flat increments Δu of the flat inputs ``z`` (the first from the previous inputs)."""
    width = problem.n_followers * problem.n_inputs
    inc = np.empty_like(z)
    inc[:width] = z[:width] - problem.previous_inputs[1:].reshape(-1)
    inc[width:] = z[width:] - z[:-width]
    return inc


class Constraint:
    """Base of every constraint: ``values(trajectory) <= 0`` with ``jacobian(trajectory)``.

    Class attributes: ``kind`` (registry name), ``linear_in`` (``"inputs"``, ``"positions"`` or
    None for nonlinear constraints) and ``needs`` (trajectory parts read).
    """

    kind = "constraint"
    linear_in: str | None = None
    needs: frozenset = frozenset({"positions"})

    def check(self, problem) -> None:
        """Raise :class:`~relaxmpc.errors.InvalidInputError` if the constraint does not fit."""

    def structure_key(self) -> tuple:
        """A hashable key: two constraints with the same key have the same sparsity and may share
        compiled solver structures (default: this object).
        """
        return (self.kind, id(self))

    def describe(self) -> str:
        """A short human-readable name, used in error messages and refusals."""
        return f"constraint {self.kind!r}"

    def values(self, trajectory) -> np.ndarray:
        """The constraint values ``g`` (1-D) at a trajectory; feasible where ``g <= 0``."""
        raise NotImplementedError

    def jacobian(self, trajectory) -> TermJacobian:
        """The derivatives of ``values`` as a :class:`~relaxmpc.TermJacobian` (parts: positions,
        states, inputs).
        """
        raise NotImplementedError

    def parameters(self) -> np.ndarray:
        """Numeric data the CasADi expression reads (for IPOPT's NLP built once per structure); empty
        by default.
        """
        return np.zeros(0)

    def casadi_values(self, sym, params):
        """The values as a CasADi expression (None: a callback is used)."""
        return None

    def is_linear(self, problem) -> bool:
        """Whether the constraint is linear in the inputs for this problem's model."""
        return self.linear_in == "inputs" or (self.linear_in == "positions" and problem.model.affine)


def _vector(name: str, value, size: int | None = None, positive: bool = False) -> np.ndarray:
    try:
        v = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise InvalidInputError(name, f"must be numeric, got {value!r}") from None
    if size is not None and v.size != size:
        raise InvalidInputError(name, f"needs {size} entries, got {v.size}")
    if not np.all(np.isfinite(v)):
        raise InvalidInputError(name, "contains NaN or infinite values")
    if positive and np.any(v <= 0):
        raise InvalidInputError(name, f"must be positive, got {v.tolist()}")
    return v


DEFAULT_RATE = 0.75  # m/s per step: the SPEC's a_lim * Te = 15 * 0.05


def _limit_array(name: str, value, positive: bool = False) -> np.ndarray:
    """A limit as given: one row ``(nu,)`` shared by every follower, or one row per follower
    ``(n_followers, nu)``."""
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InvalidInputError(name, f"must be numeric, got {value!r}") from None
    if a.ndim not in (1, 2) or a.size == 0:
        raise InvalidInputError(name, f"must be one row (nu,) or one row per follower (n_followers, nu), "
                                      f"got shape {a.shape}")
    return _vector(name, a, positive=positive).reshape(a.shape)


def _shared(a: np.ndarray) -> np.ndarray:
    """Per-robot rows that are all equal, as the one shared row."""
    return a[0].copy() if a.ndim == 2 and np.all(a == a[0]) else a


@dataclass(frozen=True, eq=False)
class InputLimits(Constraint):
    """Limits on the follower inputs and on their change per step (SPEC §3).

    Each limit is one row shared by every follower (the paper's), or one row per follower for a
    heterogeneous fleet: an array ``(n_followers, nu)`` (:meth:`per_robot` builds one from a speed
    and a rate per robot).

    Parameters
    ----------
    upper : array of float, (nu,) or (n_followers, nu)
        Upper bound of each input component (box), or the norm limit v_lim repeated (norm).
    rate : array of float, (nu,) or (n_followers, nu), optional
        Bound on ``|Δu|`` per step for each component (box: ``a_lim * Te``), or the norm limit;
        default the SPEC's 0.75 m/s (15 m/s² × 0.05 s) for every component of ``upper``.
    lower : array of float, (nu,) or (n_followers, nu), optional
        Lower bound of each component (box only; default ``-upper``).
    set : {"box", "norm"}
        ``"box"``: componentwise (the paper's); ``"norm"``: ``||u_i|| <= v_lim`` and
        ``||Δu_i|| <= rate`` per robot (second-order cones, matching the plant's saturation).
    """

    upper: tuple = (5.0, 5.0)
    rate: tuple | None = None
    lower: tuple | None = None
    set: str = "box"

    kind = "input-limits"
    linear_in = "inputs"
    needs = frozenset({"inputs"})

    def __post_init__(self) -> None:
        if self.set not in INPUT_SETS:
            raise InvalidInputError("input_set", f"must be one of {INPUT_SETS}, got {self.set!r}")
        upper = _limit_array("limits.v_lim", self.upper)
        rate = np.full(upper.shape[-1], DEFAULT_RATE) if self.rate is None else \
            _limit_array("limits.a_lim", self.rate, positive=True)
        lower = -upper if self.lower is None else _limit_array("limits.lower", self.lower)
        nu = upper.shape[-1]
        for name, v in (("limits.a_lim", rate), ("limits.lower", lower)):
            if v.shape[-1] != nu:
                raise InvalidInputError(name, f"needs {nu} entries per row (one per input component), "
                                              f"got {v.shape[-1]}")
        robots = {v.shape[0] for v in (upper, rate, lower) if v.ndim == 2}
        if len(robots) > 1:
            raise InvalidInputError("limits", f"per-robot limits need the same number of rows, got {sorted(robots)}")
        upper, rate, lower = _shared(upper), _shared(rate), _shared(lower)  # equal rows: the shared row
        robots = {v.shape[0] for v in (upper, rate, lower) if v.ndim == 2}
        lo_b, hi_b = np.broadcast_arrays(lower, upper)
        if np.any(lo_b >= hi_b):
            raise InvalidInputError("limits.v_lim", f"each lower bound must be below its upper bound "
                                                    f"({lower.tolist()} vs {upper.tolist()})")
        if self.set == "norm":
            same = all(np.all(v == v[..., :1]) for v in (upper, rate))
            if not (same and np.array_equal(lo_b, -hi_b)):
                raise InvalidInputError("input_set", "the norm input set needs one symmetric limit for all "
                                                     "components (per robot: one speed and one rate per row)")
            if nu != 2:
                raise InvalidInputError("input_set", "the norm input set is for planar (2-component) inputs")
        for label, v in (("upper", upper), ("rate", rate), ("lower", lower)):
            v.flags.writeable = False
            object.__setattr__(self, label, v)
        per_robot = bool(robots)
        symmetric = bool(np.array_equal(lo_b, -hi_b))
        object.__setattr__(self, "_robots", robots.pop() if robots else None)
        object.__setattr__(self, "_symmetric", symmetric)
        object.__setattr__(self, "_uniform", symmetric and not per_robot
                           and bool(np.all(upper == upper[0]) and np.all(rate == rate[0])))
        object.__setattr__(self, "_v", float(upper.flat[0]))
        object.__setattr__(self, "_rho", float(rate.flat[0]))
        object.__setattr__(self, "_vmax", float(np.max(np.abs(np.concatenate([upper.ravel(), lower.ravel()])))))
        object.__setattr__(self, "_rmax", float(np.max(rate)))

    @classmethod
    def uniform(cls, v_lim: float, rate_limit: float, input_set: str = "box", n_inputs: int = 2) -> InputLimits:
        """The paper's limits: ``|u| <= v_lim`` and ``|Δu| <= rate_limit`` (= a_lim Te) for every
        component (box) or per robot (norm)."""
        v = _positive_scalar("limits.v_lim", v_lim)
        rho = _positive_scalar("limits.a_lim", rate_limit)
        return cls(upper=(v,) * n_inputs, rate=(rho,) * n_inputs, set=input_set)

    @classmethod
    def per_robot(cls, v_lim, rate_limit, input_set: str = "box", n_inputs: int = 2) -> InputLimits:
        """A heterogeneous fleet's limits: follower ``i`` (in the order of the positions, leader
        excluded) has ``|u| <= v_lim[i]`` and ``|Δu| <= rate_limit[i]`` (= its a_lim times Te), for
        every component (box) or as norms (norm). A scalar is shared by every follower."""
        v = np.atleast_1d(np.asarray(_limit_array("limits.v_lim", np.atleast_1d(v_lim), positive=True)))
        rho = np.atleast_1d(np.asarray(_limit_array("limits.a_lim", np.atleast_1d(rate_limit), positive=True)))
        if v.size > 1 and rho.size > 1 and v.size != rho.size:
            raise InvalidInputError("limits.a_lim", f"needs one rate per follower ({v.size}), got {rho.size}")
        v, rho = np.broadcast_arrays(v, rho)
        return cls(upper=np.repeat(v[:, None], n_inputs, axis=1), rate=np.repeat(rho[:, None], n_inputs, axis=1),
                   set=input_set)

    @property
    def n_robots(self) -> int | None:
        """The number of followers the per-robot rows are for (None: one row shared by all)."""
        return self._robots

    def rows(self, n_followers: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(lower, upper, rate)``, one row per follower ``(n_followers, nu)``."""
        shape = (n_followers, self.upper.shape[-1])
        return tuple(np.broadcast_to(v, shape).copy() for v in (self.lower, self.upper, self.rate))

    @property
    def symmetric(self) -> bool:
        """Whether every lower limit is the negative of its upper limit (the paper's box)."""
        return self._symmetric

    @property
    def uniform_limits(self) -> bool:
        """Symmetric, with one value for all components (the paper's form)."""
        return self._uniform

    @property
    def v_lim(self) -> float:
        """The largest magnitude bound over the components."""
        return self._vmax

    @property
    def rate_limit(self) -> float:
        """The largest rate bound over the components."""
        return self._rmax

    def structure_key(self) -> tuple:
        return ("input-limits", self.set, self.upper.shape[-1], self._robots)

    def describe(self) -> str:
        return f"input limits ({self.set}{', per robot' if self._robots else ''})"

    def check(self, problem) -> None:
        if self.upper.shape[-1] != problem.n_inputs:
            raise InvalidInputError("limits", f"give one limit per input component ({problem.n_inputs}), "
                                              f"got {self.upper.shape[-1]}")
        if self._robots is not None and self._robots != problem.n_followers:
            raise InvalidInputError("limits", f"per-robot limits need one row per follower ({problem.n_followers}), "
                                              f"got {self._robots}")

    def tiled(self, problem) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(lower, upper, rate)`` per entry of z (n,), read-only (kept per problem shape)."""
        F = problem.n_followers
        reps = problem.n_vars // (F * self.upper.shape[-1])
        cache = self.__dict__.setdefault("_tiled", {})
        key = (F, reps)
        if key not in cache:
            if len(cache) > 8:
                cache.clear()
            arrays = tuple(np.tile(v.reshape(-1), reps) for v in self.rows(F))
            for a in arrays:
                a.flags.writeable = False
            cache[key] = arrays
        return cache[key]

    def cone_limits(self, problem) -> tuple[np.ndarray, np.ndarray]:
        """The norm set's ``(v_lim, rate)`` per input pair of z (one per robot and step)."""
        _, hi, rho = self.tiled(problem)
        return hi[0::2], rho[0::2]

    def within(self, problem, z: np.ndarray, rtol: float = 1e-6, atol: float = 1e-12) -> bool:
        """Whether z meets these limits to a tolerance relative to each limit: an entry may exceed
        its bound ``b`` by ``atol + rtol |b|`` (so that limits of 1e-12 are judged at their own
        scale, and the usual ones at 1e-6 relative)."""
        z = np.asarray(z, dtype=float).reshape(-1)
        inc = input_increments(problem, z)
        if self.set == "box" and self._uniform:
            v, rho = self._v, self._rho
            return bool(np.abs(z).max(initial=0.0) - v <= atol + rtol * v
                        and np.abs(inc).max(initial=0.0) - rho <= atol + rtol * rho)
        if self.set == "box":
            lo, hi, rho = self.tiled(problem)
            return bool(np.all(z - hi <= atol + rtol * np.abs(hi)) and np.all(lo - z <= atol + rtol * np.abs(lo))
                        and np.all(np.abs(inc) - rho <= atol + rtol * rho))
        v, rho = self.cone_limits(problem)
        return bool(np.all(np.hypot(z[0::2], z[1::2]) - v <= atol + rtol * v)
                    and np.all(np.hypot(inc[0::2], inc[1::2]) - rho <= atol + rtol * rho))

    def violation(self, problem, z: np.ndarray, increments: np.ndarray | None = None) -> float:
        """Largest violation (0 when feasible); ``increments`` (Δu, flat) are computed when not given."""
        if increments is None:
            increments = input_increments(problem, z)
        if self.set == "box":
            if self._uniform:
                return float(max(0.0, np.abs(z).max() - self._v, np.abs(increments).max() - self._rho))
            lo, hi, rho = self.tiled(problem)
            return float(max(0.0, np.max(z - hi), np.max(lo - z), np.max(np.abs(increments) - rho)))
        v, rho = self.cone_limits(problem)
        size_u, size_du = np.hypot(z[0::2], z[1::2]), np.hypot(increments[0::2], increments[1::2])
        return float(max(0.0, np.max(size_u - v), np.max(size_du - rho)))

    def values(self, trajectory) -> np.ndarray:
        """Box rows ``lower - u``, ``u - upper`` and rate rows of the increments (or, for the norm set,
        ``||u_i|| - v_lim`` and ``||Δu_i|| - rate``), all ``<= 0`` when feasible.
        """
        problem = trajectory.problem
        z, inc = trajectory.inputs.reshape(-1), trajectory.increments.reshape(-1)
        if self.set == "box":
            lo, hi, rho = self.tiled(problem)
            return np.concatenate([z - hi, lo - z, inc - rho, -rho - inc])
        v, rho = self.cone_limits(problem)
        return np.concatenate([np.hypot(z[0::2], z[1::2]) - v, np.hypot(inc[0::2], inc[1::2]) - rho])

    def jacobian(self, trajectory) -> TermJacobian:
        """Derivative of ``values`` with respect to the inputs."""
        problem = trajectory.problem
        n = problem.n_vars
        D = problem.increment_matrix
        if self.set == "box":
            I = sp.eye(n, format="csr")
            return TermJacobian(inputs=sp.vstack([I, -I, D, -D], format="csr"))
        z, inc = trajectory.inputs.reshape(-1), trajectory.increments.reshape(-1)
        rows = []
        for vec, M in ((z, sp.eye(n, format="csr")), (inc, D)):
            pairs = vec.reshape(-1, 2)
            unit = pairs / np.maximum(np.linalg.norm(pairs, axis=1, keepdims=True), 1e-300)
            S = sp.csr_matrix((unit.ravel(), (np.repeat(np.arange(len(pairs)), 2), np.arange(2 * len(pairs)))),
                              shape=(len(pairs), 2 * len(pairs)))
            rows.append(S @ M)
        return TermJacobian(inputs=sp.vstack(rows, format="csr"))


def _positive_scalar(name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InvalidInputError(name, f"must be a number, got {value!r}") from None
    if isinstance(value, bool) or not np.isfinite(v) or v <= 0:
        raise InvalidInputError(name, f"must be positive and finite, got {value!r}")
    return v


@dataclass(frozen=True, eq=False)
class LinearInputConstraint(Constraint):
    """``lower <= A z <= upper`` on the stacked inputs z (``(Nc, F, nu)`` flattened time-major).

    Parameters
    ----------
    matrix : array (m, n)
    upper : array (m,), optional (default +inf)
    lower : array (m,), optional (default -inf)
    name : str
    """

    matrix: np.ndarray = None  # type: ignore[assignment]
    upper: np.ndarray | None = None
    lower: np.ndarray | None = None
    name: str = "linear"

    kind = "linear"
    linear_in = "inputs"
    needs = frozenset({"inputs"})

    def __post_init__(self) -> None:
        A = np.asarray(self.matrix, dtype=float)
        if A.ndim != 2 or not np.all(np.isfinite(A)):
            raise InvalidInputError(f"{self.name}.matrix", "must be a finite 2-D array")
        m = len(A)
        upper = np.full(m, np.inf) if self.upper is None else np.asarray(self.upper, float).reshape(-1)
        lower = np.full(m, -np.inf) if self.lower is None else np.asarray(self.lower, float).reshape(-1)
        if upper.size != m or lower.size != m or np.any(np.isnan(upper)) or np.any(np.isnan(lower)):
            raise InvalidInputError(f"{self.name}.upper", f"needs {m} bounds (no NaN)")
        if np.any(lower > upper):
            raise InvalidInputError(f"{self.name}.lower", "a lower bound exceeds its upper bound")
        object.__setattr__(self, "matrix", A)
        object.__setattr__(self, "upper", upper)
        object.__setattr__(self, "lower", lower)

    def describe(self) -> str:
        return f"linear constraint {self.name!r}"

    def structure_key(self) -> tuple:
        return ("linear", self.matrix.shape)

    def check(self, problem) -> None:
        if self.matrix.shape[1] != problem.n_vars:
            raise InvalidInputError(f"{self.name}.matrix",
                                    f"needs {problem.n_vars} columns, got {self.matrix.shape[1]}")

    def rows(self, problem):
        """``(A, lower, upper)`` in the inputs."""
        return self.matrix, self.lower, self.upper

    def values(self, trajectory) -> np.ndarray:
        Az = self.matrix @ trajectory.inputs.reshape(-1)
        return _two_sided(Az, self.lower, self.upper)

    def jacobian(self, trajectory) -> TermJacobian:
        return TermJacobian(inputs=_two_sided_jacobian(sp.csr_matrix(self.matrix), self.lower, self.upper))


def _two_sided(values, lower, upper):
    up, lo = np.isfinite(upper), np.isfinite(lower)
    return np.concatenate([values[up] - upper[up], lower[lo] - values[lo]])


def _two_sided_jacobian(M: sp.csr_matrix, lower, upper):
    up, lo = np.isfinite(upper), np.isfinite(lower)
    return sp.vstack([M[np.flatnonzero(up)], -M[np.flatnonzero(lo)]], format="csr")


@dataclass(frozen=True, eq=False)
class LinearPositionConstraint(Constraint):
    """``lower <= A vec(P) <= upper`` on the predicted positions ``P`` (``(Np, N, 2)`` flattened
    ``(k, i, d)``, k = 1..Np); linear in the inputs when the model is affine.

    Subclasses may build ``A`` from the problem's shape by overriding ``rows``.
    """

    matrix: np.ndarray | None = None
    upper: np.ndarray | None = None
    lower: np.ndarray | None = None
    name: str = "linear-position"

    kind = "linear-position"
    linear_in = "positions"
    needs = frozenset({"positions"})

    def describe(self) -> str:
        return f"position constraint {self.name!r}"

    def rows(self, problem):
        """``(A, lower, upper)`` with A of shape ``(m, Np*N*2)``."""
        A = np.asarray(self.matrix, dtype=float)
        m = len(A)
        upper = np.full(m, np.inf) if self.upper is None else np.asarray(self.upper, float).reshape(-1)
        lower = np.full(m, -np.inf) if self.lower is None else np.asarray(self.lower, float).reshape(-1)
        return sp.csr_matrix(A), lower, upper

    def check(self, problem) -> None:
        A, lower, upper = self.rows(problem)
        width = problem.prediction_horizon * problem.n_robots * 2
        if A.shape[1] != width:
            raise InvalidInputError(f"{self.name}.matrix", f"needs {width} columns (Np*N*2), got {A.shape[1]}")
        if lower.size != A.shape[0] or upper.size != A.shape[0]:
            raise InvalidInputError(f"{self.name}.upper", f"needs {A.shape[0]} bounds")

    def structure_key(self) -> tuple:
        return (self.kind, id(self))

    def values(self, trajectory) -> np.ndarray:
        A, lower, upper = self.rows(trajectory.problem)
        return _two_sided(A @ trajectory.positions.reshape(-1), lower, upper)

    def jacobian(self, trajectory) -> TermJacobian:
        A, lower, upper = self.rows(trajectory.problem)
        return TermJacobian(positions=_two_sided_jacobian(sp.csr_matrix(A), lower, upper))

    def casadi_values(self, sym, params):
        import casadi as ca

        A, lower, upper = self.rows(sym.problem)
        up, lo = np.isfinite(upper), np.isfinite(lower)
        Ap = ca.DM(sp.csc_matrix(A))
        v = ca.mtimes(Ap, sym.positions)
        return ca.vertcat(v[np.flatnonzero(up).tolist()] - ca.DM(upper[up]),
                          ca.DM(lower[lo]) - v[np.flatnonzero(lo).tolist()])


@dataclass(frozen=True, eq=False)
class BearingCone(LinearPositionConstraint):
    """Keep the direction of edges ``x_e = p_j - p_i`` within ``half_angle_deg`` of a desired
    bearing b_e, at the prediction steps ``steps`` (1-based; default all): two half-planes per
    edge and step, ``n1ᵀ x_e >= 0`` and ``n2ᵀ x_e >= 0`` with n1, n2 the inner normals of the cone's
    sides. Linear in the positions (orientation constraints in the spirit of the paper's [6]).

    Parameters
    ----------
    edges : sequence of (i, j)
    bearings : array (m, 2), optional; or angles_deg : sequence of float
    half_angle_deg : float in (0, 90)
    steps : sequence of int, optional
    """

    edges: tuple = ()
    bearings: np.ndarray | None = None
    angles_deg: tuple | None = None
    half_angle_deg: float = 20.0
    steps: tuple | None = None

    kind = "bearing-cone"

    def __post_init__(self) -> None:
        from .terms import edge_pairs

        edges = edge_pairs("bearing-cone.edges", self.edges)
        if not edges:
            raise InvalidInputError("bearing-cone.edges", "at least one edge is required")
        if self.bearings is None:
            if self.angles_deg is None:
                raise InvalidInputError("bearing-cone.bearings", "give bearings or angles_deg")
            ang = np.deg2rad(np.asarray(self.angles_deg, dtype=float).reshape(-1))
            b = np.column_stack([np.cos(ang), np.sin(ang)])
        else:
            b = np.asarray(self.bearings, dtype=float).reshape(-1, 2)
        if len(b) != len(edges) or not np.all(np.isfinite(b)) or np.any(np.linalg.norm(b, axis=1) <= 0):
            raise InvalidInputError("bearing-cone.bearings", f"needs one non-zero direction per edge ({len(edges)})")
        beta = float(self.half_angle_deg)
        if not 0 < beta < 90:
            raise InvalidInputError("bearing-cone.half_angle_deg", f"must be in (0, 90), got {self.half_angle_deg!r}")
        object.__setattr__(self, "edges", edges)
        object.__setattr__(self, "bearings", b / np.linalg.norm(b, axis=1, keepdims=True))
        object.__setattr__(self, "name", "bearing-cone")

    @classmethod
    def from_formation(cls, formation, edges=None, half_angle_deg: float = 20.0, steps=None) -> BearingCone:
        """Cones about the bearings of ``edges`` (default: those from the leader) in the formation."""
        edges = tuple(edges) if edges is not None else tuple(e for e in formation.graph.edges if 0 in e)
        P = formation.positions
        return cls(edges=edges, bearings=np.array([P[b] - P[a] for a, b in edges]), half_angle_deg=half_angle_deg,
                   steps=None if steps is None else tuple(steps))

    def structure_key(self) -> tuple:
        return ("bearing-cone", self.edges, self.steps)

    def check(self, problem) -> None:
        _check_edges(problem, self.edges, "bearing-cone.edges")
        if self.steps is not None and not all(1 <= int(k) <= problem.prediction_horizon for k in self.steps):
            raise InvalidInputError("bearing-cone.steps", f"steps must lie in 1..{problem.prediction_horizon}")

    def normals(self) -> np.ndarray:
        """Inner normals ``(m, 2, 2)`` of each cone's two sides."""
        beta = np.deg2rad(self.half_angle_deg)
        out = np.empty((len(self.edges), 2, 2))
        for e, b in enumerate(self.bearings):
            ang = np.arctan2(b[1], b[0])
            right, left = ang - beta, ang + beta
            out[e, 0] = [-np.sin(right), np.cos(right)]  # left of the right side
            out[e, 1] = [np.sin(left), -np.cos(left)]  # right of the left side
        return out

    def rows(self, problem):
        N, Np = problem.n_robots, problem.prediction_horizon
        steps = range(1, Np + 1) if self.steps is None else sorted(int(k) for k in self.steps)
        tail, head = _edge_columns(N, Np, self.edges)
        normals = self.normals()
        r, c, v = [], [], []
        row = 0
        for k in steps:
            for e in range(len(self.edges)):
                for side in range(2):
                    for d in range(2):
                        # -(nᵀ x_e) <= 0
                        r += [row, row]
                        c += [int(head[k - 1, e, d]), int(tail[k - 1, e, d])]
                        v += [-normals[e, side, d], normals[e, side, d]]
                    row += 1
        A = sp.csr_matrix((v, (r, c)), shape=(row, Np * N * 2))
        return A, np.full(row, -np.inf), np.zeros(row)


@dataclass(frozen=True, eq=False)
class NonlinearConstraint(Constraint):
    """``function(trajectory) <= 0`` with its Jacobian, linearized inside the trust region at each
    SCP step.

    Parameters
    ----------
    value_function : callable
        ``value_function(trajectory) -> g`` (1-D).
    jacobian_function : callable
        ``jacobian_function(trajectory) -> TermJacobian`` (or a dict of parts).
    name : str
    casadi_function : callable, optional
        ``casadi_function(sym) -> expression`` for IPOPT (else a callback is used).
    """

    value_function: Callable = None  # type: ignore[assignment]
    jacobian_function: Callable = None  # type: ignore[assignment]
    name: str = "nonlinear"
    casadi_function: Callable | None = None
    needs: frozenset = field(default=frozenset({"positions", "states", "inputs"}))

    kind = "nonlinear"
    linear_in = None

    def __post_init__(self) -> None:
        if not callable(self.value_function) or not callable(self.jacobian_function):
            raise InvalidInputError(self.name, "a nonlinear constraint needs callable values and jacobian")

    def describe(self) -> str:
        return f"nonlinear constraint {self.name!r}"

    def values(self, trajectory) -> np.ndarray:
        return np.asarray(self.value_function(trajectory), dtype=float).reshape(-1)

    def jacobian(self, trajectory) -> TermJacobian:
        out = self.jacobian_function(trajectory)
        return TermJacobian(**out) if isinstance(out, dict) else out

    def casadi_values(self, sym, params):
        return None if self.casadi_function is None else self.casadi_function(sym)


@dataclass(frozen=True, eq=False)
class MinimumDistance(Constraint):
    """``||p_j(k) - p_i(k)|| >= distance`` for the given pairs (default: every pair) at every
    prediction step, as ``distance² - ||x||² <= 0`` (nonconvex: linearized per SCP step).

    Parameters
    ----------
    distance : float
        Minimum separation in metres.
    pairs : sequence of (i, j), optional
    """

    distance: float = 0.5
    pairs: tuple | None = None

    kind = "minimum-distance"
    linear_in = None
    needs = frozenset({"positions"})

    def __post_init__(self) -> None:
        object.__setattr__(self, "distance", _positive_scalar("minimum-distance.distance", self.distance))
        if self.pairs is not None:
            object.__setattr__(self, "pairs", tuple((int(a), int(b)) for a, b in self.pairs))

    def _pairs(self, N: int) -> tuple:
        if self.pairs is not None:
            return self.pairs
        return tuple((i, j) for i in range(N) for j in range(i + 1, N))

    def check(self, problem) -> None:
        _check_edges(problem, self._pairs(problem.n_robots), "minimum-distance.pairs")

    def structure_key(self) -> tuple:
        return ("minimum-distance", self.pairs)

    def parameters(self) -> np.ndarray:
        return np.array([self.distance**2])

    def values(self, trajectory) -> np.ndarray:
        X = _edge_vectors(trajectory, self._pairs(trajectory.problem.n_robots))
        return (self.distance**2 - np.einsum("ked,ked->ke", X, X)).reshape(-1)

    def jacobian(self, trajectory) -> TermJacobian:
        from .terms import DistanceTracking

        pairs = self._pairs(trajectory.problem.n_robots)
        helper = DistanceTracking(edges=pairs, distances=np.ones(len(pairs)))
        return helper.jacobian(trajectory)  # the same derivative as d(d² - ||x||²)

    def casadi_values(self, sym, params):
        pairs = self._pairs(sym.n_robots)
        tail, head = _edge_columns(sym.n_robots, sym.prediction_horizon, pairs)
        X = sym.positions[head.reshape(-1).tolist()] - sym.positions[tail.reshape(-1).tolist()]
        return params[0] - (X[0::2] ** 2 + X[1::2] ** 2)


@dataclass(frozen=True, eq=False)
class KeepOut(Constraint):
    """``||p_i(k) - centre|| >= radius`` for the followers (default: all) at every prediction step:
    a round obstacle, as ``radius² - ||p_i - c||² <= 0`` (nonconvex: linearized per SCP step).

    ``centre`` is a point of frame R, the frame of the problem's positions. An obstacle fixed in
    the world moves in frame R from sample to sample: build the constraint each sample from
    ``context.to_frame(world_centre)`` in a closed-loop builder (see the extending guide).

    Parameters
    ----------
    centre : (float, float)
        The obstacle's centre (m, frame R).
    radius : float
        The distance each follower keeps from it (m): the obstacle's radius plus the robot's.
    robots : sequence of int, optional
        The robots kept out (1..N-1; default every follower).
    """

    centre: tuple = (0.0, 0.0)
    radius: float = 0.5
    robots: tuple | None = None

    kind = "keep-out"
    linear_in = None
    needs = frozenset({"positions"})

    def __post_init__(self) -> None:
        object.__setattr__(self, "centre", tuple(_vector("keep-out.centre", self.centre, 2).tolist()))
        object.__setattr__(self, "radius", _positive_scalar("keep-out.radius", self.radius))
        if self.robots is not None:
            robots = _vector("keep-out.robots", self.robots)
            if robots.size == 0 or np.any(robots != np.round(robots)):
                raise InvalidInputError("keep-out.robots", f"must be robot indices, got {self.robots!r}")
            object.__setattr__(self, "robots", tuple(int(i) for i in robots))

    def _robots(self, N: int) -> tuple:
        return tuple(range(1, N)) if self.robots is None else self.robots

    def check(self, problem) -> None:
        bad = [i for i in self._robots(problem.n_robots) if not 1 <= i < problem.n_robots]
        if bad:
            raise InvalidInputError("keep-out.robots", f"followers are 1..{problem.n_robots - 1}, got {bad[0]}")

    def describe(self) -> str:
        return f"keep-out zone of radius {self.radius:g} m"

    def structure_key(self) -> tuple:
        return ("keep-out", self.robots)

    def parameters(self) -> np.ndarray:
        return np.array([self.radius**2, *self.centre])

    def _columns(self, N: int, Np: int) -> np.ndarray:
        """Column of x(k, i) in the flat positions ``(k, i, d)``; y is the next."""
        robots = np.array(self._robots(N))
        return ((np.arange(Np)[:, None] * N + robots[None, :]) * 2).reshape(-1)

    def values(self, trajectory) -> np.ndarray:
        P = trajectory.positions[:, list(self._robots(trajectory.problem.n_robots))]  # (Np, m, 2)
        X = P - np.asarray(self.centre)
        return (self.radius**2 - np.einsum("kmd,kmd->km", X, X)).reshape(-1)

    def jacobian(self, trajectory) -> TermJacobian:
        p = trajectory.problem
        N, Np = p.n_robots, p.prediction_horizon
        X = (trajectory.positions[:, list(self._robots(N))] - np.asarray(self.centre)).reshape(-1, 2)
        cols = self._columns(N, Np)
        rows = np.arange(len(cols))
        J = sp.csr_matrix((-2.0 * X.reshape(-1), (np.repeat(rows, 2), np.column_stack([cols, cols + 1]).reshape(-1))),
                          shape=(len(cols), Np * N * 2))
        return TermJacobian(positions=J)

    def casadi_values(self, sym, params):
        cols = self._columns(sym.n_robots, sym.prediction_horizon)
        x = sym.positions[cols.tolist()] - params[1]
        y = sym.positions[(cols + 1).tolist()] - params[2]
        return params[0] - (x**2 + y**2)


CONSTRAINTS: Registry = Registry("constraint")
"""Constraints by name (configuration files build them with ``kind = NAME``)."""
for _cls in (InputLimits, LinearInputConstraint, LinearPositionConstraint, BearingCone, NonlinearConstraint,
             MinimumDistance, KeepOut):
    CONSTRAINTS.register(_cls.kind, _cls)
