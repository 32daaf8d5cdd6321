"""The distributed distance MPC: its local problems against the centralized J, its converged plans
against the centralized SCP, its messages, settings and link model, and short closed loops."""

from __future__ import annotations

import numpy as np
import pytest

import relaxmpc as rm
from relaxmpc.distributed import DistributedController, DistributedSettings
from relaxmpc.distributed.agents import shift_rows
from relaxmpc.distributed.local import Decomposition, admm_problem, best_response_problem
from relaxmpc.distributed.messages import MAX_MESSAGE_BYTES, Message
from relaxmpc.distributed.terms import NeighbourDistances
from relaxmpc.distributed.transport import Link
from relaxmpc.modelling.problems import DistanceMPC


def random_problem(seed: int, n: int = 5, complete: bool = False) -> DistanceMPC:
    """A formation the scheme was not built on: random target shape, random start, a ring plus
    chords (or the complete graph), random previous inputs and a turning leader."""
    rng = np.random.default_rng(seed)
    target = rng.uniform(-3, 3, (n, 2))
    if complete:
        edges = tuple((i, j) for i in range(n) for j in range(i + 1, n))
    else:
        edges = tuple(sorted({(i, (i + 1) % n) if i < (i + 1) % n else ((i + 1) % n, i) for i in range(n)}
                             | {(0, j) for j in range(2, n, 2)} | {(1, j) for j in range(3, n, 2)}))
    d = np.array([np.linalg.norm(target[i] - target[j]) for i, j in edges])
    positions = target + rng.normal(0, 0.8, (n, 2))
    positions -= positions[0]
    Np = 8
    angle = np.linspace(0, 0.6, Np)
    leader = 0.8 * np.column_stack([np.cos(angle), np.sin(angle)])
    return DistanceMPC(positions=positions, previous_inputs=rng.normal(0, 0.5, (n, 2)), leader_inputs=leader,
                       prediction_horizon=Np, control_horizon=3, edges=edges, desired_distances=d)


# ---------------------------------------------------------------------------- the decomposition
@pytest.mark.parametrize("seed", [3, 11])
def test_admm_local_costs_sum_to_the_centralized_objective(seed):
    """Where every copy agrees with its owner (and the proximal term is zero), the robots' ADMM
    costs add up to the centralized J, computed by the central problem's own code."""
    P = random_problem(seed)
    parts = Decomposition.of(P)
    U = np.random.default_rng(seed + 1).normal(0, 1, P.input_shape)
    total = 0.0
    for i in range(1, P.n_robots):
        x = U[:, [i - 1] + [j - 1 for j in parts.followers_of(i)]]
        total += admm_problem(P, parts, i, reference=x, rho=1.0).objective(x)
    assert total == pytest.approx(P.objective(U), rel=1e-12)


def test_best_response_differs_from_the_centralized_objective_by_a_constant():
    """Follower i's best-response cost is J with the others' plans fixed, up to terms without U_i."""
    P = random_problem(5)
    parts = Decomposition.of(P)
    rng = np.random.default_rng(0)
    U = rng.normal(0, 1, P.input_shape)
    i = 2
    paths = {j: P.predict(U).positions[:, j] for j in parts.followers_of(i)}
    local = best_response_problem(P, parts, i, paths)
    differences = []
    for _ in range(3):
        U[:, i - 1] = rng.normal(0, 1, (P.control_horizon, 2))
        differences.append(P.objective(U) - local.objective(U[:, [i - 1]]))
    assert np.ptp(differences) < 1e-9 * abs(P.objective(U))


def test_neighbour_distances_gradient_matches_finite_differences():
    P = random_problem(7)
    parts = Decomposition.of(P)
    rng = np.random.default_rng(1)
    paths = {j: rng.normal(0, 2, (P.prediction_horizon, 2)) for j in parts.followers_of(1)}
    local = best_response_problem(P, parts, 1, paths)
    assert any(isinstance(t, NeighbourDistances) for t in local.costs)
    z = rng.normal(0, 1, local.n_vars)
    g = local.gradient(z)
    h = 1e-6
    fd = np.array([(local.objective(z + h * e) - local.objective(z - h * e)) / (2 * h) for e in np.eye(z.size)])
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())


def test_terms_the_scheme_cannot_split_are_refused_by_name():
    P = random_problem(2).with_costs(rm.InputMagnitude(weight=0.1))
    with pytest.raises(rm.UnsupportedProblemError, match="input-magnitude"):
        DistributedController()(P)
    central = rm.CentroidMPC(positions=P.positions, previous_inputs=P.previous_inputs, leader_inputs=P.leader_inputs,
                             desired_positions=P.positions + 1.0, prediction_horizon=8, control_horizon=3)
    with pytest.raises(rm.UnsupportedProblemError, match="centroid"):
        DistributedController()(central)


