"""Interaction graphs and formations: incidence, realizability and rigidity checks (SPEC §2)."""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from ..checks import array, positive
from ..errors import InvalidInputError

Edge = tuple[int, int]


def _check_finite(name: str, array: np.ndarray) -> None:
    if not np.all(np.isfinite(array)):
        raise InvalidInputError(name, "contains NaN or infinite values")


def _robot_count(n) -> None:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2:
        raise InvalidInputError("n_robots", f"must be an integer >= 2, got {n!r}"[:100])


@dataclass(frozen=True)
class Graph:
    """An undirected interaction graph on robots ``0..n_robots-1`` (0 is the leader).

    Edges are unordered pairs stored as ``(i, j)`` with ``i < j``; the incidence matrix has,
    in column ``e`` for edge ``(i, j)``, -1 in row ``i`` and +1 in row ``j`` (SPEC §2).
    """

    n_robots: int
    edges: tuple[Edge, ...]

    def __post_init__(self) -> None:
        n = self.n_robots
        _robot_count(n)
        edges = self.edges
        try:
            arr = np.array(edges)
        except (TypeError, ValueError):
            arr = np.zeros((0,))
        if arr.ndim != 2 or (arr.size and arr.shape[1] != 2) or (arr.size and arr.dtype.kind not in "iu"):
            for index, edge in enumerate(edges):  # find and name the bad edge
                if not isinstance(edge, (tuple, list)) or len(edge) != 2:
                    raise InvalidInputError(f"edges[{index}]", f"must be a pair, got {edge!r}"[:100])
                if not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in edge):
                    raise InvalidInputError(f"edges[{index}]", f"indices must be integers, got {edge!r}"[:100])
                for v in edge:  # integers too large for int64 make an object array: name them here
                    if not 0 <= v < n:
                        raise InvalidInputError(f"edges[{index}]", f"robot {v} out of range 0..{n - 1}"[:100])
            if not len(edges):
                raise InvalidInputError("edges", "the graph has no edges")
        if not len(edges):
            raise InvalidInputError("edges", "the graph has no edges")
        for index, edge in enumerate(edges):  # numpy turns True into 1: a bool is not an index
            if any(type(v) is bool or type(v) is np.bool_ for v in edge):
                raise InvalidInputError(f"edges[{index}]", f"indices must be integers, got {tuple(edge)!r}"[:100])
        i, j = arr[:, 0].astype(np.int64), arr[:, 1].astype(np.int64)
        bad = np.flatnonzero(i == j)
        if bad.size:
            raise InvalidInputError(f"edges[{bad[0]}]", f"self-loop ({i[bad[0]]}, {j[bad[0]]})")
        out = np.flatnonzero((np.minimum(i, j) < 0) | (np.maximum(i, j) >= n))
        if out.size:
            e = int(out[0])
            v = i[e] if not 0 <= i[e] < n else j[e]
            raise InvalidInputError(f"edges[{e}]", f"robot {v} out of range 0..{n - 1}")
        keys = np.minimum(i, j) * n + np.maximum(i, j)
        _, first = np.unique(keys, return_index=True)
        if first.size != keys.size:
            dup = int(np.setdiff1d(np.arange(keys.size), first)[0])
            pair = (int(min(i[dup], j[dup])), int(max(i[dup], j[dup])))
            raise InvalidInputError(f"edges[{dup}]", f"duplicated edge {pair}")
        object.__setattr__(self, "n_robots", int(n))
        object.__setattr__(self, "edges", tuple(zip(i.tolist(), j.tolist())))

    @property
    def n_edges(self) -> int:
        """The number of edges m."""
        return len(self.edges)

    @classmethod
    def complete(cls, n_robots: int) -> Graph:
        """All ``n(n-1)/2`` pairs."""
        _robot_count(n_robots)
        return cls(n_robots, tuple(itertools.combinations(range(n_robots), 2)))

    @classmethod
    def minimally_rigid(cls, n_robots: int) -> Graph:
        """A Laman graph with ``2n-3`` edges built by Henneberg vertex additions.

        Robot ``i >= 2`` is joined to ``i-1`` and ``i-2`` (a triangle strip), which is
        infinitesimally rigid for generic positions.
        """
        _robot_count(n_robots)
        edges: list[Edge] = [(0, 1)]
        for i in range(2, n_robots):
            edges += [(i - 2, i), (i - 1, i)]
        return cls(n_robots, tuple(edges))

    def incidence(self) -> np.ndarray:
        """Incidence matrix H (N x m), SPEC §2."""
        H = np.zeros((self.n_robots, self.n_edges))
        for e, (i, j) in enumerate(self.edges):
            H[i, e] = -1.0
            H[j, e] = 1.0
        return H

    @classmethod
    def grid_rigid(cls, rows: int, cols: int) -> Graph:
        """A minimally rigid graph on a ``rows`` x ``cols`` grid (robot ``r * cols + c``), built by
        Henneberg vertex additions with no three robots of a new triangle on a line: the first two
        rows as a zigzag ladder, then each robot joined to the one below and its left neighbour
        (the first of a row: the one below and below-right)."""
        if rows < 2 or cols < 2:
            raise InvalidInputError("grid", f"needs at least 2 rows and 2 columns, got {rows} x {cols}")
        index = lambda r, c: r * cols + c  # noqa: E731
        order = [index(r, c) for c in range(cols) for r in (0, 1)]  # the ladder
        edges: list[Edge] = [(min(order[0], order[1]), max(order[0], order[1]))]
        for k in range(2, len(order)):
            for prev in (order[k - 1], order[k - 2]):
                edges.append((min(prev, order[k]), max(prev, order[k])))
        for r in range(2, rows):
            for c in range(cols):
                others = (index(r - 1, c), index(r, c - 1) if c > 0 else index(r - 1, c + 1))
                edges += [(min(o, index(r, c)), max(o, index(r, c))) for o in others]
        return cls(rows * cols, tuple(edges))

    def rigidity_matrix(self, positions: np.ndarray) -> np.ndarray:
        """Rigidity matrix (m x 2N): row e holds ``(p_j - p_i)`` at j and its negative at i."""
        positions = np.asarray(positions, dtype=float)
        ii, jj = (np.array(v) for v in zip(*self.edges))
        diff = positions[jj] - positions[ii]
        R = np.zeros((self.n_edges, 2 * self.n_robots))
        e = np.arange(self.n_edges)
        for dim in range(2):
            R[e, 2 * jj + dim] = diff[:, dim]
            R[e, 2 * ii + dim] = -diff[:, dim]
        return R

    def neighbours(self) -> list[set]:
        """The neighbours of each robot."""
        out = [set() for _ in range(self.n_robots)]
        for i, j in self.edges:
            out[i].add(j)
            out[j].add(i)
        return out


