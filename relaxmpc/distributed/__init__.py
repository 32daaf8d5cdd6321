"""Distributed distance MPC: each follower solves its own local problem and coordinates with its
neighbours by messages (Jacobi / Gauss–Seidel best responses, or consensus ADMM), in process or
one OS process per robot over Zenoh (docs: distributed.md).

Data flow: :mod:`.local` splits the centralized problem into the robots' problems (with the terms
of :mod:`.terms`); :mod:`.agents` is one robot's side of a scheme; :mod:`.messages` puts its
messages on the wire; :mod:`.transport` (and :mod:`.zenoh_`) carry them; :mod:`.controller` is
the leader's side, called by :func:`relaxmpc.simulate` once per sample.
"""

from .settings import COORDINATIONS, TRANSPORTS, DistributedSettings

__all__ = ["COORDINATIONS", "TRANSPORTS", "DistributedController", "DistributedSettings"]


def __getattr__(name: str):
    # the controller imports the solver stack: loaded on first use, so that reading the settings
    # (the command line's parser does) loads no solver
    if name == "DistributedController":
        from .controller import DistributedController

        globals()[name] = DistributedController
        return DistributedController
    raise AttributeError(f"module 'relaxmpc.distributed' has no attribute {name!r}")
