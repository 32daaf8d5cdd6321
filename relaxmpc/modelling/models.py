"""Prediction models of the followers' motion in frame R: the single integrator (affine, SPEC §3),
a general discrete-time model given by a step function and its Jacobians, and the unicycle.

A model maps the follower input sequence ``z = vec(U_F)`` (``U_F`` of shape ``(Nc, F, nu)``,
time-major, held beyond Nc) to the follower states over the horizon, ``X(k)``, k = 1..Np, of shape
``(Np, F, nx)``, and gives the Jacobian of the states (and of the positions they contain) with
respect to z. The leader's predicted positions are data (its inputs are given), so they appear in
the predicted positions of every robot but have no derivative.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import scipy.sparse as sp

from ..errors import InvalidInputError
from ..registry import Registry


def hold_matrix(prediction_horizon: int, control_horizon: int) -> np.ndarray:
    """``M`` (Np x Nc): ``M[k, j]`` counts the steps ``s <= k`` whose applied input is ``u(j)``
    (inputs are held beyond Nc), so the displacement after k+1 steps is ``Te sum_j M[k, j] u(j)``."""
    k = np.arange(1, prediction_horizon + 1)[:, None]
    M = (k > np.arange(control_horizon)[None, :]).astype(float)
    M[:, -1] = np.maximum(0, k[:, 0] - (control_horizon - 1))
    return M


def applied_index(prediction_horizon: int, control_horizon: int) -> np.ndarray:
    """For each prediction step k = 0..Np-1, the control step whose input is applied."""
    return np.minimum(np.arange(prediction_horizon), control_horizon - 1)


class Model:
    """A follower prediction model (see the module docstring).

    Subclasses set ``name``, ``state_dim`` (nx), ``input_dim`` (nu), ``affine`` (positions affine
    in the inputs: linear cost terms then give a QP) and ``rotating_inputs`` (inputs are vectors
    of frame R, rotated with it, like velocities; False for body-frame inputs like (v, ω)), and
    implement ``step`` and ``jacobians``. ``casadi_step`` gives the IPOPT/FATROP
    references a symbolic step; a model without one is refused by them.
    """

    name = "model"
    state_dim = 2
    input_dim = 2
    affine = False
    rotating_inputs = False
    input_names: tuple[str, ...] = ("u0", "u1")
    #: How each state transforms into frame R (see :data:`STATE_KINDS`); None: not declared (a
    #: model with more than the two position states is then refused by the closed loop).
    state_kinds: tuple[str, ...] | None = None

    # ------------------------------------------------------------------ to implement
    def step(self, states: np.ndarray, inputs: np.ndarray, sample_time: float) -> np.ndarray:
        """Next states ``(F, nx)`` from states ``(F, nx)`` and inputs ``(F, nu)``."""
        raise NotImplementedError

    def jacobians(self, states: np.ndarray, inputs: np.ndarray, sample_time: float):
        """``(A, B)`` of shapes ``(F, nx, nx)`` and ``(F, nx, nu)``: derivatives of ``step``."""
        raise NotImplementedError

    def casadi_step(self, state, inputs, sample_time):  # pragma: no cover - optional
        """A CasADi expression of ``step`` for one robot, or None if the model has none."""
        return None

    # ------------------------------------------------------------------ positions and frames
    def positions(self, states: np.ndarray) -> np.ndarray:
        """The position part ``(..., 2)`` of states ``(..., nx)`` (the first two components)."""
        return states[..., :2]

    def initial_states(self, positions: np.ndarray, states: np.ndarray | None) -> np.ndarray:
        """Follower states ``(F, nx)`` at t: ``states`` when given (checked against
        ``positions``), else the positions when they are the whole state."""
        if states is None:
            if self.state_dim != 2:
                raise InvalidInputError("follower_states", f"model {self.name!r} has {self.state_dim} states per "
                                                           "robot: give the followers' full states")
            return np.asarray(positions, dtype=float)
        states = np.asarray(states, dtype=float)
        if states.shape != (len(positions), self.state_dim):
            raise InvalidInputError("follower_states", f"must have shape ({len(positions)}, {self.state_dim}), "
                                                       f"got {states.shape}")
        if not np.all(np.isfinite(states)):
            raise InvalidInputError("follower_states", "contains NaN or infinite values")
        if not np.allclose(self.positions(states), positions, rtol=0.0, atol=1e-9):
            raise InvalidInputError("follower_states", "the position part differs from positions[1:]")
        return states

    def frame_kinds(self) -> tuple[str, ...]:
        """The declared :attr:`state_kinds` (``("px", "py")`` for a position-only model); an
        :class:`~relaxmpc.InvalidInputError` naming the model when it declares none, so that no
        state is ever rotated wrongly."""
        kinds = self.state_kinds
        if kinds is None:
            if self.state_dim == 2:
                return ("px", "py")
            raise InvalidInputError("model", f"model {self.describe()!r} has {self.state_dim} states per robot but "
                                             "does not declare how they transform into frame R: give state_kinds "
                                             "(e.g. ('px', 'py', 'vx', 'vy') for a double integrator)")
        return check_state_kinds(kinds, self.state_dim)

    def states_to_frame(self, states: np.ndarray, origin: np.ndarray, rotation: np.ndarray) -> np.ndarray:
        """World-frame states ``(..., nx)`` in frame R (origin, rotation: R-row vectors times
        ``rotation.T`` give world vectors), by the declared ``frame_kinds``: the position is
        translated and rotated, each vector pair rotated, each angle shifted by the frame's heading
        (and wrapped), scalars kept."""
        kinds = self.frame_kinds()
        out = np.array(states, dtype=float)
        heading = float(np.arctan2(rotation[1, 0], rotation[0, 0]))
        for c, kind in enumerate(kinds):
            if kind == "px":
                out[..., c:c + 2] = (out[..., c:c + 2] - origin) @ rotation
            elif kind == "vx":
                out[..., c:c + 2] = out[..., c:c + 2] @ rotation
            elif kind == "angle":
                out[..., c] = np.angle(np.exp(1j * (out[..., c] - heading)))
        return out

    def inputs_to_frame(self, inputs: np.ndarray, rotation: np.ndarray) -> np.ndarray:
        """World-frame inputs ``(..., nu)`` in frame R."""
        return np.asarray(inputs, dtype=float) @ rotation if self.rotating_inputs else np.array(inputs, dtype=float)

    def inputs_from_frame(self, inputs: np.ndarray, rotation: np.ndarray) -> np.ndarray:
        """Frame-R inputs ``(..., nu)`` in the world frame."""
        return np.asarray(inputs, dtype=float) @ rotation.T if self.rotating_inputs else np.array(inputs, dtype=float)

    def structure_key(self) -> tuple:
        """What fixes the shapes of the problems built on this model (cache keys)."""
        return (self.name, self.state_dim, self.input_dim, id(self) if type(self).__module__ != __name__ else 0)

    def describe(self) -> str:
        """The model's name, used in messages and refusals."""
        return self.name

    # ------------------------------------------------------------------ prediction
    def predict(self, initial: np.ndarray, applied: np.ndarray, sample_time: float,
                drift: np.ndarray | None = None) -> np.ndarray:
        """States ``(Np, F, nx)`` at k = 1..Np from ``initial`` ``(F, nx)`` and the applied
        inputs ``(Np, F, nu)``; ``drift`` ``(F, 2)`` is a constant velocity added to the positions."""
        Np = len(applied)
        out = np.empty((Np,) + initial.shape)
        x = initial
        for k in range(Np):
            x = self.step(x, applied[k], sample_time)
            if drift is not None:
                x = np.array(x, dtype=float)
                x[:, :2] += sample_time * drift
            out[k] = x
        return out

    def state_sensitivity(self, initial: np.ndarray, applied: np.ndarray, states: np.ndarray,
                          sample_time: float, control_horizon: int) -> sp.csr_matrix:
        """``dX/dz`` as CSR of shape ``(Np*F*nx, Nc*F*nu)`` (followers are independent), by forward
        sensitivities ``S(k+1) = A_k S(k) + B_k E_k``."""
        Np, F, nx = states.shape
        nu = self.input_dim
        index = applied_index(Np, control_horizon)
        S = np.zeros((F, nx, control_horizon * nu))
        blocks = np.empty((Np, F, nx, control_horizon * nu))
        previous = initial
        for k in range(Np):
            A, B = self.jacobians(previous, applied[k], sample_time)
            S = np.einsum("fab,fbc->fac", A, S)
            j = index[k]
            S[:, :, j * nu:(j + 1) * nu] += B
            blocks[k] = S
            previous = states[k]
        return _follower_blocks_to_csr(blocks, F, control_horizon, nu)


