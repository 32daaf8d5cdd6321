"""The robots' plants: what happens to the commanded inputs (SPEC §1), with disturbances and an
imperfect channel as plug-ins.

A plant has a state per robot (world frame) and implements ``initial_state(scenario)``,
``positions(state)`` (what the leader measures: the controlled points), ``body_positions(state)``
(the robots themselves: metrics and figures), ``apply(t, k, state, command, previous, scenario)``
returning the next state and the inputs actually applied, and ``effort(applied)`` (the per-robot
quantity summed by the energy metric). Shipped: :class:`SingleIntegratorPlant` (SPEC §1, with an
optional :class:`ConstantDrift`), :class:`UnicyclePlant`, :class:`LookaheadUnicyclePlant` and the
:class:`ModelPlant` (followers moved by a prediction model's own step) and the
:class:`LossyChannel` wrapper (packet loss).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import InvalidInputError
from ..modelling.models import Unicycle
from ..registry import Registry


def saturate(commanded: np.ndarray, previous: np.ndarray, v_lim, rate_limit) -> np.ndarray:
    """Saturate commanded inputs row by row (one robot per row, SPEC §1).

    First the change from ``previous`` is scaled down to norm ``rate_limit`` (= a_lim * Te),
    then the input itself to norm ``v_lim``; either is one value for every robot or one per row.
    """
    commanded = np.atleast_2d(np.asarray(commanded, dtype=float))
    previous = np.atleast_2d(np.asarray(previous, dtype=float))
    if np.ndim(v_lim) or np.ndim(rate_limit):  # per robot: a column against the rows
        v_lim = np.reshape(np.asarray(v_lim, dtype=float), (-1, 1))
        rate_limit = np.reshape(np.asarray(rate_limit, dtype=float), (-1, 1))
    change = commanded - previous
    norm = np.linalg.norm(change, axis=1, keepdims=True)
    change = change * np.minimum(1.0, rate_limit / np.maximum(norm, 1e-300))
    u = previous + change
    norm = np.linalg.norm(u, axis=1, keepdims=True)
    return u * np.minimum(1.0, v_lim / np.maximum(norm, 1e-300))


def saturate_row(commanded, previous, v_lim: float, rate_limit: float) -> np.ndarray:
    """:func:`saturate` for one robot, with the same arithmetic (the leader's prediction calls it
    Np times per sample)."""
    px, py = float(previous[0]), float(previous[1])
    cx, cy = float(commanded[0]) - px, float(commanded[1]) - py
    scale = min(1.0, rate_limit / max(math.sqrt(cx * cx + cy * cy), 1e-300))
    ux, uy = px + cx * scale, py + cy * scale
    scale = min(1.0, v_lim / max(math.sqrt(ux * ux + uy * uy), 1e-300))
    return np.array([ux * scale, uy * scale])


def step(positions: np.ndarray, inputs: np.ndarray, sample_time: float) -> np.ndarray:
    """``p(k+1) = p(k) + Te u(k)``."""
    return positions + sample_time * inputs


@dataclass(frozen=True)
class ConstantDrift:
    """A constant velocity added to each robot's motion (world frame, m/s), e.g. a current or a
    wheel bias; ``velocities`` has one row per robot."""

    velocities: tuple = ()

    def __post_init__(self) -> None:
        V = np.asarray(self.velocities, dtype=float)
        if V.ndim != 2 or V.shape[1] != 2 or not np.all(np.isfinite(V)):
            raise InvalidInputError("plant.drift", "must be one finite [vx, vy] row per robot")
        object.__setattr__(self, "velocities", tuple(map(tuple, V.tolist())))

    def velocity(self, t: float, positions: np.ndarray) -> np.ndarray:
        """The drift velocities (N x 2, m/s, world frame) at time ``t`` and ``positions``."""
        V = np.asarray(self.velocities)
        if len(V) != len(positions):
            raise InvalidInputError("plant.drift", f"needs {len(positions)} rows, got {len(V)}")
        return V


class Plant:
    """Base of the plants (see the module docstring)."""

    state_dim = 2

    def initial_state(self, scenario) -> np.ndarray:
        """The plant state at t = 0 (N x nx, world frame) from the scenario."""
        return np.array(scenario.initial_positions, dtype=float)

    def positions(self, state: np.ndarray) -> np.ndarray:
        """The positions the leader measures (N x 2, m): the controlled points."""
        return state[:, :2]

    def body_positions(self, state: np.ndarray) -> np.ndarray:
        """The robots' own positions (N x 2, m), for the metrics and the figures."""
        return state[:, :2]

    def apply(self, t: float, k: int, state: np.ndarray, command: np.ndarray, previous: np.ndarray, scenario):
        """Apply the commanded inputs at sample ``k``: ``(next state, inputs actually applied)`` after
        saturation and disturbances (world frame).
        """
        raise NotImplementedError

    def effort(self, applied: np.ndarray, state: np.ndarray) -> np.ndarray:
        """Per-robot effort at one sample (state before the step), summed by the energy metric:
        ``||u_i||`` (SPEC §5)."""
        return np.linalg.norm(applied, axis=-1)


