"""Markdown reports of the paper reproduction: Table II, Table III and the index of paper_figs/."""

from __future__ import annotations

import math
from pathlib import Path

from ..io import atomic_write_text
from .modes import STAGES

PAPER_TABLE2 = {"distance": (0.45, 42.0), "centroid": (1.05, 91.0)}


def _num(value, digits: int = 3) -> str:
    if isinstance(value, float) and math.isinf(value):
        return "not converged"
    return f"{value:.{digits}f}" if isinstance(value, float) else str(value)


def _row(rows, strategy, v_lim):
    return next(r for r in rows if r["strategy"] == strategy and r["v_lim"] == v_lim)


def table2_markdown(rows: list[dict], claims: dict, paper=None) -> str:
    """Table II as Markdown (measured beside the paper's values) and the paper's two claims evaluated."""
    paper = PAPER_TABLE2 if paper is None else paper
    lines = [
        "| strategy | v_lim [m/s] | conv. time [s] (paper) | energy (paper) | final error [m] "
        "| max leader distance [m] | mean solve [ms] |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        p_time, p_energy = paper.get(r["strategy"], (None, None)) if r["v_lim"] == 5.0 else (None, None)
        t = _num(r["conv_time_s"], 2) + (f" ({p_time})" if p_time is not None else "")
        e = _num(r["energy"], 1) + (f" ({p_energy:g})" if p_energy is not None else "")
        lines.append(f"| {r['strategy']} | {r['v_lim']:g} | {t} | {e} | {r['final_error_m']:.4f} "
                     f"| {r['max_leader_distance_m']:.3f} | {r['mean_solve_ms']:.2f} |")
    lines += ["", f"- Claim 1 (at 5 m/s distance converges faster and with less energy): "
              f"**{'holds' if claims['faster_and_cheaper_at_5'] else 'fails'}**.",
              f"- Claim 2 (at 2.3 m/s distance converges; centroid does not, or takes more than twice as "
              f"long): **{'holds' if claims['holds_formation_at_2.3'] else 'fails'}**."]
    return "\n".join(lines) + "\n"


def table3_markdown(measures: dict, measures_23: dict) -> str:
    """Table III as Markdown, with the measured shape, scale, position and orientation regulation of
    each formalism.
    """
    d, c = measures["distance"], measures["centroid"]
    d2, c2 = measures_23["distance"], measures_23["centroid"]
    return f"""# Table III, with measurements

The paper's qualitative Table III (formalism properties), with a measured value beside each property
where a closed-loop measurement fits. Measured on the paper scenario after the convergence time
(v_lim = 5 m/s; in brackets v_lim = 2.3 m/s, where the centroid strategy never converges and the
whole run is used).

| formalism | measurements | control feature | shape regulation (measured: max shape error) | scale regulation (measured: max scale error) | position regulation (measured: centroid drift w.r.t. leader in R) | orientation regulation (measured: orientation range in R) | headings | responsibility |
|---|---|---|---|---|---|---|---|---|
| absolute-position [2] | absolute positions | absolute positions | yes (not simulated) | yes (not simulated) | yes (not simulated) | yes (not simulated) | no | high |
| centroid-position [11], [12] | relative positions | positions w.r.t. centroid | yes ({c['shape_error']:.4f} [{c2['shape_error']:.4f}]) | yes ({c['scale_error']:.4f} [{c2['scale_error']:.4f}]) | no ({c['centroid_spread_m']:.3f} m [{c2['centroid_spread_m']:.3f} m]) | yes ({c['orientation_range_deg']:.1f}° [{c2['orientation_range_deg']:.1f}°]) | no (point robots) | medium |
| distance [6], [16] | neighbours' relative positions | inter-distances | yes ({d['shape_error']:.4f} [{d2['shape_error']:.4f}]) | yes ({d['scale_error']:.4f} [{d2['scale_error']:.4f}]) | no ({d['centroid_spread_m']:.3f} m [{d2['centroid_spread_m']:.3f} m]) | no ({d['orientation_range_deg']:.1f}° [{d2['orientation_range_deg']:.1f}°]) | no (point robots) | low |

Definitions (per sample after convergence; `l_e` edge lengths, `d*_e` their targets):
shape error = std of `l_e / (s d*_e)` with `s = mean(l_e / d*_e)` (zero iff the shape is right at some
scale); scale error = `|s - 1|`; centroid drift = largest distance of the fleet centroid, in frame R,
from its mean; orientation range = max - min of the bearing of follower 1 from the leader in frame R.

The measurements agree with the paper's table: both formalisms regulate shape and scale (errors below
2 % at 5 m/s), only the centroid strategy regulates the orientation (range {c['orientation_range_deg']:.0f}°
against {d['orientation_range_deg']:.0f}° for the distance strategy, whose formation turns freely
around the leader), and neither regulates position in absolute terms (the leader-follower scheme
keeps the fleet with the leader). At 2.3 m/s the centroid strategy's shape and scale errors grow to
{c2['shape_error']:.2f} and {c2['scale_error']:.2f}: with saturated inputs it cannot hold its
prescribed orientation and loses the shape too, which is the paper's Section IV-B observation.
"""


def readme_markdown(summary: dict) -> str:
    """``paper_figs/README.md``: the index of the files and what each result shows against the paper."""
    rows, five = summary["table2"], summary["five_robots"]
    d5, c5 = _row(rows, "distance", 5.0), _row(rows, "centroid", 5.0)
    f_d5, f_c5 = _row(five, "distance", 5.0), _row(five, "centroid", 5.0)
    f_d2, f_c2 = _row(five, "distance", 2.3), _row(five, "centroid", 2.3)
    compute = summary["compute"]
    ratio_lines = []
    for backend in dict.fromkeys(r["backend"] for r in compute):
        dr = next(r for r in compute if r["backend"] == backend and r["strategy"] == "distance")
        cr = next(r for r in compute if r["backend"] == backend and r["strategy"] == "centroid")
        ratio_lines.append(f"{backend}: {dr['mean_solve_ms']:.2f} / {cr['mean_solve_ms']:.3f} ms = "
                           f"{dr['mean_solve_ms'] / cr['mean_solve_ms']:.1f}x")
    energies = [r["energy"] for r in compute if r["strategy"] == "distance"]
    energy_spread = (max(energies) - min(energies)) / min(energies)
    sens = summary["sensitivity"]
    groups = {}
    for r in sens:
        groups.setdefault((r["factor"], r["value"]), r)
    fail1 = [f"{f} = {v}" for (f, v), r in groups.items() if not r["claim_5"]]
    fail2 = [f"{f} = {v}" for (f, v), r in groups.items() if not r["claim_2.3"]]
    n = len(groups)

    def sens_row(factor, value, strategy, v_lim):
        return next(r for r in sens if r["factor"] == factor and r["value"] == value
                    and r["strategy"] == strategy and r["v_lim"] == v_lim)

    straight = sens_row("path amplitude [m]", 0.0, "distance", 5.0)
    starts = [r["conv_time_s"] for r in sens if r["factor"] == "initial positions"
              and r["strategy"] == "distance" and r["v_lim"] == 5.0]
    tight = [r["conv_time_s"] for r in sens if r["factor"] == "threshold [m]" and r["value"] == 0.02
             and r["v_lim"] == 5.0]
    c2_finite = [r for r in sens if r["strategy"] == "centroid" and r["v_lim"] == 2.3
                 and math.isfinite(r["conv_time_s"]) and r["factor"] != "threshold [m]"]
    c2_note = ("never converges within 10 s" if not c2_finite else
               "never converges within 10 s except for " + ", ".join(
                   f"{r['factor']} = {r['value']} ({r['conv_time_s']:.2f} s)" for r in c2_finite))
    return f"""# paper_figs: the reproduction of the paper's Section IV

Generated by `relaxmpc reproduce` (scenario of SPEC §4, defaults of SPEC where the paper is silent).
All CSVs except their timing columns (`*_ms`) are deterministic and checked by the test suite.

## Files

| file | what it shows | compared with the paper |
|---|---|---|
| `table2.csv`, `table2.md` | convergence time, energy, final error, max leader distance, mean solve time per strategy at v_lim 5 and 2.3 m/s | Table II: see below |
| `fig2_trajectories.png/.pdf` | v_lim = 5: path (dashed), 1.5 m corridor, trajectories, formation at t = 0, 1, 3, 5.5, 8, 10 s; distance left, centroid right | Fig. 2a |
| `fig2_inputs.png/.pdf` | v_lim = 5: follower inputs u_x (solid), u_y (dashed); distance top, centroid bottom | Fig. 2b |
| `fig3_trajectories.png/.pdf`, `fig3_inputs.png/.pdf` | the same at v_lim = 2.3 m/s | Fig. 3 |
| `compute.csv` | solve time per sample (mean, median, p95), iterations, per strategy and solver route | the "about 5x" of Section IV-A |
| `table3.md` | Table III with measured shape, scale, position and orientation regulation | Table III |
| `five_robots.csv`, `five_robots.png/.pdf` | N = 5 (Table I): regular pentagon of side 1.5 m, leader at the rear vertex, complete graph | not in the paper (its figures show 3 robots) |
| `sensitivity.csv`, `sensitivity.png/.pdf` | convergence time when one unspecified choice changes; claims evaluated per case | robustness of the paper's two claims |
| `table2_modes.csv` | Table II by solve mode (warm-start, multi-start, certified) with continuity (largest input change, orientation and handedness flips), the closed-loop cost Σ_k J_k and the samples certified globally optimal | beside Table II: see "Solve modes" below |
| `table2_certificates.csv`, `table2_certificates.json` | per sample of the multi-start runs: J, the Shor-RLT, global-method (and with `--certify` Gurobi) lower bounds, the best, the gap, the stage that certified it; the JSON records the bounds with each problem's data hash | |
| `five_robot_certificates.csv`, `five_robot_certificates.json` | the same for the five-robot loop, with Gurobi's stage (written by `relaxmpc reproduce --certify`; the committed files are that step's) | |
| `paper_match.csv`, [`paper_match.md`](paper_match.md) | the paper's open choices scanned jointly: the variants closest to all four Table II values, defensible or not | Table II |
| `extensions/` ([README](extensions/README.md)) | the paper's perspectives as experiments: orientation regulation (`orientation.csv`), offset-free MPC (`integral_action.csv`), unicycle followers (`unicycle.csv`), the absolute formalism (`absolute.csv`), imperfect communication (`communication.csv`), the distributed MPC against the centralized one (`distributed.csv`), a figure each | Section V's future work (the distributed MPC is its last perspective) and Table III's third row, which the paper does not simulate |

## Table II

{table2_markdown(rows, summary['claims'])}
**Differences explained.** The centroid strategy's convergence time matches the paper
({c5['conv_time_s']:.2f} s against 1.05 s); the distance strategy converges in {d5['conv_time_s']:.2f} s against
0.45 s, and both energies are higher than the paper's ({d5['energy']:.0f} and {c5['energy']:.0f} against 42 and 91;
the ratio centroid/distance is {c5['energy'] / d5['energy']:.2f} here, 2.17 in the paper). The paper does not give
the initial leader heading, the initial inputs, the convergence threshold or the exact formation
orientation, and the sensitivity study shows that these move the numbers by as much as the gap: with a
straight path (amplitude 0) the distance strategy converges in {straight['conv_time_s']:.2f} s with energy
{straight['energy']:.0f}, and other initial placements give {min(starts):.2f}-{max(starts):.2f} s. The threshold
matters most: at 0.02 m instead of 0.05 m the strategies "converge" only after
{min(tight):.2f}-{max(tight):.2f} s, because the formation error oscillates around 0.02 m along the curved
path (final error {d5['final_error_m']:.4f} m, larger in the bends).

## Solve modes

{modes_markdown(summary['modes'], summary['certificates'])}{five_certificates_markdown(summary.get('five_certificates'))}
## Solve times

Distance-to-centroid ratio of mean solve time per sample: {'; '.join(ratio_lines)}. The paper
reports about 5x. Here the distance SCP solves about {compute[0]['mean_iterations']:.0f} QPs per sample
(warm-started, converged to 1e-12 relative predicted decrease), each of the same size as the centroid
strategy's single QP, so the ratio tracks the SCP iteration count; the paper's generic interior-point NLP solver
(unspecified tolerance) against a QP solver gives a smaller ratio. All routes reach the same closed
loop: convergence times {'equal' if len(set(r['conv_time_s'] for r in compute if r['strategy'] == 'distance')) == 1
else 'differ'} across routes, energies within {energy_spread:.1e} relative (`compute.csv`).

## Five robots

| strategy | v_lim | conv. time [s] | energy | final error [m] |
|---|---|---|---|---|
| distance | 5 | {_num(f_d5['conv_time_s'], 2)} | {f_d5['energy']:.1f} | {f_d5['final_error_m']:.4f} |
| centroid | 5 | {_num(f_c5['conv_time_s'], 2)} | {f_c5['energy']:.1f} | {f_c5['final_error_m']:.4f} |
| distance | 2.3 | {_num(f_d2['conv_time_s'], 2)} | {f_d2['energy']:.1f} | {f_d2['final_error_m']:.4f} |
| centroid | 2.3 | {_num(f_c2['conv_time_s'], 2)} | {f_c2['energy']:.1f} | {f_c2['final_error_m']:.4f} |

With five robots starting on one line, the centroid strategy needs its prescribed orientation and
position for each robot and takes {_num(f_c5['conv_time_s'], 2)} s at 5 m/s; the distance strategy picks the
nearest rotation of the pentagon and converges in {_num(f_d5['conv_time_s'], 2)} s. Claim 1
{'holds' if summary['five_claims']['faster_and_cheaper_at_5'] else 'fails'} and claim 2
{'holds' if summary['five_claims']['holds_formation_at_2.3'] else 'fails'} with five robots.

## Sensitivity of the claims

{n} cases (one factor changed at a time: 6 random initial placements, apex angle 60-120°,
followers ahead or behind the leader, path amplitude 0-3 m, convergence threshold 0.02-0.1 m).
Claim 1 holds in {sum(r['claim_5'] for r in groups.values())}/{n} cases; it fails for
{', '.join(fail1) if fail1 else 'none'}. Claim 2 holds in {sum(r['claim_2.3'] for r in groups.values())}/{n}
cases{'; it fails for ' + ', '.join(fail2) if fail2 else ''}.
With the followers *behind* the leader the centroid strategy's targets lie on the side the
followers start from, and it converges with less energy than the distance strategy: the
paper's first claim depends on the formation being placed ahead (SPEC §4's choice, made from the
paper's Fig. 3 discussion). At 2.3 m/s the centroid strategy {c2_note}, while the distance strategy
converges in every case.
"""


def modes_markdown(rows: list[dict], samples: list[dict]) -> str:
    """The solve-mode table and what it shows (``samples``: the per-sample certificates)."""
    get = {(r["mode"], r["strategy"], r["v_lim"]): r for r in rows}
    lines = ["| mode | strategy | v_lim | conv. time [s] | energy | Σ_k J_k | max Δu [m/s] | flips (orient./hand.) "
             "| samples certified |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["strategy"] == "centroid" and r["mode"] != "certified":
            continue
        cert = f"{r['samples_certified']}/{r['samples_total']} (transient {r['transient_certified']}/" \
               f"{r['transient_samples']})" if r["mode"] == "certified" else ""
        lines.append(f"| {r['mode'] if r['strategy'] == 'distance' else 'all (convex)'} | {r['strategy']} | "
                     f"{r['v_lim']:g} | {_num(r['conv_time_s'], 2)} | {r['energy']:.1f} | {r['closed_loop_cost']:.1f} | "
                     f"{r['max_input_change']:.3f} | {r['orientation_flips']}/{r['handedness_flips']} | {cert} |")
    w5, m5 = get[("warm-start", "distance", 5.0)], get[("multi-start", "distance", 5.0)]
    w2, m2 = get[("warm-start", "distance", 2.3)], get[("multi-start", "distance", 2.3)]
    c5, c2 = get[("certified", "distance", 5.0)], get[("certified", "distance", 2.3)]
    drop = [1 - m["closed_loop_cost"] / w["closed_loop_cost"] for w, m in ((w5, m5), (w2, m2))]
    stage_text = _stage_text(samples, optional=("gurobi",))  # Gurobi's stage runs only with --certify
    open_steady = [x for x in samples if not x["certified"] and not x["transient"]]
    min_margin = min(s["objective"] - s["lower_bound"] for s in samples if math.isfinite(s["lower_bound"]))
    return "\n".join(lines) + f"""

Solving every sample from the method's default starts instead of the warm start alone lowers the
closed-loop cost Σ_k J_k by {100 * drop[0]:.0f} % at 5 m/s and {100 * drop[1]:.0f} % at 2.3 m/s, converges sooner
({_num(m5['conv_time_s'], 2)} s against {_num(w5['conv_time_s'], 2)} s at 5 m/s) with less energy
({m5['energy']:.1f} against {w5['energy']:.1f}), and is as smooth: the largest input change between samples
is {m5['max_input_change']:.3f} m/s in both modes (the rate limit, reached in the first samples), and no run
switches orientation or handedness after the formation has formed. The reason given before for one start
(the plan "would jump between mirror-image basins") is not borne out, so the closed loop's default is now
`solve_mode="multi-start"`; the Section IV runs above keep the warm-start mode so that Table II is
unchanged. The multi-start runs reach the formation's mirror image of the warm-start runs (the handedness
of the SPEC's P*), a basin the warm start never leaves.

Certificates: per sample the cheapest bound first, Shor-RLT, then relaxmpc's global method (its exact
bound, at most 10 s, warm-started from the loop's answer) where Shor-RLT does not certify, and with
`--certify` Gurobi's dual bound where both leave the sample open; a sample counts when
J - LB ≤ 1e-4 |J| or J - LB ≤ 1e-6 for the loop's own J. {c5['samples_certified']}/{c5['samples_total']}
samples are certified at 5 m/s and {c2['samples_certified']}/{c2['samples_total']} at 2.3 m/s (transient:
{c5['transient_certified']}/{c5['transient_samples']} and {c2['transient_certified']}/{c2['transient_samples']}); by stage: {stage_text}.
{_open_text(open_steady)}Uncertified is not suboptimal: no bound exceeds the multi-start SCP's J
(smallest J - LB over all samples: {min_margin:.2e}).
"""


def five_certificates_markdown(samples: list[dict] | None) -> str:
    """The five-robot loop's certified fraction (``relaxmpc reproduce --certify``), or nothing."""
    if not samples:
        return ""
    certified = sum(1 for x in samples if x["certified"])
    transient = [x for x in samples if x["transient"]]
    stages = _stage_text(samples)
    return f"""
The five-robot loop (`five_robot_certificates.csv`, by the same stages with Gurobi's): {certified}/{len(samples)}
samples certified (transient {sum(1 for x in transient if x["certified"])}/{len(transient)}); by stage: {stages}.
"""


def _stage_text(samples: list[dict], optional: tuple = ()) -> str:
    """How many samples each certificate stage certified, ``"shor-rlt 3, global 12, ..."``; a stage
    in ``optional`` is left out when it certified none."""
    counts = {stage: sum(1 for x in samples if x["certified_by"] == stage) for stage in STAGES}
    return ", ".join(f"{name} {count}" for name, count in counts.items() if count or name not in optional)


def _open_text(open_steady: list) -> str:
    if not open_steady:
        return "No steady sample stays open. "
    return (f"{len(open_steady)} steady samples stay open: the formation's nearly flat direction (turning about "
            "the leader) leaves the bound a little below J on boxes that are not small in every input. ")


def paper_match_markdown(rows: list[dict], summary: dict) -> str:
    """``paper_match.md``: the joint scan and what it shows."""
    best, best_d, default = summary["best"], summary["best_defensible"], summary["default"]

    def values(r):
        return (f"distance {_num(r['distance_conv_time_s'], 2)} s / {r['distance_energy']:.1f}, centroid "
                f"{_num(r['centroid_conv_time_s'], 2)} s / {r['centroid_energy']:.1f} "
                f"(largest error {100 * r['max_relative_error']:.1f} %)")

    effects = ["| choice | value | defensible | best score with the others defensible |", "|---|---|---|---|"]
    for e in summary["factor_effects"]:
        effects.append(f"| {e['factor']} | {e['value']} | {'yes' if e['defensible'] else 'no'} | "
                       f"{100 * e['best_score']:.1f} % |")
    return f"""# The closest reproduction of Table II

The paper's choices it leaves open were scanned **jointly** ({summary['runs']} closed-loop runs,
{summary['variants']} variants: initial inputs × leader gain × rate-limit reading × the distance MPC's solve
mode × the centroid MPC's target positions P* × convergence threshold × convergence definition ×
energy definition). A variant's score is its largest relative error over the four published values
(distance 0.45 s / 42, centroid 1.05 s / 91 at v_lim = 5 m/s). Each value is marked a defensible reading
of the text or not, with its reason (`paper_match.csv`, column `description`).

- SPEC default: {values(default)}.
- Best defensible variant: {values(best_d)}.
  {best_d['description']}.
- Best variant of all: {values(best)}.
  {best['description']}.

**Result.** {'A defensible variant is within 10 % of all four values.' if summary['within_goal'] else
'No defensible variant comes within 10 % of all four values.'} The distance strategy is matched exactly by
defensible readings (0.45 s and ~41 against 42: a leader gain of 4 1/s and a 0.1 m threshold), but
under the same readings the centroid strategy converges in ~0.9 s with energy ~113 against 91: its
energy is the value no defensible reading brings down. The variants that reach the centroid's energy
place its targets *behind* the leader (which contradicts the paper's Fig. 3 discussion, where the
robot starting on the left cannot reach its target without saturating: targets ahead), or read the
rate limit as 15 m/s per step, or start the followers moving. The published pair is consistent with a
different placement of P* than the one the text implies, or with an unreported detail of the
centroid MPC (e.g. its frame's orientation during the transient).

How much each value can bring when the other choices are picked jointly among the defensible ones:

{chr(10).join(effects)}
"""


def write_reports(out: Path, summary: dict) -> None:
    """Write ``table2.md``, ``table3.md``, ``README.md`` and ``paper_match.md`` into ``out``."""
    out = Path(out)
    atomic_write_text(out / "table2.md", "# Table II (reproduced)\n\n" + table2_markdown(summary["table2"],
                                                                                       summary["claims"]))
    atomic_write_text(out / "table3.md", table3_markdown(summary["measures"], summary["measures_2.3"]))
    atomic_write_text(out / "README.md", readme_markdown(summary))
    if "paper_match" in summary:
        atomic_write_text(out / "paper_match.md", paper_match_markdown(*summary["paper_match"]))
