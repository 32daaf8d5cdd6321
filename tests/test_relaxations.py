"""Convex relaxations: valid lower bounds, exact on zero-residual problems, feasible candidates."""

import numpy as np
import pytest
from conftest import random_problem

import relaxmpc as rm
from relaxmpc.studies.compare import compare, parse_methods
from relaxmpc.studies.instance_sets import generate


def random_feasible_points(problem, count, seed=0):
    rng = np.random.default_rng(seed)
    for _ in range(count):
        yield problem.repair(rng.uniform(-problem.v_lim, problem.v_lim, problem.n_vars)).reshape(problem.input_shape)


@pytest.mark.parametrize("relaxation", ["shor", "shor-rlt"])
@pytest.mark.parametrize("seed", range(3))
def test_lower_bound_below_every_feasible_point_tried(relaxation, seed):
    problem = random_problem("distance", 70 + seed, prediction_horizon=10, control_horizon=3)
    b = rm.bound(problem, relaxation)
    assert b.status in ("optimal", "inaccurate") and np.isfinite(b.lower_bound)
    answers = [rm.solve(problem).inputs, rm.solve(problem, method="ipopt").inputs,
               *random_feasible_points(problem, 20, seed)]
    for U in answers:
        assert problem.constraint_violation(U) <= 1e-8
        assert b.lower_bound <= problem.objective(U) + 1e-7 * max(1.0, problem.objective(U))


def test_rlt_cuts_tighten_shor(paper_first_problem):
    shor, rlt = rm.bound(paper_first_problem, "shor"), rm.bound(paper_first_problem, "shor-rlt")
    assert shor.certified and rlt.certified
    assert shor.lower_bound <= rlt.lower_bound + 1e-9 <= 49.0153371 + 1e-6
    assert rlt.lower_bound > 0.95 * 49.0153  # within 5 % of the best known value on the paper's problem


def test_zero_residual_problem_bound_is_zero_and_certifies_the_optimum():
    f = rm.Formation.isosceles()
    problem = rm.DistanceMPC.from_formation(f, positions=f.positions, previous_inputs=np.zeros((3, 2)),
                                            leader_inputs=np.zeros((20, 2)))
    b = rm.bound(problem, "shor-rlt")
    assert b.certified and b.lower_bound == pytest.approx(0.0, abs=1e-7)
    assert rm.solve(problem).objective == pytest.approx(0.0, abs=1e-10)
    assert b.certified_gap(0.0) <= 1e-4


@pytest.mark.parametrize("input_set, relaxation", [("box", "shor-rlt"), ("norm", "shor")])
def test_candidate_is_feasible_and_relaxed_scp_never_worse_than_its_start(input_set, relaxation):
    problem = random_problem("distance", 9, input_set=input_set, prediction_horizon=10, control_horizon=3)
    b = rm.bound(problem, relaxation)
    assert problem.constraint_violation(b.candidate) <= 1e-9
    assert b.candidate_objective == pytest.approx(problem.objective(b.candidate))
    result = rm.solve(problem, method="scp-relaxed")
    assert result.objective <= result.stats["start_objective"] + 1e-12
    assert result.objective >= b.lower_bound - 1e-7 * max(1.0, result.objective)


def test_scs_bound_is_never_called_certified(paper_first_problem):
    b = rm.bound(paper_first_problem, "shor", solver="scs")
    assert not b.certified


def test_compare_with_bounds_adds_certified_gaps(tmp_path):
    generate(tmp_path / "inst", every=100, random_starts=0, cold=1, progress=False)
    rows = compare(tmp_path / "inst", tmp_path / "out", parse_methods("scp,ipopt"), progress=False, limit=3,
                   bounds="shor-rlt")
    for r in rows:
        assert "lower_bound" in r and float(r["lower_bound"]) <= float(r["objective"]) + 1e-6
        if r["certified_gap"]:
            assert float(r["certified_gap"]) >= -1e-7
    assert "Certificates (shor-rlt)" in (tmp_path / "out" / "summary.md").read_text()


