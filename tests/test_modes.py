"""Table II by solve mode and the joint scan towards the paper's values: the committed tables are
what the code produces, and their pieces agree with independent computations."""

import math
from pathlib import Path

import numpy as np
import pytest
from conftest import same_cell

import relaxmpc as rm
from relaxmpc.paper import match, modes
from relaxmpc.paper.reproduction import TIMING_COLUMNS
from relaxmpc.relaxations.along import logged_problem, sample_data
from relaxmpc.results import format_value
from relaxmpc.results import read_table as read

FIGS = Path(__file__).resolve().parent.parent / "paper_figs"


@pytest.fixture(scope="module")
def table(tmp_path_factory):
    """The table with the Shor-RLT stage alone (the global stage over 400 samples takes minutes; its
    committed rows are recomputed on a subset below)."""
    store = tmp_path_factory.mktemp("certificates") / modes.CERTIFICATES
    return modes.table2_modes(store.parent, progress=False, certificates=store, stages=("shor-rlt",))


CERTIFIED_COUNTS = ("samples_certified", "transient_certified")


@pytest.mark.study
def test_table2_modes_matches_committed(table):
    rows, samples = table
    committed = read(FIGS / "table2_modes.csv")
    certificates = read(FIGS / "table2_certificates.csv")
    assert len(rows) == len(committed) == 12
    for new, old in zip(rows, committed):
        for column in modes.TABLE2_MODES_COLUMNS:
            if column in TIMING_COLUMNS:
                continue
            if new["mode"] == "certified" and new["strategy"] == "distance" and column in CERTIFIED_COUNTS:
                # the committed counts are the committed per-sample rows' (recomputed on a subset below)
                mine = [c for c in certificates if float(c["v_lim"]) == new["v_lim"]]
                if column == "transient_certified":
                    mine = [c for c in mine if c["transient"] == "True"]
                assert int(old[column]) == sum(c["certified"] == "True" for c in mine)
                continue
            assert same_cell(format_value(new.get(column, ""), 6), old[column]), (column, new, old)
    assert len(samples) == len(certificates) == 400
    shor = {(float(c["v_lim"]), int(c["k"])): float(c["shor_rlt_bound"]) for c in certificates}
    for s in samples:  # the Shor-RLT stage is deterministic: its bounds are the committed ones
        assert s["shor_rlt_bound"] == pytest.approx(shor[(s["v_lim"], s["k"])], rel=1e-5, abs=1e-7)


@pytest.mark.study
def test_the_committed_certificates_recompute(tmp_path):
    """Every 20th committed sample that Shor-RLT or a quick global solve (committed in at most 3 s,
    a wide margin under the 10 s limit) certified is certified again by a fresh run of the stages,
    with a bound at or below the loop's J."""
    import json

    store = json.loads((FIGS / modes.CERTIFICATES).read_text())["entries"]
    committed = {(float(c["v_lim"]), int(c["k"])): c for c in read(FIGS / "table2_certificates.csv")}
    chosen = set()
    for (v, k), c in committed.items():
        entry = store[modes._key(v, k)]["bounds"]
        quick = c["certified_by"] == "shor-rlt" or (c["certified_by"] == "global" and entry["global"]["time_s"] <= 3)
        if k % 20 == 0 and quick:
            chosen.add((v, k))
    assert len(chosen) >= 10
    from relaxmpc.paper.scenarios import section_iv_scenario

    logs = {v: rm.simulate(section_iv_scenario(v, solve_mode="multi-start"), "distance") for v in modes.V_LIMS}
    rows = modes.certify_runs(logs, tmp_path / "c.json", progress=False, only=chosen)
    assert len(rows) == len(chosen)
    for r in rows:
        assert r["certified"], r
        assert r["lower_bound"] <= r["objective"] * (1 + 1e-9) + 1e-12


@pytest.mark.study
def test_warm_start_rows_are_table2(table):
    """The warm-start mode is the Section IV closed loop: its rows are Table II's."""
    rows, _ = table
    t2 = {(r["strategy"], float(r["v_lim"])): r for r in read(FIGS / "table2.csv")}
    for r in rows:
        if r["mode"] == "warm-start":
            old = t2[(r["strategy"], r["v_lim"])]
            assert same_cell(format_value(r["conv_time_s"], 6), old["conv_time_s"])
            assert same_cell(format_value(r["energy"], 6), old["energy"])


