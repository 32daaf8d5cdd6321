"""The paper's metrics on a logged run (SPEC §5): formation error, convergence time and energy,
and the orientation of the formation in frame R."""

from __future__ import annotations

import math

import numpy as np

from .modelling.formation import Formation


def formation_error(positions: np.ndarray, formation: Formation, targets: np.ndarray | None = None) -> np.ndarray:
    """``e(t) = max_e | ||x_e(t)|| - d*_e(t) |`` for positions of shape (..., N, 2) (metres), on
    the formation's edges; ``targets`` (..., n_edges) are the distances each sample aimed at (a
    time-varying formation; default the formation's own). The closed loop measures the points
    the MPC regulates (``plant.positions``: the robots, or their look-ahead points)."""
    p = np.asarray(positions, dtype=float)
    ii = [e[0] for e in formation.graph.edges]
    jj = [e[1] for e in formation.graph.edges]
    lengths = np.linalg.norm(p[..., jj, :] - p[..., ii, :], axis=-1)
    d = formation.distances if targets is None else np.asarray(targets, dtype=float)
    return np.max(np.abs(lengths - d), axis=-1)


def convergence_index(error: np.ndarray, epsilon: float = 0.05) -> int | None:
    """First sample index after which ``e < epsilon`` for the rest of the run; None if never."""
    above = np.flatnonzero(np.asarray(error) >= epsilon)
    if above.size == 0:
        return 0
    k = int(above[-1]) + 1
    return k if k < len(error) else None


def convergence_energy(effort: np.ndarray, k_conv: int | None) -> float:
    """``sum_{k < k_conv} sum_{i >= 1} effort_i(k)`` (SPEC §5: the applied follower input norms,
    no Te factor); ``effort`` is (K, N) per-robot efforts or (K, N, 2) inputs. A run that never
    converges sums over the whole run."""
    effort = np.asarray(effort, dtype=float)
    if effort.ndim == 3:
        effort = np.linalg.norm(effort, axis=-1)
    stop = len(effort) if k_conv is None else k_conv
    return float(np.sum(effort[:stop, 1:]))


def orientation(positions: np.ndarray, headings: np.ndarray) -> np.ndarray:
    """Angle (rad) of the first follower as seen from the leader, in frame R, per sample."""
    rel = positions[: len(headings), 1, :] - positions[: len(headings), 0, :]
    ang = np.arctan2(rel[:, 1], rel[:, 0]) - headings
    return np.angle(np.exp(1j * ang))


def formation_rotation(positions: np.ndarray, headings: np.ndarray, desired: np.ndarray) -> np.ndarray:
    """Per sample, the angle (rad) of the rotation that best maps the desired formation onto the
    actual positions in frame R (2-D Procrustes on centred points, rotations only): 0 when the
    formation has the desired orientation."""
    K = len(headings)
    c, s = np.cos(headings), np.sin(headings)
    rel = positions[:K] - positions[:K, :1]
    actual = np.stack([c[:, None] * rel[..., 0] + s[:, None] * rel[..., 1],
                       -s[:, None] * rel[..., 0] + c[:, None] * rel[..., 1]], axis=-1)  # frame R
    a = actual - actual.mean(axis=1, keepdims=True)
    d = np.asarray(desired, dtype=float) - np.mean(desired, axis=0)
    cross = np.sum(d[None, :, 0] * a[..., 1] - d[None, :, 1] * a[..., 0], axis=1)
    dot = np.sum(d[None, :, 0] * a[..., 0] + d[None, :, 1] * a[..., 1], axis=1)
    return np.arctan2(cross, dot)


def orientation_error_deg(log, after: int | None = None) -> float:
    """The largest angle (degrees), after convergence (or from sample ``after``), between the
    formation's orientation and the desired one in frame R (Procrustes rotation of the actual
    positions onto the desired ones); over the whole run if it never converges."""
    desired = log.scenario.formation.positions
    if desired is None:
        return math.nan
    k = convergence_index(log.error, log.scenario.epsilon) if after is None else after
    start = 0 if k is None else k
    angles = formation_rotation(log.positions, log.headings, desired)[start:]
    return float(np.degrees(np.max(np.abs(angles)))) if len(angles) else 0.0


def orientation_flips(log, threshold_deg: float = 90.0) -> int:
    """How often the formation's orientation in frame R jumps by more than ``threshold_deg``
    between consecutive samples (a switch between mirror-image or rotated basins)."""
    desired = log.scenario.formation.positions
    if desired is None:
        return 0
    angles = np.unwrap(formation_rotation(log.positions, log.headings, desired))
    return int(np.sum(np.abs(np.diff(np.degrees(angles))) > threshold_deg))


