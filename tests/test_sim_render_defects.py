"""Ground-truth defects (placement, JSON round trip) and the texture's features for SIFT."""

import json

import cv2
import numpy as np
import pytest

from tunnelreport.errors import BadInput
from tunnelreport.geometry.tunnel import ProfileSpec, SegmentSpec, Tunnel, TunnelSpec
from tunnelreport.rig import load_rig
from tunnelreport.sim.defects import DefectSet, place_defects
from tunnelreport.sim.render import render_image


@pytest.fixture(scope="module")
def tunnel():
    return Tunnel.from_preset("italy-real")


def test_placement_is_deterministic_and_in_range(tunnel):
    a = place_defects(tunnel, seed=4, cracks_per_100m2=3.0, inlets_per_100m=10.0)
    b = place_defects(tunnel, seed=4, cracks_per_100m2=3.0, inlets_per_100m=10.0)
    assert a.to_json(tunnel) == b.to_json(tunnel)
    assert a.to_json() != place_defects(tunnel, seed=5, cracks_per_100m2=3.0, inlets_per_100m=10.0).to_json()
    assert json.loads(a.to_json())["cracks"][0]["points_map"] is not None  # placed sets remember their tunnel
    assert len(a.cracks) > 10 and len(a.inlets) > 2
    for c in a.cracks:
        assert 0.09 <= c.length_m <= 3.2  # the walk is clipped at the lining edges, so a bit shorter is possible
        assert 0.1 - 1e-9 <= c.width_mm.min() and c.width_mm.max() <= 5.0 + 1e-9
        # tortuous: longer than the chord, but a crack, not a scribble
        chord = np.linalg.norm(c.polyline_su[-1] - c.polyline_su[0])
        assert chord < c.length_m and chord > 0.3 * c.length_m
    for w in a.inlets:
        assert -3.0 <= w.thermal_offset_k <= -0.5
        assert w.patch_area_m2 > 0
    names = {r.name: r.length_m for r in a.references}
    assert names == {"1": pytest.approx(1.5), "2": pytest.approx(0.8)}


def test_json_round_trip_with_map_points(tunnel):
    ds = place_defects(tunnel, seed=9, cracks_per_100m2=2.0, inlets_per_100m=8.0)
    text = ds.to_json(tunnel)
    doc = json.loads(text)
    back = DefectSet.from_json(text)
    assert back.to_json(tunnel) == text
    c0 = doc["cracks"][0]
    assert c0["length_mm"] == pytest.approx(ds.cracks[0].length_m * 1000, abs=0.01)
    # the 3D points lie on the lining: their (s, y, z) match the surface point of (s, u)
    p = np.array(c0["points_map"])
    assert np.allclose(p, tunnel.surface_point(*np.array(c0["polyline_su"]).T), atol=1e-5)
    r = doc["references"][0]
    assert np.linalg.norm(np.subtract(*r["points_map"])) == pytest.approx(1.5, abs=1e-4)  # vertical wall
    assert all(-3.0 <= w["thermal_offset_k"] <= -0.5 for w in doc["water_inlets"])
    with pytest.raises(BadInput):
        DefectSet.from_json('{"format": "tunnelreport.ground_truth_defects/1"}')
    with pytest.raises(BadInput):
        DefectSet.from_json('{"format": "other"}')


def test_bad_densities_are_bad_input(tunnel):
    with pytest.raises(BadInput):
        place_defects(tunnel, cracks_per_100m2=-1)


def _wall_view(s_cam, d=0.65):
    T = np.eye(4)
    T[:3, 0] = (-1.0, 0.0, 0.0)
    T[:3, 1] = (0.0, 0.0, -1.0)
    T[:3, 2] = (0.0, -1.0, 0.0)
    T[:3, 3] = (s_cam, -3.5 + d, 2.5)
    return T


def test_texture_has_sift_features_and_overlapping_views_match():
    tunnel = Tunnel(TunnelSpec(name="wall", centreline=(SegmentSpec("straight", 30.0),),
                               profile=ProfileSpec("horseshoe", 7.0, 9.0), seed=3))
    cam = load_rig().camera("front")  # IDS at scale 0.5, 0.65 m: GSD 1.46 mm (the paper's 1-2 mm)
    a = render_image(tunnel, None, cam, _wall_view(10.0), 0.5, rng=np.random.default_rng(1))
    b = render_image(tunnel, None, cam, _wall_view(10.25), 0.5, rng=np.random.default_rng(2))  # 171 px shift
    assert a.shape == (600, 800)
    sift = cv2.SIFT_create()
    ka, da = sift.detectAndCompute(a, None)
    kb, db = sift.detectAndCompute(b, None)
    assert len(ka) > 200 and len(kb) > 200
    matches = cv2.BFMatcher().knnMatch(da, db, k=2)
    good = [m for m, n in matches if m.distance < 0.75 * n.distance]
    assert len(good) > 50
    # and the good matches agree with the known shift (0.25 m / GSD; a fixed wall point moves to +x)
    dx = np.array([kb[m.trainIdx].pt[0] - ka[m.queryIdx].pt[0] for m in good])
    shift = 0.25 / (0.65 / cam.K(0.5)[0, 0])
    assert np.mean(np.abs(dx - shift) < 1.0) > 0.8