def _follower_blocks_to_csr(blocks: np.ndarray, F: int, Nc: int, nu: int) -> sp.csr_matrix:
    """``blocks[k, f, s, (j, c)]`` = d state (k, f, s) / d z (j, f, c) as CSR over z's layout."""
    Np, _, nx, _ = blocks.shape
    rows = np.arange(Np * F * nx).reshape(Np, F, nx)
    cols = (np.arange(Nc)[:, None, None] * F * nu + np.arange(F)[None, :, None] * nu
            + np.arange(nu)[None, None, :])  # (Nc, F, nu)
    r = np.broadcast_to(rows[..., None, None], (Np, F, nx, Nc, nu))
    c = np.broadcast_to(np.transpose(cols, (1, 0, 2))[None, :, None], (Np, F, nx, Nc, nu))
    v = blocks.reshape(Np, F, nx, Nc, nu)
    return sp.csr_matrix((v.ravel(), (r.ravel(), c.ravel())), shape=(Np * F * nx, Nc * F * nu))


@dataclass(frozen=True)
class SingleIntegrator(Model):
    """``p(k+1) = p(k) + Te u(k)`` (SPEC §1, §3): states are positions, inputs velocities in frame
    R. Affine, so the prediction and its constant Jacobian are exact and computed once per shape."""

    name = "single-integrator"
    state_dim = 2
    input_dim = 2
    affine = True
    rotating_inputs = True
    input_names = ("ux", "uy")

    def step(self, states, inputs, sample_time):
        return states + sample_time * inputs

    def jacobians(self, states, inputs, sample_time):
        F = len(states)
        return np.broadcast_to(np.eye(2), (F, 2, 2)), np.broadcast_to(sample_time * np.eye(2), (F, 2, 2))

    def casadi_step(self, state, inputs, sample_time):
        return state + sample_time * inputs

    def structure_key(self) -> tuple:
        return ("single-integrator",)

    def predict(self, initial, applied, sample_time, drift=None):
        velocity = applied if drift is None else applied + drift
        return initial[None] + sample_time * np.cumsum(velocity, axis=0)

    def state_sensitivity(self, initial, applied, states, sample_time, control_horizon):
        Np, F, _ = states.shape
        return integrator_sensitivity(Np, control_horizon, F, float(sample_time))


