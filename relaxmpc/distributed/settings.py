"""The settings of the distributed distance MPC: coordination scheme, rounds, damping/penalty,
warm start, local method, transport and link model."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from ..errors import InvalidInputError

COORDINATIONS = ("jacobi", "gauss-seidel", "admm")
TRANSPORTS = ("inproc", "zenoh")


@dataclass(frozen=True)
class DistributedSettings:
    """How the followers coordinate (TOML table ``[distributed]``).

    Attributes
    ----------
    coordination : {"jacobi", "gauss-seidel", "admm"}
        Best responses all at once (damped), colour by colour, or consensus ADMM.
    rounds : int or "converged"
        Rounds per sample: a fixed count, or until every robot's residual is below ``tolerance``
        (at most ``max_rounds``).
    tolerance : float
        The residual (largest input change, m/s; for ADMM also the largest disagreement of a
        copy with its owner's plan) below which the rounds stop.
    max_rounds : int
        The cap of ``rounds = "converged"`` (default 1000: ADMM's transient samples of a 20-robot
        grid take 700-1,000 rounds).
    damping : float or None
        Jacobi / Gauss–Seidel: the new plan is ``(1 - θ) old + θ best response``; default 0.5
        for Jacobi, 1 for Gauss–Seidel.
    penalty : float
        ADMM's initial ρ.
    adaptive_penalty : bool
        ADMM: balance ρ between rounds from the fleet's largest primal and dual residuals, and
        double it when the residual stalls (never balancing below a stalled value again within the
        sample; docs: distributed.md)
        (Boyd et al. 2011, §3.4.1; the leader broadcasts it with each round).
    relaxation : float
        ADMM's over-relaxation α in (0, 2): the copies enter the consensus and the dual step as
        ``α x + (1 - α) z̄``. 1, the default, is plain ADMM; Boyd et al. (2011, §3.4.3)
        recommend 1.5-1.8 for convex problems, but on this nonconvex one α = 1.6 can diverge
        where α = 1 converges.
    warm_start : bool
        Start each sample from the previous plans shifted by one step (and, for ADMM, the
        previous duals shifted); otherwise from the previous inputs held and zero duals.
    local_method : str
        The :data:`~relaxmpc.METHODS` entry that solves each local problem.
    transport : {"inproc", "zenoh"}
        In-process (deterministic, the default) or one OS process per follower over Zenoh.
    delay_samples : int
        Robot-to-robot messages arrive this many samples late (0: within the round).
    loss_probability : float
        Each robot-to-robot message is lost with this probability (seeded).
    seed : int
        Seed of the losses.
    measure_gap : bool
        Also solve the centralized problem from the same warm start at every sample, to log the
        gap of the distributed plan's J to it (costs one central solve per sample).
    timeout_s : float
        Middleware only: how long the leader waits for a robot in one phase before it counts
        the robot as out (the robot's neighbours then hold its last plan).
    """

    coordination: str = "admm"
    rounds: int | str = "converged"
    tolerance: float = 1e-5
    max_rounds: int = 1000
    damping: float | None = None
    penalty: float = 2.0
    adaptive_penalty: bool = True
    relaxation: float = 1.0
    warm_start: bool = True
    local_method: str = "scp-local"
    transport: str = "inproc"
    delay_samples: int = 0
    loss_probability: float = 0.0
    seed: int = 0
    measure_gap: bool = True
    timeout_s: float = 5.0

    def __post_init__(self) -> None:
        where = "distributed."
        if self.coordination not in COORDINATIONS:
            raise InvalidInputError(f"{where}coordination", f"must be one of {', '.join(COORDINATIONS)}, "
                                                            f"got {self.coordination!r}"[:160])
        if self.transport not in TRANSPORTS:
            raise InvalidInputError(f"{where}transport", f"must be one of {', '.join(TRANSPORTS)}, "
                                                         f"got {self.transport!r}"[:160])
        if self.rounds != "converged" and (isinstance(self.rounds, bool) or not isinstance(self.rounds, int)
                                           or self.rounds < 1):
            raise InvalidInputError(f"{where}rounds", f"must be a positive integer or 'converged', got "
                                                      f"{self.rounds!r}"[:160])
        _integer(f"{where}max_rounds", self.max_rounds, 1)
        _integer(f"{where}delay_samples", self.delay_samples, 0)
        _integer(f"{where}seed", self.seed, 0)
        _real(f"{where}tolerance", self.tolerance, positive=True)
        _real(f"{where}penalty", self.penalty, positive=True)
        _real(f"{where}timeout_s", self.timeout_s, positive=True)
        if self.damping is not None:
            theta = _real(f"{where}damping", self.damping, positive=True)
            if theta > 1:
                raise InvalidInputError(f"{where}damping", f"must be in (0, 1], got {self.damping!r}")
        alpha = _real(f"{where}relaxation", self.relaxation, positive=True)
        if alpha >= 2:
            raise InvalidInputError(f"{where}relaxation", f"must be in (0, 2), got {self.relaxation!r}")
        p = _real(f"{where}loss_probability", self.loss_probability)
        if not 0 <= p < 1:
            raise InvalidInputError(f"{where}loss_probability", f"must be in [0, 1), got {self.loss_probability!r}")
        for name in ("warm_start", "measure_gap", "adaptive_penalty"):
            if not isinstance(getattr(self, name), bool):
                raise InvalidInputError(f"{where}{name}", f"must be true or false, got {getattr(self, name)!r}")
        if not isinstance(self.local_method, str):
            raise InvalidInputError(f"{where}local_method", "must be a method name")

    @property
    def theta(self) -> float:
        """The damping θ in use."""
        if self.damping is not None:
            return float(self.damping)
        return 0.5 if self.coordination == "jacobi" else 1.0

    @property
    def round_cap(self) -> int:
        """The most rounds a sample may run."""
        return self.max_rounds if self.rounds == "converged" else int(self.rounds)

    @classmethod
    def from_dict(cls, data: dict, where: str = "distributed") -> DistributedSettings:
        """Settings from a TOML/JSON table; unknown keys are refused by name."""
        if not isinstance(data, dict):
            raise InvalidInputError(where, "must be a table")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise InvalidInputError(f"{where}.{unknown[0]}", f"unknown key; known: {', '.join(sorted(known))}")
        return cls(**data)

    def to_dict(self) -> dict:
        """The settings as a JSON-friendly dict (what a robot process is started with)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


def _integer(name: str, value, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise InvalidInputError(name, f"must be an integer >= {low}, got {value!r}"[:160])
    return int(value)


def _real(name: str, value, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise InvalidInputError(name, f"must be a number, got {value!r}"[:160])
    out = float(value)
    if not np.isfinite(out) or (positive and out <= 0):
        raise InvalidInputError(name, f"must be {'positive and ' if positive else ''}finite, got {value!r}")
    return out
