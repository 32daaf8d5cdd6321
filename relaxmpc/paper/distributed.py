"""The distributed distance MPC against the centralized one (the paper's last perspective):
``relaxmpc reproduce`` writes ``DIR/extensions/distributed.csv``, ``distributed.png`` and a section
of ``extensions/README.md``.

Scenarios: the paper's (v_lim 5 and 2.3), the five-robot one and a transient grid of N = 20 robots
(perturbed start). For each, the centralized distance MPC from the warm start (the baseline rows)
and the three coordination schemes with 1, 3, 10 rounds per sample and rounds until convergence,
in-process; on the paper scenario also more round counts, delayed and lost robot-to-robot messages,
and the Zenoh transport (one OS process per follower). Written through the public API only.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

import relaxmpc as rm
from relaxmpc import plotting
from relaxmpc.runs import Run, run_all
from relaxmpc.studies.transient import grid_formation

COLUMNS = ["scenario", "coordination", "transport", "rounds", "delay_samples", "loss_probability", "conv_time_s",
           "energy", "final_error_m", "closed_loop_cost", "mean_rounds", "max_local_solve_ms",
           "messages_per_sample", "bytes_per_sample", "j_gap_median", "j_gap_p95", "j_gap_within_1e-4",
           "j_gap_abs_within_1e-4"]
TIMING_COLUMNS = ("max_local_solve_ms",)  # wall-clock: not compared with the committed file
SCHEMES = ("admm", "gauss-seidel", "jacobi")
ROUNDS = (1, 3, 10, "converged")
PAPER_ROUNDS = (1, 2, 3, 5, 10, 20, "converged")  # the paper scenario: how many rounds reach 1 %
LINKS = ((1, 0.0), (0, 0.2), (1, 0.2))  # (delay_samples, loss_probability) of the degraded rows
DURATIONS = {"paper-v5": 2.0, "paper-v2.3": 3.0, "five-robots": 2.0, "transient-N20": 0.25}
SOLVE_MODE = "warm-start"  # the centralized rows start from the warm start, as every robot does


def transient_grid(n_robots: int = 20, seed: int = 3) -> rm.Scenario:
    """A grid of ``n_robots`` (1.5 m apart) whose robots start 0.15-0.5 m off their places."""
    formation = grid_formation(n_robots)
    rng = np.random.default_rng(seed)
    angles = rng.uniform(-np.pi, np.pi, n_robots)
    offsets = rng.uniform(0.15, 0.5, n_robots)[:, None] * np.column_stack([np.cos(angles), np.sin(angles)])
    offsets[0] = 0.0
    start = rm.paper_scenario().initial_positions[0]
    return rm.paper_scenario(formation=formation, initial_positions=start + formation.positions + offsets,
                             name=f"transient-N{n_robots}")


def scenarios() -> dict:
    """The study's scenarios by their ``scenario`` column."""
    from relaxmpc.paper.scenarios import five_robot_scenario

    base = {"paper-v5": rm.paper_scenario(5.0), "paper-v2.3": rm.paper_scenario(2.3),
            "five-robots": five_robot_scenario(5.0), "transient-N20": transient_grid(20)}
    return {name: sc.with_(duration=DURATIONS[name], solve_mode=SOLVE_MODE) for name, sc in base.items()}


def _run(name: str, sc: rm.Scenario, coordination: str, rounds, transport: str = "inproc", delay: int = 0,
         loss: float = 0.0) -> Run:
    tags = {"experiment": "distributed", "scenario": name, "coordination": coordination, "transport": transport,
            "rounds": rounds, "delay_samples": delay, "loss_probability": loss}
    if coordination == "centralized":
        return Run(sc, "distance", keep_log=True, tags=tags)
    settings = {"coordination": coordination, "rounds": rounds, "transport": transport, "delay_samples": delay,
                "loss_probability": loss, "seed": 11}
    return Run(sc.with_(distributed=settings), "distributed-distance", keep_log=True, tags=tags)


