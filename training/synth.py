"""Procedural concrete / asphalt images with rendered cracks and crack-like distractors.

Every image comes with its crack mask from the rendering (no human labels, no third-party
images). Distractors that a crack detector must learn to ignore are drawn but not labelled:
straight formwork / segment joints, cables and pipes, stains, shadows, aggregate pits and
speckle, scratches. Every random draw comes from the ``numpy.random.Generator`` passed in.

Run ``python training/synth.py --n 16 --out /tmp/synth`` to look at samples.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

SS = 4  # supersampling factor for crack rendering (anti-aliased sub-pixel widths)


def _noise(rng: np.random.Generator, h: int, w: int, sigma: float) -> np.ndarray:
    """Unit-variance Gaussian-blurred white noise at scale ``sigma`` px."""
    n = rng.standard_normal((h, w)).astype(np.float32)
    if sigma > 0.3:
        n = cv2.GaussianBlur(n, (0, 0), sigma)
    s = n.std()
    return n / (s if s > 0 else 1.0)


def _texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Base surface luminance (H, W) float32: multi-scale noise plus aggregate speckle and pores."""
    kind = rng.choice(["asphalt", "concrete", "smooth"], p=[0.45, 0.4, 0.15])
    base = rng.uniform(60, 200)
    img = np.full((h, w), base, np.float32)
    for sigma, amp in ((0.0, rng.uniform(1, 6)), (0.6, rng.uniform(3, 14)), (1.2, rng.uniform(2, 10)),
                       (3.0, rng.uniform(0, 6)), (10.0, rng.uniform(0, 8)), (30.0, rng.uniform(0, 12))):
        img += amp * _noise(rng, h, w, sigma)
    area = h * w
    if kind == "asphalt":
        n_grains = int(area * rng.uniform(0.03, 0.12))
        bright = rng.uniform(0.3, 0.7)
    elif kind == "concrete":
        n_grains = int(area * rng.uniform(0.005, 0.04))
        bright = rng.uniform(0.2, 0.6)
    else:
        n_grains = int(area * rng.uniform(0.0, 0.003))
        bright = 0.5
    layer = np.zeros((h, w), np.float32)
    ys = rng.uniform(0, h, n_grains)
    xs = rng.uniform(0, w, n_grains)
    rs = rng.gamma(1.5, 0.45, n_grains) + 0.3
    amps = np.where(rng.random(n_grains) < bright, 1.0, -1.0) * rng.uniform(10, 60, n_grains)
    for y, x, r, a in zip(ys, xs, rs, amps, strict=True):
        cv2.circle(layer, (int(x * 4), int(y * 4)), max(1, int(r * 4)), float(a), -1, cv2.LINE_AA, shift=2)
    img += cv2.GaussianBlur(layer, (0, 0), rng.uniform(0.4, 1.0))
    # Air pores / pits: dark round holes, 1-4 px, the classic false positive of thin-line filters.
    n_pores = int(area * rng.uniform(0.0, 0.002))
    for _ in range(n_pores):
        cv2.ellipse(img, (int(rng.uniform(0, w) * 4), int(rng.uniform(0, h) * 4)),
                    (int(rng.uniform(1, 4) * 4), int(rng.uniform(1, 3) * 4)), rng.uniform(0, 180), 0, 360,
                    float(base - rng.uniform(20, 70)), -1, cv2.LINE_AA, shift=2)
    return img


def _stains(rng: np.random.Generator, img: np.ndarray) -> None:
    h, w = img.shape
    for _ in range(rng.poisson(1.2)):
        layer = np.zeros((h, w), np.float32)
        c = (int(rng.uniform(0, w)), int(rng.uniform(0, h)))
        ax = (int(rng.uniform(5, w / 2)), int(rng.uniform(5, h / 2)))
        cv2.ellipse(layer, c, ax, rng.uniform(0, 180), 0, 360, 1.0, -1)
        layer = cv2.GaussianBlur(layer, (0, 0), rng.uniform(2, 15))
        # Blotchy edges: modulate by low-frequency noise.
        layer *= np.clip(1.0 + 0.6 * _noise(rng, h, w, rng.uniform(3, 10)), 0, 2)
        img += layer * rng.choice([-1.0, 1.0], p=[0.7, 0.3]) * rng.uniform(10, 50)


