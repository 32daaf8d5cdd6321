"""The edges of extension: models declare how their states enter frame R; a double-integrator
loop converges; a model that declares nothing is refused; comparisons cover every method."""
import csv
import subprocess
import sys

import numpy as np
import pytest
from conftest import double_integrator

import relaxmpc as rm


def _double_integrator(kinds=("px", "py", "vx", "vy")):
    return double_integrator(kinds)


def test_states_enter_frame_r_by_their_declared_kinds():
    rng = np.random.default_rng(3)
    a = rng.uniform(-np.pi, np.pi)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])  # frame R's axes in the world
    origin = rng.normal(size=2)
    model = rm.DiscreteTimeModel(lambda x, u, dt: x, lambda x, u, dt: (None, None), state_dim=6, input_dim=2,
                                 state_kinds=("px", "py", "vx", "vy", "angle", "scalar"))
    world = rng.normal(size=(5, 6))
    out = model.states_to_frame(world, origin, R)
    # by hand: coordinates along the frame's axes, the angle relative to its heading
    ex, ey = R[:, 0], R[:, 1]
    d = world[:, :2] - origin
    assert np.allclose(out[:, 0], d @ ex) and np.allclose(out[:, 1], d @ ey)
    assert np.allclose(out[:, 2], world[:, 2:4] @ ex) and np.allclose(out[:, 3], world[:, 2:4] @ ey)
    assert np.allclose(np.exp(1j * out[:, 4]), np.exp(1j * (world[:, 4] - a)))
    assert np.array_equal(out[:, 5], world[:, 5])
    assert rm.Unicycle().frame_kinds() == ("px", "py", "angle")


@pytest.mark.parametrize("kinds, match", [(("px", "py", "scalar", "vx"), "'vx'"), (("px", "py", "vy", "vx"), "'vy'"),
                                          (("py", "px", "vx", "vy"), "position"), (("px", "py", "v", "w"), "unknown"),
                                          (("px", "py", "vx"), "one kind per state")])
def test_bad_state_kinds_are_refused(kinds, match):
    with pytest.raises(rm.InvalidInputError, match=match):
        _double_integrator(kinds)


def test_a_double_integrator_loop_converges_and_an_undeclared_model_is_refused():
    model = _double_integrator()
    sc = rm.paper_scenario(model=model, plant=rm.sim.ModelPlant(model), v_lim=20.0, a_lim=400.0, duration=3.0)
    log = rm.simulate(sc, "distance")
    m = log.metrics()
    assert log.failures == 0 and m["converged"] and m["final_error_m"] < 0.01
    # the plant integrates the model: the logged positions follow the applied accelerations
    Te = sc.sample_time
    v = np.zeros((len(log.inputs) + 1, sc.n_robots - 1, 2))
    for k in range(len(log.inputs)):
        v[k + 1] = v[k] + Te * log.inputs[k, 1:]
    expected = log.positions[0, 1:] + Te * np.cumsum(v[:-1], axis=0)
    assert np.allclose(log.positions[1:, 1:], expected, atol=1e-9)
    undeclared = _double_integrator(kinds=None)
    with pytest.raises(rm.InvalidInputError, match="does not declare how they transform"):
        rm.simulate(sc.with_(model=undeclared, plant=rm.sim.ModelPlant(undeclared)), "distance")


def test_the_default_comparison_covers_every_registered_method():
    from relaxmpc.studies.compare import default_entries

    methods = {e.method for e in default_entries()}
    assert methods == set(rm.METHODS.names())


def test_metrics_read_the_formation_each_sample_targeted():
    distance = rm.STRATEGIES["distance"]

    def growing(context):
        problem = distance(context)
        return problem.replace(desired_distances=problem.desired_distances * (1.0 if context.t < 1.0 else 4 / 3))

    sc = rm.paper_scenario(duration=4.0)
    log = rm.simulate(sc, builder=growing)
    # independent: the largest edge-length error against the schedule, sample by sample
    f = sc.formation
    lengths = np.array([[np.linalg.norm(p[j] - p[i]) for i, j in f.graph.edges] for p in log.positions])
    scale = np.where(log.times < 1.0 - 1e-9, 1.0, 4 / 3)
    expected = np.max(np.abs(lengths - scale[:, None] * f.distances), axis=1)
    assert np.allclose(log.error, expected, atol=1e-12)
    m = log.metrics()
    assert m["converged"] and 1.0 < m["conv_time_s"] < 4.0  # converged again after the switch


