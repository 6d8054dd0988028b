"""The replay's coverage table (numba kernel) against its numpy reference, on random triggers (hypothesis)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tunnelreport.replay.coverage import VoxelCoverage, VoxelCoverageRef, pack, unpack

COLS = ("keys", "d", "cam", "stamp", "dir", "views", "img_d", "img_cam", "img_stamp")


def _triggers(seed: int, n_trig: int, n_rays: int, n_vox: int, n_cam: int):
    """Random triggers over a few voxels, with mm-grid distances (ties in distance and camera are common)."""
    rng = np.random.default_rng(seed)
    out = []
    slot: dict[tuple[int, int, int], int] = {}  # a voxel's flat index, as a map gives it: first seen, next free
    for t in range(n_trig):
        ijk = rng.integers(-3, 3, size=(n_rays, 3))  # few distinct voxels: many rays per voxel
        ijk[:, 0] = rng.integers(-(2 ** 20), 2 ** 20 - 1, n_rays) if n_vox == 0 else rng.integers(0, n_vox, n_rays)
        d = rng.integers(0, 4, n_rays) * 0.25 + 0.5
        d[rng.random(n_rays) < 0.3] = np.inf  # no hit
        cam = rng.integers(0, n_cam, n_rays)
        dirs = rng.normal(size=(n_rays, 3)) * rng.uniform(0.5, 3.0)
        img = rng.random(n_cam) < 0.5
        vox = np.array([slot.setdefault(tuple(x), 3 * len(slot) + 1) for x in ijk.tolist()], np.int64).reshape(-1)
        vox[~np.isfinite(d)] = -1  # as mapping.PosedMarks leaves a ray without a hit
        out.append((vox, ijk, d, cam, 1_000 + 7 * t, dirs, img))
    return out


def _columns(cov) -> dict[str, np.ndarray]:
    cov.flush()
    return {c: getattr(cov, c) for c in COLS}


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2 ** 31), n_trig=st.integers(1, 12), n_rays=st.integers(0, 60),
       n_vox=st.integers(0, 6), n_cam=st.integers(1, 5), cap=st.sampled_from([16, 64, 1 << 12]))
def test_kernel_table_matches_the_numpy_reference(seed, n_trig, n_rays, n_vox, n_cam, cap):
    kern, ref = VoxelCoverage(capacity=cap), VoxelCoverageRef()
    for trig in _triggers(seed, n_trig, n_rays, n_vox, n_cam):
        kern.add(*trig)
        ref.add(*trig)
        ref.flush()  # the kernel's rule for best-image ties across triggers (see VoxelCoverageRef)
    a, b = _columns(kern), _columns(ref)
    for c in COLS:
        assert a[c].dtype == b[c].dtype, c
        np.testing.assert_array_equal(a[c], b[c], err_msg=c)


def test_known_triggers_by_hand():
    cov = VoxelCoverage(capacity=16)  # grows: 3 triggers of 4 rays need more than 16 / 2 rows at times
    v = np.array([[1, 2, 3], [1, 2, 3], [-5, 0, 7], [0, 0, 0]])
    vox = np.array([40, 40, 7, 1000])
    cov.add(vox, v, np.array([2.0, 1.5, 3.0, np.inf]), np.array([1, 2, 0, 0]), 100, np.array(
        [[0, 2.0, 0], [0, 0, -3.0], [1, 0, 0], [1, 0, 0]]), np.array([False, False, True]))
    cov.add(vox, v, np.array([1.5, np.inf, 2.5, 1.0]), np.array([0, 0, 0, 0]), 200, np.array(
        [[3.0, 0, 0], [0, 1, 0], [0, 1, 0], [0, 0, 1]]), np.array([True, False, False]))
    cov.flush()
    ijk = unpack(cov.keys)
    np.testing.assert_array_equal(cov.keys, np.sort(pack(np.array([[1, 2, 3], [-5, 0, 7], [0, 0, 0]]))))
    row = {tuple(x): i for i, x in enumerate(ijk)}
    a, b, c = row[(1, 2, 3)], row[(-5, 0, 7)], row[(0, 0, 0)]
    # (1,2,3): 1.5 m by camera 2 at 100, tied at 200 by camera 0: the lower camera wins; two triggers = 2 views
    assert (cov.d[a], cov.cam[a], cov.stamp[a], cov.views[a]) == (1.5, 0, 200, 2)
    np.testing.assert_array_equal(cov.dir[a], [1.0, 0.0, 0.0])
    # its best image: camera 2's at 100 (an image then); camera 0's tie at 200 comes later
    assert (cov.img_d[a], cov.img_cam[a], cov.img_stamp[a]) == (1.5, 2, 100)
    # (-5,0,7): 3.0 then 2.5 m, camera 0; its image only at 200 (camera 0 logged nothing at 100)
    assert (cov.d[b], cov.stamp[b], cov.views[b], cov.img_d[b], cov.img_stamp[b]) == (2.5, 200, 2, 2.5, 200)
    # (0,0,0): no hit at 100, 1.0 m at 200
    assert (cov.d[c], cov.views[c], cov.img_cam[c]) == (1.0, 1, 0)
    np.testing.assert_array_equal(cov.dir[c], [0.0, 0.0, 1.0])


def test_a_hit_without_a_voxel_index_is_refused():
    cov = VoxelCoverage(capacity=16)
    with pytest.raises(ValueError, match="voxel index"):
        cov.add(np.array([-1]), np.array([[1, 2, 3]]), np.array([2.0]), np.array([0]), 100, np.array([[1.0, 0, 0]]),
                np.array([True]))


def test_pack_round_trips_the_index_range():
    ijk = np.array([[-(2 ** 20), 0, 2 ** 20 - 1], [5, -7, 9], [2 ** 20 - 1, -(2 ** 20), 0]])
    np.testing.assert_array_equal(unpack(pack(ijk)), ijk)


def test_ring_coordinate_matches_the_resampled_reference():
    """Exact projection on the profile's segments vs a k-d tree over the profile resampled every 5 mm (exact
    to 2.5 mm), on points around both presets' profiles, inside and outside, near vertices and the seam."""
    from tunnelreport.geometry.tunnel import Tunnel, load_tunnel_spec
    from tunnelreport.replay.engine import ring_coordinate, ring_coordinate_ref

    rng = np.random.default_rng(1)
    for name in ("rome-sim", "italy-real"):
        pr = Tunnel(load_tunnel_spec(name)).profile
        k = rng.integers(0, len(pr.yz), 3000)
        yz = pr.yz[k] + rng.normal(0, 0.3, (3000, 2))
        u, ur = ring_coordinate(pr, yz[:, 0], yz[:, 1]), ring_coordinate_ref(pr, yz[:, 0], yz[:, 1])
        du = np.abs(u - ur)
        du = np.minimum(du, pr.perimeter - du)  # across the seam at u = 0
        # equidistant points (medial axis) may go either way; everywhere else within the reference's step
        assert np.mean(du <= 0.0025 + 1e-9) > 0.995 and np.all((u >= 0) & (u < pr.perimeter))
        np.testing.assert_allclose(ring_coordinate(pr, pr.yz[:, 0], pr.yz[:, 1]), pr.u % pr.perimeter, atol=1e-9)
    assert np.isnan(ring_coordinate(pr, np.array([np.nan]), np.array([0.0]))).all()
