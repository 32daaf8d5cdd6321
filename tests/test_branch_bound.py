"""relaxmpc's own global method (``global``, :func:`relaxmpc.certify`): each ingredient against an
independent computation (the problem's own J at sampled points, finite-difference convexity,
rational arithmetic), and the proven optimum against SCIP's on small held-out states."""
import numpy as np
import pytest
from gmpy2 import mpq

import relaxmpc as rm
from relaxmpc.modelling.problems import DistanceMPC
from relaxmpc.relaxations.result import certifies
from relaxmpc.solvers import branch_bound as bb
from relaxmpc.solvers.branch_bound import Node, Quartic, evaluate_node, exact_bound, under_value, underestimator
from relaxmpc.solvers.lifted import LiftedRelaxation, reduced_cost_box


def small_problem(seed: int, Np: int = 6, Nc: int = 1) -> DistanceMPC:
    """A three-robot distance MPC from a random state (followers scattered around the leader,
    random previous inputs and leader motion): a family the method was not tuned on."""
    rng = np.random.default_rng(seed)
    positions = np.vstack([[0.0, 0.0], rng.uniform(-2.5, 2.5, (2, 2))])
    previous = rng.uniform(-1.5, 1.5, (3, 2))
    leader = np.tile(rng.uniform(-1, 1, 2), (Np, 1))
    return DistanceMPC(positions=positions, previous_inputs=previous, leader_inputs=leader, prediction_horizon=Np,
                       control_horizon=Nc, sample_time=0.05, edges=((0, 1), (0, 2), (1, 2)),
                       desired_distances=(1.0, 1.0, 1.0), v_lim=2.0, a_lim=15.0)


@pytest.fixture(scope="module")
def compiled_heuristic():
    """The SCP heuristic's kernels compiled before a timed search: a fresh clone compiles them on
    first use (1-2 minutes of CPU), which a search's time limit would otherwise count."""
    rm.solve(small_problem(0), method="scp")


def feasible_points(q: Quartic, rng, count: int, lower=None, upper=None):
    """Points meeting the rate rows (increments drawn inside their limits), kept when inside the box."""
    lower = q.lower if lower is None else lower
    upper = q.upper if upper is None else upper
    steps = rng.uniform(-q.rate, q.rate, (count, q.n))
    z = np.linalg.solve(q.D, (q.d0 + steps).T).T
    return z[np.all((z >= lower) & (z <= upper), axis=1)]


def random_box(q: Quartic, rng, scale=0.3):
    centre = rng.uniform(q.lower, q.upper)
    half = scale * (q.upper - q.lower) * rng.uniform(0.05, 1.0, q.n) / 2
    return np.maximum(q.lower, centre - half), np.minimum(q.upper, centre + half)


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_the_underestimator_is_below_J_and_convex_on_its_box(seed):
    problem = small_problem(seed, Np=8, Nc=2)
    q = Quartic(problem)
    rng = np.random.default_rng(seed)
    for _ in range(5):
        lower, upper = random_box(q, rng)
        u = underestimator(q, lower, upper)
        zs = rng.uniform(lower, upper, (40, q.n))
        for z in zs:
            assert under_value(q, u, z, False)[0] <= problem.objective(z) + 1e-9 * (1 + problem.objective(z))
        for a, b in zip(zs[:20], zs[20:]):  # convexity along chords, from values alone
            ga, gb = under_value(q, u, a, False)[0], under_value(q, u, b, False)[0]
            gm = under_value(q, u, (a + b) / 2, False)[0]
            assert gm <= (ga + gb) / 2 + 1e-9 * (1 + abs(ga) + abs(gb))
        z = zs[0]  # its gradient against central differences
        _, grad, _ = under_value(q, u, z)
        h = 1e-6
        fd = [(under_value(q, u, z + h * e, False)[0] - under_value(q, u, z - h * e, False)[0]) / (2 * h)
              for e in np.eye(q.n)]
        np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("seed", [21, 22])