def test_metrics_measure_the_points_the_mpc_regulates():
    model = rm.Unicycle(v_max=5.0, omega_max=2.0)
    plant = rm.sim.LookaheadUnicyclePlant(model)
    sc = rm.paper_scenario(plant=plant, duration=3.0, initial_headings=(0.0, 0.3, -0.3))
    log = rm.simulate(sc, "distance")
    m = log.metrics()
    assert m["converged"]  # the look-ahead points converge (the bodies trail them)
    assert log.error[-1] < sc.epsilon


def _extended_problems():
    p = rm.sim.initial_problem(rm.paper_scenario())
    return {
        "minimum-distance": p.replace(extra_constraints=(rm.MinimumDistance(0.3),)),
        "input-magnitude": p.replace(extra_costs=(rm.InputMagnitude(weight=0.1),)),
        "bearing": p.replace(extra_costs=(rm.BearingTracking(edges=[(0, 1)], angles_deg=(30.0,), weight=2.0),)),
        "linear-input": p.replace(extra_constraints=(rm.LinearInputConstraint(matrix=np.ones((1, p.n_vars)),
                                                                              upper=np.array([3.0])),)),
        "unicycle": p.replace(model=rm.Unicycle(), follower_states=np.c_[p.positions[1:], np.zeros(2)]),
        "drift": p.replace(drift=np.tile([0.1, -0.05], (3, 1))),
        "input-limits": p.replace(input_limits_override=rm.InputLimits(upper=(4.0, 3.0), rate=(0.5, 0.6))),
    }


@pytest.mark.parametrize("name", sorted(_extended_problems()))
def test_extended_problems_round_trip_through_instance_files(tmp_path, name):
    """relaxmpc-instance/2: the stored problem evaluates exactly as the original (J and the
    constraint violation at random inputs, compared with the problem built in Python)."""
    import json

    problem = _extended_problems()[name]
    rm.save_instance(problem, tmp_path / "x.json")
    data = json.loads((tmp_path / "x.json").read_text())
    assert data["format"] == "relaxmpc-instance/2"
    again = rm.load_instance(tmp_path / "x.json")
    for seed in range(3):
        z = np.random.default_rng(seed).uniform(-3, 3, problem.n_vars)
        assert again.objective(z) == problem.objective(z)
        assert again.constraint_violation(z) == problem.constraint_violation(z)
    # the paper problem itself keeps the first format
    rm.save_instance(rm.sim.initial_problem(rm.paper_scenario()), tmp_path / "paper.json")
    assert json.loads((tmp_path / "paper.json").read_text())["format"] == "relaxmpc-instance/1"


def test_a_user_term_holding_code_is_refused_by_name(tmp_path):
    p = rm.sim.initial_problem(rm.paper_scenario())
    term = rm.LeastSquaresTerm(residual_function=lambda t: t.positions[:, 1, 0],
                               jacobian_function=lambda t: None, weight=1.0)
    with pytest.raises(rm.InvalidInputError, match=r"^costs\[0\]\.residual_function: a function .* cannot be stored"):
        rm.save_instance(p.replace(extra_costs=(term,)), tmp_path / "u.json")
    assert not (tmp_path / "u.json").exists()


def test_compare_runs_on_a_folder_of_extended_instances(tmp_path):
    folder = tmp_path / "ext"
    folder.mkdir()
    problems = _extended_problems()
    for name in ("minimum-distance", "unicycle"):
        rm.save_instance(problems[name], folder / f"{name}.json")
    done = subprocess.run([sys.executable, "-m", "relaxmpc.cli", "compare", "--instances", str(folder), "--out",
                           str(tmp_path / "cmp"), "--methods", "scp-local,slsqp"], capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-1000:]
    rows = list(csv.DictReader((tmp_path / "cmp" / "results.csv").open()))
    assert {(r["instance"], r["entry"]) for r in rows} == {(i, m) for i in ("minimum-distance", "unicycle")
                                                           for m in ("scp-local", "slsqp")}
    for r in rows:  # the stored problems solve as the ones built in Python do
        direct = rm.solve(problems[r["instance"]], r["entry"])
        assert float(r["objective"]) == pytest.approx(direct.objective, rel=1e-9, abs=1e-12)


