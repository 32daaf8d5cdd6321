"""Global solvers as reference methods: the QCQP is the problem's own J, and a proven optimum is
the global one (checked against the SCP's best and the moment relaxation's certified bound)."""
import math

import numpy as np
import pytest

import relaxmpc as rm
from relaxmpc.paper import paper_problem
from relaxmpc.solvers.global_ import GlobalSettings, qcqp_of

J_STAR = 49.015337  # the paper's t = 0 problem: SCP's best start, certified by moment2 to 2.3e-5


@pytest.mark.parametrize("tail", [True, False])
def test_the_qcqp_is_the_problems_own_objective(tail):
    problem = rm.sim.initial_problem(rm.paper_scenario(prediction_horizon=12, control_horizon=3))
    problem = problem.replace(drift=np.tile([0.2, -0.1], (3, 1)))  # a drift estimate enters c_e(k)
    data = qcqp_of(problem, tail)
    rng = np.random.default_rng(1)
    for _ in range(5):
        z = rng.uniform(-3, 3, problem.n_vars)
        assert data.objective(z) == pytest.approx(problem.objective(z), rel=1e-12)
    n_vars, _ = data.size()
    assert n_vars == problem.n_vars + (len(problem.edges) * (problem.control_horizon - 1 + 3) if tail
                                       else len(problem.edges) * problem.prediction_horizon)


def test_extensions_the_qcqp_cannot_hold_are_refused_by_name():
    problem = paper_problem("distance").with_constraints(rm.MinimumDistance(0.5))
    for method in [m for m in ("gurobi", "scip") if m in rm.METHODS]:
        with pytest.raises(rm.UnsupportedProblemError, match="minimum-distance"):
            rm.solve(problem, method=method)


@pytest.mark.parametrize("method", ["scip", "gurobi"])
def test_a_proven_optimum_is_the_global_one(method):
    pytest.importorskip({"scip": "pyscipopt", "gurobi": "gurobipy"}[method])
    problem = paper_problem("distance")
    result = rm.solve(problem, method=method, time_limit=120)
    assert result.status == "optimal", result.message
    assert result.objective == pytest.approx(problem.objective(result.inputs), rel=1e-12)
    assert problem.constraint_violation(result.inputs) <= 1e-9
    assert result.objective == pytest.approx(J_STAR, rel=1e-4)
    scp = rm.solve(problem, method="scp")
    assert result.objective <= scp.objective * (1 + 1e-4)  # never worse than the best SCP start
    lb = result.stats["lower_bound"]
    assert lb <= result.objective and (result.objective - lb) / result.objective <= 1e-4
    bound = rm.bound(problem, method)
    assert bound.certified and bound.lower_bound <= scp.objective * (1 + 1e-9)


def test_a_time_limited_global_solve_is_never_called_optimal():
    pytest.importorskip("pyscipopt")
    problem = paper_problem("distance")
    result = rm.solve(problem, method="scip", time_limit=0.05)
    assert result.status in ("time_limit", "optimal")
    if result.status == "time_limit":
        assert not (result.stats["gap"] <= 1e-4) or math.isnan(result.stats["gap"])


def test_gurobis_size_limited_licence_is_reported_by_name():
    gp = pytest.importorskip("gurobipy")
    from relaxmpc.studies.transient import transient_instances

    _, big = next(iter(transient_instances((50,), per_size=1)))
    data = qcqp_of(big, tail=False)
    assert max(data.size()) > 2000
    try:
        with gp.Env(params={"OutputFlag": 0}) as env, gp.Model(env=env) as m:
            m.addVars(2001)
            m.optimize()
        pytest.skip("a full Gurobi licence is installed")
    except gp.GurobiError:
        pass
    with pytest.raises(rm.UnsupportedProblemError, match="size-limited licence"):
        rm.solve(big, method="gurobi", tail=False)
    assert isinstance(GlobalSettings().gap, float)
