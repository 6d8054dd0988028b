"""Crack segmentation and measurement on single images.

Two methods behind one call, :func:`detect_cracks`:

``classical``
    illumination normalisation -> multi-scale black-hat (dark thin structures) -> robust z-score
    (median + k * MAD) -> hysteresis -> connected-component shape filter (long, thin) -> rejection of
    straight, continuous lines (formwork / segment joints, cable edges).
``learned``
    a tiny U-Net trained only on the project's own synthetic images (``training/``), run through
    OpenCV's DNN module from ``models/crack_unet.onnx``; its probability map is thresholded with
    hysteresis and passed through the same shape filter and joint rejection.

``auto`` uses the method that scored better on the tuning split, as recorded beside the model
(``models/crack_unet.json``, key ``auto_prefers``); without a model file, the classical chain.
:func:`measure_cracks` turns a result into per-crack length and width in mm from a (per-pixel) GSD.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from tunnelreport.defects.preprocess import normalise_illumination, to_gray

MODEL_DIR = Path(__file__).resolve().parent / "models"
MODEL_PATH = MODEL_DIR / "crack_unet.onnx"
MODEL_META_PATH = MODEL_DIR / "crack_unet.json"
TILE_PX = 1024  # network input tile side, px (bounds cv2.dnn memory on 20 MP frames)
TILE_MARGIN_PX = 64


class Method(enum.StrEnum):
    AUTO = "auto"
    CLASSICAL = "classical"
    LEARNED = "learned"


def parse_method(method: str | Method) -> Method:
    """A crack method from its name; BadInput (exit 2) naming the valid ones otherwise."""
    try:
        return Method(method)
    except ValueError:
        from tunnelreport.errors import BadInput

        raise BadInput(f"--method: unknown {method!r}; choose from {', '.join(x.value for x in Method)}") from None


@dataclass(frozen=True)
class ClassicalParams:
    """Parameters of the classical chain (defaults tuned on CrackForest 001-072, 2 px tolerance).

    blackhat_sizes_px : side of the square structuring elements of the black-hat, px; a crack up to
        about size - 2 px wide responds.
    smooth_sigma_px : Gaussian pre-smoothing of the normalised image, px.
    hi_k, lo_k : hysteresis thresholds on the black-hat response as median + k * 1.4826 * MAD.
    line_length_px : if > 0, the response is averaged along line segments of this length in
        ``n_orientations`` directions and the best direction kept: elongated structures add up,
        isolated pits and aggregate speckle do not (0 = off).
    """

    blackhat_sizes_px: tuple[int, ...] = (7, 11)
    smooth_sigma_px: float = 1.5
    hi_k: float = 3.5
    lo_k: float = 1.0
    line_length_px: int = 0
    n_orientations: int = 12


@dataclass(frozen=True)
class ShapeParams:
    """Component shape filter and straight-joint rejection, shared by both methods.

    min_length_px : a component's extent (long side of its rotated bounding box) must reach this.
    max_fill : area / (length * length) above this is a blob (stain, pit), not a line.
    joint_min_length_px : a straight run at least this long ...
    joint_max_offset_px : ... whose pixels stay within this distance of one line is a joint.
    joint_band_px : half-width of the band removed around a detected joint, px.
    grow_px : dilation of the final mask, px (0 = none).
    centreline_px : if >= 0, the output mask is the skeleton dilated by this radius, px, instead of
        the thresholded region (whose frayed edges follow the aggregate, not the crack).
    centre_support : at least this fraction of a component's centre-line pixels must exceed the high
        hysteresis threshold (0 = off: hysteresis alone needs one such pixel). A crack is evidence along
        its length; a chain of aggregate pits that the low threshold joins peaks at a few of them only.
        Off for the classical chain (it costs it 0.003-0.007 F1 on CrackForest); the learned model's
        value is stored beside it (``crack_unet.json``: 0.15). In simulated tunnel images such chains
        have 5-8 % of their centre-line above the network's threshold, a 0.7 mm crack at 1.4 mm GSD
        85 %; on CrackForest 001-072, 95 % of the true components have more than 17.6 %.
    """

    min_length_px: float = 40.0
    max_fill: float = 0.12
    joint_min_length_px: float = 120.0
    joint_max_offset_px: float = 1.5
    joint_min_support: float = 0.9
    joint_band_px: int = 3
    grow_px: int = 0
    centreline_px: int = -1
    centre_support: float = 0.0


@dataclass(frozen=True)
class LearnedParams:
    """Hysteresis on the network's crack probability (thresholds chosen on CrackForest 001-072).

    classical_weight : weight of the classical chain's evidence (:func:`classical_probability`) in a
        convex blend with the network's probability before thresholding (0 = network only).
    """

    hi_prob: float = 0.6
    lo_prob: float = 0.35
    classical_weight: float = 0.0


@dataclass(frozen=True)
class CrackResult:
    """Segmentation of one image.

    mask : (H, W) uint8, 255 = crack.
    polylines : centre-lines, each a (K, 2) float array of (x_px, y_px).
    probability : (H, W) float32 crack evidence in [0, 1] (network probability, or the classical
        response scaled so that the high hysteresis threshold maps to 0.5).
    method : the method that produced it.
    darkness : (H, W) float32, how much darker than its closed (crack-free) surroundings each pixel
        is, grey levels; used to measure width at half depth (None: width from the mask alone).
    background : (H, W) float32, that crack-free surroundings' grey level (the closing); with
        ``darkness`` it gives the photometric width of cracks narrower than the blur.
    """

    mask: np.ndarray
    polylines: list[np.ndarray]
    probability: np.ndarray
    method: Method = Method.CLASSICAL
    darkness: np.ndarray | None = field(default=None, repr=False)
    background: np.ndarray | None = field(default=None, repr=False)


@dataclass(frozen=True)
class Crack:
    """One connected crack.

    length_mm : centre-line length (all branches), mm.
    max_width_mm, mean_width_mm : width across the crack along its centre-line, mm.
    polyline_px : (K, 2) (x_px, y_px) of its longest branch.
    branches_px : every branch of its centre-line.
    bbox : (x0, y0, x1, y1) px, inclusive-exclusive.
    width_resolved : False when the crack is narrower than the image resolves (its half-depth width
        is at the blur's floor): its widths are then photometric (see :func:`measure_cracks`).
    """

    length_mm: float
    max_width_mm: float
    mean_width_mm: float
    polyline_px: np.ndarray
    bbox: tuple[int, int, int, int]
    branches_px: tuple[np.ndarray, ...] = ()
    length_px: float = 0.0
    max_width_px: float = 0.0
    mean_width_px: float = 0.0
    width_resolved: bool = True


# ---------------------------------------------------------------------------------------------- stages


def _robust_z(r: np.ndarray) -> np.ndarray:
    med = float(np.median(r))
    mad = float(np.median(np.abs(r - med))) * 1.4826
    return (r - med) / max(mad, 1e-6)


def classical_response(gray: np.ndarray, p: ClassicalParams = ClassicalParams()) -> np.ndarray:
    """Robust z-score of the multi-scale black-hat of the normalised image, (H, W) float32."""
    z = normalise_illumination(gray)
    if p.smooth_sigma_px > 0:
        z = cv2.GaussianBlur(z, (0, 0), p.smooth_sigma_px)
    resp = np.zeros_like(z)
    for s in p.blackhat_sizes_px:
        k = cv2.getStructuringElement(cv2.MORPH_RECT, (s, s))
        resp = np.maximum(resp, cv2.morphologyEx(z, cv2.MORPH_BLACKHAT, k))
    if p.line_length_px > 1:
        resp = oriented_line_mean(resp, p.line_length_px, p.n_orientations)
    return _robust_z(resp).astype(np.float32)


@functools.lru_cache(maxsize=16)
def _line_kernels(length_px: int, n: int) -> tuple[np.ndarray, ...]:
    ks = []
    c = length_px // 2
    for i in range(n):
        t = np.pi * i / n
        k = np.zeros((2 * c + 1, 2 * c + 1), np.float32)
        d = np.array([np.cos(t), np.sin(t)]) * (length_px - 1) / 2
        cv2.line(k, (int(round(c - d[0] * 1)), int(round(c - d[1]))), (int(round(c + d[0])), int(round(c + d[1]))),
                 1.0, 1, cv2.LINE_AA)
        ks.append(k / k.sum())
    return tuple(ks)


def oriented_line_mean(resp: np.ndarray, length_px: int, n_orientations: int = 12) -> np.ndarray:
    """Max over ``n_orientations`` directions of the mean of ``resp`` along a centred segment, (H, W)."""
    out = np.full(resp.shape, -np.inf, np.float32)
    for k in _line_kernels(int(length_px), int(n_orientations)):
        out = np.maximum(out, cv2.filter2D(resp, cv2.CV_32F, k, borderType=cv2.BORDER_REFLECT))
    return out


def hysteresis(resp: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """(H, W) bool: 8-connected components of ``resp > lo`` that contain a pixel ``> hi``."""
    weak = (resp > lo).astype(np.uint8)
    n, lab = cv2.connectedComponents(weak, connectivity=8)
    if n <= 1:
        return np.zeros(resp.shape, bool)
    keep = np.zeros(n, bool)
    keep[np.unique(lab[resp > hi])] = True
    keep[0] = False
    return keep[lab]


def shape_filter(mask: np.ndarray, p: ShapeParams = ShapeParams()) -> np.ndarray:
    """Keep components that are long and thin, (H, W) bool."""
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    keep = np.zeros(n, bool)
    for i in range(1, n):
        area = stats[i, cv2.CC_STAT_AREA]
        if max(stats[i, cv2.CC_STAT_WIDTH], stats[i, cv2.CC_STAT_HEIGHT]) < p.min_length_px * 0.7:
            continue
        x, y, w, h = stats[i, :4]
        ys, xs = np.nonzero(lab[y:y + h, x:x + w] == i)
        (_, _), (rw, rh), _ = cv2.minAreaRect(np.stack([xs, ys], 1).astype(np.float32))
        length = max(rw, rh)
        if length >= p.min_length_px and area / max(length * length, 1.0) <= p.max_fill:
            keep[i] = True
    return keep[lab]


def reject_joints(mask: np.ndarray, p: ShapeParams = ShapeParams()) -> tuple[np.ndarray, list[np.ndarray]]:
    """Remove long straight runs (formwork / segment joints, cable edges) from a crack mask.

    A real crack meanders: over ``joint_min_length_px`` its centre-line leaves any one straight line
    by more than ``joint_max_offset_px``. Joints do not. Straight candidates come from a
    probabilistic Hough transform of the skeleton; a candidate is a joint when at least
    ``joint_min_support`` of its length lies on the skeleton (within the offset).

    The band cut around a joint is as wide as the mask is there (at least ``joint_band_px`` each
    side), so no strips of the joint's own edges are left. A joint runs on beyond the run that was
    found, across the lining: pieces left that lie mostly (70 %) within the band of a joint's line
    continued to the image borders go too (the band widening by ``JOINT_FAN`` px per px there, for a
    joint that curves over the arch). These are the stubs past a T-junction of two joints, or by the
    image border, too short or too curved to be found as joints themselves.

    Returns
    -------
    mask : (H, W) bool with joint bands removed.
    joints : list of (2, 2) float arrays, the end points (x_px, y_px) of each rejected joint.
    """
    from tunnelreport.defects.kernels import thin

    m = mask.astype(bool)
    if not m.any():
        return m, []
    skel = thin(m)
    L = p.joint_min_length_px
    near = cv2.dilate(skel, cv2.getStructuringElement(cv2.MORPH_ELLIPSE,
                                                      (2 * int(p.joint_max_offset_px) + 1,) * 2))
    # Hough on the widened skeleton: the one-pixel staircase of a slightly tilted joint otherwise
    # breaks the probabilistic Hough's segment walk into short pieces.
    lines = cv2.HoughLinesP(near * 255, rho=1, theta=np.pi / 360, threshold=int(L * 0.5),
                            minLineLength=int(L), maxLineGap=int(max(2, L * 0.03)))
    if lines is None or len(lines) == 0:
        return m, []
    lines = np.asarray(lines).reshape(-1, 4)  # OpenCV 4 gives (N, 1, 4), OpenCV 5 (N, 4)
    dist = cv2.distanceTransform(m.astype(np.uint8), cv2.DIST_L2, 3)
    band = np.zeros(m.shape, np.uint8)
    ext = np.zeros(m.shape, np.uint8)
    joints = []
    h, w = m.shape
    reach = 2.0 * (h + w)
    for x0, y0, x1, y1 in lines:
        n = int(np.hypot(x1 - x0, y1 - y0)) + 1
        xs = np.clip(np.round(np.linspace(x0, x1, n)).astype(int), 0, w - 1)
        ys = np.clip(np.round(np.linspace(y0, y1, n)).astype(int), 0, h - 1)
        if near[ys, xs].mean() < p.joint_min_support:
            continue
        half = max(p.joint_band_px, int(np.ceil(np.percentile(dist[ys, xs], 90))) + 1)
        cv2.line(band, (int(x0), int(y0)), (int(x1), int(y1)), 1, 2 * half + 1)
        _joint_wedges(ext, np.array([x0, y0], float), np.array([x1, y1], float),
                      half + float(np.ceil(p.joint_max_offset_px)), reach)
        joints.append(np.array([[x0, y0], [x1, y1]], float))
    if not joints:
        return m, []
    m = m & (band == 0)
    n_c, lab = cv2.connectedComponents(m.astype(np.uint8), connectivity=8)
    if n_c > 1:
        inside = np.bincount(lab[ext > 0], minlength=n_c)
        total = np.bincount(lab.ravel(), minlength=n_c)
        drop = inside >= 0.7 * np.maximum(total, 1)
        drop[0] = False
        m = m & ~drop[lab]
    return m, joints


JOINT_FAN = 0.05  # half-width growth (px per px) of a joint's band beyond the run found: curved continuations


def _joint_wedges(ext: np.ndarray, a: np.ndarray, b: np.ndarray, half: float, reach: float) -> None:
    """Fill into ``ext`` the band of the joint run a -> b continued past both ends to ``reach`` px: ``half`` px
    either side at the run's ends, widening by ``JOINT_FAN`` px per px beyond them (a joint continued over
    the arch curves away from the straight line of its run on the wall)."""
    u = b - a
    u /= max(float(np.hypot(*u)), 1e-9)
    nrm = np.array([-u[1], u[0]])
    cv2.line(ext, tuple(int(round(v)) for v in a), tuple(int(round(v)) for v in b), 1, 2 * int(round(half)) + 1)
    for p0, direction in ((b, u), (a, -u)):
        far = p0 + direction * reach
        w_far = half + JOINT_FAN * reach
        poly = np.array([p0 + nrm * half, far + nrm * w_far, far - nrm * w_far, p0 - nrm * half])
        cv2.fillConvexPoly(ext, np.round(poly).astype(np.int32), 1)


def support_filter(mask: np.ndarray, evidence: np.ndarray, hi: float, p: ShapeParams = ShapeParams()) -> np.ndarray:
    """Keep the components of which at least ``p.centre_support`` of the centre-line pixels have
    ``evidence > hi`` (the high hysteresis threshold, in the evidence's units), (H, W) bool."""
    from tunnelreport.defects.kernels import thin

    m = mask.astype(bool)
    if p.centre_support <= 0 or not m.any():
        return m
    n, lab = cv2.connectedComponents(m.astype(np.uint8), connectivity=8)
    sk = thin(m) > 0
    lab_sk = lab[sk]
    total = np.bincount(lab_sk, minlength=n)
    strong = np.bincount(lab_sk[evidence[sk] > hi], minlength=n)
    keep = strong >= p.centre_support * np.maximum(total, 1)
    keep[0] = False
    return keep[lab]


# ---------------------------------------------------------------------------------------------- model


@functools.lru_cache(maxsize=2)
def _load_net(path: str):
    if not Path(path).exists():
        raise FileNotFoundError(f"crack model not found: {path}")
    return cv2.dnn.readNetFromONNX(path)


@functools.lru_cache(maxsize=2)
def _model_meta(path: str) -> dict:
    p = Path(path)
    return json.loads(p.read_text()) if p.exists() else {}


def learned_probability(gray: np.ndarray, model_path: Path = MODEL_PATH) -> np.ndarray:
    """Crack probability of the tiny U-Net, (H, W) float32 in [0, 1]."""
    net = _load_net(str(model_path))
    scale = float(_model_meta(str(Path(model_path).with_suffix(".json"))).get("input_scale", 3.0))
    z = normalise_illumination(gray) / scale
    h, w = z.shape
    logit = np.empty((h, w), np.float32)
    # Tiles bound the network's memory on large frames; the overlap exceeds the U-Net's receptive
    # field (~70 px for three 2x poolings of two 3x3 convolutions each) so seams do not show.
    tile, margin = TILE_PX, TILE_MARGIN_PX
    for y0 in range(0, h, tile):
        for x0 in range(0, w, tile):
            ya, yb = max(0, y0 - margin), min(h, y0 + tile + margin)
            xa, xb = max(0, x0 - margin), min(w, x0 + tile + margin)
            sub = z[ya:yb, xa:xb]
            # The U-Net pools three times: pad to multiples of 8 by reflection, crop the output back.
            sh, sw = sub.shape
            sub = cv2.copyMakeBorder(sub, 0, (-sh) % 8, 0, (-sw) % 8, cv2.BORDER_REFLECT)
            net.setInput(np.ascontiguousarray(sub[None, None], np.float32))
            out = net.forward()[0, 0, :sh, :sw]
            ty, tx = min(tile, h - y0), min(tile, w - x0)
            logit[y0:y0 + ty, x0:x0 + tx] = out[y0 - ya:y0 - ya + ty, x0 - xa:x0 - xa + tx]
    return (1.0 / (1.0 + np.exp(-logit))).astype(np.float32)



def model_available(model_path: Path = MODEL_PATH) -> bool:
    return Path(model_path).exists()


def auto_method(model_path: Path = MODEL_PATH) -> Method:
    """The method ``auto`` runs: the learned model when present and its JSON does not say that the
    classical chain scored better on the tuning split (``"auto_prefers"``), else the classical chain."""
    if not model_available(model_path):
        return Method.CLASSICAL
    prefers = _model_meta(str(Path(model_path).with_suffix(".json"))).get("auto_prefers", "learned")
    return Method(prefers)


# ---------------------------------------------------------------------------------------------- API


def detect_cracks(
    image: np.ndarray,
    method: Method | str = Method.AUTO,
    classical: ClassicalParams = ClassicalParams(),
    shape: ShapeParams | None = None,
    learned: LearnedParams | None = None,
    model_path: Path = MODEL_PATH,
) -> CrackResult:
    """Segment cracks in one image.

    Parameters
    ----------
    image : (H, W) grey or (H, W, 3) BGR uint8.
    method : "auto", "classical" or "learned".
    classical, shape, learned : parameter overrides; ``None`` takes the defaults (for the learned
        method: the thresholds stored beside the model in ``crack_unet.json``).
    model_path : ONNX file of the learned model.

    Returns
    -------
    CrackResult with a uint8 mask (255 = crack), centre-line polylines and a probability map.
    """
    method = Method(method)
    if method is Method.AUTO:
        method = auto_method(model_path)
    gray = to_gray(image)
    if method is Method.CLASSICAL:
        resp = classical_response(gray, classical)
        evidence, hi = resp, classical.hi_k
        raw = hysteresis(resp, classical.lo_k, classical.hi_k)
        prob = classical_probability(resp, classical)
        shape = shape if shape is not None else ShapeParams()
    else:
        if learned is None or shape is None:
            tuned_learned, tuned_shape = tuned_learned_params(model_path)
            learned = learned if learned is not None else tuned_learned
            shape = shape if shape is not None else tuned_shape
        prob = learned_probability(gray, model_path)
        if learned.classical_weight > 0:
            pc = classical_probability(classical_response(gray, classical), classical)
            prob = (1.0 - learned.classical_weight) * prob + learned.classical_weight * pc
        evidence, hi = prob, learned.hi_prob
        raw = hysteresis(prob, learned.lo_prob, learned.hi_prob)
    mask = post_process(raw, evidence, hi, shape).astype(np.uint8) * 255
    bg = background(gray)
    return CrackResult(mask=mask, polylines=trace_polylines(mask), probability=prob.astype(np.float32),
                       method=method, darkness=bg - np.asarray(gray, np.float32), background=bg)


WIDTH_CLOSING_PX = 21  # closing wider than the widest crack we measure (~19 px), so it fills cracks


def background(gray: np.ndarray) -> np.ndarray:
    """The morphological closing: a crack-free estimate of the surface's grey level, (H, W) float32."""
    k = cv2.getStructuringElement(cv2.MORPH_RECT, (WIDTH_CLOSING_PX, WIDTH_CLOSING_PX))
    return cv2.morphologyEx(np.asarray(gray, np.float32), cv2.MORPH_CLOSE, k)


def half_depth_mask(mask: np.ndarray, dark: np.ndarray, skel: np.ndarray, reach_px: int = 10) -> np.ndarray:
    """Pixels near the crack at least half as dark as the crack's centre-line there (FWHM width).

    The detection mask is wider than the crack (smoothing, tolerance-friendly training labels), so
    width is measured on this mask instead: full width at half maximum of the darkness profile,
    the usual definition for a blurred line. The peak is the darkness of the nearest centre-line
    pixels within ``reach_px`` (a grey dilation of the darkness sampled on the skeleton).
    """
    peak_on_skel = np.where(skel > 0, dark, 0).astype(np.float32)
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * reach_px + 1,) * 2)
    peak = cv2.dilate(peak_on_skel, k)
    near = cv2.dilate((mask > 0).astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
    return ((near > 0) & (peak > 0) & (dark >= 0.5 * peak)) | (skel > 0)


def classical_probability(resp: np.ndarray, p: ClassicalParams = ClassicalParams()) -> np.ndarray:
    """Logistic map of the classical response: 0.5 at ``hi_k``, 0.27 at ``lo_k``, (H, W) float32."""
    return (1.0 / (1.0 + np.exp(-(resp - p.hi_k) / max(p.hi_k - p.lo_k, 1e-3)))).astype(np.float32)


def post_process(raw: np.ndarray, evidence: np.ndarray, hi: float, shape: ShapeParams) -> np.ndarray:
    """Both methods' chain after hysteresis (``raw``): shape filter, joint rejection, shape filter again
    (pieces left after cutting a joint out must still look like cracks), centre-line support of
    ``evidence`` above ``hi``, then the output mask (:func:`finish_mask`); (H, W) bool."""
    m = shape_filter(raw, shape)
    m, _ = reject_joints(m, shape)
    m = shape_filter(m, shape)
    m = support_filter(m, evidence, hi, shape)
    return finish_mask(m, shape)


def finish_mask(m: np.ndarray, shape: ShapeParams) -> np.ndarray:
    """Optional centre-line output and dilation of a filtered crack mask, (H, W) bool."""
    from tunnelreport.defects.kernels import thin

    if shape.centreline_px >= 0 and m.any():
        m = thin(m) > 0
        if shape.centreline_px > 0:
            k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * shape.centreline_px + 1,) * 2)
            m = cv2.dilate(m.astype(np.uint8), k).astype(bool)
    if shape.grow_px > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * shape.grow_px + 1,) * 2)
        m = cv2.dilate(m.astype(np.uint8), k).astype(bool)
    return m


