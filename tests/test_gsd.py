"""Equation 1, Table 1 and surface coverage against hand-computed answers."""

import math

import numpy as np
import pytest

from tunnelreport.geometry.se3 import rot_z
from tunnelreport.geometry.tunnel import ProfileSpec, Region, SegmentSpec, Tunnel, TunnelSpec
from tunnelreport.gsd.coverage import SurfaceCoverage, observe
from tunnelreport.gsd.equation import gsd_mm, gsd_oblique_mm, smallest_defect_mm
from tunnelreport.rig import load_rig

TABLE1 = {"front": (2.26, 4.5), "right": (0.86, 1.72), "thermal": (1.78, 3.58)}


def test_equation1_by_hand():
    # IDS: 7.2 mm sensor, 1600 px, f = 4 mm, at 2 m: 7.2 * 2000 / (1600 * 4) = 2.25 mm
    assert float(gsd_mm(2.0, 7.2, 1600, 4.0)) == pytest.approx(2.25)
    assert float(gsd_oblique_mm(2.0, math.radians(60), 7.2, 1600, 4.0)) == pytest.approx(4.5)
    assert float(smallest_defect_mm(2.25)) == pytest.approx(4.5)


@pytest.mark.parametrize("name", sorted(TABLE1))
def test_table1_reproduced(name):
    cam = load_rig().camera(name)
    g = float(gsd_mm(2.0, cam.sensor_width_mm, cam.width_px, cam.focal_length_mm))
    assert g == pytest.approx(TABLE1[name][0], abs=0.02)
    assert 2 * g == pytest.approx(TABLE1[name][1], abs=0.04)


def test_intrinsics_and_fov_from_table1():
    rig = load_rig()
    ids, basler, flir = rig.camera("front"), rig.camera("right"), rig.camera("thermal")
    assert ids.hfov_deg == pytest.approx(84.0, abs=0.1) and ids.vfov_deg == pytest.approx(68.0, abs=0.1)
    assert basler.hfov_deg == pytest.approx(83.0, abs=0.5) and basler.vfov_deg == pytest.approx(65.0, abs=0.6)
    assert flir.hfov_deg == pytest.approx(31.7, abs=0.1)
    K = ids.K(1.0)
    assert K[0, 0] == pytest.approx(4.0 * 1600 / 7.2)
    assert K[0, 2] == pytest.approx(799.5)
    Kh = ids.K(0.5)
    assert Kh[0, 0] == pytest.approx(K[0, 0] / 2) and Kh[0, 2] == pytest.approx(399.5)


def test_mounts_look_where_table1_says():
    rig = load_rig()
    z = {c.name: c.mount.T_base_from_optical()[:3, 2] for c in rig.cameras}
    assert z["front"][0] > 0.95 and z["front"][2] > 0.1  # forward, tilted up
    assert z["left"][1] > 0.95 and z["left"][2] > 0.1
    assert z["up"][2] > 0.99
    assert z["right"][1] < -0.99 and z["thermal"][1] < -0.99


def test_gsd_cli_json(tmp_path):
    import json
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "tunnelreport.cli", "gsd", "--json", "--distance", "2.52"],
                         capture_output=True, text=True, check=True).stdout
    rows = {r["name"]: r for r in json.loads(out)}
    assert rows["right"]["gsd_mm"] == pytest.approx(14.1 * 2520 / (4096 * 8), abs=1e-3)
    assert rows["right"]["smallest_defect_mm"] == pytest.approx(2 * rows["right"]["gsd_mm"], abs=1e-3)
    bad = subprocess.run([sys.executable, "-m", "tunnelreport.cli", "gsd", "--rig", "nope"], capture_output=True,
                         text=True)
    assert bad.returncode == 2 and "unknown rig preset 'nope'" in bad.stderr and "Traceback" not in bad.stderr


