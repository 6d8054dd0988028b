"""Element measurement (gsd.measure): analytic walls at known distance, obliqueness, the mapped surface."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tunnelreport.errors import BadInput
from tunnelreport.gsd.equation import gsd_mm
from tunnelreport.gsd.measure import (
    MappedSurface,
    PinholeCamera,
    PlaneSurface,
    measure_element,
    parse_element,
    parse_image_ref,
    project_ends,
)
from tunnelreport.rig import load_rig


@pytest.fixture(scope="module")
def basler() -> PinholeCamera:
    """The Basler as a simulated log stores it: 0.25 scale, K scaled."""
    c = load_rig("paper").camera("right")
    w, h = c.scaled_size(0.25)
    return PinholeCamera(c.K(0.25), w, h, np.zeros(5), c.width_px)


def _pose(R: np.ndarray, o: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = o
    return T


def test_fronto_parallel_wall_known_distance(basler):
    """Camera looks along +z at a plane z = d: both methods give the true length, GSD is Equation 1."""
    d = 2.52
    T = _pose(np.eye(3), np.zeros(3))
    wall = PlaneSurface(np.array([0.0, 0.0, d]), np.array([0.0, 0.0, -1.0]))
    ends = np.array([[-0.6, 0.3, d], [0.9, 0.3, d]])  # 1.5 m, off-centre (perspective is exact on a plane)
    uv, ok, _ = project_ends(ends, basler, T)
    assert ok
    m = measure_element(uv, basler, T, wall, reference_m=1.5, camera_name="right", stamp_ns=7)
    assert m.d_sensed_m == pytest.approx(d, abs=1e-12)
    # Table 6: d = 2.52 m with the Basler gives 1.084 mm (Equation 1 at native resolution)
    assert m.gsd_mm == pytest.approx(float(gsd_mm(d, 14.1, 4096, 8.0)), rel=1e-3)
    assert m.gsd_mm == pytest.approx(1.084, abs=5e-4)
    assert m.gsd_image_mm == pytest.approx(4 * m.gsd_mm, rel=1e-12)
    assert m.length_gsd_m == pytest.approx(1.5, abs=1e-9)
    assert m.length_3d_m == pytest.approx(1.5, abs=1e-9)
    assert abs(m.error_gsd_pct) < 1e-6 and abs(m.error_3d_pct) < 1e-6
    assert m.incidence_axis_deg == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(m.ends_map, ends, atol=1e-9)
    row = m.to_dict()
    for k in ("camera", "stamp_ns", "d_sensed_m", "gsd_mm", "length_gsd_m", "length_3d_m", "reference_m",
              "error_gsd_pct", "error_3d_pct"):
        assert k in row
    assert row["camera"] == "right" and row["stamp_ns"] == 7


@pytest.mark.parametrize("theta_deg", [20.0, 40.0])
def test_oblique_wall_paper_method_errs_by_cos(basler, theta_deg):
    """A wall turned by theta about the vertical: Eq. 1 under-measures by ~cos(theta), 3D stays exact."""
    th = math.radians(theta_deg)
    d = 2.5
    n = np.array([math.sin(th), 0.0, -math.cos(th)])  # faces the camera
    along = np.array([math.cos(th), 0.0, math.sin(th)])  # in the wall, horizontal
    c = np.array([0.0, 0.0, d])
    wall = PlaneSurface(c, n)
    L = 0.2
    ends = np.array([c - L / 2 * along, c + L / 2 * along])
    T = _pose(np.eye(3), np.zeros(3))
    uv, ok, _ = project_ends(ends, basler, T)
    assert ok
    m = measure_element(uv, basler, T, wall, reference_m=L)
    assert m.incidence_axis_deg == pytest.approx(theta_deg, abs=1e-9)
    # analytic: L cos(th) d^2 / (d^2 - (L/2)^2 sin^2 th)
    expect = L * math.cos(th) * d**2 / (d**2 - (L / 2) ** 2 * math.sin(th) ** 2)
    assert m.length_gsd_m == pytest.approx(expect, rel=1e-9)
    assert L / m.length_gsd_m == pytest.approx(1 / math.cos(th), rel=5e-3)
    assert m.length_3d_m == pytest.approx(L, abs=1e-9)
    assert abs(m.error_3d_pct) < 1e-6
    assert m.error_gsd_pct == pytest.approx(100 * (math.cos(th) - 1), abs=0.5)


def test_camera_pose_rotated_and_translated(basler):
    """Same wall, seen by a camera at an arbitrary pose (the right camera of a drone flying along x)."""
    from tunnelreport.geometry.se3 import R_LINK_FROM_OPTICAL, rot_z

    R = rot_z(-math.pi / 2) @ R_LINK_FROM_OPTICAL  # looks towards -y
    o = np.array([10.0, -1.0, 2.2])
    wall = PlaneSurface(np.array([0.0, -3.5, 0.0]), np.array([0.0, 1.0, 0.0]))
    ends = np.array([[9.2, -3.5, 1.8], [10.7, -3.5, 1.8]])
    T = _pose(R, o)
    uv, ok, _ = project_ends(ends, basler, T)
    assert ok
    m = measure_element(uv, basler, T, wall, reference_m=1.5)
    assert m.d_sensed_m == pytest.approx(2.5, abs=1e-9)
    assert m.length_gsd_m == pytest.approx(1.5, abs=1e-9)
    assert m.length_3d_m == pytest.approx(1.5, abs=1e-9)


def test_distortion_round_trip():
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    cam = PinholeCamera(K, 640, 480, np.array([-0.2, 0.05, 0.001, -0.001, 0.0]))
    rng = np.random.default_rng(3)
    p = np.column_stack([rng.uniform(-0.5, 0.5, 50), rng.uniform(-0.4, 0.4, 50), rng.uniform(1, 4, 50)])
    uv, front = cam.project(p)
    assert front.all()
    r = cam.rays_optical(uv)
    np.testing.assert_allclose(r, p / np.linalg.norm(p, axis=1, keepdims=True), atol=1e-6)


def test_mapped_surface_sub_voxel():
    """A wall off the voxel grid (y = -3.47): the voxel cast alone is off by cm, the plane fit by < 3 mm."""
    from tunnelreport.mapping.voxel_map import MapParams, VoxelMap, integrate_cloud, raycast

    rng = np.random.default_rng(0)
    y_wall = -3.47
    origin = np.array([0.0, 0.0, 2.0])
    vmap = VoxelMap(MapParams(voxel_size_m=0.2))
    pts = np.column_stack([rng.uniform(-3, 3, 20000), np.full(20000, y_wall), rng.uniform(0.5, 3.5, 20000)])
    pts[:, 1] += rng.normal(0, 0.015, len(pts))  # structured-light noise at ~3.5 m (2e-3 z^2)
    integrate_cloud(vmap, pts, origin, 6.0)
    surf = MappedSurface(vmap, pts)
    dirs = np.array([[0.0, -1.0, 0.0], [0.3, -1.0, 0.1], [-0.4, -1.0, -0.2]])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    h = surf.cast(np.broadcast_to(origin, (3, 3)), dirs)
    true_t = (origin[1] - y_wall) / -dirs[:, 1]
    np.testing.assert_allclose(h.t, true_t, atol=3e-3)
    np.testing.assert_allclose(np.abs(h.normal[:, 1]), 1.0, atol=2e-3)
    coarse = raycast(vmap, origin, dirs, 20.0)
    assert np.max(np.abs(coarse.distance_m - true_t)) > 0.02  # what a plain voxel cast would give


def test_bad_input(basler):
    with pytest.raises(BadInput, match="two pixels"):
        parse_element("1,2 3")
    with pytest.raises(BadInput, match="two pixels"):
        parse_element("1,2 3,4 5,6")
    with pytest.raises(BadInput, match="two pixels"):
        parse_element("a,b c,d")
    np.testing.assert_array_equal(parse_element(" 1,2  3.5,4 "), [[1, 2], [3.5, 4]])
    assert parse_image_ref("right@123") == ("right", 123)
    assert parse_image_ref("right@31.2s") == ("right", 31.2)
    with pytest.raises(BadInput, match="CAMERA@STAMP"):
        parse_image_ref("right")
    with pytest.raises(BadInput, match="not a number"):
        parse_image_ref("right@abc")
    wall = PlaneSurface(np.array([0.0, 0.0, 2.0]), np.array([0.0, 0.0, -1.0]))
    with pytest.raises(BadInput, match="outside the 1024x750 image"):
        measure_element(np.array([[10.0, 10.0], [1024.0, 10.0]]), basler, np.eye(4), wall)
    away = PlaneSurface(np.array([0.0, 0.0, -2.0]), np.array([0.0, 0.0, 1.0]))
    with pytest.raises(BadInput, match="hits no surface"):
        measure_element(np.array([[10.0, 10.0], [100.0, 10.0]]), basler, np.eye(4), away)


def test_interp_poses_matches_grid_and_slerp():
    from tunnelreport.geometry.se3 import yaw_to_quat_xyzw
    from tunnelreport.gsd.flight import interp_poses

    t = np.array([0, 10, 20], np.int64)
    p = np.array([[0.0, 0, 0], [1, 0, 0], [2, 2, 0]])
    q = np.array([yaw_to_quat_xyzw(a) for a in (0.0, 0.2, 0.4)])
    P, Q, ok = interp_poses(np.array([10, 15, 25, -1]), t, p, q, max_gap_ns=100)
    assert ok.tolist() == [True, True, False, False]
    np.testing.assert_allclose(P[0], p[1])
    np.testing.assert_allclose(P[1], [1.5, 1.0, 0])
    np.testing.assert_allclose(Q[1], yaw_to_quat_xyzw(0.3), atol=1e-12)
