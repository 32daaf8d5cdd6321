"""The compiled model evaluation against the NumPy problem code and finite differences."""

import numpy as np
import pytest
from conftest import random_problem

from relaxmpc.kernels import distance as kernels
from relaxmpc.modelling.formation import Formation, Graph
from relaxmpc.modelling.problems import DistanceMPC, distance_parts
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


def _model(problem, z, curvature):
    ws = workspace(problem)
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


def _block_model(problem, z, curvature, alpha=1.0):
    """The block workspace filled by the block kernel at z (its dense H, g and the workspace)."""
    ws = workspace(problem, dense=False)
    lay = ws.layout
    free = problem.free_features
    X, res, inc = np.empty_like(free), np.empty(free.shape[:2]), np.empty(problem.n_vars)
    kernels.objective(z, free, lay.hold, lay.tail, lay.head, problem.squared_targets,
                      problem.previous_inputs[1:].reshape(-1), problem.q, problem.r, problem.sample_time, X, res, inc)
    kernels.model_blocks(X, res, inc, lay.hold, lay.tail, lay.head, problem.q, problem.r, problem.sample_time,
                         curvature, alpha, lay.blocks.position, lay.blocks.edge_slot, ws.diag, ws.off, ws.g)
    return ws, ws.matrix(), ws.g.copy(), inc


