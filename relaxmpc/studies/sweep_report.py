"""Summary tables and figures of a sweep's results table, and the paper's claims on them."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..errors import InvalidInputError
from ..io import atomic_write_text
from ..results import write_table
from .sweep import read_results


def _f(row, key) -> float:
    return float(row[key])


def summary(rows: list[dict]) -> list[dict]:
    """One row per (N, v_lim, strategy): cases, convergence rate, median and p90 convergence time (s),
    median energy, median final error (m), failures.
    """
    groups: dict = {}
    for r in rows:
        groups.setdefault((int(r["n_robots"]), float(r["v_lim"]), r["strategy"]), []).append(r)
    table = []
    for (n, v, s), rs in sorted(groups.items()):
        conv = np.array([_f(r, "conv_time_s") for r in rs])
        ok = np.isfinite(conv)
        energy = np.array([_f(r, "energy") for r in rs])
        table.append({"n_robots": n, "v_lim": v, "strategy": s, "cases": len(rs), "converged": ok.mean(),
                      "median_conv_s": float(np.median(conv[ok])) if ok.any() else math.inf,
                      "q90_conv_s": float(np.percentile(conv[ok], 90)) if ok.any() else math.inf,
                      "median_energy": float(np.median(energy[ok])) if ok.any() else math.nan,
                      "median_solve_ms": float(np.median([_f(r, "mean_solve_ms") for r in rs])),
                      "fallbacks": int(sum(int(r["fallbacks"]) for r in rs))})
    return table


def paired_claims(rows: list[dict]) -> list[dict]:
    """Per (N, v_lim): on the same start, how often distance beats centroid (claim 1: faster and
    with less energy; claim 2: distance converges while centroid does not or takes > 2x)."""
    index = {(int(r["n_robots"]), float(r["v_lim"]), int(r["repetition"]), r["strategy"]): r for r in rows}
    out = []
    for n, v in sorted({(k[0], k[1]) for k in index}):
        reps = sorted({k[2] for k in index if k[0] == n and k[1] == v})
        pairs = [(index.get((n, v, k, "distance")), index.get((n, v, k, "centroid"))) for k in reps]
        pairs = [(d, c) for d, c in pairs if d is not None and c is not None]
        if not pairs:
            continue
        c1 = [(_f(d, "conv_time_s") < _f(c, "conv_time_s")) and (_f(d, "energy") < _f(c, "energy")) for d, c in pairs]
        c2 = [math.isfinite(_f(d, "conv_time_s")) and (not math.isfinite(_f(c, "conv_time_s"))
                                                       or _f(c, "conv_time_s") > 2 * _f(d, "conv_time_s"))
              for d, c in pairs]
        out.append({"n_robots": n, "v_lim": v, "pairs": len(pairs), "claim1_faster_and_cheaper": float(np.mean(c1)),
                    "claim2_holds_formation": float(np.mean(c2))})
    return out


def _fmt(v):
    if isinstance(v, float):
        return "—" if math.isnan(v) else ("not converged" if math.isinf(v) else f"{v:.3g}")
    return str(v)


def report(directory: str | Path) -> str:
    """Write ``report.md``, ``summary.csv`` and the figures into ``directory``; returns the report."""
    from . import plotting

    directory = Path(directory)
    rows = read_results(directory)
    if not rows:
        raise InvalidInputError("DIR", f"no results.csv with rows in {str(directory)!r}")
    table, claims = summary(rows), paired_claims(rows)
    lines = [f"# Sweep report ({len(rows)} cases)", "",
             "| N | v_lim | strategy | cases | converged | median conv. [s] | 90th pct conv. [s] | median energy "
             "| median solve [ms] | fallbacks |", "|---|---|---|---|---|---|---|---|---|---|"]
    for t in table:
        lines.append(f"| {t['n_robots']} | {t['v_lim']:g} | {t['strategy']} | {t['cases']} | {t['converged']:.0%} "
                     f"| {_fmt(t['median_conv_s'])} | {_fmt(t['q90_conv_s'])} | {_fmt(t['median_energy'])} "
                     f"| {t['median_solve_ms']:.2f} | {t['fallbacks']} |")
    lines += ["", "## The paper's claims on paired starts", "",
              "| N | v_lim | pairs | distance faster and cheaper | distance holds, centroid fails or > 2x |",
              "|---|---|---|---|---|"]
    for c in claims:
        lines.append(f"| {c['n_robots']} | {c['v_lim']:g} | {c['pairs']} | {c['claim1_faster_and_cheaper']:.0%} "
                     f"| {c['claim2_holds_formation']:.0%} |")
    text = "\n".join(lines) + "\n"
    atomic_write_text(directory / "report.md", text)
    write_table(directory / "summary.csv", table, list(table[0]), digits=3)

    plt = plotting.plt
    sizes = sorted({int(r["n_robots"]) for r in rows})
    v_lims = sorted({float(r["v_lim"]) for r in rows})
    for metric, label, name in (("conv_time_s", "convergence time [s]", "conv_time"),
                                ("energy", "convergence energy", "energy"),
                                ("mean_solve_ms", "mean solve time per sample [ms]", "solve_time")):
        fig, axes = plt.subplots(1, len(sizes), figsize=(3.6 * len(sizes), 3.2), constrained_layout=True,
                                 squeeze=False)
        for ax, n in zip(axes[0], sizes):
            data, labels, colors = [], [], []
            for v in v_lims:
                for s in ("distance", "centroid"):
                    vals = [_f(r, metric) for r in rows if int(r["n_robots"]) == n and float(r["v_lim"]) == v
                            and r["strategy"] == s and math.isfinite(_f(r, "conv_time_s"))]
                    data.append(vals or [np.nan])
                    labels.append(f"{s[0]}\n{v:g}")
                    colors.append(plotting.STRATEGY_COLORS[s])
            parts = ax.boxplot(data, patch_artist=True, tick_labels=labels, showfliers=True)
            for patch, color in zip(parts["boxes"], colors):
                patch.set_facecolor(color)
                patch.set_alpha(0.4)
            ax.set_title(f"N = {n} (converged runs)")
            ax.set_xlabel("strategy (d/c), v_lim [m/s]")
            if metric == "mean_solve_ms":
                ax.set_yscale("log")
        axes[0, 0].set_ylabel(label)
        plotting.save_png(fig, directory / f"{name}.png")
    fig, ax = plt.subplots(figsize=(6.0, 3.2), constrained_layout=True)
    width = 0.8 / (2 * len(sizes))
    for i, n in enumerate(sizes):
        for j, s in enumerate(("distance", "centroid")):
            rates = [next((t["converged"] for t in table if t["n_robots"] == n and t["v_lim"] == v
                           and t["strategy"] == s), np.nan) for v in v_lims]
            ax.bar(np.arange(len(v_lims)) + (2 * i + j) * width, rates, width, color=plotting.STRATEGY_COLORS[s],
                   alpha=0.4 + 0.6 * (i + 1) / len(sizes), label=f"{s}, N = {n}")
    ax.set_xticks(np.arange(len(v_lims)) + 0.4 - width / 2, [f"{v:g}" for v in v_lims])
    ax.set_xlabel("v_lim [m/s]")
    ax.set_ylabel("fraction converged")
    ax.legend(fontsize=7, ncol=2)
    plotting.save_png(fig, directory / "success.png")
    return text
