"""Closed-loop simulation of the leader-follower fleet (SPEC §4), with hooks for the plant, the
estimator, the leader's prediction, the path and the problem builder."""

from .estimators import ESTIMATORS, DelayedMeasurement, DriftEstimator, Estimate, Estimator, PerfectMeasurement
from .leader import BiasedLeaderPredictor, LeaderTracker
from .loop import SimulationLog, initial_problem, mpc_problem, rotation, simulate
from .paths import PATHS, CirclePath, Path, PolylinePath, SinePath, StraightPath
from .plant import (
    PLANTS,
    ConstantDrift,
    LookaheadUnicyclePlant,
    LossyChannel,
    ModelPlant,
    Plant,
    SingleIntegratorPlant,
    UnicyclePlant,
    saturate,
)
from .scenario import Scenario, load_scenario, paper_scenario, scenario_from_dict
from .strategies import STRATEGIES, MPCContext, absolute_problem, centroid_problem, distance_problem

__all__ = ["BiasedLeaderPredictor", "CirclePath", "ConstantDrift", "DelayedMeasurement", "DriftEstimator",
           "ESTIMATORS", "Estimate", "Estimator", "LeaderTracker", "LookaheadUnicyclePlant", "LossyChannel",
           "MPCContext", "ModelPlant", "PATHS", "PLANTS", "Path", "PerfectMeasurement", "Plant", "PolylinePath",
           "STRATEGIES", "absolute_problem", "centroid_problem", "distance_problem",
           "Scenario", "SimulationLog", "SingleIntegratorPlant", "SinePath", "StraightPath", "UnicyclePlant",
           "initial_problem", "load_scenario", "mpc_problem", "paper_scenario", "rotation", "saturate",
           "scenario_from_dict", "simulate"]
