"""One follower's controller as its own OS process on Zenoh:
``python -m relaxmpc.distributed.robot --robot I --run RUN --connect ENDPOINT --config JSON``.

The process runs the same :class:`~relaxmpc.distributed.agents.FollowerAgent` as the in-process
transport. It listens on ``relaxmpc/<run>/cmd/<I>`` for the leader's commands (``begin`` a sample,
``act`` in a phase, ``finish``, ``close``) and on ``relaxmpc/<run>/inbox/<I>`` for its neighbours'
messages, sends its own messages straight to its neighbours' inboxes and answers the leader on
``relaxmpc/<run>/report/<I>``. Before it acts it takes the messages the leader lists as sent to
it in the phases before, in the order the in-process transport delivers them, so both transports
give the same closed loop; a listed message that does not come within ``timeout_s`` is logged as
missed and the robot holds the last one it has. The process ends on ``close``, when its leader
process is gone, or on a signal.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import sys
import threading
import time

import numpy as np

from .agents import FollowerAgent, SampleData
from .local import Decomposition
from .messages import MAX_MESSAGE_BYTES, Message
from .settings import DistributedSettings
from .transport import Link

PARENT_POLL_S = 1.0


def read_json(payload: bytes, what: str) -> dict:
    """A JSON object from the wire (bounded; never code)."""
    if len(payload) > MAX_MESSAGE_BYTES:
        raise ValueError(f"{what}: {len(payload)} bytes is over the limit")
    data = json.loads(payload)
    if not isinstance(data, dict):
        raise ValueError(f"{what}: not a JSON object")
    return data


def sample_from(command: dict) -> SampleData:
    """The leader's ``begin`` command as the agent's :class:`SampleData`."""
    from ..instances import problem_from_dict

    problem = problem_from_dict(command["problem"])
    return SampleData(int(command["k"]), float(command["heading"]), np.asarray(command["leader_world"], float),
                      problem)


class RobotNode:
    """Follower ``robot``'s process: its agent, its Zenoh session and its inbox."""

    def __init__(self, robot: int, run: str, session, settings: DistributedSettings, parts: Decomposition):
        self.robot, self.run, self.session = robot, run, session
        self.settings, self.parts = settings, parts
        self.agent = FollowerAgent(robot, settings, parts)
        self.link = Link(settings.loss_probability, settings.seed)
        self.commands: queue.Queue = queue.Queue()
        self.arrived: dict = {}  # (sender, k, round, phase) -> Message
        self.lock = threading.Condition()
        prefix = f"relaxmpc/{run}"
        self.report_pub = session.declare_publisher(f"{prefix}/report/{robot}")
        self.inbox_pubs = {j: session.declare_publisher(f"{prefix}/inbox/{j}") for j in parts.followers_of(robot)}
        self.subs = [session.declare_subscriber(f"{prefix}/cmd/{robot}", self._on_command),
                     session.declare_subscriber(f"{prefix}/inbox/{robot}", self._on_message)]

    # zenoh's threads: only queue what arrives
    def _on_command(self, sample) -> None:
        self.commands.put(sample.payload.to_bytes())

    def _on_message(self, sample) -> None:
        try:
            m = Message.decode(sample.payload.to_bytes())
        except Exception:  # a malformed message is dropped (and then missed by its recipient)
            return
        with self.lock:
            self.arrived[(m.sender, m.sample, m.round, m.phase)] = m
            self.lock.notify_all()

    def wait_ready(self, timeout: float) -> None:
        """Until each neighbour's inbox is subscribed (its publisher matches), at most ``timeout`` s."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if all(p.matching_status.matching for p in self.inbox_pubs.values()):
                return
            time.sleep(0.01)

    def _take(self, deliveries: list) -> None:
        """Apply the listed deliveries in order: receive a sent message, log a lost or missing one."""
        for sender, k, round_, phase, status in deliveries:
            if status != "sent":
                self.agent.missed(int(sender), phase, int(round_), status)
                continue
            key = (int(sender), int(k), int(round_), phase)
            deadline = time.monotonic() + self.settings.timeout_s
            with self.lock:
                while key not in self.arrived and time.monotonic() < deadline:
                    self.lock.wait(max(deadline - time.monotonic(), 0.0))
                m = self.arrived.pop(key, None)
            if m is None:
                self.agent.missed(int(sender), phase, int(round_), "timeout")
            else:
                self.agent.receive(m)

    def _send(self, message: Message) -> tuple:
        count = size = 0
        for j, pub in self.inbox_pubs.items():
            if self.link.lost(message.sample, message.round, message.phase, message.sender, j):
                continue
            payload = message.for_recipient(j).encode()
            pub.put(payload)
            count, size = count + 1, size + len(payload)
        return count, size

    def _report(self, **fields) -> None:
        self.report_pub.put(json.dumps({"robot": self.robot, **fields}).encode())

    def handle(self, command: dict) -> bool:
        """Carry out one command; False when the process should end."""
        op, seq = command.get("op"), command.get("seq")
        if op == "close":
            return False
        if op == "begin":
            with self.lock:  # what is older than this sample can no longer be listed
                k = int(command["k"])
                self.arrived = {key: m for key, m in self.arrived.items() if key[1] >= k - 1}
            self.agent.begin(sample_from(command))
            self._report(op=op, seq=seq)
        elif op == "act":
            self._take(command["deliver"])
            message = self.agent.act(command["phase"], int(command["round"]), command.get("penalty"))
            count, size = self._send(message)
            a = self.agent
            self._report(op=op, seq=seq, residual=a.residual, primal=a.primal, dual=a.dual, messages=count,
                         bytes=size)
        elif op == "finish":
            self._take(command["deliver"])
            plan = self.agent.finish()
            self._report(op=op, seq=seq, plan=np.asarray(plan).tolist(), solve_times=self.agent.solve_times,
                         events=self.agent.events)
        return True

    def serve(self) -> None:
        """Handle commands until ``close`` or until the leader's process is gone."""
        parent = os.getppid()
        while True:
            try:
                payload = self.commands.get(timeout=PARENT_POLL_S)
            except queue.Empty:
                if os.getppid() != parent:
                    return
                continue
            try:
                if not self.handle(read_json(payload, "command")):
                    return
            except Exception as exc:  # report and go on: the leader counts this robot out for the phase
                print(f"robot {self.robot}: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)

    def close(self) -> None:
        """Undeclare the robot's subscriptions."""
        for sub in self.subs:
            sub.undeclare()


def main(argv: list[str] | None = None) -> int:
    """The robot process's entry point (see the module docstring)."""
    parser = argparse.ArgumentParser(prog="python -m relaxmpc.distributed.robot", description=__doc__.split("\n")[0])
    parser.add_argument("--robot", type=int, required=True)
    parser.add_argument("--run", required=True)
    parser.add_argument("--connect", required=True, help="the leader's Zenoh endpoint, e.g. tcp/127.0.0.1:7447")
    parser.add_argument("--config", required=True, help="JSON: settings and graph")
    args = parser.parse_args(argv)
    from .zenoh_ import open_session

    config = read_json(args.config.encode(), "--config")
    settings = DistributedSettings.from_dict(config["settings"])
    g = config["graph"]
    parts = Decomposition(int(g["n_robots"]), tuple(tuple(e) for e in g["edges"]), tuple(g["distances"]))
    session = open_session(connect=args.connect)
    node = RobotNode(args.robot, args.run, session, settings, parts)
    try:
        node.wait_ready(timeout=10.0)
        session.put(f"relaxmpc/{args.run}/hello/{args.robot}", json.dumps({"robot": args.robot,
                                                                           "pid": os.getpid()}).encode())
        node.serve()
    except KeyboardInterrupt:
        pass
    finally:
        node.close()
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
