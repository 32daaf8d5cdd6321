"""The distributed study (relaxmpc/paper/distributed.py): public names only, the committed
paper_figs/extensions/distributed.csv is what the code produces, and the targets on fresh runs."""

from pathlib import Path

import numpy as np
import pytest
from conftest import same_cell
from test_examples import private_uses

from relaxmpc.paper import distributed
from relaxmpc.results import format_value, read_table
from relaxmpc.runs import run_all

ROOT = Path(__file__).resolve().parent.parent
CSV = ROOT / "paper_figs" / "extensions" / "distributed.csv"


def key(row) -> tuple:
    return tuple(str(row[c]) for c in ("scenario", "coordination", "transport", "rounds", "delay_samples"))


def test_study_uses_public_names_only():
    assert private_uses(ROOT / "relaxmpc" / "paper" / "distributed.py") == []


def test_committed_table_has_every_run_and_column():
    committed = read_table(CSV)
    runs = distributed.distributed_runs()
    assert len(committed) == len(runs)
    assert list(committed[0]) == distributed.COLUMNS
    assert {r["scenario"] for r in committed} == {"paper-v5", "paper-v2.3", "five-robots", "transient-N20"}
    assert {r["rounds"] for r in committed} >= {"1", "3", "10", "converged"}


@pytest.fixture(scope="module")
def fresh():
    """The paper scenario's in-process, lossless rows, run again."""
    runs = [r for r in distributed.distributed_runs(include_zenoh=False)
            if r.tags["scenario"] == "paper-v5" and r.tags["delay_samples"] == 0 and r.tags["loss_probability"] == 0]
    return distributed.rows(runs, run_all(runs, workers=2, progress=False))


@pytest.mark.study
def test_committed_rows_are_what_the_code_produces(fresh):
    committed = {(key(r), r["loss_probability"]): r for r in read_table(CSV)}
    for row in fresh:
        old = committed[(key(row), format_value(row["loss_probability"], 6))]
        for column in distributed.COLUMNS:
            if column not in distributed.TIMING_COLUMNS:
                assert same_cell(format_value(row[column], 6), old[column]), (column, row, old)


@pytest.mark.study
def test_targets_on_the_paper_scenario(fresh):
    by = {(r["coordination"], str(r["rounds"])): r for r in fresh}
    central = by[("centralized", "converged")]
    # rounds until convergence: the fleet's J within 1e-4 of the centralized SCP's on >= 95 % of the states
    assert by[("admm", "converged")]["j_gap_within_1e-4"] >= 0.95
    # converged, the closed loop is the centralized one's (same warm start, same stationary points)
    for c in ("conv_time_s", "energy"):
        assert by[("admm", "converged")][c] == pytest.approx(central[c], rel=1e-3)
    # one round per sample is not enough for a gap below 1e-4 anywhere: the table is not flat
    assert np.isfinite(by[("jacobi", "1")]["j_gap_median"]) and by[("jacobi", "1")]["j_gap_median"] > 1e-4