# ---------------------------------------------------------------- per-robot limits (heterogeneous fleets)
def _own_limits_met(problem, U, v, rho, input_set):
    """Each follower's speeds and per-step changes against its own limits, by hand (NumPy only)."""
    U = np.asarray(U, dtype=float).reshape(problem.control_horizon, problem.n_followers, 2)
    steps = np.diff(np.concatenate([problem.previous_inputs[1:][None], U]), axis=0)
    size = (lambda a: np.abs(a).max(axis=-1)) if input_set == "box" else (lambda a: np.linalg.norm(a, axis=-1))
    speed, change = size(U).max(axis=0), size(steps).max(axis=0)  # per follower
    return bool(np.all(speed <= np.asarray(v) * (1 + 1e-6)) and np.all(change <= np.asarray(rho) * (1 + 1e-6))), speed


def test_per_robot_box_limits_reach_the_proven_global_optimum():
    """Two followers with their own speed and rate limits: the default SCP meets each robot's own
    limits, each robot runs at its own binding limit, and J equals SCIP's proven global optimum (a
    spatial branch and bound on the same QCQP, code shared only in the problem data)."""
    pytest.importorskip("pyscipopt")
    from relaxmpc.paper import paper_problem

    v, rho = [1.0, 3.0], [0.5, 0.2]
    problem = paper_problem("distance").replace(
        previous_inputs=np.zeros((3, 2)), input_limits_override=rm.InputLimits.per_robot(v, rho))
    ours = rm.solve(problem)
    ok, speed = _own_limits_met(problem, ours.inputs, v, rho, "box")
    assert ours.status == "optimal" and ok
    # each robot is held by its own limit: the first by its speed (1 < 4 steps x 0.5), the second by
    # its rate chain from rest (4 steps x 0.2 = 0.8 < 3)
    assert speed[0] == pytest.approx(1.0, abs=1e-9) and speed[1] == pytest.approx(0.8, abs=1e-9)
    proven = rm.solve(problem, method="scip", time_limit=120)
    assert proven.status == "optimal"
    assert ours.objective == pytest.approx(proven.objective, rel=1e-6)
    assert ours.objective == pytest.approx(problem.objective(ours.inputs), rel=1e-12)


def test_per_robot_norm_limits_agree_with_ipopt_and_shared_rows_are_the_paper_limits():
    from relaxmpc.paper import paper_problem

    base = paper_problem("distance").replace(previous_inputs=np.zeros((3, 2)))
    v, rho = [1.0, 3.0], [0.5, 0.2]
    problem = base.replace(input_limits_override=rm.InputLimits.per_robot(v, rho, input_set="norm"))
    assert problem.input_set == "norm"  # the limits given decide the set every method reads
    for method in ("scp", "scp-local", "ipopt"):
        result = rm.solve(problem, method=method, initial_guess=problem.default_guess())
        ok, _ = _own_limits_met(problem, result.inputs, v, rho, "norm")
        assert result.status == "optimal" and ok, method
    from relaxmpc.optimality import stationarity_residual

    local = rm.solve(problem, method="scp-local", initial_guess=problem.default_guess())
    ref = rm.solve(problem, method="ipopt", initial_guess=problem.default_guess())
    # one start may end at another local minimum (186.82 against IPOPT's 186.56 here), but a
    # stationary one (KKT by NNLS on the active constraints' gradients), and the default's starts
    # reach IPOPT's value
    assert stationarity_residual(problem, local.inputs) < 1e-5
    assert rm.solve(problem).objective <= ref.objective * (1 + 1e-9)
    # limits equal for every robot are the paper's limits: same problem, same answer
    shared = base.replace(input_limits_override=rm.InputLimits.per_robot([5.0, 5.0], [0.75, 0.75]))
    assert shared.input_limits.n_robots is None
    assert rm.solve(shared).objective == pytest.approx(rm.solve(base).objective, rel=1e-12)
    with pytest.raises(rm.UnsupportedProblemError, match="uniform input limit"):
        rm.bound(problem.replace(input_limits_override=rm.InputLimits.per_robot(v, rho)), "shor-rlt")


