"""The solved-problem corpus: step QPs saved from real SCP runs (paper, transient fleets, every
extension of examples/, and degenerate, tied-bound and trust-region-infeasible variants), solved by
every compiled route and the library routes, compared with Clarabel; the fallback rate of the
compiled chain is bounded. The default suite runs the tiny corpus; ``-m study`` the full one (500+
QPs, N up to 200); ``benchmarks/corpus/run.py`` adds the CVXPY and OSQP routes."""
import math

import pytest

from relaxmpc.studies.corpus import kkt_residual, solve_all, standard_corpus

COMPILED = ["block", "block-activeset", "block-dual", "block-ipm"]
ROUTES = COMPILED + ["daqp", "piqp"]
MEMBERS = ("block-activeset", "block-dual", "block-ipm")


def check(corpus, max_vars=None, max_rows=None, real_fallback=0.02):
    """The agreement the corpus shows (measured on the full corpus: benchmarks/corpus/summary.md)."""
    rows = solve_all(corpus, ROUTES, max_vars=max_vars, max_rows=max_rows, kkt_max_vars=200)
    real = {i for i, c in enumerate(corpus) if not c.family.startswith("hard-")}
    assert len(real) >= 0.5 * len(corpus)
    ipm_kkt = []
    for r in rows:
        if r["status"] in ("optimal", "optimal_inaccurate"):
            # the same optimum as Clarabel, feasible
            assert abs(r["objective_gap"]) <= 1e-6, r
            assert r["violation"] <= 1e-7, r
            # the active-set methods at a KKT residual of 1e-8; the interior-point method almost always
            if r["solved_by"] in ("block-activeset", "block-dual") and math.isfinite(r["kkt"]):
                assert r["kkt"] <= 1e-8, r
            if r["solved_by"] == "block-ipm" and math.isfinite(r["kkt"]):
                ipm_kkt.append(r["kkt"])
    assert sum(k <= 1e-8 for k in ipm_kkt) >= 0.98 * len(ipm_kkt)
    chain = [r for r in rows if r["route"] == "block"]
    assert all(r["status"] == "optimal" for r in chain)  # the chain (its fallback included) solves every QP
    fell_back = [r for r in chain if r["solved_by"] not in MEMBERS]
    fell_back_real = [r for r in fell_back if r["qp"] in real]
    assert len(fell_back_real) <= real_fallback * len(real) + 1, fell_back_real
    assert len(fell_back) <= 0.15 * len(chain)  # with the constructed hard cases
    return rows


def test_every_compiled_route_agrees_with_clarabel_on_the_tiny_corpus():
    corpus = standard_corpus("tiny")
    assert {c.family for c in corpus} >= {"paper", "hard-tied-bounds", "hard-degenerate", "hard-infeasible-region",
                                          "extension-unicycle", "extension-minimum-distance", "extension-drift"}
    check(corpus)


def test_the_kkt_residual_is_zero_at_the_solution_and_not_elsewhere():
    qp = next(c.qp for c in standard_corpus("tiny") if c.qp.n_rows == 0 and c.qp.n >= 8)
    from relaxmpc.qp import get_solver

    out = get_solver("clarabel", "kkt-test", {}).solve(qp)
    assert kkt_residual(qp, out.z[: qp.n]) <= 1e-6
    shifted = out.z[: qp.n] + 1e-3 * (qp.hi - qp.lo).clip(-1, 1)
    assert kkt_residual(qp, shifted) > 1e-6


@pytest.mark.study
def test_every_compiled_route_agrees_with_clarabel_on_the_full_corpus():
    corpus = standard_corpus("full")
    assert len(corpus) >= 500
    # DAQP is dense: large QPs go to the others. Measured: 1 of the 537 real-run QPs (0.2 %; a
    # minimum-distance step with 1,831 rows) falls back to PIQP, 3 of 669 before the chain's
    # active-set and elastic dual penalty methods, 28 of 714 before any penalty path
    check(corpus, max_vars={"daqp": 200}, max_rows={"daqp": 400}, real_fallback=0.02)