def handedness_flips(positions: np.ndarray, significant: float = 0.1) -> int:
    """How often the formation changes handedness (becomes its mirror image): sign changes of the
    signed area of robots 0, 1, 2, counted only where ``|area|`` exceeds ``significant`` times its
    largest value over the run (collinear moments do not count)."""
    p = np.asarray(positions, dtype=float)
    if p.shape[1] < 3:
        return 0
    a, b = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    area = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    scale = float(np.max(np.abs(area))) if area.size else 0.0
    signs = np.sign(area[np.abs(area) > significant * scale]) if scale > 0 else np.array([])
    return int(np.sum(signs[1:] != signs[:-1]))


def max_input_change(inputs: np.ndarray) -> float:
    """The largest ``||u_i(k) - u_i(k-1)||_2`` over followers and samples (m/s), the first
    sample counted from rest."""
    u = np.asarray(inputs, dtype=float)[:, 1:]
    du = np.diff(np.concatenate([np.zeros_like(u[:1]), u]), axis=0)
    return float(np.max(np.linalg.norm(du, axis=-1))) if du.size else 0.0


def shape_measures(log) -> dict:
    """Table III measurements after convergence: orientation spread, shape, scale and
    position errors."""
    k = convergence_index(log.error, log.scenario.epsilon)
    k = 0 if k is None else k
    f = log.scenario.formation
    ii = [e[0] for e in f.graph.edges]
    jj = [e[1] for e in f.graph.edges]
    p = log.positions[k:]
    ratio = np.linalg.norm(p[:, jj] - p[:, ii], axis=2) / f.distances
    scale = np.mean(ratio, axis=1)
    shape = np.std(ratio / scale[:, None], axis=1)
    ang = np.unwrap(orientation(log.positions, log.headings)[k:])
    R = [np.array([[np.cos(h), -np.sin(h)], [np.sin(h), np.cos(h)]]) for h in log.headings[k:]]
    centroid = np.array([(log.positions[k + j].mean(0) - log.positions[k + j, 0]) @ R[j]
                         for j in range(len(R))])
    return {
        "orientation_range_deg": float(np.degrees(ang.max() - ang.min())) if len(ang) else 0.0,
        "shape_error": float(shape.max()),
        "scale_error": float(np.max(np.abs(scale - 1))),
        "centroid_spread_m": float(np.max(np.linalg.norm(centroid - centroid.mean(0), axis=1))),
    }


def summarize(log) -> dict:
    """Metrics of a :class:`~relaxmpc.sim.SimulationLog` as a flat dict (JSON-friendly)."""
    eps = log.scenario.epsilon
    k_conv = convergence_index(log.error, eps)
    conv_time = math.inf if k_conv is None else float(log.times[k_conv])
    start = 0 if k_conv is None else k_conv
    leader_dist = np.linalg.norm(log.positions[:, 1:, :] - log.positions[:, :1, :], axis=-1)
    solve_times = np.array([r["solve_time"] for r in log.solver])
    statuses = [r["status"] for r in log.solver]
    effort = log.effort if log.effort is not None else log.inputs
    out = {
        "strategy": log.strategy,
        "v_lim": log.scenario.v_lim,
        "steps": len(log.inputs),
        "conv_time_s": conv_time,
        "converged": k_conv is not None,
        "energy": convergence_energy(effort, k_conv),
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
        "solver_exceptions": int(getattr(log, "failures", 0)),
        "first_solver_error": getattr(log, "first_failure", ""),
        "closed_loop_cost": float(sum(r["objective"] for r in log.solver)),
    }
    out.update(distributed_summary(log.solver))
    return out


def distributed_summary(records: list) -> dict:
    """A distributed run's per-sample coordination, summarized (empty for a centralized run):
    mean rounds, messages and bytes per sample, the largest local solve time after the first
    sample (which loads the compiled kernels), and the J gap to the centralized SCP (median, 95th
    percentile, share within 1e-4) when it was measured."""
    d = [r["distributed"] for r in records if "distributed" in r]
    if not d:
        return {}
    gaps = np.array([x["j_gap"] for x in d if "j_gap" in x], dtype=float)
    steady = [x["max_local_solve_s"] for x in d[1:]] or [x["max_local_solve_s"] for x in d]
    out = {"distributed_mean_rounds": float(np.mean([x["rounds"] for x in d])),
           "distributed_messages_per_sample": float(np.mean([x["messages"] for x in d])),
           "distributed_bytes_per_sample": float(np.mean([x["bytes"] for x in d])),
           "distributed_max_local_solve_ms": 1e3 * float(max(steady)),
           "distributed_samples_with_robots_out": int(sum(bool(x["robots_out"]) for x in d))}
    if gaps.size:
        out.update(distributed_j_gap_median=float(np.median(gaps)),
                   distributed_j_gap_p95=float(np.percentile(gaps, 95)),
                   distributed_j_gap_within_1e_4=float(np.mean(np.abs(gaps) <= 1e-4)))
    return out
