"""Table 6 of the paper reproduced in simulation: reference elements measured in a Basler image.

The paper (section 4, Table 6): a Basler image taken from d_sensed = 2.52 m (estimated pose), GSD
1.084 mm; element (1), 1.5 m, measured with 2.0 % error; element (2), 0.8 m, 1.65 %.

Here: a simulated wall-following flight past the two reference elements with the right (Basler) camera
at ~2.52 m from the wall (d_sensed 3.693 -> wall distance 0.75 x 3.693 = 2.77 m for the body, 2.52 m
for the camera mounted 0.25 m to the right; height capped at 2.3 m so the elements, 1.7-2.5 m up, are
in view) and drifting odometry. For each element, the image is the one the ``measure`` command picks
(right camera, both ends in view, true axis distance closest to 2.52 m); end pixels are the true ends
projected with the true pose (the inspector's clicks). Methods:

- paper: Equation 1 with d_sensed along the optical axis, estimated pose, map from the same poses;
- 3D: ends back-projected on the mapped surface, with ground-truth poses (``gt``), drifting poses
  (``est``), the replay engine's range z correction (``zcorr``), and z plus its lateral correction
  against the tunnel model (``zlat``, localization/lateral.py), and z plus the scan-to-map x / y / yaw
  correction (``zmm``, localization/mapmatch.py: no model, only the flight's own map).

Besides the chosen image, every right-camera image that sees the whole element with a true axis
distance within 2.52 +- 0.15 m is measured too (mean and max |error| per method).

With ``--poses TUM`` (the drift-corrected trajectory of ``tunnelreport reconstruct`` on the same flight)
a fourth source, ``sfm``, measures with those poses for both the surface and the image.

Usage: ``python benchmarks/table6.py [--log FLIGHT.mcap] [--poses TUM]`` (without --log the flight is simulated into
a temporary folder, ~5 min on a loaded machine). The last line is a JSON object.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

PAPER = {"1": {"reference_m": 1.5, "error_pct": 2.0}, "2": {"reference_m": 0.8, "error_pct": 1.65},
         "d_sensed_m": 2.52, "gsd_mm": 1.084}
SIM_ARGS = ["--duration", "40", "--image-scale", "0.25", "--image-rate", "5", "--cameras", "right",
            "--d-sensed", "3.693", "--max-height", "2.3"]


def simulate(out: Path, seed: int) -> None:
    exe = Path(sys.executable).with_name("tunnelreport")
    subprocess.run([str(exe), "simulate", *SIM_ARGS, "--seed", str(seed), "-o", str(out)], check=True,
                   stdout=subprocess.DEVNULL)


def corrected(flight: Path, lateral: str = "off", map_matching: str = "off"):
    """Poses after the replay engine's range z correction (and, with ``lateral="model"``, its lateral
    correction against the tunnel model; with ``map_matching="on"``, its scan-to-map x / y / yaw correction),
    with the engine's correction summary."""
    from tunnelreport.replay.engine import ReplayOptions, replay

    res = replay(flight, ReplayOptions(z_correction="range", lateral_correction=lateral, shadow=False,
                                       map_matching=map_matching, pose_table_rate_hz=200.0))
    P = res.poses
    info = {"z": res.summary.get("z_correction") or {}, "lateral": res.summary.get("lateral_correction"),
            "map_matching": res.summary.get("map_matching")}
    return (np.asarray(P.stamp_ns, np.int64), np.asarray(P.corrected_position, float),
            np.asarray(P.corrected_quat_xyzw, float)), info


