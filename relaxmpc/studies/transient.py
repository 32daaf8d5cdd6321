"""The transient-state family: the hard MPC problems a closed loop meets on the way into formation,
for large fleets, and the benchmark on them.

Formations: grids (rows of robots 1.5 m apart, :meth:`~relaxmpc.Graph.grid_rigid`) and
random rigid ones (robots at least 1.2 m apart in a disc, each joined to its two nearest earlier
robots: a Henneberg construction). States: positions perturbed by 0.15-0.5 m (random directions),
previous inputs the leader's velocity perturbed by up to 0.2 m/s, and a turning leader whose heading
sweeps 0.3 rad over the horizon. Every solver starts from the same point (the previous inputs
held). Sizes N = 3, 5, 10, 20, 50, 100, 200.
"""

from __future__ import annotations

import math
import platform
import time

import numpy as np

from ..modelling.formation import Formation
from ..modelling.problems import DistanceMPC

SIZES = (3, 5, 10, 20, 50, 100, 200)
SPACING = 1.5


def grid_formation(n_robots: int, spacing: float = SPACING) -> Formation:
    """Robots in rows of ``ceil(sqrt(N))``, ``spacing`` metres apart (row-major, the leader at a
    corner), on a minimally rigid graph with no degenerate triangle."""
    cols = max(2, math.ceil(math.sqrt(n_robots)))
    index = [(r, c) for r in range(math.ceil(n_robots / cols)) for c in range(cols)][:n_robots]
    positions = np.array([[spacing * c, spacing * r] for r, c in index], dtype=float)
    number = {rc: k for k, rc in enumerate(index)}
    edges: list[tuple[int, int]] = []
    ladder = [number[(r, c)] for c in range(cols) for r in (0, 1) if (r, c) in number]
    for k in range(1, len(ladder)):
        for prev in ladder[max(0, k - 2):k]:
            edges.append((min(prev, ladder[k]), max(prev, ladder[k])))
    for r, c in index:
        if r < 2:
            continue
        others = [(r - 1, c), (r, c - 1) if c > 0 else (r - 1, c + 1)]
        v = number[(r, c)]
        edges += [(min(number[o], v), max(number[o], v)) for o in others]
    return Formation.from_positions(positions, edges)


def random_rigid_formation(n_robots: int, seed: int, separation: float = 1.2) -> Formation:
    """Robots drawn in a disc (at least ``separation`` apart, the leader at the centre), each joined
    to its two nearest earlier robots that are not on a line with it (Henneberg type I)."""
    rng = np.random.default_rng(seed)
    radius = separation * math.sqrt(n_robots)
    points = [np.zeros(2)]
    while len(points) < n_robots:
        q = rng.uniform(-radius, radius, 2)
        if np.hypot(*q) <= radius and min(np.hypot(*(q - p)) for p in points) >= separation:
            points.append(q)
    P = np.array(points)
    order = np.argsort(np.hypot(P[:, 0], P[:, 1]), kind="stable")
    P = P[order]
    edges = [(0, 1)]
    for v in range(2, n_robots):
        near = np.argsort(np.hypot(*(P[:v] - P[v]).T))
        a = int(near[0])
        for b in near[1:]:
            u, w = P[a] - P[v], P[int(b)] - P[v]
            if abs(u[0] * w[1] - u[1] * w[0]) > 0.2 * np.hypot(*u) * np.hypot(*w):  # > ~11.5 degrees apart
                edges += [(a, v), (int(b), v)]
                break
        else:  # pragma: no cover - a disc of separated points always has a non-collinear pair
            edges += [(a, v), (int(near[1]), v)]
    return Formation.from_positions(P, [(min(e), max(e)) for e in edges])


def transient_problem(formation: Formation, seed: int, v_lim: float = 5.0, prediction_horizon: int = 20,
                      control_horizon: int = 4, aligned: bool = True) -> DistanceMPC:
    """A transient state of ``formation``: positions perturbed by 0.15-0.5 m, previous inputs the
    leader's velocity perturbed by up to 0.2 m/s, a leader turning by 0.3 rad over the horizon."""
    rng = np.random.default_rng(seed)
    N = formation.graph.n_robots
    heading = rng.uniform(-np.pi, np.pi)
    offsets = rng.uniform(0.15, 0.5, N)[:, None] * _unit(rng.uniform(-np.pi, np.pi, N))
    drawn = heading if aligned else rng.uniform(-np.pi, np.pi)  # the formation turned with the leader, or not
    positions = formation.positions @ _rotation(drawn).T + offsets
    positions -= positions[0]
    leader_velocity = 2.0 * _unit(np.array([heading]))[0]
    previous = leader_velocity + rng.uniform(0.0, 0.2, N)[:, None] * _unit(rng.uniform(-np.pi, np.pi, N))
    turn = heading + 0.3 * np.arange(prediction_horizon) / max(1, prediction_horizon - 1) * rng.choice([-1.0, 1.0])
    leader = 2.0 * _unit(turn)
    return DistanceMPC.from_formation(formation, positions=positions, previous_inputs=previous, leader_inputs=leader,
                                      prediction_horizon=prediction_horizon, control_horizon=control_horizon,
                                      v_lim=v_lim)