def test_a_node_bound_is_below_every_feasible_point_of_its_box(seed):
    problem = small_problem(seed, Np=8, Nc=2)
    q = Quartic(problem)
    rng = np.random.default_rng(seed)
    for _ in range(4):
        centre = feasible_points(q, rng, 1)
        while not len(centre):
            centre = feasible_points(q, rng, 1)
        half = 0.25 * (q.upper - q.lower) * rng.uniform(0.2, 1.0, q.n)
        lower, upper = np.maximum(q.lower, centre[0] - half), np.minimum(q.upper, centre[0] + half)
        node = evaluate_node(q, Node(lower.copy(), upper.copy()), (lower + upper) / 2, 12)
        feasible = [centre[0], *feasible_points(q, rng, 20000, lower, upper)]
        assert node.bound < np.inf  # the box holds a feasible point
        least = min((problem.objective(z) for z in feasible), default=np.inf)
        assert node.bound <= least + 1e-9 * (1 + least)
        # the same bound in rational arithmetic, from the same point and multipliers
        exact = exact_bound(q, node)
        assert isinstance(exact, mpq)
        float_bound = bb._bound_at(q, node.under, node.lower, node.upper, node.point, node.nu)
        assert float(exact) == pytest.approx(float_bound, rel=1e-9, abs=1e-9)


def box_around_a_feasible_point(q: Quartic, rng, scale: float):
    centre = feasible_points(q, rng, 1)
    while not len(centre):
        centre = feasible_points(q, rng, 1)
    half = scale * (q.upper - q.lower) * rng.uniform(0.2, 1.0, q.n)
    return centre[0], np.maximum(q.lower, centre[0] - half), np.minimum(q.upper, centre[0] + half)


@pytest.mark.parametrize("seed", [51, 52])
def test_the_lifted_bound_is_below_every_feasible_point_of_its_box_and_exact(seed):
    problem = small_problem(seed, Np=8, Nc=2)
    q = Quartic(problem)
    relaxation = LiftedRelaxation(q)
    rng = np.random.default_rng(seed)
    for scale in (0.5, 0.1, 0.02):
        centre, lower, upper = box_around_a_feasible_point(q, rng, scale)
        node = relaxation.solve(lower, upper)
        feasible = [centre, *feasible_points(q, rng, 20000, lower, upper)]
        least = min(problem.objective(z) for z in feasible)
        assert node.bound <= least + 1e-9 * (1 + least)
        exact = relaxation.exact_bound(node)  # the same multipliers, in rational arithmetic
        assert isinstance(exact, mpq)
        assert float(exact) == pytest.approx(node.bound, rel=1e-9, abs=1e-12)
        assert float(exact) <= least + 1e-9 * (1 + least)


def test_one_relaxation_updated_from_box_to_box_bounds_as_a_fresh_one():
    """The node solver is built once and its data updated in place per box: on a sequence of boxes
    (wide, narrow, wide again, tiny) its bound is the one a relaxation built for that box alone gives."""
    q = Quartic(small_problem(53, Np=8, Nc=2))
    rng = np.random.default_rng(53)
    reused = LiftedRelaxation(q)
    for scale in (0.5, 0.05, 0.3, 0.005):
        _, lower, upper = box_around_a_feasible_point(q, rng, scale)
        again, fresh = reused.solve(lower, upper), LiftedRelaxation(q).solve(lower, upper)
        assert again.status == fresh.status == "Solved"
        assert again.bound == pytest.approx(fresh.bound, rel=1e-7, abs=1e-9)


def test_the_lifted_relaxation_is_the_one_its_docstring_states():
    """The relaxation's optimum against the same relaxation written independently in CVXPY (a full
    symmetric matrix of products, McCormick and the squares' cones on the inputs and on the
    increments of each coordinate block)."""
    cp = pytest.importorskip("cvxpy")
    problem = small_problem(61, Np=8, Nc=2)
    q = Quartic(problem)
    rng = np.random.default_rng(61)
    _, lower, upper = box_around_a_feasible_point(q, rng, 0.3)
    node = LiftedRelaxation(q).solve(lower, upper)
    n = q.n
    z, X = cp.Variable(n), cp.Variable((n, n), symmetric=True)
    block = np.any(np.abs(q.MtM) > 0, axis=0) | np.eye(n, dtype=bool)
    constraints = [z >= lower, z <= upper, cp.abs(q.D @ z - q.d0) <= q.rate]
    forms = [(np.eye(n), np.zeros(n), -np.inf, np.inf)]  # (G, g, extra lower, extra upper): f = G z + g
    forms.append((q.D, -q.d0, -q.rate, q.rate))
    for G, g, cap_lo, cap_hi in forms:
        f_lo = np.maximum(np.minimum(G * lower, G * upper).sum(1) + g, cap_lo)
        f_hi = np.minimum(np.maximum(G * lower, G * upper).sum(1) + g, cap_hi)
        F = G @ z + g
        for a in range(n):
            for b in range(a, n):
                support = np.ix_(np.flatnonzero(G[a]), np.flatnonzero(G[b]))
                if not np.all(block[support]):
                    continue
                prod = G[a] @ X @ G[b] + g[b] * (G[a] @ z) + g[a] * (G[b] @ z) + g[a] * g[b]
                if a == b:
                    constraints += [cp.square(F[a]) <= prod, prod <= (f_lo[a] + f_hi[a]) * F[a] - f_lo[a] * f_hi[a]]
                    continue
                constraints += [prod >= f_lo[b] * F[a] + f_lo[a] * F[b] - f_lo[a] * f_lo[b],
                                prod >= f_hi[b] * F[a] + f_hi[a] * F[b] - f_hi[a] * f_hi[b],
                                prod <= f_hi[b] * F[a] + f_lo[a] * F[b] - f_lo[a] * f_hi[b],
                                prod <= f_lo[b] * F[a] + f_hi[a] * F[b] - f_hi[a] * f_lo[b]]
    s = [q.C[t] @ q.C[t] - q.d2[t] + 2 * (q.C[t] @ q.M[t]) @ z + cp.trace(q.MtM[t] @ X) for t in range(len(q.w))]
    objective = sum(q.w[t] * cp.square(s[t]) for t in range(len(q.w))) + q.rho * cp.sum_squares(q.D @ z - q.d0) \
        + q.mu * cp.sum_squares(z)
    value = cp.Problem(cp.Minimize(objective), constraints).solve(solver="CLARABEL")
    assert node.bound == pytest.approx(value, rel=1e-6, abs=1e-8)


