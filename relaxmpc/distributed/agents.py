"""One follower's side of a coordination scheme: what it solves in each phase of a round, what it
sends, and what it keeps from its neighbours' messages.

The same :class:`FollowerAgent` runs inside the leader's process (in-process transport) and in a
robot's own OS process (middleware), so both give the same closed loop. Messages carry world-frame
data; an agent turns them into the sample's frame R and shifts a late message by the samples it
missed.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..solvers import solve
from ..solvers.result import FEASIBILITY_TOL
from .local import Decomposition, admm_problem, best_response_problem
from .messages import Message
from .settings import DistributedSettings


def rotation(angle: float) -> np.ndarray:
    """The 2 x 2 rotation of ``angle`` (frame R to world: ``v_world = v_R @ rotation.T``)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])


@dataclass(frozen=True)
class SampleData:
    """What the leader broadcasts at the start of a sample.

    Attributes
    ----------
    k : int
        Sample index.
    heading : float
        The angle of frame R (rad).
    leader_world : array (2,)
        The leader's world position (frame R's origin).
    problem : DistanceMPC
        The fleet's problem in frame R: positions, previous inputs, the leader's predicted inputs,
        each follower's own warm start (``initial_guess``), limits, weights, model.
    """

    k: int
    heading: float
    leader_world: np.ndarray
    problem: object

    @property
    def rotation(self) -> np.ndarray:
        """Frame R's rotation (frame R to world)."""
        return rotation(self.heading)

    def path_to_world(self, path: np.ndarray) -> np.ndarray:
        """Positions (..., 2) from frame R to the world."""
        return np.asarray(path) @ self.rotation.T + self.leader_world

    def path_from_world(self, path: np.ndarray) -> np.ndarray:
        """World positions (..., 2) in this sample's frame R."""
        return (np.asarray(path) - self.leader_world) @ self.rotation

    def inputs_to_world(self, inputs: np.ndarray) -> np.ndarray:
        """Inputs from frame R to the world (the model says how its inputs rotate)."""
        return self.problem.model.inputs_from_frame(inputs, self.rotation)

    def inputs_from_world(self, inputs: np.ndarray) -> np.ndarray:
        """World inputs in this sample's frame R."""
        return self.problem.model.inputs_to_frame(inputs, self.rotation)


def shift_rows(values: np.ndarray, steps: int, extrapolate: bool) -> np.ndarray:
    """``values`` (T, ...) moved ``steps`` rows earlier; the tail holds the last row (inputs) or
    continues its last difference (positions)."""
    if steps <= 0:
        return np.array(values)
    T = len(values)
    steps = min(steps, T - 1) if T > 1 else 0
    out = np.concatenate([values[steps:], np.repeat(values[-1:], steps, axis=0)], axis=0)
    if extrapolate and T > 1:
        velocity = values[-1] - values[-2]
        out[T - steps:] += np.arange(1, steps + 1).reshape((-1,) + (1,) * (values.ndim - 1)) * velocity
    return out


def usable(result, problem) -> bool:
    """A local answer the agent may adopt: finite and feasible."""
    U = np.asarray(result.inputs, dtype=float)
    return (result.status not in ("solver_error", "infeasible", "invalid_input") and np.all(np.isfinite(U))
            and problem.constraint_violation(U) <= FEASIBILITY_TOL)