def test_block_layout_holds_the_dense_hessian():
    problem = _minimally_rigid_problem(11, n_robots=14)
    z = np.random.default_rng(4).uniform(-2, 2, problem.n_vars)
    for curvature, alpha in ((kernels.NEWTON, 1.0), (kernels.NEWTON, 0.5), (kernels.GAUSS_NEWTON, 1.0)):
        _, g_dense, dense, _ = _model(problem, z, curvature) if alpha == 1.0 else (None, None, None, None)
        if alpha != 1.0:  # the dense kernel with the same damping
            ws_d = workspace(problem)
            lay = ws_d.layout
            free = problem.free_features
            X, res, inc = np.empty_like(free), np.empty(free.shape[:2]), np.empty(problem.n_vars)
            kernels.objective(z, free, lay.hold, lay.tail, lay.head, problem.squared_targets,
                              problem.previous_inputs[1:].reshape(-1), problem.q, problem.r, problem.sample_time,
                              X, res, inc)
            kernels.model(X, res, inc, lay.hold, lay.tail, lay.head, problem.q, problem.r, problem.sample_time,
                          curvature, lay.lookup, ws_d.H, ws_d.g, alpha)
            dense, g_dense = ws_d.matrix().copy(), ws_d.g.copy()
        ws, blocked, g_block, _ = _block_model(problem, z, curvature, alpha)
        np.testing.assert_allclose(blocked, dense, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(g_block, g_dense, rtol=1e-13, atol=1e-13)
        x = np.random.default_rng(5).normal(size=problem.n_vars)
        np.testing.assert_allclose(ws.product(x), dense @ x, rtol=1e-12, atol=1e-12)
    # the stored blocks are the graph's: a block per follower-follower edge (plus zero fill)
    lay = ws.layout.blocks
    follower_edges = {(a, b) for a, b in problem.edges if a > 0}
    assert int(lay.structural.sum()) == len(follower_edges)
    assert np.all(ws.off[~lay.structural] == 0.0)


def test_block_stiffening_matches_the_dense_kernel():
    problem = random_problem("distance", 11, v_lim=2.0, n_robots=6)
    n, width = problem.n_vars, 2 * problem.n_followers
    z = np.clip(np.random.default_rng(4).uniform(-3, 3, n), -2.0, 2.0)
    inc = problem.increment_matrix @ z - problem.increment_offset
    H = np.zeros(n * n)
    kernels.stiffen_active(z, inc, problem.v_lim, problem.rate_limit, width, 1e-9, 3.0,
                           np.arange(n * n).reshape(n, n), H)
    ws = workspace(problem, dense=False)
    ws.diag[:] = 0.0
    kernels.stiffen_blocks(z, inc, problem.v_lim, problem.rate_limit, width, 1e-9, 3.0,
                           ws.layout.blocks.position, ws.diag)
    np.testing.assert_allclose(ws.matrix(), H.reshape(n, n), atol=1e-15)


def test_block_cholesky_and_solve_match_numpy():
    from relaxmpc.kernels import blocks
    from relaxmpc.studies.transient import grid_formation, transient_problem

    problem = transient_problem(grid_formation(16), seed=3, prediction_horizon=8, control_horizon=3)
    z = np.random.default_rng(1).uniform(-1, 1, problem.n_vars)
    ws, H, _, _ = _block_model(problem, z, kernels.GAUSS_NEWTON)
    lay = ws.layout.blocks
    assert lay.n_off > lay.structural.sum()  # the elimination adds fill
    rng = np.random.default_rng(2)
    b = rng.normal(size=ws.n)
    assert ws.positive_definite()
    nb, F = lay.block, lay.n_followers
    L = np.zeros((ws.n, ws.n))  # the factor in elimination order
    for k in range(F):
        L[k * nb:(k + 1) * nb, k * nb:(k + 1) * nb] = np.tril(ws.factor_diag[k])
        for s in range(lay.colptr[k], lay.colptr[k + 1]):
            i = lay.rows[s]
            L[i * nb:(i + 1) * nb, k * nb:(k + 1) * nb] = ws.factor_off[s]
    order = lay.zindex.reshape(-1)
    np.testing.assert_allclose(L, np.linalg.cholesky(H[np.ix_(order, order)]), atol=1e-10)
    ws.g[:] = -b
    np.testing.assert_allclose(ws.free_step(), np.linalg.solve(H, b), rtol=1e-10, atol=1e-12)
    # reduced blocks: the leading variables of each block only
    size = rng.integers(0, lay.block + 1, lay.n_followers)
    keep = np.concatenate([lay.zindex[k, :size[k]] for k in range(lay.n_followers)])
    d, o = ws.diag.copy(), ws.off.copy()
    assert blocks.cholesky(d, o, lay.colptr, lay.rows, lay.slot, size)
    x = lay.to_blocks(b).copy()
    blocks.solve(d, o, lay.colptr, lay.rows, size, x)
    np.testing.assert_allclose(lay.to_z(x)[keep], np.linalg.solve(H[np.ix_(keep, keep)], b[keep]), rtol=1e-10,
                               atol=1e-12)
    # an indefinite matrix is reported
    ws.diag[3, 2, 2] = -abs(ws.diag[3, 2, 2]) - 1e3
    assert not ws.positive_definite()


def _step_qp(problem, seed):
    """A strictly convex step QP on the block layout whose solution has bounds, first-step rate
    rows and later rate rows active, with its independent solution (CVXPY + Clarabel)."""
    import cvxpy as cp

    n = problem.n_vars
    rng = np.random.default_rng(seed)
    z = rng.uniform(-0.5, 0.5, n)
    ws, H, g, _ = _block_model(problem, z, kernels.CONVEXIFIED)
    for k in range(ws.layout.blocks.n_followers):
        ws.diag[k] += np.eye(ws.layout.blocks.block)
    H = ws.matrix()
    g = g + rng.normal(scale=20.0, size=n)  # push the step onto the bounds
    ws.g[:] = g
    lo, hi = -np.full(n, 0.3), np.full(n, 0.3)
    dlo, dhi = -np.full(n, 0.2), np.full(n, 0.2)
    D = problem.increment_matrix.toarray()
    d = cp.Variable(n)
    cp.Problem(cp.Minimize(g @ d + 0.5 * cp.quad_form(d, cp.psd_wrap(H))),
               [d >= lo, d <= hi, D @ d >= dlo, D @ d <= dhi]).solve(solver="CLARABEL", tol_gap_abs=1e-12,
                                                                    tol_gap_rel=1e-12, tol_feas=1e-12)
    return ws, g, (lo, hi, dlo, dhi), d.value


def test_predicted_active_set_step_is_the_qp_solution():
    """The step on the active set of an independent solve (CVXPY + Clarabel) reproduces that
    solution; a dropped constraint is put back by a correction; wrong sets are refused."""
    problem = _minimally_rigid_problem(12, n_robots=14)
    n, width = problem.n_vars, 2 * problem.n_followers
    ws, g, (lo, hi, dlo, dhi), reference = _step_qp(problem, 6)
    solver = ws.active_set
    solver.remember(reference, lo, hi, dlo, dhi)
    n_active = int(np.count_nonzero(solver.active))
    assert np.count_nonzero(solver.active[:n]) > 5 and np.count_nonzero(solver.active[n + width:]) > 5
    assert n_active < n  # a real test: bounds, first-step and later rate rows active, not all
    step = solver.solve(ws.diag, ws.off, g, lo, hi, dlo, dhi)
    assert step is not None
    np.testing.assert_allclose(step, reference, atol=1e-7)
    right = solver.active.copy()
    dropped = int(np.flatnonzero(solver.active)[0])
    solver.active[dropped] = 0
    corrected = solver.solve(ws.diag, ws.off, g, lo, hi, dlo, dhi)
    assert corrected is not None
    np.testing.assert_allclose(corrected, reference, atol=1e-7)
    assert solver.active[dropped] == right[dropped]
    for seed in range(5):  # badly wrong predictions: refused or still the optimum
        wrong_set = right.copy()
        pick = np.random.default_rng(seed).choice(2 * n, 12, replace=False)
        wrong_set[pick] = np.where(wrong_set[pick] == 0, 1, 0)
        solver.active = wrong_set
        answer = solver.solve(ws.diag, ws.off, g, lo, hi, dlo, dhi)
        assert answer is None or np.allclose(answer, reference, atol=1e-7)


def test_interior_point_step_matches_clarabel_and_its_active_set_is_exact():
    problem = _minimally_rigid_problem(14, n_robots=14)
    from relaxmpc.kernels.interior import InteriorPointQP

    ws, g, (lo, hi, dlo, dhi), reference = _step_qp(problem, 9)
    x, active = InteriorPointQP(ws.layout.blocks, ws.width).solve(ws.diag, ws.off, g, lo, hi, dlo, dhi)
    assert x is not None
    np.testing.assert_allclose(x, reference, atol=1e-6)
    # the active set the iterate points to, solved on: the exact solution
    ws.active_set.active = active
    exact = ws.active_set.solve(ws.diag, ws.off, g, lo, hi, dlo, dhi, 0)
    assert exact is not None
    np.testing.assert_allclose(exact, reference, atol=1e-7)


def test_compiled_loop_gives_the_python_loops_iterates(monkeypatch):
    """The trust-region iteration compiled end to end against the Python loop over the same
    compiled step (from feasible and infeasible starts)."""
    import relaxmpc as rm
    from relaxmpc.studies.transient import grid_formation, transient_problem

    problems = [transient_problem(grid_formation(12), seed=s) for s in range(3)] + [random_problem("distance", 41)]
    for problem in problems:
        for start in (problem.default_guess(), np.zeros(problem.input_shape)):
            compiled = rm.solve(problem, method="scp-local", initial_guess=start)
            with monkeypatch.context() as m:
                m.setattr(step_native.NativeDistanceStep, "run_compiled", lambda self, *a, **k: None)
                python = rm.solve(problem, method="scp-local", initial_guess=start)
            assert compiled.stats["compiled_iterations"] == compiled.iterations > 0
            assert compiled.status == python.status and compiled.iterations == python.iterations
            for a, b in zip(compiled.history, python.history):
                for key in ("objective", "radius", "step", "predicted"):
                    assert a[key] == pytest.approx(b[key], rel=1e-12, abs=1e-12, nan_ok=True), key
                assert a["accepted"] == b["accepted"]


def test_multistart_stops_dominated_starts_without_losing_the_best():
    """A start stopped early (it entered the incumbent's basin, or cannot end below it) never
    hides a better value: the same best value as running every start to the end."""
    import relaxmpc as rm
    from relaxmpc.solvers import scp

    for seed in range(6):
        problem = random_problem("distance", 60 + seed)
        fast = rm.solve(problem, starts=4)
        full = [rm.solve(problem, starts=1, initial_guess=z.reshape(problem.input_shape), initial_radius=_v(problem))
                for z in scp.start_points(problem, problem.default_guess().reshape(-1), 4)]
        assert fast.objective == pytest.approx(min(r.objective for r in full), rel=1e-9)


def _v(problem):
    return distance_parts(problem).v_lim


def test_block_route_matches_the_dense_route():
    import relaxmpc as rm

    problem = _minimally_rigid_problem(13, n_robots=14)
    blocked = rm.solve(problem, backend="native-piqp", starts=1)
    dense = rm.solve(problem, backend="native-daqp", starts=1)
    assert blocked.status == dense.status == "optimal"
    assert blocked.objective == pytest.approx(dense.objective, rel=1e-8)
    k = min(5, len(blocked.history), len(dense.history))
    np.testing.assert_allclose([h["objective"] for h in blocked.history[:k]],
                               [h["objective"] for h in dense.history[:k]], rtol=1e-8)


def test_dual_active_set_method_matches_clarabel():
    """The compiled Goldfarb-Idnani method on random step QPs (bounds and rate rows, variables
    in a permuted order) against CVXPY + Clarabel, and its active rows against the solution."""
    import cvxpy as cp

    from relaxmpc.kernels import dual

    rng = np.random.default_rng(5)
    for _ in range(40):
        w, steps = 4, int(rng.integers(1, 5))
        n = w * steps
        A = rng.normal(size=(n, n))
        H, g = A @ A.T + 0.1 * np.eye(n), 10.0 * rng.normal(size=n)
        lo, hi = -rng.uniform(0, 1, n), rng.uniform(0, 1, n)
        dlo, dhi = -rng.uniform(0, 0.5, n), rng.uniform(0, 0.5, n)
        at = rng.permutation(n)
        Hs = np.empty((n, n))
        Hs[np.ix_(at, at)] = H
        gs = np.empty(n)
        gs[at] = g
        ok, x, rows = dual.solve_dense(np.linalg.cholesky(Hs), gs, lo, hi, dlo, dhi, w, at.astype(np.int64))
        D = np.eye(n) - np.eye(n, k=-w)
        d = cp.Variable(n)
        cp.Problem(cp.Minimize(g @ d + 0.5 * cp.quad_form(d, cp.psd_wrap(H))),
                   [d >= lo, d <= hi, D @ d >= dlo, D @ d <= dhi]).solve(solver="CLARABEL", tol_gap_abs=1e-12,
                                                                        tol_gap_rel=1e-12, tol_feas=1e-12)
        assert ok
        np.testing.assert_allclose(x, d.value, atol=1e-7)
        values = np.concatenate([x, -x, D @ x, -(D @ x)])
        bounds = np.concatenate([lo, -hi, dlo, -dhi])
        np.testing.assert_allclose(values[rows == 1], bounds[rows == 1], atol=1e-9)