def _triangle_violation(g: Graph, d: np.ndarray, tol: float):
    """The first triangle of the graph that violates the triangle inequality, or None (each
    triangle enumerated once from its edges: O(sum of degree products), not O(N³))."""
    index = {(min(e), max(e)): k for k, e in enumerate(g.edges)}
    neighbours = g.neighbours()
    n = g.n_robots
    if g.n_edges == n * (n - 1) // 2 and n > 60:
        return None  # complete graphs: classical MDS decides, and names the failure
    for a, b in g.edges:
        for c in neighbours[a] & neighbours[b]:
            if c <= b:
                continue
            ks = [index[(min(a, b), max(a, b))], index[(min(a, c), max(a, c))], index[(min(b, c), max(b, c))]]
            lengths = sorted(d[k] for k in ks)
            if lengths[2] > lengths[0] + lengths[1] + tol * max(1.0, lengths[2]):
                return (a, b, c), lengths
    return None


def _squared_residuals(g: Graph, d: np.ndarray, p: np.ndarray) -> np.ndarray:
    ii, jj = (np.array(v) for v in zip(*g.edges))
    return np.sum((p[jj] - p[ii]) ** 2, axis=1) - d**2


def _placement_order(g: Graph) -> list[int] | None:
    """An order in which every robot after the first two has at least two earlier neighbours
    (greedy: most placed neighbours first), or None."""
    n = g.n_robots
    neighbours = g.neighbours()
    a, b = g.edges[0]
    order, placed = [a, b], {a, b}
    count = np.zeros(n, dtype=int)
    for v in neighbours[a] | neighbours[b]:
        count[v] = len(neighbours[v] & placed)
    while len(order) < n:
        best = max((v for v in range(n) if v not in placed), key=lambda x: (count[x], -x))
        if count[best] < 2:
            return None
        order.append(best)
        placed.add(best)
        for x in neighbours[best]:
            count[x] += 1
    return order


