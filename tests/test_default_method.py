"""The default multi-start SCP runs its given start exactly as scp-local does, so it is never worse
than scp-local from the same start: checked on a family built for this test only (a hexagon with
its centre, braced; perturbed positions and previous inputs; a leader turning at a random rate)."""
import numpy as np
import pytest

import relaxmpc as rm


def hexagon_states(count: int, seed: int = 314):
    rng = np.random.default_rng(seed)
    ring = [(np.cos(a), np.sin(a)) for a in np.linspace(0, 2 * np.pi, 6, endpoint=False)]
    shape = np.array([[0.0, 0.0]] + ring) * 1.3
    edges = [(0, i) for i in range(1, 7)] + [(i, i % 6 + 1) for i in range(1, 7)] + [(1, 4), (2, 5)]
    d = np.array([np.linalg.norm(shape[j] - shape[i]) for i, j in edges])
    for _ in range(count):
        positions = shape + rng.normal(scale=0.6, size=shape.shape)
        previous = rng.uniform(-2.0, 2.0, size=shape.shape)
        turn = rng.uniform(-1.5, 1.5)
        heading = rng.uniform(0, 2 * np.pi)
        steps = np.arange(20) * 0.05
        leader = 1.5 * np.column_stack([np.cos(heading + turn * steps), np.sin(heading + turn * steps)])
        yield rm.DistanceMPC(edges=tuple(edges), desired_distances=d, positions=positions,
                             previous_inputs=previous, leader_inputs=leader)


@pytest.mark.parametrize("index", range(6))
def test_default_scp_is_never_worse_than_its_given_start(index):
    problem = list(hexagon_states(6))[index]
    z0 = problem.default_guess()
    local = rm.solve(problem, method="scp-local", initial_guess=z0)
    default = rm.solve(problem, method="scp", initial_guess=z0)
    assert local.status == default.status == "optimal"
    # an independent evaluation of both answers on the problem's own objective
    J_local, J_default = problem.objective(local.inputs), problem.objective(default.inputs)
    assert J_default <= J_local * (1 + 1e-9) + 1e-12
    assert default.objective == pytest.approx(J_default, rel=1e-9)
    first = default.stats["starts"][0]
    assert first["objective"] == pytest.approx(local.objective, rel=1e-12)
