"""Transports: how the leader runs the followers' phases and how their messages travel.

A transport is a fleet of :class:`~relaxmpc.distributed.agents.FollowerAgent` reached through
:class:`Fleet` (``begin`` a sample, run a ``phase``, ``finish``). :class:`InProcessFleet` keeps
the agents in the leader's process (deterministic, the default); the Zenoh fleet
(:mod:`relaxmpc.distributed.zenoh_`) runs each in its own OS process. Both send every message
through the same :class:`Link` (seeded losses; the receiving agent applies the delay), so they give
the same closed loop.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from .agents import FollowerAgent, SampleData
from .local import Decomposition
from .messages import Message
from .settings import DistributedSettings

PHASE_CODES = {"plan": 1, "share": 2, "consensus": 3}


@dataclass(frozen=True)
class Link:
    """The robot-to-robot channel: each message is lost with ``loss_probability``, drawn from
    ``seed`` and the message's (sample, round, phase, sender, recipient), so that every process
    draws the same losses."""

    loss_probability: float = 0.0
    seed: int = 0

    def lost(self, k: int, round_: int, phase: str, sender: int, recipient: int) -> bool:
        """Whether the message of ``sender`` to ``recipient`` in this sample, round and phase is lost."""
        if self.loss_probability <= 0:
            return False
        draw = np.random.default_rng([self.seed, k, round_, PHASE_CODES[phase], sender, recipient]).random()
        return bool(draw < self.loss_probability)


@dataclass
class Traffic:
    """What one sample sent: robot-to-robot messages and their bytes, the local solve times,
    and the events (missed messages, robots out)."""

    messages: int = 0
    bytes: int = 0
    solve_times: list = field(default_factory=list)
    events: list = field(default_factory=list)
    out: set = field(default_factory=set)


class Fleet(Protocol):
    """The followers as the leader reaches them."""

    traffic: Traffic

    def begin(self, data: SampleData) -> None:
        """Broadcast the sample."""

    def phase(self, phase: str, robots: tuple, round_: int, penalty: float | None = None) -> dict:
        """Run one phase on ``robots`` (ADMM: with penalty ρ): ``{robot: (residual, primal,
        dual)}`` of those that answered."""

    def finish(self) -> dict:
        """``{robot: plan (Nc, nu), frame R}`` of the robots that answered."""

    def close(self) -> None:
        """Stop the fleet."""


def deliver(message: Message, recipients, link: Link, traffic: Traffic, send, missed) -> None:
    """Send ``message`` to each recipient through ``link``: ``send(recipient, payload)`` or, when
    the link drops it, ``missed(recipient)``; counts the traffic."""
    for j in recipients:
        if link.lost(message.sample, message.round, message.phase, message.sender, j):
            missed(j)
            continue
        payload = message.for_recipient(j).encode()
        traffic.messages += 1
        traffic.bytes += len(payload)
        send(j, payload)


def report(agent: FollowerAgent) -> tuple:
    """What a robot tells the leader after a phase: (residual, primal, dual)."""
    return float(agent.residual), float(agent.primal), float(agent.dual)


class InProcessFleet:
    """Every follower's agent in this process; messages are encoded and decoded as on a wire."""

    def __init__(self, settings: DistributedSettings, parts: Decomposition):
        self.settings, self.parts = settings, parts
        self.link = Link(settings.loss_probability, settings.seed)
        self.agents = {i: FollowerAgent(i, settings, parts) for i in range(1, parts.n_robots)}
        self.traffic = Traffic()

    def begin(self, data: SampleData) -> None:
        """Start the sample on every agent."""
        self.traffic = Traffic()
        for agent in self.agents.values():
            agent.begin(data)

    def phase(self, phase: str, robots: tuple, round_: int, penalty: float | None = None) -> dict:
        """The robots act, then their messages are delivered through the link."""
        sent = [self.agents[i].act(phase, round_, penalty) for i in robots]
        for message in sent:
            i = message.sender
            deliver(message, self.parts.followers_of(i), self.link, self.traffic,
                    lambda j, payload: self.agents[j].receive(Message.decode(payload)),
                    lambda j, i=i: self.agents[j].missed(i, phase, round_, "lost"))
        return {m.sender: report(self.agents[m.sender]) for m in sent}

    def finish(self) -> dict:
        """Every agent's plan; the sample's solve times and events join the traffic."""
        plans = {i: agent.finish() for i, agent in self.agents.items()}
        for agent in self.agents.values():
            self.traffic.solve_times.extend(agent.solve_times)
            self.traffic.events.extend(agent.events)
        return plans

    def close(self) -> None:
        """Nothing to stop in-process."""

