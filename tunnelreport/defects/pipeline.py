"""``detect FLIGHT``: cracks and water inlets in every logged image, located on the lining and merged.

``detect_flight(log_path, out_dir, options) -> summary`` reads the images and the poses from the log
(poses: /odometry interpolated at the image stamps, or a TUM file of corrected poses; camera mounts
from /tf_static or the rig preset; K from camera_info at the logged scale; the tunnel model from the
``tunnel_spec.json`` attachment), runs :func:`defects.cracks.detect_cracks` on the visual images and
:func:`defects.inlets.detect_inlets` on the Basler "right" images fused with the thermal image of the
same trigger, locates each detection (:mod:`defects.locate`), merges views of the same defect and
writes ``DIR/summary.json`` and PNG crops ``DIR/crops/<id>.png`` (thermal: ``<id>_thermal.png``).
In simulation (``ground_truth_defects.json`` attached) the summary holds an ``evaluation``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tunnelreport.defects.cracks import CRACK_CONTRAST
from tunnelreport.defects.inlets import InletParams
from tunnelreport.defects.locate import Defect, Detection

_NS = 1_000_000_000

# Crack width classes (upper bounds, mm), e.g. shared/notes/defects.md: hairline < 0.1 mm, fine <= 1 mm,
# medium 1-2 mm, wide > 2 mm. Countries differ: the table is an option and the report states it.
CRACK_WIDTH_CLASSES: tuple[tuple[str, float], ...] = (("hairline", 0.1), ("fine", 1.0), ("medium", 2.0),
                                                      ("wide", math.inf))


@dataclass(frozen=True)
class DetectOptions:
    """Options of ``detect FLIGHT`` / the detection stage of ``report``.

    method : crack method ("auto", "classical", "learned"). poses_file : TUM corrected poses.
    crack_cameras : visual cameras searched for cracks (None: every visual camera in the log).
    inlet_camera, thermal_camera : the visual / thermal pair for water inlets (same side of the rig).
    geometry_step_px : ray grid step of the per-pixel GSD. merge_gap_m : see locate.merge_detections.
    crack_classes : (name, max width mm) ascending. min_crack_length_mm : shorter cracks are dropped.
    max_crack_width_mm : wider "cracks" are dropped: lining cracks wider than ~10 mm are open joints,
        edges or spalls (the widest class of the standards is > 2 mm; simulated cracks are 0.1-5 mm).
    crack_contrast : share of the lining's brightness a crack's interior takes away; sets the width of
        cracks narrower than the image resolves (``cracks.measure_cracks``).
    max_crack_gsd_mm : cracks are sought only where an image resolves at least this finely (its median GSD
        over the detection, mm/px); images coarser everywhere are not searched. At 5 mm/px a 2 mm crack
        (the widest class) is under half a pixel, and at 15-30 mm/px formwork joints, aggregate and
        cracks are the same faint one-pixel lines: in simulation every crack found there was a joint.
    max_images : stop after this many visual images (None: all). thumbnails : write crops.
    pair_tolerance_s : thermal and visual images closer than this are one trigger.
    """

    method: str = "auto"
    poses_file: str | None = None
    crack_cameras: tuple[str, ...] | None = None
    inlet_camera: str = "right"
    thermal_camera: str = "thermal"
    geometry_step_px: int = 8
    merge_gap_m: float = 0.10
    crack_classes: tuple[tuple[str, float], ...] = CRACK_WIDTH_CLASSES
    min_crack_length_mm: float = 30.0
    max_crack_width_mm: float = 10.0
    crack_contrast: float = CRACK_CONTRAST
    max_crack_gsd_mm: float = 5.0
    max_images: int | None = None
    thumbnails: bool = True
    pair_tolerance_s: float = 0.02
    inlets: InletParams = field(default_factory=InletParams)

    def __post_init__(self) -> None:
        from tunnelreport.defects.cracks import parse_method

        parse_method(self.method)  # an unknown method fails here, before any image is read
        from tunnelreport.errors import BadInput

        if not 0.0 < self.crack_contrast <= 1.0:
            raise BadInput(f"crack_contrast must be in (0, 1], got {self.crack_contrast!r}")
        if not 0.0 < self.max_crack_gsd_mm < math.inf:
            raise BadInput(f"max_crack_gsd_mm must be a finite number > 0, got {self.max_crack_gsd_mm!r}")


SEEN_STEP_PX = 16  # pixel grid of the evaluation's observed-lining cells
RESOLVABLE_CRACK = (1.0 / 3.0, 45.0)  # (min width px, min length px) in the sharpest view, for recall_resolvable


def crack_class(width_mm: float | None, table: tuple[tuple[str, float], ...] = CRACK_WIDTH_CLASSES) -> str:
    if width_mm is None or not math.isfinite(width_mm):
        return "unknown"
    for name, hi in table:
        if width_mm <= hi:
            return name
    return table[-1][0]


def _png(img: np.ndarray) -> bytes:
    import cv2

    a = img
    if a.ndim == 3:
        a = cv2.cvtColor(a, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", a)
    return bytes(buf) if ok else b""


def _crop(img: np.ndarray, bbox: tuple[int, int, int, int], margin: int = 12, min_side: int = 48) -> np.ndarray:
    x0, y0, x1, y1 = bbox
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    hw = max((x1 - x0) / 2 + margin, min_side / 2)
    hh = max((y1 - y0) / 2 + margin, min_side / 2)
    H, W = img.shape[:2]
    a, b = max(0, int(cx - hw)), min(W, int(cx + hw) + 1)
    c, d = max(0, int(cy - hh)), min(H, int(cy + hh) + 1)
    return img[c:d, a:b]


def _thermal_colour(delta_k: np.ndarray, span_k: float = 3.0) -> np.ndarray:
    import cv2

    v = np.nan_to_num(np.clip((delta_k + span_k) / span_k, 0, 1), nan=1.0)
    return cv2.cvtColor(cv2.applyColorMap((v * 255).astype(np.uint8), cv2.COLORMAP_INFERNO), cv2.COLOR_BGR2RGB)


def _su_extent(geom: Any, xs: np.ndarray, ys: np.ndarray) -> tuple[tuple[float, float, float, float], float, float,
                                                                   tuple[float, float, float], float]:
    at = geom.at(xs, ys)
    s, u = at["chainage_m"], at["ring_m"]
    ok = np.isfinite(s) & np.isfinite(u)
    if not ok.any():
        raise ValueError("off the lining")
    s, u, P, g = s[ok], u[ok], at["point_map"][ok], at["gsd_mm"][ok]
    k = len(s) // 2
    return ((float(s.min()), float(u.min()), float(s.max()), float(u.max())), float(np.median(s)),
            float(np.median(u)), tuple(float(v) for v in P[k]), float(np.median(g)))


def _some(uv: np.ndarray, n: int = 64) -> np.ndarray:
    """At most ``n`` of the (N, 2) pixels, evenly spread: a detection's pixels, kept to re-locate it with
    other poses (the evaluation's true poses)."""
    return uv[np.linspace(0, len(uv) - 1, min(n, len(uv))).astype(int)] if len(uv) else uv


def _cracks_in(img: np.ndarray, cam: str, stamp: int, geom: Any, opt: DetectOptions) -> list[Detection]:
    from tunnelreport.defects.cracks import detect_cracks, measure_cracks

    g = geom.gsd_mm
    fin = np.isfinite(g)
    if not fin.any() or not np.nanmin(g) <= opt.max_crack_gsd_mm:
        return []  # off the lining, or nowhere fine enough to resolve a crack
    res = detect_cracks(img, method=opt.method)
    if not res.mask.any():
        return []
    g = np.where(fin, g, float(np.median(g[fin])))
    out = []
    for c in measure_cracks(res, g, opt.crack_contrast):
        if c.length_mm < opt.min_crack_length_mm or c.max_width_mm > opt.max_crack_width_mm:
            continue
        pts = np.concatenate(list(c.branches_px) or [c.polyline_px])
        try:
            ext, s, u, P, gm = _su_extent(geom, pts[:, 0], pts[:, 1])
        except ValueError:
            continue
        if not gm <= opt.max_crack_gsd_mm:
            continue
        d = Detection(kind="crack", camera=cam, stamp_ns=stamp, bbox_px=c.bbox, chainage_m=s, ring_m=u,
                      point_map=P, extent_m=ext, gsd_mm=gm, length_mm=c.length_mm, max_width_mm=c.max_width_mm,
                      mean_width_mm=c.mean_width_mm)
        d.extra["uv_px"] = _some(pts)
        d.extra["width_resolved"] = c.width_resolved
        d.extra["crop_png"] = _png(_crop(img, c.bbox))
        out.append(d)
    return out


def _inlets_in(img: np.ndarray, cam_name: str, stamp: int, geom: Any, thermal: tuple | None,
               fc: Any, opt: DetectOptions) -> list[Detection]:
    from tunnelreport.defects.inlets import detect_inlets, thermal_anomaly, warp_to_image

    delta_v = None
    if thermal is not None:
        th_img, th_cam, T_th = thermal
        delta, _ = thermal_anomaly(th_img, opt.inlets)
        delta_v = warp_to_image(delta, th_cam, T_th, fc.cameras[cam_name], geom.point_map)
    g = geom.gsd_mm
    if geom.region is not None:
        from tunnelreport.geometry.tunnel import Region

        # inlets are sought on the lining (wall, ceiling), not on the floor or the catenary
        g = np.where(np.isin(geom.region, [int(Region.WALL), int(Region.CEILING)]), g, np.nan)
    out = []
    for inl in detect_inlets(img, g, delta_v, opt.inlets):
        ys, xs = np.nonzero(inl.mask)
        try:
            ext, s, u, P, gm = _su_extent(geom, xs.astype(float), ys.astype(float))
        except ValueError:
            continue
        d = Detection(kind="water_inlet", camera=cam_name, stamp_ns=stamp, bbox_px=inl.bbox_px, chainage_m=s,
                      ring_m=u, point_map=P, extent_m=ext, gsd_mm=gm, area_m2=inl.area_m2,
                      delta_t_k=inl.delta_t_k, extra={"thermal_confirmed": inl.thermal_confirmed})
        d.extra["uv_px"] = _some(np.column_stack([xs, ys]).astype(float))
        d.extra["crop_png"] = _png(_crop(img, inl.bbox_px))
        if delta_v is not None:
            d.extra["thermal_png"] = _png(_crop(_thermal_colour(delta_v), inl.bbox_px))
        out.append(d)
    return out


def _severity(d: Defect, opt: DetectOptions) -> str:
    if d.kind == "crack":
        return crack_class(d.max_width_mm, opt.crack_classes)
    from tunnelreport.defects.inlets import leakage_class

    return leakage_class(d.delta_t_k, d.area_m2 or 0.0)


def _r(x: float | None, nd: int = 3) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), nd)