def distributed_runs(include_zenoh: bool = True) -> list[Run]:
    """Every run of the study, in table order."""
    runs = []
    for name, sc in scenarios().items():
        runs.append(_run(name, sc, "centralized", "converged"))
        for scheme in SCHEMES:
            for rounds in (PAPER_ROUNDS if name == "paper-v5" else ROUNDS):
                runs.append(_run(name, sc, scheme, rounds))
    sc = scenarios()["paper-v5"]
    for scheme in ("admm", "gauss-seidel"):
        for rounds in (3, "converged"):
            for delay, loss in LINKS:
                runs.append(_run("paper-v5", sc, scheme, rounds, delay=delay, loss=loss))
    if include_zenoh:
        for scheme, rounds in (("admm", "converged"), ("gauss-seidel", 3)):
            runs.append(_run("paper-v5", sc, scheme, rounds, transport="zenoh"))
    return runs


def row(run: Run, metrics: dict, log) -> dict:
    """One CSV row from a finished run."""
    out = {c: run.tags.get(c) for c in ("scenario", "coordination", "transport", "rounds", "delay_samples",
                                        "loss_probability")}
    out.update({c: metrics[c] for c in ("conv_time_s", "energy", "final_error_m")})
    out["closed_loop_cost"] = float(sum(r["objective"] for r in log.solver))
    records = [r["distributed"] for r in log.solver if "distributed" in r]  # a raised sample has none
    if run.tags["coordination"] == "centralized":
        steady = [r["solve_time"] for r in log.solver[1:]]
        out.update(mean_rounds=math.nan, max_local_solve_ms=1e3 * max(steady, default=math.nan),
                   messages_per_sample=0.0, bytes_per_sample=0.0, j_gap_median=math.nan, j_gap_p95=math.nan)
        out["j_gap_within_1e-4"] = out["j_gap_abs_within_1e-4"] = math.nan
        return out
    gaps = np.array([r["j_gap"] for r in records if "j_gap" in r], dtype=float)
    if not records or not gaps.size:  # every sample raised (the metrics hold the first error): a row of NaN
        out.update({c: math.nan for c in COLUMNS[10:]})
        return out
    out.update(
        mean_rounds=float(np.mean([r["rounds"] for r in records])),
        # the first sample loads the compiled kernels into each process: left out of the timing
        max_local_solve_ms=1e3 * max((r["max_local_solve_s"] for r in records[1:]), default=math.nan),
        messages_per_sample=float(np.mean([r["messages"] for r in records])),
        bytes_per_sample=float(np.mean([r["bytes"] for r in records])),
        j_gap_median=float(np.median(gaps)), j_gap_p95=float(np.percentile(gaps, 95)))
    # no worse than the centralized SCP by more than 1e-4 (a lower J, another stationary point, counts),
    # and the strict reading: |gap| <= 1e-4
    out["j_gap_within_1e-4"] = float(np.mean(gaps <= 1e-4))
    out["j_gap_abs_within_1e-4"] = float(np.mean(np.abs(gaps) <= 1e-4))
    return out


def rows(runs: list[Run], outs: list) -> list[dict]:
    """The study's rows from finished runs."""
    return [row(run, m, log) for run, (m, log) in zip(runs, outs)]


def claims(table: list[dict]) -> dict:
    """The issue's targets, evaluated on the table."""
    by = {(r["scenario"], r["coordination"], r["transport"], str(r["rounds"]), r["delay_samples"],
           r["loss_probability"]): r for r in table}
    out: dict = {}
    for name in DURATIONS:
        for scheme in SCHEMES:
            r = by.get((name, scheme, "inproc", "converged", 0, 0.0))
            if r is not None:
                out[f"within_1e-4_{name}_{scheme}"] = (f"{r['j_gap_within_1e-4']:.3f} no worse, "
                                                       f"{r['j_gap_abs_within_1e-4']:.3f} |gap|")
    central = by[("paper-v5", "centralized", "inproc", "converged", 0, 0.0)]
    for scheme in SCHEMES:
        def close(r, tol):
            return all(abs(r[c] - central[c]) <= tol * abs(central[c]) for c in ("conv_time_s", "energy"))
        r3 = by[("paper-v5", scheme, "inproc", "3", 0, 0.0)]
        out[f"three_rounds_within_10pct_{scheme}"] = close(r3, 0.10)
        enough = [k for k in PAPER_ROUNDS if close(by[("paper-v5", scheme, "inproc", str(k), 0, 0.0)], 0.01)]
        out[f"rounds_for_1pct_{scheme}"] = str(enough[0]) if enough else "none"
    zen = by.get(("paper-v5", "admm", "zenoh", "converged", 0, 0.0))
    if zen is not None:
        ref = by[("paper-v5", "admm", "inproc", "converged", 0, 0.0)]
        out["zenoh_equals_inproc"] = all(zen[c] == ref[c] for c in ("conv_time_s", "energy", "closed_loop_cost"))
    return out


