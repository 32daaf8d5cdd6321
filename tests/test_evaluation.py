"""The structured evaluation (compiled built-in parts, user parts in NumPy) against a NumPy reference
that shares no code with it (tests/reference.py), the problems' own term code, and finite
differences."""

import dataclasses

import numpy as np
import pytest
import reference as ref
import scipy.sparse as sp
from conftest import double_integrator, random_problem

import relaxmpc as rm
from relaxmpc.evaluation.layout import block_layout
from relaxmpc.evaluation.program import program_of
from relaxmpc.modelling.formation import Formation, Graph
from relaxmpc.studies.transient import grid_formation, transient_problem


def _rigid(seed: int, n_robots: int = 6):
    rng = np.random.default_rng(seed)
    formation = Formation.regular_polygon(n_robots, side=1.5, edges=Graph.minimally_rigid(n_robots).edges)
    positions = formation.positions + rng.normal(scale=0.5, size=(n_robots, 2))
    return rm.DistanceMPC.from_formation(formation, positions=positions,
                                         previous_inputs=rng.uniform(-1, 1, (n_robots, 2)),
                                         leader_inputs=np.tile([2.0, 0.3], (10, 1)), prediction_horizon=10,
                                         control_horizon=3)


DISTANCE = [lambda: random_problem("distance", 3), lambda: random_problem("distance", 4, n_robots=5),
            lambda: _rigid(5), lambda: transient_problem(grid_formation(9), 2, prediction_horizon=12)]


@pytest.mark.parametrize("make", DISTANCE)
def test_distance_objective_gradient_and_newton_hessian_match_the_independent_reference(make):
    problem = make()
    D = ref.data(problem)
    prog = program_of(problem)
    rng = np.random.default_rng(1)
    for z in (rng.uniform(-2, 2, problem.n_vars), np.zeros(problem.n_vars)):
        assert prog.objective(z) == pytest.approx(ref.objective(D, z), rel=1e-12, abs=1e-12)
        assert problem.objective(z) == pytest.approx(ref.objective(D, z), rel=1e-12, abs=1e-12)
        g, H = prog.model_at(z, "newton", 1.0)
        np.testing.assert_allclose(g, ref.gradient(D, z), rtol=1e-10, atol=1e-9)
        # the exact Hessian (single integrator: affine prediction) against differences of the gradient
        np.testing.assert_allclose(H.dense(), ref.hessian(D, z), rtol=1e-5, atol=1e-5 * max(1.0, abs(g).max()))


@pytest.mark.parametrize("make", DISTANCE[:3])
def test_gauss_newton_model_is_the_residual_jacobian_product(make):
    problem = make()
    D = ref.data(problem)
    z = np.random.default_rng(2).uniform(-1, 1, problem.n_vars)

    def residuals(w):  # the tracking residuals and the scaled input increments, from the reference
        P = ref.positions(D, w.reshape(D["Nc"], -1, 2))
        r = [np.sqrt(D["q"]) * (D["d"][e] ** 2 - np.sum((P[:, j] - P[:, i]) ** 2, axis=1))
             for e, (i, j) in enumerate(D["edges"])]
        U = w.reshape(D["Nc"], -1, 2)
        before = np.concatenate([D["u_prev"][1:][None], U[:-1]], axis=0)
        return np.concatenate(r + [np.sqrt(D["r"]) * (U - before).reshape(-1)])

    Jr = np.column_stack([(residuals(z + h) - residuals(z - h)) / 2e-6 for h in 1e-6 * np.eye(problem.n_vars)])
    _, H = program_of(problem).model_at(z, "gauss-newton")
    np.testing.assert_allclose(H.dense(), 2 * Jr.T @ Jr, rtol=1e-6, atol=1e-6)


def _pair_term(edges):
    """A user pair term: the squared lengths of chosen pairs track 2 m², written on edge vectors."""
    def r(X):
        return 4.0 - np.sum(X * X, axis=2)

    def J(X):
        return -2.0 * X[:, :, None, :]

    return rm.PairTerm(edges, r, J, weight=0.3, name="pair-user")


def _ls_term():
    """A user least-squares term on the followers' positions (a dense Jacobian)."""
    def r(t):
        return (t.positions[:, 1:, :] - 1.0).reshape(-1)

    def J(t):
        Np, N = t.positions.shape[:2]
        M = np.zeros((Np * (N - 1) * 2, Np * N * 2))
        row = 0
        for k in range(Np):
            for i in range(1, N):
                for d in range(2):
                    M[row, (k * N + i) * 2 + d] = 1.0
                    row += 1
        return rm.TermJacobian(positions=M)

    return rm.LeastSquaresTerm(r, J, weight=0.2, name="ls-user")


