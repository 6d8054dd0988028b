"""Water inlets: wet patches on visual images fused with thermal anomalies, through the rig calibration.

Pure (no file I/O). The thermal image is mono16 in centi-kelvin. The chain:

1. **Thermal anomaly**: the local background is a grey-level *closing* of the (lightly smoothed)
   temperature with a disc wider than any patch, which removes cold spots smaller than the disc and
   keeps the slow gradients of the lining; ``delta_k = T - background`` (<= 0 on cold patches) and the
   anomaly is ``delta_k <= -threshold_k`` (default 0.5 K: shared/notes/defects.md, workable for a
   ~0.05 K camera; wet lining cools by up to the wet-bulb depression, 0.6 K at 95 % RH).
2. **Wet patch** on the visual image: wet concrete is darker and flatter; the relative darkening
   against the closing of the image (``(bg - g) / bg``) above ``wet_darkening`` after an opening that
   removes thin dark lines (cracks, joints are < a few px wide).
3. **Fusion**: the thermal delta is warped into the visual image by casting each visual pixel's
   ray on the lining and projecting the 3D point into the thermal camera (the thermal and the Basler
   "right" cameras are both on the right side, so they see the same wall). An inlet is a thermal
   anomaly component, grown into the wet pixels next to it (the visual image is sharper, thermal is
   640 px); without a thermal image the wet patches alone are reported (``thermal_confirmed=False``).
4. **Size**: area = sum over its pixels of ``gsd_mm**2`` (pixel area on the lining, see locate.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np


@dataclass(frozen=True)
class InletParams:
    """threshold_k : cooling below the local background that counts as an anomaly, K.
    background_frac : closing disc diameter as a fraction of the image width (wider than a patch).
    wet_darkening : relative darkening of a wet pixel against the local median (the simulator darkens
        by the wetness, 0.3-0.5; dry texture varies by ~0.1).
    min_area_px : smallest component kept, in visual pixels.
    min_area_m2 : smallest patch kept on the lining (stains and spalls of a few cm are not inlets; the
        simulated inlets have semi-axes of 0.1-0.5 m, i.e. >= 0.03 m^2).
    max_elongation : ratio of the principal axes above which a component is a line (cable, joint,
        bench edge), not a patch.
    grow_px : how far the thermal anomaly may grow into adjacent wet pixels.
    """

    threshold_k: float = 0.5
    background_frac: float = 0.5
    wet_darkening: float = 0.2
    min_area_px: int = 12
    min_area_m2: float = 0.02
    max_elongation: float = 4.0
    grow_px: int = 3
    smooth_sigma_px: float = 1.0


@dataclass(frozen=True)
class Inlet:
    """One water inlet in one visual image.

    mask : (H, W) bool in the visual image. bbox_px : (x0, y0, x1, y1). area_m2 : on the lining.
    delta_t_k : cooling below the background (negative), 5th percentile over the patch; None without thermal.
    thermal_confirmed : found in thermal (else visual-only). centroid_px : (x, y).
    """

    mask: np.ndarray
    bbox_px: tuple[int, int, int, int]
    area_m2: float
    delta_t_k: float | None
    thermal_confirmed: bool
    centroid_px: tuple[float, float]


def _disc(d: int) -> np.ndarray:
    d = max(3, int(d) | 1)
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (d, d))


def local_background(img: np.ndarray, disc_px: int) -> np.ndarray:
    """Grey-level closing of ``img`` (float32) with a disc of ``disc_px``: its bright envelope, with dark
    spots smaller than the disc filled. Done on a copy shrunk so the disc is ~21 px (a 500 px disc at
    full size costs seconds; the background is smooth, so nothing is lost), then enlarged back."""
    H, W = img.shape
    f = min(1.0, 21.0 / max(disc_px, 1))
    if f < 1.0:
        small = cv2.resize(img, (max(1, round(W * f)), max(1, round(H * f))), interpolation=cv2.INTER_AREA)
    else:
        small = img
    bg = cv2.morphologyEx(small, cv2.MORPH_CLOSE, _disc(round(disc_px * f)), borderType=cv2.BORDER_REFLECT)
    bg = cv2.GaussianBlur(bg, (0, 0), 1.0)
    if f < 1.0:
        bg = cv2.resize(bg, (W, H), interpolation=cv2.INTER_LINEAR)
    return np.maximum(bg, img)


def local_median(img: np.ndarray, window_px: int) -> np.ndarray:
    """Median of ``img`` over a ``window_px`` square (on a copy shrunk so the window is 31 px): the
    typical grey level of the lining around each pixel, robust to patches smaller than half the window
    (a closing would give the bright envelope of the texture instead, ~12 % above the typical level)."""
    H, W = img.shape
    f = min(1.0, 31.0 / max(window_px, 1))
    small = cv2.resize(img, (max(1, round(W * f)), max(1, round(H * f))), interpolation=cv2.INTER_AREA)
    k = max(3, round(window_px * f) | 1)
    med = cv2.medianBlur(np.clip(small, 0, 255).astype(np.uint8), min(k, 255)).astype(np.float32)
    return cv2.resize(med, (W, H), interpolation=cv2.INTER_LINEAR)


def illumination_fit(img: np.ndarray, degree: int = 3, iterations: int = 3, reject: float = 0.12,
                     mask: np.ndarray | None = None) -> np.ndarray:
    """Smooth illumination of a grey image: a polynomial of ``degree`` in (x, y) fitted to log intensity
    on a 64-px-wide copy, refitted ``iterations`` times without the pixels more than ``reject`` (log)
    below the fit (dark patches, cracks). The drone's own light falls off smoothly towards the image
    edges; a median window replicates the border and leaves those edges looking dark.

    ``mask`` (H, W) bool: fit only where True (the lining). Floor, track bed and the world beyond a portal
    are lit and textured otherwise; left in, they bend the fit, and a plain wall beside them then reads
    as darkened. None (or too few lining pixels): the whole image."""
    H, W = img.shape
    f = 64.0 / W
    size = (64, max(2, round(H * f)))
    small = cv2.resize(img, size, interpolation=cv2.INTER_AREA).astype(float)
    h, w = small.shape
    yy, xx = np.mgrid[:h, :w]
    x, y = (xx.ravel() / (w - 1)) * 2 - 1, (yy.ravel() / max(h - 1, 1)) * 2 - 1
    A = np.column_stack([x ** i * y ** j for i in range(degree + 1) for j in range(degree + 1 - i)])
    z = np.log(np.maximum(small.ravel(), 1.0))
    base = np.ones(len(z), bool)
    if mask is not None:
        inside = cv2.resize(np.asarray(mask, np.float32), size, interpolation=cv2.INTER_AREA).ravel() > 0.99
        if inside.sum() >= 4 * A.shape[1]:  # enough cells for the polynomial's coefficients
            base = inside
    keep = base
    for _ in range(iterations):
        coef, *_ = np.linalg.lstsq(A[keep], z[keep], rcond=None)
        keep = base & (z >= A @ coef - reject)
    Y, X = np.mgrid[:H, :W]
    Xf, Yf = (X / (W - 1)) * 2 - 1, (Y / max(H - 1, 1)) * 2 - 1
    k, fit = 0, np.zeros((H, W))
    for i in range(degree + 1):
        for j in range(degree + 1 - i):
            fit += coef[k] * Xf ** i * Yf ** j
            k += 1
    return np.exp(fit).astype(np.float32)


def thermal_anomaly(thermal_ck: np.ndarray, p: InletParams = InletParams()) -> tuple[np.ndarray, np.ndarray]:
    """Temperature minus local background, K (H, W) float32, and the anomaly mask (delta <= -threshold)."""
    T = np.asarray(thermal_ck, np.float32) / 100.0
    if p.smooth_sigma_px > 0:
        T = cv2.GaussianBlur(T, (0, 0), p.smooth_sigma_px)
    bg = local_background(T, round(p.background_frac * T.shape[1]))
    delta = T - bg
    return delta, delta <= -p.threshold_k


def wet_mask(visual: np.ndarray, p: InletParams = InletParams(),
             lining: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Relative darkening (H, W) float32 and wet mask of a visual image (grey or RGB uint8); ``lining``
    (H, W) bool: the pixels on the lining, the only ones the illumination is fitted to."""
    g = (visual if visual.ndim == 2 else cv2.cvtColor(visual, cv2.COLOR_RGB2GRAY)).astype(np.float32)
    if lining is None:
        g = cv2.GaussianBlur(g, (0, 0), 1.5)
    else:  # normalised: pixels at the lining's edge average lining pixels only (not the floor beside them)
        m = np.asarray(lining, np.float32)
        g = cv2.GaussianBlur(g * m, (0, 0), 1.5) / np.maximum(cv2.GaussianBlur(m, (0, 0), 1.5), 1e-6)
    bg = illumination_fit(g, mask=lining)
    dark = (bg - g) / np.maximum(bg, 1.0)
    m = (dark >= p.wet_darkening).astype(np.uint8)
    m = cv2.morphologyEx(m, cv2.MORPH_OPEN, _disc(5))  # thin dark lines (cracks, joints) are not wet patches
    return dark, m.astype(bool)