@lru_cache(maxsize=128)
def integrator_sensitivity(Np: int, Nc: int, F: int, sample_time: float) -> sp.csr_matrix:
    """The constant ``dP_F/dz = Te (M ⊗ I_F ⊗ I_2)`` of the single integrator (read-only)."""
    M = hold_matrix(Np, Nc)
    G = sp.csr_matrix(sp.kron(sp.csr_matrix(M), sp.eye(2 * F)) * sample_time)
    G.sort_indices()
    G.data.flags.writeable = False
    return G


STATE_KINDS = {"px": "x of the position (the first state; rotated and translated with \"py\")",
               "py": "y of the position (the second state)",
               "vx": "x of a vector (velocity, acceleration; rotated with the \"vy\" right after it)",
               "vy": "y of that vector", "angle": "a heading angle (minus the frame's heading, wrapped)",
               "scalar": "unchanged by the frame (a speed, a turn rate, a mass)"}


def check_state_kinds(kinds, state_dim: int, field_name: str = "model.state_kinds") -> tuple[str, ...]:
    """Validate a ``state_kinds`` declaration: one known kind per state, the position first,
    each ``vx`` followed by its ``vy``."""
    kinds = tuple(kinds)
    if len(kinds) != state_dim:
        raise InvalidInputError(field_name, f"needs one kind per state ({state_dim}), got {len(kinds)}")
    unknown = [k for k in kinds if k not in STATE_KINDS]
    if unknown:
        raise InvalidInputError(field_name, f"unknown kind {unknown[0]!r}; known: {', '.join(STATE_KINDS)}")
    if kinds[:2] != ("px", "py") or "px" in kinds[2:] or "py" in kinds[2:]:
        raise InvalidInputError(field_name, "the first two states are the position ('px', 'py'), and only they")
    for c, kind in enumerate(kinds):
        if kind == "vx" and (c + 1 >= len(kinds) or kinds[c + 1] != "vy"):
            raise InvalidInputError(field_name, f"state {c} is 'vx': the next one must be its 'vy'")
        if kind == "vy" and (c == 0 or kinds[c - 1] != "vx"):
            raise InvalidInputError(field_name, f"state {c} is 'vy' without a 'vx' before it")
    return kinds


