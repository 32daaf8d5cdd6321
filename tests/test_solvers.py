"""Centroid QP and distance SCP against independent computations (other solvers, KKT, SLSQP)."""

import numpy as np
import pytest
from conftest import random_problem
from scipy.optimize import linprog

import relaxmpc as rm
from relaxmpc.optimality import stationarity_residual

QP_BACKENDS = ["cvxpy-clarabel", "cvxpy-piqp", "cvxpy-osqp", "daqp", "piqp", "clarabel", "osqp", "block",
               "block-activeset", "block-dual", "block-ipm"]


@pytest.mark.parametrize("seed", range(3))
def test_centroid_qp_same_optimum_on_every_route(seed):
    problem = random_problem("centroid", seed, prediction_horizon=20, control_horizon=4)
    values = {b: rm.solve(problem, backend=b) for b in QP_BACKENDS}
    reference = values["cvxpy-clarabel"]
    for backend, result in values.items():
        assert result.status == "optimal", backend
        assert result.objective == pytest.approx(reference.objective, rel=1e-7), backend
        np.testing.assert_allclose(result.inputs, reference.inputs, atol=1e-4, err_msg=backend)


@pytest.mark.parametrize("input_set", ["box", "norm"])
def test_centroid_qp_satisfies_kkt(input_set):
    problem = random_problem("centroid", 11, input_set=input_set, v_lim=2.0, prediction_horizon=20)
    result = rm.solve(problem)
    assert problem.constraint_violation(result.inputs) <= 1e-8
    # conic interior points stop ~1e-9 inside the cones; times the Hessian scale (~1e3)
    # that leaves ~1e-6 in the gradient
    assert stationarity_residual(problem, result.inputs) <= (1e-6 if input_set == "box" else 5e-6)


def test_centroid_qp_is_globally_optimal_by_linear_variational_inequality():
    # convex problem: z* optimal iff grad(z*)^T (y - z*) >= 0 for every feasible y (an LP)
    problem = random_problem("centroid", 5, v_lim=2.0)
    result = rm.solve(problem)
    z = result.inputs.reshape(-1)
    g = problem.gradient(z)
    D = problem.increment_matrix.toarray()
    d0, rate = problem.increment_offset, problem.rate_limit
    lp = linprog(g, A_ub=np.vstack([D, -D]), b_ub=np.concatenate([d0 + rate, rate - d0]),
                 bounds=[(-problem.v_lim, problem.v_lim)] * z.size, method="highs")
    assert lp.status == 0
    assert g @ (lp.x - z) >= -1e-6 * max(1.0, np.abs(g).sum())


@pytest.mark.parametrize("seed", range(6))
def test_scp_matches_or_beats_slsqp_from_the_same_start(seed):
    problem = random_problem("distance", seed, prediction_horizon=10, control_horizon=3)
    scp = rm.solve(problem)
    slsqp = rm.solve(problem, method="slsqp")
    assert scp.status == "optimal"
    # both are local methods: SCP must reach the same value, or a better one
    assert scp.objective <= slsqp.objective * (1 + 1e-6) + 1e-9 or np.isclose(
        scp.objective, slsqp.objective, rtol=1e-6)
    assert problem.constraint_violation(scp.inputs) <= 1e-8
    assert stationarity_residual(problem, scp.inputs) <= 1e-5


@pytest.mark.parametrize("backend", ["block", "piqp", "cvxpy-clarabel"])
def test_scp_accepted_iterates_never_increase_j(backend):
    problem = random_problem("distance", 21, prediction_horizon=12)
    result = rm.solve(problem, backend=backend)
    accepted = [h["objective"] for h in result.history if h["accepted"]]
    assert len(accepted) > 2
    assert all(b <= a + 1e-12 * max(1.0, a) for a, b in zip(accepted, accepted[1:]))
    assert result.objective <= problem.objective(problem.default_guess())


@pytest.mark.parametrize("seed", range(3))
def test_native_and_cvxpy_routes_give_the_same_iterates(seed):
    problem = random_problem("distance", 30 + seed, prediction_horizon=20, control_horizon=4)
    backends = ["block", "daqp", "piqp", "clarabel", "cvxpy-clarabel"]
    runs = {b: rm.solve(problem, backend=b, starts=1) for b in backends}  # one path per route
    ref = runs["cvxpy-clarabel"]
    for name, run in runs.items():
        assert run.objective == pytest.approx(ref.objective, rel=1e-8), name
        # the same path: objective after each of the first iterations agrees
        k = min(5, len(run.history), len(ref.history))
        np.testing.assert_allclose([h["objective"] for h in run.history[:k]],
                                   [h["objective"] for h in ref.history[:k]], rtol=1e-8, err_msg=name)


