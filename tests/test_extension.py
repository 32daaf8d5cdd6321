"""Extension is the product: every registered method honours a problem or refuses it, reports the
problem's own J, and user terms, constraints, models, methods, relaxations and hooks work through
the public API."""

import math
import warnings

import numpy as np
import pytest

import relaxmpc as rm

FORMATION = rm.Formation.isosceles()


def base(kind="distance", **changes):
    rng = np.random.default_rng(3)
    positions = FORMATION.positions + rng.normal(scale=0.4, size=(3, 2))
    positions[0] = 0.0
    data = dict(positions=positions, previous_inputs=rng.uniform(-0.5, 0.5, (3, 2)),
                leader_inputs=np.tile([2.0, 0.3], (10, 1)), prediction_horizon=10, control_horizon=3)
    data.update(changes)
    cls = {"distance": rm.DistanceMPC, "centroid": rm.CentroidMPC, "absolute": rm.AbsoluteMPC}[kind]
    return cls.from_formation(FORMATION, **data)


class PenalizedSpeeds(rm.DistanceMPC):
    """A user subclass that changes J by overriding objective and gradient."""

    def objective(self, inputs):
        return super().objective(inputs) + 10.0 * float(np.sum(np.asarray(inputs) ** 2))

    def gradient(self, inputs):
        return np.asarray(super().gradient(inputs)) + 20.0 * np.asarray(inputs)


def pull_term(weight=0.3):
    """A user least-squares term: every input pulled towards 1 m/s."""
    return rm.LeastSquaresTerm(lambda t: t.inputs.reshape(-1) - 1.0,
                               lambda t: rm.TermJacobian(inputs=np.eye(t.inputs.size)), weight=weight,
                               name="pull-to-one", affine=True)


def quartic_term():
    return rm.SmoothTerm(lambda t: float(np.sum(t.inputs**4)),
                         lambda t: rm.TermGradient(inputs=(4 * t.inputs**3).reshape(-1)),
                         lambda t: {("inputs", "inputs"): np.diag((12 * t.inputs**2).reshape(-1))}, name="quartic")


def unicycle_problem():
    model = rm.Unicycle(v_max=3.0, omega_max=2.0)
    p = base()
    return base(model=model, follower_states=np.column_stack([p.positions[1:], [0.1, -0.2]]),
                input_limits_override=model.input_limits(0.05), previous_inputs=np.zeros((3, 2)))


KINDS = {
    "distance": base,
    "centroid": lambda: base("centroid"),
    "absolute": lambda: base("absolute"),
    "distance+bearing": lambda: base(extra_costs=(rm.BearingTracking.from_formation(FORMATION, weight=2.0),)),
    "distance+cone": lambda: base(extra_constraints=(rm.BearingCone.from_formation(FORMATION, half_angle_deg=60,
                                                                                   steps=(9, 10)),)),
    "distance+min-distance": lambda: base(extra_constraints=(rm.MinimumDistance(1.2),)),
    "distance-norm": lambda: base(input_set="norm"),
    "unicycle": unicycle_problem,
    "distance+user-term": lambda: base(extra_costs=(pull_term(),)),
    "distance+smooth-term": lambda: base(extra_costs=(quartic_term(),)),
    "subclass": lambda: PenalizedSpeeds.from_formation(FORMATION, **{k: getattr(base(), k) for k in (
        "positions", "previous_inputs", "leader_inputs", "prediction_horizon", "control_horizon")}),
    "distance+drift": lambda: base(drift=np.array([[0.1, 0.0], [0.2, -0.1], [0.0, 0.3]])),
    "distance+l1": lambda: base(extra_costs=(rm.L1Effort(weight=0.5),)),
    "centroid+l1-increments": lambda: base("centroid", extra_costs=(rm.L1Effort(weight=0.5, on="increments"),)),
    "centroid+linear": lambda: base("centroid", extra_constraints=(
        rm.LinearInputConstraint(np.eye(12)[:2], upper=np.array([0.1, 0.1])),)),
}