def warp_to_image(src: np.ndarray, cam_src: Any, T_map_from_src: np.ndarray, cam_dst: Any,
                  point_map_dst: np.ndarray, fill: float = np.nan) -> np.ndarray:
    """Resample ``src`` (image of ``cam_src``) onto the pixels of another image whose per-pixel lining
    points are ``point_map_dst`` (H, W, 3) (``locate.image_geometry``): project each point into the source
    camera and sample bilinearly. Pixels off the lining or outside the source image get ``fill``."""
    H, W = point_map_dst.shape[:2]
    P = point_map_dst.reshape(-1, 3)
    T = np.linalg.inv(np.asarray(T_map_from_src, float))
    p_src = P @ T[:3, :3].T + T[:3, 3]
    ok = np.all(np.isfinite(p_src), axis=1)
    uv, front = cam_src.project(np.where(ok[:, None], p_src, [0.0, 0.0, 1.0]))
    ok &= front
    ok &= (uv[:, 0] >= 0) & (uv[:, 0] <= src.shape[1] - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= src.shape[0] - 1)
    mx = np.where(ok, uv[:, 0], -10).reshape(H, W).astype(np.float32)
    my = np.where(ok, uv[:, 1], -10).reshape(H, W).astype(np.float32)
    out = cv2.remap(np.asarray(src, np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=0.0).astype(np.float32)
    out[~ok.reshape(H, W)] = fill
    return out


def detect_inlets(visual: np.ndarray, gsd_mm: np.ndarray | float, delta_k_in_visual: np.ndarray | None = None,
                  p: InletParams = InletParams()) -> list[Inlet]:
    """Water inlets in one visual image.

    Parameters
    ----------
    visual : (H, W) or (H, W, 3) uint8.
    gsd_mm : scalar or (H, W) mm per pixel on the lining (NaN off the lining: those pixels are ignored).
    delta_k_in_visual : (H, W) thermal delta (K, from :func:`thermal_anomaly`) warped into the visual
        image (:func:`warp_to_image`), NaN where the thermal camera does not see; None: visual only.

    Returns
    -------
    list of Inlet, largest first.
    """
    H, W = visual.shape[:2]
    g = np.broadcast_to(np.asarray(gsd_mm, float), (H, W))
    on = np.isfinite(g)
    _, wet = wet_mask(visual, p, on if not on.all() else None)
    wet &= on
    if delta_k_in_visual is not None:
        d = np.asarray(delta_k_in_visual, np.float32)
        seen = np.isfinite(d)
        cold = seen & (d <= -p.threshold_k) & on
        grown = cv2.dilate(cold.astype(np.uint8), _disc(2 * p.grow_px + 1)).astype(bool)
        # where the (narrower) thermal camera sees, a wet patch must be cold; outside its view the
        # visual evidence stands alone (reported as not thermally confirmed)
        fused = cold | (wet & grown) | (wet & ~seen)
    else:
        d = None
        fused = wet
    n, lab, stats, cents = cv2.connectedComponentsWithStats(fused.astype(np.uint8), connectivity=8)
    out = []
    for i in range(1, n):
        if stats[i, cv2.CC_STAT_AREA] < p.min_area_px:
            continue
        m = lab == i
        ys_, xs_ = np.nonzero(m)
        ev = np.linalg.eigvalsh(np.cov(np.vstack([xs_, ys_]).astype(float)) + 0.25 * np.eye(2))
        if math.sqrt(ev[1] / ev[0]) > p.max_elongation:
            continue
        gi = g[m]
        area = float(np.nansum(gi ** 2) * 1e-6)
        if area < p.min_area_m2:
            continue
        dt = None
        confirmed = False
        if d is not None:
            vals = d[m]
            vals = vals[np.isfinite(vals)]
            dt = float(np.percentile(vals, 5)) if len(vals) else None
            confirmed = bool(cold[m].any())
        x, y, w, h = (int(v) for v in stats[i, :4])
        out.append(Inlet(mask=m, bbox_px=(x, y, x + w, y + h), area_m2=area, delta_t_k=dt,
                         thermal_confirmed=confirmed, centroid_px=(float(cents[i, 0]), float(cents[i, 1]))))
    out.sort(key=lambda x: -x.area_m2)
    return out


def leakage_class(delta_t_k: float | None, area_m2: float) -> str:
    """A coarse leakage label in the spirit of SIA 272 (dry, damp spots, single drips, dripping):
    images cannot see drips, so "damp spot" for small or weakly cooled patches, "wet area" otherwise."""
    if delta_t_k is not None and delta_t_k <= -1.5 and area_m2 >= 0.05:
        return "wet area"
    return "damp spot" if math.isfinite(area_m2) else "unknown"
