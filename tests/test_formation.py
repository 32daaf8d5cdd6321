"""Formation graphs and checks against hand-worked cases."""

import numpy as np
import pytest

from relaxmpc import Formation, Graph, InvalidInputError


def test_incidence_matrix_follows_spec_sign_convention():
    H = Graph(3, ((0, 1), (0, 2), (1, 2))).incidence()
    np.testing.assert_array_equal(H, [[-1, -1, 0], [1, 0, -1], [0, 1, 1]])


def test_complete_and_minimally_rigid_edge_counts():
    assert Graph.complete(5).n_edges == 10
    for n in range(2, 9):
        assert Graph.minimally_rigid(n).n_edges == 2 * n - 3


def test_isosceles_matches_spec_geometry():
    f = Formation.isosceles()
    np.testing.assert_allclose(f.positions[1], 1.5 * np.array([np.cos(np.pi / 4), np.sin(np.pi / 4)]))
    np.testing.assert_allclose(f.distances, [1.5, 1.5, 1.5 * np.sqrt(2)])  # base 2.121 m


def test_from_distances_recovers_a_realization():
    f = Formation.from_distances(3, [(0, 1), (0, 2), (1, 2)], [3.0, 4.0, 5.0])
    assert f.positions is not None
    np.testing.assert_allclose(np.abs(f.errors(f.positions)), 0.0, atol=1e-9)


def test_triangle_inequality_violation_names_the_triangle():
    f = Formation(Graph.complete(3), np.array([1.0, 1.0, 3.0]))
    report = f.check_realizable()
    assert not report.ok and "(0, 1, 2)" in report.message


def test_mds_detects_non_planar_distances():
    # four points all at distance 1: a regular tetrahedron, not planar, yet every triangle is fine
    f = Formation(Graph.complete(4), np.ones(6))
    report = f.check_realizable()
    assert not report.ok and "MDS" in report.message


def test_incomplete_graph_realizability_by_embedding():
    square = Formation.from_positions([[0, 0], [1, 0], [1, 1], [0, 1]], edges=[(0, 1), (1, 2), (2, 3), (3, 0), (0, 2)])
    assert square.check_realizable().ok
    bad = Formation(square.graph, np.array([1.0, 1.0, 1.0, 1.0, 2.5]))  # diagonal > 2 sides
    assert not bad.check_realizable().ok


def test_rigidity_known_cases():
    p = [[0, 0], [1, 0], [1, 1], [0, 1]]
    assert Formation.from_positions(p).check_rigid().ok  # complete K4
    cycle = Formation.from_positions(p, edges=[(0, 1), (1, 2), (2, 3), (3, 0)])
    report = cycle.check_rigid()  # a 4-cycle flexes
    assert not report.ok and "rank 4 < 2N-3 = 5" in report.message
    collinear = Formation.from_positions([[0, 0], [1, 0], [2, 0]])  # degenerate triangle
    assert not collinear.check_rigid().ok
    assert Formation.from_positions(np.random.default_rng(0).normal(size=(6, 2)),
                                    edges=Graph.minimally_rigid(6).edges).check_rigid().ok


@pytest.mark.parametrize("edges, field", [
    (((0, 0),), "edges[0]"), (((0, 1), (1, 0)), "edges[1]"), (((0, 5),), "edges[0]"),
])
def test_bad_edges_are_named(edges, field):
    with pytest.raises(InvalidInputError) as err:
        Graph(3, edges)
    assert err.value.field == field


def test_non_positive_distance_is_named():
    with pytest.raises(InvalidInputError, match=r"desired_distances\[1\]"):
        Formation(Graph.complete(3), np.array([1.0, 0.0, 1.0]))