def _joint(rng: np.random.Generator, img: np.ndarray) -> None:
    """A straight groove across the image: formwork / segment joint (not a crack)."""
    h, w = img.shape
    theta = rng.choice([0.0, np.pi / 2]) + rng.normal(0, 0.15) if rng.random() < 0.7 else rng.uniform(0, np.pi)
    c = np.array([rng.uniform(0, w), rng.uniform(0, h)])
    d = np.array([np.cos(theta), np.sin(theta)]) * 2 * (h + w)
    p0, p1 = c - d, c + d
    width = rng.uniform(1.0, 7.0)
    depth = rng.uniform(15, 70)
    layer = np.zeros((h * SS, w * SS), np.float32)
    cv2.line(layer, tuple(int(v) for v in p0 * SS), tuple(int(v) for v in p1 * SS), 1.0,
             max(1, int(width * SS)), cv2.LINE_AA)
    layer = cv2.resize(layer, (w, h), interpolation=cv2.INTER_AREA)
    layer = cv2.GaussianBlur(layer, (0, 0), rng.uniform(0.3, 1.2))
    img -= depth * layer
    if rng.random() < 0.5:  # a bright chamfer edge beside the groove
        n = np.array([-np.sin(theta), np.cos(theta)]) * (width / 2 + 1.5)
        edge = np.zeros((h, w), np.float32)
        cv2.line(edge, tuple(int(v) for v in (p0 + n) * 4), tuple(int(v) for v in (p1 + n) * 4), 1.0,
                 2, cv2.LINE_AA, shift=2)
        img += rng.uniform(5, 30) * cv2.GaussianBlur(edge, (0, 0), 0.8)


def _smooth_curve(rng: np.random.Generator, h: int, w: int, n: int = 6) -> np.ndarray:
    """A smooth (cable-like) curve across the image, (K, 2) float px (x, y)."""
    t = np.linspace(0, 1, n)
    start = np.array([rng.uniform(-0.2, 0.2) * w, rng.uniform(0, h)])
    end = np.array([w * rng.uniform(1.0, 1.2), rng.uniform(0, h)])
    if rng.random() < 0.5:
        start, end = start[::-1] * [h / w, w / h], end[::-1] * [h / w, w / h]
    pts = start[None] + t[:, None] * (end - start)[None]
    pts += rng.normal(0, 0.15 * min(h, w), pts.shape) * np.sin(np.pi * t)[:, None]
    tt = np.linspace(0, 1, 200)
    curve = np.stack([np.interp(tt, t, pts[:, 0]), np.interp(tt, t, pts[:, 1])], 1).astype(np.float32)
    # Cables sag smoothly: low-pass the piecewise-linear control polygon.
    return cv2.GaussianBlur(curve[:, None, :], (1, 0), sigmaX=0.1, sigmaY=12.0)[:, 0, :].astype(float)


def _cable(rng: np.random.Generator, img: np.ndarray) -> None:
    """A cable or pipe: smooth, wide (4-16 px), shaded cylinder, optionally with a shadow."""
    h, w = img.shape
    pts = _smooth_curve(rng, h, w)
    width = rng.uniform(3, 16)
    layer = np.zeros((h, w), np.float32)
    cv2.polylines(layer, [np.round(pts * 4).astype(np.int32)], False, 1.0, max(1, int(width)), cv2.LINE_AA, 2)
    tone = rng.uniform(20, 120) if rng.random() < 0.5 else rng.uniform(160, 240)
    if rng.random() < 0.6:
        shadow = np.roll(layer, (int(rng.uniform(2, 8)), int(rng.uniform(-4, 4))), (0, 1))
        img -= rng.uniform(10, 40) * cv2.GaussianBlur(shadow, (0, 0), 2.0)
    soft = cv2.GaussianBlur(layer, (0, 0), 0.7)
    img *= 1 - soft
    img += soft * tone