def test_unknown_relaxation_is_named():
    with pytest.raises(rm.SolverNotFoundError, match="shor-rlt"):
        rm.bound(random_problem("distance", 0), "lasserre9")


# ---------------------------------------------------------------------------- moment2
def _monomial_values(relaxation, w):
    return np.array([np.prod(w[list(m)]) for m in relaxation.monomials.index])


def test_moment_cost_is_the_objective_and_feasible_points_lie_in_the_unit_box():
    from relaxmpc.relaxations import moments

    problem = random_problem("distance", 31, prediction_horizon=10, control_horizon=3)
    relaxation = moments.build(problem)
    rng = np.random.default_rng(0)
    for w in rng.uniform(-1, 1, (5, relaxation.form.n)):
        z = relaxation.form.inputs(w)
        assert relaxation.cost @ _monomial_values(relaxation, w) == pytest.approx(problem.objective(z), rel=1e-12)
    T = np.linalg.inv(relaxation.form.Z_of_w)
    for U in random_feasible_points(problem, 20):
        w = T @ U.reshape(-1)
        assert np.max(np.abs(w)) <= 1 + 1e-12
        assert np.all(relaxation.form.constraints @ w <= relaxation.form.constraint_offsets + 1e-12)


def test_chordal_cliques_of_a_four_cycle_are_two_triangles():
    from relaxmpc.relaxations.moments import chordal_cliques

    cliques = chordal_cliques(4, [(0, 1), (1, 2), (2, 3), (0, 3)])
    assert len(cliques) == 2 and all(len(c) == 3 for c in cliques)
    assert chordal_cliques(3, [(0, 1), (1, 2)]) == [(0, 1), (1, 2)]


def test_exact_certificate_is_a_valid_bound_whatever_the_duals():
    """Even zero or random Gram matrices give a bound below J on the feasible set."""
    from relaxmpc.relaxations import moments

    problem = random_problem("distance", 32, prediction_horizon=6, control_horizon=2)
    relaxation = moments.build(problem)
    rng = np.random.default_rng(1)
    feasible = [problem.objective(U) for U in random_feasible_points(problem, 30)]
    for scale in (0.0, 1e-3, 1.0):
        grams = [scale * (lambda a: a @ a.T)(rng.normal(size=g.shape)) for g in relaxation.moment_grids]
        local = [scale * (lambda a: a @ a.T)(rng.normal(size=t[0][1].shape)) for t in relaxation.localizers]
        lower, _ = moments.rigorous_bound(relaxation, grams, local)
        assert lower <= min(feasible)


@pytest.mark.parametrize("seed", range(2))
def test_moment2_bound_is_valid_tighter_than_shor_rlt_and_tight_on_small_problems(seed):
    problem = random_problem("distance", 40 + seed, prediction_horizon=10, control_horizon=2)
    b = rm.bound(problem, "moment2")
    assert b.certified and b.status == "optimal"
    best = rm.solve(problem, method="scp-multistart").objective
    answers = [rm.solve(problem).inputs, rm.solve(problem, method="ipopt").inputs,
               *random_feasible_points(problem, 20, seed)]
    for U in answers:
        assert b.lower_bound <= problem.objective(U)
    assert b.lower_bound >= rm.bound(problem, "shor-rlt").lower_bound - 1e-6
    assert (best - b.lower_bound) / max(1.0, best) <= 1e-4  # certified globally optimal to 1e-4
    assert problem.constraint_violation(b.candidate) <= 1e-9


def test_moment2_zero_residual_problem_bound_is_zero():
    f = rm.Formation.isosceles()
    problem = rm.DistanceMPC.from_formation(f, positions=f.positions, previous_inputs=np.zeros((3, 2)),
                                            leader_inputs=np.zeros((10, 2)), prediction_horizon=10,
                                            control_horizon=2)
    b = rm.bound(problem, "moment2")
    assert b.certified and b.lower_bound == pytest.approx(0.0, abs=1e-5)