@dataclass(frozen=True)
class SingleIntegratorPlant(Plant):
    """SPEC §1: rate-then-magnitude saturation of every robot's command (Euclidean norms; each
    follower's own limits when the problem has per-robot norm limits), then
    ``p(k+1) = p(k) + Te (u + d(t))`` with an optional disturbance ``d``."""

    disturbance: ConstantDrift | None = None

    def apply(self, t, k, state, command, previous, scenario):
        applied = saturate(command, previous, *scenario.robot_limits())
        velocity = applied if self.disturbance is None else applied + self.disturbance.velocity(t, state)
        return step(state, velocity, scenario.sample_time), applied


@dataclass(frozen=True)
class UnicyclePlant(Plant):
    """Followers are unicycles (state ``(x, y, θ)``, inputs ``(v, ω)`` clipped to the model's limits
    and rates); the leader stays a saturated single integrator (its θ follows its velocity)."""

    model: Unicycle = Unicycle()
    disturbance: ConstantDrift | None = None

    state_dim = 3

    def initial_state(self, scenario) -> np.ndarray:
        p = np.array(scenario.initial_positions, dtype=float)
        headings = np.zeros(len(p)) if scenario.initial_headings is None else np.asarray(scenario.initial_headings,
                                                                                          float)
        return np.column_stack([p, headings])

    def _saturate_followers(self, command, previous, Te):
        m = self.model
        lo_v = -m.v_max if m.v_min is None else m.v_min
        rate = np.array([m.a_max * Te, m.alpha_max * Te])
        u = previous + np.clip(command - previous, -rate, rate)
        return np.column_stack([np.clip(u[:, 0], lo_v, m.v_max), np.clip(u[:, 1], -m.omega_max, m.omega_max)])

    def _integrate(self, state, leader_velocity, follower_inputs, t, Te):
        nxt = np.array(state)
        nxt[0, :2] += Te * leader_velocity
        if np.linalg.norm(leader_velocity) > 1e-9:
            nxt[0, 2] = np.arctan2(leader_velocity[1], leader_velocity[0])
        nxt[1:] = self.model.step(state[1:], follower_inputs, Te)
        if self.disturbance is not None:
            nxt[:, :2] += Te * self.disturbance.velocity(t, state[:, :2])
        return nxt

    def apply(self, t, k, state, command, previous, scenario):
        Te = scenario.sample_time
        applied = np.empty_like(command)
        applied[0] = saturate(command[0], previous[0], scenario.v_lim, scenario.rate_limit)[0]
        applied[1:] = self._saturate_followers(command[1:], previous[1:], Te)
        return self._integrate(state, applied[0], applied[1:], t, Te), applied

    def effort(self, applied: np.ndarray, state: np.ndarray) -> np.ndarray:
        """``||u_0||`` for the leader, ``|v_i|`` for the unicycles (translational speed)."""
        out = np.abs(applied[:, 0]).astype(float)
        out[0] = np.linalg.norm(applied[0])
        return out


@dataclass(frozen=True)
class ModelPlant(Plant):
    """Followers that evolve by a prediction model's own step (a :class:`~relaxmpc.DiscreteTimeModel`,
    a double integrator, ...): state ``(x, y, ...)`` per robot, the extra states starting at zero;
    the commands saturated as in SPEC §1 (the change to ``a_lim Te``, then the input to ``v_lim``,
    Euclidean norms) and rotated into the world frame when the model's inputs are vectors. The
    leader stays a saturated single integrator (its extra states stay zero)."""

    model: object = None

    def __post_init__(self) -> None:
        if self.model is None or not hasattr(self.model, "step") or not hasattr(self.model, "state_dim"):
            raise InvalidInputError("plant.model", "a model plant needs the followers' model")
        if self.model.input_dim != 2:
            raise InvalidInputError("plant.model", "the closed loop handles planar inputs per robot")

    @property
    def state_dim(self) -> int:  # type: ignore[override]
        """The model's nx."""
        return self.model.state_dim

    def initial_state(self, scenario) -> np.ndarray:
        p = np.array(scenario.initial_positions, dtype=float)
        return np.column_stack([p, np.zeros((len(p), self.model.state_dim - 2))])

    def apply(self, t, k, state, command, previous, scenario):
        Te = scenario.sample_time
        applied = saturate(command, previous, *scenario.robot_limits())
        nxt = np.array(state)
        nxt[0, :2] = state[0, :2] + Te * applied[0]
        nxt[1:] = self.model.step(state[1:], applied[1:], Te)
        return nxt, applied


