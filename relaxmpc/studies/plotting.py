"""Figures from logged runs; each function takes logs (and an optional ``ax``) and returns the figure."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

ROBOT_COLORS = ["black", "tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown"]
STRATEGY_COLORS = {"distance": "tab:blue", "centroid": "tab:red"}
SNAPSHOT_TIMES = (0.0, 1.0, 3.0, 5.5, 8.0, 10.0)

plt.rcParams.update({"font.size": 9, "axes.grid": True, "grid.alpha": 0.3, "savefig.dpi": 200,
                     "pdf.fonttype": 42, "svg.hashsalt": "relaxmpc", "axes.titlesize": 10})


def robot_color(i: int) -> str:
    """The colour of robot ``i`` in every figure (leader black, followers in the tab10 cycle)."""
    return ROBOT_COLORS[i % len(ROBOT_COLORS)]


def _corridor(ax, path, s_max: float, radius: float = 1.5) -> None:
    """The path (dashed) and the band of ``radius`` around it, over arc lengths 0..s_max (any path
    shape: sine, circle, polyline, ...)."""
    s = np.linspace(0.0, s_max, max(200, int(40 * s_max)))
    p, t = path.point(s), path.tangent(s)
    n = np.column_stack([-t[:, 1], t[:, 0]])
    upper, lower = p + radius * n, p - radius * n
    ax.fill(np.concatenate([upper[:, 0], lower[::-1, 0]]), np.concatenate([upper[:, 1], lower[::-1, 1]]),
            color="0.9", zorder=0, label=f"corridor ({radius:g} m)")
    ax.plot(p[:, 0], p[:, 1], "k--", lw=0.8, label="path", zorder=1)


def plot_trajectories(log, ax=None, title: str | None = None, snapshots=SNAPSHOT_TIMES):
    """The dashed path, its corridor, robot trajectories and the formation at a few instants."""
    fig = ax.figure if ax is not None else plt.figure(figsize=(6, 3.2))
    ax = ax or fig.add_subplot(111)
    positions, times = log.positions, log.times
    path = log.scenario.path
    _corridor(ax, path, path.speed * float(times[-1]) + 1.0)
    N = positions.shape[1]
    for i in range(N):
        label = "leader" if i == 0 else f"follower {i}"
        ax.plot(positions[:, i, 0], positions[:, i, 1], color=robot_color(i), lw=1.0, label=label)
    edges = log.scenario.formation.graph.edges
    for t in snapshots:
        k = int(np.argmin(np.abs(times - t)))
        for i, j in edges:
            ax.plot(positions[k, [i, j], 0], positions[k, [i, j], 1], color="0.35", lw=0.7, zorder=3)
        for i in range(N):
            ax.plot(*positions[k, i], "o", ms=3.5, color=robot_color(i), zorder=4)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title or f"{log.strategy}, v_lim = {log.scenario.v_lim:g} m/s")
    return fig


def trajectories_figure(logs, titles=None):
    """Side-by-side trajectories (e.g. distance left, centroid right)."""
    fig, axes = plt.subplots(1, len(logs), figsize=(5.2 * len(logs), 2.9), constrained_layout=True)
    for k, (ax, log) in enumerate(zip(np.atleast_1d(axes), logs)):
        plot_trajectories(log, ax, None if titles is None else titles[k])
    handles, labels = np.atleast_1d(axes)[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=len(labels), frameon=False)
    return fig


def inputs_figure(logs, titles=None):
    """Follower control signals over time, one panel per log (distance top, centroid bottom)."""
    fig, axes = plt.subplots(len(logs), 1, figsize=(6.2, 2.2 * len(logs) + 0.6), sharex=True,
                             constrained_layout=True)
    for k, (ax, log) in enumerate(zip(np.atleast_1d(axes), logs)):
        t = log.times[:-1]
        for i in range(1, log.inputs.shape[1]):
            ax.plot(t, log.inputs[:, i, 0], color=robot_color(i), lw=1.0, label=f"$u_{{{i},x}}$")
            ax.plot(t, log.inputs[:, i, 1], color=robot_color(i), lw=1.0, ls="--", label=f"$u_{{{i},y}}$")
        v = log.scenario.v_lim
        ax.axhline(v, color="0.5", lw=0.6, ls=":")
        ax.axhline(-v, color="0.5", lw=0.6, ls=":")
        ax.set_ylabel("input [m/s]")
        ax.set_title(titles[k] if titles else f"{log.strategy}, v_lim = {v:g} m/s")
        ax.legend(loc="upper right", ncol=4, fontsize=7)
    np.atleast_1d(axes)[-1].set_xlabel("time [s]")
    return fig


def error_figure(logs, labels, title: str | None = None, ax=None, log_scale: bool = True):
    """Formation error over time, one line per log (e.g. controllers compared)."""
    fig = None
    if ax is None:
        fig, ax = plt.subplots(figsize=(6.2, 3.0), constrained_layout=True)
    for log, label in zip(logs, labels):
        ax.plot(log.times, log.error, lw=1.1, label=label)
    if log_scale:
        ax.set_yscale("log")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("formation error [m]")
    if title:
        ax.set_title(title)
    ax.legend(fontsize=7)
    return fig or ax.figure


def sensitivity_figure(rows: list[dict]):
    """Per factor value: convergence time (top; x = did not converge) for both strategies and both
    v_lim, and convergence energy at v_lim = 5 m/s (bottom), the two quantities of claim 1."""
    factors = list(dict.fromkeys(r["factor"] for r in rows))
    fig, axes = plt.subplots(2, len(factors), figsize=(2.6 * len(factors), 5.2), constrained_layout=True,
                             sharey="row", squeeze=False)
    finite = [r["conv_time_s"] for r in rows if np.isfinite(r["conv_time_s"])]
    ceiling = 1.15 * max(finite + [1.0])
    for col, factor in enumerate(factors):
        top, bottom = axes[0, col], axes[1, col]
        sub = [r for r in rows if r["factor"] == factor]
        values = list(dict.fromkeys(r["value"] for r in sub))
        x = {v: i for i, v in enumerate(values)}
        for strategy, color in STRATEGY_COLORS.items():
            for v_lim, style in ((5.0, "-o"), (2.3, "--s")):
                pts = [r for r in sub if r["strategy"] == strategy and r["v_lim"] == v_lim]
                xs = [x[r["value"]] for r in pts]
                ys = [r["conv_time_s"] if np.isfinite(r["conv_time_s"]) else ceiling for r in pts]
                top.plot(xs, ys, style, color=color, ms=4, lw=1, label=f"{strategy}, {v_lim:g} m/s")
                for xi, r in zip(xs, pts):
                    if not np.isfinite(r["conv_time_s"]):
                        top.plot(xi, ceiling, "x", color=color, ms=8)
                if v_lim == 5.0:
                    bottom.plot(xs, [r["energy"] for r in pts], style, color=color, ms=4, lw=1)
        top.axhline(ceiling, color="0.6", lw=0.5)
        top.set_title(factor)
        top.set_xticks(range(len(values)), [])
        bottom.set_xticks(range(len(values)), [str(v) for v in values], rotation=45, fontsize=7)
        bottom.set_xlabel("value")
    axes[0, 0].set_ylabel("convergence time [s]\n(x: not converged)")
    axes[1, 0].set_ylabel("energy at 5 m/s")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=4, frameon=False)
    return fig


def _savefig(fig, path, **kwargs) -> None:
    """``fig.savefig`` into a fresh, unpredictable temporary file of the target's folder (created
    with O_EXCL, so a planted symlink is never followed), then renamed over the target."""
    import os
    import tempfile

    from ..io import UMASK

    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
    try:
        with os.fdopen(fd, "wb") as fh:
            fig.savefig(fh, format=path.suffix.lstrip("."), **kwargs)
        os.chmod(tmp, 0o666 & ~UMASK)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save(fig, stem) -> list[str]:
    """Save ``stem.png`` (200 dpi) and ``stem.pdf`` (vector); returns the file names."""
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    names = []
    for ext in ("png", "pdf"):
        target = stem.with_suffix(f".{ext}")
        _savefig(fig, target, metadata={"CreationDate": None} if ext == "pdf" else {"Software": None})
        names.append(target.name)
    plt.close(fig)
    return names


def save_png(fig, path) -> None:
    """Save one PNG atomically (a fresh temporary file, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _savefig(fig, path, metadata={"Software": None})
    plt.close(fig)