@dataclass(frozen=True, eq=False)
class DiscreteTimeModel(Model):
    """A user model ``x(k+1) = step(x(k), u(k), Te)`` with its Jacobians.

    Parameters
    ----------
    step_function : callable
        ``step_function(states (F, nx), inputs (F, nu), Te) -> (F, nx)``, vectorized over the
        followers.
    jacobian_function : callable
        ``jacobian_function(states, inputs, Te) -> (A (F, nx, nx), B (F, nx, nu))``.
    state_dim : int
        nx, the number of states per follower (the first two are the position in frame R).
    input_dim : int
        nu, the number of inputs per follower.
    casadi_function : callable, optional
        ``casadi_function(x (nx,), u (nu,), Te)`` with CasADi expressions, for the IPOPT reference.
    rotating_inputs : bool
        Whether inputs are vectors of frame R (rotated with it) or body-frame quantities.
    state_kinds : tuple of str, optional
        How each state transforms into frame R (:data:`STATE_KINDS`: ``"px", "py"`` first, then
        ``"vx", "vy"`` pairs, ``"angle"``, ``"scalar"``). Required by the closed loop when nx > 2
        (a double integrator: ``("px", "py", "vx", "vy")``).
    heading_state : int or None
        Index of a heading angle state: shorthand for ``"angle"`` there and ``"scalar"``
        elsewhere beyond the position, when ``state_kinds`` is not given.
    name : str
        Shown in messages.
    """

    step_function: Callable = None  # type: ignore[assignment]
    jacobian_function: Callable = None  # type: ignore[assignment]
    state_dim: int = 2
    input_dim: int = 2
    casadi_function: Callable | None = None
    rotating_inputs: bool = False
    heading_state: int | None = None
    name: str = "discrete-time"
    input_names: tuple = field(default=())
    state_kinds: tuple | None = None

    def __post_init__(self) -> None:
        if not callable(self.step_function) or not callable(self.jacobian_function):
            raise InvalidInputError("model", "a discrete-time model needs callable step and jacobians")
        for label, value in (("state_dim", self.state_dim), ("input_dim", self.input_dim)):
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise InvalidInputError(f"model.{label}", f"must be a positive integer, got {value!r}")
        if self.state_dim < 2:
            raise InvalidInputError("model.state_dim", "the first two states are the position: need at least 2")
        if not self.input_names:
            object.__setattr__(self, "input_names", tuple(f"u{c}" for c in range(self.input_dim)))
        kinds = self.state_kinds
        if kinds is None and self.heading_state is not None:
            if not isinstance(self.heading_state, int) or not 2 <= self.heading_state < self.state_dim:
                raise InvalidInputError("model.heading_state", f"must be a state index in 2..{self.state_dim - 1}")
            kinds = ("px", "py") + tuple("angle" if c == self.heading_state else "scalar"
                                         for c in range(2, self.state_dim))
        if kinds is not None:
            object.__setattr__(self, "state_kinds", check_state_kinds(kinds, self.state_dim))

    def step(self, states, inputs, sample_time):
        return np.asarray(self.step_function(states, inputs, sample_time), dtype=float)

    def jacobians(self, states, inputs, sample_time):
        A, B = self.jacobian_function(states, inputs, sample_time)
        return np.asarray(A, dtype=float), np.asarray(B, dtype=float)

    def casadi_step(self, state, inputs, sample_time):
        return None if self.casadi_function is None else self.casadi_function(state, inputs, sample_time)

    def structure_key(self) -> tuple:
        return ("discrete-time", self.name, self.state_dim, self.input_dim, id(self.step_function))

    def inputs_to_frame(self, inputs, rotation):
        return np.asarray(inputs, float) @ rotation if self.rotating_inputs else np.array(inputs, float)

    def inputs_from_frame(self, inputs, rotation):
        return np.asarray(inputs, float) @ rotation.T if self.rotating_inputs else np.array(inputs, float)