def _unit(angles: np.ndarray) -> np.ndarray:
    return np.column_stack([np.cos(angles), np.sin(angles)])


def _rotation(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])


def transient_instances(sizes=SIZES, seed: int = 0, per_size: int | None = None, aligned: bool | None = None,
                        prediction_horizon: int = 20, control_horizon: int = 4):
    """Yield ``(metadata, problem)``: for each size, ``per_size`` states (default 8 up to N = 50,
    4 beyond) alternating grid and random rigid formations; the formation turned with the leader
    (``aligned``) for half of them and at a random angle to it for the other half (``aligned``
    True or False: all one kind)."""
    for n in sizes:
        count = per_size or (8 if n <= 50 else 4)
        for k in range(count):
            kind = "grid" if k % 2 == 0 else "random"
            turned = aligned if aligned is not None else (k // 2) % 2 == 0
            formation = grid_formation(n) if kind == "grid" else random_rigid_formation(n, seed + 1000 * n + k)
            problem = transient_problem(formation, seed + 7919 * n + k, aligned=turned,
                                        prediction_horizon=prediction_horizon, control_horizon=control_horizon)
            yield ({"source": "transient", "n_robots": n, "scenario": f"{kind}-{'aligned' if turned else 'rotated'}",
                    "v_lim": 5.0, "strategy": "", "sample": k, "seed": seed}, problem)


# ---------------------------------------------------------------------------- the benchmark
NO_WORSE = 1e-6  # J counts as no worse than IPOPT's when below J_ipopt (1 + NO_WORSE)


def _best_time(call, repeats: int) -> tuple[float, object]:
    out = call()
    best = math.inf
    for _ in range(repeats):
        started = time.perf_counter()
        out = call()
        best = min(best, time.perf_counter() - started)
    return best, out


def _entries(problem, have_casadi: bool, fatrop: bool, extra) -> list:
    """(name, label, call) for one state: single-start SCP, IPOPT raw and through the wrapper,
    FATROP staged, plus ``extra`` method entries."""
    import relaxmpc as rm

    from ..solvers import ipopt

    entries = [("scp-local", "single-start SCP (scp-local)", lambda: rm.solve(problem, method="scp-local"))]
    if have_casadi:
        raw = ipopt.raw_call(problem, problem.default_guess().reshape(-1), tol=1e-8)
        entries += [("ipopt-raw", "IPOPT, raw CasADi call", raw),
                    ("ipopt", "IPOPT through relaxmpc.solve", lambda: rm.solve(problem, method="ipopt", tol=1e-8))]
        if fatrop:
            entries.append(("fatrop", "FATROP, staged multiple shooting",
                            lambda: rm.solve(problem, method="fatrop", tol=1e-8)))
    for e in extra or []:
        entries.append((e.method if e.backend is None else f"{e.method}:{e.backend}", e.label,
                        lambda e=e: rm.solve(problem, method=e.method, backend=e.backend)))
    return entries


def _measure(problem, entries, repeats: int) -> dict:
    import relaxmpc as rm

    results = {}
    for name, label, call in entries:
        try:
            seconds, out = _best_time(call, repeats)
        except rm.RelaxmpcError as exc:
            results[name] = (math.nan, math.nan, f"refused: {exc}"[:80], 0, label)
            continue
        if name == "ipopt-raw":
            z = np.array(out["x"]).reshape(-1)[: problem.n_vars]
            stats = call.solver.stats()
            status = "optimal" if stats["success"] else stats["return_status"]
            results[name] = (seconds, problem.objective(z), status, int(stats["iter_count"]), label)
        else:
            results[name] = (seconds, out.objective, out.status, out.iterations, label)
    return results


def run_transient_bench(sizes=None, progress: bool = True, extra=None, repeats=None, fatrop_max: int = 50,
                        scaling: bool = True) -> list[dict]:
    """One row per (state, solver), all from the same start (the previous inputs held), tol 1e-8:
    single-start SCP, IPOPT through the raw CasADi call and through ``relaxmpc.solve``, FATROP on
    the staged formulation (up to ``fatrop_max`` robots), plus ``extra`` method entries; times
    are the best of ``repeats`` calls. With ``scaling``, SCP and raw IPOPT also run on N = 50
    states with Nc in (2, 4, 8) and Np in (10, 20, 40) (rows with ``sweep`` "Nc" or "Np")."""
    import relaxmpc as rm

    sizes = tuple(sizes or SIZES)
    have_casadi = "ipopt" in rm.METHODS
    cases = [(meta, problem, "N") for meta, problem in transient_instances(sizes)]
    if scaling and 50 in sizes:
        for Nc in (2, 8):
            cases += [(meta, problem, "Nc") for meta, problem in transient_instances((50,), per_size=4,
                                                                                      control_horizon=Nc)]
        for Np in (10, 40):
            cases += [(meta, problem, "Np") for meta, problem in transient_instances((50,), per_size=4,
                                                                                      prediction_horizon=Np)]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(cases), desc="transient bench", unit="state")
    rows = []
    for meta, problem, sweep in cases:
        n = problem.n_robots
        reps = repeats or (7 if n <= 20 else (3 if n <= 100 else 2))
        fatrop = sweep == "N" and n <= fatrop_max
        results = _measure(problem, _entries(problem, have_casadi, fatrop, extra), reps)
        reference = results.get("ipopt-raw", results["scp-local"])
        for name, (seconds, objective, status, iterations, label) in results.items():
            rows.append({"sweep": sweep, "n_robots": n, "graph": meta["scenario"], "sample": meta["sample"],
                         "prediction_horizon": problem.prediction_horizon,
                         "control_horizon": problem.control_horizon, "n_vars": problem.n_vars,
                         "n_edges": len(problem.edges), "method": name, "label": label, "status": status,
                         "time_ms": 1e3 * seconds, "objective": objective, "ipopt_objective": reference[1],
                         "gap_vs_ipopt": (objective - reference[1]) / max(1.0, abs(reference[1])),
                         "no_worse": bool(objective <= reference[1] * (1 + NO_WORSE) + 1e-12),
                         "speedup_vs_ipopt_raw": reference[0] / seconds, "iterations": iterations})
        if bar:
            bar.update()
    if bar:
        bar.close()
    return rows


