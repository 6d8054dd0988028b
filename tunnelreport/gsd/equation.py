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