def tuned_learned_params(model_path: Path = MODEL_PATH) -> tuple[LearnedParams, ShapeParams]:
    """Thresholds chosen for a model on CrackForest 001-072, read from the JSON beside it."""
    meta = _model_meta(str(Path(model_path).with_suffix(".json")))
    t = meta.get("thresholds", {})
    lp = LearnedParams(**{k: float(t[k]) for k in ("hi_prob", "lo_prob", "classical_weight") if k in t})
    keys = ("min_length_px", "max_fill", "grow_px", "centreline_px", "centre_support")
    sp = dataclasses.replace(ShapeParams(), **{k: type(getattr(ShapeParams(), k))(t[k]) for k in keys if k in t})
    return lp, sp


# ---------------------------------------------------------------------------------------------- geometry

_NBR = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]


def _trace_skeleton(skel: np.ndarray) -> list[list[tuple[int, int]]]:
    """Split an 8-connected skeleton into branches between end points and junctions; (y, x) lists."""
    ys, xs = np.nonzero(skel)
    pix = set(zip(ys.tolist(), xs.tolist(), strict=True))
    if not pix:
        return []

    def nbrs(p):
        # A diagonal step counts only where no 4-neighbour bridges it: the staircase of a skeleton
        # is then a simple path, and only true junctions have three or more neighbours.
        y, x = p
        out = []
        for dy, dx in _NBR:
            q = (y + dy, x + dx)
            if q not in pix:
                continue
            if dy and dx and ((y + dy, x) in pix or (y, x + dx) in pix):
                continue
            out.append(q)
        return out

    deg = {p: len(nbrs(p)) for p in pix}
    nodes = {p for p, d in deg.items() if d != 2}
    visited_edges: set[frozenset] = set()
    paths = []
    for start in nodes:
        for q in nbrs(start):
            e = frozenset((start, q))
            if e in visited_edges:
                continue
            path = [start, q]
            visited_edges.add(e)
            prev, cur = start, q
            while cur not in nodes:
                nxt = [r for r in nbrs(cur) if r != prev and frozenset((cur, r)) not in visited_edges]
                if not nxt:
                    break
                # Prefer 4-neighbours so a diagonal shortcut does not skip a pixel of the branch.
                nxt.sort(key=lambda r: abs(r[0] - cur[0]) + abs(r[1] - cur[1]))
                r = nxt[0]
                visited_edges.add(frozenset((cur, r)))
                path.append(r)
                prev, cur = cur, r
            paths.append(path)
    # Closed loops without any node.
    on_path = {p for path in paths for p in path}
    rest = pix - on_path
    while rest:
        start = next(iter(rest))
        path = [start]
        prev, cur = None, start
        while True:
            nxt = [r for r in nbrs(cur) if r != prev and r in rest and r not in path]
            if not nxt:
                break
            prev, cur = cur, nxt[0]
            path.append(cur)
        rest -= set(path)
        paths.append(path)
    return paths