def test_a_closed_loop_with_per_robot_limits_has_no_fallback_and_keeps_each_robot_within_its_own():
    from relaxmpc.sim import paper_scenario

    v, rho = [2.0, 4.0], [0.3, 0.75]
    for input_set in ("box", "norm"):
        scenario = paper_scenario(5.0, input_limits=rm.InputLimits.per_robot(v, rho, input_set=input_set),
                                  duration=2.0)
        log = rm.simulate(scenario, strategy="distance", method="scp-local")
        assert [int(r["fallback"]) for r in log.solver] == [0] * len(log.solver), input_set
        assert all(r["status"] == "optimal" for r in log.solver)
        if input_set == "norm":  # the plant saturates each follower at its own speed (world frame)
            speeds = np.linalg.norm(np.asarray(log.inputs)[:, 1:], axis=-1).max(axis=0)
            assert np.all(speeds <= np.array(v) * (1 + 1e-9)) and speeds[0] == pytest.approx(2.0, rel=1e-6)


def test_per_robot_limits_round_trip_and_bad_shapes_are_refused_by_field(tmp_path):
    from relaxmpc.paper import paper_problem

    problem = paper_problem("distance").replace(
        previous_inputs=np.zeros((3, 2)), input_limits_override=rm.InputLimits.per_robot([1.0, 3.0], [0.5, 0.2]))
    rm.save_instance(problem, tmp_path / "fleet.json")
    again = rm.load_instance(tmp_path / "fleet.json")
    z = np.random.default_rng(0).uniform(-1, 1, problem.n_vars)
    assert again.objective(z) == problem.objective(z)
    assert again.input_limits.violation(again, z) == problem.input_limits.violation(problem, z) > 0
    for build, field in [
        (lambda: rm.InputLimits.per_robot([1.0, 3.0], [0.5, 0.2, 0.1]), "limits.a_lim"),
        (lambda: rm.InputLimits(upper=[[1.0, 1.0], [2.0, 2.0]], rate=[[0.5, 0.5]] * 3), "limits"),
        (lambda: rm.InputLimits(upper=[[1.0, 2.0], [1.0, 1.0]], set="norm"), "input_set"),
        (lambda: rm.InputLimits(upper=[[[1.0, 2.0]]]), "limits.v_lim"),
        (lambda: paper_problem("distance").replace(input_limits_override=rm.InputLimits.per_robot([1, 2, 3], 0.5)),
         "limits"),
    ]:
        with pytest.raises(rm.InvalidInputError) as caught:
            build()
        assert caught.value.field == field


def test_a_drifting_leader_leaves_no_static_error_with_the_drift_estimator():
    """The leader's own drift used to leave a static error (7.8e-3 m on a straight path): the
    leader's roll-out over the horizon moved it without its drift, so its predicted inputs closed a
    lag it never closes. Now the offset-free loop reaches the undisturbed run's error."""
    path = rm.sim.StraightPath()
    undisturbed = rm.simulate(rm.paper_scenario(path=path, duration=8.0), "distance")
    errors = {}
    for name, velocities in (("leader", [[0.3, -0.2], [0.0, 0.0], [0.0, 0.0]]),
                             ("all alike", [[0.3, -0.2]] * 3)):
        plant = rm.sim.SingleIntegratorPlant(disturbance=rm.sim.ConstantDrift(velocities=velocities))
        scenario = rm.paper_scenario(path=path, plant=plant, duration=8.0)
        plain = rm.simulate(scenario, "distance")
        offset_free = rm.simulate(scenario, "distance", estimator=rm.sim.DriftEstimator(gain=0.5))
        last = plain.times >= plain.times[-1] - 2.0
        errors[name] = (np.mean(plain.error[last]), np.mean(offset_free.error[last]))
        assert errors[name][1] <= np.mean(undisturbed.error[last]) + 1e-5, (name, errors[name])
        assert np.allclose(offset_free.estimates[-1][0], velocities[0], atol=1e-3)  # the leader's drift found
    assert errors["leader"][0] > 1e-2  # without the estimate the leader's drift does leave an error


def test_refusals_say_why():
    from relaxmpc.paper import paper_problem

    problem = paper_problem("distance")
    for changed, part, reason in [
        (problem.replace(input_set="norm"), "input_set 'norm'", "quadratic rows"),
        (problem.with_constraints(rm.MinimumDistance(0.1)), "minimum-distance", "stage-wise path constraints"),
    ]:
        with pytest.raises(rm.UnsupportedProblemError) as caught:
            rm.solve(changed, method="fatrop")
        assert part in str(caught.value) and reason in str(caught.value) and "use 'ipopt'" in str(caught.value)
    with pytest.raises(rm.UnsupportedProblemError, match="the QCQP has box limits only"):
        rm.solve(problem.replace(input_set="norm"), method="scip")
    with pytest.raises(rm.InvalidInputError) as caught:
        rm.Capabilities(why={"cost": "a typo"})
    assert caught.value.field == "why"


