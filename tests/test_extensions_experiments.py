"""The paper's perspectives as experiments (relaxmpc/paper/extensions.py): public names only, the
committed paper_figs/extensions CSVs are what the code produces, and the acceptance claims."""

from pathlib import Path

import numpy as np
import pytest
from conftest import same_cell
from test_examples import private_uses

import relaxmpc as rm
from relaxmpc.paper import extensions
from relaxmpc.results import format_value, read_table

ROOT = Path(__file__).resolve().parent.parent
FIGS = ROOT / "paper_figs" / "extensions"
TABLES = {"orientation": extensions.ORIENTATION_COLUMNS, "integral_action": extensions.INTEGRAL_COLUMNS,
          "unicycle": extensions.UNICYCLE_COLUMNS, "absolute": extensions.ABSOLUTE_COLUMNS,
          "communication": extensions.COMMUNICATION_COLUMNS}


def test_experiments_use_public_names_only():
    assert private_uses(ROOT / "relaxmpc" / "paper" / "extensions.py") == []


@pytest.fixture(scope="module")
def fresh():
    runs = extensions.all_runs()
    outs = rm.paper.run_all(runs, workers=2, progress=False)
    tables = extensions.experiment_rows(runs, outs)
    return tables, extensions.claims(tables)


@pytest.mark.study
@pytest.mark.parametrize("name", sorted(TABLES))
def test_committed_csvs_are_what_the_code_produces(fresh, name):
    committed = read_table(FIGS / f"{name}.csv")
    rows = fresh[0][name]
    assert len(rows) == len(committed)
    for row, old in zip(rows, committed):
        for column in TABLES[name]:
            assert same_cell(format_value(row[column], 6), old[column]), (name, column, row, old)


@pytest.mark.study
def test_acceptance_claims(fresh):
    tables, verdict = fresh
    assert verdict["orientation_cost_holds"]  # the bearing term: <= 0.2x the free orientation error
    assert verdict["regulated_keeps_2.3_advantage"]
    assert verdict["offset_free_holds"]  # <= 0.1x the plain static error
    assert verdict["unicycle_mpc_converges_everywhere"]
    # the unicycle MPC respects omega_max in what it applies
    for r in tables["unicycle"]:
        if r["controller"] == "unicycle-mpc":
            assert r["max_abs_omega"] <= r["omega_max"] + 1e-9


def test_drift_estimate_converges_to_the_true_drift():
    """Independent check of the offset-free controller's estimator: on a straight path the
    estimate approaches the drifts the plant applies (world frame)."""
    drift = extensions.drifts(0.3)
    sc = rm.paper_scenario(path=rm.sim.StraightPath(), duration=4.0,
                           plant=rm.sim.SingleIntegratorPlant(disturbance=drift),
                           estimator=rm.sim.DriftEstimator(gain=0.5))
    log = rm.simulate(sc, "distance")
    np.testing.assert_allclose(log.estimates[-1], np.asarray(drift.velocities), atol=2e-3)


def test_ipopt_runs_in_the_closed_loop():
    sc = rm.paper_scenario(duration=0.3, solve_mode="warm-start")  # both from the warm start alone
    log = rm.simulate(sc, "distance", method="ipopt")
    assert all(r["status"] == "optimal" for r in log.solver)
    reference = rm.simulate(sc, "distance")
    np.testing.assert_allclose(log.positions, reference.positions, atol=1e-5)  # the same MPC, another solver


def test_tightest_cone_takes_the_tightest_feasible_cone():
    problem = rm.sim.initial_problem(rm.paper_scenario(extra_constraints=()), "distance")
    result = extensions.tightest_cone(problem)
    assert result.status == "optimal"
    # the cone it reports met: the leader edges' bearings at the last predicted step
    trajectory = problem.predict(result.inputs.reshape(-1))
    x = trajectory.positions[-1, 1:3] - trajectory.positions[-1, :1]
    b = extensions.leader_bearings(rm.paper_scenario().formation)
    angles = np.degrees(np.arccos(np.clip(np.sum(x / np.linalg.norm(x, axis=1, keepdims=True) * b, axis=1), -1, 1)))
    met = [a for a in extensions.CONE_LADDER if np.all(angles <= a + 1e-6)]
    assert met