class FollowerAgent:
    """Follower ``robot``'s controller under ``settings``.

    Per sample: :meth:`begin` with the leader's broadcast, then for each phase of each round
    :meth:`act` (solve, return the message to send) and :meth:`receive` (a neighbour's message) or
    :meth:`missed` (a message that did not come); ``plan`` is the agent's plan (frame R).
    """

    def __init__(self, robot: int, settings: DistributedSettings, parts: Decomposition):
        self.robot = int(robot)
        self.settings = settings
        self.parts = parts
        self.mates = parts.followers_of(self.robot)
        self.pending: list[Message] = []  # messages not yet delivered (link delay)
        self.latest: dict[int, Message] = {}  # per neighbour: its newest plan/consensus message
        self.shares: dict[int, Message] = {}  # ADMM: this round's contributions to my plan
        self.workspace: dict = {}
        self.duals: np.ndarray | None = None
        self._duals_frame: SampleData | None = None
        self.events: list[str] = []
        self.solve_times: list[float] = []
        self.residual = np.inf
        self.primal = self.dual = 0.0  # ADMM: this round's primal and dual residuals
        self.rho = self.rho_used = float(settings.penalty)
        self.data: SampleData | None = None

    # ------------------------------------------------------------------ per sample
    def begin(self, data: SampleData) -> None:
        """Start sample ``data.k``: deliver the messages whose delay has passed, take the warm
        start, and (ADMM) set the copies and duals."""
        self.data, self.events, self.solve_times, self.residual = data, [], [], np.inf
        problem, i = data.problem, self.robot
        due = [m for m in self.pending if m.sample + self.settings.delay_samples <= data.k]
        self.pending = [m for m in self.pending if m.sample + self.settings.delay_samples > data.k]
        for m in due:
            self._keep(m)
        self.shares = {}
        if self.settings.warm_start and problem.initial_guess is not None:
            self.plan = np.array(problem.initial_guess[:, i - 1])
        else:
            self.plan = np.repeat(problem.previous_inputs[i][None], problem.control_horizon, axis=0)
        if self.settings.coordination == "admm":
            self.copies = np.stack([self.plan] + [self._neighbour_inputs(j) for j in self.mates], axis=1)
            self.x = np.array(self.copies)
            self.x_hat = np.array(self.copies)
            self.round = -1
            duals = np.zeros_like(self.copies)
            if self.settings.warm_start and self.duals is not None and self._duals_frame is not None:
                old = self._duals_frame
                world = old.inputs_to_world(self.duals)
                duals = data.inputs_from_world(shift_rows(world, data.k - old.k, extrapolate=False))
            self.duals = duals
            self._duals_frame = data

    def act(self, phase: str, round_: int, penalty: float | None = None) -> Message:
        """Do this robot's part of ``phase`` in round ``round_`` and return the message to send
        (ADMM: ``penalty`` is the round's ρ, which the leader balances)."""
        if penalty is not None:
            self.rho = float(penalty)
        if phase == "plan":
            return self._best_response(round_)
        if phase == "share":
            return self._admm_local(round_)
        if phase == "consensus":
            return self._admm_consensus(round_)
        raise ValueError(f"unknown phase {phase!r}")

    def receive(self, message: Message) -> None:
        """A neighbour's message arrives (it becomes usable after the link's delay)."""
        if self.data is not None and message.sample + self.settings.delay_samples <= self.data.k:
            self._keep(message)
        else:
            self.pending.append(message)

    def missed(self, sender: int, phase: str, round_: int, why: str) -> None:
        """A message from ``sender`` did not come (``why``: lost, out); the agent holds the last it has."""
        self.events.append(f"k={self.data.k} round {round_} {phase}: robot {self.robot} missed robot {sender} "
                           f"({why}); holds its last message")

    def finish(self) -> np.ndarray:
        """End of the sample: the plan to apply (Nc, nu), frame R; ADMM keeps its duals.

        Under ADMM the robot applies its own local solution ``x_ii``, which meets its limits;
        the consensus value z (the average of the copies plus duals) equals it once the rounds
        have converged, but may leave the limits before."""
        if self.settings.coordination == "admm" and self.round >= 0:
            self._dual_step(self.round)
            return np.array(self.x[:, 0])
        return self.plan

    # ------------------------------------------------------------------ helpers
    def _keep(self, m: Message) -> None:
        if m.phase == "share":
            if self.data is not None and m.sample == self.data.k:
                self.shares[m.sender] = m
            return
        old = self.latest.get(m.sender)
        if old is None or (m.sample, m.round) >= (old.sample, old.round):
            self.latest[m.sender] = m

    def _neighbour_inputs(self, j: int) -> np.ndarray:
        data, m = self.data, self.latest.get(j)
        if m is None or "inputs" not in m.arrays:
            return np.repeat(data.problem.previous_inputs[j][None], data.problem.control_horizon, axis=0)
        return data.inputs_from_world(shift_rows(m.arrays["inputs"], data.k - m.sample, extrapolate=False))

    def _neighbour_path(self, j: int) -> np.ndarray:
        data, m = self.data, self.latest.get(j)
        problem = data.problem
        if m is None or "path" not in m.arrays:  # nothing heard yet: j holds its previous input
            steps = problem.sample_time * np.arange(1, problem.prediction_horizon + 1)[:, None]
            return problem.positions[j] + steps * problem.previous_inputs[j]
        return data.path_from_world(shift_rows(m.arrays["path"], data.k - m.sample, extrapolate=True))

    def _solve(self, local, guess):
        started = time.perf_counter()
        result = solve(local, method=self.settings.local_method, initial_guess=guess, workspace=self.workspace)
        self.solve_times.append(time.perf_counter() - started)
        if not usable(result, local):
            self.events.append(f"k={self.data.k}: robot {self.robot}'s local solve ended {result.status}; "
                               "keeps its plan")
            return None
        return np.asarray(result.inputs, dtype=float)

    def _best_response(self, round_: int) -> Message:
        data = self.data
        paths = {j: self._neighbour_path(j) for j in self.mates}
        local = best_response_problem(data.problem, self.parts, self.robot, paths)
        answer = self._solve(local, self.plan[:, None, :])
        theta = self.settings.theta
        new = self.plan if answer is None else (1 - theta) * self.plan + theta * answer[:, 0]
        self.residual = float(np.max(np.abs(new - self.plan)))
        self.plan = new
        path = local.predict(new[:, None, :]).positions[:, 1]
        return Message(self.robot, data.k, round_, "plan", self.residual,
                       {"path": data.path_to_world(path), "inputs": data.inputs_to_world(new)})

    def _refresh_copies(self, round_: int | None = None) -> np.ndarray:
        """The copies' consensus values from the owners' latest messages; which are fresh (the
        owner's consensus of round ``round_`` of this sample; the robot's own always is)."""
        self.copies[:, 0] = self.plan
        fresh = np.ones(1 + len(self.mates), dtype=bool)
        for a, j in enumerate(self.mates):
            self.copies[:, a + 1] = self._neighbour_inputs(j)
            m = self.latest.get(j)
            fresh[a + 1] = (m is not None and m.phase == "consensus" and m.sample == self.data.k
                            and m.round == round_)
        return fresh

    def _dual_step(self, round_: int) -> None:
        """``y += ρ (x̂ - z)`` on the copies whose owner's consensus of ``round_`` arrived; a copy
        whose owner was not heard keeps its dual (a stale z must not drive it)."""
        fresh = self._refresh_copies(round_)
        step = self.rho_used * (self.x_hat - self.copies)
        self.duals[:, fresh] += step[:, fresh]

    def _admm_local(self, round_: int) -> Message:
        data, rho = self.data, self.rho
        if round_ > 0:  # the dual step of the previous round (with its ρ), now that its consensus is known
            self._dual_step(round_ - 1)
        self.rho_used, self.round = rho, round_
        reference = self.copies - self.duals / rho
        local = admm_problem(data.problem, self.parts, self.robot, reference, rho)
        answer = self._solve(local, self.x)
        if answer is not None:
            self.x = answer
        alpha = self.settings.relaxation
        self.x_hat = alpha * self.x + (1 - alpha) * self.copies  # over-relaxation (α = 1: plain ADMM)
        self.contribution = self.x_hat + self.duals / rho
        self.shares = {}
        return Message(self.robot, data.k, round_, "share", 0.0,
                       {f"to{j}": data.inputs_to_world(self.contribution[:, a + 1]) for a, j in enumerate(self.mates)})

    def _admm_consensus(self, round_: int) -> Message:
        data = self.data
        values = [self.contribution[:, 0]]
        for j in self.mates:
            m = self.shares.get(j)
            if m is not None and m.round == round_ and f"to{self.robot}" in m.arrays:
                values.append(data.inputs_from_world(m.arrays[f"to{self.robot}"]))
        new = np.mean(values, axis=0)
        self.primal = float(np.max(np.abs(self.x_hat[:, 0] - new)))
        self.dual = float(self.rho_used * np.max(np.abs(new - self.plan)))
        self.residual = max(self.primal, self.dual / self.rho_used)
        self.plan = new
        return Message(self.robot, data.k, round_, "consensus", self.residual, {"inputs": data.inputs_to_world(new)})


def phases(settings: DistributedSettings, parts: Decomposition) -> tuple:
    """The phases of one round: ``((phase, robots that act), ...)``."""
    everyone = tuple(range(1, parts.n_robots))
    if settings.coordination == "jacobi":
        return (("plan", everyone),)
    if settings.coordination == "gauss-seidel":
        return tuple(("plan", colour) for colour in parts.colours())
    return (("share", everyone), ("consensus", everyone))
