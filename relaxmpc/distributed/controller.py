"""The leader's side of the distributed distance MPC: at each sample it broadcasts the fleet's data,
runs the coordination rounds over a transport, stops them (fixed count or all residuals below the
tolerance) and returns the followers' plans as the sample's :class:`~relaxmpc.SolveResult`.

Its ``objective`` is the centralized J of the stacked plans (the same J every method reports);
``status`` is ``"optimal"`` only when the rounds converged to a feasible plan, else
``"max_iterations"``. ``stats["distributed"]`` holds the sample's rounds, messages, bytes, largest
local solve time and, with ``measure_gap``, the centralized SCP's J from the same warm start.
"""

from __future__ import annotations

import time

import numpy as np

from ..errors import InvalidInputError
from ..solvers import solve
from ..solvers.result import FEASIBILITY_TOL, SolveResult
from .agents import SampleData, phases
from .local import Decomposition, check_decomposable
from .settings import DistributedSettings
from .transport import InProcessFleet


class DistributedController:
    """Distributed distance MPC for :func:`relaxmpc.simulate` (``controller=``).

    Parameters
    ----------
    settings : DistributedSettings, optional
    fleet_factory : callable, optional
        ``fleet_factory(settings, decomposition) -> Fleet``; default by ``settings.transport``.
    """

    def __init__(self, settings: DistributedSettings | None = None, fleet_factory=None):
        self.settings = settings or DistributedSettings()
        self.fleet_factory = fleet_factory
        self.fleet = None
        self._parts: Decomposition | None = None
        self.events: list[str] = []
        self._sample = -1
        self._rho = float(self.settings.penalty)

    def reset(self, scenario=None) -> None:
        """Forget every robot's state (a new run)."""
        self.close()
        self.events, self._sample, self._rho = [], -1, float(self.settings.penalty)

    def close(self) -> None:
        """Stop the fleet (a middleware fleet's processes end)."""
        if self.fleet is not None:
            self.fleet.close()
        self.fleet, self._parts = None, None

    def _fleet_for(self, parts: Decomposition):
        if self.fleet is not None and parts == self._parts:
            return self.fleet
        self.close()
        factory = self.fleet_factory
        if factory is None and self.settings.transport == "zenoh":
            from .zenoh_ import ZenohFleet as factory
        self.fleet = (factory or InProcessFleet)(self.settings, parts)
        self._parts = parts
        return self.fleet

    def __call__(self, problem, context=None) -> SolveResult:
        """The fleet's plan for ``problem`` (frame R) at the sample ``context`` describes
        (:class:`~relaxmpc.sim.strategies.MPCContext`; without one, the next sample of a run
        whose frame R is the world frame)."""
        check_decomposable(problem)
        started = time.perf_counter()
        s = self.settings
        parts = Decomposition.of(problem)
        fleet = self._fleet_for(parts)
        if context is None:
            self._sample += 1
            data = SampleData(self._sample, 0.0, np.zeros(2), problem)
        else:
            self._sample = int(context.k)
            data = SampleData(int(context.k), float(np.arctan2(context.rotation[1, 0], context.rotation[0, 0])),
                              np.array(context.estimate.positions[0], dtype=float), problem)
        fleet.begin(data)
        schedule = phases(s, parts)
        residual, rounds = np.inf, 0
        stall = StallWatch(STALL_WINDOW, STALL_FACTOR)
        floor = 0.0  # ADMM: a penalty that stalled this sample is not returned to
        for r in range(s.round_cap):
            reports: dict = {}
            for phase, robots in schedule:
                reports.update(fleet.phase(phase, robots, r, self._rho))
            rounds = r + 1
            residual = max((v[0] for v in reports.values()), default=0.0)
            if s.rounds == "converged" and residual < s.tolerance:
                break
            if s.coordination == "admm" and s.adaptive_penalty and reports:
                primal, dual = max(v[1] for v in reports.values()), max(v[2] for v in reports.values())
                if stall.stalled(max(primal, dual / self._rho)) and primal >= dual / self._rho:
                    self._rho = floor = min(2.0 * self._rho, 1e3 * s.penalty)  # too small to converge
                else:
                    self._rho = max(floor, balanced_penalty(self._rho, primal, dual, s.penalty))
        plans = fleet.finish()
        traffic = fleet.traffic
        U = problem.default_guess()
        for i, plan in plans.items():
            U[:, i - 1] = plan
        elapsed = time.perf_counter() - started
        J = problem.objective(U)
        feasible = problem.constraint_violation(U) <= FEASIBILITY_TOL and np.all(np.isfinite(U))
        converged = residual < s.tolerance and not traffic.out
        status = "optimal" if (converged and feasible and np.isfinite(J)) else "max_iterations"
        self.events.extend(traffic.events)
        stats = {"rounds": rounds, "residual": float(residual), "messages": traffic.messages, "bytes": traffic.bytes,
                 "max_local_solve_s": max(traffic.solve_times, default=0.0), "local_solves": len(traffic.solve_times),
                 "events": list(traffic.events), "robots_out": sorted(traffic.out), "penalty": self._rho}
        if s.measure_gap:
            central = solve(problem, method="scp-local", initial_guess=problem.default_guess())
            stats["central_objective"] = float(central.objective)
            stats["j_gap"] = relative_gap(J, central.objective)
        message = (f"{s.coordination}: {rounds} round(s), residual {residual:.2e}"
                   + (f", robots out: {sorted(traffic.out)}" if traffic.out else ""))
        return SolveResult(status, float(J), U, rounds, elapsed, method=f"distributed-{s.coordination}",
                           solver=f"{s.local_method} over {s.transport}", message=message,
                           stats={"distributed": stats})


