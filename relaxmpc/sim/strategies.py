"""Strategies: how the leader builds its MPC problem at each sample, from an :class:`MPCContext`
(everything in frame R). Shipped: ``"distance"`` (SPEC §3), ``"centroid"`` and ``"absolute"``
(Table III's absolute-position formalism); a strategy is any function ``build(context) ->
MPCProblem`` registered in :data:`STRATEGIES`."""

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
    t : float, k : int
        Time and sample index.
    positions : (N, 2) positions (the estimate), leader at the origin.
    previous_inputs : (N, nu) inputs applied at the previous sample.
    leader_inputs : (Np, 2) the leader's predicted inputs.
    initial_guess : (Nc, F, nu) or None: the warm start (previous plan shifted).
    follower_states : (F, nx) or None: full follower states (e.g. headings) for models with more
        than positions.
    drift : (N, 2) or None: estimated disturbance velocities.
    estimate : the estimator's :class:`~relaxmpc.sim.estimators.Estimate` (world frame).
    rotation : (2, 2): frame R to world (``u_world = u_R @ rotation.T``).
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
