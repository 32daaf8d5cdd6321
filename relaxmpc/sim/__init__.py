"""Closed-loop simulation of the leader-follower fleet (SPEC §4)."""

from .leader import LeaderTracker, SinePath
from .loop import Scenario, SimulationLog, paper_scenario, simulate
from .plant import saturate

__all__ = ["LeaderTracker", "Scenario", "SimulationLog", "SinePath", "paper_scenario", "saturate",
           "simulate"]
