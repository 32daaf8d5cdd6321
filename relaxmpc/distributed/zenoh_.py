"""The middleware transport: each follower's controller in its own OS process, on Zenoh.

Zenoh (``eclipse-zenoh``) is a pip wheel with no daemon to install: the leader's process opens a
Zenoh session that listens on a loopback TCP endpoint, starts one
``python -m relaxmpc.distributed.robot`` process per follower (peer mode, connected to it) and
drives the rounds with commands on ``relaxmpc/<run>/cmd/<i>``. The robots send their messages
straight to their neighbours' inboxes ``relaxmpc/<run>/inbox/<j>`` and answer on
``relaxmpc/<run>/report/<i>``. Robot-to-robot messages pass through the same
:class:`~relaxmpc.distributed.transport.Link` as in-process (seeded losses, the receiver's delay
line), and each command lists the messages its robot must take first, so a lossless synchronous
run equals the in-process one.

A robot that does not answer within ``timeout_s`` is *out* for the rest of the sample: the leader
applies its warm start (its last plan, shifted), its neighbours log that they hold its last
message. A robot process that has died is started again at the next sample and rejoins once it
has said hello; the log records the outage.
"""

from __future__ import annotations

import json
import os
import queue
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np

from ..errors import SolverNotFoundError, UnsupportedProblemError
from .agents import FollowerAgent, SampleData
from .local import Decomposition
from .settings import DistributedSettings
from .transport import Link, Traffic

START_TIMEOUT_S = 120.0
"""How long the leader waits for the robot processes' first hello (imports and compiled kernels)."""


def _zenoh():
    try:
        import zenoh
    except ImportError:
        raise SolverNotFoundError("transport 'zenoh' needs the eclipse-zenoh package: "
                                  "pip install 'relaxmpc[zenoh]'") from None
    return zenoh


def open_session(listen: str | None = None, connect: str | None = None):
    """A Zenoh peer session on loopback endpoints, multicast scouting off (no traffic leaves
    the machine unless the endpoints say so)."""
    zenoh = _zenoh()
    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        config.insert_json5("listen/endpoints", json.dumps([listen]))
    if connect:
        config.insert_json5("connect/endpoints", json.dumps([connect]))
    return zenoh.open(config)


def free_endpoint(host: str = "127.0.0.1") -> str:
    """A TCP endpoint on a port the system says is free now."""
    with socket.socket() as s:
        s.bind((host, 0))
        return f"tcp/{host}:{s.getsockname()[1]}"