def _one_follower_qp(g, row, upper, penalty):
    """A two-variable soft-row step QP (one follower, one step): H = I, |δ| <= 0.5."""
    import numpy as np
    import scipy.sparse as sp

    from relaxmpc.evaluation.layout import block_layout
    from relaxmpc.qp import BlockMatrix, StepQP

    lay = block_layout(1, 2, 1, ())
    H = BlockMatrix(lay, np.eye(2)[None].copy(), np.zeros((0, 2, 2)))
    return StepQP(H, np.array(g, float), np.full(2, -0.5), np.full(2, 0.5), None, None, 2,
                  sp.csr_matrix(np.array([row], float)), np.array([upper], float), True, penalty)


@pytest.mark.parametrize("route", ["block", "block-ipm", "block-dual"])
def test_the_block_routes_solve_the_penalty_qp_of_rows_they_cannot_meet(route):
    """Hand-worked: δ1 <= -1 cannot hold within |δ| <= 0.5, so the row's penalty is linear and
    min ½|δ|² + μ (δ1 + 1) + ½ ε (δ1 + 1)² puts δ1 on its bound -0.5 (the derivative 0.5 + μ + ε/2
    is positive there); and δ1 >= 0.4 with g = (1, 0), μ = 0.5 holds only at a multiplier of 1.4 >
    μ, so the penalty QP leaves it: δ1 + 0.5 - ε (0.4 - δ1) = 0. Each route by its own method:
    the chain by its active-set method from the rows violated at δ = 0 guessed violated, the dual
    route in the elastic form (slacks as variables), the interior-point route by its penalty path."""
    import numpy as np

    from relaxmpc.qp import get_solver

    by = {"block": "block-activeset", "block-ipm": "block-ipm", "block-dual": "block-dual"}[route]
    solver = get_solver(route, ("penalty-test", route), {})
    out = solver.solve(_one_follower_qp([0.0, 0.0], [1.0, 0.0], -1.0, 1.0))
    assert out.success and out.route == by
    assert np.allclose(out.z[:2], [-0.5, 0.0], atol=1e-12)
    eps = 1e-8 * max(1.0, 0.5)
    solver.reset()  # no prediction from the first QP
    out = solver.solve(_one_follower_qp([1.0, 0.0], [-1.0, 0.0], -0.4, 0.5))
    assert out.success and out.route == by
    expected = [(-0.5 + 0.4 * eps) / (1.0 + eps), 0.0]
    assert np.allclose(out.z[:2], expected, atol=1e-12)
    # again, from the row predicted violated by the previous QP
    out = solver.solve(_one_follower_qp([1.0, 0.0], [-1.0, 0.0], -0.4, 0.5))
    assert out.success and out.route == by
    assert np.allclose(out.z[:2], expected, atol=1e-12)


def test_the_chain_solves_the_tiny_corpus_penalty_qps_itself():
    """Every step QP of the tiny corpus whose soft rows are violated at δ = 0 (trust-region
    infeasible, degenerate, real minimum-distance and bearing-cone steps) is solved by a compiled
    method, at Clarabel's optimum and a KKT residual of 1e-8."""
    import numpy as np

    corpus = [c for c in standard_corpus("tiny") if c.qp.soft and c.qp.n_rows and np.any(c.qp.upper < 0)]
    assert len(corpus) >= 10
    rows = solve_all(corpus, ["block"], kkt_max_vars=200)
    assert all(r["solved_by"] in MEMBERS for r in rows), [r["solved_by"] for r in rows]
    assert all(abs(r["objective_gap"]) <= 1e-6 and r["kkt"] <= 1e-8 for r in rows)


