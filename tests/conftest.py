"""Shared builders of random MPC problems for the tests, and the comparison of regenerated tables
with the committed ones."""

from __future__ import annotations

import math

import numpy as np
import pytest

from relaxmpc import CentroidMPC, DiscreteTimeModel, DistanceMPC, Formation


def random_problem(kind: str, seed: int, n_robots: int = 3, input_set: str = "box",
                   prediction_horizon: int = 8, control_horizon: int = 3, **changes):
    """A random, generic (symmetry-free) problem with feasible previous inputs."""
    rng = np.random.default_rng(seed)
    if n_robots == 3:
        formation = Formation.isosceles(leg=rng.uniform(1.0, 2.0), apex_deg=rng.uniform(60, 120))
    else:
        formation = Formation.regular_polygon(n_robots, side=1.5)
    positions = rng.normal(scale=1.5, size=(n_robots, 2))
    positions[0] = 0.0
    data = dict(
        positions=positions,
        previous_inputs=rng.uniform(-1.0, 1.0, size=(n_robots, 2)),
        leader_inputs=np.array([2.0, 0.4]) + rng.normal(scale=0.2, size=(prediction_horizon, 2)),
        prediction_horizon=prediction_horizon, control_horizon=control_horizon,
        input_set=input_set, v_lim=float(rng.uniform(2.0, 5.0)),
    )
    data.update(changes)
    cls = DistanceMPC if kind == "distance" else CentroidMPC
    return cls.from_formation(formation, **data)


@pytest.fixture
def paper_first_problem():
    """The paper scenario's MPC problem at t = 0 (SPEC §4), built by the simulator's own path."""
    from relaxmpc.paper import paper_problem

    return paper_problem()


def same_cell(value: str, expected: str) -> bool:
    """Whether a regenerated CSV cell equals the committed one: numbers to 1e-6 relative (1e-9
    absolute), infinities and NaNs by kind, anything else as text."""
    try:
        a, b = float(value), float(expected)
    except ValueError:
        return value == expected
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return (math.isinf(a) and math.isinf(b)) or math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-9)


def double_integrator(kinds=None) -> DiscreteTimeModel:
    """A double integrator as a user model (states: position, velocity; inputs: acceleration);
    ``kinds`` declares how its states enter frame R (default: undeclared)."""

    def step(x, u, dt):
        return np.column_stack([x[:, :2] + dt * x[:, 2:], x[:, 2:] + dt * u])

    def jac(x, u, dt):
        F = len(x)
        A = np.broadcast_to(np.eye(4), (F, 4, 4)).copy()
        A[:, 0, 2] = A[:, 1, 3] = dt
        B = np.zeros((F, 4, 2))
        B[:, 2, 0] = B[:, 3, 1] = dt
        return A, B

    extra = {} if kinds is None else {"rotating_inputs": True, "state_kinds": kinds}
    return DiscreteTimeModel(step, jac, state_dim=4, input_dim=2, name="double-integrator", **extra)


def as_from_a_terminal() -> None:
    """``preexec_fn`` of a child that a test interrupts with SIGINT: Ctrl-C at its default, as for a
    command typed at a terminal, also when the test runner itself was started in the background
    (a non-interactive shell starts background jobs with SIGINT ignored, and children inherit it)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)
