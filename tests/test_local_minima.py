"""Where the single start and IPOPT end at different J from the same start, both answers are local
minima of the same problem (each method restarted from the other's answer stays there), so a
difference is a basin, not a failure of either. States built for this test alone: a braced 3 x 3
grid, perturbed positions, random previous inputs and a turning leader."""
import numpy as np
import pytest

import relaxmpc as rm

pytest.importorskip("casadi")


def braced_grid_states(count: int, seed: int = 2718):
    rng = np.random.default_rng(seed)
    shape = 1.4 * np.array([(i % 3, i // 3) for i in range(9)], dtype=float)
    edges = [(i, i + 1) for i in range(9) if i % 3 < 2] + [(i, i + 3) for i in range(6)] + \
        [(i, i + 4) for i in range(6) if i % 3 < 2]
    d = np.array([np.linalg.norm(shape[j] - shape[i]) for i, j in edges])
    for _ in range(count):
        positions = shape + rng.normal(scale=0.7, size=shape.shape)
        previous = rng.uniform(-2.5, 2.5, size=shape.shape)
        rate, heading = rng.uniform(-2, 2), rng.uniform(0, 2 * np.pi)
        t = np.arange(20) * 0.05
        leader = 1.5 * np.column_stack([np.cos(heading + rate * t), np.sin(heading + rate * t)])
        yield rm.DistanceMPC(edges=tuple(edges), desired_distances=d, positions=positions,
                             previous_inputs=previous, leader_inputs=leader)


# states 4 and 14 of the family are where the two end 4.3 % and 2.1 % apart (of the first 24; the
# others agree to 1e-4): the case the test is about. State 0 is one where they agree.
@pytest.mark.parametrize("index,apart", [(0, False), (4, True), (14, True)])
def test_scp_and_ipopt_answers_are_each_others_local_minima(index, apart):
    problem = list(braced_grid_states(index + 1))[index]
    z0 = problem.default_guess()
    scp = rm.solve(problem, method="scp-local", initial_guess=z0)
    ipopt = rm.solve(problem, method="ipopt", initial_guess=z0, tol=1e-9)
    assert scp.status == ipopt.status == "optimal"
    assert (abs(scp.objective / ipopt.objective - 1) > 1e-3) == apart
    # each from the other's answer: no lower value nearby, and the same value kept
    scp_from_ipopt = rm.solve(problem, method="scp-local", initial_guess=ipopt.inputs)
    ipopt_from_scp = rm.solve(problem, method="ipopt", initial_guess=scp.inputs, tol=1e-9)
    assert scp_from_ipopt.objective == pytest.approx(ipopt.objective, rel=1e-6)
    assert ipopt_from_scp.objective == pytest.approx(scp.objective, rel=1e-6)
    # J evaluated independently of both methods' own bookkeeping
    assert problem.objective(scp.inputs) == pytest.approx(scp.objective, rel=1e-12)
    assert problem.objective(ipopt.inputs) == pytest.approx(ipopt.objective, rel=1e-12)