def test_coverage_of_a_wall_at_known_distance():
    """Basler facing the right wall from 2.0 m: best cells at 2.0 m with Equation 1's GSD."""
    t = Tunnel(TunnelSpec(name="t", centreline=(SegmentSpec("straight", 30.0),),
                          profile=ProfileSpec("horseshoe", 7.0, 9.0)))
    rig = load_rig()
    cam = rig.camera("right")
    cov = SurfaceCoverage.empty(t, (cam,), cell_m=0.2)
    T = np.eye(4)
    T[:3, :3] = rot_z(0.0)
    T[:3, 3] = [15.0, -3.5 + 2.0 + 0.25, 2.5]  # the Basler sits 0.25 m right of base_link
    observe(cov, t, (cam,), T[None], rays_x=64, rays_y=48)
    d = cov.min_dist_m
    assert d.min() == pytest.approx(2.0, abs=0.02)
    i = np.unravel_index(np.argmin(d), d.shape)
    assert cov.region[i[1]] == Region.WALL
    assert cov.gsd_mm[i] == pytest.approx(float(gsd_mm(2.0, 14.1, 4096, 8.0)), rel=0.01)
    # the footprint: 83 x 65 deg at 2 m covers about 2*2*tan(41.5) = 3.5 m along the tunnel
    seen_s = np.flatnonzero(np.isfinite(d).any(axis=1))
    extent = (seen_s.max() - seen_s.min() + 1) * 0.2
    assert extent == pytest.approx(2 * 2.0 * math.tan(math.radians(cam.hfov_deg / 2)), abs=0.5)
    # oblique GSD >= fronto-parallel GSD everywhere
    ok = np.isfinite(cov.gsd_mm)
    assert np.all(cov.gsd_oblique_mm[ok] >= cov.gsd_mm[ok] - 1e-9)
    assert cov.pct_within(2.5, "wall") > 0


def test_merge_kernel_matches_the_numpy_reference():
    """gsd/kernels.merge_hits (one pass) against merge_hits_ref (sort-based), batch after batch: hits on a
    coarse grid so that cells get many rays, tied distances, misses, rays beyond the range and off the grid;
    the same minima, cameras, captures, views and GSD, incidence to the last bits of a dot product."""
    from tunnelreport.gsd.kernels import merge_hits, merge_hits_ref

    t_ = Tunnel(TunnelSpec(name="t", centreline=(SegmentSpec("straight", 12.0),),
                           profile=ProfileSpec("horseshoe", 7.0, 9.0)))
    cams = (load_rig().camera("right"), load_rig().camera("front"))
    a, b = (SurfaceCoverage.empty(t_, cams, cell_m=1.0) for _ in range(2))
    last = np.empty(a.shape, np.int64)
    rng = np.random.default_rng(4)
    for batch in range(6):
        n = 5000
        cap = np.sort(rng.integers(0, 40, n)) + 40 * batch  # a capture's rays are contiguous
        t = rng.integers(1, 12, n) * 0.5  # ties
        t[rng.random(n) < 0.1] = np.inf  # misses
        s = rng.uniform(-1.0, 13.0, n)  # some off the grid
        s[rng.random(n) < 0.05] = np.nan
        u = rng.uniform(0.0, t_.profile.perimeter, n)
        nrm = rng.normal(size=(n, 3))
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        d = rng.normal(size=(n, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        ci = batch % 2
        merge_hits(a, t, s, u, nrm, d, cap, 5.0, 0.7, ci, last)
        merge_hits_ref(b, t, s, u, nrm, d, cap, 5.0, 0.7, ci)
    for f in ("min_dist_m", "best_camera", "best_capture", "n_views", "gsd_mm"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    for f in ("incidence_rad", "gsd_oblique_mm"):
        np.testing.assert_allclose(getattr(a, f), getattr(b, f), rtol=1e-12, atol=1e-12, err_msg=f)
    assert np.isfinite(a.min_dist_m).sum() > 50 and a.n_views.max() > 3
