"""Plant, leader, metrics and the closed loop, against hand-worked values."""

import math

import numpy as np
import pytest

from relaxmpc.metrics import convergence_energy, convergence_index, formation_error
from relaxmpc.sim import SinePath, paper_scenario, saturate, simulate
from relaxmpc.sim.loop import rotation


def test_saturation_rate_then_magnitude_hand_worked():
    # change (3, 4) has norm 5 > 0.75: scaled to (0.45, 0.6); magnitude 0.75 < v_lim
    u = saturate(np.array([[3.0, 4.0]]), np.zeros((1, 2)), v_lim=5.0, rate_limit=0.75)
    np.testing.assert_allclose(u, [[0.45, 0.6]])
    # rate allows it, magnitude 5 > 2.3: scaled to norm 2.3
    u = saturate(np.array([[3.0, 4.0]]), np.array([[3.0, 3.5]]), v_lim=2.3, rate_limit=0.75)
    np.testing.assert_allclose(np.linalg.norm(u), 2.3)
    np.testing.assert_allclose(u / np.linalg.norm(u), [[0.6, 0.8]])


def test_path_arc_length_and_tangent():
    path = SinePath()
    # one wavelength of y = 2 sin(2 pi x / 20): arc length by quadrature
    x = np.linspace(0, 20, 200001)
    ds = np.sqrt(1 + (2 * 2 * np.pi / 20 * np.cos(2 * np.pi * x / 20)) ** 2)
    length = np.trapezoid(ds, x)
    np.testing.assert_allclose(path.point(length), [20.0, 0.0], atol=1e-4)
    np.testing.assert_allclose(path.heading(0.0), math.atan(2 * np.pi / 10), atol=1e-9)


def test_metrics_hand_worked():
    error = np.array([0.5, 0.2, 0.04, 0.06, 0.01, 0.0])
    assert convergence_index(error, 0.05) == 4
    assert convergence_index(np.array([0.5, 0.06]), 0.05) is None
    inputs = np.zeros((5, 3, 2))
    inputs[:, 1] = [3.0, 4.0]  # follower 1: norm 5 each step
    inputs[:, 0] = [9.0, 9.0]  # the leader is not counted
    assert convergence_energy(inputs, 4) == pytest.approx(20.0)
    from relaxmpc import Formation

    f = Formation.isosceles()
    p = f.positions.copy()
    p[1] += [0.1, 0.0]
    assert formation_error(p, f) == pytest.approx(
        max(abs(np.linalg.norm(p[1]) - 1.5), abs(np.linalg.norm(p[2] - p[1]) - 1.5 * np.sqrt(2))))


def test_rotation_is_orthonormal_and_row_convention():
    R = rotation(0.3)
    v_world = np.array([1.0, 2.0])
    np.testing.assert_allclose((v_world @ R) @ R.T, v_world)
    np.testing.assert_allclose(v_world @ R, R.T @ v_world)


@pytest.mark.parametrize("strategy", ["distance", "centroid"])
def test_paper_scenario_converges(strategy):
    log = simulate(paper_scenario(), strategy)
    m = log.metrics()
    assert math.isfinite(m["conv_time_s"]) and m["final_error_m"] < 0.05
    assert m["optimal_fraction"] == 1.0 and m["fallbacks"] == 0
    # the log is consistent with the plant: p(k+1) = p(k) + Te u(k), |u| <= v_lim
    np.testing.assert_allclose(np.diff(log.positions, axis=0), 0.05 * log.inputs, atol=1e-12)
    assert np.max(np.linalg.norm(log.inputs, axis=2)) <= 5.0 + 1e-9
    assert np.max(np.linalg.norm(np.diff(log.inputs, axis=0), axis=2)) <= 0.75 + 1e-9


def test_leader_feed_forward_matches_applied_leader_input():
    log = simulate(paper_scenario(duration=1.0), "distance")
    from relaxmpc.sim import LeaderTracker

    leader = LeaderTracker(SinePath())
    prev = np.zeros(2)
    for k in range(len(log.inputs)):
        expected = saturate(leader.command(0.05 * k, log.positions[k, 0]), prev, 5.0, 0.75)[0]
        np.testing.assert_allclose(log.inputs[k, 0], expected, atol=1e-12)
        prev = expected


def test_log_csv_has_one_row_per_state():
    log = simulate(paper_scenario(duration=0.5), "centroid")
    lines = log.to_csv().strip().splitlines()
    assert len(lines) == 1 + len(log.positions)
    assert lines[0].startswith("k,t,px0,py0")