@pytest.mark.parametrize("kind", list(KINDS))
def test_every_method_honours_or_refuses_every_problem_kind(kind):
    problem = KINDS[kind]()
    for method in rm.METHODS.names():
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                result = rm.solve(problem, method=method)
        except rm.RelaxmpcError as exc:
            assert str(exc), method  # a refusal names what it cannot honour
            continue
        J = problem.objective(result.inputs)  # the problem's own J (a subclass's override included)
        assert result.objective == pytest.approx(J, rel=1e-12, abs=1e-12), (kind, method)
        if result.status == "optimal":
            assert math.isfinite(result.objective), (kind, method)
            assert problem.constraint_violation(result.inputs) <= 1e-6, (kind, method)


def test_methods_that_bypass_an_overridden_objective_refuse_it_and_slsqp_honours_it():
    problem = KINDS["subclass"]()
    with pytest.raises(rm.UnsupportedProblemError, match="overrides objective, gradient"):
        rm.solve(problem, method="scp")
    with pytest.raises(rm.UnsupportedProblemError, match="overrides"):
        rm.solve(problem, method="ipopt")
    honoured = rm.solve(problem, method="slsqp")
    plain = rm.solve(base(), method="slsqp")
    # the override adds 10 ||U||², so the honoured answer has smaller inputs than the plain one
    assert np.sum(honoured.inputs**2) < np.sum(plain.inputs**2)
    assert honoured.objective == pytest.approx(problem.objective(honoured.inputs), rel=1e-12)


@pytest.mark.parametrize("kind", ["distance+user-term", "distance+bearing", "unicycle", "distance+min-distance"])
def test_scp_and_ipopt_reach_the_same_value_on_extended_problems(kind):
    pytest.importorskip("casadi")
    problem = KINDS[kind]()
    scp, ipopt = rm.solve(problem, method="scp-local"), rm.solve(problem, method="ipopt")
    assert scp.status == ipopt.status == "optimal"
    if np.allclose(scp.inputs, ipopt.inputs, atol=1e-3):  # same basin: same value
        assert scp.objective == pytest.approx(ipopt.objective, rel=1e-6)
    else:  # different local minima: both stationary, checked by the other being no better by far
        assert abs(scp.objective - ipopt.objective) <= 0.05 * max(1.0, ipopt.objective)


def test_a_user_term_changes_the_answer_the_way_its_residuals_say():
    plain, pulled = base(), base(extra_costs=(pull_term(weight=50.0),))
    a, b = rm.solve(plain), rm.solve(pulled)
    # a heavy pull towards 1 m/s moves every input towards 1 (an independent check: the term itself)
    assert np.mean(np.abs(b.inputs - 1.0)) < np.mean(np.abs(a.inputs - 1.0))
    assert b.objective == pytest.approx(pulled.objective(b.inputs), rel=1e-12)
    assert b.objective > plain.objective(b.inputs)


def test_user_term_gradient_and_jacobian_chain_through_the_unicycle_model():
    problem = unicycle_problem().with_costs(pull_term())
    z = np.random.default_rng(0).uniform(-1, 1, problem.n_vars)
    h = 1e-6
    fd = np.array([(problem.objective(z + h * e) - problem.objective(z - h * e)) / (2 * h)
                   for e in np.eye(problem.n_vars)])
    np.testing.assert_allclose(np.ravel(problem.gradient(z)), fd, rtol=1e-5, atol=1e-6)


def test_registered_method_with_the_documented_signature_runs_in_solve_and_simulate():
    calls = []

    def held_inputs(problem, request):
        calls.append(request.initial_guess.shape)
        U = np.repeat(problem.previous_inputs[1:][None], problem.control_horizon, axis=0)
        return rm.SolveResult.from_inputs(problem, U, status="max_iterations", iterations=1)

    rm.register_method("held-inputs", held_inputs, replace=True)
    try:
        result = rm.solve(base(), method="held-inputs")
        assert result.method == "held-inputs" and calls[0] == (base().n_vars,)
        log = rm.simulate(rm.paper_scenario(duration=0.25), "distance", method="held-inputs")
        assert log.metrics()["solver_exceptions"] == 0 and len(calls) == 1 + 5
    finally:
        rm.METHODS.unregister("held-inputs")