# ---------------------------------------------------------------------------- convergence
@pytest.mark.parametrize("coordination", ["admm", "gauss-seidel"])
@pytest.mark.parametrize("seed", [21, 34])
def test_converged_plan_is_a_stationary_point_of_the_centralized_problem(coordination, seed):
    """Run to convergence on held-out formations, the fleet's plan is one the centralized SCP
    cannot improve: restarted there it stays (J and inputs), and its J is the one reported."""
    P = random_problem(seed, n=5)
    settings = DistributedSettings(coordination=coordination, tolerance=1e-7, max_rounds=2000, measure_gap=True)
    result = DistributedController(settings)(P)
    assert result.status == "optimal", result.message
    assert result.objective == pytest.approx(P.objective(result.inputs), rel=1e-12)
    polished = rm.solve(P, method="scp-local", initial_guess=result.inputs)
    assert polished.objective >= result.objective * (1 - 1e-6)
    np.testing.assert_allclose(polished.inputs, result.inputs, atol=1e-3)
    stats = result.stats["distributed"]
    assert stats["rounds"] < 2000 and stats["residual"] < 1e-7
    assert stats["central_objective"] == pytest.approx(
        rm.solve(P, method="scp-local", initial_guess=P.default_guess()).objective, rel=1e-12)


def test_the_stall_watch_fires_when_the_residual_has_not_fallen_ten_percent_in_ten_rounds():
    from relaxmpc.distributed.controller import StallWatch

    watch = StallWatch(10, 0.9)
    falling = [watch.stalled(0.8**k) for k in range(30)]  # falls 20 % a round: never stalls
    assert not any(falling)
    watch = StallWatch(10, 0.9)
    flat = [watch.stalled(1.0 - 0.005 * k) for k in range(25)]  # 5 % in 10 rounds: stalls at round 10, 21
    assert [k for k, s in enumerate(flat) if s] == [10, 21]


@pytest.mark.parametrize("seed", [41, 52])
def test_admm_raises_the_penalty_only_when_it_stalls_and_converges(seed):
    """From a penalty too small for the nonconvex local problems, ADMM still converges to a plan
    the centralized SCP cannot improve (restarted there it stays)."""
    P = random_problem(seed, n=5, complete=True)
    settings = DistributedSettings(coordination="admm", penalty=0.5, tolerance=1e-6, max_rounds=3000)
    controller = DistributedController(settings)
    result = controller(P)
    assert result.status == "optimal", result.message
    polished = rm.solve(P, method="scp-local", initial_guess=result.inputs)
    assert polished.objective >= result.objective * (1 - 1e-6)
    np.testing.assert_allclose(polished.inputs, result.inputs, atol=1e-3)


def test_fixed_rounds_report_max_iterations_not_optimal():
    P = random_problem(8)
    result = DistributedController(DistributedSettings(coordination="jacobi", rounds=1))(P)
    assert result.status == "max_iterations"
    assert result.stats["distributed"]["rounds"] == 1
    assert result.objective == pytest.approx(P.objective(result.inputs), rel=1e-12)


# ---------------------------------------------------------------------------- wire, link, settings
def test_messages_round_trip_and_bad_bytes_are_refused():
    m = Message(3, 17, 4, "plan", 1.5e-3, {"path": np.arange(12.0).reshape(6, 2), "inputs": np.ones((3, 2))})
    back = Message.decode(m.encode())
    assert (back.sender, back.sample, back.round, back.phase, back.residual) == (3, 17, 4, "plan", 1.5e-3)
    np.testing.assert_array_equal(back.arrays["path"], m.arrays["path"])
    data = m.encode()
    for bad in (data[:-8], data + b"x", b"\x00", b"\xff\xff\xff\x00" + data[4:], b"\x00" * (MAX_MESSAGE_BYTES + 1)):
        with pytest.raises(rm.InvalidInputError, match="message"):
            Message.decode(bad)
    share = Message(1, 0, 0, "share", 0.0, {"to2": np.zeros((3, 2)), "to4": np.ones((3, 2))})
    assert set(share.for_recipient(4).arrays) == {"to4"}
    # a message's size does not depend on the residual's digits (byte counts stay reproducible)
    sizes = {len(Message(3, 17, 4, "plan", r, m.arrays).encode()) for r in (0.0, 0.1, 1 / 3, -2.5e-300, np.inf)}
    assert len(sizes) == 1 and Message.decode(Message(3, 17, 4, "plan", 1 / 3).encode()).residual == 1 / 3


def test_link_losses_are_seeded_per_message_and_at_the_given_rate():
    link = Link(0.3, seed=5)
    draws = [link.lost(k, r, "plan", 1, 2) for k in range(200) for r in range(10)]
    assert draws == [Link(0.3, seed=5).lost(k, r, "plan", 1, 2) for k in range(200) for r in range(10)]
    assert abs(np.mean(draws) - 0.3) < 0.03
    assert draws != [Link(0.3, seed=6).lost(k, r, "plan", 1, 2) for k in range(200) for r in range(10)]


