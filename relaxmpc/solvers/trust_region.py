"""The one SCP loop: a trust-region iteration over a step-model protocol (SCvx rules).

A step model holds the current point and offers

* ``start(z) -> (J, feasible)``: evaluate the merit (J, plus the exact penalty of soft
  constraints) at the start and whether it satisfies the input limits;
* ``step(radius, feasible) -> Step``: build the convex model of J at the current point, solve the
  step QP in the trust region ``|δ| <= radius`` and return the trial point with the model's
  predicted decrease (and the trial's merit when it was computed on the way);
* ``evaluate() -> J``: the merit at the trial point;
* ``accept()``: make the trial point current;
* ``extend(tau) -> bool`` (optional): move the trial point to ``z + tau (trial - z)`` if that
  is feasible and lowers the merit further (see :func:`run`);
* ``restart() -> J``: move to a strictly feasible point (after a failed QP from an infeasible start).

The implementation is :class:`relaxmpc.solvers.step.StructuredStep` (any problem built from terms,
on any QP route); ``relaxmpc.kernels.loop.run_loop`` is the same iteration compiled, and these
rules are the functions it calls.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..kernels.loop import EXTEND_MAX, EXTEND_RATIO, converged_rule, ratio_rule

CONVERGED = ("optimal", "predicted decrease and step below tolerance")
COLLAPSED = ("optimal", "trust region collapsed: no further decrease possible")


class Step:
    """What a step model returns for one iteration: the trial point (None when the QP failed),
    its step size, the model's predicted decrease, the trial's merit when already computed, the
    QP's iterations and time, and the failed QP's result."""

    __slots__ = ("z", "size", "predicted", "merit", "qp_iterations", "qp_time", "failure")

    def __init__(self, z, size=0.0, predicted=0.0, merit=None, qp_iterations=0, qp_time=0.0, failure=None):
        self.z, self.size, self.predicted, self.merit = z, size, predicted, merit
        self.qp_iterations, self.qp_time, self.failure = qp_iterations, qp_time, failure


@dataclass
class LoopOutcome:
    z: np.ndarray
    merit: float
    status: str
    message: str
    history: list = field(default_factory=list)
    qp_iterations: int = 0
    qp_time: float = 0.0
    feasible: bool = False
    objective: float = float("nan")  # J at z (the merit less the constraints' penalty)


def converged(settings, feasible: bool, predicted: float, step: float, objective: float) -> bool:
    """Stop: the QP predicts less decrease than ``tol_decrease * max(1, J)`` and the step is
    shorter than ``tol_step`` (from a feasible iterate)."""
    return bool(converged_rule(settings.tol_decrease, settings.tol_step, feasible, predicted, step, objective))


def ratio_test(settings, feasible: bool, predicted: float, actual: float, radius: float, step: float,
               max_radius: float) -> tuple[bool, float]:
    """``(accepted, new radius)`` from the ratio of actual to predicted decrease: reject below
    rho0, shrink below rho1, grow above rho2. From an infeasible start the step is accepted and
    the radius kept (``relaxmpc.kernels.loop.ratio_rule``, the compiled loop's rule)."""
    accepted, radius = ratio_rule(settings.rho0, settings.rho1, settings.rho2, settings.shrink, settings.grow,
                                  feasible, predicted, actual, radius, step, max_radius)
    return bool(accepted), float(radius)


def unfinished(settings) -> tuple[str, str]:
    """The end state when the iteration limit is reached."""
    return "max_iterations", f"no convergence in {settings.max_iterations} iterations"


def timed_out(settings) -> tuple[str, str]:
    """The end state when the deadline passed before an iteration."""
    return "time_limit", f"time limit of {settings.time_limit:g} s reached"


def qp_failed(out, iteration: int) -> tuple[str, str]:
    """The end state after a step QP without a solution (from a feasible point δ = 0 is feasible,
    so the QP cannot be infeasible: a failure is the solver's)."""
    return "solver_error", f"QP {out.status} at iteration {iteration} {out.message}".strip()


def record(iteration: int, objective: float, radius: float, step: float = 0.0, predicted: float = np.nan,
           actual: float = np.nan, accepted: bool = True) -> dict:
    """One entry of an SCP history (iteration 0: the start; a restart: an accepted entry without
    a step)."""
    return dict(iteration=iteration, objective=objective, predicted=predicted, actual=actual, radius=radius,
                step=step, accepted=accepted)


def run(model, z0: np.ndarray, settings, radius: float, max_radius: float, unbounded_radius,
        deadline: float = np.inf, resume: tuple | None = None) -> LoopOutcome:
    """The trust-region iteration from ``z0`` (see the module docstring).

    ``unbounded_radius(z)`` gives the non-binding radius used from an infeasible iterate (the
    first QP there only restores feasibility, and its step is accepted whatever J does);
    ``resume = (merit, feasible)`` continues with a model already at z0 (after the compiled
    loop handed over).
    """
    J, feasible = resume if resume is not None else model.start(z0)
    z = z0
    history = [record(0, J, radius)]
    qp_iterations, qp_time = 0, 0.0
    status, message = unfinished(settings)
    min_radius = settings.min_radius
    timed = deadline < np.inf
    step_of, evaluate, accept = model.step, model.evaluate, model.accept
    extend = getattr(model, "extend", None)
    for iteration in range(1, settings.max_iterations + 1):
        if timed and time.perf_counter() > deadline:
            status, message = timed_out(settings)
            break
        used_radius = radius if feasible else unbounded_radius(z)
        step = step_of(used_radius, feasible)
        qp_iterations += step.qp_iterations
        qp_time += step.qp_time
        if step.z is None:
            if not feasible:  # restart once from a strictly feasible point
                J, z = model.restart()
                feasible = True
                history.append(record(iteration, J, used_radius, step=np.nan))
                continue
            status, message = qp_failed(step.failure, iteration)
            break
        predicted, size = step.predicted, step.size
        if converged(settings, feasible, predicted, size, J):
            status, message = CONVERGED
            history.append(record(iteration, J, used_radius, size, predicted, accepted=False))
            break
        J_new = step.merit if step.merit is not None else evaluate()
        actual = J - J_new
        if extend is not None and feasible and predicted > 0 and actual >= EXTEND_RATIO * predicted:
            # the model is too conservative along this step (its curvature there is the damped or
            # stiffened one): try the step doubled, while that keeps lowering J, up to the radius
            tau = 2.0
            while tau * size <= used_radius and tau <= EXTEND_MAX:
                merit = extend(tau)
                if merit is None:
                    break
                J_new, tau = merit, 2.0 * tau
            if tau > 2.0:
                size *= tau / 2.0
                actual = J - J_new
        accepted, radius = ratio_test(settings, feasible, predicted, actual, radius, size, max_radius)
        history.append(record(iteration, J_new if accepted else J, used_radius, size, predicted, actual,
                              accepted))
        if accepted:
            accept()
            z, J = step.z, J_new
            feasible = True
        if radius < min_radius:
            status, message = COLLAPSED
            break
    current = getattr(model, "current", None)
    objective = getattr(current, "J", J) if current is not None else J
    return LoopOutcome(z, J, status, message, history, qp_iterations, qp_time, feasible, float(objective))
