"""Crack detection and measurement on synthetic images with known cracks and joints."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tunnelreport.defects import cracks as C
from tunnelreport.defects.kernels import thin, thin_reference

SS = 8  # supersampling of the rendered test cracks


def _surface(rng: np.random.Generator, h: int = 240, w: int = 360) -> np.ndarray:
    return (128 + 6 * rng.standard_normal((h, w))).astype(np.float32)


def _render(img: np.ndarray, pts: np.ndarray, width_px: float, depth: float) -> np.ndarray:
    """Darken ``img`` along the polyline ``pts`` (x, y) with an anti-aliased band ``width_px`` wide."""
    h, w = img.shape
    lay = np.zeros((h * SS, w * SS), np.float32)
    cv2.polylines(lay, [np.round(pts * SS).astype(np.int32)], False, 1.0, int(width_px * SS), cv2.LINE_AA)
    cov = cv2.resize(lay, (w, h), interpolation=cv2.INTER_AREA)
    return np.clip(img - depth * cov, 0, 255)


def _wavy(h: int = 240, w: int = 360) -> tuple[np.ndarray, float]:
    t = np.linspace(0, 1, 600)
    pts = np.stack([40 + (w - 80) * t, h / 2 + 25 * np.sin(2 * np.pi * 1.5 * t) + 6 * np.sin(2 * np.pi * 7 * t)], 1)
    return pts, float(np.hypot(*np.diff(pts, axis=0).T).sum())


@pytest.mark.parametrize(("method", "width_px"), [("classical", 2.0), ("classical", 3.0), ("classical", 5.0),
                                                 ("learned", 3.0), ("learned", 5.0)])
def test_known_crack_length_and_width(method, width_px):
    if method == "learned" and not C.model_available():
        pytest.skip("no crack model file")
    rng = np.random.default_rng(7)
    pts, length = _wavy()
    img = _render(_surface(rng), pts, width_px, 70.0).astype(np.uint8)
    res = C.detect_cracks(img, method=method)
    assert res.method.value == method
    cracks = C.measure_cracks(res, 0.4)
    assert cracks, "the drawn crack was not found"
    c = cracks[0]
    assert c.length_px == pytest.approx(length, rel=0.05)
    assert c.length_mm == pytest.approx(0.4 * c.length_px)
    assert abs(c.mean_width_px - width_px) <= 1.0
    assert abs(c.max_width_px - width_px) <= 1.5
    assert c.mean_width_mm == pytest.approx(0.4 * c.mean_width_px)
    # The crack lies along the drawn curve: every polyline vertex within 3 px of it.
    d = np.min(np.hypot(*(c.polyline_px[:, None, :] - pts[None, :, :]).transpose(2, 0, 1)), axis=1)
    assert d.max() < 3.0


def test_per_pixel_gsd_scales_length():
    rng = np.random.default_rng(3)
    pts, _ = _wavy()
    img = _render(_surface(rng), pts, 3.0, 70.0).astype(np.uint8)
    res = C.detect_cracks(img, method="classical")
    gsd = np.full(img.shape, 0.5)
    gsd[:, 180:] = 1.0  # right half twice as coarse
    c_map = C.measure_cracks(res, gsd)[0]
    c_half = C.measure_cracks(res, 0.5)[0]
    assert c_half.length_mm < c_map.length_mm < 2 * c_half.length_mm
    # A uniform map equals the scalar.
    assert C.measure_cracks(res, np.full(img.shape, 0.5))[0].length_mm == pytest.approx(c_half.length_mm)


def test_straight_joint_rejected_crack_kept():
    rng = np.random.default_rng(11)
    h, w = 240, 360
    img = _surface(rng, h, w)
    joint = np.array([[0.0, 60.0], [w - 1.0, 64.0]])  # a formwork joint across the image
    img = _render(img, joint, 3.0, 60.0)
    pts, length = _wavy(h, w)
    pts = pts + [0.0, 40.0]
    img = _render(img, pts, 3.0, 60.0).astype(np.uint8)
    res = C.detect_cracks(img, method="classical")
    ys, xs = np.nonzero(res.mask)
    near_joint = np.abs(ys - (60 + 4 * xs / (w - 1))) <= 4
    assert near_joint.sum() < 0.02 * w, "the straight joint was not rejected"
    cracks = C.measure_cracks(res, 1.0)
    assert cracks and cracks[0].length_px == pytest.approx(length, rel=0.1)


def test_empty_image_has_no_cracks():
    img = np.full((64, 96), 120, np.uint8)
    res = C.detect_cracks(img, method="classical")
    assert res.mask.shape == (64, 96) and res.mask.dtype == np.uint8 and not res.mask.any()
    assert res.polylines == [] and C.measure_cracks(res, 1.0) == []


def test_colour_and_gray_agree():
    rng = np.random.default_rng(5)
    pts, _ = _wavy()
    g = _render(_surface(rng), pts, 3.0, 60.0).astype(np.uint8)
    a = C.detect_cracks(g, method="classical").mask
    b = C.detect_cracks(cv2.cvtColor(g, cv2.COLOR_GRAY2BGR), method="classical").mask
    assert (a == b).all()


def test_trace_polylines_straight_length():
    m = np.zeros((50, 200), np.uint8)
    cv2.line(m, (10, 20), (180, 32), 1, 1)
    pls = C.trace_polylines(m)
    assert len(pls) == 1
    assert C._polyline_length(pls[0]) == pytest.approx(np.hypot(170, 12), rel=0.02)


def test_auto_follows_model_metadata():
    expected = C.Method(C._model_meta(str(C.MODEL_META_PATH)).get("auto_prefers", "learned")) \
        if C.model_available() else C.Method.CLASSICAL
    assert C.detect_cracks(np.full((32, 32), 100, np.uint8)).method is expected


def test_bad_method_raises():
    with pytest.raises(ValueError):
        C.detect_cracks(np.zeros((8, 8), np.uint8), method="nope")


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(8, 40), st.integers(8, 40), st.floats(0.2, 0.7))
def test_thin_kernel_matches_reference(seed, h, w, fill):
    rng = np.random.default_rng(seed)
    m = (rng.random((h, w)) < fill).astype(np.uint8)
    m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    assert (thin(m) == thin_reference(m)).all()


def test_joint_stubs_and_strips_rejected_crack_across_joint_kept():
    """Wide joints meeting in a T: the stub past the junction (shorter than a joint run) and the
    joint's own edges are not cracks; a crack crossing the vertical joint still is one."""
    rng = np.random.default_rng(11)
    h, w = 360, 480
    img = _surface(rng, h, w)
    img = _render(img, np.array([[0.0, 125.0], [w - 1.0, 128.0]]), 5.0, 60.0)
    img = _render(img, np.array([[240.0, 0.0], [242.0, h - 1.0]]), 5.0, 60.0)
    t = np.linspace(0, 1, 600)
    crack = np.stack([60 + 360 * t, 260 + 25 * np.sin(2 * np.pi * 1.5 * t) + 6 * np.sin(2 * np.pi * 7 * t)], 1)
    img = _render(img, crack, 3.0, 60.0).astype(np.uint8)
    true_len = float(np.hypot(*np.diff(crack, axis=0).T).sum())
    for method in ("classical", "learned"):
        if method == "learned" and not C.model_available():
            continue
        res = C.detect_cracks(img, method=method)
        ys, xs = np.nonzero(res.mask)
        on_joint = (np.abs(ys - (125 + 3 * xs / (w - 1))) <= 8) | ((np.abs(xs - (240 + 2 * ys / (h - 1))) <= 8)
                                                                  & (ys < 200))
        assert on_joint.sum() == 0, f"{method}: joint pieces left as cracks"
        # the crack, cut in two by the joint's band (the classical chain also marks two noise blobs
        # in the top rows of this surface, away from both)
        found = sum(c.length_px for c in C.measure_cracks(res, 1.0) if c.bbox[1] > 200)
        assert found == pytest.approx(true_len, rel=0.1), method


