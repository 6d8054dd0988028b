"""Developed-view mosaic: a known surface mark lands at its chainage and ring position (within 2 GSD)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_photogrammetry_reconstruct import FLIGHT, synthetic_log

from tunnelreport.photogrammetry.frames import FRAMES_FILE, FrameOptions, extract_frames
from tunnelreport.photogrammetry.mosaic import MosaicOptions, mosaic_from_reconstruction, pixel_to_surface, ring_normals


@pytest.fixture(scope="module")
def frames_dir(tmp_path_factory):
    log = synthetic_log(tmp_path_factory)
    d = tmp_path_factory.mktemp("mosaic_in")
    fs = extract_frames(log, d / "images", FrameOptions(min_spacing_m=0.0))
    fs.save(d / FRAMES_FILE)
    return d


@pytest.mark.parametrize("pose_source", ["ground_truth", "odometry"])
def test_mark_lands_at_its_chainage_and_ring_position(frames_dir, tmp_path, pose_source):
    import cv2

    mark = FLIGHT.marks[0]
    gsd_mm = 10.0
    opts = MosaicOptions(gsd_mm=gsd_mm, s_range_m=(mark.s_m - 1.0, mark.s_m + 1.0),
                         u_range_m=(mark.u_m - 1.0, mark.u_m + 1.0), tile_px=128)
    geo = mosaic_from_reconstruction(frames_dir, tmp_path, opts, pose_source=pose_source)
    assert geo["rows"] == geo["cols"] == 200
    assert json.loads((tmp_path / "georeference.json").read_text())["gsd_m"] == pytest.approx(0.01)
    img = np.zeros((geo["rows"], geo["cols"]), np.uint8)
    for name in geo["layers"]["visual"]["tiles"]:
        r, c = (int(x[1:]) for x in name.removesuffix(".png").split("_"))
        t = cv2.imread(str(tmp_path / "visual" / name), cv2.IMREAD_UNCHANGED)
        img[r * 128:r * 128 + t.shape[0], c * 128:c * 128 + t.shape[1]] = t
    seen = img > 0
    assert seen.mean() > 0.9
    dark = seen & (img < 40)  # the mark's albedo is 0.03 (about 15 grey levels), the texture's >= 0.0 .. 1
    ys, xs = np.nonzero(dark)
    # the largest dark blob is the mark
    n, lab, stats, cent = cv2.connectedComponentsWithStats(dark.astype(np.uint8))
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    s_found, u_found = pixel_to_surface(cent[k][0], cent[k][1], geo)
    err_mm = np.hypot(s_found - mark.s_m, u_found - mark.u_m) * 1000
    if pose_source == "ground_truth":
        assert err_mm <= 2 * gsd_mm
        area_expected = np.pi * (mark.radius_m * 1000 / gsd_mm) ** 2
        assert stats[k, cv2.CC_STAT_AREA] == pytest.approx(area_expected, rel=0.3)
    else:
        # drifting odometry (3 % scale, 0.5 deg/m yaw): the mark moves by the drift, a few centimetres
        assert err_mm <= 100
    assert len(xs) == len(ys)


def test_ring_normals_of_a_horseshoe():
    from tunnelreport.geometry.tunnel import Tunnel
    from tunnelreport.photogrammetry.synthetic import straight_tunnel_spec

    t = Tunnel(straight_tunnel_spec())
    p = t.profile
    n = ring_normals(t, np.array([1.0, p.u_crown, p.lining_length - 1.0]))
    np.testing.assert_allclose(np.abs(n), [[1, 0], [0, 1], [1, 0]], atol=1e-3)
