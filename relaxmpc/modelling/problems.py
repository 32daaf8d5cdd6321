"""MPC problems built from parts: a prediction model, cost terms and constraints, in frame R over
the follower inputs (SPEC §3).

:class:`~relaxmpc.MPCProblem` holds the measured data (positions, previous inputs, the leader's predicted
inputs), the horizons and the parts, and evaluates the objective ``J = Σ_terms`` of any input
sequence, its gradient, the constraint violation and a feasibility repair. Every method reads the
problem through these parts; :class:`~relaxmpc.DistanceMPC`, :class:`~relaxmpc.CentroidMPC` and
:class:`~relaxmpc.AbsoluteMPC` are
named constructors of the paper's problems (tracking term + input-rate term + input limits):

    J = Σ_{k=1..Np} q ||yd - y(k)||²  +  Σ_{k=0..Nc-1} r ||Δu_F(k)||²           (SPEC §3)

Decision variables: ``U_F`` of shape ``(Nc, F, nu)`` (F = N - 1 followers), flattened time-major
into ``z``; inputs are held beyond Nc.
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass, field
from functools import cached_property, lru_cache

import numpy as np
import scipy.sparse as sp

from ..checks import array as _array
from ..checks import positive as _positive
from ..errors import InvalidInputError, UnsupportedProblemError
from .constraints import INPUT_SETS, Constraint, InputLimits
from .formation import Formation, Graph
from .models import Model, SingleIntegrator, Trajectory, applied_index, hold_matrix, integrator_sensitivity
from .template import DEFAULTS
from .terms import (
    AbsoluteTracking,
    CentroidTracking,
    CostTerm,
    DistanceTracking,
    InputRate,
    LeastSquaresCost,
    SmoothCost,
    TermJacobian,
)

EVALUATION_METHODS = ("objective", "gradient", "predict", "constraint_violation", "residual_blocks")


class RigidityWarning(UserWarning):
    """The formation graph is not infinitesimally rigid: the formation is not locally unique."""


@lru_cache(maxsize=1024)
def _formation_report(n_robots: int, edges: tuple, distances: tuple, positions: tuple | None = None):
    """(error, warning) messages of the realizability and rigidity checks, once per formation."""
    formation = Formation(Graph(n_robots, edges), np.array(distances),
                          None if positions is None else np.array(positions).reshape(n_robots, 2))
    realizable = formation.check_realizable()
    if not realizable.ok:
        if realizable.details.get("undecided"):
            return None, (f"{realizable.message} (give the formation's positions to skip the search)", "realizable")
        return realizable.message, None
    rigid = formation.check_rigid(realizable.details["positions"])
    if rigid.ok:
        return None, None
    complete = len(edges) == n_robots * (n_robots - 1) // 2
    if not complete and positions is None and rigid.details.get("rank") is not None:
        from .formation import generically_rigid

        if generically_rigid(formation.graph):  # the distances fix no realization: judge the graph
            return None, None
    return None, (rigid.message, "rigid")


def check_formation(n_robots: int, edges: tuple, distances: tuple, require_rigid: bool = False,
                    positions: np.ndarray | None = None) -> None:
    """Realizability is required; rigidity gives a :class:`~relaxmpc.RigidityWarning`, or an error when
    ``require_rigid`` (results are cached per formation, so the closed loop checks once).

    ``positions``, a realization the caller knows (a formation built from positions), makes the
    checks immediate. Without it, a non-complete graph is judged rigid when it is generically rigid
    (the distances alone fix no realization); a complete graph by its unique realization (a
    collinear one is degenerate)."""
    key = None if positions is None else tuple(np.asarray(positions, dtype=float).ravel().tolist())
    unrealizable, warning = _formation_report(n_robots, edges, distances, key)
    if unrealizable:
        raise InvalidInputError("desired_distances", unrealizable)
    if warning:
        message, what = warning
        if what == "rigid" and require_rigid:
            raise InvalidInputError("edges", message)
        warnings.warn(message, RigidityWarning, stacklevel=4)


@lru_cache(maxsize=128)
def _increment_matrix(Nc: int, width: int) -> sp.csr_matrix:
    D = sp.csr_matrix(sp.kron(sp.eye(Nc) - sp.eye(Nc, k=-1), sp.eye(width)))
    D.sort_indices()
    D.data.flags.writeable = False
    return D


@lru_cache(maxsize=128)
def _follower_rows(N: int, Np: int, nx: int) -> sp.csr_matrix:
    """Maps follower position rows ``(k, f, d)`` of a state vector with nx states per robot into the
    all-robot position layout ``(k, i, d)`` (i = f + 1)."""
    F = N - 1
    k = np.arange(Np)[:, None, None]
    f = np.arange(F)[None, :, None]
    d = np.arange(2)[None, None, :]
    rows = ((k * N + f + 1) * 2 + d).ravel()
    cols = ((k * F + f) * nx + d).ravel()
    return sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(Np * N * 2, Np * F * nx))


@dataclass(frozen=True, eq=False)
class MPCProblem:
    """An MPC problem: data, a prediction model, cost terms and constraints (frame R).

    Parameters
    ----------
    positions : array (N, 2)
        Current positions in frame R, row 0 the leader (metres).
    previous_inputs : array (N, nu)
        Inputs applied at t - 1 (the leader's row is not used).
    leader_inputs : array (Np, 2)
        The leader's predicted velocity inputs over the horizon (m/s, frame R).
    prediction_horizon : int
        Np, the prediction horizon (steps).
    control_horizon : int
        Nc <= Np, the control horizon (steps); inputs are held beyond Nc.
    sample_time : float
        Te in seconds.
    costs : sequence of CostTerm
        The objective is the sum of their values.
    constraints : sequence of Constraint
        At most one :class:`~relaxmpc.modelling.constraints.InputLimits` among them.
    model : Model
        The followers' prediction model (default: :class:`~relaxmpc.modelling.models.SingleIntegrator`).
    initial_guess : array (Nc, F, nu), optional
        Start for iterative methods.
    follower_states : array (F, nx), optional
        The followers' full states when the model has more than positions (e.g. headings).
    drift : array (N, 2), optional
        A constant velocity added to every robot's predicted motion (m/s, frame R): a disturbance
        estimate; the leader's row corrects its predicted positions.
    """

    positions: np.ndarray
    previous_inputs: np.ndarray
    leader_inputs: np.ndarray
    prediction_horizon: int = DEFAULTS.prediction_horizon
    control_horizon: int = DEFAULTS.control_horizon
    sample_time: float = DEFAULTS.sample_time
    costs: tuple = ()
    constraints: tuple = ()
    model: Model = field(default_factory=SingleIntegrator)
    initial_guess: np.ndarray | None = None
    follower_states: np.ndarray | None = None
    drift: np.ndarray | None = None

    kind = "custom"

    def __post_init__(self) -> None:
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass)
        if not isinstance(self.model, Model):
            raise InvalidInputError("model", f"must be a relaxmpc Model, got {type(self.model).__name__}")
        Np = _positive("horizon.prediction", self.prediction_horizon, integer=True)
        Nc = _positive("horizon.control", self.control_horizon, integer=True)
        if Nc > Np:
            raise InvalidInputError("horizon.control", f"Nc = {Nc} exceeds Np = {Np}")
        set_("prediction_horizon", Np)
        set_("control_horizon", Nc)
        set_("sample_time", _positive("sample_time", self.sample_time))
        p = _array("positions", self.positions, (None, 2))
        if len(p) < 2:
            raise InvalidInputError("positions", "needs a leader and at least one follower")
        set_("positions", p)
        N, nu = len(p), self.model.input_dim
        from ..limits import check_problem_size

        check_problem_size(N, Np, Nc, nu, self.model.state_dim)
        self._build_parts()
        set_("previous_inputs", _array("previous_inputs", self.previous_inputs, (N, nu)))
        set_("leader_inputs", _array("leader_inputs", self.leader_inputs, (Np, 2)))
        if self.drift is not None:
            set_("drift", _array("drift", self.drift, (N, 2)))
        if self.follower_states is not None:
            set_("follower_states", _array("follower_states", self.follower_states, (N - 1, self.model.state_dim)))
        if self.initial_guess is not None:
            set_("initial_guess", _array("initial_guess", self.initial_guess, (Nc, N - 1, nu)))
        costs, constraints = tuple(self.costs), tuple(self.constraints)
        if not costs:
            raise InvalidInputError("costs", "a problem needs at least one cost term")
        for index, term in enumerate(costs):
            if not isinstance(term, CostTerm):
                raise InvalidInputError(f"costs[{index}]", f"must be a CostTerm, got {type(term).__name__}")
            term.check(self)
        limits = [c for c in constraints if isinstance(c, InputLimits)]
        if len(limits) > 1:
            raise InvalidInputError("constraints", "give at most one InputLimits")
        for index, con in enumerate(constraints):
            if not isinstance(con, Constraint):
                raise InvalidInputError(f"constraints[{index}]", f"must be a Constraint, got {type(con).__name__}")
            con.check(self)
        set_("costs", costs)
        set_("constraints", constraints)
        set_("_limits", limits[0] if limits else None)
        self.initial_states  # noqa: B018 (validates follower_states against the model)
        self._check_previous_inputs()
        self._check_objective()

    def _check_objective(self) -> None:
        """The data must give a finite J (magnitudes like 1e308 overflow): checked at the default
        start, before any method runs."""
        from ..errors import RelaxmpcError

        try:
            J0 = self.objective(self.default_guess())
        except RelaxmpcError:
            raise
        except (FloatingPointError, OverflowError):
            J0 = np.inf
        except Exception as exc:  # a user term that fails on the problem's own data
            raise InvalidInputError("costs", f"evaluating the objective failed: {type(exc).__name__}: {exc}"[:200]) \
                from None
        if not np.isfinite(J0):
            raise InvalidInputError("positions", "the objective is not finite for these data (magnitudes too large?)")

    def _build_parts(self) -> None:
        """Hook for the named constructors: fill ``costs`` and ``constraints``."""

    def _check_previous_inputs(self) -> None:
        # Δu_F(0) = u_F(0) - u_F(t-1) must fit the rate limit with u_F(0) in the input set:
        # possible iff u_F(t-1) lies within the input set grown by the rate limit
        lim = self._limits
        if lim is None:
            return
        prev = self.previous_inputs[1:]
        lower, upper, rate = lim.rows(len(prev))
        if lim.set == "box":
            slack = 1 + 1e-12
            bad = np.argwhere((prev > (upper + rate) * slack + 1e-300)
                              | (prev < lower - rate * slack - np.abs(lower) * 1e-12))
        else:
            bad = np.argwhere(np.linalg.norm(prev, axis=1) > (upper[:, 0] + rate[:, 0]) * (1 + 1e-12))
        if bad.size:
            i = int(bad[0][0]) + 1
            raise InvalidInputError(
                f"previous_inputs[{i}]",
                f"{self.previous_inputs[i].tolist()} lies more than the rate limit outside the {lim.set} input set: "
                "the first rate constraint is infeasible")

    # ------------------------------------------------------------------ sizes
    @cached_property
    def n_robots(self) -> int:
        return len(self.positions)

    @cached_property
    def n_followers(self) -> int:
        return self.n_robots - 1

    @cached_property
    def n_inputs(self) -> int:
        """nu: input components per robot."""
        return self.model.input_dim

    @cached_property
    def n_vars(self) -> int:
        return self.control_horizon * self.n_followers * self.n_inputs

    @cached_property
    def input_shape(self) -> tuple[int, int, int]:
        return (self.control_horizon, self.n_followers, self.n_inputs)

    @property
    def input_limits(self) -> InputLimits | None:
        """The problem's :class:`~relaxmpc.modelling.constraints.InputLimits`, if any."""
        return self._limits

    @property
    def input_set(self) -> str:
        """``"box"`` or ``"norm"``: the input limits' form (SPEC §3)."""
        return "box" if self._limits is None else self._limits.set

    @property
    def rate_limit(self) -> float:
        """Per-step bound on the input change (``a_lim * Te``), largest component."""
        return np.inf if self._limits is None else self._limits.rate_limit

    @property
    def extra_constraints_present(self) -> bool:
        """Whether the problem has constraints beyond its input limits."""
        return bool(self._other_constraints)

    @cached_property
    def _other_constraints(self) -> tuple:
        return tuple(c for c in self.constraints if not isinstance(c, InputLimits))

    # ------------------------------------------------------------------ prediction
    @cached_property
    def increment_matrix(self) -> sp.csr_matrix:
        """D (n x n) with ``D z - d0`` = Δu_F(0..Nc-1)."""
        return _increment_matrix(self.control_horizon, self.n_followers * self.n_inputs)

    @cached_property
    def increment_offset(self) -> np.ndarray:
        """d0: the previous follower inputs in the first block, zero elsewhere."""
        d0 = np.zeros(self.n_vars)
        d0[: self.n_followers * self.n_inputs] = self.previous_inputs[1:].ravel()
        d0.flags.writeable = False
        return d0

    @cached_property
    def hold(self) -> np.ndarray:
        """M (Np x Nc), see :func:`relaxmpc.modelling.models.hold_matrix`."""
        M = hold_matrix(self.prediction_horizon, self.control_horizon)
        M.flags.writeable = False
        return M

    @cached_property
    def leader_positions(self) -> np.ndarray:
        """The leader's predicted positions at k = 1..Np (Np, 2)."""
        velocity = self.leader_inputs if self.drift is None else self.leader_inputs + self.drift[0]
        out = self.positions[0] + self.sample_time * np.cumsum(velocity, axis=0)
        out.flags.writeable = False
        return out

    @cached_property
    def initial_states(self) -> np.ndarray:
        """The followers' states at t (F, nx)."""
        return self.model.initial_states(self.positions[1:], self.follower_states)

    def _applied(self, U: np.ndarray) -> np.ndarray:
        return U[applied_index(self.prediction_horizon, self.control_horizon)]

    def _flat(self, inputs) -> np.ndarray:
        try:
            z = np.asarray(inputs, dtype=float)
        except (TypeError, ValueError):
            raise InvalidInputError("inputs", "must be numeric") from None
        if z.size != self.n_vars:
            raise InvalidInputError("inputs", f"must have {self.input_shape} = {self.n_vars} entries, got {z.shape}")
        return z.reshape(-1)

    def increments(self, inputs) -> np.ndarray:
        """Δu_F(0..Nc-1), shape (Nc, F, nu)."""
        z = self._flat(inputs)
        return (self.increment_matrix @ z - self.increment_offset).reshape(self.input_shape)

    def predict(self, inputs) -> Trajectory:
        """The predicted :class:`~relaxmpc.modelling.models.Trajectory` for an input sequence."""
        z = self._flat(inputs)
        U = z.reshape(self.input_shape)
        drift = None if self.drift is None else self.drift[1:]
        states = self.model.predict(self.initial_states, self._applied(U), self.sample_time, drift)
        positions = np.empty((self.prediction_horizon, self.n_robots, 2))
        positions[:, 0] = self.leader_positions
        positions[:, 1:] = self.model.positions(states)
        inc = (self.increment_matrix @ z - self.increment_offset).reshape(self.input_shape)
        return Trajectory(U, inc, states, positions, self)

    def state_jacobian(self, trajectory: Trajectory) -> sp.csr_matrix:
        """``d vec(states) / dz`` (CSR)."""
        if isinstance(self.model, SingleIntegrator):
            return integrator_sensitivity(self.prediction_horizon, self.control_horizon, self.n_followers,
                                          self.sample_time)
        U = trajectory.inputs
        return self.model.state_sensitivity(self.initial_states, self._applied(U), trajectory.states,
                                            self.sample_time, self.control_horizon)

    def position_jacobian(self, trajectory: Trajectory) -> sp.csr_matrix:
        """``d vec(positions) / dz`` over every robot (CSR; the leader's rows are zero)."""
        if isinstance(self.model, SingleIntegrator):
            return _integrator_positions(self.n_robots, self.prediction_horizon, self.control_horizon,
                                         self.sample_time)
        E = _follower_rows(self.n_robots, self.prediction_horizon, self.model.state_dim)
        return sp.csr_matrix(E @ trajectory.state_jacobian())

    def chain(self, trajectory: Trajectory, jac: TermJacobian, dense: bool = False):
        """A :class:`~relaxmpc.modelling.terms.TermJacobian` as ``d / dz``: CSR, or with ``dense`` a
        NumPy array from one sparse-times-dense product per part (small problems: SciPy's per-call
        overhead then dominates; the single integrator's position Jacobian is kept dense per shape)."""
        if dense:
            def times(A, B):
                return np.asarray(A @ B) if sp.issparse(A) else np.asarray(A, dtype=float) @ B

            def positions():
                if isinstance(self.model, SingleIntegrator):
                    return _dense_integrator_positions(self.n_robots, self.prediction_horizon,
                                                       self.control_horizon, self.sample_time)
                return trajectory.position_jacobian().toarray()

            def states():
                return trajectory.state_jacobian().toarray()

            def own(A):
                return A.toarray() if sp.issparse(A) else np.asarray(A, dtype=float)
        else:
            def times(A, B):
                return sp.csr_matrix(A) @ B

            positions, states, own = trajectory.position_jacobian, trajectory.state_jacobian, sp.csr_matrix
        out = None
        if jac.positions is not None:
            out = times(jac.positions, positions())
        if jac.states is not None:
            part = times(jac.states, states())
            out = part if out is None else out + part
        if jac.inputs is not None:
            part = own(jac.inputs)
            out = part if out is None else out + part
        if out is None:
            raise InvalidInputError("jacobian", "a term returned an empty Jacobian")
        return np.asarray(out, dtype=float) if dense else sp.csr_matrix(out)

    # ------------------------------------------------------------------ objective
    def residual_blocks(self, trajectory: Trajectory, jacobians: bool = True) -> list:
        """``[(term, r, dr/dz), ...]`` for the least-squares terms (dr/dz None unless asked)."""
        out = []
        for term in self.costs:
            if isinstance(term, LeastSquaresCost):
                r = term.residuals(trajectory)
                out.append((term, r, self.chain(trajectory, term.jacobian(trajectory)) if jacobians else None))
        return out

    def objective(self, inputs) -> float:
        """J: the sum of the cost terms' values at an input sequence ``(Nc, F, nu)`` (or flat)."""
        z = self._flat(inputs)
        if not np.all(np.isfinite(z)):
            return np.nan
        trajectory = self.predict(z)
        return float(sum(term.value(trajectory) for term in self.costs))

    def gradient(self, inputs) -> np.ndarray:
        """dJ/dU, same shape as ``inputs``."""
        shape = np.shape(inputs)
        nonsmooth = self.nonsmooth_terms()
        if nonsmooth:
            raise UnsupportedProblemError("gradient", [f"{t.describe()} (nonsmooth: J has no gradient where a "
                                                       "residual is zero)" for t in nonsmooth])
        z = self._flat(inputs)
        trajectory = self.predict(z)
        g = np.zeros(self.n_vars)
        for term, r, J in self.residual_blocks(trajectory):
            g += 2.0 * term.weight * (J.T @ r)
        for term in self.costs:
            if isinstance(term, SmoothCost):
                g += self._smooth_gradient(trajectory, term)
        return g.reshape(shape)

    def _smooth_gradient(self, trajectory, term) -> np.ndarray:
        parts = term.gradient(trajectory)
        g = np.zeros(self.n_vars)
        if parts.positions is not None:
            g += trajectory.position_jacobian().T @ np.asarray(parts.positions, float)
        if parts.states is not None:
            g += trajectory.state_jacobian().T @ np.asarray(parts.states, float)
        if parts.inputs is not None:
            g += np.asarray(parts.inputs, float)
        return g

    # ------------------------------------------------------------------ constraints
    def constraint_violation(self, inputs) -> float:
        """Largest violation of the constraints (0 when feasible, inf for a non-finite point)."""
        z = self._flat(inputs)
        if not np.isfinite(z).all():
            return np.inf
        worst = 0.0 if self._limits is None else self._limits.violation(self, z)
        others = self._other_constraints
        if others:
            trajectory = self.predict(z)
            for con in others:
                values = con.values(trajectory)
                if values.size:
                    worst = max(worst, float(np.max(values)))
        return float(worst) if np.isfinite(worst) else np.inf

    def interior_point(self) -> np.ndarray:
        """A strictly feasible input sequence for the input limits: the previous inputs, brought
        inside and held.

        For the paper's symmetric limits: the previous inputs scaled by α, with ``|α u|`` <
        v_lim and ``(1-α)|u|`` < rate (per component for "box", per robot for "norm"), an
        interval that is not empty exactly when the problem is feasible (checked at
        construction). Per-robot norm limits scale each robot's previous input by its own α; other
        box limits put each component in the middle of ``[lower, upper] ∩ [u - rate, u + rate]``.
        Other constraints are not considered.
        """
        lim = self._limits
        prev = self.previous_inputs[1:]
        if lim is None:
            return np.repeat(prev[None], self.control_horizon, axis=0).reshape(-1)
        if lim.uniform_limits:
            v, rho = lim.upper[0], lim.rate[0]
            size = np.abs(prev) if lim.set == "box" else np.linalg.norm(prev, axis=1)
            size = np.maximum(size, 1e-300)
            low = float(np.max(np.maximum(0.0, 1.0 - rho / size)))
            high = float(np.min(np.minimum(1.0, v / size)))
            alpha = 0.5 * (low + high)
            return np.repeat((alpha * prev)[None], self.control_horizon, axis=0).reshape(-1)
        lower, upper, rate = lim.rows(len(prev))
        if lim.set == "norm":  # per robot: the same scaling, with each robot's own limits
            size = np.maximum(np.linalg.norm(prev, axis=1), 1e-300)
            low = np.maximum(0.0, 1.0 - rate[:, 0] / size)
            high = np.minimum(1.0, upper[:, 0] / size)
            scaled = (0.5 * (low + high))[:, None] * prev
            return np.repeat(scaled[None], self.control_horizon, axis=0).reshape(-1)
        lo = np.maximum(lower, prev - rate)
        hi = np.minimum(upper, prev + rate)
        return np.repeat((0.5 * (lo + hi))[None], self.control_horizon, axis=0).reshape(-1)

    def repair(self, z: np.ndarray) -> np.ndarray:
        """Pull a nearly feasible point inside the input limits.

        Returns ``z_c + θ (z - z_c)`` with z_c = ``interior_point`` and the largest θ in [0, 1]
        that satisfies every input and rate limit (closed form per box row or cone). Solvers stop a
        little outside active constraints (conic interior points by ~1e-7 on badly scaled
        problems); this moves them inside without a projection QP and leaves feasible points
        unchanged. A non-finite z gives z_c.
        """
        z = np.asarray(z, dtype=float).reshape(-1)
        lim = self._limits
        if lim is None:
            return z
        if not np.all(np.isfinite(z)):
            return self.interior_point()
        D, d0 = self.increment_matrix, self.increment_offset
        if lim.violation(self, z, D @ z - d0) == 0.0:
            return z
        zc = self.interior_point()
        d = z - zc
        theta = 1.0
        if lim.set == "box":
            lo, hi, rho = lim.tiled(self)
            for p, q, low, high in ((zc, d, lo, hi), (D @ zc - d0, D @ d, -rho, rho)):
                grow, shrink = q > 0, q < 0
                if np.any(grow):
                    theta = min(theta, float(np.min((high[grow] - p[grow]) / q[grow])))
                if np.any(shrink):
                    theta = min(theta, float(np.min((low[shrink] - p[shrink]) / q[shrink])))
        else:
            v, rho = lim.cone_limits(self)
            for p, q, limit in ((zc, d, v), (D @ zc - d0, D @ d, rho)):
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
        """The instance's initial guess, else the previous follower inputs held (Nc, F, nu)."""
        if self.initial_guess is not None:
            return np.array(self.initial_guess)
        return np.repeat(self.previous_inputs[1:][None], self.control_horizon, axis=0)

    def check_guess(self, guess, name: str = "initial_guess") -> np.ndarray:
        """A start for an iterative method, validated (size, numbers, finite) and flattened."""
        if isinstance(guess, np.ndarray) and guess.dtype == np.float64 and guess.size == self.n_vars:
            z = guess.reshape(-1).copy()
        else:
            try:
                raw = np.asarray(guess)
            except (TypeError, ValueError):
                raise InvalidInputError(name, "must be a numeric array") from None
            if raw.dtype.kind not in "iuf":
                raise InvalidInputError(name, "must contain numbers only")
            if raw.size != self.n_vars:
                raise InvalidInputError(name, f"must have shape {self.input_shape}, got {raw.shape}")
            z = np.array(raw, dtype=float).reshape(-1)
        if not np.isfinite(z).all():
            raise InvalidInputError(name, "contains NaN or infinite values")
        return z

    # ------------------------------------------------------------------ structure
    @cached_property
    def _shape_key(self) -> tuple:
        return (self.kind, self.drift is not None, self.n_robots, self.model.structure_key(), self.prediction_horizon,
                self.control_horizon, tuple(t.structure_key() for t in self.costs),
                tuple(c.structure_key() for c in self.constraints))

    def shape_key(self) -> tuple:
        """Everything that fixes the structure of the optimization problem (not its data)."""
        return self._shape_key

    def nonsmooth_terms(self) -> tuple:
        """The cost terms of form ``"l1"`` (J has no gradient where one of their residuals is zero)."""
        return tuple(t for t in self.costs if t.form == "l1")

    def is_quadratic(self) -> bool:
        """Whether the problem is a convex QP: affine model, affine least-squares terms and
        constraints linear in the inputs."""
        return self._quadratic

    @cached_property
    def _quadratic(self) -> bool:
        return (self.model.affine and all(isinstance(t, LeastSquaresCost) and t.affine for t in self.costs)
                and all(c.is_linear(self) for c in self.constraints)
                and not self.custom_evaluation())

    def custom_evaluation(self) -> list[str]:
        """The evaluation methods a subclass outside relaxmpc overrides (``objective``,
        ``gradient``, ...): methods that read the problem through its terms would bypass them."""
        return list(_overridden(type(self)))

    def describe(self) -> str:
        """A short description (kind, robots, horizons, terms, constraints) for messages."""
        parts = [t.describe() for t in self.costs] + [c.describe() for c in self.constraints]
        return f"{type(self).__name__} ({self.model.describe()} model): " + ", ".join(parts)

    def with_costs(self, *terms: CostTerm) -> MPCProblem:
        """A copy with cost terms added."""
        return dataclasses.replace(self, costs=self.costs + tuple(terms))

    def with_constraints(self, *constraints: Constraint) -> MPCProblem:
        """A copy with constraints added."""
        return dataclasses.replace(self, constraints=self.constraints + tuple(constraints))

    def replace(self, **changes) -> MPCProblem:
        """A copy with some fields changed (validated again)."""
        fields = {f.name for f in dataclasses.fields(self) if f.init}
        unknown = sorted(set(changes) - fields)
        if unknown:
            raise InvalidInputError(unknown[0], f"not a field of {type(self).__name__}; fields: "
                                                f"{', '.join(sorted(fields))}"[:300])
        return dataclasses.replace(self, **changes)


@lru_cache(maxsize=256)
def _overridden(cls) -> tuple:
    out = []
    for name in EVALUATION_METHODS:
        owner = getattr(getattr(cls, name, None), "__module__", "") or ""
        if not owner.startswith("relaxmpc."):
            out.append(name)
    return tuple(out)


@lru_cache(maxsize=128)
def _integrator_positions(N: int, Np: int, Nc: int, sample_time: float) -> sp.csr_matrix:
    out = sp.csr_matrix(_follower_rows(N, Np, 2) @ integrator_sensitivity(Np, Nc, N - 1, sample_time))
    out.sort_indices()
    return out


@lru_cache(maxsize=64)
def _dense_integrator_positions(N: int, Np: int, Nc: int, sample_time: float) -> np.ndarray:
    out = _integrator_positions(N, Np, Nc, sample_time).toarray()
    out.flags.writeable = False
    return out


@dataclass(frozen=True, eq=False)
class FormationMPC(MPCProblem):
    """The paper's problems: one tracking term (weight q), the input-rate term (weight r) and the
    input limits (v_lim, a_lim Te), plus optional extra terms and constraints.

    Parameters
    ----------
    q : float
        Tracking weight (Q = q I), positive.
    r : float
        Input-rate weight (R = r I), positive.
    v_lim : float
        Input magnitude limit (m/s).
    a_lim : float
        Input rate limit (m/s²); per step ``a_lim * Te``.
    input_set : {"box", "norm"}
    input_limits : InputLimits, optional
        Replaces the limits built from v_lim, a_lim and input_set (e.g. per-component limits of a
        unicycle, or per-robot limits of a heterogeneous fleet); ``input_set`` then reads the set
        of these limits.
    extra_costs : sequence of CostTerm
        Added to the paper's terms (see also ``with_costs``).
    extra_constraints : sequence of Constraint
        Added to the paper's constraints (see also ``with_constraints``).
    """

    q: float = DEFAULTS.q
    r: float = DEFAULTS.r
    v_lim: float = DEFAULTS.v_lim
    a_lim: float = DEFAULTS.a_lim
    input_set: str = DEFAULTS.input_set
    input_limits_override: InputLimits | None = None
    extra_costs: tuple = ()
    extra_constraints: tuple = ()
    costs: tuple = field(default=(), init=False)
    constraints: tuple = field(default=(), init=False)

    def tracking_terms(self) -> tuple:
        """The strategy's own cost terms (tracking and input rate), before any user terms."""
        raise NotImplementedError

    def _build_parts(self) -> None:
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        set_("q", _positive("weights.q", self.q))
        set_("r", _positive("weights.r", self.r))
        set_("v_lim", _positive("limits.v_lim", self.v_lim))
        set_("a_lim", _positive("limits.a_lim", self.a_lim))
        if self.input_set not in INPUT_SETS:
            raise InvalidInputError("input_set", f"must be one of {INPUT_SETS}, got {self.input_set!r}")
        limits = self.input_limits_override
        if limits is None:
            limits = _uniform_limits(self.v_lim, self.a_lim * self.sample_time, self.input_set,
                                     getattr(self.model, "input_dim", 2))
        elif not isinstance(limits, InputLimits):
            raise InvalidInputError("input_limits", f"must be an InputLimits, got {type(limits).__name__}")
        else:
            set_("input_set", limits.set)  # the limits given replace those of input_set: every reader agrees
        set_("costs", self.tracking_terms() + (_input_rate(self.r),) + tuple(self.extra_costs))
        set_("constraints", (limits,) + tuple(self.extra_constraints))

    @property
    def rate_limit(self) -> float:
        """Per-step bound on the input change, ``a_lim * Te`` (largest component)."""
        return self._limits.rate_limit

    def with_costs(self, *terms: CostTerm) -> FormationMPC:
        return dataclasses.replace(self, extra_costs=self.extra_costs + tuple(terms))

    def with_constraints(self, *constraints: Constraint) -> FormationMPC:
        return dataclasses.replace(self, extra_constraints=self.extra_constraints + tuple(constraints))

    @property
    def is_paper_problem(self) -> bool:
        """No extra parts, single integrator, no drift: the SPEC §3 problem exactly."""
        return (not self.extra_costs and not self.extra_constraints and isinstance(self.model, SingleIntegrator)
                and self.drift is None and self.input_limits_override is None)


@dataclass(frozen=True, eq=False)
class DistanceMPC(FormationMPC):
    """Distance-based MPC (SPEC §3): squared edge lengths track ``yd = d*²``; nonconvex.

    Parameters
    ----------
    edges : sequence of (i, j)
        The formation graph.
    desired_distances : array (m,)
        d* in metres, one per edge; checked for realizability (and rigidity: a warning, or an
        error with ``require_rigid``).
    """

    edges: tuple = ()
    desired_distances: np.ndarray = None  # type: ignore[assignment]
    require_rigid: bool = False
    formation_positions: np.ndarray | None = None

    kind = "distance"

    def tracking_terms(self) -> tuple:
        if self.desired_distances is None:
            raise InvalidInputError("desired_distances", "is required for a distance problem")
        try:
            given = np.asarray(self.desired_distances, dtype=float)
        except (TypeError, ValueError):
            raise InvalidInputError("desired_distances", "must be numeric") from None
        if given.ndim != 1:  # one distance per edge: nested lists are a mistake, not a shape to flatten
            raise InvalidInputError("desired_distances", f"must be a flat list (one distance per edge), got an "
                                                         f"array of shape {given.shape}")
        distances = tuple(given.tolist())
        edges, d = _formation_data(self.n_robots, _edge_tuple(self.edges), distances)
        object.__setattr__(self, "edges", edges)
        object.__setattr__(self, "desired_distances", d)
        return (_distance_term(edges, distances, self.q),)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.formation_positions is not None:
            object.__setattr__(self, "formation_positions",
                               _array("desired_positions", self.formation_positions, (self.n_robots, 2)))
        check_formation(self.n_robots, self.edges, tuple(self.desired_distances), self.require_rigid,
                        self.formation_positions)

    @classmethod
    def from_formation(cls, formation: Formation, **data) -> DistanceMPC:
        """The problem for a :class:`~relaxmpc.modelling.formation.Formation`; ``data`` are the other fields."""
        if not isinstance(formation, Formation):
            raise InvalidInputError("formation", f"must be a Formation, got {type(formation).__name__}")
        data.setdefault("formation_positions", formation.positions)
        return cls(edges=formation.graph.edges, desired_distances=formation.distances, **data)

    @cached_property
    def graph(self) -> Graph:
        return Graph(self.n_robots, self.edges)

    @property
    def tracking(self) -> DistanceTracking:
        """The squared-distance tracking term (the first cost term)."""
        return self.costs[0]

    @property
    def squared_targets(self) -> np.ndarray:
        """The targets ``(d*_e)^2`` (m^2), one per edge."""
        return self.tracking.squared_targets

    @property
    def n_residuals(self) -> int:
        """The number of tracking residuals, ``Np * m``."""
        return self.prediction_horizon * len(self.edges)

    # the edge-vector ("feature") form used by the compiled kernels and the relaxations
    @cached_property
    def incidence_rows(self) -> np.ndarray:
        """S = Hᵀ (m x N): ``x_e = S p``."""
        return self.graph.incidence().T

    @cached_property
    def free_features(self) -> np.ndarray:
        """x_e(k) with every follower input zero (Np, m, 2), k = 1..Np."""
        P = np.repeat(self.positions[None], self.prediction_horizon, axis=0)
        P[:, 0, :] = self.leader_positions
        if self.drift is not None:
            P[:, 1:, :] += self.sample_time * np.arange(1, self.prediction_horizon + 1)[:, None, None] * self.drift[1:]
        return np.einsum("rn,knd->krd", self.incidence_rows, P)

    @cached_property
    def prediction_matrix(self) -> sp.csr_matrix:
        """G: z -> stacked edge vectors X(1..Np), shape (Np*m*2, n) (single integrator)."""
        S = self.incidence_rows
        return sp.csr_matrix(sp.kron(sp.csr_matrix(self.hold), sp.kron(sp.csr_matrix(S[:, 1:]), sp.eye(2)))
                             * self.sample_time)


@dataclass(frozen=True, eq=False)
class CentroidMPC(FormationMPC):
    """Centroid-position MPC (SPEC §3): positions relative to the centroid track ``yd = Cc P*``;
    a convex QP.

    Parameters
    ----------
    desired_positions : array (N, 2)
        P* in frame R.
    """

    desired_positions: np.ndarray = None  # type: ignore[assignment]

    kind = "centroid"

    def tracking_terms(self) -> tuple:
        if self.desired_positions is None:
            raise InvalidInputError("desired_positions", "is required for a centroid problem")
        P = _array("desired_positions", self.desired_positions, (None, 2))
        object.__setattr__(self, "desired_positions", P)
        return (CentroidTracking(P, self.q),)

    @classmethod
    def from_formation(cls, formation: Formation, **data) -> CentroidMPC:
        """The centroid MPC of a formation: its positions (frame R) are P*; the other arguments as for
        :meth:`DistanceMPC.from_formation`.
        """
        if not isinstance(formation, Formation):
            raise InvalidInputError("formation", f"must be a Formation, got {type(formation).__name__}")
        if formation.positions is None:
            raise InvalidInputError("desired_positions", "the formation has no realizing positions")
        return cls(desired_positions=formation.positions, **data)

    @property
    def targets(self) -> np.ndarray:
        """yd = Cc P* (N x 2)."""
        return self.costs[0].targets

    @property
    def n_residuals(self) -> int:
        """The number of tracking residuals, ``Np * 2N``."""
        return self.prediction_horizon * self.n_robots * 2


@dataclass(frozen=True, eq=False)
class AbsoluteMPC(FormationMPC):
    """Absolute-position MPC (Table III, row 1): each follower tracks its place in the formation
    drawn around the leader in frame R; a convex QP.

    Parameters
    ----------
    desired_positions : array (N, 2)
        The formation in frame R (row 0: the leader's place).
    """

    desired_positions: np.ndarray = None  # type: ignore[assignment]

    kind = "absolute"

    def tracking_terms(self) -> tuple:
        if self.desired_positions is None:
            raise InvalidInputError("desired_positions", "is required for an absolute-position problem")
        P = _array("desired_positions", self.desired_positions, (None, 2))
        object.__setattr__(self, "desired_positions", P)
        return (AbsoluteTracking(P, self.q),)

    @classmethod
    def from_formation(cls, formation: Formation, **data) -> AbsoluteMPC:
        """The absolute-position MPC of a formation: its positions (frame R, leader at the origin) are
        the followers' targets.
        """
        if not isinstance(formation, Formation):
            raise InvalidInputError("formation", f"must be a Formation, got {type(formation).__name__}")
        if formation.positions is None:
            raise InvalidInputError("desired_positions", "the formation has no realizing positions")
        return cls(desired_positions=formation.positions, **data)


@lru_cache(maxsize=256)
def _formation_data(n_robots: int, edges: tuple, distances: tuple):
    """Validated edges and distances (read-only), once per formation."""
    formation = Formation(Graph(n_robots, edges), np.array(distances))
    d = np.array(formation.distances)
    d.flags.writeable = False
    return formation.graph.edges, d


@lru_cache(maxsize=256)
def _distance_term(edges: tuple, distances: tuple, q: float) -> DistanceTracking:
    return DistanceTracking(edges, np.array(distances), q)


@lru_cache(maxsize=256)
def _input_rate(r: float) -> InputRate:
    return InputRate(r)


@lru_cache(maxsize=256)
def _uniform_limits(v_lim: float, rate: float, input_set: str, n_inputs: int) -> InputLimits:
    return InputLimits.uniform(v_lim, rate, input_set, n_inputs)


def _edge_tuple(edges) -> tuple:
    try:
        return tuple(tuple(e) for e in edges)
    except TypeError:
        raise InvalidInputError("edges", "must be a sequence of (i, j) pairs") from None


def as_problem(problem) -> MPCProblem:
    """``problem`` if it is an :class:`~relaxmpc.MPCProblem`, else an error naming what it is."""
    if not isinstance(problem, MPCProblem):
        raise InvalidInputError("problem", f"expected an MPCProblem, got {type(problem).__name__}")
    return problem
