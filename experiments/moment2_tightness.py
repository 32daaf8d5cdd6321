"""Tightness of the order-2 moment bound on the generated instance set (N = 3 instances).

    python experiments/moment2_tightness.py INSTANCES_DIR OUT_DIR [--every K]

For every K-th N = 3 instance of a set written by ``relaxmpc instances generate``: the moment2
bound (Clarabel, exact SOS certificate), shor-rlt for reference, and the best known value J*
(the best of IPOPT's multi-start mode and multi-start SCP). Writes moment2.csv and moment2.md.
"""

from __future__ import annotations

import argparse
import csv
import io
from pathlib import Path

import numpy as np
from tqdm import tqdm

import relaxmpc as rm
from relaxmpc.instances import atomic_write_text


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("instances", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--every", type=int, default=8)
    args = parser.parse_args()
    with open(args.instances / "manifest.csv", newline="") as f:
        entries = [r for r in csv.DictReader(f) if r["n_robots"] == "3"][:: args.every]
    rows = []
    for entry in tqdm(entries, desc="moment2"):
        problem = rm.load_instance(args.instances / entry["file"])
        best = min(rm.solve(problem, method="ipopt", starts="best").objective,
                   rm.solve(problem, method="scp-multistart").objective)
        m2, rlt = rm.bound(problem, "moment2"), rm.bound(problem, "shor-rlt")
        rows.append({"id": entry["id"], "source": entry["source"], "best_known": best,
                     "moment2_lb": m2.lower_bound, "moment2_certified": m2.certified,
                     "moment2_gap": (best - m2.lower_bound) / max(1.0, best), "moment2_time_s": m2.solve_time,
                     "shor_rlt_lb": rlt.lower_bound, "shor_rlt_gap": (best - rlt.lower_bound) / max(1.0, best)})
    args.out.mkdir(parents=True, exist_ok=True)
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_text(args.out / "moment2.csv", buffer.getvalue())
    gaps = np.array([r["moment2_gap"] for r in rows])
    rlt_gaps = np.array([r["shor_rlt_gap"] for r in rows])
    times = np.array([r["moment2_time_s"] for r in rows])
    text = "\n".join([
        f"# moment2 tightness ({len(rows)} N = 3 instances, every {args.every}th)", "",
        "| relaxation | certified | median gap | worst gap | gap <= 1e-4 | median time [s] |",
        "|---|---|---|---|---|---|",
        f"| moment2 | {sum(r['moment2_certified'] for r in rows)}/{len(rows)} | {np.median(gaps):.1e} | "
        f"{gaps.max():.1e} | {int(np.sum(gaps <= 1e-4))}/{len(rows)} | {np.median(times):.1f} |",
        f"| shor-rlt | | {np.median(rlt_gaps):.1e} | {rlt_gaps.max():.1e} | "
        f"{int(np.sum(rlt_gaps <= 1e-4))}/{len(rows)} | |",
        "", "Gap: `(J* - LB) / max(1, J*)` against the best known J*.", ""])
    atomic_write_text(args.out / "moment2.md", text)
    print(text)


if __name__ == "__main__":
    main()