def test_support_filter_drops_components_with_sparse_strong_evidence():
    mask = np.zeros((60, 200), bool)
    mask[10, 20:180] = True  # a crack: strong evidence along its whole centre-line
    mask[40, 20:180] = True  # a chain of pits: strong at 5 % of its centre-line
    ev = np.zeros(mask.shape, np.float32)
    ev[10, 20:180] = 0.8
    ev[40, 20:180] = 0.15
    ev[40, 20:180:20] = 0.9  # 8 of 160 pixels
    keep = C.support_filter(mask, ev, 0.3, C.ShapeParams(centre_support=0.15))
    assert keep[10, 20:180].all() and not keep[40].any()
    assert (C.support_filter(mask, ev, 0.3, C.ShapeParams(centre_support=0.0)) == mask).all()
    assert (C.support_filter(mask, ev, 0.3, C.ShapeParams(centre_support=0.04)) == mask).all()


def test_subpixel_crack_width_is_photometric():
    """A 0.5 px wide crack shows the blur's width at half depth (~1.5 px); its width comes from the darkness
    it adds instead, given the contrast it was drawn with, and is flagged unresolved. A 4 px crack is
    measured at half depth, whatever the contrast parameter says."""
    rng = np.random.default_rng(7)
    pts, _ = _wavy()
    base = _surface(rng)
    img = cv2.GaussianBlur(_render(base.copy(), pts, 0.5, 0.8 * 128), (0, 0), 0.8).astype(np.uint8)
    res = C.detect_cracks(img, method="classical")
    cracks = C.measure_cracks(res, 0.2, crack_contrast=0.8)
    assert cracks and not cracks[0].width_resolved
    assert cracks[0].mean_width_px == pytest.approx(0.5, abs=0.2)
    assert cracks[0].mean_width_mm == pytest.approx(0.2 * cracks[0].mean_width_px)
    # the same image under a lighter-crack assumption gives a proportionally wider crack
    wider = C.measure_cracks(res, 0.2, crack_contrast=0.4)[0]
    assert wider.mean_width_px == pytest.approx(2 * cracks[0].mean_width_px, rel=0.05)
    img = _render(base.copy(), pts, 4.0, 70.0).astype(np.uint8)
    res = C.detect_cracks(img, method="classical")
    wide = C.measure_cracks(res, 0.2, crack_contrast=0.3)[0]
    assert wide.width_resolved and abs(wide.mean_width_px - 4.0) <= 1.0
    with pytest.raises(ValueError):
        C.measure_cracks(res, 0.2, crack_contrast=0.0)


def test_detect_defaults_share_the_crack_contrast():
    import inspect

    from tunnelreport.commands.detect import detect
    from tunnelreport.commands.report import report
    from tunnelreport.defects.pipeline import DetectOptions

    assert DetectOptions().crack_contrast == C.CRACK_CONTRAST
    for cmd in (detect, report):
        params = inspect.signature(cmd).parameters
        assert params["crack_contrast"].default == C.CRACK_CONTRAST
        assert params["max_crack_gsd"].default == DetectOptions().max_crack_gsd_mm