def figure(out: Path, runs: list[Run], outs: list) -> None:
    """``distributed.png``: the formation error of the centralized and distributed runs (3 rounds
    per sample and until convergence) on the paper scenario, and the gap of J per sample."""
    logs = {(r.tags["scenario"], r.tags["coordination"], r.tags["transport"], str(r.tags["rounds"]),
             r.tags["delay_samples"], r.tags["loss_probability"]): log for r, (_, log) in zip(runs, outs)}
    fig, axes = plotting.plt.subplots(1, 2, figsize=(10.4, 3.0), constrained_layout=True)
    cases = [("centralized", "converged")] + [(s, k) for s in SCHEMES for k in ("3", "converged")]
    chosen = [(logs[("paper-v5", c, "inproc", k, 0, 0.0)], f"{c}" + ("" if c == "centralized" else f", {k}"))
              for c, k in cases]
    plotting.error_figure([c[0] for c in chosen], [c[1] for c in chosen], title="paper scenario, v_lim 5",
                          ax=axes[0])
    ax = axes[1]
    for scheme in SCHEMES:
        for k, style in (("3", "--"), ("converged", "-")):
            log = logs[("paper-v5", scheme, "inproc", k, 0, 0.0)]
            gaps = np.abs([r["distributed"]["j_gap"] for r in log.solver])
            ax.semilogy(log.times[:len(gaps)], np.maximum(gaps, 1e-16), style, label=f"{scheme}, {k}")
    ax.axhline(1e-4, color="k", lw=0.6)
    ax.set(xlabel="t [s]", ylabel="|J - J_central| / J_central", title="gap to the centralized SCP's J")
    ax.legend(fontsize=7, ncol=2)
    plotting.save(fig, out / "distributed")


def _fmt(v, digits=3) -> str:
    if isinstance(v, float):
        if math.isnan(v):
            return "-"
        return "not converged" if math.isinf(v) else f"{v:.{digits}g}"
    return str(v)


