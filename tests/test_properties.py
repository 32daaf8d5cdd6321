"""Property-based tests over random problems (hypothesis)."""

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import relaxmpc as rm
from relaxmpc.optimality import stationarity_residual

SETTINGS = settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def problem_from(seed, n_robots=3, input_set="box", near=False, kind="distance"):
    rng = np.random.default_rng(seed)
    formation = rm.Formation.isosceles(apex_deg=rng.uniform(60, 120)) if n_robots == 3 else \
        rm.Formation.regular_polygon(n_robots, 1.5)
    if near:  # close to the formation: a unique local optimum nearby
        positions = formation.positions + rng.normal(scale=0.1, size=(n_robots, 2))
        positions -= positions[0]
        leader = rng.normal(scale=0.3, size=(12, 2))
        previous = rng.normal(scale=0.2, size=(n_robots, 2))
    else:
        positions = rng.normal(scale=1.5, size=(n_robots, 2))
        positions[0] = 0
        leader = np.array([2.0, 0.3]) + rng.normal(scale=0.3, size=(12, 2))
        previous = rng.uniform(-1, 1, size=(n_robots, 2))
    guess = rng.uniform(-1, 1, size=(3, n_robots - 1, 2))
    cls = rm.DistanceMPC if kind == "distance" else rm.CentroidMPC
    return cls.from_formation(formation, positions=positions, previous_inputs=previous, leader_inputs=leader,
                              prediction_horizon=12, control_horizon=3, input_set=input_set,
                              v_lim=float(rng.uniform(2.0, 5.0)), initial_guess=guess)


@SETTINGS
@given(seed=st.integers(0, 10**6), n_robots=st.sampled_from([3, 4]), input_set=st.sampled_from(["box", "norm"]))
def test_scp_monotone_feasible_and_no_worse_than_its_start(seed, n_robots, input_set):
    problem = problem_from(seed, n_robots, input_set)
    result = rm.solve(problem)
    accepted = [h["objective"] for h in result.history if h["accepted"]]
    # after the first (feasibility-restoring) step from an infeasible start J never increases
    start = 0 if problem.constraint_violation(problem.initial_guess) <= 1e-9 else 1
    tail = accepted[start:]
    assert all(b <= a * (1 + 1e-12) + 1e-12 for a, b in zip(tail, tail[1:]))
    assert problem.constraint_violation(result.inputs) <= 1e-8
    if problem.constraint_violation(problem.initial_guess) <= 1e-9:
        assert result.objective <= problem.objective(problem.initial_guess) + 1e-12


def _relabel(problem, perm):
    """Followers renumbered: new follower f is old follower perm[f] (robot 0 stays the leader)."""
    order = np.concatenate([[0], 1 + np.asarray(perm)])
    inverse = np.argsort(order)
    edges, distances = [], []
    for (i, j), d in zip(problem.edges, problem.desired_distances):
        a, b = sorted((int(inverse[i]), int(inverse[j])))
        edges.append((a, b))
        distances.append(d)
    return problem.replace(positions=problem.positions[order], previous_inputs=problem.previous_inputs[order],
                           initial_guess=problem.initial_guess[:, perm], edges=tuple(edges),
                           desired_distances=np.array(distances))


@SETTINGS
@given(seed=st.integers(0, 10**6), n_robots=st.sampled_from([3, 4]))
def test_relabeling_followers_permutes_the_solution(seed, n_robots):
    problem = problem_from(seed, n_robots, near=True)
    perm = np.random.default_rng(seed).permutation(n_robots - 1)
    base, relabeled = rm.solve(problem), rm.solve(_relabel(problem, perm))
    assert relabeled.objective == np.float64(relabeled.objective)
    np.testing.assert_allclose(relabeled.objective, base.objective, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(relabeled.inputs, base.inputs[:, perm], atol=1e-5)


@SETTINGS
@given(seed=st.integers(0, 10**6), angle=st.floats(-np.pi, np.pi))
def test_rotating_a_norm_problem_rotates_the_solution(seed, angle):
    problem = problem_from(seed, 3, "norm", near=True)
    R = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    rotated = problem.replace(positions=problem.positions @ R.T, previous_inputs=problem.previous_inputs @ R.T,
                              leader_inputs=problem.leader_inputs @ R.T, initial_guess=problem.initial_guess @ R.T)
    assert rotated.objective(problem.initial_guess @ R.T) == np.float64(rotated.objective(problem.initial_guess @ R.T))
    # the problem is invariant: J and feasibility of every input sequence turn with it
    z = np.random.default_rng(seed).normal(size=problem.input_shape)
    np.testing.assert_allclose(rotated.objective(z @ R.T), problem.objective(z), rtol=1e-10)
    # the SCP is not (its trust region is a box on the inputs, which does not turn): both answers
    # are first-order stationary points, each J is the problem's own at its answer, and the
    # rotated answer turned back is as good a point of the original problem
    from relaxmpc.optimality import stationarity_residual

    base, turned = rm.solve(problem, method="scp-local"), rm.solve(rotated, method="scp-local")
    for prob, res in ((problem, base), (rotated, turned)):
        assert res.status == "optimal" and stationarity_residual(prob, res.inputs) <= 1e-4
    back = turned.inputs @ R
    np.testing.assert_allclose(problem.objective(back), turned.objective, rtol=1e-9)
    assert problem.constraint_violation(back) <= 1e-9


@SETTINGS
@given(seed=st.integers(0, 10**6), input_set=st.sampled_from(["box", "norm"]))
def test_centroid_qp_satisfies_kkt(seed, input_set):
    problem = problem_from(seed, 3, input_set, kind="centroid")
    result = rm.solve(problem)
    assert result.status == "optimal"
    assert problem.constraint_violation(result.inputs) <= 1e-8
    # conic interior points stop ~1e-9 inside the cones and the repair step moves the answer a
    # little further in; times the Hessian scale this leaves up to ~1e-5 (2 in 1000 seeds)
    assert stationarity_residual(problem, result.inputs) <= (1e-6 if input_set == "box" else 5e-5)
