"""Sweeps: local pool and Dask cluster give identical results; resumable; config validation."""

import pytest

import relaxmpc as rm
from relaxmpc.studies.sweep import load_config, read_results, run_sweep
from relaxmpc.studies.sweep_report import paired_claims, report

TIMING = {"wall_s", "mean_solve_ms", "p95_solve_ms"}

CONFIG = """
name = "tiny"
seed = 7
repetitions = 2
duration = 0.6
[grid]
n_robots = [3, 4]
v_lim = [2.3, 5.0]
strategy = ["distance", "centroid"]
[random]
initial_offset = 0.5
"""


def untimed(rows):
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


@pytest.fixture
def config(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(CONFIG)
    return load_config(path)


@pytest.mark.slow
def test_local_pool_and_dask_cluster_give_identical_results(config, tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    serial = run_sweep(config, tmp_path / "serial", workers=1, progress=False)
    pool = run_sweep(config, tmp_path / "pool", workers=2, progress=False)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        with distributed.Client(cluster) as client:
            dask = run_sweep(config, tmp_path / "dask", client=client, progress=False)
    assert len(serial) == 16
    assert untimed(serial) == untimed(pool) == untimed(dask)


@pytest.mark.slow
def test_sweep_resumes_and_skips_done_cases(config, tmp_path):
    out = tmp_path / "out"
    first = run_sweep(config, out, workers=1, progress=False)
    kept = first[:5]
    header = ",".join(first[0].keys())
    (out / "results.csv").write_text(header + "\n" + "\n".join(",".join(r.values()) for r in kept) + "\n")
    again = run_sweep(config, out, workers=1, progress=False)
    assert untimed(again) == untimed(first)
    assert [r["case"] for r in again] == [r["case"] for r in first]  # case order, no duplicates
    # report: tables and figures, and the paired claims computed from the rows
    text = report(out)
    assert "Sweep report (16 cases)" in text
    for name in ("conv_time.png", "energy.png", "solve_time.png", "success.png", "summary.csv"):
        assert (out / name).exists()
    claims = {(c["n_robots"], c["v_lim"]): c for c in paired_claims(read_results(out))}
    assert claims[(3, 5.0)]["pairs"] == 2


@pytest.mark.parametrize("text, field", [
    ("[grid]\nn_robots = [2]\n", "grid.n_robots"),
    ("[grid]\nspeed = [1]\n", "grid.speed"),
    ("[grid]\nstrategy = ['fast']\n", "grid.strategy"),
    ("repetitions = 0\n[grid]\nn_robots = [3]\n", "repetitions"),
    ("name = 'x'\n", "grid"),
    ("[grid\n", "config"),
])
def test_bad_config_names_the_key(tmp_path, text, field):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(rm.InvalidInputError) as err:
        load_config(path)
    assert err.value.field == field