def sampled_box(seed: int):
    """A held-out problem, a box around one of its feasible points, and 40 000 feasible points of
    the box drawn with their J: ``(q, lower, upper, points, values)``."""
    problem = small_problem(seed, Np=8, Nc=2)
    q = Quartic(problem)
    rng = np.random.default_rng(seed)
    _, lower, upper = box_around_a_feasible_point(q, rng, 0.4)
    points = feasible_points(q, rng, 40000, lower, upper)
    return q, lower, upper, points, np.array([problem.objective(z) for z in points])


def test_the_reduced_costs_keep_every_point_below_the_cutoff():
    q, lower, upper, points, values = sampled_box(71)
    assert len(points) > 200
    node = LiftedRelaxation(q).solve(lower, upper)
    cutoff = float(np.quantile(values, 0.02))
    assert node.bound <= cutoff
    tight_lower, tight_upper = reduced_cost_box(node, cutoff)
    kept = points[values <= cutoff]
    assert np.all(kept >= tight_lower) and np.all(kept <= tight_upper)
    assert np.all(tight_lower >= lower) and np.all(tight_upper <= upper)


def test_the_optimization_based_tightening_keeps_every_point_below_the_cutoff():
    q, lower, upper, points, values = sampled_box(81)
    relaxation = LiftedRelaxation(q)
    cutoff = float(np.quantile(values, 0.05))
    tight = relaxation.tighten(lower, upper, cutoff)
    assert tight is not None
    kept = points[values <= cutoff]
    assert np.all(kept >= tight[0]) and np.all(kept <= tight[1])
    assert np.sum(tight[1] - tight[0]) < 0.9 * np.sum(upper - lower)  # and it does tighten
    # below the relaxation's own bound no point can be left: the box is proven empty
    bound = relaxation.solve(lower, upper).bound
    assert bound <= values.min() + 1e-9
    assert relaxation.tighten(lower, upper, bound - 1e-3 * (1 + abs(bound))) is None


def test_the_cutoff_tightening_keeps_every_point_below_the_cutoff():
    problem = small_problem(31, Np=8, Nc=2)
    q = Quartic(problem)
    rng = np.random.default_rng(31)
    points = feasible_points(q, rng, 3000)
    assert len(points) > 100
    values = np.array([problem.objective(z) for z in points])
    cutoff = float(np.quantile(values, 0.05))
    tight = q.tighten(q.lower, q.upper, cutoff)
    assert tight is not None
    lower, upper = tight
    kept = points[values <= cutoff]
    assert np.all(kept >= lower) and np.all(kept <= upper)
    assert np.sum(upper - lower) < np.sum(q.upper - q.lower)  # and it does tighten


@pytest.mark.parametrize("seed,Np,Nc,lifted", [(41, 6, 1, True), (42, 6, 1, False), (43, 8, 2, True),
                                               (44, 10, 2, True), (45, 12, 3, True)])
