"""IPOPT reference, instance sets and the comparison module."""

import csv
import json

import numpy as np
import pytest
from conftest import random_problem

import relaxmpc as rm
from relaxmpc.optimality import stationarity_residual
from relaxmpc.studies.compare import compare, parse_methods, shifted_geomean
from relaxmpc.studies.instance_sets import generate

pytest.importorskip("casadi")


def test_ipopt_and_scp_agree_on_a_known_optimum():
    # formation achieved, leader still, zero previous inputs: J* = 0 at U = 0
    f = rm.Formation.isosceles()
    problem = rm.DistanceMPC.from_formation(f, positions=f.positions, previous_inputs=np.zeros((3, 2)),
                                            leader_inputs=np.zeros((20, 2)), initial_guess=np.full((4, 2, 2), 0.5))
    for method in ("ipopt", "scp", "fatrop"):
        result = rm.solve(problem, method=method)
        assert result.objective == pytest.approx(0.0, abs=1e-9), method


@pytest.mark.parametrize("seed", range(4))
def test_ipopt_and_scp_reach_the_same_stationary_value_from_the_same_start(seed):
    problem = random_problem("distance", 40 + seed, prediction_horizon=20, control_horizon=4)
    ipopt = rm.solve(problem, method="ipopt")
    scp = rm.solve(problem)
    for result in (ipopt, scp):
        assert result.status == "optimal"
        assert stationarity_residual(problem, result.inputs) <= 1e-6
        assert problem.constraint_violation(result.inputs) <= 1e-9
    if np.allclose(ipopt.inputs, scp.inputs, atol=1e-3):  # same basin: same value
        assert scp.objective == pytest.approx(ipopt.objective, rel=1e-8)


def test_centroid_qp_matches_ipopt():
    problem = random_problem("centroid", 3, prediction_horizon=20)
    assert rm.solve(problem).objective == pytest.approx(rm.solve(problem, method="ipopt").objective, rel=1e-9)


def test_best_known_mode_is_never_worse_than_single_start(paper_first_problem):
    single = rm.solve(paper_first_problem, method="ipopt")
    best = rm.solve(paper_first_problem, method="ipopt", starts="best")
    assert single.objective == pytest.approx(59.2653, abs=1e-3)  # IPOPT from zero: a worse stationary point
    assert best.objective == pytest.approx(49.0153, abs=1e-3)
    assert best.objective <= single.objective


@pytest.mark.slow
def test_instance_generation_is_deterministic(tmp_path):
    a = generate(tmp_path / "a", every=100, random_starts=0, cold=2, progress=False)
    b = generate(tmp_path / "b", every=100, random_starts=0, cold=2, progress=False)
    assert a == b and len(a) == 2 * 2 * 2 * 2 + 2 * 2
    for row in a:
        assert (tmp_path / "a" / row["file"]).read_bytes() == (tmp_path / "b" / row["file"]).read_bytes()
        rm.load_instance(tmp_path / "a" / row["file"])


@pytest.mark.slow
def test_compare_writes_tables_and_resumes(tmp_path):
    generate(tmp_path / "inst", every=100, random_starts=0, cold=1, progress=False)
    entries = parse_methods("scp:piqp,ipopt,slsqp")
    rows = compare(tmp_path / "inst", tmp_path / "out", entries, progress=False, limit=4)
    assert len(rows) == 4 * 3
    for r in rows:
        assert float(r["gap"]) >= -1e-12  # J* is the best of everything
    # interrupted run: drop the last instance's rows, rerun, same table, no duplicates
    path = tmp_path / "out" / "results.csv"
    with open(path, newline="") as fh:
        kept = list(csv.DictReader(fh))
    last = kept[-1]["instance"]
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, kept[0].keys())
        writer.writeheader()
        writer.writerows(r for r in kept if r["instance"] != last)
    again = compare(tmp_path / "inst", tmp_path / "out", entries, progress=False, limit=4)
    keys = [(r["instance"], r["method"], r["backend"]) for r in again]
    assert len(keys) == len(set(keys)) == 12
    summary = (tmp_path / "out" / "summary.md").read_text()
    assert "reached best" in summary and "ipopt" in summary
    assert (tmp_path / "out" / "profile.png").stat().st_size > 1000
    assert json.loads((tmp_path / "out" / "histories.json").read_text()) is not None


def test_shifted_geometric_mean_hand_worked():
    # times 0 and 0.03 s with shift 0.01: exp(mean(log(0.01), log(0.04))) - 0.01 = 0.02 - 0.01
    assert shifted_geomean([0.0, 0.03]) == pytest.approx(0.01)


def test_unknown_method_in_compare_list_is_named():
    with pytest.raises(rm.InvalidInputError, match="nope"):
        parse_methods("scp,nope")


@pytest.mark.slow
def test_rerun_into_the_same_folder_adds_no_rows_for_entries_without_a_backend(tmp_path):
    generate(tmp_path / "inst", every=100, random_starts=0, cold=1, progress=False)
    entries = parse_methods("slsqp,scp,scp-local:piqp")
    first = compare(tmp_path / "inst", tmp_path / "out", entries, progress=False, limit=3)
    again = compare(tmp_path / "inst", tmp_path / "out", entries, progress=False, limit=3)
    assert len(first) == len(again) == 9
    with open(tmp_path / "out" / "results.csv") as fh:
        assert len(fh.read().splitlines()) == 10
    assert {r["entry"] for r in again} == {"slsqp", "scp", "scp-local:piqp"}
    ran = {r["backend"] for r in again if r["entry"] == "scp"}  # what actually solved the last step
    assert ran and ran <= {"block-activeset", "block-dual", "block-ipm", "piqp"}