def test_moment2_needs_the_box_input_set():
    problem = random_problem("distance", 3, input_set="norm")
    with pytest.raises(rm.UnsupportedProblemError, match="input_set 'norm'"):
        rm.bound(problem, "moment2")


def test_the_conic_certificate_helper_reads_a_proven_bound_and_refuses_an_unfinished_one():
    """conic_dual_bound on closed forms: min (x - 1)^2 + (y + 2)^2 over x <= 0, y >= -1 is 1 + 1 = 2
    (with a constant CVXPY keeps outside the conic problem); capped at two iterations the same
    solve is not certified."""
    import cvxpy as cp

    from relaxmpc.relaxations.certify import conic_dual_bound

    x, y = cp.Variable(), cp.Variable()
    prob = cp.Problem(cp.Minimize(cp.square(x - 1) + cp.square(y + 2) + 3.0), [x <= 0, y >= -1])
    proof = conic_dual_bound(prob)
    assert proof.certified and proof.lower_bound == pytest.approx(5.0, abs=1e-8)
    assert x.value == pytest.approx(0.0, abs=1e-7) and y.value == pytest.approx(-1.0, abs=1e-7)
    capped = conic_dual_bound(cp.Problem(prob.objective, prob.constraints), {"max_iter": 2})
    assert not capped.certified


def test_a_user_socp_bound_through_the_helper_is_below_the_proven_optimum():
    """The guide's 'stretch-only' pattern, checked against SCIP's proven optimum of the paper's
    first problem: a certified bound, below J*, and above the trivial bound 0."""
    pytest.importorskip("pyscipopt")
    import cvxpy as cp

    from relaxmpc.paper import paper_problem
    from relaxmpc.relaxations.certify import conic_dual_bound

    problem = paper_problem("distance")
    z = cp.Variable(problem.n_vars)
    G = problem.prediction_matrix.toarray().reshape(-1, 2, problem.n_vars)
    x = problem.free_features.reshape(-1, 2) + cp.vstack([g @ z for g in G])
    d2 = np.tile(problem.squared_targets, problem.prediction_horizon)
    inc = problem.increment_matrix @ z - problem.increment_offset
    stretch = cp.sum(cp.square(cp.pos(cp.sum(cp.square(x), axis=1) - d2)))
    objective = problem.q * stretch + problem.r * cp.sum_squares(inc)
    proof = conic_dual_bound(cp.Problem(cp.Minimize(objective), [cp.abs(z) <= problem.v_lim,
                                                                 cp.abs(inc) <= problem.rate_limit]))
    best = rm.solve(problem, method="scip", time_limit=120)
    assert best.status == "optimal" and proof.certified
    assert 1.0 < proof.lower_bound <= best.objective


def test_the_loops_answer_in_the_problems_frame_has_the_loops_objective():
    """A logged plan is stored in the world frame and the logged problem is posed in frame R: the
    answer handed to a bound or a global method (``logged_sample``'s) must be the loop's, its J the
    one the loop's solver recorded (and the world-frame plan, read in frame R, is not)."""
    from relaxmpc.paper.modes import problem_hash
    from relaxmpc.paper.scenarios import section_iv_scenario
    from relaxmpc.relaxations.along import logged_problem, logged_sample

    log = rm.simulate(section_iv_scenario(5.0).with_(duration=0.5), "distance")
    for k in (0, 4, 9):
        data, problem, answer = logged_sample(log, k)
        assert problem_hash(problem) == problem_hash(logged_problem(data))  # the problem logged_problem poses
        recorded = log.solver[k]["objective"]
        assert problem.objective(answer) == pytest.approx(recorded, rel=1e-9, abs=1e-12)
    assert problem.objective(np.asarray(log.plans[9])) > 1.5 * recorded  # the frame trap it avoids