def test_shift_rows_drops_the_past_and_extends_the_tail():
    path = np.array([[0.0, 0], [1, 0], [2, 0], [3, 0]])
    np.testing.assert_array_equal(shift_rows(path, 1, extrapolate=True), [[1, 0], [2, 0], [3, 0], [4, 0]])
    np.testing.assert_array_equal(shift_rows(path, 2, extrapolate=False), [[2, 0], [3, 0], [3, 0], [3, 0]])


@pytest.mark.parametrize("key, value", [("coordination", "gossip"), ("rounds", 0), ("rounds", True),
                                        ("penalty", -1.0), ("loss_probability", 1.0), ("damping", 1.5),
                                        ("delay_samples", -1), ("transport", "mqtt"), ("warm_start", "yes")])
def test_bad_settings_name_the_field(key, value):
    with pytest.raises(rm.InvalidInputError, match=f"distributed.{key}"):
        DistributedSettings.from_dict({key: value})
    with pytest.raises(rm.InvalidInputError, match="distributed.colour"):
        DistributedSettings.from_dict({"colour": 1})


# ---------------------------------------------------------------------------- closed loops
def short_scenario(**distributed):
    sc = rm.paper_scenario(5.0).with_(duration=0.3)
    return sc.with_(strategy="distributed-distance", distributed=distributed)


def test_closed_loop_with_delay_and_loss_logs_what_each_robot_missed():
    log = rm.simulate(short_scenario(coordination="jacobi", rounds=3, delay_samples=1, loss_probability=0.3,
                                     seed=2, measure_gap=False))
    records = [r["distributed"] for r in log.solver]
    assert all(r["rounds"] == 3 for r in records)
    events = [e for r in records for e in r["events"]]
    assert any("missed robot" in e and "(lost)" in e for e in events)
    assert np.all(np.isfinite(log.positions))
    # every message is sent or logged lost: 2 followers x 1 follower neighbour x 3 rounds
    assert all(r["messages"] + sum("(lost)" in e for e in r["events"]) == 6 for r in records)


def test_converged_closed_loop_tracks_the_centralized_one():
    """Rounds to convergence: every sample's plan within 1e-4 of the centralized SCP's J from the
    same warm start, and the run's metrics with it."""
    sc = rm.paper_scenario(5.0).with_(duration=0.5, solve_mode="warm-start")
    central = rm.simulate(sc).metrics()
    log = rm.simulate(sc.with_(strategy="distributed-distance", distributed={"coordination": "admm"}))
    gaps = np.array([r["distributed"]["j_gap"] for r in log.solver])
    assert np.all(np.abs(gaps) < 1e-4)
    assert log.metrics()["energy"] == pytest.approx(central["energy"], rel=1e-3)


# ---------------------------------------------------------------------------- CLI and TOML
def test_cli_runs_a_toml_scenario_with_flags_over_its_distributed_table(tmp_path, capsys):
    import json

    from relaxmpc.cli import main

    path = tmp_path / "d.toml"
    path.write_text('strategy = "distributed-distance"\nduration = 0.2\n'
                    '[initial]\npositions = [[0.0, 1.0], [-1.5, 1.0], [1.5, 1.0]]\n'
                    '[distributed]\ncoordination = "jacobi"\nrounds = 5\nloss_probability = 0.1\n')
    sc = rm.load_scenario(path)
    assert sc.distributed == DistributedSettings(coordination="jacobi", rounds=5, loss_probability=0.1)
    assert main(["simulate", "--scenario", str(path), "--coordination", "gauss-seidel", "--rounds", "2",
                 "--json", "--out", str(tmp_path / "out")]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["distributed_mean_rounds"] == 2.0
    log = rm.simulate(sc.with_(distributed=DistributedSettings(coordination="gauss-seidel", rounds=2,
                                                               loss_probability=0.1)))
    assert data["energy"] == pytest.approx(log.metrics()["energy"], rel=1e-12)  # flags over the table
    header = (tmp_path / "out" / "log.csv").read_text().splitlines()[0].split(",")
    assert {"rounds", "messages", "bytes", "j_gap"} <= set(header)


@pytest.mark.parametrize("args, flag", [(["--coordination", "admm"], "--coordination"),
                                        (["--strategy", "distributed-distance", "--rounds", "0"], "--rounds"),
                                        (["--strategy", "distributed-distance", "--loss-probability", "1"],
                                         "--loss-probability"),
                                        (["--strategy", "distributed-distance", "--transport", "dds"], "--transport")])
def test_cli_bad_distributed_flags_exit_2_naming_the_flag(args, flag):
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "relaxmpc.cli", "simulate", *args], capture_output=True, text=True)
    assert proc.returncode == 2 and flag in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_toml_distributed_table_refuses_unknown_keys(tmp_path):
    path = tmp_path / "d.toml"
    path.write_text('[initial]\npositions = [[0.0, 1.0], [-1.5, 1.0], [1.5, 1.0]]\n[distributed]\nrouns = 3\n')
    with pytest.raises(rm.InvalidInputError, match="distributed.rouns"):
        rm.load_scenario(path)