def trace_polylines(mask: np.ndarray, min_branch_px: float = 3.0, spur_px: float = 15.0) -> list[np.ndarray]:
    """Centre-line polylines of a crack mask.

    Parameters
    ----------
    mask : (H, W), non-zero = crack.
    min_branch_px : branches shorter than this (skeleton noise) are dropped unless they are all there is.
    spur_px : terminal branches (from a free end to a junction) shorter than this are dropped: the
        skeleton's spurs at the frayed edges of a thresholded crack (pits and aggregate beside it).
        On a simulated 1.07 m crack at 1.7 mm GSD, thirty such spurs of 2-34 px added 20 % to its
        length. A crack's own ends lose at most this much; 0 keeps every spur.

    Returns
    -------
    list of (K, 2) float arrays (x_px, y_px), simplified with Douglas-Peucker at 0.75 px (removes
    the staircase of the pixel grid so lengths are not inflated by up to 8 %).
    """
    from tunnelreport.defects.kernels import thin

    skel = thin(mask)
    paths = [p for p in _trace_skeleton(skel) if not (1 < len(p) < min_branch_px)]
    if spur_px > 0 and len(paths) > 1:
        ends: dict[tuple[int, int], int] = {}
        for path in paths:
            for q in (path[0], path[-1]):
                ends[q] = ends.get(q, 0) + 1

        def spur(path: list[tuple[int, int]]) -> bool:
            a, b = ends[path[0]], ends[path[-1]]
            return len(path) < spur_px and min(a, b) == 1 and max(a, b) >= 3 and path[0] != path[-1]

        kept = [p for p in paths if not spur(p)]
        paths = kept or paths
    out = []
    for path in paths:
        a = np.array([[x, y] for y, x in path], np.float32)
        if len(a) >= 2:
            a = cv2.approxPolyDP(a[:, None, :], 0.75, False)[:, 0, :]
        out.append(a.astype(float))
    return out