def readme(table: list[dict], verdict: dict) -> str:
    """The README section of the study."""
    lines = ["## Distributed MPC (`distributed.csv`, `distributed.png`)", "",
             "Each follower solves its own share of the edge terms with its neighbours' communicated plans "
             "(Jacobi / Gauss-Seidel best responses) or copies of them (consensus ADMM); `j_gap` is the relative "
             "gap of the fleet's plan's J to the centralized SCP's J from the same warm start at the same state.",
             "", "| scenario | coordination | transport | rounds | delay | loss | conv. time [s] | energy | "
             "Σ J | mean rounds | msgs/sample | gap median | gap p95 | gap ≤ 1e-4 | abs. gap ≤ 1e-4 |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in table:
        lines.append(f"| {r['scenario']} | {r['coordination']} | {r['transport']} | {r['rounds']} | "
                     f"{r['delay_samples']} | {r['loss_probability']:g} | {_fmt(r['conv_time_s'])} | "
                     f"{_fmt(r['energy'], 4)} | {_fmt(r['closed_loop_cost'], 4)} | {_fmt(r['mean_rounds'])} | "
                     f"{_fmt(r['messages_per_sample'])} | {_fmt(r['j_gap_median'], 2)} | {_fmt(r['j_gap_p95'], 2)} | "
                     f"{_fmt(r['j_gap_within_1e-4'], 3)} | {_fmt(r['j_gap_abs_within_1e-4'], 3)} |")
    lines += ["", "Targets, as measured:", ""]
    lines += [f"- `{k}`: {v}" for k, v in verdict.items()]
    lines += ["", "What the numbers say:", ""] + reading(table)
    return "\n".join(lines) + "\n"


def reading(table: list[dict]) -> list[str]:
    """The README's reading of the table, its numbers taken from the rows."""
    by = {(r["scenario"], r["coordination"], r["transport"], str(r["rounds"]), r["delay_samples"],
           r["loss_probability"]): r for r in table}

    def get(scheme, rounds, scenario="paper-v5", transport="inproc", delay=0, loss=0.0):
        return by[(scenario, scheme, transport, str(rounds), delay, loss)]

    c, a, g, j = (get("centralized", "converged"), get("admm", "converged"), get("gauss-seidel", "converged"),
                  get("jacobi", "converged"))
    five, n20 = get("admm", "converged", "five-robots"), get("admm", "converged", "transient-N20")
    three = {s: get(s, 3) for s in SCHEMES}
    d_gs, d_admm, l_gs = get("gauss-seidel", 3, delay=1), get("admm", 3, delay=1), get("gauss-seidel", 3, loss=0.2)

    def run(r):
        conv = "never converges" if math.isinf(r["conv_time_s"]) else f"{r['conv_time_s']:.2f} s"
        return f"{conv} / {r['energy']:.1f}"

    out = [
        f"- Until convergence, consensus ADMM plans what the centralized SCP plans from the same warm start: on the "
        f"paper scenario {a['j_gap_within_1e-4']:.0%} of the samples are within 1e-4 (median gap "
        f"{a['j_gap_median']:.1e}) and the closed loop is the centralized one ({run(a)}, Σ J "
        f"{a['closed_loop_cost']:.1f} against {run(c)}, {c['closed_loop_cost']:.1f}). The best-response schemes "
        f"stop earlier: Gauss-Seidel is block-coordinate descent, and its plan changes fall below the tolerance "
        f"while J is still above the stationary value ({g['j_gap_within_1e-4']:.0%} within 1e-4); damped Jacobi "
        f"lands on other stationary points, often lower ones (Σ J {j['closed_loop_cost']:.1f}: the region of the "
        "multi-start centralized loop of Table II's modes).",
        f"- The 95 % target elsewhere: the five-robot scenario (complete graph, three follower neighbours per "
        f"robot) has {five['j_gap_within_1e-4']:.0%} of its samples within 1e-4 "
        f"({'met' if five['j_gap_within_1e-4'] >= 0.95 else 'not met'}) and the transient N = 20 grid "
        f"{n20['j_gap_within_1e-4']:.0%} ({'met' if n20['j_gap_within_1e-4'] >= 0.95 else 'not met'}; ADMM, "
        f"mean {n20['mean_rounds']:.0f} rounds of at most {rm.DistributedSettings().max_rounds}, gap p95 "
        f"{n20['j_gap_p95']:.1e}). The N = 20 runs last {DURATIONS['transient-N20']:g} s to keep `relaxmpc "
        "reproduce` bounded: every sample is a transient one.",
        "- Three rounds per sample, against the centralized " + run(c) + ": "
        + ", ".join(f"{s} {run(three[s])}" for s in SCHEMES) + ".",
        f"- A one-sample delay of the robot-to-robot messages breaks the coordination: a message of this sample's "
        f"rounds is usable only at the next sample, so the rounds inside a sample bring no news and each robot "
        f"answers its neighbours' one-sample-old plans; the answers oscillate (Gauss-Seidel {run(d_gs)}, ADMM "
        f"{run(d_admm)}). Losing 20 % of the messages costs far less (Gauss-Seidel, 3 rounds: {run(l_gs)}).",
    ]
    z = by.get(("paper-v5", "admm", "zenoh", "converged", 0, 0.0))
    if z is not None:
        same = all(z[k] == a[k] for k in COLUMNS if k not in TIMING_COLUMNS + ("transport",))
        out.append(f"- The Zenoh rows (one OS process per follower) {'equal' if same else 'differ from'} the "
                   "in-process rows in every column but the timing one.")
    return out


def run_distributed(out: Path, workers: int | None = None, progress: bool = True, cache: Path | None = None) -> dict:
    """Run the study, write ``distributed.csv`` and the figure into ``out``; returns
    ``{"table", "claims", "readme", "skipped"}``."""
    from relaxmpc.results import write_table

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    zenoh = zenoh_available()
    runs = distributed_runs(include_zenoh=zenoh)
    outs = run_all(runs, workers, progress, desc="distributed", cache=cache)
    table = rows(runs, outs)
    write_table(out / "distributed.csv", table, COLUMNS, digits=6)
    figure(out, runs, outs)
    verdict = claims(table)
    skipped = "" if zenoh else ("the Zenoh rows of distributed.csv, because eclipse-zenoh is not installed "
                                "(pip install -e \".[zenoh]\" adds it)")
    return {"table": table, "claims": verdict, "readme": readme(table, verdict), "skipped": skipped}


def zenoh_available() -> bool:
    """Whether the Zenoh transport can run here."""
    try:
        import zenoh  # noqa: F401
    except ImportError:
        return False
    return True
