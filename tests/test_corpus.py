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
    # DAQP is dense: large QPs go to the others. Measured: 28 of the 714 real-run QPs (3.9 %; 26 of
    # them minimum-distance steps with thousands of rows) fall back to PIQP
    check(corpus, max_vars={"daqp": 200}, max_rows={"daqp": 400}, real_fallback=0.05)