def _henneberg_order(g: Graph) -> list[int] | None:
    """The order of a Henneberg type-I construction (each robot after the first two joined to
    exactly two earlier ones), found by peeling robots of degree two, or None. Along it every
    placement is free of conflicts: any reflection choice realizes the distances."""
    n = g.n_robots
    neighbours = [set(s) for s in g.neighbours()]
    degree = np.array([len(s) for s in neighbours])
    alive = np.ones(n, dtype=bool)
    peeled = []
    ready = [v for v in range(n) if degree[v] == 2]
    while len(peeled) < n - 2:
        while ready and (not alive[ready[-1]] or degree[ready[-1]] != 2):
            ready.pop()
        if not ready:
            return None
        v = ready.pop()
        alive[v] = False
        peeled.append(v)
        for u in neighbours[v]:
            if alive[u]:
                degree[u] -= 1
                if degree[u] == 2:
                    ready.append(u)
    rest = [v for v in range(n) if alive[v]]
    if len(rest) != 2 or rest[1] not in neighbours[rest[0]]:
        return None
    return rest + peeled[::-1]


def _trilaterate(g: Graph, d: np.ndarray, force: bool = False, budget: int = 40,
                 guide: np.ndarray | None = None, deadline: float = math.inf) -> np.ndarray | None:
    """Positions by placing robots one at a time from two placed neighbours (an intersection of
    two circles), keeping the candidate that fits the other placed neighbours; where both fit,
    the one on the side of its two anchors' line where the approximate embedding ``guide`` has
    it (else the side away from the robots already placed) is tried first and the other on
    backtracking (at most ``budget`` times the robots in placements, and before ``deadline``, a
    ``time.process_time`` value). None when that
    fails, unless ``force`` (then a best-effort placement, as a start for least squares)."""
    import time

    n = g.n_robots
    length = {(min(e), max(e)): d[k] for k, e in enumerate(g.edges)}
    neighbours = g.neighbours()
    order = _henneberg_order(g) or _placement_order(g)
    if order is None:
        return None
    scale = max(1.0, float(np.max(d)))
    tol = 1e-7 * scale
    p = np.zeros((n, 2))
    a, b = order[0], order[1]
    p[b] = [length[(min(a, b), max(a, b))], 0.0]
    position = {v: k for k, v in enumerate(order)}
    earlier = [[u for u in neighbours[v] if position[u] < position[v]] for v in order]
    choices: list[list] = [[], []]  # remaining alternatives at each placed index
    k, steps = 2, 0
    while k < n:
        steps += 1
        if steps > budget * n or (steps % 64 == 0 and time.process_time() > deadline):
            return p if force else None
        if len(choices) <= k:  # place robot order[k] afresh
            v = order[k]
            known = earlier[k]
            u, w = known[0], known[1]
            c = _circles(p[u], length[(min(u, v), max(u, v))], p[w], length[(min(w, v), max(w, v))])
            options = []
            if c is not None:
                for q in c:
                    if all(abs(np.linalg.norm(q - p[x]) - length[(min(x, v), max(x, v))]) <= tol for x in known[2:]):
                        options.append(q)
                if len(options) == 2 and guide is not None:
                    # undecided: first the side of the line (u, w) on which the guide has v
                    e, f = guide[w] - guide[u], guide[v] - guide[u]
                    side = e[0] * f[1] - e[1] * f[0]
                    e = p[w] - p[u]
                    options.sort(key=lambda q: -side * (e[0] * (q - p[u])[1] - e[1] * (q - p[u])[0]))
                elif len(options) == 2:  # undecided: away from the placed robots first
                    placed_points = p[order[:k]]
                    options.sort(key=lambda q: -float(np.min(np.linalg.norm(placed_points - q, axis=1))))
            choices.append(options)
        if choices[k]:
            p[order[k]] = choices[k].pop(0)
            k += 1
            continue
        # no candidate left: back to the last robot that still has an alternative
        choices.pop()
        k -= 1
        while k >= 2 and not choices[k]:
            choices.pop()
            k -= 1
        if k < 2:
            return p if force else None
    return p