@dataclass(frozen=True)
class Unicycle(Model):
    """Differential-drive followers: state ``(x, y, θ)``, inputs ``(v, ω)`` (forward Euler,
    like the single integrator):

        x+ = x + Te v cos θ,   y+ = y + Te v sin θ,   θ+ = θ + Te ω.

    Parameters
    ----------
    v_max : float
        Limit of the forward speed (m/s); ``v_min`` defaults to ``-v_max``.
    omega_max : float
        Limit of the turn rate (rad/s).
    a_max : float
        Limit of the forward acceleration (m/s²), per step ``a_max Te``.
    alpha_max : float
        Limit of the turn-rate change (rad/s²), per step ``alpha_max Te``.
    v_min : float, optional
        Lowest forward speed (m/s, default ``-v_max``).
    """

    v_max: float = 5.0
    omega_max: float = 3.0
    a_max: float = 15.0
    alpha_max: float = 30.0
    v_min: float | None = None

    name = "unicycle"
    state_dim = 3
    input_dim = 2
    affine = False
    rotating_inputs = False
    input_names = ("v", "omega")
    state_kinds = ("px", "py", "angle")

    def __post_init__(self) -> None:
        for label in ("v_max", "omega_max", "a_max", "alpha_max"):
            value = getattr(self, label)
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not np.isfinite(value) or value <= 0:
                raise InvalidInputError(f"model.{label}", f"must be positive and finite, got {value!r}")
        if self.v_min is not None and not (np.isfinite(self.v_min) and self.v_min < self.v_max):
            raise InvalidInputError("model.v_min", f"must be finite and below v_max, got {self.v_min!r}")

    def step(self, states, inputs, sample_time):
        x, y, th = states[:, 0], states[:, 1], states[:, 2]
        v, w = inputs[:, 0], inputs[:, 1]
        return np.column_stack([x + sample_time * v * np.cos(th), y + sample_time * v * np.sin(th),
                                th + sample_time * w])

    def jacobians(self, states, inputs, sample_time):
        F = len(states)
        th, v = states[:, 2], inputs[:, 0]
        A = np.broadcast_to(np.eye(3), (F, 3, 3)).copy()
        A[:, 0, 2] = -sample_time * v * np.sin(th)
        A[:, 1, 2] = sample_time * v * np.cos(th)
        B = np.zeros((F, 3, 2))
        B[:, 0, 0] = sample_time * np.cos(th)
        B[:, 1, 0] = sample_time * np.sin(th)
        B[:, 2, 1] = sample_time
        return A, B

    def casadi_step(self, state, inputs, sample_time):
        import casadi as ca

        return ca.vertcat(state[0] + sample_time * inputs[0] * ca.cos(state[2]),
                          state[1] + sample_time * inputs[0] * ca.sin(state[2]),
                          state[2] + sample_time * inputs[1])

    def structure_key(self) -> tuple:
        return ("unicycle",)

    def input_limits(self, sample_time: float):
        """The model's own limits as an :class:`~relaxmpc.modelling.constraints.InputLimits` (box)."""
        from .constraints import InputLimits

        low_v = -self.v_max if self.v_min is None else self.v_min
        return InputLimits(lower=(low_v, -self.omega_max), upper=(self.v_max, self.omega_max),
                           rate=(self.a_max * sample_time, self.alpha_max * sample_time))


@dataclass
class Trajectory:
    """The prediction at one input sequence, as cost terms and constraints see it.

    Attributes
    ----------
    inputs : array, shape (Nc, F, nu)
        Follower inputs (the decision variables).
    increments : array, shape (Nc, F, nu)
        Their changes ``Δu_F(k)``, the first from the previous inputs.
    states : array, shape (Np, F, nx)
        Follower states at k = 1..Np.
    positions : array, shape (Np, N, 2)
        Positions of every robot (row 0 the leader) at k = 1..Np, frame R (m).
    problem : MPCProblem
        The problem being evaluated (its data: targets, Te, horizons, ...).
    """

    inputs: np.ndarray
    increments: np.ndarray
    states: np.ndarray
    positions: np.ndarray
    problem: object
    _state_jacobian: sp.csr_matrix | None = field(default=None, repr=False)
    _position_jacobian: sp.csr_matrix | None = field(default=None, repr=False)

    @property
    def z(self) -> np.ndarray:
        """The flat decision vector."""
        return self.inputs.reshape(-1)

    def state_jacobian(self) -> sp.csr_matrix:
        """``d vec(states) / dz`` (CSR, ``(Np*F*nx, n)``)."""
        if self._state_jacobian is None:
            self._state_jacobian = self.problem.state_jacobian(self)
        return self._state_jacobian

    def position_jacobian(self) -> sp.csr_matrix:
        """``d vec(positions) / dz`` over every robot (CSR, ``(Np*N*2, n)``; leader rows zero)."""
        if self._position_jacobian is None:
            self._position_jacobian = self.problem.position_jacobian(self)
        return self._position_jacobian


MODELS: Registry = Registry("model")
"""Prediction models by name (configuration files build them with ``kind = NAME``)."""
MODELS.register("single-integrator", SingleIntegrator)
MODELS.register("unicycle", Unicycle)
MODELS.register("discrete-time", DiscreteTimeModel)
