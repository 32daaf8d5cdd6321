"""Problem objects: J, gradient and Jacobian against finite differences; instance round trips."""

import json

import numpy as np
import pytest
from conftest import random_problem

from relaxmpc import CentroidMPC, DistanceMPC, InvalidInputError, load_instance, save_instance
from relaxmpc.instances import problem_from_dict, problem_to_dict


def central_difference(f, x, h=1e-6):
    g = np.zeros_like(x)
    for i in range(x.size):
        e = np.zeros_like(x)
        e.flat[i] = h
        g.flat[i] = (f(x + e) - f(x - e)) / (2 * h)
    return g


@pytest.mark.parametrize("kind", ["distance", "centroid"])
@pytest.mark.parametrize("seed", range(4))
def test_gradient_matches_finite_differences(kind, seed):
    problem = random_problem(kind, seed)
    U = np.random.default_rng(seed + 100).uniform(-2, 2, problem.input_shape)
    fd = central_difference(problem.objective, U)
    np.testing.assert_allclose(problem.gradient(U), fd, rtol=1e-6, atol=1e-5)


@pytest.mark.parametrize("kind", ["distance", "centroid"])
def test_term_jacobians_chained_through_the_model_match_finite_differences(kind):
    problem = random_problem(kind, 7, n_robots=4)
    z = np.random.default_rng(1).uniform(-2, 2, problem.n_vars)
    for term in problem.costs:
        def residuals(x, term=term):
            return term.residuals(problem.predict(x))
        fd = np.column_stack([(residuals(z + h) - residuals(z - h)) / 2e-6 for h in 1e-6 * np.eye(problem.n_vars)])
        t = problem.predict(z)
        np.testing.assert_allclose(problem.chain(t, term.jacobian(t)).toarray(), fd, rtol=1e-6, atol=1e-5)


def test_objective_matches_a_direct_simulation_of_spec_section_3():
    problem = random_problem("distance", 3)
    U = np.random.default_rng(3).uniform(-2, 2, problem.input_shape)
    Te, p = problem.sample_time, problem.positions.copy()
    uprev = problem.previous_inputs[1:]
    J = 0.0
    for k in range(problem.prediction_horizon):
        uF = U[min(k, problem.control_horizon - 1)]
        p = p + Te * np.vstack([problem.leader_inputs[k], uF])
        for (i, j), d in zip(problem.edges, problem.desired_distances):
            J += problem.q * (d**2 - np.sum((p[j] - p[i]) ** 2)) ** 2
    for k in range(problem.control_horizon):
        J += problem.r * np.sum((U[k] - (uprev if k == 0 else U[k - 1])) ** 2)
    assert problem.objective(U) == pytest.approx(J, rel=1e-12)


def test_centroid_objective_matches_direct_computation():
    problem = random_problem("centroid", 4)
    U = np.random.default_rng(4).uniform(-2, 2, problem.input_shape)
    N = problem.n_robots
    C = np.eye(N) - np.ones((N, N)) / N
    p, J = problem.positions.copy(), 0.0
    yd = C @ problem.desired_positions
    for k in range(problem.prediction_horizon):
        p = p + problem.sample_time * np.vstack([problem.leader_inputs[k], U[min(k, problem.control_horizon - 1)]])
        J += problem.q * np.sum((yd - C @ p) ** 2)
    dU = np.diff(np.concatenate([problem.previous_inputs[None, 1:], U]), axis=0)
    J += problem.r * np.sum(dU**2)
    assert problem.objective(U) == pytest.approx(J, rel=1e-12)


@pytest.mark.parametrize("input_set", ["box", "norm"])
def test_constraint_violation_hand_worked(input_set):
    problem = random_problem("distance", 1, input_set=input_set, v_lim=2.0,
                             previous_inputs=np.zeros((3, 2)))
    U = np.zeros(problem.input_shape)
    assert problem.constraint_violation(U) == 0.0
    U[0, 0] = [0.5, 0.5]  # change of 0.5 per component; rate limit is 0.75
    expected = 0.0 if input_set == "box" else 0.0
    assert problem.constraint_violation(U) == pytest.approx(expected)
    U[0, 0] = [0.7, 0.7]  # norm of the change 0.99 > 0.75, components 0.7 < 0.75
    expected = 0.0 if input_set == "box" else np.hypot(0.7, 0.7) - 0.75
    assert problem.constraint_violation(U) == pytest.approx(expected)


@pytest.mark.parametrize("kind", ["distance", "centroid"])
def test_instance_round_trip(kind, tmp_path):
    problem = random_problem(kind, 5, input_set="norm",
                             initial_guess=np.full((3, 2, 2), 0.25))
    path = tmp_path / "p.json"
    save_instance(problem, path)
    again = load_instance(path)
    assert type(again) is type(problem)
    assert problem_to_dict(again) == problem_to_dict(problem)
    U = np.random.default_rng(0).uniform(-1, 1, problem.input_shape)
    assert again.objective(U) == problem.objective(U)
    assert json.loads(path.read_text())["format"] == "relaxmpc-instance/1"


def test_loaded_kind_selects_the_problem_class(tmp_path):
    data = problem_to_dict(random_problem("centroid", 0))
    assert isinstance(problem_from_dict(data), CentroidMPC)
    data = problem_to_dict(random_problem("distance", 0))
    assert isinstance(problem_from_dict(data), DistanceMPC)


@pytest.mark.parametrize("change, field", [
    ({"control_horizon": 30}, "horizon.control"),
    ({"sample_time": -1.0}, "sample_time"),
    ({"v_lim": float("nan")}, "limits.v_lim"),
    ({"leader_inputs": np.zeros((3, 2))}, "leader_inputs"),
    ({"previous_inputs": np.zeros((2, 2))}, "previous_inputs"),
    ({"initial_guess": np.zeros((2, 2, 2))}, "initial_guess"),
    ({"previous_inputs": np.array([[0, 0], [9.0, 0], [0, 0]])}, "previous_inputs[1]"),
    ({"input_set": "ball"}, "input_set"),
])
def test_invalid_data_names_the_field(change, field):
    with pytest.raises(InvalidInputError) as err:
        random_problem("distance", 0, **change)
    assert err.value.field == field