def _levenberg_marquardt(g: Graph, d: np.ndarray, x0: np.ndarray, deadline: float, tol: float,
                         max_iterations: int = 200):
    """Least squares of the squared-distance residuals ``|p_j - p_i|² - d²`` from x0 by
    Levenberg-Marquardt with a sparse direct solve of ``(JᵀJ + λI) δ = -Jᵀr`` (SciPy's SuperLU;
    JᵀJ is a 2n x 2n graph Laplacian pattern). Measured at N = 200 on a random Henneberg graph:
    SciPy's ``least_squares`` with its sparse (LSMR) solver took 5.3 s, this 0.1-0.3 s; its exact
    solver is dense. Returns an object with ``x``, ``fun`` and ``cost`` like ``least_squares``."""
    import time
    from types import SimpleNamespace

    import scipy.sparse as sp
    from scipy.sparse.linalg import splu

    ii, jj = (np.array(v) for v in zip(*g.edges))
    m, n = g.n_edges, g.n_robots
    rows = np.repeat(np.arange(m), 4)
    cols = np.column_stack([2 * ii, 2 * ii + 1, 2 * jj, 2 * jj + 1]).ravel()

    def residual(p):
        return np.sum((p[jj] - p[ii]) ** 2, axis=1) - d**2

    def jacobian(p):
        x = 2.0 * (p[jj] - p[ii])
        return sp.csc_matrix((np.column_stack([-x, x]).ravel(), (rows, cols)), shape=(m, 2 * n))

    p = np.array(x0, dtype=float).reshape(n, 2)
    r = residual(p)
    cost = 0.5 * float(r @ r)
    lam = 1e-3 * max(1.0, float(np.mean(d**2)))
    eye = sp.identity(2 * n, format="csc")
    for _ in range(max_iterations):
        if np.max(np.abs(r)) <= tol or time.process_time() > deadline:
            break
        J = jacobian(p)
        A, grad = (J.T @ J).tocsc(), J.T @ r
        improved = False
        for _ in range(30):
            if time.process_time() > deadline:
                break
            step = -splu(A + lam * eye).solve(grad)
            q = p + step.reshape(n, 2)
            r_new = residual(q)
            cost_new = 0.5 * float(r_new @ r_new)
            if cost_new < cost:
                p, r, cost, improved = q, r_new, cost_new, True
                lam = max(lam / 3.0, 1e-12)
                break
            lam *= 4.0
        if not improved:
            break
    return SimpleNamespace(x=p.reshape(-1), fun=r, cost=cost)


