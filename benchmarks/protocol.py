"""The paper's full simulation protocol through ``tunnelreport evaluate`` (Figure 7, Table 5), timed.

Full protocol (PAPER.md section 3): methods ours, wall-following, reconstruction; d_sensed 1.5 / 2.5 / 3.5 m;
10 runs x 1750 s each (90 runs), plus one oracle run per scenario for ``oracle_ratio``. Target (issue 3):
within 30 minutes on the 2-core machine. ``--runs`` / ``--duration`` give a reduced protocol.

It prints Table 5 beside the paper, then the quality checks of issue 3 at the final time (ours >= wall
following and > reconstruction in voxels sensed in every scenario; ours' exploration against the paper's
row; the oracle ratio) and ends with one JSON line.

Usage: ``.venv/bin/python benchmarks/protocol.py [--runs 10] [--duration 1750] [--out DIR] [--workers N]``.
Finished runs in DIR are kept and skipped, so an interrupted protocol resumes.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--duration", type=float, default=1750.0)
    ap.add_argument("--methods", default="ours,wall-following,reconstruction")
    ap.add_argument("--d-sensed", default="1.5,2.5,3.5")
    ap.add_argument("--out", type=Path, default=Path("evaluation-protocol"))
    ap.add_argument("--workers", type=int, default=None, help="local Dask cluster instead of the process pool")
    ap.add_argument("--processes", type=int, default=None)
    args = ap.parse_args()
    cmd = [sys.executable, "-m", "tunnelreport.cli", "evaluate", "--methods", args.methods, "--d-sensed",
           args.d_sensed, "--runs", str(args.runs), "--duration", str(args.duration), "-o", str(args.out), "--json"]
    if args.workers:
        cmd += ["--workers", str(args.workers)]
    if args.processes:
        cmd += ["--processes", str(args.processes)]
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, stdout=subprocess.PIPE, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode not in (0, 1):
        sys.exit(proc.returncode)
    summary = json.loads(proc.stdout)
    from tunnelreport.evaluate.report import format_table5

    rows = summary["table5"]
    print(format_table5(rows))
    by = {(r["method"], r["d_sensed"]): r for r in rows}
    checks = {}
    for d in sorted({r["d_sensed"] for r in rows}):
        ours, wf, rc = (by.get((m, d)) for m in ("ours", "wall-following", "reconstruction"))
        # the onboard count (the paper's) and the true-surface one: on drifting odometry a wall flown again is
        # mapped again as an offset layer, and wall following flies its walls for 3 km (docs/metrics.md)
        for suffix, key in (("", "voxels_sensed_mean"), ("_true", "voxels_sensed_true_mean")):
            if ours and wf and ours.get(key) is not None and wf.get(key) is not None:
                checks[f"ours_ge_wall_following{suffix}_{d:g}"] = ours[key] >= wf[key]
            if ours and rc and ours.get(key) is not None and rc.get(key) is not None:
                checks[f"ours_gt_reconstruction{suffix}_{d:g}"] = ours[key] > rc[key]
        if ours and ours.get("paper_pct") is not None:
            checks[f"ours_exploration_ge_paper_{d:g}"] = ours["exploration_pct_mean"] >= ours["paper_pct"]
        if ours and ours.get("oracle_ratio_mean") is not None:
            checks[f"ours_oracle_ratio_ge_0.9_{d:g}"] = ours["oracle_ratio_mean"] >= 0.9
    for k, v in checks.items():
        print(f"{k}: {'yes' if v else 'no'}")
    n_runs = len(summary["runs"])
    out = {"protocol_wall_s": round(wall, 1), "runs": n_runs, "runs_per_method_scenario": args.runs,
           "duration_s": args.duration, "skipped": summary["protocol"].get("skipped"),
           "within_30_min": wall <= 1800.0, "loadavg_before": load0[0], "loadavg_after": os.getloadavg()[0],
           "table5": {f"{r['method']}@{r['d_sensed']:g}": {
               "exploration_pct": r["exploration_pct_mean"], "exploration_observed_pct":
               r.get("exploration_observed_pct_mean"), "paper": r["paper_pct"],
               "voxels_sensed": r["voxels_sensed_mean"], "oracle_ratio": r["oracle_ratio_mean"]} for r in rows},
           "checks": checks, "failures": summary.get("failures", [])}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