# ADMM: ρ doubles when the residual has not fallen 10 % in 10 rounds while the primal part dominates,
# and residual balancing does not take it below that value again within the sample
STALL_WINDOW, STALL_FACTOR = 10, 0.9


class StallWatch:
    """Whether a residual has failed to fall below ``factor`` times its value ``window`` rounds
    earlier (then the window restarts)."""

    def __init__(self, window: int, factor: float):
        self.window, self.factor, self.values = window, factor, []

    def stalled(self, value: float) -> bool:
        """Record this round's residual; whether it has stalled (the window then restarts)."""
        self.values.append(value)
        if len(self.values) > self.window and value > self.factor * self.values[-1 - self.window]:
            self.values = []
            return True
        return False


def balanced_penalty(rho: float, primal: float, dual: float, initial: float, mu: float = 10.0,
                     tau: float = 2.0) -> float:
    """ADMM residual balancing (Boyd et al. 2011, §3.4.1): ρ times ``tau`` when the primal residual
    exceeds ``mu`` times the dual one, divided by ``tau`` in the opposite case, kept within
    [1e-3, 1e3] times the initial ρ. With unscaled duals a new ρ needs no dual rescaling."""
    if primal > mu * dual:
        rho = rho * tau
    elif dual > mu * primal:
        rho = rho / tau
    return float(min(max(rho, 1e-3 * initial), 1e3 * initial))


def relative_gap(value: float, reference: float) -> float:
    """``(value - reference) / |reference|`` (positive: the distributed plan costs more)."""
    if not (np.isfinite(value) and np.isfinite(reference)):
        return float("nan")
    return float((value - reference) / max(abs(reference), 1e-12))


def controller_for(settings) -> DistributedController:
    """A controller from settings, a dict of them, or None (the defaults)."""
    if settings is None:
        return DistributedController()
    if isinstance(settings, dict):
        return DistributedController(DistributedSettings.from_dict(settings))
    if isinstance(settings, DistributedSettings):
        return DistributedController(settings)
    raise InvalidInputError("distributed", f"must be DistributedSettings or a table, got {type(settings).__name__}")