def _geodesic_embedding(g: Graph, d: np.ndarray) -> np.ndarray | None:
    """Classical MDS of the shortest-path distances along the graph: a planar embedding close to
    one with these edge lengths, as a start for least squares."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import shortest_path

    n = g.n_robots
    ii, jj = (np.array(v) for v in zip(*g.edges))
    W = sp.csr_matrix((d, (ii, jj)), shape=(n, n))
    G = shortest_path(W, directed=False)
    if not np.all(np.isfinite(G)):
        return None
    C = np.eye(n) - np.ones((n, n)) / n
    w, v = np.linalg.eigh(-0.5 * C @ (G**2) @ C)
    return v[:, -2:] * np.sqrt(np.maximum(w[-2:], 0.0))


def generically_rigid(g: Graph, seed: int = 0) -> bool:
    """Whether the graph is rigid for generic positions (rank 2N - 3 at random positions: true
    with probability one exactly when it holds generically)."""
    p = np.random.default_rng(seed).normal(size=(g.n_robots, 2))
    sigma = np.linalg.svd(g.rigidity_matrix(p), compute_uv=False)
    return int(np.sum(sigma > 1e-9 * sigma[0])) >= 2 * g.n_robots - 3


def _circles(c1, r1, c2, r2):
    """The two intersections of two circles (None when they do not meet)."""
    delta = c2 - c1
    dist = float(np.hypot(*delta))
    if dist <= 0 or dist > r1 + r2 + 1e-12 * max(1.0, dist) or dist < abs(r1 - r2) - 1e-12 * max(1.0, dist):
        return None
    a = (r1 * r1 - r2 * r2 + dist * dist) / (2 * dist)
    h = np.sqrt(max(r1 * r1 - a * a, 0.0))
    mid = c1 + a * delta / dist
    perp = np.array([-delta[1], delta[0]]) / dist
    return [mid + h * perp, mid - h * perp]


@dataclass(frozen=True)
class CheckReport:
    """Outcome of a formation check; ``message`` says what fails when ``ok`` is false."""

    ok: bool
    message: str
    details: dict = field(default_factory=dict)

    def __bool__(self) -> bool:
        return self.ok


@dataclass(frozen=True)
class Formation:
    """Desired distances on a graph, optionally with a realizing point set (leader at row 0).

    Use ``from_positions`` or ``from_distances``; ``isosceles`` is the paper's
    triangle and ``regular_polygon`` the N-robot variant.
    """

    graph: Graph
    distances: np.ndarray
    positions: np.ndarray | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.graph, Graph):
            raise InvalidInputError("graph", f"must be a Graph, got {type(self.graph).__name__}")
        d = array("desired_distances", np.ravel(self.distances) if np.ndim(self.distances) else self.distances,
                  (None,))
        if d.size != self.graph.n_edges:
            raise InvalidInputError(
                "desired_distances",
                f"has {d.size} entries but the graph has {self.graph.n_edges} edges",
            )
        _check_finite("desired_distances", d)
        bad = np.flatnonzero(d <= 0)
        if bad.size:
            e = int(bad[0])
            raise InvalidInputError(
                f"desired_distances[{e}]",
                f"must be positive, got {d[e]} for edge {self.graph.edges[e]}",
            )
        object.__setattr__(self, "distances", d)
        if self.positions is not None:
            object.__setattr__(self, "positions", array("desired_positions", self.positions,
                                                        (self.graph.n_robots, 2)))

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_positions(cls, positions, edges=None) -> Formation:
        """Formation whose distances are those of ``positions`` (N x 2) on ``edges``
        (default: complete graph)."""
        p = array("desired_positions", positions, (None, 2))
        if len(p) < 2:
            raise InvalidInputError("desired_positions", "needs at least two robots")
        graph = Graph.complete(len(p)) if edges is None else Graph(len(p), tuple(map(tuple, edges)))
        ii, jj = (np.array(v) for v in zip(*graph.edges))
        d = np.linalg.norm(p[jj] - p[ii], axis=1)
        return cls(graph, d, p)

    @classmethod
    def from_distances(cls, n_robots: int, edges, distances) -> Formation:
        """Formation from desired distances; positions are recovered when realizable."""
        graph = Graph(n_robots, tuple(tuple(e) for e in edges))
        formation = cls(graph, np.asarray(distances, dtype=float))
        report = formation.check_realizable()
        if report.ok and "positions" in report.details:
            return cls(graph, formation.distances, report.details["positions"])
        return formation

    @classmethod
    def isosceles(cls, leg: float = 1.5, apex_deg: float = 90.0, ahead: bool = True) -> Formation:
        """The paper's triangle (SPEC §4): leader at the apex, legs ``leg`` metres, apex angle
        ``apex_deg``; followers ahead of the leader (+x in frame R) unless ``ahead`` is false."""
        for name, value, low, high in (("formation.leg", leg, 0.0, np.inf),
                                       ("formation.apex_deg", apex_deg, 0.0, 180.0)):
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) or \
                    not (low < float(value) < high):
                raise InvalidInputError(name, f"must be in ({low:g}, {high:g}), got {value!r}"[:100])
        half = np.deg2rad(apex_deg) / 2.0
        sign = 1.0 if ahead else -1.0
        p = np.array(
            [
                [0.0, 0.0],
                [sign * leg * np.cos(half), leg * np.sin(half)],
                [sign * leg * np.cos(half), -leg * np.sin(half)],
            ]
        )
        return cls.from_positions(p)

    @classmethod
    def regular_polygon(cls, n_robots: int, side: float = 1.5, edges=None) -> Formation:
        """All robots on the vertices of a regular polygon with the given side length; the
        leader is the rear vertex and the polygon lies ahead of it (+x in frame R)."""
        if isinstance(n_robots, bool) or not isinstance(n_robots, (int, np.integer)) or n_robots < 3:
            raise InvalidInputError("n_robots", f"a polygon needs an integer number >= 3 of robots, got {n_robots!r}")
        if isinstance(side, bool) or not isinstance(side, (int, float, np.floating, np.integer)) or \
                not 0 < float(side) < np.inf:
            raise InvalidInputError("formation.side", f"must be positive and finite, got {side!r}"[:100])
        radius = side / (2.0 * np.sin(np.pi / n_robots))
        angles = np.pi + 2.0 * np.pi * np.arange(n_robots) / n_robots
        p = radius * np.column_stack([np.cos(angles), np.sin(angles)])
        p -= p[0]
        return cls.from_positions(p, edges)

    # ------------------------------------------------------------------ checks
    def check_realizable(self, tol: float = 1e-6, time_budget: float = 1.0) -> CheckReport:
        """Do points in the plane exist with these distances?

        The triangles of the graph are checked against the triangle inequality first (naming the
        failing triangle). A complete graph is then checked exactly by classical MDS (the Gram
        matrix must be positive semidefinite of rank <= 2). Other graphs: the formation's own
        positions when it carries them; else a construction by trilateration (each robot placed
        from two placed neighbours, along the graph's Henneberg type-I order when it has one, where
        no placement can conflict);
        else a sparse least-squares embedding with the analytic Jacobian, whose worst residual
        names the edge that cannot be met. Linear in the number of edges for Henneberg graphs.

        Deciding realizability of a general graph is NP-hard (Saxe, 1979): when no embedding is
        found within ``time_budget`` seconds of CPU time (this process's, so that a loaded machine does
        not shorten the search; kept within 20 %) the report is not ok and ``details["undecided"]`` is
        True (the distances may still be realizable); a failed triangle inequality or MDS test is
        a proof.
        """
        positive("tol", tol)
        positive("time_budget", time_budget)
        g, d = self.graph, self.distances
        n = g.n_robots
        complete = g.n_edges == n * (n - 1) // 2
        bad = _triangle_violation(g, d, tol)
        if bad is not None:
            (a, b, c), lengths = bad
            return CheckReport(False, f"triangle ({a}, {b}, {c}) violates the triangle inequality: "
                                      f"{lengths[2]:.6g} > {lengths[0]:.6g} + {lengths[1]:.6g}",
                               {"triangle": (a, b, c)})
        if complete:
            D2 = np.zeros((n, n))
            ii, jj = np.array(g.edges).T
            D2[ii, jj] = D2[jj, ii] = d**2
            C = np.eye(n) - np.ones((n, n)) / n
            gram = -0.5 * C @ D2 @ C
            w, v = np.linalg.eigh(gram)
            scale = max(1.0, float(np.max(D2)))
            order = np.argsort(w)[::-1]
            w, v = w[order], v[:, order]
            if w[-1] < -tol * scale or (n > 2 and np.any(w[2:] > tol * scale)):
                worst = w[2:] if n > 2 else w[-1:]
                return CheckReport(
                    False,
                    "the distances are not those of a planar point set (classical MDS: Gram "
                    f"eigenvalues beyond the first two up to {float(np.max(np.abs(worst))):.4g})",
                    {"gram_eigenvalues": w},
                )
            pts = v[:, :2] * np.sqrt(np.maximum(w[:2], 0.0))
            return CheckReport(True, "realizable", {"positions": pts - pts[0], "gram_eigenvalues": w})
        import time

        scale = max(1.0, float(np.max(d**2)))
        deadline = time.process_time() + time_budget

        def candidates():
            yield self.positions
            yield _trilaterate(g, d, budget=4, deadline=deadline)
            # trilateration steered by an approximate embedding (the graph-distance MDS polished
            # by a few least-squares steps), for either mirror image
            rough = _geodesic_embedding(g, d)
            if rough is not None:
                rough = _levenberg_marquardt(g, d, rough, deadline, tol * scale, max_iterations=30).x.reshape(-1, 2)
                for mirror in ((1.0, 1.0), (1.0, -1.0)):
                    yield _trilaterate(g, d, budget=4, guide=rough * np.array(mirror), deadline=deadline)

        for candidate in candidates():
            if candidate is not None and np.max(np.abs(_squared_residuals(g, d, candidate))) <= tol * scale:
                return CheckReport(True, "realizable", {"positions": candidate - candidate[0]})
        return self._realize_by_least_squares(tol, deadline, time_budget)

    def _realize_by_least_squares(self, tol: float, deadline: float, time_budget: float) -> CheckReport:
        import time

        g, d = self.graph, self.distances
        n = g.n_robots
        scale = max(1.0, float(np.max(d**2)))
        rng = np.random.default_rng(0)
        starts = [_geodesic_embedding(g, d), _trilaterate(g, d, force=True, budget=4, deadline=deadline)] + [
            rng.normal(scale=float(np.mean(d)) * np.sqrt(n), size=(n, 2)) for _ in range(4)]
        best = None
        for x0 in starts:
            if x0 is None:
                continue
            if best is not None and time.process_time() > deadline:
                break
            sol = _levenberg_marquardt(g, d, x0, deadline, tol * scale)
            if best is None or sol.cost < best.cost:
                best = sol
            if np.max(np.abs(sol.fun)) <= tol * scale:
                pts = sol.x.reshape(-1, 2)
                return CheckReport(True, "realizable", {"positions": pts - pts[0]})
        worst = int(np.argmax(np.abs(best.fun)))
        return CheckReport(
            False,
            f"no planar point set found with these distances within {time_budget:g} s; edge {g.edges[worst]} misses "
            f"its squared distance by {best.fun[worst]:.3g} m^2 at the best embedding",
            {"edge": g.edges[worst], "undecided": True},
        )

    def check_rigid(self, positions=None, tol: float = 1e-10) -> CheckReport:
        """Infinitesimal rigidity in 2-D: the rigidity matrix has rank ``2N - 3`` (SPEC §2).

        Uses ``positions`` or the formation's own. A degenerate formation (all robots on one line,
        up to 1e-6 of its extent) is not rigid whatever the graph; otherwise the rank counts the
        singular values above ``tol`` times the largest (noise in recovered positions stays far
        below it, a thin but rigid strip of 200 robots far above). Names the robots left with
        free motions.
        """
        p = self.positions if positions is None else np.asarray(positions, dtype=float)
        if p is None:
            return CheckReport(False, "no positions: the distances are not realizable")
        g = self.graph
        spread = np.linalg.svd(p - p.mean(axis=0), compute_uv=False)
        if g.n_robots > 2 and spread[1] <= 1e-6 * max(spread[0], 1e-300):
            return CheckReport(False, f"the formation is degenerate: its {g.n_robots} robots lie on one line, "
                                      "so it can flex (not infinitesimally rigid)", {"rank": None})
        R = g.rigidity_matrix(p)
        sigma = np.linalg.svd(R, compute_uv=False)
        rank = int(np.sum(sigma > tol * max(float(sigma[0]) if sigma.size else 0.0, 1e-300)))
        need = 2 * g.n_robots - 3
        if rank >= need:
            return CheckReport(True, f"infinitesimally rigid (rank {rank} = 2N-3)", {"rank": rank})
        degree = np.bincount(np.array(g.edges).ravel(), minlength=g.n_robots)
        weak = [int(i) for i in np.flatnonzero(degree < 2)]
        hint = f"; robots {weak[:8]}{'...' if len(weak) > 8 else ''} have fewer than 2 edges" if weak else ""
        return CheckReport(
            False,
            f"the graph ({g.n_edges} edges) is not infinitesimally rigid: rigidity matrix rank "
            f"{rank} < 2N-3 = {need}{hint}",
            {"rank": rank},
        )

    def errors(self, positions: np.ndarray) -> np.ndarray:
        """Per-edge distance errors ``||p_j - p_i|| - d*_e`` (metres)."""
        p = np.asarray(positions, dtype=float)
        ii = [e[0] for e in self.graph.edges]
        jj = [e[1] for e in self.graph.edges]
        return np.linalg.norm(p[jj] - p[ii], axis=1) - self.distances
