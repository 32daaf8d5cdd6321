"""The compiled model evaluation against the NumPy problem code and finite differences."""

import numpy as np
import pytest
from conftest import random_problem

from relaxmpc.formation import Formation, Graph
from relaxmpc.kernels import distance as kernels
from relaxmpc.problems import DistanceMPC, distance_parts
from relaxmpc.solvers import step_native


def curvature_rows(problem, residuals):
    """Rows B with ``q ||B δ||²`` = the convex part of the second-order term of J, computed
    from the edge-vector prediction G: ``B = sqrt(2 max(-r, 0)) G`` row-wise."""
    G = problem.prediction_matrix.toarray()
    scale = np.repeat(np.sqrt(2.0 * np.maximum(-residuals, 0.0)), 2)
    return scale[:, None] * G


def workspace(problem, dense=True):
    return step_native.NativeWorkspace(problem, distance_parts(problem), "model-only", dense=dense)


def _minimally_rigid_problem(seed: int, n_robots: int = 6) -> DistanceMPC:
    """A distance problem whose graph has edges between followers and edges to the leader."""
    rng = np.random.default_rng(seed)
    formation = Formation.regular_polygon(n_robots, side=1.5, edges=Graph.minimally_rigid(n_robots).edges)
    positions = formation.positions + rng.normal(scale=0.5, size=(n_robots, 2))
    return DistanceMPC.from_formation(formation, positions=positions,
                                      previous_inputs=rng.uniform(-1, 1, (n_robots, 2)),
                                      leader_inputs=np.tile([2.0, 0.3], (10, 1)), prediction_horizon=10,
                                      control_horizon=3)


PROBLEMS = [lambda: random_problem("distance", 3), lambda: random_problem("distance", 4, n_robots=5),
            lambda: _minimally_rigid_problem(5)]


def _model(problem, z, curvature, dense=True):
    ws = workspace(problem, dense)
    lay = ws.layout
    free = problem.free_features
    X, res, inc = np.empty_like(free), np.empty(free.shape[:2]), np.empty(problem.n_vars)
    J = kernels.objective(z, free, lay.hold, lay.tail, lay.head, problem.squared_targets,
                          problem.previous_inputs[1:].reshape(-1), problem.q, problem.r, problem.sample_time,
                          X, res, inc)
    kernels.model(X, res, inc, lay.hold, lay.tail, lay.head, problem.q, problem.r, problem.sample_time,
                  curvature, lay.lookup, ws.H, ws.g)
    return J, ws.g.copy(), ws.matrix().copy(), res