@dataclass(frozen=True)
class LookaheadUnicyclePlant(UnicyclePlant):
    """Unicycle followers driven through a look-ahead point ``p + ℓ (cos θ, sin θ)``: the leader
    measures the look-ahead points and commands their velocity u (holonomic), converted here to
    ``v = (cos θ, sin θ)·u`` and ``ω = (-sin θ, cos θ)·u / ℓ`` (feedback linearization), clipped to
    the unicycle's limits. The applied input reported back is the look-ahead velocity achieved."""

    lookahead: float = 0.3

    def __post_init__(self) -> None:
        if not np.isfinite(self.lookahead) or self.lookahead <= 0:
            raise InvalidInputError("plant.lookahead", f"must be positive, got {self.lookahead!r}")

    def positions(self, state):
        out = np.array(state[:, :2])
        th = state[1:, 2]
        out[1:] += self.lookahead * np.column_stack([np.cos(th), np.sin(th)])
        return out

    def apply(self, t, k, state, command, previous, scenario):
        Te, ell = scenario.sample_time, self.lookahead
        th = state[1:, 2]
        c, s = np.cos(th), np.sin(th)
        u = command[1:]
        wanted = np.column_stack([c * u[:, 0] + s * u[:, 1], (-s * u[:, 0] + c * u[:, 1]) / ell])
        prev_u = previous[1:]
        prev_vw = np.column_stack([c * prev_u[:, 0] + s * prev_u[:, 1], (-s * prev_u[:, 0] + c * prev_u[:, 1]) / ell])
        vw = self._saturate_followers(wanted, prev_vw, Te)
        applied = np.empty_like(command)
        applied[0] = saturate(command[0], previous[0], scenario.v_lim, scenario.rate_limit)[0]
        applied[1:] = np.column_stack([c * vw[:, 0] - s * ell * vw[:, 1], s * vw[:, 0] + c * ell * vw[:, 1]])
        return self._integrate(state, applied[0], vw, t, Te), applied

    def effort(self, applied: np.ndarray, state: np.ndarray) -> np.ndarray:
        """``|v_i|``: the look-ahead velocity projected on the heading."""
        out = np.linalg.norm(applied, axis=-1)
        th = state[1:, 2]
        out[1:] = np.abs(np.cos(th) * applied[1:, 0] + np.sin(th) * applied[1:, 1])
        return out


@dataclass(frozen=True)
class LossyChannel(Plant):
    """An imperfect link to the followers: each follower's input packet is lost with probability
    ``loss_probability`` at each sample (seeded, reproducible), and a lost packet holds the
    previous input. Wraps another plant."""

    plant: Plant = SingleIntegratorPlant()
    loss_probability: float = 0.1
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0 <= self.loss_probability < 1:
            raise InvalidInputError("plant.loss_probability", f"must be in [0, 1), got {self.loss_probability!r}")

    @property
    def state_dim(self):
        return self.plant.state_dim

    def initial_state(self, scenario):
        return self.plant.initial_state(scenario)

    def positions(self, state):
        return self.plant.positions(state)

    def body_positions(self, state):
        return self.plant.body_positions(state)

    def lost(self, k: int, n_robots: int) -> np.ndarray:
        """Which followers lose their packet at sample k (the leader computes its own input)."""
        draws = np.random.default_rng([self.seed, k]).random(n_robots)
        out = draws < self.loss_probability
        out[0] = False
        return out

    def apply(self, t, k, state, command, previous, scenario):
        command = np.array(command)
        lost = self.lost(k, len(command))
        command[lost] = previous[lost]
        return self.plant.apply(t, k, state, command, previous, scenario)

    def effort(self, applied, state):
        return self.plant.effort(applied, state)


PLANTS: Registry = Registry("plant")
"""Plants by name (scenario files build them with ``kind = NAME``)."""
PLANTS.register("single-integrator", SingleIntegratorPlant)
PLANTS.register("unicycle", UnicyclePlant)
PLANTS.register("lookahead-unicycle", LookaheadUnicyclePlant)
PLANTS.register("lossy-channel", LossyChannel)
PLANTS.register("model", ModelPlant)