@pytest.mark.study
def test_multi_start_lowers_the_closed_loop_cost(table):
    rows, _ = table
    get = {(r["mode"], r["strategy"], r["v_lim"]): r for r in rows}
    for v in modes.V_LIMS:
        warm, multi = get[("warm-start", "distance", v)], get[("multi-start", "distance", v)]
        assert multi["closed_loop_cost"] < warm["closed_loop_cost"]
        # continuity: the plant's rate limit bounds the input change in both modes
        assert multi["max_input_change"] <= 15.0 * 0.05 + 1e-9


@pytest.mark.study
def test_stored_bounds_are_below_J_of_another_solver(table):
    """A certified lower bound never exceeds the J that IPOPT reaches on the same problem, and the
    stored Shor-RLT bound is what a fresh bound computes."""
    _, samples = table
    log = rm.simulate(rm.paper_scenario(v_lim=5.0), "distance", solve_mode="multi-start")
    for k in (0, 5, 60):
        row = next(s for s in samples if s["v_lim"] == 5.0 and s["k"] == k)
        problem = logged_problem(sample_data(log, k))
        ipopt = rm.solve(problem, method="ipopt")
        assert row["lower_bound"] <= ipopt.objective + 1e-7 * max(1.0, ipopt.objective)
        assert row["lower_bound"] <= row["objective"] + 1e-7 * max(1.0, row["objective"])
        fresh = rm.bound(problem, "shor-rlt")
        if fresh.certified:
            assert math.isclose(fresh.lower_bound, row["shor_rlt_bound"], rel_tol=1e-5, abs_tol=1e-7)
        else:  # an uncertified bound is never used
            assert row["shor_rlt_bound"] == -math.inf


@pytest.mark.study
def test_shor_rlt_certifies_steady_samples_relatively(table):
    """Every row's certification follows the relative rule, recomputed here from its numbers."""
    _, samples = table
    for s in samples:
        J, lb = s["objective"], s["lower_bound"]
        expected = math.isfinite(lb) and lb <= J * (1 + 1e-9) + 1e-17 and (J - lb) <= 1e-4 * max(abs(J), 1e-8)
        assert s["certified"] == expected, s


def test_a_planted_certificate_store_changes_no_row(tmp_path):
    """The bound store is a record, never proof: bounds above J, bounds just below J, another
    problem's entries and garbage all leave the rows as a fresh computation gives them."""
    log = rm.simulate(rm.paper_scenario(v_lim=5.0, duration=0.15), "distance")
    store = tmp_path / "c.json"
    rows = modes.certify_runs({5.0: log}, store, progress=False)
    entries = modes.load_certificates(store)
    assert set(entries["5/000"]) == {"problem_sha256", "bounds"}
    for key, entry in entries.items():
        k = int(key.split("/")[1])
        entry["bounds"]["shor-rlt"] = {"lower_bound": rows[k]["objective"] * (1 - 1e-9), "certified": True}
        entry["bounds"]["moment2"] = {"lower_bound": 1e9, "certified": True}
    modes.save_certificates(store, entries)
    again = modes.certify_runs({5.0: log}, store, progress=False)
    assert [r["certified"] for r in again] == [r["certified"] for r in rows]
    assert [r["lower_bound"] for r in again] == [r["lower_bound"] for r in rows]
    store.write_text("not json")
    assert [r["certified"] for r in modes.certify_runs({5.0: log}, store, progress=False)] == \
        [r["certified"] for r in rows]


def test_the_relative_gap_rule_on_hand_worked_cases():
    from relaxmpc.relaxations.result import certifies, relative_gap

    assert relative_gap(1.80e-4, 9.9e-5) == pytest.approx(0.45)  # 45 %: not certified any more
    assert not certifies(1.80e-4, 9.9e-5)
    assert certifies(49.0153, 49.0152)
    assert math.isnan(relative_gap(1.0, 1e9)) and not certifies(1.0, 1e9)  # a bound above J
    assert certifies(0.0, 0.0) and relative_gap(0.0, -1e-13) <= 1e-4
    assert relative_gap(1.0, -math.inf) == math.inf


