"""Benchmark of ``reconstruct``: poses vs sfm on the same images, in one run, with issue 5's figures.

Usage::

    .venv/bin/python benchmarks/reconstruct.py FLIGHT.mcap [-o DIR] [--min-spacing 0.3] [--max-frames N]
        [--register odometry|tunnel] [--no-depth-scale]
    .venv/bin/python benchmarks/reconstruct.py --synthetic [-o DIR]   # no simulator images needed

Runs ``poses`` first (frame extraction, SIFT, matching, triangulation with the logged poses), then
copies the frames and the database and runs ``sfm`` on them (features and matches are reused, so
the two model stages run on exactly the same images and matches). ``sfm`` includes its scale
check and, when the rig could not fix the scale, the second mapping with free lever arms. Prints the figures and, last,
one JSON line with ``frames``, ``registered_pct``, ``points``, ``mean_reprojection_error_px``,
``gsd_mm``, ``median_surface_error_mm``, ``drift_raw_m``, ``drift_corrected_m``,
``poses_vs_sfm_speedup`` (sfm model stage / poses model stage), ``poses_vs_sfm_speedup_total``
(including the shared extraction and matching once for each), ``s_per_image_extract`` and
``s_per_image_match``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("flight", nargs="?", type=Path)
    ap.add_argument("-o", "--out", type=Path, default=Path("/tmp/tunnelreport-bench-reconstruct"))
    ap.add_argument("--synthetic", action="store_true", help="use a synthetic textured flight (photogrammetry/"
                    "synthetic.py) instead of a simulator log")
    ap.add_argument("--duration", type=float, default=20.0, help="synthetic flight length (s)")
    ap.add_argument("--min-spacing", type=float, default=0.3)
    ap.add_argument("--max-frames", type=int, default=0)
    ap.add_argument("--max-features", type=int, default=4096)
    ap.add_argument("--cameras", default="")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--register", default="odometry", choices=["odometry", "tunnel"],
                    help="sfm anchoring: the logged trajectory, or also an ICP onto the tunnel's design surface")
    ap.add_argument("--no-depth-scale", dest="depth_scale", action="store_false",
                    help="sfm: scale from the rig or the odometry instead of the depth camera's ranges")
    args = ap.parse_args(argv)

    from tunnelreport.photogrammetry.colmap import FeatureOptions, MapperOptions, MatchOptions
    from tunnelreport.photogrammetry.frames import FrameOptions
    from tunnelreport.photogrammetry.pipeline import AlignOptions, ReconstructOptions, reconstruct

    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    flight = args.flight
    if args.synthetic:
        from tunnelreport.photogrammetry.synthetic import (
            SyntheticFlight,
            ids_camera,
            straight_tunnel_spec,
            write_flight,
        )

        flight = out / "synthetic.mcap"
        if not flight.exists():
            cams = (ids_camera("left", (0.0, 0.25, 0.05), (0.0, -10.0, 90.0)),
                    ids_camera("up", (0.0, 0.0, 0.2), (0.0, -90.0, 0.0)),
                    ids_camera("upleft", (0.0, 0.05, 0.25), (0.0, -45.0, 90.0)))
            write_flight(flight, SyntheticFlight(duration_s=args.duration, trigger_hz=2.0, scale=0.25, speed_m_s=0.5),
                         cams, straight_tunnel_spec(length_m=20.0))
    if flight is None:
        ap.error("give a FLIGHT or --synthetic")
    cams = tuple(c for c in args.cameras.split(",") if c) or None
    base = ReconstructOptions(
        frames=dataclasses.replace(FrameOptions(), cameras=cams, min_spacing_m=args.min_spacing,
                                   max_frames=args.max_frames or None),
        features=dataclasses.replace(FeatureOptions(), max_num_features=args.max_features, num_threads=args.threads),
        matching=dataclasses.replace(MatchOptions(), num_threads=args.threads),
        mapper=dataclasses.replace(MapperOptions(), num_threads=args.threads),
        alignment=dataclasses.replace(AlignOptions(), register=args.register, depth_scale=args.depth_scale))
    d_poses, d_sfm = out / "poses", out / "sfm"
    for d in (d_poses, d_sfm):
        shutil.rmtree(d, ignore_errors=True)
    sp = reconstruct(flight, d_poses, dataclasses.replace(base, mode="poses"))
    print(f"poses: {sp['frames']} frames, {sp['points']} points, reprojection {sp['mean_reprojection_error_px']} px, "
          f"surface error {sp.get('median_surface_error_mm')} mm, model {sp['timing']['model_s']:.1f} s", flush=True)
    d_sfm.mkdir(parents=True)
    shutil.copytree(d_poses / "images", d_sfm / "images")
    for name in ("frames.json", "database.db"):
        shutil.copy2(d_poses / name, d_sfm / name)
    ss = reconstruct(flight, d_sfm, dataclasses.replace(base, mode="sfm"))
    print(f"sfm: {ss['registered_pct']} % of {ss['frames']} frames registered, {ss['points']} points, reprojection "
          f"{ss['mean_reprojection_error_px']} px, surface error {ss.get('median_surface_error_mm')} mm "
          f"(model aligned to ground truth: {ss.get('median_surface_error_gt_aligned_mm')} mm), "
          f"completeness {ss.get('completeness_pct')} %, drift {ss.get('drift_raw_m')} -> "
          f"{ss.get('drift_corrected_m')} m, model {ss['timing']['model_s']:.1f} s", flush=True)
    shared = sp["timing"]["extract_s"] + sp["timing"]["match_s"]
    res = {k: ss.get(k) for k in ("frames", "registered_pct", "points", "mean_reprojection_error_px", "gsd_mm",
                                  "median_surface_error_mm", "median_surface_error_gt_aligned_mm", "completeness_pct",
                                  "drift_raw_m", "drift_corrected_m")}
    res["images"] = ss["images"]
    res["poses_median_surface_error_mm"] = sp.get("median_surface_error_mm")
    res["poses_model_s"] = sp["timing"]["model_s"]
    res["sfm_model_s"] = ss["timing"]["model_s"]
    res["poses_vs_sfm_speedup"] = round(ss["timing"]["model_s"] / max(1e-9, sp["timing"]["model_s"]), 2)
    res["poses_vs_sfm_speedup_total"] = round((shared + ss["timing"]["model_s"])
                                              / max(1e-9, shared + sp["timing"]["model_s"]), 2)
    res["s_per_image_extract"] = sp["s_per_image_extract"]
    res["s_per_image_match"] = sp["s_per_image_match"]
    res["drift_ratio"] = (round(ss["drift_corrected_m"] / ss["drift_raw_m"], 3)
                          if ss.get("drift_raw_m") and ss.get("drift_corrected_m") is not None else None)
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