def test_the_interior_point_route_solves_large_penalty_qps_exactly():
    """The penalty QPs of real runs whose soft rows are violated at δ = 0 (bearing cone and minimum
    distance on transient fleets of N = 20, seed 7: μ grows to 1e4-1e7 on the infeasible states,
    and trust regions shrink to 1e-6): the interior-point route alone (its iterates polished as it
    goes, its Newton steps refined) solves at least 90 % of them, each at Clarabel's optimum and
    a KKT residual of 1e-8 computed from the answer alone, and declines the rest (48 of 48 and
    50 of 52 measured; the runs' QPs differ at the rounding level between a process that compiled
    the kernels and one that loaded them). Before, 39 of 46 and 45 of 57 ended at that optimum."""
    import numpy as np

    from relaxmpc.studies.corpus import record
    from relaxmpc.studies.extended import extend
    from relaxmpc.studies.transient import transient_instances

    corpus = []
    for _, problem in transient_instances((20,), seed=7, per_size=4):
        for name in ("bearing-cone", "minimum-distance"):
            corpus += [c for c in record(extend(problem, name), "transient", name)
                       if c.qp.soft and c.qp.n_rows and np.any(c.qp.upper < 0)]
    assert len(corpus) >= 30
    assert max(c.qp.penalty for c in corpus) >= 1e4
    rows = solve_all(corpus, ["block-ipm"], kkt_max_vars=400)
    solved = [r for r in rows if r["status"] == "optimal"]
    assert all(r["solved_by"] == "block-ipm" and abs(r["objective_gap"]) <= 1e-6 and r["kkt"] <= 1e-8
               for r in solved), [(r["objective_gap"], r["kkt"]) for r in solved]
    assert all(r["status"] == "solver_error" for r in rows if r["status"] != "optimal")  # declined, never wrong
    assert len(solved) >= 0.9 * len(rows), [r["status"] for r in rows]


def test_a_library_route_answers_a_new_run_as_a_fresh_solver_does():
    """PIQP's update in place keeps the previous data's scaling (its answers differed from a fresh
    solver's at 1e-12, and so did whole SCP runs after an earlier one); ``reset`` (called at each
    run's start) makes the next QP's answer a fresh solver's, bit for bit."""
    import dataclasses

    import numpy as np

    from relaxmpc.qp.piqp_ import DENSE_MAX_VARS
    from relaxmpc.qp.routes import ROUTES
    from relaxmpc.studies.corpus import record
    from relaxmpc.studies.transient import transient_instances

    _, problem = next(iter(transient_instances((20,), seed=7, per_size=1)))
    qps = [dataclasses.replace(c.qp, origin=None, factor=None) for c in record(problem, "transient", "plain")]
    first, second = qps[0], qps[1]
    assert first.n == second.n > DENSE_MAX_VARS  # PIQP's sparse interface, updated in place
    used = ROUTES["piqp"].factory()
    used.solve(first)
    used.solve(second)  # updated in place (PIQP 0.7: 1.7e-12 from a fresh solver's answer)
    used.reset()
    again = used.solve(second).z
    fresh = ROUTES["piqp"].factory().solve(second).z
    assert np.array_equal(again, fresh)


def test_after_failed_attempts_the_chain_tries_again_at_doubling_intervals(monkeypatch):
    """QPs whose soft rows are violated and on which the compiled methods fail go to the fallback;
    after two such failures in a row the fallback takes the next 1, then 2, 4, ... QPs first, and
    the compiled methods try again in between (before, they never did while the rows stayed
    violated: a run's later QPs, which they solve, all went to PIQP). Hand-worked QP of the test
    above: δ = (-0.5, 0) either way."""
    import numpy as np

    from relaxmpc.kernels import chain
    from relaxmpc.qp import get_solver

    real, attempts = chain.step_qp, []

    def failing_first(*args):
        attempts.append(len(calls) - 1)
        out = real(*args)
        return (chain.FAILED,) + out[1:] if len(attempts) <= 4 else out

    monkeypatch.setattr(chain, "step_qp", failing_first)
    solver = get_solver("block", ("skip-test",), {})
    calls = []
    for k in range(12):
        calls.append(k)
        out = solver.solve(_one_follower_qp([0.0, 0.0], [1.0, 0.0], -1.0, 1.0))
        assert out.success and np.allclose(out.z[:2], [-0.5, 0.0], atol=1e-9)
        calls[-1] = out.route
    # attempts at QPs 0, 1 (two failures), 3 (after 1 skipped), 6 (after 2), then 11 (after 4) succeeds
    assert attempts == [0, 1, 3, 6, 11]
    assert calls[:11] == ["piqp"] * 11 and calls[11] == "block-activeset"