def test_metric_readings_on_a_hand_worked_log():
    class Log:
        times = np.arange(6) * 0.05
        error = np.array([1.0, 0.04, 0.2, 0.03, 0.01, 0.01])
        inputs = np.zeros((6, 3, 2))
        scenario = rm.paper_scenario()

    Log.inputs[:, 1] = [3.0, 4.0]  # |u| = 5, |ux| + |uy| = 7
    assert match.measure(Log, 0.05, "stay", "norm") == (pytest.approx(0.15), pytest.approx(15.0))
    assert match.measure(Log, 0.05, "first", "abs") == (pytest.approx(0.05), pytest.approx(7.0))
    assert match.measure(Log, 0.05, "stay", "norm_te") == (pytest.approx(0.15), pytest.approx(0.75))
    assert match.measure(Log, 0.05, "stay", "run") == (pytest.approx(0.15), pytest.approx(30.0))
    assert match.measure(Log, 0.005, "stay", "norm")[0] == math.inf
    assert match.score(dict(match.PAPER)) == 0.0


def test_paper_match_rows_are_reproduced():
    """The committed SPEC-default row is Table II; the best defensible row is reproduced by its
    two runs alone."""
    rows = {r["variant"]: r for r in read(FIGS / "paper_match.csv")}
    t2 = {(r["strategy"], float(r["v_lim"])): r for r in read(FIGS / "table2.csv")}
    default = rows["SPEC default"]
    assert same_cell(default["distance_conv_time_s"], t2[("distance", 5.0)]["conv_time_s"])
    assert same_cell(default["centroid_energy"], t2[("centroid", 5.0)]["energy"])
    best = rows["defensible 1"]
    assert best["defensible"] == "yes"
    values = match.evaluate(best["choices"])
    for key, value in values.items():
        assert same_cell(format_value(value, 6), best[key]), key
    assert same_cell(format_value(match.score(values), 6), best["max_relative_error"])
    assert float(rows["any 1"]["max_relative_error"]) <= float(best["max_relative_error"])


def test_the_five_robot_certificates_paragraph_on_hand_worked_rows():
    from relaxmpc.paper.report import five_certificates_markdown

    rows = [{"certified": True, "transient": True, "certified_by": "global"},
            {"certified": False, "transient": False, "certified_by": ""},
            {"certified": True, "transient": False, "certified_by": "shor-rlt"},
            {"certified": False, "transient": True, "certified_by": ""}]
    text = five_certificates_markdown(rows)
    assert "2/4\nsamples certified (transient 1/2)" in text
    assert "by stage: shor-rlt 1, global 1, gurobi 0." in text
    assert five_certificates_markdown(None) == five_certificates_markdown([]) == ""


@pytest.mark.study
def test_the_committed_five_robot_certificates_hold():
    """The five-robot loop's committed certificates (``reproduce --certify``): every row follows the
    certificate rule from its own numbers with its bound at or below the loop's J, the store is
    keyed by the data of the problems the loop solved, and t = 0, proven again by a fresh global
    solve, is certified with a bound at or below J."""
    import json

    from relaxmpc.paper.scenarios import five_robot_scenario
    from relaxmpc.relaxations.along import logged_sample
    from relaxmpc.relaxations.result import certifies

    rows = read(FIGS / "five_robot_certificates.csv")
    store = json.loads((FIGS / "five_robot_certificates.json").read_text())["entries"]
    assert len(rows) == len(store) == 200
    for r in rows:
        J, lb = float(r["objective"]), float(r["lower_bound"])
        assert (r["certified"] == "True") == certifies(J, lb), r
        if math.isfinite(lb):
            assert lb <= J * (1 + 1e-9) + 1e-12, r
        assert (r["certified_by"] != "") == (r["certified"] == "True"), r
    log = rm.simulate(five_robot_scenario(5.0), "distance")
    for k in (0, 100):
        assert store[modes._key(5.0, k)]["problem_sha256"] == modes.problem_hash(logged_problem(sample_data(log, k)))
    problem = logged_problem(sample_data(log, 0))
    fresh = rm.certify(problem, time_limit=60, initial_guess=logged_sample(log, 0)[2])
    assert fresh.status == "optimal" and fresh.stats["exact"]
    assert fresh.stats["lower_bound"] <= float(rows[0]["objective"]) * (1 + 1e-9)
    assert certifies(float(rows[0]["objective"]), fresh.stats["lower_bound"])
