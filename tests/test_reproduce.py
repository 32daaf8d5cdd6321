"""The committed paper_figs/ CSVs are what the code produces (timing columns aside)."""

from pathlib import Path

import pytest
from conftest import same_cell

from relaxmpc.paper import reproduction as experiments
from relaxmpc.paper.reproduction import SENSITIVITY_COLUMNS, TABLE2_COLUMNS, TIMING_COLUMNS
from relaxmpc.results import format_value
from relaxmpc.results import read_table as read

pytestmark = pytest.mark.study  # regenerates the Section IV study (python -m pytest -m study)

FIGS = Path(__file__).resolve().parent.parent / "paper_figs"


def compare(rows, columns, committed):
    fresh = [{c: format_value(r[c], 6) for c in columns if c not in TIMING_COLUMNS} for r in rows]
    assert len(fresh) == len(committed)
    for new, old in zip(fresh, committed):
        for column, value in new.items():
            assert same_cell(value, old[column]), (column, value, old[column], new)


@pytest.fixture(scope="module")
def runs():
    return {"table2": experiments.main_runs(progress=False)[0],
            "five": experiments.five_robot_runs(progress=False)[0],
            "sensitivity": experiments.sensitivity(progress=False)}


def test_table2_matches_committed(runs):
    compare(runs["table2"], TABLE2_COLUMNS, read(FIGS / "table2.csv"))


def test_five_robots_matches_committed(runs):
    compare(runs["five"], TABLE2_COLUMNS, read(FIGS / "five_robots.csv"))


def test_sensitivity_matches_committed(runs):
    compare(runs["sensitivity"], SENSITIVITY_COLUMNS, read(FIGS / "sensitivity.csv"))


def test_paper_claims_hold_in_table2(runs):
    verdict = experiments.claims(runs["table2"])
    assert verdict["faster_and_cheaper_at_5"] and verdict["holds_formation_at_2.3"]


def test_committed_figures_exist():
    for stem in ("fig2_trajectories", "fig2_inputs", "fig3_trajectories", "fig3_inputs", "five_robots",
                 "sensitivity"):
        for ext in ("png", "pdf"):
            assert (FIGS / f"{stem}.{ext}").stat().st_size > 1000
    for name in ("table2.md", "table3.md", "README.md", "compute.csv"):
        assert (FIGS / name).exists()