# ---------------------------------------------------------------- world-frame constraints
def test_keep_out_values_and_jacobian_match_finite_differences():
    from relaxmpc.paper import paper_problem

    problem = paper_problem("distance").with_constraints(rm.KeepOut(centre=(0.5, -1.0), radius=0.8))
    con = problem.constraints[-1]
    z = np.random.default_rng(1).uniform(-2, 2, problem.n_vars)
    t = problem.predict(z)
    P = t.positions  # (Np, N, 2)
    by_hand = 0.64 - ((P[:, 1:, 0] - 0.5) ** 2 + (P[:, 1:, 1] + 1.0) ** 2)
    assert np.allclose(con.values(t), by_hand.reshape(-1))
    G = problem.chain(t, con.jacobian(t)).toarray()
    h = 1e-6
    for j in range(problem.n_vars):
        e = np.zeros(problem.n_vars)
        e[j] = h
        fd = (con.values(problem.predict(z + e)) - con.values(problem.predict(z - e))) / (2 * h)
        assert np.allclose(G[:, j], fd, atol=1e-6)


def test_a_world_fixed_obstacle_is_avoided_in_the_closed_loop_and_scp_agrees_with_ipopt():
    """An obstacle fixed in the world, in the way of a follower on a straight path, rebuilt in
    frame R each sample by a builder (the documented pattern): no follower comes within its
    radius (measured on the logged world positions), while without it one does."""
    obstacle, radius = np.array([3.3, 1.95]), 0.4  # on follower 1's free path at t = 1.75 s

    def builder(context):
        keep_out = rm.KeepOut(centre=context.to_frame(obstacle), radius=radius)
        return rm.sim.distance_problem(context).with_constraints(keep_out)

    scenario = rm.paper_scenario(path=rm.sim.StraightPath(start=(0.0, 1.0)), duration=3.0)
    free = rm.simulate(scenario, "distance")
    kept = rm.simulate(scenario, "distance", builder=builder)
    gap = lambda log: np.linalg.norm(np.asarray(log.positions)[:, 1:] - obstacle, axis=-1).min()  # noqa: E731
    assert gap(free) < 0.1
    assert gap(kept) >= radius * (1 - 1e-6)
    assert all(r["status"] == "optimal" and not r["fallback"] for r in kept.solver)
    # one sample's problem: the default SCP's answer meets the constraint and is no worse than
    # IPOPT's from the paper's start (CasADi builds the same constraint from casadi_values)
    from relaxmpc.paper import paper_problem

    problem = paper_problem("distance").with_constraints(rm.KeepOut(centre=(0.5, 0.3), radius=0.6))
    ours = rm.solve(problem)
    ref = rm.solve(problem, method="ipopt", initial_guess=problem.default_guess())
    assert ours.status == ref.status == "optimal"
    assert np.max(problem.constraints[-1].values(problem.predict(ours.inputs.reshape(-1)))) <= 1e-7
    assert ours.objective <= ref.objective * (1 + 1e-6)


def test_the_frame_helpers_invert_each_other_and_match_the_problem_positions():
    seen = {}

    def builder(context):
        seen.setdefault("context", context)
        return rm.sim.distance_problem(context)

    rm.simulate(rm.paper_scenario(duration=0.1), "distance", builder=builder)
    c = seen["context"]
    world = np.asarray(c.estimate.positions)
    assert np.allclose(c.to_frame(world), c.positions) and np.allclose(c.to_world(c.positions), world)


def test_limits_for_more_input_components_take_the_default_rate_for_each():
    """InputLimits(upper=[4 values]) was refused naming limits.a_lim (the default rate had two
    entries); the default rate is now 0.75 m/s for every component given."""
    four = rm.InputLimits(upper=[1.0, 2.0, 3.0, 4.0])
    assert four.rate.tolist() == [0.75] * 4 and four.lower.tolist() == [-1.0, -2.0, -3.0, -4.0]
    with pytest.raises(rm.InvalidInputError, match="one per input component") as caught:
        rm.InputLimits(upper=[1.0, 2.0, 3.0, 4.0], rate=[0.5, 0.5])
    assert caught.value.field == "limits.a_lim"