def lateral_consistency(est: tuple, gt: tuple, lag_s: float = 3.0) -> dict:
    """Lateral (map y) error of poses ``est`` against ``gt`` (stamps, positions, quats): its rms, and the rms /
    p90 of its change over ``lag_s`` (about the time between mapping a wall spot with the forward depth camera
    and imaging it with the side camera: the 3D method sees that change, not the absolute error)."""
    from tunnelreport.gsd.flight import interp_poses

    t, p = np.asarray(est[0], np.int64), np.asarray(est[1], float)
    P, _, ok = interp_poses(t, *gt)
    ey, tt = (p - P)[ok, 1], t[ok]
    j = np.searchsorted(tt, tt + int(lag_s * 1e9))
    v = j < len(tt)
    d = ey[j[v]] - ey[v]
    r = lambda x: round(float(x), 4)  # noqa: E731
    return {"y_rms_m": r(np.sqrt(np.mean(ey ** 2))), f"dy_{lag_s:g}s_rms_m": r(np.sqrt(np.mean(d ** 2))),
            f"dy_{lag_s:g}s_p90_m": r(np.percentile(np.abs(d), 90))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", type=Path, default=None, help="reuse a flight simulated with SIM_ARGS")
    ap.add_argument("--seed", type=int, default=0, help="seed of the simulated flight (without --log)")
    ap.add_argument("--band", type=float, default=0.15, help="images with true d in 2.52 +- band (m)")
    ap.add_argument("--poses", type=Path, default=None,
                    help="also measure with these corrected poses (TUM, e.g. reconstruct's trajectory_tum.txt "
                         "of the same flight): row 'sfm'")
    args = ap.parse_args()
    t0 = time.perf_counter()
    if args.log is None:
        tmp = Path(tempfile.mkdtemp(prefix="table6-"))
        flight = tmp / "flight.mcap"
        simulate(flight, args.seed)
    else:
        flight = args.log
    from tunnelreport.gsd.flight import (
        PAPER_D_SENSED_M,
        build_surface,
        camera_pose,
        choose_image,
        load_flight,
        load_tunnel,
        reference_element,
    )
    from tunnelreport.gsd.measure import ModelSurface, measure_element, project_ends

    fc = load_flight(flight)
    tunnel = load_tunnel(fc, None)
    model = ModelSurface(tunnel)
    zposes, zinfo = corrected(flight)
    lposes, linfo = corrected(flight, "model")
    mposes, minfo = corrected(flight, map_matching="on")
    sources = {"gt": dataclasses.replace(fc, est=fc.gt), "est": fc,
               "zcorr": dataclasses.replace(fc, est=zposes), "zlat": dataclasses.replace(fc, est=lposes),
               "zmm": dataclasses.replace(fc, est=mposes)}
    if args.poses is not None:
        sources["sfm"] = dataclasses.replace(fc, est=load_flight(flight, args.poses).est)
    pin = fc.cameras["right"]
    rows, stats, chosen = [], {}, {}
    cams_T_true, _ = camera_pose(fc, "right", fc.stamps["right"], "gt")
    for name in ("1", "2"):
        ends, ref = reference_element(fc, name, tunnel)
        cam, stamp, d_true = choose_image(fc, ends, tunnel)
        chosen[name] = {"camera": cam, "stamp_ns": stamp, "d_true_m": round(d_true, 4)}
        # the band of comparable images (true axis distance near 2.52 m, whole element in view)
        band = []
        for i, st in enumerate(fc.stamps["right"]):
            uv, vis, depth = project_ends(ends, pin, cams_T_true[i], 0.01 * pin.width_px)
            if not vis or depth.max() > 6.0:
                continue
            T = cams_T_true[i]
            d = float(model.cast(T[:3, 3][None], T[:3, 2][None]).t[0])
            if abs(d - PAPER_D_SENSED_M) <= args.band:
                band.append((int(st), uv))
        if stamp not in [b[0] for b in band]:
            uv, _, _ = project_ends(ends, pin, cams_T_true[list(fc.stamps["right"]).index(stamp)])
            band.append((stamp, uv))
        mid = int(np.median([b[0] for b in band]))
        for src, f in sources.items():
            surf = build_surface(f, flight, mid, 12.0)
            errs_g, errs_3 = [], []
            for st, uv in band:
                T, ok = camera_pose(f, "right", np.array([st]), "est")
                if not ok[0]:
                    continue
                m = measure_element(uv, pin, T[0], surf, reference_m=ref, camera_name="right", stamp_ns=st)
                errs_g.append(m.error_gsd_pct)
                errs_3.append(m.error_3d_pct)
                if st == stamp:
                    row = m.to_dict()
                    row.update({"element": name, "poses": src})
                    rows.append(row)
            stats[f"{name}/{src}"] = {
                "images": len(errs_g),
                "gsd_mean_abs_pct": round(float(np.nanmean(np.abs(errs_g))), 3) if errs_g else None,
                "gsd_max_abs_pct": round(float(np.nanmax(np.abs(errs_g))), 3) if errs_g else None,
                "3d_mean_abs_pct": round(float(np.nanmean(np.abs(errs_3))), 3) if errs_3 else None,
                "3d_max_abs_pct": round(float(np.nanmax(np.abs(errs_3))), 3) if errs_3 else None}
    # ---- print ------------------------------------------------------------------------------------
    print(f"flight: {flight}  (simulate {' '.join(SIM_ARGS)} --seed S)")
    print(f"z correction: {json.dumps(zinfo['z'])}")
    print(f"lateral correction (zlat rows: z + lateral against the tunnel model): {json.dumps(linfo['lateral'])}")
    print(f"map matching (zmm rows: z + scan-to-map x / y / yaw, no model): {json.dumps(minfo['map_matching'])}")
    consistency = {k: lateral_consistency(f.est, fc.gt) for k, f in sources.items() if k != "gt"}
    for k, v in consistency.items():
        print(f"lateral error of the {k} poses: {json.dumps(v)}")
    print()
    print("Table 6 (paper: Basler image, d_sensed 2.52 m, GSD 1.084 mm; element 1: 1.5 m, 2.0 %; "
          "element 2: 0.8 m, 1.65 %)")
    hdr = (f"{'el':>2} {'poses':>6} {'stamp (s)':>9} {'d_sensed':>8} {'GSD mm':>7} {'L Eq.1':>7} {'err Eq.1':>8} "
           f"{'L 3D':>7} {'err 3D':>7} {'real':>5} {'paper err':>9}")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        pe = PAPER[r["element"]]["error_pct"]
        print(f"{r['element']:>2} {r['poses']:>6} {r['stamp_ns'] / 1e9:9.2f} {r['d_sensed_m']:8.3f} "
              f"{r['gsd_mm']:7.3f} {r['length_gsd_m']:7.4f} {r['error_gsd_pct']:+7.2f}% {r['length_3d_m']:7.4f} "
              f"{r['error_3d_pct']:+6.2f}% {r['reference_m']:5.2f} {pe:8.2f}%")
    print()
    print(f"all right-camera images with the whole element and true d in {PAPER_D_SENSED_M} +- {args.band} m:")
    for k, v in stats.items():
        print(f"  {k:>9}: {v['images']:2d} images; Eq.1 |err| mean {v['gsd_mean_abs_pct']} % max "
              f"{v['gsd_max_abs_pct']} %; 3D |err| mean {v['3d_mean_abs_pct']} % max {v['3d_max_abs_pct']} %")
    out = {"paper": PAPER, "chosen": chosen, "rows": rows, "band_stats": stats,
           "z_correction": zinfo["z"], "lateral_correction": linfo["lateral"], "map_matching": minfo["map_matching"],
           "lateral_consistency": consistency,
           "wall_s": round(time.perf_counter() - t0, 1), "flight": str(flight)}
    for name in ("1", "2"):
        by = {r["poses"]: r for r in rows if r["element"] == name}
        out[f"element{name}"] = {f"error_{m}_{src}_pct": by[src][f"error_{m}_pct"] for src in by
                                 for m in ("gsd", "3d")}
    print(json.dumps(out, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o),
                     allow_nan=False if all(math.isfinite(r["length_3d_m"] or 0) for r in rows) else True))


if __name__ == "__main__":
    main()