def _random_walk(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A tortuous crack centre-line, (K, 2) float px (x, y), step ~1 px."""
    length = rng.uniform(0.3, 1.6) * max(h, w)
    x = np.array([rng.uniform(0, w), rng.uniform(0, h)])
    theta = rng.uniform(0, 2 * np.pi)
    step = 1.0
    # Direction persistence with occasional kinks: the look of shrinkage / fatigue cracks.
    sigma_turn = rng.uniform(0.05, 0.3)
    drift = rng.normal(0, 0.01)
    pts = [x.copy()]
    n = int(length / step)
    theta0 = theta
    for _ in range(n):
        theta += rng.normal(drift, sigma_turn)
        theta = theta0 + np.clip(theta - theta0, -1.2, 1.2)  # keep a main direction
        if rng.random() < 0.02:
            theta += rng.normal(0, 0.8)
        x = x + step * np.array([np.cos(theta), np.sin(theta)])
        pts.append(x.copy())
    pts = np.asarray(pts)
    # Fine-scale jaggedness of real cracks (grain-boundary paths): a perpendicular jitter of a few
    # tenths of a pixel to a pixel, correlated over a few steps.
    if len(pts) > 3:
        tang = np.gradient(pts, axis=0)
        tang /= np.maximum(np.linalg.norm(tang, axis=1, keepdims=True), 1e-6)
        normal = np.stack([-tang[:, 1], tang[:, 0]], 1)
        jit = cv2.GaussianBlur(rng.standard_normal((len(pts), 1)).astype(np.float32), (1, 0), sigmaX=0.1,
                               sigmaY=rng.uniform(0.7, 2.0))[:, 0]
        pts = pts + normal * (jit * rng.uniform(0.3, 1.5))[:, None]
    return pts


def _crack(rng: np.random.Generator, h: int, w: int, darkness: np.ndarray, mask: np.ndarray,
           pts: np.ndarray | None = None, max_width: float | None = None) -> None:
    """Render one crack (and maybe branches) into ``darkness`` (0..1, supersampled) and ``mask``."""
    if pts is None:
        pts = _random_walk(rng, h, w)
    k = len(pts)
    wmax = max_width if max_width is not None else rng.choice([rng.uniform(0.8, 2.0), rng.uniform(1.5, 5.0)])
    # Width varies smoothly along the crack and tapers at the ends.
    wprof = wmax * (0.6 + 0.4 * (1 + _noise(rng, 1, k, max(2.0, k / 15))[0]) / 2)
    taper = np.minimum(1.0, np.minimum(np.arange(k), np.arange(k)[::-1]) / max(3.0, 0.1 * k))
    wprof = np.maximum(0.6, wprof * (0.3 + 0.7 * taper))
    core = rng.uniform(0.7, 1.0)
    seg = 4
    for i in range(0, k - 1, seg):
        a, b = pts[i], pts[min(i + seg, k - 1)]
        wd = float(wprof[i])
        th = max(1, int(round(wd * SS)))
        pa = tuple(int(v) for v in np.round(a * SS))
        pb = tuple(int(v) for v in np.round(b * SS))
        cv2.line(darkness, pa, pb, core, th, cv2.LINE_8)
        # Label: the rendered footprint plus a 1 px margin, at least 3 px wide (annotators outline generously).
        cv2.line(mask, tuple(int(v) for v in np.round(a)), tuple(int(v) for v in np.round(b)), 1,
                 max(3, int(round(wd + 2))), cv2.LINE_8)
    if rng.random() < 0.35 and k > 40:
        j = int(rng.uniform(0.2, 0.8) * k)
        sub = _random_walk(rng, h, w)[: int(rng.uniform(0.2, 0.6) * k)]
        sub = sub - sub[0] + pts[j]
        _crack(rng, h, w, darkness, mask, sub, max_width=float(wprof[j]) * 0.8)


def sample(rng: np.random.Generator, h: int = 128, w: int = 128) -> tuple[np.ndarray, np.ndarray]:
    """One synthetic image and its crack mask.

    Returns
    -------
    image : (h, w) uint8 grey image.
    mask : (h, w) uint8, 1 = crack.
    """
    img = _texture(rng, h, w)
    _stains(rng, img)
    if rng.random() < 0.3:
        _joint(rng, img)
    if rng.random() < 0.1:
        _joint(rng, img)
    if rng.random() < 0.15:
        _cable(rng, img)
    if rng.random() < 0.15:  # faint straight scratches / formwork marks
        for _ in range(rng.integers(1, 4)):
            p0 = rng.uniform(0, 1, 2) * [w, h]
            p1 = rng.uniform(0, 1, 2) * [w, h]
            cv2.line(img, tuple(int(v) for v in p0), tuple(int(v) for v in p1), float(img.mean() - rng.uniform(5, 25)),
                     1, cv2.LINE_AA)
    mask = np.zeros((h, w), np.uint8)
    darkness = np.zeros((h * SS, w * SS), np.float32)
    n_cracks = rng.choice([0, 1, 1, 1, 2, 2, 3])
    for _ in range(n_cracks):
        _crack(rng, h, w, darkness, mask)
    if n_cracks:
        dark = cv2.resize(darkness, (w, h), interpolation=cv2.INTER_AREA)
        dark = cv2.GaussianBlur(dark, (0, 0), rng.uniform(0.3, 0.9))
        # Contrast against the texture, not absolute: a labelled crack must stand out of the grain as
        # it does for an annotator (3-9 x the fine-texture RMS), thin ones included.
        tex = float(np.std(img - cv2.GaussianBlur(img, (0, 0), 3.0)))
        depth = min(rng.uniform(3.0, 9.0) * max(tex, 2.0), 0.85 * float(img.mean()))
        on = dark[mask > 0]
        peak = float(np.percentile(on, 90)) if on.size else 1.0
        dark = np.clip(dark / max(peak, 0.2), 0, 1)
        # Cracks are shadowed voids: darken multiplicatively, plus a faint bright lip sometimes.
        img = img - depth * dark * (img / max(img.mean(), 1.0))
        if rng.random() < 0.3:
            lip = cv2.GaussianBlur(dark, (0, 0), 2.0) - dark
            img += rng.uniform(0, 20) * np.clip(lip, 0, 1)
    # Lighting: a smooth multiplicative field and sometimes a hard shadow edge.
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    g = 1 + rng.uniform(-0.3, 0.3) * (xx / w - 0.5) + rng.uniform(-0.3, 0.3) * (yy / h - 0.5)
    g *= 1 + 0.12 * _noise(rng, h, w, rng.uniform(20, 60))
    if rng.random() < 0.15:
        a = rng.uniform(0, np.pi)
        edge = (np.cos(a) * (xx - w / 2) + np.sin(a) * (yy - h / 2) + rng.uniform(-w / 3, w / 3))
        g *= 1 - rng.uniform(0.2, 0.5) * cv2.GaussianBlur((edge > 0).astype(np.float32), (0, 0), rng.uniform(1, 6))
    img *= np.clip(g, 0.3, 1.7)
    if rng.random() < 0.4:
        img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.3, 1.0))
    img += rng.normal(0, rng.uniform(0.5, 5), img.shape).astype(np.float32)
    # Keep the exposure inside the sensor's range: a clipped crack is an invisible but labelled one.
    hi = np.percentile(img, 99.5)
    if hi > 245:
        img *= 245 / hi
    img = np.maximum(img, 0)
    gamma = rng.uniform(0.8, 1.25)
    img = 255.0 * (np.clip(img, 0, 255) / 255.0) ** gamma
    out = np.clip(img, 0, 255).astype(np.uint8)
    if rng.random() < 0.6:  # JPEG artefacts like the camera's
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(rng.uniform(50, 95))])
        out = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    return out, mask


def dataset(seed: int, n: int, h: int = 128, w: int = 128) -> tuple[np.ndarray, np.ndarray]:
    """``n`` samples from one seed: images (n, h, w) uint8 and masks (n, h, w) uint8."""
    rng = np.random.default_rng(seed)
    imgs = np.empty((n, h, w), np.uint8)
    masks = np.empty((n, h, w), np.uint8)
    for i in range(n):
        imgs[i], masks[i] = sample(rng, h, w)
    return imgs, masks


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    imgs, masks = dataset(a.seed, a.n, a.size, a.size)
    a.out.mkdir(parents=True, exist_ok=True)
    for i, (im, m) in enumerate(zip(imgs, masks, strict=True)):
        cv2.imwrite(str(a.out / f"{i:04d}.png"), np.hstack([im, m * 255]))


if __name__ == "__main__":
    main()