def _smooth_term():
    def v(t):
        return 0.1 * float(np.sum(t.inputs ** 4))

    def g(t):
        return rm.TermGradient(inputs=0.4 * t.inputs.reshape(-1) ** 3)

    def h(t):
        return {("inputs", "inputs"): sp.diags(1.2 * t.inputs.reshape(-1) ** 2)}

    return rm.SmoothTerm(v, g, h, name="quartic")


def _unicycle_problem():
    model = rm.Unicycle(v_max=3.0, omega_max=2.0)
    rng = np.random.default_rng(4)
    formation = Formation.isosceles()
    p = formation.positions + rng.normal(scale=0.4, size=(3, 2))
    states = np.column_stack([p[1:], rng.uniform(-1, 1, 2)])
    return rm.DistanceMPC.from_formation(formation, positions=p, previous_inputs=np.zeros((3, 2)),
                                         leader_inputs=np.tile([1.0, 0.2], (10, 1)), prediction_horizon=10,
                                         control_horizon=3, model=model, follower_states=states,
                                         input_limits_override=model.input_limits(0.05))


def _discrete_time_problem():
    """A double integrator as a user model (states: position, velocity; inputs: acceleration)."""
    Te = 0.05
    model = double_integrator()
    rng = np.random.default_rng(6)
    formation = Formation.isosceles()
    p = formation.positions + rng.normal(scale=0.4, size=(3, 2))
    states = np.column_stack([p[1:], rng.normal(scale=0.3, size=(2, 2))])
    return rm.DistanceMPC.from_formation(formation, positions=p, previous_inputs=np.zeros((3, 2)),
                                         leader_inputs=np.tile([1.0, 0.2], (10, 1)), prediction_horizon=10,
                                         control_horizon=3, model=model, follower_states=states, sample_time=Te,
                                         a_lim=400.0)


KINDS = {
    "centroid": lambda: random_problem("centroid", 5, n_robots=4),
    "absolute": lambda: rm.AbsoluteMPC.from_formation(Formation.isosceles(), positions=np.random.default_rng(1)
                                                      .normal(size=(3, 2)), previous_inputs=np.zeros((3, 2)),
                                                      leader_inputs=np.ones((8, 2)), prediction_horizon=8),
    "bearing": lambda: random_problem("distance", 6).with_costs(
        rm.BearingTracking(edges=((0, 1), (1, 2)), angles_deg=(30.0, -80.0), weight=0.7)),
    "magnitude": lambda: random_problem("distance", 7).with_costs(rm.InputMagnitude(weight=0.3)),
    "pair-term": lambda: random_problem("distance", 8, n_robots=4).with_costs(_pair_term(((0, 2), (1, 3)))),
    "least-squares-term": lambda: random_problem("distance", 9).with_costs(_ls_term()),
    "smooth-term": lambda: random_problem("distance", 10).with_costs(_smooth_term()),
    "drift": lambda: random_problem("distance", 11, drift=np.random.default_rng(0).normal(scale=0.2, size=(3, 2))),
    "unicycle": _unicycle_problem,
    "discrete-time": _discrete_time_problem,
}


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_every_part_kind_matches_the_problems_own_evaluation_and_finite_differences(kind):
    problem = KINDS[kind]()
    prog = program_of(problem)
    rng = np.random.default_rng(3)
    z = rng.uniform(-0.8, 0.8, problem.n_vars)
    assert prog.objective(z) == pytest.approx(problem.objective(z), rel=1e-11, abs=1e-11)
    g, H = prog.model_at(z, "gauss-newton")
    np.testing.assert_allclose(g, ref.finite_gradient(problem.objective, z), rtol=1e-6,
                               atol=1e-6 * max(1.0, abs(g).max()))
    dense = H.dense()
    np.testing.assert_allclose(dense, dense.T, atol=1e-12)
    assert np.linalg.eigvalsh(dense).min() >= -1e-9 * max(1.0, abs(dense).max())  # Gauss-Newton is PSD