def test_a_solver_exception_in_the_loop_is_counted_kept_and_warned_once():
    def broken(problem, request):
        raise RuntimeError("user bug")

    rm.register_method("broken", broken, replace=True)
    try:
        with pytest.warns(RuntimeWarning, match="user bug") as record:
            log = rm.simulate(rm.paper_scenario(duration=0.3), "distance", method="broken")
        assert len(record) == 1
        metrics = log.metrics()
        assert metrics["solver_exceptions"] == 6 and metrics["fallbacks"] == 6
        assert "user bug" in metrics["first_solver_error"]
    finally:
        rm.METHODS.unregister("broken")


def test_a_new_relaxation_reaches_bound_and_scp_relaxed():
    def zero(problem, solver):
        return rm.BoundResult(0.0, "optimal", 0.0, True, "zero", solver)

    rm.register_relaxation("zero-bound", zero, replace=True)
    try:
        problem = base()
        assert rm.bound(problem, "zero-bound").lower_bound == 0.0
        result = rm.solve(problem, method="scp-relaxed", relaxation="zero-bound")
        assert result.stats["relaxation"] == "zero-bound" and result.status == "optimal"
        with pytest.raises(rm.SolverNotFoundError, match="available"):
            rm.bound(problem, "nope")
    finally:
        rm.RELAXATIONS.unregister("zero-bound")


def test_custom_path_and_strategy_from_the_registries():
    @rm.STRATEGIES.register("distance-bearing")
    def distance_bearing(context):
        return rm.DistanceMPC.from_formation(context.scenario.formation, **context.common()).with_costs(
            rm.BearingTracking.from_formation(context.scenario.formation, weight=5.0))

    try:
        sc = rm.paper_scenario(path=rm.sim.PolylinePath(((0, 0), (4, 0), (4, 4))), duration=2.0)
        free, held = rm.simulate(sc, "distance"), rm.simulate(sc, "distance-bearing")
        assert rm.metrics.orientation_error_deg(held, after=20) < rm.metrics.orientation_error_deg(free, after=20)
    finally:
        rm.STRATEGIES.unregister("distance-bearing")


def test_trajectory_plots_cover_any_path():
    from relaxmpc.studies import plotting

    for path in (rm.sim.CirclePath(radius=3.0), rm.sim.PolylinePath(((0, 0), (5, 0), (5, 5)))):
        log = rm.simulate(rm.paper_scenario(path=path, duration=3.0), "distance")
        fig = plotting.trajectories_figure([log])
        corridor = fig.axes[0].lines[0].get_xydata()  # the dashed path
        reach = path.speed * log.times[-1]
        # the drawn path reaches the leader's arc length (no cut-off at max x)
        assert np.min(np.linalg.norm(corridor - path.point(reach), axis=1)) < 0.1
        plotting.plt.close(fig)


def test_scenario_toml_loads_and_refuses_unknown_keys(tmp_path):
    text = """
name = "circle"
strategy = "distance"
duration = 0.5
[formation]
kind = "polygon"
n = 4
side = 1.5
graph = "minimally-rigid"
[initial]
kind = "line"
[path]
kind = "circle"
radius = 5.0
[[costs]]
kind = "bearing"
edges = [[0, 1]]
angles_deg = [45.0]
weight = 1.0
[plant]
kind = "single-integrator"
drift = [[0, 0], [0.1, 0], [0, 0.1], [0, 0]]
"""
    path = tmp_path / "s.toml"
    path.write_text(text)
    sc = rm.load_scenario(path)
    assert sc.n_robots == 4 and isinstance(sc.path, rm.sim.CirclePath) and len(sc.extra_costs) == 1
    assert rm.simulate(sc).metrics()["steps"] == 10
    path.write_text(text.replace("radius = 5.0", "radius = 5.0\nradious = 3"))
    with pytest.raises(rm.InvalidInputError, match="radious"):
        rm.load_scenario(path)
