"""Defects in simulation: object-level precision / recall against the ground-truth defects, size errors.

Simulates a short flight (seeded; images at ``--scale`` of the sensors' resolution), runs
``defects.pipeline.detect_flight`` and scores the merged defects against the log's
``ground_truth_defects.json`` (``pipeline.evaluate``: each defect is placed where its pixels land with
the true poses; a crack matches when that centre is within 0.15 m of the true polyline, an inlet when
within the patch radii + 0.3 m; recall over the true defects whose centre lies on lining the images
saw, and ``recall_resolvable`` over those of them a camera saw at least 1/3 px wide and 45 px long;
``localisation_error_m``: how far the logged, drifting poses put the defects). Prints figures; the last
line is JSON.

    .venv/bin/python benchmarks/defects_sim.py [--duration 15] [--scale 0.25] [--rate 2]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=15.0, help="flight duration, s")
    ap.add_argument("--scale", type=float, default=0.25, help="image scale (1 = native sensor resolution)")
    ap.add_argument("--rate", type=float, default=2.0, help="image rate, Hz")
    ap.add_argument("--cameras", default="right,thermal,left,up", help="logged cameras")
    ap.add_argument("--method", default="auto", help="crack method")
    ap.add_argument("--seed", type=int, default=None, help="simulation seed (default: the preset's)")
    args = ap.parse_args()

    from tunnelreport.defects.pipeline import DetectOptions, detect_flight
    from tunnelreport.sim.run import simulate_to_log
    from tunnelreport.sim.world import SimConfig

    with tempfile.TemporaryDirectory() as td:
        log = Path(td) / "defects_sim.mcap"
        kw = {"seed": args.seed} if args.seed is not None else {}
        t0 = time.perf_counter()
        simulate_to_log(SimConfig(duration_s=args.duration, image_scale=args.scale, image_rate_hz=args.rate,
                                  cameras=tuple(args.cameras.split(",")), **kw), log)
        t1 = time.perf_counter()
        s = detect_flight(log, Path(td) / "out", DetectOptions(method=args.method))
        t2 = time.perf_counter()
    s.pop("_defects", None)
    ev = s.get("evaluation") or {}
    print(f"flight {args.duration:g} s, scale {args.scale:g}, {args.rate:g} Hz: images {s['images']}; "
          f"simulate {t1 - t0:.1f} s, detect {t2 - t1:.1f} s")
    print(f"detections {s['counts']}; ground truth observed: {ev.get('gt_cracks_observed')} cracks, "
          f"{ev.get('gt_inlets_observed')} inlets")
    print(f"precision {ev.get('precision')}, recall {ev.get('recall')}, F1 {ev.get('f1')}; "
          f"recall over resolvable defects {ev.get('recall_resolvable')} "
          f"({ev.get('gt_cracks_resolvable')} resolvable cracks); localisation error {ev.get('localisation_error_m')}")
    print(f"crack length error {ev.get('crack_length_error_mm')}, width error {ev.get('crack_width_error_mm')}")
    out = {"precision": ev.get("precision"), "recall": ev.get("recall"), "f1": ev.get("f1"),
           "recall_resolvable": ev.get("recall_resolvable"), "gt_cracks_resolvable": ev.get("gt_cracks_resolvable"),
           "localisation_error_m": ev.get("localisation_error_m"),
           "crack_length_error_mm": ev.get("crack_length_error_mm"),
           "crack_width_error_mm": ev.get("crack_width_error_mm"),
           "counts": s["counts"], "gt_observed": ev.get("gt_observed"), "images": s["images"],
           "detect_s": round(t2 - t1, 1), "duration_s": args.duration, "image_scale": args.scale}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