@pytest.mark.parametrize("kind", ["bearing", "centroid", "absolute", "magnitude", "drift", "unicycle"])
def test_exact_model_is_the_hessian(kind):
    """The Newton model against central differences of the gradient: for the affine predictions,
    and for the unicycle, whose prediction's own second derivatives the model includes."""
    problem = KINDS[kind]()
    z = np.random.default_rng(5).uniform(-0.8, 0.8, problem.n_vars)
    _, H = program_of(problem).model_at(z, "newton", 1.0)
    fd = np.column_stack([(ref.finite_gradient(problem.objective, z + h, 1e-5)
                           - ref.finite_gradient(problem.objective, z - h, 1e-5)) / 2e-4
                          for h in 1e-4 * np.eye(problem.n_vars)])
    np.testing.assert_allclose(H.dense(), 0.5 * (fd + fd.T), rtol=1e-3, atol=1e-3 * max(1.0, abs(fd).max()))


def _bearing_pair_term(edges, angles_deg, weight, exact_hessian):
    """A bearing term written by a user as a PairTerm: ``r = x - |x| b`` (its Hessian given, or
    left to differences of its Jacobian)."""
    ang = np.deg2rad(np.asarray(angles_deg))
    b = np.column_stack([np.cos(ang), np.sin(ang)])

    def r(X):
        return X - np.linalg.norm(X, axis=2, keepdims=True) * b[None]

    def J(X):
        u = X / np.linalg.norm(X, axis=2, keepdims=True)
        return np.eye(2)[None, None] - b[None, :, :, None] * u[:, :, None, :]

    def Hr(X):  # ∂²r_q/∂x² = -b_q (I - u uᵀ) / |x|
        n = np.linalg.norm(X, axis=2)
        u = X / n[..., None]
        P = (np.eye(2)[None, None] - u[..., :, None] * u[..., None, :]) / n[..., None, None]
        return -b[None, :, :, None, None] * P[:, :, None, :, :]

    return rm.PairTerm(edges, r, J, weight=weight, name="user-bearing", hessian_function=Hr if exact_hessian else None)


def _share(problem, base, z, curvature):
    """``(g, H)`` of the model of ``problem`` less that of ``base`` (its terms' share), dense."""
    g, H = program_of(problem).model_at(z, curvature)
    g0, H0 = program_of(base).model_at(z, curvature)
    return g - g0, H.dense() - H0.dense()