def _polyline_length(pl: np.ndarray) -> float:
    return float(np.hypot(*np.diff(pl, axis=0).T).sum()) if len(pl) > 1 else 0.0


def _gsd_at(gsd: float | np.ndarray, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    if np.ndim(gsd) == 0:
        return np.full(len(xs), float(gsd))
    g = np.asarray(gsd, float)
    return g[np.clip(ys, 0, g.shape[0] - 1), np.clip(xs, 0, g.shape[1] - 1)]


UNRESOLVED_PX = 2.5  # mean half-depth width under this: at or near the blur's floor (1.3-1.9 px, 0.35-1.2 px lines)
CRACK_CONTRAST = 0.88  # default share of the lining's brightness a crack's interior takes away
RESOLVED_PEAK = 0.55  # a centre-line less dark than this x the contrast does not fill its pixels
PHOTOMETRIC_REACH_PX = 6  # band around the centre-line whose darkness a photometric width integrates
WIDEST_QUANTILE = 90  # "max" width: this percentile of the widths along the centre-line


def _peak_ratio(result: CrackResult, sx: np.ndarray, sy: np.ndarray) -> float:
    """Median darkness of a crack's centre-line (best of each pixel's 3 x 3) / the lining's grey level."""
    h, w = result.darkness.shape
    ys = np.clip(sy[:, None] + np.array([-1, -1, -1, 0, 0, 0, 1, 1, 1]), 0, h - 1)
    xs = np.clip(sx[:, None] + np.array([-1, 0, 1, -1, 0, 1, -1, 0, 1]), 0, w - 1)
    peak = float(np.median(result.darkness[ys, xs].max(axis=1)))
    level = float(np.median(result.background[sy, sx]))
    return peak / level if level > 0 else 0.0


def _photometric_width_px(sx: np.ndarray, sy: np.ndarray, dark: np.ndarray, bg: np.ndarray, length_px: float,
                          contrast: float) -> float | None:
    """Mean width (px) of a crack from the darkness it adds: the integrated deficit of a band around its
    centre-line pixels (``sx``, ``sy``), less the surface's own darkness (the median of a ring outside the
    band), divided by length x contrast x the surface's grey level. None when the band has no surroundings
    to compare."""
    R = PHOTOMETRIC_REACH_PX
    h, w = dark.shape
    x0, y0 = max(0, int(sx.min()) - 3 * R), max(0, int(sy.min()) - 3 * R)
    x1, y1 = min(w, int(sx.max()) + 1 + 3 * R), min(h, int(sy.max()) + 1 + 3 * R)
    sk = np.zeros((y1 - y0, x1 - x0), np.uint8)
    sk[sy - y0, sx - x0] = 1
    band = cv2.dilate(sk, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * R + 1,) * 2)) > 0
    ring = cv2.dilate(sk, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (6 * R + 1,) * 2)) > 0
    ring &= ~(cv2.dilate(band.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7))) > 0)
    d, b = dark[y0:y1, x0:x1], bg[y0:y1, x0:x1]
    if ring.sum() < 20 or length_px <= 0:
        return None
    level = float(np.median(b[band]))
    if not level > 0:
        return None
    deficit = float((d[band] - np.median(d[ring])).sum())
    return max(deficit, 0.0) / (length_px * contrast * level)


