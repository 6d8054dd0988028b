"""The inspection report: one self-contained HTML file (images inlined as base64), CSV and GeoJSON exports.

Rendering is Jinja2 with autoescape on for every variable: every string that comes from a log
(tunnel name, topic, warnings, camera names) is escaped. The page carries a Content-Security-Policy
that allows no script and no network request (images are ``data:`` URLs only), so it opens offline.

GeoJSON-style export: the tunnel has no geographic CRS, so features use the tunnel's developed
coordinates ``[chainage_m, ring_m]`` (``crs`` member names them) and carry the map-frame 3D point in
``properties.point_map``.
"""

from __future__ import annotations

import base64
import csv
import io
import json
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from tunnelreport.atomic import atomic_open

TEMPLATES = Path(__file__).parent / "templates"
PLOT_TITLES = {
    "trajectory_sensing.png": "Trajectory and sensed surface (Figure 11, top)",
    "cumulative_by_distance.png": "Cumulative sensed surface by distance (Figure 11, bottom)",
    "developed_gsd.png": "Developed view of the lining: coverage and GSD",
}
CSV_COLUMNS = ("id", "type", "chainage_m", "ring_m", "length_mm", "width_mm", "mean_width_mm", "area_m2",
               "delta_t_k", "severity", "source_image", "views", "gsd_mm")


def _b64(data: bytes | None) -> str | None:
    return base64.b64encode(data).decode("ascii") if data else None


def _env():
    import jinja2

    # a missing value (None) prints as a dash, never as Python's "None"
    return jinja2.Environment(loader=jinja2.FileSystemLoader(str(TEMPLATES)), autoescape=True,
                              keep_trailing_newline=True, finalize=lambda v: "–" if v is None else v)


def render_report(*, tunnel: str, flight: str, detect: dict[str, Any] | None = None,
                  replay: dict[str, Any] | None = None, plots: dict[str, bytes] | None = None,
                  gsd_rows: list[dict[str, Any]] | None = None, gsd_distance_m: float = 2.0,
                  changes: list[dict[str, Any]] | None = None, previous: bool = False,
                  thumbnails: dict[int, tuple[bytes | None, bytes | None]] | None = None,
                  reconstruction: str = "not run", warnings: list[str] | None = None) -> str:
    """The report HTML as a string.

    Parameters
    ----------
    detect : the detection summary (``defects.pipeline.detect_flight``) or None (no images).
    replay : the replay summary (``ReplayResult.summary``) or None.
    plots : {file name: PNG bytes} of the replay plots (see PLOT_TITLES).
    gsd_rows : rows as ``tunnelreport gsd --json`` prints them.
    changes : ``register.Change.to_dict()`` list, or None when no register was used.
    previous : the register held an earlier inspection of this tunnel.
    thumbnails : {defect id: (visual PNG, thermal PNG)}.
    """
    from tunnelreport import __version__

    det = detect or {}
    thumbs = thumbnails or {}
    rows = []
    for r in det.get("defects", []):
        r = dict(r)
        vis, th = thumbs.get(int(r["id"]), (None, None))
        r["thumb_b64"], r["thermal_b64"] = _b64(vis), _b64(th)
        rows.append(r)
    rep = dict(replay or {})
    plot_list = [{"title": PLOT_TITLES.get(name, name), "b64": _b64(data)} for name, data in (plots or {}).items()
                 if data]
    all_warn = list(dict.fromkeys((warnings or []) + list(det.get("warnings", [])) + list(rep.get("warnings", []))))
    ctx = {
        "tunnel": tunnel, "flight": flight, "generated": datetime.now(UTC).isoformat(timespec="seconds"),
        "version": __version__, "images_present": bool(det.get("images_present")),
        "images": det.get("images") or rep.get("images") or {}, "counts": det.get("counts", {}),
        "replay": rep or None, "plots": plot_list, "gsd_rows": gsd_rows or [], "gsd_distance_m": gsd_distance_m,
        "per_camera": rep.get("per_camera") or {}, "defects": rows,
        "inlets": [r for r in rows if r["type"] == "water_inlet"],
        "crack_classes": det.get("crack_classes", []), "inlet_threshold_k": det.get("inlet_threshold_k", 0.5),
        "changes": changes, "previous": previous, "reconstruction": reconstruction, "warnings": all_warn,
        "evaluation": det.get("evaluation"),
    }
    return _env().get_template("report.html.j2").render(**ctx)


def defects_csv(rows: list[dict[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(CSV_COLUMNS), extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in CSV_COLUMNS})
    return buf.getvalue()


def defects_geojson(rows: list[dict[str, Any]], tunnel: str) -> dict[str, Any]:
    feats = []
    for r in rows:
        props = {k: r.get(k) for k in CSV_COLUMNS if k not in ("chainage_m", "ring_m")}
        props["point_map"] = r.get("point_map")
        feats.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": [r["chainage_m"], r["ring_m"]]},
                      "properties": props})
    return {"type": "FeatureCollection", "name": tunnel,
            "crs": {"type": "name", "properties": {"name": "tunnel developed coordinates [chainage_m, ring_m]"}},
            "features": feats}


def write_report(out_dir: str | Path, html: str, rows: list[dict[str, Any]], tunnel: str) -> dict[str, Path]:
    """Write ``report.html``, ``defects.csv`` and ``defects.geojson`` atomically into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"html": out / "report.html", "csv": out / "defects.csv", "geojson": out / "defects.geojson"}
    with atomic_open(paths["html"], "w", encoding="utf-8") as f:
        f.write(html)
    with atomic_open(paths["csv"], "w", encoding="utf-8", newline="") as f:
        f.write(defects_csv(rows))
    with atomic_open(paths["geojson"], "w", encoding="utf-8") as f:
        json.dump(defects_geojson(rows, tunnel), f, indent=1)
    return paths
