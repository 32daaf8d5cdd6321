"""SCP started from a convex relaxation's candidate (``scp-relaxed``)."""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

from ..errors import InvalidInputError
from ..modelling.capabilities import Capabilities


def _relaxable(problem) -> list[str]:
    from ..relaxations import PAPER_DISTANCE

    return PAPER_DISTANCE.unsupported(problem)


RELAXED_CAPABILITIES = Capabilities(check=_relaxable)


@dataclass(frozen=True)
class RelaxedSCPSettings:
    """``relaxation``: a registered relaxation (the "norm" input set falls back to "shor" for the
    box-only ones); ``solver``: its SDP solver."""

    relaxation: str = "shor-rlt"
    solver: str = "clarabel"

    def __post_init__(self) -> None:
        from ..relaxations import RELAXATIONS

        RELAXATIONS[self.relaxation]  # an unknown name: the registry's error
        if not isinstance(self.solver, str):
            raise InvalidInputError("scp-relaxed.solver", f"must be a name, got {self.solver!r}")


def solve_scp_relaxed(problem, request):
    """Bound the problem, then run SCP from the relaxation's (projected) candidate alone; the
    result carries the bound in ``stats``. SCP from a feasible start never increases J."""
    from ..relaxations import RELAXATIONS, bound
    from .scp import SCPSettings, solve_scp

    settings = request.settings
    start_time = time.perf_counter()
    name = settings.relaxation
    if not RELAXATIONS[name].capabilities.input_sets >= {problem.input_set}:
        name = "shor"
    b = bound(problem, name, settings.solver)
    start = b.candidate.reshape(-1) if b.candidate is not None else request.initial_guess
    result = solve_scp(problem, replace(request, settings=SCPSettings(starts=1), initial_guess=start))
    result.solve_time += b.solve_time
    result.wall_time = time.perf_counter() - start_time
    result.stats = {**result.stats, "lower_bound": b.lower_bound, "certified": b.certified,
                    "relaxation": name, "start_objective": problem.objective(start)}
    return result