class ZenohFleet:
    """The followers as OS processes reached over Zenoh (the :class:`~relaxmpc.distributed.transport.Fleet`
    protocol).

    Parameters
    ----------
    settings : DistributedSettings
    parts : Decomposition
    endpoint : str, optional
        Where the leader's session listens (default: a free loopback TCP port);
        ``tcp/0.0.0.0:7447`` accepts robots on other machines.
    run : str, optional
        The run's name in the key expressions (default: random).
    spawn : bool
        Start the robot processes on this machine (and again when one dies); with False the robots
        are started elsewhere (``python -m relaxmpc.distributed.robot --run RUN --connect ENDPOINT
        --config ...``, see :meth:`robot_config`) and the fleet waits for their hellos.
    """

    def __init__(self, settings: DistributedSettings, parts: Decomposition, endpoint: str | None = None,
                 run: str | None = None, spawn: bool = True):
        self.settings, self.parts = settings, parts
        self.link = Link(settings.loss_probability, settings.seed)
        self.run = run or uuid.uuid4().hex[:12]
        self.spawn = spawn
        self.endpoint = endpoint or free_endpoint()
        self.session = open_session(listen=self.endpoint)
        self.reports: queue.Queue = queue.Queue()
        prefix = f"relaxmpc/{self.run}"
        self.prefix = prefix
        self.subs = [self.session.declare_subscriber(f"{prefix}/report/*", self._on_report),
                     self.session.declare_subscriber(f"{prefix}/hello/*", self._on_hello)]
        self.cmd = {i: self.session.declare_publisher(f"{prefix}/cmd/{i}") for i in range(1, parts.n_robots)}
        self.logs = Path(tempfile.mkdtemp(prefix="relaxmpc-robots-"))
        self.processes: dict = {}
        self.ready: set = set()
        self.hellos: queue.Queue = queue.Queue()
        self.traffic = Traffic()
        self.seq = 0
        self.undelivered: dict = {i: [] for i in range(1, parts.n_robots)}
        self.active: set = set()
        self.started = False
        self.restarts = 0

    # ------------------------------------------------------------------ processes
    def _on_report(self, sample) -> None:
        try:
            self.reports.put(json.loads(sample.payload.to_bytes()))
        except ValueError:
            pass

    def _on_hello(self, sample) -> None:
        try:
            self.hellos.put(int(json.loads(sample.payload.to_bytes())["robot"]))
        except (ValueError, KeyError, TypeError):
            pass

    def robot_config(self) -> str:
        """The ``--config`` JSON a robot process of this fleet is started with."""
        return json.dumps({"settings": self.settings.to_dict(),
                           "graph": {"n_robots": self.parts.n_robots, "edges": [list(e) for e in self.parts.edges],
                                     "distances": list(self.parts.distances)}})

    def _spawn(self, i: int) -> None:
        config = self.robot_config()
        log = open(self.logs / f"robot{i}.log", "ab")
        self.processes[i] = subprocess.Popen(
            [sys.executable, "-m", "relaxmpc.distributed.robot", "--robot", str(i), "--run", self.run,
             "--connect", self.endpoint, "--config", config],
            stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ))
        log.close()
        self.ready.discard(i)

    def _collect_hellos(self, wait_for: set, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while True:
            try:
                self.ready.add(self.hellos.get(timeout=max(0.0, min(0.05, deadline - time.monotonic()))))
            except queue.Empty:
                pass
            if wait_for <= self.ready or time.monotonic() >= deadline:
                return

    def _start(self, data: SampleData) -> None:
        # the local problems' compiled kernels, once in this process: the robots then load them from the cache
        warm = FollowerAgent(1, self.settings, self.parts)
        warm.begin(data)
        warm.act("share" if self.settings.coordination == "admm" else "plan", 0)
        for i in range(1, self.parts.n_robots):
            if self.spawn:
                self._spawn(i)
        everyone = set(range(1, self.parts.n_robots))
        self._collect_hellos(everyone, START_TIMEOUT_S)
        missing = everyone - self.ready
        if missing:
            self.close()
            raise RuntimeError(f"robot processes {sorted(missing)} did not start within {START_TIMEOUT_S:.0f} s "
                               f"(their logs: {self.logs})")
        self.started = True
        if not self.spawn:  # robots started elsewhere: known by their hellos
            self.processes = {}

    def kill(self, robot: int) -> None:
        """Kill robot ``robot``'s process (an outage, for tests and studies)."""
        p = self.processes.get(robot)
        if p is not None and p.poll() is None:
            p.kill()
            p.wait(timeout=10)

    # ------------------------------------------------------------------ the Fleet protocol
    def _command(self, robots, fields: dict) -> int:
        self.seq += 1
        for i in robots:
            body = dict(fields, seq=self.seq)
            if "deliver" in fields:
                body["deliver"], self.undelivered[i] = self.undelivered[i], []
            self.cmd[i].put(json.dumps(body).encode())
        return self.seq

    def _await(self, robots, seq: int, what: str) -> dict:
        """The robots' reports to command ``seq``; a robot silent for ``timeout_s`` is out."""
        waiting, got = set(robots), {}
        deadline = time.monotonic() + self.settings.timeout_s
        while waiting:
            try:
                report = self.reports.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                break
            i = report.get("robot")
            if report.get("seq") == seq and i in waiting:
                waiting.discard(i)
                got[i] = report
        for i in sorted(waiting):
            self._out(i, f"no answer to {what} within {self.settings.timeout_s:g} s")
        return got

    def _out(self, i: int, why: str) -> None:
        self.active.discard(i)
        self.traffic.out.add(i)
        self.traffic.events.append(f"k={self.k}: robot {i} out ({why}); its neighbours hold its last plan")

    def begin(self, data: SampleData) -> None:
        """Broadcast the sample (its problem as a relaxmpc-instance/1 table); restart dead robots."""
        from ..instances import problem_to_dict

        try:
            problem = problem_to_dict(data.problem)
        except Exception:
            raise UnsupportedProblemError("transport 'zenoh'", [
                "a problem outside the relaxmpc-instance/1 format (extra terms, models or drift): the robot "
                "processes receive each sample's problem in that format; use transport 'inproc'"]) from None
        self.k, self.traffic = data.k, Traffic()
        if not self.started:
            self._start(data)
        for i, p in self.processes.items():  # a dead robot is started again; it rejoins after its hello
            if p.poll() is not None:
                self.traffic.events.append(f"k={data.k}: robot {i}'s process ended (code {p.returncode}); "
                                           "started again")
                self.restarts += 1
                self._spawn(i)
        self._collect_hellos(set(), 0.0)
        self.undelivered = {i: [] for i in self.undelivered}
        self.active = set()
        candidates = sorted(self.ready)
        for i in sorted(set(self.undelivered) - self.ready):
            self._out(i, "not running")
        seq = self._command(candidates, {"op": "begin", "k": data.k, "heading": data.heading,
                                         "leader_world": np.asarray(data.leader_world).tolist(), "problem": problem})
        self.active = set(candidates)
        self._await(candidates, seq, "begin")

    def phase(self, phase: str, robots: tuple, round_: int, penalty: float | None = None) -> dict:
        """Command the active robots of ``robots`` to act; collect their reports, list their messages."""
        acting = [i for i in robots if i in self.active]
        seq = self._command(acting, {"op": "act", "phase": phase, "round": round_, "penalty": penalty,
                                     "deliver": True})
        reports = self._await(acting, seq, f"{phase} round {round_}")
        out = {}
        for i in robots:  # in the order the in-process transport delivers
            r = reports.get(i)
            self._deliveries(i, phase, round_, None if r is not None else "out")
            if r is not None:
                self.traffic.messages += int(r["messages"])
                self.traffic.bytes += int(r["bytes"])
                out[i] = (float(r["residual"]), float(r["primal"]), float(r["dual"]))
        return out

    def _deliveries(self, sender: int, phase: str, round_: int, status: str | None) -> None:
        """List robot ``sender``'s message of this phase for each neighbour (sent, lost or out)."""
        for j in self.parts.followers_of(sender):
            s = status or ("lost" if self.link.lost(self.k, round_, phase, sender, j) else "sent")
            self.undelivered[j].append([sender, self.k, round_, phase, s])

    def finish(self) -> dict:
        """The answering robots' plans, solve times and events."""
        acting = sorted(self.active)
        seq = self._command(acting, {"op": "finish", "deliver": True})
        reports = self._await(acting, seq, "finish")
        plans = {}
        for i in acting:
            r = reports.get(i)
            if r is None:
                continue
            plans[i] = np.asarray(r["plan"], dtype=float)
            self.traffic.solve_times.extend(float(t) for t in r["solve_times"])
            self.traffic.events.extend(str(e) for e in r["events"])
        return plans

    def close(self) -> None:
        """Tell the robots to stop, then end their processes and the session."""
        if self.session is None:
            return
        try:
            for pub in self.cmd.values():
                pub.put(json.dumps({"op": "close"}).encode())
        except Exception:
            pass
        deadline = time.monotonic() + 5.0
        for p in self.processes.values():
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)
        for sub in self.subs:
            sub.undeclare()
        self.session.close()
        self.session = None