def defect_rows(defects: list[Defect], opt: DetectOptions) -> list[dict[str, Any]]:
    """The ``defects`` list of summary.json (one dict per merged defect, ids from 1)."""
    rows = []
    for i, d in enumerate(defects, 1):
        b = d.best
        rows.append({
            "id": i, "type": d.kind, "chainage_m": _r(d.chainage_m), "ring_m": _r(d.ring_m),
            "point_map": [_r(v) for v in d.point_map],
            "length_mm": _r(d.length_mm, 1), "width_mm": _r(d.max_width_mm, 2), "mean_width_mm": _r(d.mean_width_mm, 2),
            "area_m2": _r(d.area_m2, 4), "delta_t_k": _r(d.delta_t_k, 2), "severity": _severity(d, opt),
            "source_image": f"{b.camera}@{b.stamp_ns}", "views": len(d.views), "gsd_mm": _r(b.gsd_mm, 3),
            "thermal_confirmed": b.extra.get("thermal_confirmed") if d.kind == "water_inlet" else None,
            "width_resolved": b.extra.get("width_resolved") if d.kind == "crack" else None,
        })
    return rows


def evaluate(defects: list[Defect], gt: Any, observed: Any, crack_tol_m: float = 0.15,
             inlet_tol_m: float = 0.3, true_location: Any = None, seen_gsd: Any = None,
             resolvable: tuple[float, float] = RESOLVABLE_CRACK, max_gsd_mm: float = math.inf) -> dict[str, Any]:
    """Object-level precision / recall against ground truth, plus size errors of the matched cracks.

    A detected crack matches a ground-truth crack when its centre lies within ``crack_tol_m`` of the
    true polyline; a detected inlet matches when its centre is within the patch radii + ``inlet_tol_m``.
    Recall counts only ground-truth defects whose centre (cracks: middle vertex; inlets: centre or any
    point of the patch edge) lies on lining the images saw (``observed(s, u)``): an unseen defect
    cannot be found. A ratio with nothing to count is None: precision without detections, recall without
    an observed ground-truth defect (and then F1).

    ``true_location(defect)`` -> (s, u) or None: where the defect's own pixels land with the true poses.
    When given, matching uses it, so the scores measure detection, and ``localisation_error_m`` reports
    how far the logged (drifting) poses put each defect from there. ``seen_gsd(s, u)`` -> the smallest
    GSD (mm/px) of the images that saw (s, u), inf if none. When given, ``recall_resolvable`` counts only
    the cracks that were resolvable: in their sharpest view, at most ``max_gsd_mm`` (the coarsest GSD cracks
    are sought at), at least ``resolvable[0]`` px wide (widest point) and ``resolvable[1]`` px long. A
    0.3 mm crack seen at 15 mm GSD is observed, not findable.
    """
    def seg_dist(p: np.ndarray, pl: np.ndarray) -> float:
        a, b = pl[:-1], pl[1:]
        ab = b - a
        t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0, 1)
        return float(np.min(np.linalg.norm(a + t[:, None] * ab - p, axis=1)))

    tp = 0
    found_c: dict[int, Defect] = {}
    found_i: set[int] = set()
    loc_err: list[float] = []
    for d in defects:
        p = np.array([d.chainage_m, d.ring_m])
        if true_location is not None:
            q = true_location(d)
            if q is None:
                continue  # off the lining with the true pose: matches nothing
            loc_err.append(float(math.hypot(p[0] - q[0], p[1] - q[1])))
            p = np.array(q, float)
        hit = False
        if d.kind == "crack":
            best = None
            for c in gt.cracks:
                dist = seg_dist(p, c.polyline_su)
                if dist <= crack_tol_m and (best is None or dist < best[0]):
                    best = (dist, c.id)
            if best is not None:
                hit = True
                prev = found_c.get(best[1])
                if prev is None or (d.length_mm or 0) > (prev.length_mm or 0):
                    found_c[best[1]] = d
        else:
            for w in gt.inlets:
                r = max(w.radii_m) + inlet_tol_m
                if math.hypot(p[0] - w.centre_su[0], p[1] - w.centre_su[1]) <= r:
                    hit = True
                    found_i.add(w.id)
                    break
        tp += hit
    seen_c = [c for c in gt.cracks if observed(*c.polyline_su[len(c.polyline_su) // 2])]
    seen_i = [w for w in gt.inlets if any(observed(*q) for q in [w.centre_su, *w.outline_su(16)])]
    n_gt = len(seen_c) + len(seen_i)
    rec_hits = sum(c.id in found_c for c in seen_c) + sum(w.id in found_i for w in seen_i)
    precision = tp / len(defects) if defects else None
    recall = rec_hits / n_gt if n_gt else None
    f1 = None
    if precision is not None and recall is not None:
        f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    len_err, w_err = [], []
    by_id = {c.id: c for c in gt.cracks}
    for cid, d in found_c.items():
        c = by_id[cid]
        len_err.append((d.length_mm or 0.0) - c.length_m * 1000.0)
        w_err.append((d.max_width_mm or 0.0) - float(np.max(c.width_mm)))

    def stats(e: list[float]) -> dict[str, float | None]:
        if not e:
            return {"n": 0, "mean_abs": None, "median": None}
        a = np.asarray(e)
        return {"n": len(e), "mean_abs": round(float(np.abs(a).mean()), 2), "median": round(float(np.median(a)), 2)}

    def r4(x: float | None) -> float | None:
        return None if x is None else round(x, 4)

    out: dict[str, Any] = {
        "precision": r4(precision), "recall": r4(recall), "f1": r4(f1),
        "detections": len(defects), "true_positives": tp, "gt_observed": n_gt,
        "gt_cracks_observed": len(seen_c), "gt_inlets_observed": len(seen_i),
        "crack_length_error_mm": stats(len_err), "crack_width_error_mm": stats(w_err),
        "located_with": "true poses" if true_location is not None else "logged poses"}
    if true_location is not None:
        a = np.asarray(loc_err)
        out["localisation_error_m"] = {"n": len(a), **({"median": round(float(np.median(a)), 3),
                                                         "max": round(float(a.max()), 3)} if len(a) else
                                                        {"median": None, "max": None})}
    if seen_gsd is not None:
        def resolvable_crack(c: Any) -> bool:
            g = seen_gsd(*c.polyline_su[len(c.polyline_su) // 2])
            return bool(g <= max_gsd_mm and math.isfinite(g) and float(np.max(c.width_mm)) >= resolvable[0] * g
                        and c.length_m * 1000.0 >= resolvable[1] * g)

        res_c = [c for c in seen_c if resolvable_crack(c)]
        n_res = len(res_c) + len(seen_i)
        hits = sum(c.id in found_c for c in res_c) + sum(w.id in found_i for w in seen_i)
        out["gt_cracks_resolvable"] = len(res_c)
        out["recall_resolvable"] = r4(hits / n_res) if n_res else None
    return out


def detect_flight(log_path: str | Path, out_dir: str | Path | None = None,
                  options: DetectOptions | None = None,
                  progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Run detection on a flight log; write ``out_dir/summary.json`` and crops (if ``out_dir``); return the summary.
    ``progress(images_read, images_in_log)`` is called after every image.

    The summary: ``counts`` per type, ``defects`` (see :func:`defect_rows`), ``images`` processed per
    camera, ``crack_classes``, ``warnings``, and ``evaluation`` in simulation. A log without images
    gives an empty defect list and ``images_present: false`` (a coverage-only report follows).
    Returned ``_defects`` (not written): the merged :class:`locate.Defect` objects, for the report.
    """
    from tunnelreport.defects.locate import cast_pixels, image_geometry, merge_detections, pixel_grid
    from tunnelreport.errors import LogError
    from tunnelreport.gsd.flight import camera_pose, load_flight, load_tunnel
    from tunnelreport.replay.reader import decode_image, open_log

    opt = options or DetectOptions()
    log_path = Path(log_path)
    warnings: list[str] = []
    try:
        fc = load_flight(log_path, Path(opt.poses_file) if opt.poses_file else None)
    except LogError as e:
        if "no camera_info" not in str(e):
            raise
        fc = None
        warnings.append(str(e))
    dets: list[Detection] = []
    n_img: dict[str, int] = {}
    skipped = 0
    seen_cells: dict[tuple[int, int], float] = {}  # (s, u) cell -> sharpest GSD seen (evaluation only)
    cell = 0.25
    sim_eval = fc is not None and "ground_truth_defects.json" in fc.attachments
    tunnel = load_tunnel(fc, None) if fc is not None else None
    if fc is not None and tunnel is None:
        warnings.append("no tunnel model (tunnel_spec.json attachment): detections cannot be located; skipped")
    if fc is not None and tunnel is not None:
        from tunnelreport.rig import load_rig

        rig = load_rig("paper")
        thermal_names = {c.name for c in rig.cameras if c.thermal} | {opt.thermal_camera}
        crack_cams = set(opt.crack_cameras) if opt.crack_cameras else {n for n in fc.cameras if n not in thermal_names}
        pend_vis: dict[int, np.ndarray] = {}
        pend_th: dict[int, np.ndarray] = {}
        tol = int(opt.pair_tolerance_s * _NS)

        def pose(cam: str, stamp: int, which: str = "est") -> np.ndarray | None:
            """The camera's map-from-optical pose at ``stamp`` from the logged ("est") or true ("gt")
            odometry; None outside it (or without ground truth)."""
            if which == "gt" and fc.gt is None:
                return None
            T, ok = camera_pose(fc, cam, np.array([stamp], np.int64), which=which)
            return T[0] if ok[0] else None

        def run_visual(cam: str, stamp: int, img: np.ndarray, thermal_img: np.ndarray | None) -> None:
            nonlocal skipped
            T = pose(cam, stamp)
            if T is None:
                skipped += 1
                no_pose[cam] = no_pose.get(cam, 0) + 1
                return
            geom = image_geometry(tunnel, fc.cameras[cam], T, opt.geometry_step_px)
            if sim_eval:
                seen_by(cam, stamp, geom)
            n_img[cam] = n_img.get(cam, 0) + 1
            if cam in crack_cams:
                dets.extend(_cracks_in(img, cam, stamp, geom, opt))
            if cam == opt.inlet_camera:
                th = None
                if thermal_img is not None and opt.thermal_camera in fc.cameras:
                    T_th = pose(opt.thermal_camera, th_stamp[0])
                    if T_th is not None:
                        th = (thermal_img, fc.cameras[opt.thermal_camera], T_th)
                dets.extend(_inlets_in(img, cam, stamp, geom, th, fc, opt))

        th_stamp = [0]
        no_pose: dict[str, int] = {}

        def seen_by(cam: str, stamp: int, geom: Any) -> None:
            """Cells of the lining this image saw, with their sharpest GSD: cast from the true pose when
            the log has one (what the image really saw), else read from the logged pose's geometry."""
            T = pose(cam, stamp, "gt")
            if T is not None:
                xs, ys = pixel_grid(int(fc.cameras[cam].width_px), int(fc.cameras[cam].height_px), SEEN_STEP_PX)
                X, Y = np.meshgrid(xs, ys)
                h = cast_pixels(tunnel, fc.cameras[cam], T, np.column_stack([X.ravel(), Y.ravel()]))
                ss, uu, gg = h.chainage_m, h.ring_m, h.gsd_mm
            else:
                ss, uu, gg = (a[::SEEN_STEP_PX, ::SEEN_STEP_PX].ravel() for a in (geom.chainage_m, geom.ring_m,
                                                                                   geom.gsd_mm))
            fin = np.isfinite(ss) & np.isfinite(uu) & np.isfinite(gg)
            for key, g in zip(zip(np.floor(ss[fin] / cell).astype(int).tolist(),
                                  np.floor(uu[fin] / cell).astype(int).tolist(), strict=True),
                              gg[fin].tolist(), strict=True):
                if g < seen_cells.get(key, math.inf):
                    seen_cells[key] = g

        def flush(now: int) -> None:
            for st in sorted(pend_vis):
                if st > now - 2 * tol and now != -1:
                    continue
                partner = min(pend_th, key=lambda t: abs(t - st), default=None)
                th_img = None
                if partner is not None and abs(partner - st) <= tol:
                    th_img = pend_th[partner]
                    th_stamp[0] = partner
                run_visual(opt.inlet_camera, st, pend_vis.pop(st), th_img)
            for st in [t for t in pend_th if t < now - 4 * tol or now == -1]:
                del pend_th[st]

        total_visual = 0
        with open_log(log_path) as log:
            img_topics = [t.name for t in log.topics()
                          if t.name.startswith("/cameras/") and "/image_raw" in t.name]
            n_total = sum(t.count for t in log.topics() if t.name in img_topics)
            n_read = 0
            for _, msg in log.messages(img_topics):
                n_read += 1
                if progress is not None:
                    progress(n_read, n_total)
                cam = msg.camera
                if cam not in fc.cameras:
                    continue
                try:
                    img = decode_image(msg)
                except Exception as e:  # noqa: BLE001 - BadInput for absurd sizes: skip the image, say so
                    skipped += 1
                    if skipped <= 5:
                        warnings.append(str(e))
                    continue
                if cam == opt.thermal_camera:
                    pend_th[int(msg.stamp_ns)] = img
                elif opt.max_images is not None and total_visual >= opt.max_images:
                    continue
                elif cam == opt.inlet_camera:
                    total_visual += 1
                    pend_vis[int(msg.stamp_ns)] = img
                elif cam in crack_cams:
                    total_visual += 1
                    run_visual(cam, int(msg.stamp_ns), img, None)
                flush(int(msg.stamp_ns))
            flush(-1)
        if no_pose:
            warnings.append("images skipped, no pose at their stamp (before the first odometry sample or in a "
                            "gap): " + ", ".join(f"{c} {n}" for c, n in sorted(no_pose.items())))
    defects = merge_detections(dets, opt.merge_gap_m)
    rows = defect_rows(defects, opt)
    counts: dict[str, int] = {"crack": 0, "water_inlet": 0}
    for r in rows:
        counts[r["type"]] = counts.get(r["type"], 0) + 1
    summary: dict[str, Any] = {
        "flight": str(log_path), "images_present": bool(n_img), "images": n_img, "images_skipped": skipped,
        "counts": counts, "defects": rows, "crack_classes": [[n, None if math.isinf(h) else h]
                                                            for n, h in opt.crack_classes],
        "inlet_threshold_k": opt.inlets.threshold_k, "method": opt.method, "warnings": warnings,
        "tunnel": tunnel.spec.name if tunnel is not None else None,
    }
    if fc is not None and "ground_truth_defects.json" in fc.attachments:
        from tunnelreport.sim.defects import DefectSet

        gt = DefectSet.from_json(fc.attachments["ground_truth_defects.json"])

        def seen_gsd(s: float, u: float) -> float:
            return seen_cells.get((math.floor(s / cell), math.floor(u / cell)), math.inf)

        def true_location(d: Defect) -> tuple[float, float] | None:
            b = d.best
            T = pose(b.camera, b.stamp_ns, "gt")
            uv = b.extra.get("uv_px")
            if T is None or uv is None or not len(uv):
                return (d.chainage_m, d.ring_m)
            h = cast_pixels(tunnel, fc.cameras[b.camera], T, uv)
            ok = np.isfinite(h.chainage_m) & np.isfinite(h.ring_m)
            return (float(np.median(h.chainage_m[ok])), float(np.median(h.ring_m[ok]))) if ok.any() else None

        summary["evaluation"] = evaluate(defects, gt, lambda s, u: math.isfinite(seen_gsd(s, u)),
                                         true_location=true_location if fc.gt is not None else None,
                                         seen_gsd=seen_gsd, max_gsd_mm=opt.max_crack_gsd_mm)
    if out_dir is not None:
        from tunnelreport.atomic import atomic_path, write_json

        out = Path(out_dir)
        (out / "crops").mkdir(parents=True, exist_ok=True)
        if opt.thumbnails:
            for r, d in zip(rows, defects, strict=True):
                for key, suffix in (("crop_png", ""), ("thermal_png", "_thermal")):
                    data = d.best.extra.get(key)
                    if data:
                        p = out / "crops" / f"{r['id']}{suffix}.png"
                        with atomic_path(p) as tmp:
                            Path(tmp).write_bytes(data)
                        r["thumbnail" if not suffix else "thermal_thumbnail"] = f"crops/{p.name}"
        write_json(out / "summary.json", summary)
    summary["_defects"] = defects
    return summary


_ = json  # json is used by callers that re-read summary.json