def test_scp_norm_input_set_is_feasible_and_stationary():
    problem = random_problem("distance", 8, input_set="norm", v_lim=2.0)
    result = rm.solve(problem)
    assert result.status == "optimal"
    assert problem.constraint_violation(result.inputs) <= 1e-8
    assert stationarity_residual(problem, result.inputs) <= 1e-5
    slsqp = rm.solve(problem, method="slsqp")
    assert result.objective <= slsqp.objective * (1 + 1e-6)


def test_scp_from_infeasible_start_returns_feasible_answer():
    problem = random_problem("distance", 2, initial_guess=np.full((3, 2, 2), 10.0))
    result = rm.solve(problem)
    assert result.status == "optimal"
    assert problem.constraint_violation(result.inputs) <= 1e-8


@pytest.mark.parametrize("seed", [3, 4])
def test_start_outside_the_limits_is_projected_onto_them_in_the_compiled_call(seed):
    """A start outside the box and rate limits is replaced by its Euclidean projection onto them
    (inside the compiled solve): the first recorded merit is J at the projection CVXPY finds."""
    cp = pytest.importorskip("cvxpy")
    rng = np.random.default_rng(seed)
    problem = random_problem("distance", seed)
    z0 = rng.uniform(-8.0, 8.0, problem.n_vars)
    lo, hi, rate = problem.input_limits.tiled(problem)
    z = cp.Variable(problem.n_vars)
    inc = problem.increment_matrix @ z - problem.increment_offset
    cp.Problem(cp.Minimize(cp.sum_squares(z - z0)), [z >= lo, z <= hi, cp.abs(inc) <= rate]).solve(
        solver="CLARABEL", tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    result = rm.solve(problem, method="scp-local", initial_guess=z0)
    assert result.stats["start_projected"] and result.stats["compiled_iterations"] == result.iterations
    J_projection = problem.objective(z.value)
    assert result.history[0]["objective"] == pytest.approx(J_projection, rel=1e-7)
    assert result.status == "optimal" and problem.input_limits.within(problem, result.inputs)
    assert result.objective <= J_projection


def test_zero_residual_problem_has_zero_optimum():
    # already in formation, leader still, previous inputs zero: J* = 0 at U = 0
    f = rm.Formation.isosceles()
    problem = rm.DistanceMPC.from_formation(f, positions=f.positions, previous_inputs=np.zeros((3, 2)),
                                            leader_inputs=np.zeros((20, 2)),
                                            initial_guess=np.full((4, 2, 2), 0.3))
    result = rm.solve(problem)
    assert result.objective == pytest.approx(0.0, abs=1e-10)


def test_paper_first_problem_local_minima(paper_first_problem):
    # SCP from zero alone and SLSQP from zero end at different stationary points (see README)
    scp = rm.solve(paper_first_problem, starts=1)
    assert scp.objective == pytest.approx(59.2653, abs=1e-3)
    assert stationarity_residual(paper_first_problem, scp.inputs) <= 1e-5
    slsqp = rm.solve(paper_first_problem, method="slsqp")
    assert slsqp.objective == pytest.approx(49.0153, abs=1e-3)


def test_unknown_method_and_option_raise_project_errors():
    problem = random_problem("distance", 0)
    with pytest.raises(rm.SolverNotFoundError, match="available"):
        rm.solve(problem, method="nope")
    with pytest.raises(rm.SolverNotFoundError, match="available"):
        rm.solve(problem, backend="nope")
    with pytest.raises(rm.InvalidInputError, match="unknown option"):
        rm.solve(problem, tolerance=1)


@pytest.mark.parametrize("seed", range(3))
def test_newton_model_matches_cvxpy_reference_and_gauss_newton(seed):
    problem = random_problem("distance", 60 + seed, prediction_horizon=20, control_horizon=4)
    fast = rm.solve(problem, starts=1)  # the default model
    assert fast.stats["settings"].model == "newton"
    reference = rm.solve(problem, method="scp-newton", backend="cvxpy-clarabel", starts=1)
    gn = rm.solve(problem, method="scp-gn")
    assert fast.status == reference.status == "optimal"
    assert fast.objective == pytest.approx(reference.objective, rel=1e-8)
    k = min(4, len(fast.history), len(reference.history))
    np.testing.assert_allclose([h["objective"] for h in fast.history[:k]],
                               [h["objective"] for h in reference.history[:k]], rtol=1e-8)
    if np.allclose(fast.inputs, gn.inputs, atol=1e-3):
        assert fast.objective == pytest.approx(gn.objective, rel=1e-8)
    assert stationarity_residual(problem, fast.inputs) <= 1e-6


def test_default_scp_escapes_the_paper_problems_worse_stationary_point(paper_first_problem):
    """SPEC §4 at t = 0: from its own start SCP stops at 59.27, as IPOPT does from zero; the
    default's extra starts reach the best known 49.0153 (IPOPT's best-of-10 agrees)."""
    single = rm.solve(paper_first_problem, starts=1)
    default = rm.solve(paper_first_problem)
    best = rm.solve(paper_first_problem, method="ipopt", starts="best")
    ipopt_zero = rm.solve(paper_first_problem, method="ipopt", initial_guess=np.zeros(paper_first_problem.n_vars))
    assert single.objective == pytest.approx(59.2653, abs=1e-3) == ipopt_zero.objective
    assert default.objective == pytest.approx(best.objective, rel=1e-8) == pytest.approx(49.0153, abs=1e-3)
    assert [s["start"] for s in default.stats["starts"]] == ["given", "random 1", "random 2"]  # given = held = zero


def test_closed_loop_solve_modes():
    """The default multi-start mode is SCP's default starts; warm-start mode is one start; an
    explicit ``starts`` wins over the mode."""
    sc = rm.sim.paper_scenario().with_(duration=0.15)
    default, multi = rm.sim.simulate(sc), rm.sim.simulate(sc, solver_options={"starts": 3})
    warm = rm.sim.simulate(sc, solve_mode="warm-start")
    single = rm.sim.simulate(sc, solver_options={"starts": 1})
    np.testing.assert_array_equal(default.inputs, multi.inputs)
    np.testing.assert_array_equal(warm.inputs, single.inputs)
    assert not np.allclose(default.inputs[0], warm.inputs[0])  # t = 0: another basin
    assert default.solver[0]["objective"] == pytest.approx(49.0153, abs=1e-3)  # the certified optimum
    assert warm.solver[0]["objective"] == pytest.approx(59.2653, abs=1e-3)
    with pytest.raises(rm.InvalidInputError, match="solve_mode"):
        rm.sim.simulate(sc, solve_mode="best")
    with pytest.raises(rm.InvalidInputError, match="solver.mode"):
        sc.with_(solve_mode="best")


def test_a_norm_set_solve_does_not_depend_on_what_the_process_solved_before():
    """The Clarabel route object is shared by every problem of one shape in the process. Updated
    in place it kept the equilibration of the first data, so a norm-set SCP could fail only after
    other solves (a property test that failed only in the full suite). The answer to a problem is
    now the same, bit for bit, whatever was solved before it."""
    from relaxmpc.qp import routes

    def problem(seed, scale):
        rng = np.random.default_rng(seed)
        positions = rm.Formation.isosceles(apex_deg=rng.uniform(60, 120)).positions * scale
        positions = positions + rng.normal(scale=0.1, size=(3, 2))
        return rm.DistanceMPC.from_formation(
            rm.Formation.isosceles(apex_deg=rng.uniform(60, 120)), positions=positions - positions[0],
            previous_inputs=rng.normal(scale=0.2, size=(3, 2)), leader_inputs=rng.normal(scale=0.3, size=(12, 2)),
            prediction_horizon=12, control_horizon=3, input_set="norm", v_lim=float(rng.uniform(2.0, 5.0)),
            initial_guess=rng.uniform(-1, 1, size=(3, 2, 2)))

    target = problem(644, 1.0)
    routes._SHARED.clear()
    alone = rm.solve(target, method="scp-local")
    for seed, scale in ((1, 1e-3), (2, 30.0), (3, 1.0)):  # other data of the same shape, far apart in scale
        rm.solve(problem(seed, scale), method="scp-local")
    after = rm.solve(target, method="scp-local")
    assert alone.status == after.status == "optimal" and alone.solver == "clarabel"
    assert after.objective == alone.objective and np.array_equal(after.inputs, alone.inputs)


@pytest.mark.parametrize("seed", [0, 5])
def test_compiled_loop_takes_the_python_loops_iterates_and_models(seed, monkeypatch):
    """The compiled iteration (relaxmpc.kernels.loop) against the same rules run from Python
    (trust_region.run over StructuredStep): the same accepted objectives, step counts and model
    choices (Newton, damped, convexified) per solve."""
    from relaxmpc.solvers.step import StructuredStep

    problem = random_problem("distance", seed, n_robots=4, initial_guess=None)
    compiled = rm.solve(problem, method="scp-local")
    monkeypatch.setattr(StructuredStep, "can_run_compiled", lambda self, deadline=np.inf: False)
    python = rm.solve(problem, method="scp-local")
    assert compiled.stats["compiled_iterations"] == compiled.iterations > 0
    assert python.stats["compiled_iterations"] == 0 and python.iterations == compiled.iterations
    a = [h["objective"] for h in compiled.history]
    b = [h["objective"] for h in python.history]
    assert a == pytest.approx(b, rel=1e-10, abs=1e-12)
    for key in ("newton_steps", "damped_steps", "convexified_steps"):
        assert compiled.stats[key] == python.stats[key], key
    assert sum(compiled.stats[k] for k in ("newton_steps", "damped_steps", "convexified_steps")) == \
        compiled.iterations
