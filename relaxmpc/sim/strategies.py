"""Strategies: how the leader builds its MPC problem at each sample, from an :class:`MPCContext`
(everything in frame R). Shipped: ``"distance"`` (SPEC §3), ``"centroid"`` and ``"absolute"``
(Table III's absolute-position formalism), ``"distributed-distance"`` (the distance MPC solved by the
followers themselves, docs: distributed.md); a strategy is any function ``build(context) ->
MPCProblem`` registered in :data:`~relaxmpc.STRATEGIES`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..modelling.problems import AbsoluteMPC, CentroidMPC, DistanceMPC, MPCProblem
from ..registry import Registry


@dataclass
class MPCContext:
    """The data of one sample, in frame R.

    Attributes
    ----------
    scenario : Scenario
        The run's scenario.
    t : float
        Time of the sample (s).
    k : int
        Sample index.
    positions : array, shape (N, 2)
        Positions (the estimate, m), the leader at the origin.
    previous_inputs : array, shape (N, nu)
        Inputs applied at the previous sample.
    leader_inputs : array, shape (Np, 2)
        The leader's predicted inputs (m/s).
    initial_guess : array, shape (Nc, F, nu), or None
        The warm start (the previous plan shifted by one step).
    follower_states : array, shape (F, nx), or None
        Full follower states (headings, velocities) for models with more than positions.
    drift : array, shape (N, 2), or None
        Estimated disturbance velocities (m/s).
    estimate : Estimate
        The estimator's :class:`~relaxmpc.sim.estimators.Estimate` (world frame).
    rotation : array, shape (2, 2)
        Frame R to world (``u_world = u_R @ rotation.T``).
    """

    scenario: object
    t: float
    k: int
    positions: np.ndarray
    previous_inputs: np.ndarray
    leader_inputs: np.ndarray
    initial_guess: np.ndarray | None
    follower_states: np.ndarray | None
    drift: np.ndarray | None
    estimate: object
    rotation: np.ndarray

    @property
    def origin(self) -> np.ndarray:
        """Frame R's origin in the world: the leader's estimated position (m)."""
        return np.asarray(self.estimate.positions[0], dtype=float)

    def to_frame(self, points) -> np.ndarray:
        """World points (..., 2) in this sample's frame R, where the problem's positions live:
        ``(x - origin) @ rotation``. Frame R is fixed over the horizon, so a point fixed in the
        world is fixed in the prediction; it moves from one sample to the next."""
        return (np.asarray(points, dtype=float) - self.origin) @ self.rotation

    def to_world(self, points) -> np.ndarray:
        """Frame-R points (..., 2) in the world: the inverse of :meth:`to_frame`."""
        return np.asarray(points, dtype=float) @ self.rotation.T + self.origin

    def common(self) -> dict:
        """The fields every formation problem takes (data, horizons, weights, limits, model and
        the scenario's extra parts)."""
        return dict(positions=self.positions, previous_inputs=self.previous_inputs, leader_inputs=self.leader_inputs,
                    initial_guess=self.initial_guess, drift=self.drift, follower_states=self.follower_states,
                    **self.scenario.problem.problem_fields())


def distance_problem(context: MPCContext) -> MPCProblem:
    """The distance MPC of SPEC §3 on the scenario's formation graph."""
    return DistanceMPC.from_formation(context.scenario.formation, **context.common())


def centroid_problem(context: MPCContext) -> MPCProblem:
    """The centroid-position MPC with the formation's positions as P*."""
    return CentroidMPC.from_formation(context.scenario.formation, **context.common())


def absolute_problem(context: MPCContext) -> MPCProblem:
    """Each follower tracks its place in the formation drawn around the leader (Table III)."""
    return AbsoluteMPC.from_formation(context.scenario.formation, **context.common())


STRATEGIES: Registry = Registry("strategy")
"""Problem builders by strategy name."""
STRATEGIES.register("distance", distance_problem)
STRATEGIES.register("centroid", centroid_problem)
STRATEGIES.register("absolute", absolute_problem)
STRATEGIES.register("distributed-distance", distance_problem)
"""(``"distributed-distance"`` builds the same problem; :func:`relaxmpc.simulate` then solves it with a
:class:`~relaxmpc.DistributedController` from the scenario's ``distributed`` settings.)"""
