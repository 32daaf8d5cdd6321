"""Interaction graphs and formations: incidence, realizability and rigidity checks (SPEC §2)."""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

from .errors import InvalidInputError

Edge = tuple[int, int]


def _check_finite(name: str, array: np.ndarray) -> None:
    if not np.all(np.isfinite(array)):
        raise InvalidInputError(name, "contains NaN or infinite values")


@dataclass(frozen=True)
class Graph:
    """An undirected interaction graph on robots ``0..n_robots-1`` (0 is the leader).

    Edges are unordered pairs stored as ``(i, j)`` with ``i < j``; the incidence matrix has,
    in column ``e`` for edge ``(i, j)``, -1 in row ``i`` and +1 in row ``j`` (SPEC §2).
    """

    n_robots: int
    edges: tuple[Edge, ...]

    def __post_init__(self) -> None:
        if int(self.n_robots) != self.n_robots or self.n_robots < 2:
            raise InvalidInputError("n_robots", f"must be an integer >= 2, got {self.n_robots}")
        seen: set[Edge] = set()
        normalised = []
        for index, edge in enumerate(self.edges):
            if len(edge) != 2:
                raise InvalidInputError(f"edges[{index}]", f"must be a pair, got {edge!r}")
            i, j = (int(v) for v in edge)
            if (i, j) != tuple(edge):
                raise InvalidInputError(f"edges[{index}]", f"indices must be integers, got {edge!r}")
            if i == j:
                raise InvalidInputError(f"edges[{index}]", f"self-loop ({i}, {j})")
            for v in (i, j):
                if not 0 <= v < self.n_robots:
                    raise InvalidInputError(
                        f"edges[{index}]", f"robot {v} out of range 0..{self.n_robots - 1}"
                    )
            key = (min(i, j), max(i, j))
            if key in seen:
                raise InvalidInputError(f"edges[{index}]", f"duplicated edge {key}")
            seen.add(key)
            normalised.append((i, j))
        if not normalised:
            raise InvalidInputError("edges", "the graph has no edges")
        object.__setattr__(self, "edges", tuple(normalised))

    @property
    def n_edges(self) -> int:
        return len(self.edges)

    @classmethod
    def complete(cls, n_robots: int) -> Graph:
        """All ``n(n-1)/2`` pairs."""
        return cls(n_robots, tuple(itertools.combinations(range(n_robots), 2)))

    @classmethod
    def minimally_rigid(cls, n_robots: int) -> Graph:
        """A Laman graph with ``2n-3`` edges built by Henneberg vertex additions.

        Robot ``i >= 2`` is joined to ``i-1`` and ``i-2`` (a triangle strip), which is
        infinitesimally rigid for generic positions.
        """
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

    def rigidity_matrix(self, positions: np.ndarray) -> np.ndarray:
        """Rigidity matrix (m x 2N): row e holds ``(p_j - p_i)`` at j and its negative at i."""
        positions = np.asarray(positions, dtype=float)
        R = np.zeros((self.n_edges, 2 * self.n_robots))
        for e, (i, j) in enumerate(self.edges):
            diff = positions[j] - positions[i]
            R[e, 2 * j : 2 * j + 2] = diff
            R[e, 2 * i : 2 * i + 2] = -diff
        return R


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

    Use :meth:`from_positions` or :meth:`from_distances`; :meth:`isosceles` is the paper's
    triangle and :meth:`regular_polygon` the N-robot variant.
    """

    graph: Graph
    distances: np.ndarray
    positions: np.ndarray | None = None

    def __post_init__(self) -> None:
        d = np.asarray(self.distances, dtype=float).reshape(-1)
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
            p = np.asarray(self.positions, dtype=float)
            if p.shape != (self.graph.n_robots, 2):
                raise InvalidInputError(
                    "desired_positions", f"must be {self.graph.n_robots} x 2, got {p.shape}"
                )
            _check_finite("desired_positions", p)
            object.__setattr__(self, "positions", p)

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_positions(cls, positions, edges=None) -> Formation:
        """Formation whose distances are those of ``positions`` (N x 2) on ``edges``
        (default: complete graph)."""
        p = np.asarray(positions, dtype=float)
        if p.ndim != 2 or p.shape[1] != 2:
            raise InvalidInputError("desired_positions", f"must be N x 2, got shape {p.shape}")
        _check_finite("desired_positions", p)
        graph = Graph.complete(len(p)) if edges is None else Graph(len(p), tuple(map(tuple, edges)))
        d = np.array([np.linalg.norm(p[j] - p[i]) for i, j in graph.edges])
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
        if n_robots < 3:
            raise InvalidInputError("n_robots", "a polygon needs at least 3 robots")
        radius = side / (2.0 * np.sin(np.pi / n_robots))
        angles = np.pi + 2.0 * np.pi * np.arange(n_robots) / n_robots
        p = radius * np.column_stack([np.cos(angles), np.sin(angles)])
        p -= p[0]
        return cls.from_positions(p, edges)

    # ------------------------------------------------------------------ checks
    def check_realizable(self, tol: float = 1e-6) -> CheckReport:
        """Do points in the plane exist with these distances?

        Triangles of the graph are checked against the triangle inequality first (naming the
        failing triangle); a complete graph is then checked exactly by classical MDS (the Gram
        matrix must be positive semidefinite of rank <= 2); other graphs by a multi-start
        least-squares embedding whose worst residual names the edge that cannot be met.
        """
        g, d = self.graph, self.distances
        index = {tuple(sorted(e)): k for k, e in enumerate(g.edges)}
        for a, b, c in itertools.combinations(range(g.n_robots), 3):
            ks = [index.get((a, b)), index.get((a, c)), index.get((b, c))]
            if None in ks:
                continue
            lengths = sorted(d[k] for k in ks)
            if lengths[2] > lengths[0] + lengths[1] + tol * max(1.0, lengths[2]):
                return CheckReport(
                    False,
                    f"triangle ({a}, {b}, {c}) violates the triangle inequality: "
                    f"{lengths[2]:.6g} > {lengths[0]:.6g} + {lengths[1]:.6g}",
                    {"triangle": (a, b, c)},
                )
        n = g.n_robots
        if g.n_edges == n * (n - 1) // 2:
            D2 = np.zeros((n, n))
            for (i, j), dij in zip(g.edges, d):
                D2[i, j] = D2[j, i] = dij**2
            C = np.eye(n) - np.ones((n, n)) / n
            gram = -0.5 * C @ D2 @ C
            w, v = np.linalg.eigh(gram)
            scale = max(1.0, float(np.max(D2)))
            order = np.argsort(w)[::-1]
            w, v = w[order], v[:, order]
            if w[-1] < -tol * scale or (n > 2 and np.any(w[2:] > tol * scale)):
                bad = w[2:] if n > 2 else w[-1:]
                return CheckReport(
                    False,
                    "the distances are not those of a planar point set (classical MDS: Gram "
                    f"eigenvalues beyond the first two are {np.array2string(bad, precision=4)})",
                    {"gram_eigenvalues": w},
                )
            pts = v[:, :2] * np.sqrt(np.maximum(w[:2], 0.0))
            return CheckReport(True, "realizable", {"positions": pts - pts[0]})
        return self._realize_by_least_squares(tol)

    def _realize_by_least_squares(self, tol: float) -> CheckReport:
        from scipy.optimize import least_squares

        g, d = self.graph, self.distances
        ii = np.array([e[0] for e in g.edges])
        jj = np.array([e[1] for e in g.edges])

        def residual(flat):
            p = flat.reshape(-1, 2)
            return np.sum((p[jj] - p[ii]) ** 2, axis=1) - d**2

        rng = np.random.default_rng(0)
        best = None
        for _ in range(20):
            x0 = rng.normal(scale=float(np.mean(d)), size=2 * g.n_robots)
            sol = least_squares(residual, x0, xtol=1e-14, ftol=1e-14, gtol=1e-14)
            if best is None or sol.cost < best.cost:
                best = sol
            if np.max(np.abs(sol.fun)) <= tol * max(1.0, float(np.max(d**2))):
                pts = sol.x.reshape(-1, 2)
                return CheckReport(True, "realizable", {"positions": pts - pts[0]})
        worst = int(np.argmax(np.abs(best.fun)))
        return CheckReport(
            False,
            f"no planar point set found with these distances; edge {g.edges[worst]} misses its "
            f"squared distance by {best.fun[worst]:.3g} m^2 at the best embedding",
            {"edge": g.edges[worst]},
        )

    def check_rigid(self, positions=None, tol: float = 1e-9) -> CheckReport:
        """Infinitesimal rigidity in 2-D: the rigidity matrix has rank ``2N - 3`` (SPEC §2).

        Uses ``positions`` or the formation's own; names the robots left with free motions.
        """
        p = self.positions if positions is None else np.asarray(positions, dtype=float)
        if p is None:
            return CheckReport(False, "no positions: the distances are not realizable")
        g = self.graph
        R = g.rigidity_matrix(p)
        rank = np.linalg.matrix_rank(R, tol=tol * max(1.0, float(np.abs(R).max())))
        need = 2 * g.n_robots - 3
        if rank >= need:
            return CheckReport(True, f"infinitesimally rigid (rank {rank} = 2N-3)", {"rank": rank})
        degree = np.zeros(g.n_robots, dtype=int)
        for i, j in g.edges:
            degree[i] += 1
            degree[j] += 1
        weak = [int(i) for i in np.flatnonzero(degree < 2)]
        hint = f"; robots {weak} have fewer than 2 edges" if weak else ""
        return CheckReport(
            False,
            f"edge set {list(g.edges)} is not infinitesimally rigid: rigidity matrix rank "
            f"{rank} < 2N-3 = {need}{hint}",
            {"rank": rank},
        )

    def errors(self, positions: np.ndarray) -> np.ndarray:
        """Per-edge distance errors ``||p_j - p_i|| - d*_e`` (metres)."""
        p = np.asarray(positions, dtype=float)
        ii = [e[0] for e in self.graph.edges]
        jj = [e[1] for e in self.graph.edges]
        return np.linalg.norm(p[jj] - p[ii], axis=1) - self.distances