def test_the_proven_optimum_matches_scips(seed, Np, Nc, lifted, compiled_heuristic):
    pytest.importorskip("pyscipopt")
    problem = small_problem(seed, Np, Nc)
    result = rm.certify(problem, time_limit=120, lifted=lifted)
    assert result.status == "optimal", result.message
    assert result.method == "global" and result.stats["exact"]
    lb, J = result.stats["lower_bound"], result.objective
    assert J == pytest.approx(problem.objective(result.inputs), rel=1e-12)
    assert certifies(J, lb)
    scip = rm.solve(problem, method="scip", time_limit=120)
    assert scip.status == "optimal", scip.message
    tol = max(1e-6, 1e-4 * abs(scip.objective))
    assert lb <= scip.objective + 1e-9 * (1 + scip.objective)  # never a bound above the global optimum
    assert J <= scip.objective + tol and scip.objective <= J + tol
    assert scip.stats["lower_bound"] <= J + 1e-9 * (1 + J)


def test_a_time_limited_certificate_is_not_optimal_and_keeps_its_bound():
    problem = rm.paper.paper_problem("distance")
    result = rm.certify(problem, time_limit=0.3)
    assert result.status in ("time_limit", "optimal")
    if result.status == "time_limit":
        assert not certifies(result.objective, result.stats["lower_bound"])
    assert result.stats["lower_bound"] <= 49.0153372  # the proven optimum (Gurobi, SCIP, moment2)


def test_tightening_is_decided_by_node_solves_not_by_a_longer_time_limit():
    # hand-worked from the measured five-robot t = 0 problem: a round of 64 bound solves (8 s
    # estimated), node solves of 31 ms, 2.3 % at the root: branching, whatever the limit
    worth = bb._worth_tightening
    assert not worth(8.0, 0.031, 9.9, 0.023) and not worth(8.0, 0.031, 59.9, 0.023)
    assert worth(8.0, 0.031, 9.9, 0.20)  # 20 % below J (a steady sample): one round, as it fits
    assert not worth(8.0, 0.031, 7.0, 0.20)  # ... unless it does not fit
    assert worth(1.8, 0.0139, 10.0, 0.021)  # N = 3, t = 0: 128 node solves, cheap
    assert not worth(1.8, 0.0139, 6.0, 0.021)  # ... but not under a quarter of 6 s
    rng = np.random.default_rng(5)
    for _ in range(200):  # once a round fits a quarter of the time left, more time changes nothing
        round_time, node_time, gap = rng.uniform(0.01, 10), rng.uniform(1e-3, 0.1), rng.uniform(0, 0.3)
        left = 4 * round_time * rng.uniform(1.001, 2.0)
        assert worth(round_time, node_time, left, gap) == worth(round_time, node_time, 100 * left, gap)


def test_what_the_branch_and_bound_cannot_hold_is_refused_by_name():
    problem = rm.paper.paper_problem("distance").with_constraints(rm.MinimumDistance(0.5))
    with pytest.raises(rm.UnsupportedProblemError, match="minimum-distance"):
        rm.certify(problem)


def test_the_certificate_rule_is_relative_or_absolute():
    assert certifies(1.0, 1.0 - 0.9e-4) and not certifies(1.0, 1.0 - 1.1e-4)
    assert certifies(1e-3, 1e-3 - 0.9e-6)  # the absolute 1e-6 decides where J is small
    assert not certifies(1.80e-4, 9.9e-5)  # the 45 % gap the old rule called certified
    assert not certifies(1.0, 1.0 + 1e-6)  # a bound above J proves nothing


@pytest.mark.slow
@pytest.mark.parametrize("seed", [91, 92, 93])
def test_a_certificate_at_the_paper_horizon_is_never_above_any_solvers_answer(seed, compiled_heuristic):
    """Held-out random states at the paper's horizon (Np = 20, Nc = 4): a proven bound is at or
    below the best answer of SCP, IPOPT from several starts and SCIP, and no method beats the
    proven J by more than the gap."""
    problem = small_problem(seed, Np=20, Nc=4)
    result = rm.certify(problem, time_limit=60)
    assert result.status == "optimal", result.message
    lb, J = result.stats["lower_bound"], result.objective
    assert certifies(J, lb) and lb <= J
    rng = np.random.default_rng(seed)
    q = Quartic(problem)
    answers = [rm.solve(problem, method="scp").objective]
    for start in feasible_points(q, rng, 40)[:4]:
        r = rm.solve(problem, method="ipopt", initial_guess=start.reshape(problem.input_shape))
        if r.status == "optimal":
            answers.append(problem.objective(problem.repair(r.inputs.ravel())))
    if "scip" in rm.METHODS:
        answers.append(rm.solve(problem, method="scip", time_limit=60).objective)
    best = min(answers)
    assert lb <= best + 1e-9 * (1 + abs(best))
    assert J <= best + max(1e-6, 1e-4 * abs(best))
