"""Equation 1 of the paper: GSD = S_w * d / (I_w * f), and its oblique-view correction.

S_w sensor width (mm), d observation distance (m), I_w image width (px), f focal length (mm).
With S_w and f both in mm the ratio is dimensionless, so GSD has the unit of d; we return mm.
The paper assumes a fronto-parallel surface; for an incidence angle theta between the optical ray
and the surface normal, the footprint of one pixel along the slope grows by 1/cos(theta).
"""

from __future__ import annotations

import numpy as np

SMALLEST_DEFECT_PX = 2.0  # the paper: the smallest detectable defect spans 2 pixels


def gsd_mm(distance_m, sensor_width_mm: float, width_px: int, focal_length_mm: float):
    """Equation 1, in mm per pixel, fronto-parallel. Works on scalars and arrays."""
    return sensor_width_mm * np.asarray(distance_m, dtype=float) * 1000.0 / (width_px * focal_length_mm)


def gsd_oblique_mm(distance_m, incidence_rad, sensor_width_mm: float, width_px: int, focal_length_mm: float):
    """Along-slope GSD for a surface seen at ``incidence_rad`` from its normal (>= fronto-parallel)."""
    c = np.cos(np.clip(np.asarray(incidence_rad, dtype=float), 0.0, np.deg2rad(89.9)))
    return gsd_mm(distance_m, sensor_width_mm, width_px, focal_length_mm) / c


def smallest_defect_mm(gsd):
    return SMALLEST_DEFECT_PX * np.asarray(gsd)


def table1_rows(rig, distance_m: float, incidence_rad: float = 0.0) -> list[dict]:
    """The paper's Table 1 for a rig at ``distance_m``: per camera, GSD (Equation 1, and along the slope
    at ``incidence_rad``) and the smallest detectable defect (2 px of the oblique GSD)."""
    import math

    rows = []
    for c in rig.cameras:
        g = float(gsd_mm(distance_m, c.sensor_width_mm, c.width_px, c.focal_length_mm))
        go = float(gsd_oblique_mm(distance_m, incidence_rad, c.sensor_width_mm, c.width_px, c.focal_length_mm))
        rows.append({
            "name": c.name,
            "model": c.model,
            "resolution_px": [c.width_px, c.height_px],
            "fov_deg": [round(c.hfov_deg, 2), round(c.vfov_deg, 2)],
            "focal_length_mm": c.focal_length_mm,
            "distance_m": distance_m,
            "incidence_deg": round(math.degrees(incidence_rad), 3),
            "gsd_mm": round(g, 4),
            "gsd_oblique_mm": round(go, 4),
            "smallest_defect_mm": round(float(smallest_defect_mm(go)), 4),
        })
    return rows
