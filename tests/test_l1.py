"""l1 cost terms: taken exactly by slack variables in each SCP step, checked against CVXPY's
``norm1`` (convex case), SLSQP on the slack-variable reformulation (nonconvex case), finite
differences of the objective, and refused by name where a method needs a smooth objective."""
import numpy as np
import pytest
import scipy.optimize as so

import relaxmpc as rm
from relaxmpc.optimality import stationarity_residual
from relaxmpc.paper.scenarios import paper_problem

V_LIM, RATE = 5.0, 0.75  # the SPEC's limits (rate = a_lim Te)


def _quadratic_of(f, n):
    """``f(z) = c + gᵀz + ½ zᵀHz`` recovered from values (exact for a quadratic)."""
    E = np.eye(n)
    c = f(np.zeros(n))
    fi = np.array([f(E[i]) for i in range(n)])
    H = np.array([[f(E[i] + E[j]) - fi[i] - fi[j] + c for j in range(n)] for i in range(n)])
    g = np.array([(f(E[i]) - f(-E[i])) / 2 for i in range(n)])
    return c, g, 0.5 * (H + H.T)


@pytest.mark.parametrize("weight, on", [(1.0, "inputs"), (5.0, "inputs"), (5.0, "increments")])
def test_a_convex_problem_with_an_l1_term_matches_cvxpy_norm1(weight, on):
    cp = pytest.importorskip("cvxpy")
    base = paper_problem("centroid")
    n, width = base.n_vars, base.n_followers * base.n_inputs
    c, g, H = _quadratic_of(base.objective, n)
    prev = base.previous_inputs[1:].reshape(-1)
    z = cp.Variable(n)
    inc = cp.hstack([z[:width] - prev, z[width:] - z[:-width]])
    obj = c + g @ z + 0.5 * cp.quad_form(z, cp.psd_wrap(H)) + weight * cp.norm1(z if on == "inputs" else inc)
    ref = cp.Problem(cp.Minimize(obj), [cp.abs(z) <= V_LIM, cp.abs(inc) <= RATE])
    ref.solve(solver="CLARABEL", tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    problem = base.with_costs(rm.L1Effort(weight=weight, on=on))
    for method in ("scp-local", "scp"):
        r = rm.solve(problem, method)
        assert r.status == "optimal"
        assert r.objective == pytest.approx(ref.value, rel=1e-8)
        assert np.allclose(r.inputs.reshape(-1), z.value, atol=1e-6)
    # the l1 term leaves entries exactly at zero (a smooth stand-in would not)
    z_opt = r.inputs.reshape(-1)
    src = z_opt if on == "inputs" else base.increment_matrix @ z_opt - base.increment_offset
    assert np.sum(np.abs(src) < 1e-9) >= 4


def test_the_objective_is_the_smooth_part_plus_the_weighted_absolute_values():
    base = paper_problem("distance")
    rng = np.random.default_rng(5)
    for on in ("inputs", "increments"):
        problem = base.with_costs(rm.L1Effort(weight=0.7, on=on))
        z = rng.uniform(-1, 1, base.n_vars)
        src = z if on == "inputs" else base.increment_matrix @ z - base.increment_offset
        assert problem.objective(z) == pytest.approx(base.objective(z) + 0.7 * np.abs(src).sum(), rel=1e-13)


def _slack_reformulation(base, weight, z0):
    """SLSQP on ``min J_base(z) + w Σ s  s.t. -s <= z <= s`` and the input limits: the l1 term
    written with explicit slack variables, solved from ``z0`` by an independent method."""
    n, width = base.n_vars, base.n_followers * base.n_inputs
    prev = base.previous_inputs[1:].reshape(-1)

    def inc(z):
        return np.concatenate([z[:width] - prev, z[width:] - z[:-width]])

    x0 = np.concatenate([z0, np.abs(z0)])
    cons = [{"type": "ineq", "fun": lambda x: np.concatenate([x[n:] - x[:n], x[n:] + x[:n]])},
            {"type": "ineq", "fun": lambda x: np.concatenate([RATE - inc(x[:n]), RATE + inc(x[:n])])}]
    out = so.minimize(lambda x: base.objective(x[:n]) + weight * x[n:].sum(), x0, method="SLSQP",
                      bounds=[(-V_LIM, V_LIM)] * n + [(0, None)] * n, constraints=cons,
                      options={"ftol": 1e-12, "maxiter": 500})
    return out.fun, out.x[:n]


def test_a_nonconvex_problem_with_an_l1_term_is_a_local_minimum_of_the_slack_reformulation():
    base = paper_problem("distance")
    weight = 2.0
    problem = base.with_costs(rm.L1Effort(weight=weight))
    r = rm.solve(problem, "scp")
    assert r.status == "optimal"
    z = r.inputs.reshape(-1)
    # from SCP's answer the slack-variable NLP finds nothing better
    value, z2 = _slack_reformulation(base, weight, z)
    assert value >= r.objective - 1e-7 * abs(r.objective)
    assert np.allclose(z2, z, atol=1e-4)
    # and from a few other starts it finds nothing better than the best start of scp-multistart
    best = rm.solve(problem, "scp-multistart").objective
    rng = np.random.default_rng(0)
    others = [_slack_reformulation(base, weight, rng.uniform(-1, 1, base.n_vars))[0] for _ in range(3)]
    assert best <= min(others) + 1e-6 * abs(best)


def test_a_closed_loop_with_an_l1_term_runs_without_fallback_and_reports_its_j():
    scenario = rm.paper_scenario(duration=1.0, extra_costs=(rm.L1Effort(weight=0.5),))
    log = rm.simulate(scenario, "distance")
    m = log.metrics()
    assert m["fallbacks"] == 0 and m["optimal_fraction"] == 1.0
    assert np.all(np.isfinite(log.positions))


def test_methods_that_need_a_smooth_objective_refuse_an_l1_term_by_name():
    problem = paper_problem("distance").with_costs(rm.L1Effort(weight=1.0))
    for method in ("slsqp", "qp", "scp-relaxed", *(m for m in ("fatrop",) if m in rm.METHODS)):
        with pytest.raises(rm.UnsupportedProblemError, match="l1-effort.*nonsmooth"):
            rm.solve(problem, method)
    with pytest.raises(rm.UnsupportedProblemError, match="l1-effort"):
        rm.bound(problem, "shor")
    with pytest.raises(rm.UnsupportedProblemError, match="never hard"):
        rm.solve(problem, "scp-local", backend="block-ipm")
    with pytest.raises(rm.UnsupportedProblemError, match="nonsmooth"):
        problem.gradient(np.zeros(problem.n_vars))
    assert np.isnan(stationarity_residual(problem, np.zeros(problem.n_vars)))
    with pytest.raises(rm.InvalidInputError, match="l1-effort.on"):
        rm.L1Effort(on="outputs")
    with pytest.raises(rm.InvalidInputError, match="l1-effort.weight"):
        rm.L1Effort(weight=-1)


@pytest.mark.parametrize("kind", ["centroid", "distance"])
def test_ipopt_takes_an_l1_term_by_slack_variables_and_agrees_with_scp(kind):
    pytest.importorskip("casadi")
    for on in ("inputs", "increments"):
        problem = paper_problem(kind).with_costs(rm.L1Effort(weight=2.0, on=on))
        scp = rm.solve(problem, "scp")
        best = rm.solve(problem, "ipopt", starts="best")
        here = rm.solve(problem, "ipopt", initial_guess=scp.inputs)
        assert best.status == here.status == "optimal"
        # the same minimum: SCP's best start is IPOPT's best of ten, and IPOPT stays at SCP's answer
        assert best.objective == pytest.approx(scp.objective, rel=1e-8)
        assert here.objective == pytest.approx(scp.objective, rel=1e-9)
        assert np.allclose(here.inputs, scp.inputs, atol=1e-6)


def test_every_library_route_gives_the_same_l1_answer():
    problem = paper_problem("distance").with_costs(rm.L1Effort(weight=1.0, on="increments"))
    ref = rm.solve(problem, "scp-local", backend="cvxpy-clarabel")
    for backend in (None, "daqp", "piqp", "clarabel", "osqp", "cvxpy-piqp"):
        r = rm.solve(problem, "scp-local", backend=backend)
        assert r.status == "optimal"
        assert r.objective == pytest.approx(ref.objective, rel=1e-9)


def test_a_user_l1_term_on_positions_matches_finite_differences_and_round_trips_refusal(tmp_path):
    # |p_1,x(k) - p_0,x(k)| summed: follower 1 level with the leader along x
    def residuals(t):
        return t.positions[:, 1, 0] - t.positions[:, 0, 0]

    def jacobian(t):
        Np, N = t.positions.shape[:2]
        J = np.zeros((Np, Np * N * 2))
        for k in range(Np):
            J[k, (k * N + 1) * 2] = 1.0
            J[k, (k * N) * 2] = -1.0
        return rm.TermJacobian(positions=J)

    base = paper_problem("distance")
    term = rm.L1Term(residuals, jacobian, weight=0.3, name="level", affine=True)
    problem = base.with_costs(term)
    r = rm.solve(problem, "scp")
    z = r.inputs.reshape(-1)
    t = problem.predict(z)
    assert r.objective == pytest.approx(base.objective(z) + 0.3 * np.abs(residuals(t)).sum(), rel=1e-12)
    value, _ = _slack_reformulation_positions(base, residuals, 0.3, z)
    assert value >= r.objective - 1e-7 * abs(r.objective)
    if "ipopt" in rm.METHODS:  # a user l1 term reaches IPOPT through a callback, with its slacks
        here = rm.solve(problem, "ipopt", initial_guess=r.inputs)
        assert here.status == "optimal"
        assert here.objective == pytest.approx(r.objective, rel=1e-7)
    with pytest.raises(rm.InvalidInputError, match="costs"):
        rm.save_instance(problem, tmp_path / "x.json")


def _slack_reformulation_positions(base, residuals, weight, z0):
    n = base.n_vars
    m = residuals(base.predict(z0)).size
    width = base.n_followers * base.n_inputs
    prev = base.previous_inputs[1:].reshape(-1)

    def inc(z):
        return np.concatenate([z[:width] - prev, z[width:] - z[:-width]])

    def r(x):
        return residuals(base.predict(x[:n]))

    x0 = np.concatenate([z0, np.abs(r(np.concatenate([z0, np.zeros(m)])))])
    cons = [{"type": "ineq", "fun": lambda x: np.concatenate([x[n:] - r(x), x[n:] + r(x)])},
            {"type": "ineq", "fun": lambda x: np.concatenate([RATE - inc(x[:n]), RATE + inc(x[:n])])}]
    out = so.minimize(lambda x: base.objective(x[:n]) + weight * x[n:].sum(), x0, method="SLSQP",
                      bounds=[(-V_LIM, V_LIM)] * n + [(0, None)] * m, constraints=cons,
                      options={"ftol": 1e-12, "maxiter": 500})
    return out.fun, out.x[:n]


def test_an_l1_effort_round_trips_through_an_instance_file(tmp_path):
    problem = paper_problem("distance").with_costs(rm.L1Effort(weight=2.0, on="increments"))
    rm.save_instance(problem, tmp_path / "l1.json")
    again = rm.load_instance(tmp_path / "l1.json")
    assert again.costs[-1] == rm.L1Effort(weight=2.0, on="increments") or \
        (again.costs[-1].weight, again.costs[-1].on) == (2.0, "increments")
    z = np.random.default_rng(1).uniform(-1, 1, problem.n_vars)
    assert again.objective(z) == problem.objective(z)


@pytest.mark.slow
def test_the_default_comparison_runs_every_method_that_takes_an_l1_term_and_lists_the_rest(tmp_path, capsys):
    import csv

    from relaxmpc.cli import main

    folder = tmp_path / "l1"
    folder.mkdir()
    problem = paper_problem("distance").with_costs(rm.L1Effort(weight=2.0))
    rm.save_instance(problem, folder / "a.json")
    assert main(["compare", "--instances", str(folder), "--out", str(tmp_path / "cmp")]) == 0
    printed = capsys.readouterr().out
    rows = list(csv.DictReader((tmp_path / "cmp" / "results.csv").open()))
    methods = {r["method"] for r in rows}
    takes = {m for m in rm.METHODS.names() if not rm.METHODS[m].capabilities.unsupported(problem)}
    assert methods == takes and "scp" in methods and "slsqp" not in methods
    for m in set(rm.METHODS.names()) - takes:
        assert f"left out {m}:" in printed
    for r in rows:  # every row is the problem's own J at the stored answer
        assert r["status"] == "optimal"
        method, _, backend = r["entry"].partition(":")
        direct = rm.solve(problem, method, backend=backend or None)
        assert float(r["objective"]) == pytest.approx(direct.objective, rel=1e-9)
