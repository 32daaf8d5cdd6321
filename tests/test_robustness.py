"""Solver faults in the closed loop, atomic writes and resumable long commands."""

import csv
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import relaxmpc as rm
from relaxmpc import runs as experiments
from relaxmpc.instances import atomic_write_text
from relaxmpc.sim import paper_scenario, simulate
from relaxmpc.studies.instance_sets import generate


class FailingSolver:
    """Wraps relaxmpc.solve: every k-th call fails in the given way."""

    def __init__(self, every: int, mode: str):
        self.every, self.mode, self.calls = every, mode, 0

    def __call__(self, problem, **kwargs):
        self.calls += 1
        result = rm.solve(problem, **kwargs)
        if self.calls % self.every:
            return result
        if self.mode == "raise":
            raise RuntimeError("injected QP failure")
        if self.mode == "nan":
            result.inputs = np.full_like(result.inputs, np.nan)
            return result
        result.status = self.mode  # "infeasible" / "solver_error"
        return result


@pytest.mark.parametrize("mode", ["raise", "nan", "infeasible", "solver_error"])
def test_closed_loop_survives_injected_faults(mode):
    scenario = paper_scenario(duration=3.0)
    injected = FailingSolver(every=7, mode=mode)
    log = simulate(scenario, "distance", solve_fn=injected)
    metrics = log.metrics()
    expected = scenario.steps // 7
    assert metrics["fallbacks"] == expected
    flagged = [k for k, r in enumerate(log.solver) if r["fallback"]]
    assert flagged == [k for k in range(scenario.steps) if (k + 1) % 7 == 0]
    assert np.all(np.isfinite(log.positions))
    # a fallback applies the previous plan shifted by one step (world frame)
    k = flagged[0]
    np.testing.assert_allclose(log.plans[k], np.concatenate([log.plans[k - 1][1:], log.plans[k - 1][-1:]]))
    assert metrics["final_error_m"] < 0.05  # the loop recovers


def test_failure_at_first_step_holds_previous_inputs():
    log = simulate(paper_scenario(duration=0.5), "centroid", solve_fn=FailingSolver(every=1, mode="raise"))
    assert all(r["fallback"] for r in log.solver)
    np.testing.assert_allclose(log.inputs[:, 1:], 0.0)  # followers hold their zero inputs


def test_atomic_write_keeps_old_file_when_interrupted(tmp_path, monkeypatch):
    path = tmp_path / "table.csv"
    atomic_write_text(path, "old\n")

    def crash(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr("os.replace", crash)
    with pytest.raises(KeyboardInterrupt):
        atomic_write_text(path, "new\n")
    assert path.read_text() == "old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["table.csv"]  # no temporary left behind


@pytest.mark.slow
def test_run_cache_resumes_without_recomputing(tmp_path, monkeypatch):
    runs = [experiments.Run(paper_scenario(duration=0.5, v_lim=v), "centroid") for v in (5.0, 3.0, 2.3)]
    first = experiments.run_all(runs, workers=1, progress=False, cache=tmp_path)
    cached = sorted(tmp_path.glob("*.json"))
    assert len(cached) == 3
    cached[0].unlink()  # as if the command had been killed before this run finished
    calls = []
    real = experiments.execute
    monkeypatch.setattr(experiments, "execute", lambda run: calls.append(run) or real(run))
    second = experiments.run_all(runs, workers=1, progress=False, cache=tmp_path)
    assert len(calls) == 1
    untimed = [[{k: v for k, v in m.items() if "time" not in k or k == "conv_time_s"} for m, _ in out]
              for out in (first, second)]
    assert untimed[0] == untimed[1]


def _results(path):
    with open(path, newline="") as fh:
        return {(r["instance"], r["method"], r["backend"]): r for r in csv.DictReader(fh)}


@pytest.mark.slow
def test_killed_compare_resumes_without_duplicates_or_gaps(tmp_path):
    generate(tmp_path / "inst", every=50, random_starts=0, cold=2, progress=False)
    args = [sys.executable, "-m", "relaxmpc.cli", "compare", "--instances", str(tmp_path / "inst"),
            "--methods", "scp:piqp,slsqp", "--limit", "10"]
    proc = subprocess.Popen(args + ["--out", str(tmp_path / "killed")], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    partial = tmp_path / "killed" / "results.csv"
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if partial.exists() and len(partial.read_text().splitlines()) >= 5:
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.05)
    proc.wait()
    done_before = len(_results(partial)) if partial.exists() else 0
    assert subprocess.run(args + ["--out", str(tmp_path / "killed")], capture_output=True).returncode == 0
    assert subprocess.run(args + ["--out", str(tmp_path / "clean")], capture_output=True).returncode == 0
    resumed, clean = _results(partial), _results(tmp_path / "clean" / "results.csv")
    assert set(resumed) == set(clean) and len(clean) == 20
    assert 0 < done_before
    for key, row in clean.items():
        assert float(resumed[key]["objective"]) == pytest.approx(float(row["objective"]), rel=1e-12)
    with open(partial) as fh:
        assert len(fh.read().splitlines()) == 21  # header + 20 rows: nothing duplicated
