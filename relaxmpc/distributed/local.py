"""How the centralized distance MPC splits into the robots' local problems (docs: distributed.md).

Follower i owns its inputs U_i. Its *best-response* problem (Jacobi, Gauss–Seidel) is the part of
J that depends on U_i with every other robot's predicted trajectory fixed: the leader edge (a
:class:`~relaxmpc.modelling.terms.DistanceTracking` term on the robots [leader, i]), the edges to
follower neighbours (:class:`~relaxmpc.distributed.terms.NeighbourDistances`, their trajectories as
data) and its own input rate. Its *ADMM* problem holds copies of its follower neighbours' inputs as
variables: robots [leader, i, neighbours], the leader edge at weight q, each follower edge at q/2
(the other half is the neighbour's), its own rate only, and the proximal term ρ/2 ||x - z̄ + y/ρ||².
Summed over the robots, the local costs are the centralized J wherever the copies agree.

Every local problem is an ordinary :class:`~relaxmpc.MPCProblem` (the central problem's model,
limits, drift and follower states, restricted to its robots), solved by :func:`relaxmpc.solve`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ..errors import UnsupportedProblemError
from ..modelling.problems import DistanceMPC, MPCProblem
from ..modelling.terms import DistanceTracking, InputRate
from .terms import FollowerInputRate, InputProximal, NeighbourDistances


def check_decomposable(problem) -> None:
    """The distributed strategy splits the distance tracking and input-rate terms; anything else
    is refused by name (an :class:`~relaxmpc.UnsupportedProblemError`)."""
    if not isinstance(problem, DistanceMPC):
        raise UnsupportedProblemError("distributed-distance", [f"a {problem.kind!r} problem (it splits a distance "
                                                               "MPC)"])
    parts = [f"{item.describe()} (it splits distance tracking and input rate, and keeps each robot's input limits)"
             for item in (*problem.extra_costs, *problem.extra_constraints)]
    if parts:
        raise UnsupportedProblemError("distributed-distance", parts)


@dataclass(frozen=True)
class Decomposition:
    """The fleet's graph as each follower sees it: who its neighbours are and at what distances.

    Attributes
    ----------
    n_robots : int
    edges : tuple of (i, j)
    distances : tuple of float
        d* per edge (m).
    """

    n_robots: int
    edges: tuple
    distances: tuple

    @classmethod
    def of(cls, problem: DistanceMPC) -> Decomposition:
        """The decomposition of a distance problem."""
        check_decomposable(problem)
        return cls(problem.n_robots, tuple(tuple(e) for e in problem.edges),
                   tuple(float(d) for d in problem.desired_distances))

    @cached_property
    def neighbours(self) -> dict:
        """``{i: ((j, d_ij), ...)}`` for every robot, sorted by j."""
        out: dict = {i: [] for i in range(self.n_robots)}
        for (a, b), d in zip(self.edges, self.distances):
            out[a].append((b, d))
            out[b].append((a, d))
        return {i: tuple(sorted(v)) for i, v in out.items()}

    def followers_of(self, i: int) -> tuple:
        """Follower neighbours of robot i (the leader excluded), sorted."""
        return tuple(j for j, _ in self.neighbours[i] if j != 0)

    def leader_distance(self, i: int) -> float | None:
        """d* of the edge (leader, i), None when i does not see the leader."""
        return next((d for j, d in self.neighbours[i] if j == 0), None)

    def colours(self) -> tuple:
        """A greedy colouring of the follower graph (robots of one colour share no edge): the
        Gauss–Seidel order, colour by colour."""
        colour: dict = {}
        for i in range(1, self.n_robots):
            used = {colour[j] for j in self.followers_of(i) if j in colour}
            colour[i] = next(c for c in range(self.n_robots) if c not in used)
        n = max(colour.values()) + 1
        return tuple(tuple(i for i in range(1, self.n_robots) if colour[i] == c) for c in range(n))


def _restricted(central: DistanceMPC, robots: list, costs: tuple, guess) -> MPCProblem:
    """``central``'s data restricted to ``robots`` (row 0 the leader), with ``costs``."""
    idx = np.asarray(robots)
    followers = idx[1:] - 1
    return MPCProblem(
        positions=central.positions[idx], previous_inputs=central.previous_inputs[idx],
        leader_inputs=central.leader_inputs, prediction_horizon=central.prediction_horizon,
        control_horizon=central.control_horizon, sample_time=central.sample_time, costs=costs,
        constraints=(central.input_limits,), model=central.model, initial_guess=guess,
        follower_states=None if central.follower_states is None else central.follower_states[followers],
        drift=None if central.drift is None else central.drift[idx])


def best_response_problem(central: DistanceMPC, parts: Decomposition, i: int, neighbour_paths: dict,
                          guess: np.ndarray | None = None) -> MPCProblem:
    """Follower i's best-response problem on robots [leader, i].

    Parameters
    ----------
    central : DistanceMPC
        The fleet's problem at this sample (frame R).
    parts : Decomposition
    i : int
        The follower (1..N-1).
    neighbour_paths : dict
        ``{j: (Np, 2) array}``: the follower neighbours' predicted positions at k = 1..Np (frame R).
    guess : array (Nc, nu), optional
        Start of the local solve.
    """
    costs: list = []
    d0 = parts.leader_distance(i)
    if d0 is not None:
        costs.append(DistanceTracking(edges=((0, 1),), distances=np.array([d0]), weight=central.q))
    mates = parts.followers_of(i)
    if mates:
        dist = dict(parts.neighbours[i])
        T = np.stack([neighbour_paths[j] for j in mates], axis=1)
        costs.append(NeighbourDistances(trajectories=T, distances=np.array([dist[j] for j in mates]), robot=1,
                                        weight=central.q))
    costs.append(InputRate(weight=central.r))
    return _restricted(central, [0, i], tuple(costs), None if guess is None else np.asarray(guess)[:, None, :])


def admm_problem(central: DistanceMPC, parts: Decomposition, i: int, reference: np.ndarray, rho: float,
                 guess: np.ndarray | None = None) -> MPCProblem:
    """Follower i's ADMM problem on robots [leader, i, its follower neighbours].

    Parameters
    ----------
    reference : array (Nc, 1 + d, nu)
        ``z̄ - y/ρ`` for i and its d follower neighbours (in that order).
    rho : float
        The ADMM penalty ρ.
    guess : array (Nc, 1 + d, nu), optional
    """
    mates = parts.followers_of(i)
    costs: list = []
    d0 = parts.leader_distance(i)
    if d0 is not None:
        costs.append(DistanceTracking(edges=((0, 1),), distances=np.array([d0]), weight=central.q))
    if mates:
        dist = dict(parts.neighbours[i])
        costs.append(DistanceTracking(edges=tuple((1, 2 + a) for a in range(len(mates))),
                                      distances=np.array([dist[j] for j in mates]), weight=central.q / 2))
    costs.append(FollowerInputRate(weights=(central.r,) + (0.0,) * len(mates)))
    costs.append(InputProximal(reference=reference, weight=rho / 2))
    return _restricted(central, [0, i, *mates], tuple(costs), guess)


def predicted_positions(problem: MPCProblem, inputs: np.ndarray) -> np.ndarray:
    """Every follower's predicted positions (Np, F, 2) for the inputs (Nc, F, nu) of ``problem``."""
    return problem.predict(inputs).positions[:, 1:, :]
