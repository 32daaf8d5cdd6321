"""The Zenoh transport: three follower processes on loopback give the in-process closed loop, and
a robot whose process is killed mid-run is held by its neighbours, restarted and rejoins."""

from __future__ import annotations

import time

import numpy as np
import pytest

import relaxmpc as rm
from relaxmpc.distributed import DistributedController, DistributedSettings

pytest.importorskip("zenoh")


def scenario(duration: float):
    """A square of four robots (three followers, each seeing the two others), the paper's path."""
    return rm.paper_scenario(5.0).with_(
        formation=rm.Formation.regular_polygon(4, side=1.5), name="square",
        initial_positions=np.array([[0.0, 1.0], [-1.5, 1.0], [1.5, 1.0], [-3.0, 1.0]]),
        duration=duration, strategy="distributed-distance")


@pytest.mark.slow
def test_three_robot_processes_give_the_in_process_closed_loop():
    settings = dict(coordination="gauss-seidel", rounds=3, measure_gap=False)
    local = rm.simulate(scenario(0.4).with_(distributed=settings))
    remote = rm.simulate(scenario(0.4).with_(distributed=dict(settings, transport="zenoh")))
    assert np.max(np.abs(remote.positions - local.positions)) < 1e-9
    a = [r["distributed"] for r in local.solver]
    b = [r["distributed"] for r in remote.solver]
    assert [(x["messages"], x["bytes"], x["rounds"]) for x in a] == [(x["messages"], x["bytes"], x["rounds"])
                                                                     for x in b]
    assert all(not x["robots_out"] and not x["events"] for x in b)
    assert len(remote.scenario.initial_positions) - 1 == 3  # three follower processes


class KillOnce:
    """A distributed controller whose robot 2's process is killed at sample 3; from sample 5 on, the
    loop paces itself until the restarted process has rejoined (a real-time loop would simply go on)."""

    def __init__(self):
        self.inner = DistributedController(DistributedSettings(coordination="jacobi", rounds=2, transport="zenoh",
                                                               measure_gap=False, timeout_s=2.0))

    def reset(self, scenario=None):
        self.inner.reset(scenario)

    def close(self):
        self.inner.close()

    def __call__(self, problem, context):
        if context.k == 3:
            self.inner.fleet.kill(2)
        if context.k == 6:
            deadline = time.monotonic() + 60
            while 2 not in self.inner.fleet.ready and time.monotonic() < deadline:
                self.inner.fleet._collect_hellos({2}, 0.2)
        return self.inner(problem, context)


@pytest.mark.slow
def test_a_killed_robot_is_held_restarted_and_rejoins():
    log = rm.simulate(scenario(0.45), controller=KillOnce())
    records = [r["distributed"] for r in log.solver]
    assert records[2]["robots_out"] == []
    assert 2 in records[3]["robots_out"]
    events = " ".join(e for r in records[3:6] for e in r["events"])
    assert "robot 2's process ended" in events and "started again" in events
    assert "missed robot 2 (out)" in events  # its neighbours say they hold its last plan
    assert records[-1]["robots_out"] == []  # back after its restart
    assert np.all(np.isfinite(log.positions))
    assert all(r["status"] == "max_iterations" for r in log.solver)  # fixed rounds: never claimed optimal