def summary(rows: list[dict]) -> list[dict]:
    """Per fleet size (sweep "N"): median times of each solver, the median of the per-state
    speed-ups over raw IPOPT, and how many SCP answers are no worse than IPOPT's."""
    out = []
    for n in sorted({r["n_robots"] for r in rows if r["sweep"] == "N"}):
        at = [r for r in rows if r["sweep"] == "N" and r["n_robots"] == n]
        entry = {"n_robots": n, "states": len({r["sample"] for r in at})}
        for name in dict.fromkeys(r["method"] for r in at):
            times = [r["time_ms"] for r in at if r["method"] == name and math.isfinite(r["time_ms"])]
            entry[f"{name}_ms"] = float(np.median(times)) if times else math.nan
        scp = [r for r in at if r["method"] == "scp-local"]
        entry["speedup"] = float(np.median([r["speedup_vs_ipopt_raw"] for r in scp]))
        entry["no_worse"] = sum(r["no_worse"] for r in scp)
        entry["scp_iterations"] = float(np.median([r["iterations"] for r in scp]))
        out.append(entry)
    return out


def exponents(rows: list[dict]) -> dict:
    """Least-squares slopes of log(median SCP time) against log N (N >= 10), log Nc and log Np."""
    def slope(points):
        if len(points) < 2:
            return math.nan
        x, y = np.log([p[0] for p in points]), np.log([p[1] for p in points])
        return float(np.polyfit(x, y, 1)[0])

    scp = [r for r in rows if r["method"] == "scp-local"]

    def medians(sweep, key, extra_rows=()):
        groups: dict = {}
        for r in [*[r for r in scp if r["sweep"] == sweep], *extra_rows]:
            groups.setdefault(r[key], []).append(r["time_ms"])
        return sorted((k, float(np.median(v))) for k, v in groups.items())

    base50 = [r for r in scp if r["sweep"] == "N" and r["n_robots"] == 50 and r["sample"] < 4]
    return {"N": slope([p for p in medians("N", "n_robots") if p[0] >= 10]),
            "Nc": slope(medians("Nc", "control_horizon", base50)),
            "Np": slope(medians("Np", "prediction_horizon", base50))}


def machine() -> str:
    """A one-line description of this machine (architecture, cores, Python, OS) for benchmark headers."""
    import os

    return f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, {platform.system()}"
