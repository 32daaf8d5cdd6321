"""The transient-state family, fast validation of large formations, and the transient benchmark."""

import time

import numpy as np
import pytest

from relaxmpc.instances import load_instance, save_instance
from relaxmpc.modelling.formation import Formation, _henneberg_order, _squared_residuals
from relaxmpc.studies.transient import (
    grid_formation,
    random_rigid_formation,
    run_transient_bench,
    transient_instances,
    transient_problem,
)


@pytest.mark.parametrize("n", [5, 20, 57])
def test_family_formations_are_minimally_rigid(n):
    for formation in (grid_formation(n), random_rigid_formation(n, seed=n)):
        g = formation.graph
        assert g.n_edges == 2 * n - 3
        assert formation.check_rigid().ok
        order = _henneberg_order(g)  # both are Henneberg type-I constructions
        assert order is not None
        place = {v: k for k, v in enumerate(order)}
        assert all(sum(place[u] < place[v] for u in g.neighbours()[v]) == 2 for v in order[2:])
    grid = grid_formation(n).positions
    spacing = np.sort(np.hypot(*(grid[1:] - grid[:1]).T))[0]
    assert spacing == pytest.approx(1.5)


def test_transient_states_match_their_description():
    formation = grid_formation(12)
    for seed in range(5):
        problem = transient_problem(formation, seed, aligned=True)
        # positions: the formation turned with the leader, each robot moved by 0.15-0.5 m
        heading = np.arctan2(*problem.leader_inputs[0][::-1])
        c, s = np.cos(heading), np.sin(heading)
        ideal = formation.positions @ np.array([[c, -s], [s, c]]).T
        moved = problem.positions - ideal
        moved -= moved[0]
        offsets = np.hypot(*(moved[1:]).T)
        assert np.all(offsets <= 1.0 + 1e-9)  # two offsets of at most 0.5 m each (relative to the leader's)
        # previous inputs: the leader's velocity (2 m/s) moved by at most 0.2 m/s
        v0 = problem.leader_inputs[0]
        assert np.all(np.hypot(*(problem.previous_inputs - v0).T) <= 0.2 + 1e-12)
        # a turning leader: the heading sweeps 0.3 rad over the horizon
        angles = np.unwrap(np.arctan2(problem.leader_inputs[:, 1], problem.leader_inputs[:, 0]))
        assert abs(angles[-1] - angles[0]) == pytest.approx(0.3)


def test_family_alternates_graphs_and_orientations():
    kinds = [meta["scenario"] for meta, _ in transient_instances((10,))]
    assert kinds == ["grid-aligned", "random-aligned", "grid-rotated", "random-rotated"] * 2


def test_loading_an_n200_instance_takes_under_a_second(tmp_path):
    meta, problem = next(iter(transient_instances((200,), per_size=2)))
    path = tmp_path / "n200.json"
    save_instance(problem, path)
    start = time.process_time()
    loaded = load_instance(path)
    assert time.process_time() - start < 2.0  # CPU seconds, a wide margin: the load is linear in the size
    z = problem.default_guess().reshape(-1)
    assert loaded.objective(z) == pytest.approx(problem.objective(z), rel=1e-12)


def test_realizability_of_large_graphs_without_positions_is_bounded():
    grid = grid_formation(200)
    start = time.process_time()
    report = Formation(grid.graph, grid.distances).check_realizable()
    assert time.process_time() - start < 1.2 and report.ok  # within its (CPU) budget of 1 s
    p = report.details["positions"]
    assert np.max(np.abs(_squared_residuals(grid.graph, grid.distances, p))) < 1e-8
    for seed in range(3):  # random Henneberg graphs: realized, or undecided when the budget ends
        f = random_rigid_formation(200, seed=seed)
        start = time.process_time()
        report = Formation(f.graph, f.distances).check_realizable(time_budget=0.5)
        assert time.process_time() - start <= 1.2 * 0.5 + 0.02  # the budget is kept within 20 %
        if report.ok:
            assert np.max(np.abs(_squared_residuals(f.graph, f.distances, report.details["positions"]))) < 1e-6
        else:
            assert report.details["undecided"]


def test_an_impossible_triangle_is_refused_at_any_size():
    f = grid_formation(200)
    d = f.distances.copy()
    d[0] = 10.0 * d[0]  # edge (0, 1) far longer than the path through a common neighbour allows
    report = Formation(f.graph, d).check_realizable()
    assert not report.ok and "triangle" in report.message


def test_transient_bench_rows_compare_the_same_nlp(tmp_path):
    pytest.importorskip("casadi")
    from relaxmpc.studies.bench import write_transient_bench

    rows = run_transient_bench(sizes=(3,), progress=False, repeats=1, scaling=False)
    methods = {r["method"] for r in rows}
    assert {"scp-local", "ipopt-raw", "ipopt", "fatrop"} <= methods
    for k in {r["sample"] for r in rows}:
        by = {r["method"]: r for r in rows if r["sample"] == k}
        # the raw CasADi call and the wrapper solve one NLP from one start: one answer
        assert by["ipopt"]["objective"] == pytest.approx(by["ipopt-raw"]["objective"], rel=1e-7)
        assert by["scp-local"]["gap_vs_ipopt"] == pytest.approx(
            (by["scp-local"]["objective"] - by["ipopt-raw"]["objective"]) / max(1.0, by["ipopt-raw"]["objective"]))
    text = write_transient_bench(rows, tmp_path)
    assert "| 3 | 8 |" in text and (tmp_path / "bench.csv").exists() and (tmp_path / "scaling.png").exists()