def measure_cracks(result: CrackResult, gsd_mm_per_px: float | np.ndarray,
                   crack_contrast: float = CRACK_CONTRAST) -> list[Crack]:
    """Length and width of each connected crack in mm.

    Length: the centre-line (skeleton) polylines, each segment scaled by the GSD at its midpoint.
    Width: twice the Euclidean distance transform at the skeleton pixels, less 1 px (the distance to
    the nearest background pixel centre over-counts half a pixel on each side), scaled by the GSD at
    that pixel. The distance transform is taken of the half-depth mask (:func:`half_depth_mask`)
    when the result carries a darkness image, else of the mask itself; its maximum over a 5 x 5
    neighbourhood is used, so a skeleton pixel one off the true centre still sees the full width.
    The maximum width is the 90th percentile along the centre-line (a pit or a junction next to it
    sets the widest single pixel, not the crack).

    A crack narrower than the image resolves shows the blur's width at half depth, not its own
    (about 1.3-1.8 px here whether it is 0.35 or 1.2 px wide, more with motion blur), and its centre-line
    is not as dark as a crack's interior. When the mean half-depth width is under ``UNRESOLVED_PX`` or
    the centre-line's darkness is under ``RESOLVED_PEAK`` x ``crack_contrast`` of the lining's grey level
    (a 0.7 mm crack at 2 mm GSD in a flight image: 0.25, against 0.48), and the result carries its
    background, the widths are photometric instead (when that is the narrower reading): the
    darkness the crack adds per unit length, divided by ``crack_contrast`` (the share of the lining's
    brightness its interior takes away: 0.88 in the simulator; calibrate it for a real lining against
    a crack measured with a gauge) and the lining's grey level; ``width_resolved`` is then False.
    Both widths keep their ratio of maximum to mean.

    Parameters
    ----------
    result : from :func:`detect_cracks` (or any CrackResult with a mask).
    gsd_mm_per_px : scalar or (H, W) ground sampling distance in mm per pixel.
    crack_contrast : in (0, 1].

    Returns
    -------
    list of Crack, longest first.
    """
    from tunnelreport.defects.kernels import thin

    if not 0.0 < crack_contrast <= 1.0:
        raise ValueError(f"crack_contrast must be in (0, 1], got {crack_contrast!r}")
    mask = (np.asarray(result.mask) != 0).astype(np.uint8)
    if np.ndim(gsd_mm_per_px) != 0 and np.shape(gsd_mm_per_px) != mask.shape:
        raise ValueError(f"GSD map {np.shape(gsd_mm_per_px)} does not match mask {mask.shape}")
    if not mask.any():
        return []
    skel = thin(mask)
    wmask = mask if result.darkness is None else half_depth_mask(mask, result.darkness, skel).astype(np.uint8)
    dist = cv2.distanceTransform(wmask, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    dist = cv2.dilate(dist, np.ones((5, 5), np.uint8))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    polylines = result.polylines if result.polylines else trace_polylines(mask)
    by_comp: dict[int, list[np.ndarray]] = {}
    for pl in polylines:
        c = np.round(pl).astype(int)
        ids = lab[np.clip(c[:, 1], 0, mask.shape[0] - 1), np.clip(c[:, 0], 0, mask.shape[1] - 1)]
        ids = ids[ids > 0]
        if len(ids):
            by_comp.setdefault(int(np.bincount(ids).argmax()), []).append(pl)
    cracks = []
    for i in range(1, n):
        x, y, w, h = (int(v) for v in stats[i, :4])
        on_skel = (skel[y:y + h, x:x + w] > 0) & (lab[y:y + h, x:x + w] == i)
        sy, sx = np.nonzero(on_skel)
        if len(sx) == 0:
            sy, sx = np.nonzero(lab[y:y + h, x:x + w] == i)
        sx, sy = sx + x, sy + y
        wpx = np.maximum(2.0 * dist[sy, sx] - 1.0, 1.0)
        g = _gsd_at(gsd_mm_per_px, sx, sy)
        branches = by_comp.get(i, [])
        length_mm = 0.0
        length_px = 0.0
        for pl in branches:
            if len(pl) < 2:
                continue
            seg = np.hypot(*np.diff(pl, axis=0).T)
            mid = (pl[1:] + pl[:-1]) / 2
            length_mm += float((seg * _gsd_at(gsd_mm_per_px, np.round(mid[:, 0]).astype(int),
                                               np.round(mid[:, 1]).astype(int))).sum())
            length_px += float(seg.sum())
        longest = max(branches, key=_polyline_length) if branches else np.stack([sx, sy], 1).astype(float)[:1]
        resolved = True
        if result.darkness is not None and result.background is not None and (
                float(wpx.mean()) < UNRESOLVED_PX
                or _peak_ratio(result, sx, sy) < RESOLVED_PEAK * crack_contrast):
            wp = _photometric_width_px(sx, sy, result.darkness, result.background, max(length_px, float(len(sx))),
                                       crack_contrast)
            if wp is not None and wp < float(wpx.mean()):
                wpx = wpx * (wp / float(wpx.mean()))
                resolved = False
        wmm = wpx * g
        cracks.append(Crack(length_mm=length_mm, max_width_mm=float(np.percentile(wmm, WIDEST_QUANTILE)),
                            mean_width_mm=float(wmm.mean()), polyline_px=longest,
                            bbox=(x, y, x + w, y + h), branches_px=tuple(branches), length_px=length_px,
                            max_width_px=float(np.percentile(wpx, WIDEST_QUANTILE)), mean_width_px=float(wpx.mean()),
                            width_resolved=resolved))
    cracks.sort(key=lambda c: -c.length_mm)
    return cracks
