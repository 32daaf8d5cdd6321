"""The paper's metrics on a logged run (SPEC §5): formation error, convergence time and energy."""

from __future__ import annotations

import math

import numpy as np

from .formation import Formation


def formation_error(positions: np.ndarray, formation: Formation) -> np.ndarray:
    """``e(t) = max_e | ||x_e(t)|| - d*_e |`` for positions of shape (..., N, 2) (metres)."""
    p = np.asarray(positions, dtype=float)
    ii = [e[0] for e in formation.graph.edges]
    jj = [e[1] for e in formation.graph.edges]
    lengths = np.linalg.norm(p[..., jj, :] - p[..., ii, :], axis=-1)
    return np.max(np.abs(lengths - formation.distances), axis=-1)


def convergence_index(error: np.ndarray, epsilon: float = 0.05) -> int | None:
    """First sample index after which ``e < epsilon`` for the rest of the run; None if never."""
    above = np.flatnonzero(np.asarray(error) >= epsilon)
    if above.size == 0:
        return 0
    k = int(above[-1]) + 1
    return k if k < len(error) else None


def convergence_energy(inputs: np.ndarray, k_conv: int | None) -> float:
    """``sum_{k < k_conv} sum_{i >= 1} ||u_i(k)||`` over applied follower inputs (SPEC §5, no Te
    factor). A run that never converges sums over the whole run."""
    stop = len(inputs) if k_conv is None else k_conv
    return float(np.sum(np.linalg.norm(inputs[:stop, 1:, :], axis=-1)))


def orientation(positions: np.ndarray, headings: np.ndarray) -> np.ndarray:
    """Angle (rad) of the first follower as seen from the leader, in frame R, per sample."""
    rel = positions[: len(headings), 1, :] - positions[: len(headings), 0, :]
    ang = np.arctan2(rel[:, 1], rel[:, 0]) - headings
    return np.angle(np.exp(1j * ang))


def summarize(log) -> dict:
    """Metrics of a :class:`~relaxmpc.sim.SimulationLog` as a flat dict (JSON-friendly)."""
    eps = log.scenario.epsilon
    k_conv = convergence_index(log.error, eps)
    conv_time = math.inf if k_conv is None else float(log.times[k_conv])
    start = 0 if k_conv is None else k_conv
    leader_dist = np.linalg.norm(log.positions[:, 1:, :] - log.positions[:, :1, :], axis=-1)
    solve_times = np.array([r["solve_time"] for r in log.solver])
    statuses = [r["status"] for r in log.solver]
    return {
        "strategy": log.strategy,
        "v_lim": log.scenario.v_lim,
        "steps": len(log.inputs),
        "conv_time_s": conv_time,
        "converged": k_conv is not None,
        "energy": convergence_energy(log.inputs, k_conv),
        "final_error_m": float(log.error[-1]),
        "max_error_after_conv_m": float(np.max(log.error[start:])),
        "max_leader_distance_m": float(np.max(leader_dist[start:])),
        "mean_solve_time_s": float(np.mean(solve_times)),
        "median_solve_time_s": float(np.median(solve_times)),
        "p95_solve_time_s": float(np.percentile(solve_times, 95)),
        "mean_iterations": float(np.mean([r["iterations"] for r in log.solver])),
        "mean_qp_iterations": float(np.mean([r["qp_iterations"] for r in log.solver])),
        "optimal_fraction": statuses.count("optimal") / len(statuses),
        "fallbacks": int(sum(r["fallback"] for r in log.solver)),
    }
