"""Fault injection for sweeps: Ctrl-C, SIGKILL of the main process, two sweeps into one folder,
another configuration's folder, torn rows, and foreign results from a shared Dask scheduler."""

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import as_from_a_terminal

import relaxmpc as rm
from relaxmpc.studies import sweep as sweep_module
from relaxmpc.studies.sweep import _matches, config_from_dict, read_results, run_sweep

LONG = """
name = "interrupt"
seed = 3
repetitions = 60
duration = 10.0
[grid]
strategy = ["distance", "centroid"]
"""


def start_sweep(tmp_path, out, text=LONG, workers=2):
    config = tmp_path / f"{out}.toml"
    config.write_text(text)
    return subprocess.Popen([sys.executable, "-m", "relaxmpc.cli", "sweep", str(config), "--out",
                             str(tmp_path / out), "--workers", str(workers)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, preexec_fn=as_from_a_terminal)


def rows(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def wait_for_rows(path: Path, count: int, timeout: float = 90.0) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline and len(rows(path)) < count:
        time.sleep(0.1)


def children(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout.split()
    return [int(p) for p in out]


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.slow
def test_ctrl_c_cancels_the_queue_keeps_finished_rows_and_exits_130(tmp_path):
    proc = start_sweep(tmp_path, "out")
    results = tmp_path / "out" / "results.csv"
    wait_for_rows(results, 4)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)  # a hang fails here
    assert proc.returncode == 130, err
    kept = rows(results)
    assert 4 <= len(kept) < 120 and len({r["case"] for r in kept}) == len(kept)
    config = sweep_module.load_config(tmp_path / "out.toml")
    again = run_sweep(config, tmp_path / "out", workers=2, progress=False)
    assert len(again) == 120  # the rerun finishes what was cancelled; nothing lost or duplicated


@pytest.mark.slow
def test_workers_exit_when_the_main_process_is_killed(tmp_path):
    proc = start_sweep(tmp_path, "out")
    wait_for_rows(tmp_path / "out" / "results.csv", 1)
    workers = children(proc.pid)
    assert workers
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 10
    while time.time() < deadline and any(alive(w) for w in workers):
        time.sleep(0.2)
    assert not any(alive(w) for w in workers)


@pytest.mark.slow
def test_a_second_sweep_into_a_busy_folder_is_refused(tmp_path):
    first = start_sweep(tmp_path, "out")
    try:
        wait_for_rows(tmp_path / "out" / "results.csv", 1)
        (tmp_path / "again.toml").write_text(LONG)
        second = subprocess.run([sys.executable, "-m", "relaxmpc.cli", "sweep", str(tmp_path / "again.toml"),
                                 "--out", str(tmp_path / "out")], capture_output=True, text=True, timeout=60)
        assert second.returncode == 2 and "another relaxmpc process" in second.stderr
    finally:
        first.send_signal(signal.SIGINT)
        first.communicate(timeout=30)
    assert len({r["case"] for r in rows(tmp_path / "out" / "results.csv")}) == len(rows(tmp_path / "out" /
                                                                                        "results.csv"))


def test_another_configuration_into_a_folder_with_results_is_refused(tmp_path):
    small = config_from_dict({"seed": 1, "repetitions": 2, "duration": 0.3, "grid": {"v_lim": [5.0]}})
    other = config_from_dict({"seed": 2, "repetitions": 2, "duration": 0.3, "grid": {"v_lim": [5.0]}})
    run_sweep(small, tmp_path / "out", workers=1, progress=False)
    with pytest.raises(rm.InvalidInputError, match="another configuration"):
        run_sweep(other, tmp_path / "out", workers=1, progress=False)
    assert len(read_results(tmp_path / "out")) == 2


def test_a_torn_row_is_recomputed_on_resume(tmp_path):
    config = config_from_dict({"seed": 1, "repetitions": 3, "duration": 0.3, "grid": {"v_lim": [5.0]}})
    first = run_sweep(config, tmp_path / "out", workers=1, progress=False)
    path = tmp_path / "out" / "results.csv"
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[:-1] + [lines[-1][: len(lines[-1]) // 3]]) + "\n")  # a torn last row
    again = run_sweep(config, tmp_path / "out", workers=1, progress=False)
    untimed = [{k: v for k, v in r.items() if k not in ("wall_s", "mean_solve_ms", "p95_solve_ms")} for r in again]
    assert untimed == [{k: v for k, v in r.items() if k not in ("wall_s", "mean_solve_ms", "p95_solve_ms")}
                       for r in first]
    from relaxmpc.studies.sweep_report import report

    assert "Sweep report (3 cases)" in report(tmp_path / "out")


def test_foreign_results_are_rejected_and_keys_are_unique_per_run(tmp_path):
    config = config_from_dict({"seed": 1, "repetitions": 1, "duration": 0.3, "grid": {"v_lim": [5.0]}})
    case = config.cases()[0]
    row = sweep_module.run_case(case)
    assert _matches(row, case, row["_code"])
    planted = dict(row, conv_time_s=0.01, seed=case["seed"] + 1)
    assert not _matches(planted, case, row["_code"])
    assert not _matches(dict(row, _code="old"), case, row["_code"])
    distributed = pytest.importorskip("dask.distributed")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as c:
        with distributed.Client(c) as client:
            run_sweep(config, tmp_path / "a", client=client, progress=False)
            run_sweep(config, tmp_path / "b", client=client, progress=False)
            keys = [k for k in client.run_on_scheduler(lambda dask_scheduler: list(dask_scheduler.tasks))]
            assert len(set(keys)) == len(keys)


@pytest.mark.slow
def test_a_bad_scheduler_address_is_exit_2_quickly(tmp_path):
    (tmp_path / "c.toml").write_text("duration = 0.3\n[grid]\nv_lim = [5.0]\n")
    for address in ("tcp://127.0.0.1:1", "nonsense", "tcp://no-such-host.invalid:8786"):
        done = subprocess.run([sys.executable, "-m", "relaxmpc.cli", "sweep", str(tmp_path / "c.toml"), "--out",
                               str(tmp_path / "o"), "--scheduler", address], capture_output=True, text=True, timeout=60)
        assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, done.stderr


@pytest.mark.slow
def test_compare_reports_every_bad_instance_and_runs_the_rest(tmp_path):
    from relaxmpc.studies.instance_sets import generate

    generate(tmp_path / "inst", every=100, random_starts=0, cold=1, progress=False)
    files = sorted((tmp_path / "inst").glob("i*.json"))
    files[1].write_text("{broken")
    manifest = (tmp_path / "inst" / "manifest.csv").read_text().splitlines()
    manifest.append(manifest[-1].replace(files[-1].name, "../../../etc/hostname").replace(manifest[-1].split(",")[0],
                                                                                          "evil"))
    (tmp_path / "inst" / "manifest.csv").write_text("\n".join(manifest) + "\n")
    done = subprocess.run([sys.executable, "-m", "relaxmpc.cli", "compare", "--instances", str(tmp_path / "inst"),
                           "--out", str(tmp_path / "cmp"), "--methods", "scp-local", "--limit", "4"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "skipped" in done.stderr and len(done.stderr.strip().splitlines()) == 1
    summary = (tmp_path / "cmp" / "summary.md").read_text()
    assert "Skipped (1)" in summary and files[1].name in summary
    assert len(rows(tmp_path / "cmp" / "results.csv")) == 3
    done = subprocess.run([sys.executable, "-m", "relaxmpc.cli", "compare", "--instances", str(tmp_path / "inst"),
                           "--out", str(tmp_path / "cmp2"), "--methods", "scp-local"], capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 2 and "outside" in (tmp_path / "cmp2" / "skipped.csv").read_text()
    assert os.path.exists("/etc/hostname")  # untouched, and never read as an instance