@pytest.mark.parametrize("exact_hessian", [True, False])
@pytest.mark.parametrize("curvature", ["convexified", "newton"])
def test_a_user_pair_term_gets_the_curvature_of_the_same_built_in_term(exact_hessian, curvature):
    """A bearing term and a distance term written as user PairTerms against the compiled
    built-in terms (whose NumPy-free kernel shares no code with them): the same model, with the
    residual curvature's positive semidefinite part (all of it for bearings) by the user's
    Hessian or by differences of the user's Jacobian."""
    edges, angles, targets = ((0, 1), (1, 2)), (30.0, -80.0), (2.0, 1.5)
    base = random_problem("distance", 6)
    user = base.with_costs(_bearing_pair_term(edges, angles, 0.7, exact_hessian),
                           rm.PairTerm(edges, lambda X: np.array(targets) ** 2 - np.sum(X * X, axis=2),
                                       lambda X: -2.0 * X, weight=0.4, name="user-distance"))
    builtin = base.with_costs(rm.BearingTracking(edges=edges, angles_deg=angles, weight=0.7),
                              rm.DistanceTracking(edges=edges, distances=targets, weight=0.4))
    tol = 1e-10 if exact_hessian else 1e-6
    for z in np.random.default_rng(7).uniform(-1.5, 1.5, (3, base.n_vars)):
        # the terms' share of the model (the paper's own terms take the model asked for); the
        # user's parts keep the PSD part of their curvature in the Newton model too
        g_user, H_user = _share(user, base, z, curvature)
        g_ref, H_ref = _share(builtin, base, z, "convexified")
        np.testing.assert_allclose(g_user, g_ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(H_user, H_ref, rtol=tol, atol=tol * abs(H_ref).max())
        _, H_gn = program_of(user).model_at(z, "gauss-newton")
        _, H_gn_ref = program_of(builtin).model_at(z, "gauss-newton")
        np.testing.assert_allclose(H_gn.dense(), H_gn_ref.dense(), rtol=1e-12, atol=1e-12)


def test_a_user_least_squares_term_is_evaluated_once_per_point():
    """J and the model at one point share one call of the residuals; the value is weight * |r|^2
    worked by hand from the positions, and a term that overrides ``value`` is asked for its own."""
    base = random_problem("distance", 3)
    calls, user = [], _ls_term()

    def counted(t):
        calls.append(1)
        return user.residual_function(t)

    problem = base.with_costs(rm.LeastSquaresTerm(counted, user.jacobian_function, weight=0.2))
    prog, z = program_of(problem), np.random.default_rng(3).uniform(-1, 1, base.n_vars)
    calls.clear()  # building the program probed the term's pattern
    point = prog.point(z)
    H = rm.qp.BlockMatrix.zeros(prog.layout)
    point.user_model(H, np.zeros(prog.n), 0)
    assert len(calls) == 1
    P = base.predict(z).positions
    assert point.J == pytest.approx(program_of(base).objective(z) + 0.2 * np.sum((P[:, 1:] - 1.0) ** 2), rel=1e-12)

    class Halved(rm.LeastSquaresCost):  # a value that is not weight * |r|^2
        kind, needs, weight = "halved", frozenset({"positions"}), 1.0

        def residuals(self, t):
            return t.positions[:, 1:, 0].reshape(-1)

        def jacobian(self, t):
            Np, N = t.positions.shape[:2]
            cols = [(k * N + i) * 2 for k in range(Np) for i in range(1, N)]
            return rm.TermJacobian(positions=sp.csr_matrix((np.ones(len(cols)), (range(len(cols)), cols)),
                                                           shape=(len(cols), Np * N * 2)))

        def value(self, t):
            return 0.5 * float(np.sum(self.residuals(t) ** 2))

    assert program_of(base.with_costs(Halved())).objective(z) == pytest.approx(
        program_of(base).objective(z) + 0.5 * np.sum(P[:, 1:, 0] ** 2), rel=1e-12)


def _without_position_blocks(monkeypatch, dense_limit):
    import relaxmpc.evaluation.program as program

    monkeypatch.setattr(program.LeastSquaresPart, "_position_model", lambda self, *args: False)
    monkeypatch.setattr(program, "DENSE_USER_MODEL", dense_limit)


def test_a_user_least_squares_model_is_the_same_on_every_path(monkeypatch):
    """The per-step position blocks (compiled scatter), the dense chain (small problems, BLAS on
    one thread) and the sparse chain give the same gradient and Hessian, all equal to
    2w J_zᵀ(r, J_z) from finite differences of the residuals; the BLAS thread limit is restored
    after the model."""
    from threadpoolctl import threadpool_info

    base = transient_problem(grid_formation(9), 2, prediction_horizon=12)
    term = _ls_term()
    problem = base.with_costs(term)
    z = np.random.default_rng(5).uniform(-1, 1, base.n_vars)
    threads = [lib["num_threads"] for lib in threadpool_info()]
    models = {}
    for name, limit in (("position", None), ("dense", 10 ** 6), ("sparse", 0)):
        with monkeypatch.context() as m:
            if limit is not None:
                _without_position_blocks(m, limit)
            g, H = program_of(problem).model_at(z, "gauss-newton")
            g0, H0 = program_of(base).model_at(z, "gauss-newton")
        models[name] = (g - g0, H.dense() - H0.dense())
        problem.__dict__.pop("_programs", None)  # a fresh program for the next setting
    assert [lib["num_threads"] for lib in threadpool_info()] == threads

    def r(w):
        return np.sqrt(0.2) * term.residuals(problem.predict(w))

    Jr = np.column_stack([(r(z + h) - r(z - h)) / 2e-6 for h in 1e-6 * np.eye(problem.n_vars)])
    for g, H in models.values():
        np.testing.assert_allclose(g, 2 * Jr.T @ r(z), rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(H, 2 * Jr.T @ Jr, rtol=1e-6, atol=1e-7)
    for name in ("dense", "sparse"):
        for a, b in zip(models[name], models["position"]):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * abs(b).max())


@pytest.mark.parametrize("model", ["single-integrator", "unicycle"])
def test_the_position_blocks_give_the_chained_model_with_curvature(monkeypatch, model):
    """A user bearing term on a follower-follower edge and on edges from the leader, its curvature
    by differences: the compiled per-step position blocks against the SciPy chain through the
    prediction's sensitivities, on the single integrator and on unicycles (whose positions are
    nonlinear in the inputs)."""
    from relaxmpc.studies import extended

    N = 5
    base = random_problem("distance", 12, n_robots=N)
    if model == "unicycle":
        base = extended.extend(base, "unicycle")
    problem = base.with_costs(_ls_bearing(((0, 1), (1, 2), (0, 3), (2, 4)), (20.0, -70.0, 135.0, 60.0), 0.8, N))
    for z in np.random.default_rng(13).uniform(-1.0, 1.0, (2, base.n_vars)):
        g, H = _share(problem, base, z, "newton")
        problem.__dict__.pop("_programs", None)
        with monkeypatch.context() as m:
            _without_position_blocks(m, 0)
            g_ref, H_ref = _share(problem, base, z, "newton")
        problem.__dict__.pop("_programs", None)
        np.testing.assert_allclose(g, g_ref, rtol=1e-11, atol=1e-11 * abs(g_ref).max())
        np.testing.assert_allclose(H, H_ref, rtol=1e-11, atol=1e-11 * abs(H_ref).max())


def test_a_user_least_squares_term_with_its_curvature_gets_the_built_in_model():
    """A LeastSquaresTerm given the distance term's residuals, Jacobian and curvature (the NumPy
    methods) against the compiled distance kernel: the same convexified model; without
    ``curvature_function`` the same again by differences of its Jacobian (one edge per block
    here, so the block's projection is the edge's), and with ``model="gauss-newton"`` the
    Gauss-Newton one."""
    base = random_problem("distance", 9)
    ref_term = rm.DistanceTracking(edges=((0, 1), (0, 2)), distances=(0.3, 0.4), weight=0.6)
    user = base.with_costs(rm.LeastSquaresTerm(ref_term.residuals, ref_term.jacobian, weight=0.6,
                                               curvature_function=ref_term.curvature, name="user-distance"))
    plain = base.with_costs(rm.LeastSquaresTerm(ref_term.residuals, ref_term.jacobian, weight=0.6,
                                                name="user-distance"))
    builtin = base.with_costs(ref_term)
    for z in np.random.default_rng(8).uniform(-1.5, 1.5, (3, base.n_vars)):
        for curvature in ("convexified", "newton"):
            g, H = _share(user, base, z, curvature)
            g_ref, H_ref = _share(builtin, base, z, "convexified")
            np.testing.assert_allclose(g, g_ref, rtol=1e-11, atol=1e-11)
            np.testing.assert_allclose(H, H_ref, rtol=1e-11, atol=1e-11 * abs(H_ref).max())
        g_plain, H_plain = _share(plain, base, z, "newton")
        g_ref, H_ref = _share(builtin, base, z, "convexified")
        np.testing.assert_allclose(g_plain, g_ref, rtol=1e-11, atol=1e-11)
        np.testing.assert_allclose(H_plain, H_ref, rtol=1e-6, atol=1e-6 * abs(H_ref).max())
        _, H_plain_gn = _share(plain, base, z, "gauss-newton")
        _, H_gn = _share(builtin, base, z, "gauss-newton")
        np.testing.assert_allclose(H_plain_gn, H_gn, rtol=1e-11, atol=1e-11)
        assert abs(H_ref - H_gn).max() > 0.1 * abs(H_ref).max()  # the states give curvature


def _ls_bearing(edges, angles_deg, weight, n_robots):
    """A bearing term written by a user as a LeastSquaresTerm (NumPy, a dense position Jacobian,
    no curvature)."""
    ang = np.deg2rad(np.asarray(angles_deg))
    beta = np.column_stack([np.cos(ang), np.sin(ang)])
    a, b = np.array([e[0] for e in edges]), np.array([e[1] for e in edges])

    def r(t):
        X = t.positions[:, b] - t.positions[:, a]
        return (X - np.linalg.norm(X, axis=2, keepdims=True) * beta[None]).reshape(-1)

    def J(t):
        X = t.positions[:, b] - t.positions[:, a]
        Np = X.shape[0]
        M = np.zeros((Np, len(edges), 2, Np, n_robots, 2))
        for k in range(Np):
            for e in range(len(edges)):
                u = X[k, e] / np.linalg.norm(X[k, e])
                D = np.eye(2) - np.outer(beta[e], u)
                M[k, e, :, k, b[e]] += D
                M[k, e, :, k, a[e]] -= D
        return rm.TermJacobian(positions=M.reshape(Np * len(edges) * 2, Np * n_robots * 2))

    return rm.LeastSquaresTerm(r, J, weight=weight, name="ls-bearing")


def test_a_user_least_squares_term_coupling_followers_gets_each_blocks_curvature():
    """A user bearing term on a follower-follower edge, an edge from the leader and a lone
    follower's edge, without curvature: its model against one worked in plain NumPy, the
    curvature ``Σ r_i ∇²r_i`` by central differences of ``Jᵀr`` in every position coordinate,
    projected on the PSD cone per step on each group of coupled followers ({1, 2}, {3})."""
    edges, angles, w, N = ((0, 1), (1, 2), (0, 3)), (20.0, -70.0, 135.0), 0.8, 5
    base = random_problem("distance", 4, n_robots=N)
    term = _ls_bearing(edges, angles, w, N)
    user = base.with_costs(term)
    groups = ((1, 2), (3,))
    for z in np.random.default_rng(11).uniform(-1.5, 1.5, (3, base.n_vars)):
        t = base.predict(z)
        P = t.positions.reshape(-1)
        r0 = term.residuals(t)
        Jp = term.jacobian(t).positions
        C = np.zeros((P.size, P.size))
        for c in range(P.size):
            h = 1e-6 * max(1.0, abs(P[c]))
            moved = [P.copy(), P.copy()]
            moved[0][c] += h
            moved[1][c] -= h
            Jc = [term.jacobian(dataclasses.replace(t, positions=x.reshape(t.positions.shape))).positions
                  for x in moved]
            C[:, c] = (Jc[0] - Jc[1]).T @ r0 / (2 * h)
        C = 0.5 * (C + C.T)
        C_psd = np.zeros_like(C)
        for k in range(base.prediction_horizon):
            for group in groups:
                idx = [(k * N + i) * 2 + d for i in group for d in range(2)]
                lam, Q = np.linalg.eigh(C[np.ix_(idx, idx)])
                C_psd[np.ix_(idx, idx)] = (Q * np.maximum(lam, 0)) @ Q.T
        Pz = base.position_jacobian(t).toarray()
        Jz = Jp @ Pz
        H_ref = 2 * w * (Jz.T @ Jz + Pz.T @ C_psd @ Pz)
        g, H = _share(user, base, z, "newton")
        np.testing.assert_allclose(g, 2 * w * Jz.T @ r0, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(H, H_ref, rtol=1e-5, atol=1e-6 * abs(H_ref).max())
        _, H_gn = _share(user, base, z, "gauss-newton")
        np.testing.assert_allclose(H_gn, 2 * w * Jz.T @ Jz, rtol=1e-10, atol=1e-10)


def test_a_user_least_squares_term_beyond_the_differences_keeps_gauss_newton(monkeypatch):
    """Where the differences do not apply the model is Gauss-Newton in the term: a residual that
    couples every follower (one block of 16 coordinates, over differences.MAX_BLOCK) and one
    whose Jacobian has an inputs part; with the limit raised the first gets its curvature."""
    from relaxmpc.evaluation import differences

    base = random_problem("distance", 2, n_robots=9)
    assert 2 * (base.n_robots - 1) > differences.MAX_BLOCK

    def spread(t):
        return np.sum(t.positions[:, 1:] ** 2, axis=(1, 2)) - 4.0

    def spread_jacobian(t):
        Np, N = t.positions.shape[:2]
        M = np.zeros((Np, Np, N, 2))
        for k in range(Np):
            M[k, k, 1:] = 2 * t.positions[k, 1:]
        return rm.TermJacobian(positions=M.reshape(Np, Np * N * 2))

    def with_inputs(t):
        return np.concatenate([spread(t), np.sin(t.inputs.reshape(-1))])

    def with_inputs_jacobian(t):
        Jp = spread_jacobian(t).positions
        n = t.inputs.size
        Jp = np.vstack([Jp, np.zeros((n, Jp.shape[1]))])
        Ju = np.vstack([np.zeros((spread(t).size, n)), np.diag(np.cos(t.inputs.reshape(-1)))])
        return rm.TermJacobian(positions=Jp, inputs=Ju)

    for term in (rm.LeastSquaresTerm(spread, spread_jacobian, weight=0.3, name="spread"),
                 rm.LeastSquaresTerm(with_inputs, with_inputs_jacobian, weight=0.3, name="spread-inputs")):
        problem = base.with_costs(term)
        z = np.random.default_rng(3).uniform(-1, 1, base.n_vars)
        _, H = _share(problem, base, z, "newton")
        _, H_gn = _share(problem, base, z, "gauss-newton")
        np.testing.assert_allclose(H, H_gn, rtol=1e-12, atol=1e-13 * abs(H_gn).max())
    monkeypatch.setattr(differences, "MAX_BLOCK", 16)
    problem = base.with_costs(rm.LeastSquaresTerm(spread, spread_jacobian, weight=0.3, name="spread"))
    _, H = _share(problem, base, z, "newton")
    _, H_gn = _share(problem, base, z, "gauss-newton")
    assert abs(H - H_gn).max() > 1e-3 * abs(H_gn).max()


@pytest.mark.parametrize("reference, user", [("orientation", "user-pair-term"),
                                             ("user-pair-term", "user-least-squares")])
def test_a_user_bearing_term_converges_as_the_reference_term_does(reference, user):
    """With its curvature by differences a user bearing term's SCP takes the reference term's
    path (not the slower Gauss-Newton one): a PairTerm the built-in term's, a LeastSquaresTerm
    with the same residuals the PairTerm's; the same J and about the same number of iterations."""
    from relaxmpc.studies import extended

    for family in ("steady", "transient"):
        for problem in extended.family_instances(family, 3, 3):
            z0 = problem.default_guess()
            a = rm.solve(extended.extend(problem, reference), method="scp-local", initial_guess=z0)
            b = rm.solve(extended.extend(problem, user), method="scp-local", initial_guess=z0)
            c = rm.solve(extended.extend(problem, user), method="scp-local", initial_guess=z0, model="gauss-newton")
            assert b.objective == pytest.approx(a.objective, rel=1e-7)
            assert b.iterations <= a.iterations + 1
            assert c.iterations >= b.iterations


def _within_reach(t):
    rel = t.positions[:, 1:, :] - t.positions[:, :1, :]
    return (np.sum(rel ** 2, axis=2) - 4.0).reshape(-1)


def _within_reach_jacobian(t):
    Np, N = t.positions.shape[:2]
    J = np.zeros((Np * (N - 1), Np * N * 2))
    for k in range(Np):
        for f in range(1, N):
            rel = t.positions[k, f] - t.positions[k, 0]
            row = k * (N - 1) + f - 1
            J[row, (k * N + f) * 2:(k * N + f) * 2 + 2] = 2 * rel
            J[row, (k * N) * 2:(k * N) * 2 + 2] = -2 * rel
    return rm.TermJacobian(positions=J)


CONSTRAINED = {
    "minimum-distance": lambda: random_problem("distance", 12, n_robots=4).with_constraints(
        rm.MinimumDistance(distance=1.0)),
    "bearing-cone": lambda: random_problem("distance", 13).with_constraints(
        rm.BearingCone(edges=((0, 1),), angles_deg=(40.0,), half_angle_deg=25.0, steps=(3, 8))),
    "linear-input": lambda: random_problem("distance", 14).with_constraints(rm.LinearInputConstraint(
        np.random.default_rng(0).normal(size=(4, 12)), upper=np.full(4, 0.5), lower=np.full(4, -0.7))),
    "nonlinear": lambda: random_problem("distance", 15).with_constraints(
        rm.NonlinearConstraint(_within_reach, _within_reach_jacobian, name="reach")),
    "unicycle-minimum-distance": lambda: _unicycle_problem().with_constraints(rm.MinimumDistance(distance=1.0)),
}


@pytest.mark.parametrize("kind", sorted(CONSTRAINED))
def test_linearized_rows_are_the_constraint_values_and_their_derivatives(kind):
    problem = CONSTRAINED[kind]()
    prog = program_of(problem)
    z = np.random.default_rng(7).uniform(-0.8, 0.8, problem.n_vars)
    point = prog.point(z)
    inf = np.full(problem.n_vars, np.inf)
    C, values, origin = point.rows(-inf, inf, -1.0)  # nothing screened
    assert np.array_equal(origin, np.arange(len(values)))

    def all_values(w):
        t = problem.predict(w)
        parts = [c for c in problem.constraints if not isinstance(c, rm.InputLimits)]
        out = []
        for c in parts:
            if isinstance(c, rm.LinearPositionConstraint) or isinstance(c, rm.LinearInputConstraint):
                A, lo, up = c.rows(problem)
                A = sp.csr_matrix(A)
                x = t.positions.reshape(-1) if isinstance(c, rm.LinearPositionConstraint) else w
                v = A @ x
                out += [(v - up)[np.isfinite(up)], (lo - v)[np.isfinite(lo)]]
            else:
                out.append(c.values(t))
        return np.concatenate(out)

    np.testing.assert_allclose(values, all_values(z), rtol=1e-12, atol=1e-12)
    fd = np.column_stack([(all_values(z + h) - all_values(z - h)) / 2e-6 for h in 1e-6 * np.eye(problem.n_vars)])
    np.testing.assert_allclose(C.toarray(), fd, rtol=1e-6, atol=1e-6)
    assert point.violation_sum == pytest.approx(float(np.sum(np.maximum(values, 0))), rel=1e-12, abs=1e-14)


def test_screened_rows_cannot_become_active_within_the_step_box():
    problem = CONSTRAINED["minimum-distance"]()
    point = program_of(problem).point(np.zeros(problem.n_vars))
    lo, hi = np.full(problem.n_vars, -0.05), np.full(problem.n_vars, 0.05)
    C_all, v_all, _ = point.rows(np.full(problem.n_vars, -np.inf), np.full(problem.n_vars, np.inf), -1.0)
    C, v, origin = point.rows(lo, hi, 1e-9)
    assert 0 < len(v) < len(v_all)
    dropped = np.setdiff1d(np.arange(len(v_all)), origin)
    top = v_all + np.maximum(C_all.toarray() * hi, C_all.toarray() * lo).sum(axis=1)
    assert np.all(top[dropped] < -1e-9)  # each dropped row stays inactive over the whole box


def test_block_layout_holds_the_models_coupling_and_its_factor_is_exact():
    problem = _rigid(3, n_robots=8)
    prog = program_of(problem)
    z = np.random.default_rng(4).uniform(-1, 1, problem.n_vars)
    _, H = prog.model_at(z, "gauss-newton")
    dense = H.dense()
    lay = prog.layout
    # entries only between coupled followers (an edge) or within one follower
    follower = (np.arange(problem.n_vars) % lay.width) // lay.nu
    coupled = {(a - 1, b - 1) for a, b in problem.edges if a > 0} | {(b - 1, a - 1) for a, b in problem.edges if a > 0}
    for i, j in zip(*np.nonzero(dense)):
        assert follower[i] == follower[j] or (follower[i], follower[j]) in coupled
    from relaxmpc.kernels import blocks

    A = dense + 1e-3 * np.eye(problem.n_vars)
    fd, fo = H.diag.copy() + 1e-3 * np.eye(lay.block), H.off.copy()
    assert blocks.cholesky(fd, fo, lay.colptr, lay.rows, lay.slot, lay.full, False)
    x = np.random.default_rng(0).normal(size=problem.n_vars)
    xb = lay.to_blocks(x)
    blocks.solve(fd, fo, lay.colptr, lay.rows, lay.full, xb)
    np.testing.assert_allclose(lay.to_z(xb), np.linalg.solve(A, x), rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(H.product(x), dense @ x, rtol=1e-12, atol=1e-12)
    indefinite = H.diag.copy() - 1e3 * np.eye(lay.block)
    assert not blocks.cholesky(indefinite, H.off.copy(), lay.colptr, lay.rows, lay.slot, lay.full, False)


def test_layout_grows_when_a_user_term_couples_new_followers():
    lay = block_layout(5, 2, 3, ((0, 1),))
    assert lay.pair_slot(0, 1) >= 0 and lay.pair_slot(2, 4) < 0
    grown = block_layout(5, 2, 3, ((0, 1), (2, 4)))
    assert grown.pair_slot(2, 4) >= 0


def _kernel_signatures() -> dict:
    import importlib
    import pkgutil

    from relaxmpc import kernels

    out = {}
    for info in pkgutil.iter_modules(kernels.__path__):
        module = importlib.import_module(f"relaxmpc.kernels.{info.name}")
        for name, obj in vars(module).items():
            if hasattr(obj, "signatures") and hasattr(obj, "py_func"):
                out[(info.name, name)] = list(obj.signatures)
    return out


def test_a_pickled_problem_runs_the_kernels_compiled_for_the_original():
    """A pool or Dask worker receives its problem through pickle, which gives back every array
    writable: the problem's own read-only arrays, and those of the compiled program it caches.
    The kernels must see the same types as for the original, or each one compiles again (a new
    signature, about a minute on this machine's whole chain); the answer is the same bit for bit."""
    import pickle

    problem = transient_problem(grid_formation(6), 3, prediction_horizon=10)
    before_solve = pickle.loads(pickle.dumps(problem))  # a fresh program built from writable arrays
    first = rm.solve(problem, method="scp-local")
    signatures = _kernel_signatures()
    if not any(signatures.values()):
        pytest.skip("the kernels run interpreted (RELAXMPC_JIT=off)")
    after_solve = pickle.loads(pickle.dumps(problem))  # with its cached program
    for copy in (before_solve, after_solve):
        again = rm.solve(copy, method="scp-local")
        assert again.objective == first.objective and np.array_equal(again.inputs, first.inputs)
        assert _kernel_signatures() == signatures