@pytest.mark.parametrize("make", PROBLEMS)
def test_kernel_objective_and_gradient_match_the_problem(make):
    problem = make()
    z = np.random.default_rng(0).uniform(-2, 2, problem.n_vars)
    J, g, _, res = _model(problem, z, kernels.GAUSS_NEWTON)
    assert J == pytest.approx(problem.objective(z), rel=1e-12)
    np.testing.assert_allclose(res.reshape(-1), problem.tracking.residuals(problem.predict(z)), rtol=1e-12,
                               atol=1e-12)
    np.testing.assert_allclose(g, problem.gradient(z), rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("make", PROBLEMS)
def test_kernel_hessians_match_jacobian_products_and_finite_differences(make):
    problem = make()
    z = np.random.default_rng(1).uniform(-2, 2, problem.n_vars)
    q, r = problem.q, problem.r
    t = problem.predict(z)
    A = problem.chain(t, problem.tracking.jacobian(t)).toarray()
    D = problem.increment_matrix.toarray()
    gauss_newton = 2 * q * A.T @ A + 2 * r * D.T @ D
    _, _, H, _ = _model(problem, z, kernels.GAUSS_NEWTON)
    np.testing.assert_allclose(H, gauss_newton, rtol=1e-10, atol=1e-10)
    B = curvature_rows(problem, problem.tracking.residuals(t))  # q ||B δ||²: the PSD curvature
    _, _, H, _ = _model(problem, z, kernels.CONVEXIFIED)
    np.testing.assert_allclose(H, gauss_newton + 2 * q * B.T @ B, rtol=1e-10, atol=1e-10)
    h = 1e-5
    fd = np.column_stack([(problem.gradient(z + h * e) - problem.gradient(z - h * e)) / (2 * h)
                          for e in np.eye(problem.n_vars)])
    _, _, H, _ = _model(problem, z, kernels.NEWTON)
    np.testing.assert_allclose(H, fd, rtol=1e-6, atol=1e-5 * np.abs(fd).max())


def test_sparse_layout_holds_the_dense_hessian():
    problem = _minimally_rigid_problem(7, n_robots=8)
    z = np.random.default_rng(2).uniform(-2, 2, problem.n_vars)
    _, _, dense, _ = _model(problem, z, kernels.NEWTON, dense=True)
    _, _, sparse, _ = _model(problem, z, kernels.NEWTON, dense=False)
    np.testing.assert_allclose(sparse, dense, rtol=1e-13, atol=1e-13)
    # the pattern is structural: followers not joined by an edge are not coupled
    assert np.count_nonzero(dense) < dense.size


def test_least_distance_form_is_the_same_qp():
    problem = random_problem("distance", 9)
    z = problem.default_guess().reshape(-1)
    _, g, H, _ = _model(problem, z, kernels.GAUSS_NEWTON)
    n, width = problem.n_vars, 2 * problem.n_followers
    L = np.linalg.cholesky(H)
    A, f = np.zeros((2 * n, n)), np.zeros(n)
    kernels.least_distance(L, g, width, A, f)
    w = np.random.default_rng(3).normal(size=n)
    step = A[:n] @ w  # δ = L⁻ᵀ w
    D = problem.increment_matrix.toarray()
    np.testing.assert_allclose(A[n:] @ w, D @ step, atol=1e-12)
    assert 0.5 * w @ w + f @ w == pytest.approx(0.5 * step @ H @ step + g @ step, rel=1e-10)


def test_stiffening_adds_curvature_only_along_tight_constraints():
    problem = random_problem("distance", 11, v_lim=2.0)
    n, width = problem.n_vars, 2 * problem.n_followers
    z = np.clip(np.random.default_rng(4).uniform(-3, 3, n), -2.0, 2.0)  # some inputs at the box
    inc = problem.increment_matrix @ z - problem.increment_offset
    lookup = np.arange(n * n).reshape(n, n)
    H = np.zeros(n * n)
    count = kernels.stiffen_active(z, inc, problem.v_lim, problem.rate_limit, width, 1e-9, 3.0, lookup, H)
    H = H.reshape(n, n)
    D = problem.increment_matrix.toarray()
    tight_u = np.abs(z) >= problem.v_lim - 1e-9
    tight_du = np.abs(inc) >= problem.rate_limit - 1e-9
    expected = 3.0 * (np.diag(tight_u.astype(float)) + D[tight_du].T @ D[tight_du])
    assert count == tight_u.sum() + tight_du.sum() > 0
    np.testing.assert_allclose(H, expected, atol=1e-15)


def test_band_layout_holds_the_dense_hessian_in_a_narrow_band():
    problem = _minimally_rigid_problem(11, n_robots=14)
    ws = workspace(problem, dense=False)
    assert ws.band is not None
    band = ws.layout.band
    assert band.kd == 2 * problem.control_horizon * 3 - 1  # a triangle strip: 3 followers wide, any N
    z = np.random.default_rng(4).uniform(-2, 2, problem.n_vars)
    _, g_dense, dense, _ = _model(problem, z, kernels.NEWTON, dense=True)
    _, g_band, banded, _ = _model(problem, z, kernels.NEWTON, dense=False)
    np.testing.assert_allclose(banded, dense, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(g_band, g_dense, rtol=1e-13, atol=1e-13)
    rows, cols = np.nonzero(band.lookup >= 0)
    ws.H[band.lookup[rows, cols]] = dense[rows, cols]
    x = np.random.default_rng(5).normal(size=problem.n_vars)
    np.testing.assert_allclose(ws.band.product(ws.H, x), dense @ x, rtol=1e-12, atol=1e-12)


def test_predicted_active_set_step_is_the_qp_solution():
    """The band step on the active set of an independent solve (CVXPY + Clarabel) reproduces
    that solution; a wrong active set is refused."""
    import cvxpy as cp

    problem = _minimally_rigid_problem(12, n_robots=14)
    n, width = problem.n_vars, 2 * problem.n_followers
    rng = np.random.default_rng(6)
    z = rng.uniform(-0.5, 0.5, n)
    ws_h = workspace(problem, dense=False)
    _, g, H, _ = _model(problem, z, kernels.CONVEXIFIED, dense=False)
    H = H + np.eye(n)  # strictly convex
    ws_h.H[:] = 0.0
    rows, cols = np.nonzero(ws_h.layout.lookup >= 0)
    ws_h.H[ws_h.layout.lookup[rows, cols]] = H[rows, cols]
    g = g + rng.normal(scale=20.0, size=n)  # push the step onto the bounds
    lo, hi = -np.full(n, 0.3), np.full(n, 0.3)
    dlo, dhi = -np.full(n, 0.2), np.full(n, 0.2)
    D = problem.increment_matrix.toarray()
    d = cp.Variable(n)
    cp.Problem(cp.Minimize(g @ d + 0.5 * cp.quad_form(d, cp.psd_wrap(H))),
               [d >= lo, d <= hi, D @ d >= dlo, D @ d <= dhi]).solve(solver="CLARABEL", tol_gap_abs=1e-12,
                                                                    tol_gap_rel=1e-12, tol_feas=1e-12)
    reference = d.value
    solver = ws_h.band
    solver.remember(reference, lo, hi, dlo, dhi)
    n_active = int(np.count_nonzero(solver.active))
    assert np.count_nonzero(solver.active[:n]) > 5 and np.count_nonzero(solver.active[n + width:]) > 5
    assert n_active < n  # a real test: bounds, first-step and later rate rows active, not all
    step = solver.predicted_step(ws_h.H, g, lo, hi, dlo, dhi)
    assert step is not None
    np.testing.assert_allclose(step, reference, atol=1e-7)
    right = solver.active.copy()
    # one active bound left out of the prediction: a primal-dual correction puts it back
    dropped = int(np.flatnonzero(solver.active)[0])
    solver.active[dropped] = 0
    corrected = solver.predicted_step(ws_h.H, g, lo, hi, dlo, dhi)
    assert corrected is not None
    np.testing.assert_allclose(corrected, reference, atol=1e-7)
    assert solver.active[dropped] == right[dropped]
    # badly wrong predictions: refused (the caller then solves the QP) or still the optimum
    for seed in range(5):
        wrong_set = right.copy()
        pick = np.random.default_rng(seed).choice(2 * n, 12, replace=False)
        wrong_set[pick] = np.where(wrong_set[pick] == 0, 1, 0)
        solver.active = wrong_set
        answer = solver.predicted_step(ws_h.H, g, lo, hi, dlo, dhi)
        assert answer is None or np.allclose(answer, reference, atol=1e-7)


def test_band_route_matches_the_dense_route():
    import relaxmpc as rm

    problem = _minimally_rigid_problem(13, n_robots=14)
    band = rm.solve(problem, backend="native-piqp", starts=1)
    dense = rm.solve(problem, backend="native-daqp", starts=1)
    assert band.status == dense.status == "optimal"
    assert band.objective == pytest.approx(dense.objective, rel=1e-8)
    k = min(5, len(band.history), len(dense.history))
    np.testing.assert_allclose([h["objective"] for h in band.history[:k]],
                               [h["objective"] for h in dense.history[:k]], rtol=1e-8)


def test_band_cholesky_and_solve_match_lapack():
    from scipy.linalg import cho_solve_banded, cholesky_banded

    from relaxmpc.kernels import banded

    rng = np.random.default_rng(8)
    n, kd = 40, 7
    dense = np.zeros((n, n))
    for d in range(kd + 1):
        v = rng.normal(size=n - d)
        dense += np.diag(v, d) + (np.diag(v, -d) if d else 0)
    dense += (np.abs(dense).sum(axis=1).max() + 1.0) * np.eye(n)  # diagonally dominant: PD
    ab = np.zeros((kd + 1, n))
    for d in range(kd + 1):
        ab[kd - d, d:] = np.diag(dense, d)
    flat = ab.reshape(-1).copy()
    assert banded.band_cholesky(flat, kd, n)
    np.testing.assert_allclose(flat.reshape(kd + 1, n), cholesky_banded(ab), rtol=1e-12, atol=1e-12)
    b = rng.normal(size=n)
    x = b.copy()
    banded.band_solve(flat, kd, n, x)
    np.testing.assert_allclose(x, cho_solve_banded((cholesky_banded(ab), False), b), rtol=1e-12)
    out = np.empty(n)
    banded.band_product(ab.reshape(-1), kd, n, b, out)
    np.testing.assert_allclose(out, dense @ b, rtol=1e-12)
    indefinite = ab.copy()
    indefinite[kd, 5] = -1.0
    assert not banded.band_cholesky(indefinite.reshape(-1).copy(), kd, n)
