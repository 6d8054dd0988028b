"""Every numba kernel of tunnelreport.mapping against its plain-Python twin (mapping/reference.py).

Inputs are drawn by hypothesis (seeds for numpy generators, plus coordinates on voxel boundaries); the
comparison demands bit-for-bit equality of everything the map exposes.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numba import njit as njit_plain

from tunnelreport import mapping as M
from tunnelreport.errors import BadInput
from tunnelreport.mapping import kernels as K
from tunnelreport.mapping import reference as ref

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
VOXELS = st.sampled_from([0.2, 0.35])
# coordinates on voxel boundaries (and just off them) are where a DDA goes wrong
coord = st.one_of(st.floats(-3.0, 3.0, allow_nan=False), st.integers(-15, 15).map(lambda q: q * 0.2),
                  st.integers(-15, 15).map(lambda q: q * 0.2 + 1e-12))


def _points_cloud(rng: np.random.Generator, origin: np.ndarray, n: int, max_range: float) -> np.ndarray:
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = rng.uniform(0.05, max_range * 1.4, size=(n, 1))
    pts = origin + d * r
    # structured returns: a few repeated points, a small planar patch, non-finite rows
    pts[: n // 10] = pts[0]
    pts[n // 10: n // 5, 0] = origin[0] + 1.3
    if n > 20:
        pts[-3] = np.nan
        pts[-2, 1] = np.inf
    return pts


@SETTINGS
@given(o=st.tuples(coord, coord, coord), e=st.tuples(coord, coord, coord), vs=VOXELS)
def test_dda_matches_reference_and_is_6_connected(o, e, vs):
    o, e = np.array(o), np.array(e)
    inv = 1.0 / vs
    vox, tt = K.dda_voxels(o, e, vs, inv)
    rv, rt = ref.dda_voxels_ref(o, e, vs, inv)
    assert [tuple(v) for v in vox] == rv
    assert np.array_equal(tt, np.array(rt))
    assert tuple(vox[0]) == tuple(math.floor(c * inv) for c in o)
    assert tuple(vox[-1]) == tuple(math.floor(c * inv) for c in e)
    steps = np.abs(np.diff(vox, axis=0)).sum(axis=1)
    assert np.all(steps == 1)
    assert np.all(np.diff(tt) >= -1e-12)


def test_dda_unit_properties():
    """nvblox test_ray_caster: a ray from 0 to 5 visits 6 voxels on the axis; zero length visits 1."""
    vox, _ = K.dda_voxels(np.array([0.01, 0.01, 0.01]), np.array([5.01, 0.01, 0.01]), 1.0, 1.0)
    assert vox.shape == (6, 3) and np.all(vox[:, 1:] == 0) and list(vox[:, 0]) == [0, 1, 2, 3, 4, 5]
    vox, _ = K.dda_voxels(np.array([0.3, 0.3, 0.3]), np.array([0.3, 0.3, 0.3]), 0.2, 5.0)
    assert vox.shape == (1, 3)


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), vs=VOXELS, n=st.integers(1, 400))
def test_bundle_points_matches_reference(seed, vs, n):
    rng = np.random.default_rng(seed)
    o = rng.uniform(-2, 2, 3)
    pts = _points_cloud(rng, o, n, 3.0)
    for p in (pts, pts.astype(np.float32)):
        e, h, c = K.bundle_points(p, o, 3.0, 1.0 / vs)
        re_, rh, rc = ref.bundle_ref(p, o, 3.0, 1.0 / vs)
        assert np.array_equal(e, re_) and np.array_equal(h, rh) and np.array_equal(c, rc)


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), W=st.sampled_from([1, 2, 7, 8, 9, 16, 17, 40]), wide_runs=st.booleans())
def test_bundle_depth_matches_reference_of_backprojection(seed, W, wide_runs):
    """Rows of any width (the key-change scan reads eight flags at a time), with runs and invalid pixels."""
    rng = np.random.default_rng(seed)
    H = 12
    depth = rng.uniform(0.3, 5.0, (H, W)).astype(np.float32)
    if wide_runs:  # long runs of one depth: runs of one voxel over several flag words
        depth[:, : W // 2] = depth[:, :1]
    depth[rng.random((H, W)) < 0.2] = 0.0
    depth[0, 0] = np.nan
    if W > 5:
        depth[:, 5] = depth[:, 4]  # runs
    fx, fy, cx, cy = 12.0, 11.0, 7.3, 5.9
    ang = rng.uniform(-math.pi, math.pi)
    R = np.array([[math.cos(ang), 0, math.sin(ang)], [0, 1, 0], [-math.sin(ang), 0, math.cos(ang)]])
    t = rng.uniform(-1, 1, 3)
    e, h, c = K.bundle_depth(depth, 1.0, fx, fy, cx, cy, R, t, 4.0, 5.0)
    # back-project with the kernel's expression order
    pts = []
    for v in range(H):
        for u in range(W):
            zc = float(depth[v, u])
            if not zc > 0.0:
                continue
            xc = ((u - cx) / fx) * zc
            yc = ((v - cy) / fy) * zc
            pts.append([R[0, 0] * xc + R[0, 1] * yc + R[0, 2] * zc + t[0],
                        R[1, 0] * xc + R[1, 1] * yc + R[1, 2] * zc + t[1],
                        R[2, 0] * xc + R[2, 1] * yc + R[2, 2] * zc + t[2]])
    re_, rh, rc = ref.bundle_ref(np.array(pts), t, 4.0, 5.0)
    assert np.array_equal(e, re_) and np.array_equal(h, rh) and np.array_equal(c, rc)


def test_bundle_depth_of_an_empty_image():
    for shape in ((3, 0), (0, 5)):
        e, h, c = K.bundle_depth(np.zeros(shape, np.float32), 1.0, 10.0, 10.0, 0.0, 0.0, np.eye(3), np.zeros(3), 4.0,
                                 5.0)
        assert e.shape == (0, 3) and len(h) == len(c) == 0


def _same(a: tuple, b: tuple) -> bool:
    """Bundles (ends, ends_hit, ends_count) equal bit for bit."""
    return len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


def _adversarial_cloud(rng: np.random.Generator, origin: np.ndarray, vs: float, max_range: float) -> np.ndarray:
    """Points where a float32 key could go wrong: on voxel faces (and 1e-9 voxel off them), exactly at
    max_range (and 1 ulp either side), non-finite, beyond float32's range, repeated (runs)."""
    pts = _points_cloud(rng, origin, 400, max_range)
    pts[40:120] = np.round(pts[40:120] / vs) * vs + rng.choice([0.0, 1e-9 * vs, -1e-9 * vs], (80, 3))
    d = rng.normal(size=(30, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = max_range * np.array([1.0, 1.0 + 2.3e-16, 1.0 - 2.3e-16])[rng.integers(0, 3, 30)]
    pts[120:150] = origin + d * r[:, None]
    pts[150, 0] = 1e200
    pts[151, 2] = -np.inf
    pts[152] = origin + 1e-40
    pts[153:160] = pts[152]
    # beyond max_range on rays whose cut end point lies on a voxel face (x on the grid), in pairs cut 1e-9 m
    # either side of it (one run in float32, two voxels in float64)
    d = rng.normal(size=(20, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    q = origin + d * max_range
    q[:, 0] = np.round(q[:, 0] / vs) * vs
    rest = max_range ** 2 - (q[:, 0] - origin[0]) ** 2 - (q[:, 2] - origin[2]) ** 2
    q[:, 1] = origin[1] + np.sign(d[:, 1]) * np.sqrt(np.maximum(rest, 0.0))
    far = origin + (q - origin) * rng.uniform(1.05, 2.0, (20, 1))
    pts[160:200:2] = far - [1e-9, 0.0, 0.0]
    pts[161:200:2] = far + [1e-9, 0.0, 0.0]
    return pts


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), vs=st.sampled_from([0.05, 0.2, 0.35]), far=st.booleans(),
       grid=st.booleans(), f32=st.booleans())
def test_float32_first_pass_is_bit_identical(seed, vs, far, grid, f32):
    """bundle_points / bundle_points_tf / bundle_depth decide most keys in float32 (mapping/kernels.py,
    ``_REL_OFF``) and must return exactly what their float64 passes (the reference's arithmetic) return."""
    rng = np.random.default_rng(seed)
    o = rng.uniform(-3, 3, 3) * (2500.0 if far else 1.0)  # far: 5 km tunnel coordinates
    if grid:
        o = np.round(o / vs) * vs  # the sensor on a voxel corner
    pts = _adversarial_cloud(rng, o, vs, 4.0)
    with np.errstate(over="ignore"):  # 1e200 -> inf in float32
        cloud = pts.astype(np.float32) if f32 else pts
    got = K.bundle_points(cloud, o, 4.0, 1.0 / vs)
    assert _same(got, K._bundle_points64(cloud, o, 4.0, 1.0 / vs))
    if not f32:  # against the plain-Python reference too
        assert _same(got, ref.bundle_ref(cloud, o, 4.0, 1.0 / vs))
    ang = rng.uniform(-math.pi, math.pi)
    R = np.array([[math.cos(ang), -math.sin(ang), 0], [math.sin(ang), math.cos(ang), 0], [0, 0, 1.0]])
    sensor = cloud - (o.astype(cloud.dtype) if f32 else o)
    assert _same(K.bundle_points_tf(sensor, R, o, 4.0, 1.0 / vs), K._bundle_points_tf64(sensor, R, o, 4.0, 1.0 / vs))
    # a depth image: face-aligned depths, tiny / negative / non-finite ones, uint16 millimetres
    H, W = 16, 20
    depth = rng.uniform(0.05, 6.0, (H, W))
    depth[rng.random((H, W)) < 0.3] = np.round(depth[rng.random((H, W)) < 0.3].mean() / vs) * vs
    depth[0, :4] = [np.nan, np.inf, -1.0, 1e-320]
    depth[1, :2] = [1e-50, 4.0]
    depth[:, 7] = depth[:, 6]
    fx, fy, cx, cy = 14.0, 13.0, 9.5, 7.5
    for d, scale in ((depth.astype(np.float32) if f32 else depth, 1.0), (depth, 1e-29),
                     (np.clip(np.nan_to_num(depth * 1000), 0, 65535).astype(np.uint16), 1e-3)):
        assert _same(K.bundle_depth(d, scale, fx, fy, cx, cy, R, o, 4.0, 1.0 / vs),
                     K._bundle_depth64(d, scale, fx, fy, cx, cy, R, o, 4.0, 1.0 / vs))


def test_float32_first_pass_falls_back_when_offsets_do_not_fit():
    """A range over ~500 voxels does not fit the packed relative offsets: the float64 pass runs."""
    rng = np.random.default_rng(3)
    o = np.array([0.1, 0.2, 0.3])
    pts = o + rng.normal(size=(200, 3)) * 20.0
    a = K.bundle_points(pts, o, 60.0, 1.0 / 0.1)  # 600 voxels
    assert _same(a, ref.bundle_ref(pts, o, 60.0, 1.0 / 0.1)) and len(a[0]) > 100


def _build_pair(seed: int, vs: float, min_hits: int, frames: int, initial_blocks: int = 1):
    rng = np.random.default_rng(seed)
    # initial_blocks=1 forces many pool growths: every resume path of cast_rays runs
    vmap = M.VoxelMap(M.MapParams(voxel_size_m=vs, min_hits=min_hits, initial_blocks=initial_blocks))
    rmap = ref.ReferenceMap(voxel_size_m=vs, min_hits=min_hits)
    for _ in range(frames):
        o = rng.uniform(-1.5, 1.5, 3)
        pts = _points_cloud(rng, o, int(rng.integers(5, 250)), 3.0)
        M.integrate_cloud(vmap, pts, o, 3.0)
        rmap.integrate(pts, o, 3.0)
    return rng, vmap, rmap


def _assert_same(vmap: M.VoxelMap, rmap: ref.ReferenceMap) -> None:
    a, b = M.to_arrays(vmap), rmap.to_arrays()
    for k in b:
        assert np.array_equal(a[k], b[k]), k


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), vs=VOXELS, min_hits=st.sampled_from([1, 2]), frames=st.integers(1, 4))
def test_integration_and_classification_match_reference(seed, vs, min_hits, frames):
    _rng, vmap, rmap = _build_pair(seed, vs, min_hits, frames)
    _assert_same(vmap, rmap)
    # block bookkeeping agrees with the voxels
    n = vmap.n_blocks
    f = vmap.flags[: n * K.BLOCK_VOXELS].reshape(n, K.BLOCK_VOXELS)
    assert np.array_equal(vmap.blk[:n, 3], ((f & K.OCC) != 0).sum(axis=1))
    assert np.array_equal(vmap.blk[:n, 4], ((f & 3) != 0).sum(axis=1))
    assert np.array_equal(vmap.blk[:n, 7], ((f & K.FREE) != 0).sum(axis=1))


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), vs=VOXELS)
def test_integration_through_all_free_blocks_matches_reference(seed, vs):
    """Once blocks are all free, cast_rays crosses them at block resolution: rays through them, ending in them
    with a hit (a point in free space) or cut at max range inside them, along the axes and through block
    corners, change the same voxels as the reference walk."""
    rng = np.random.default_rng(seed)
    vmap = M.VoxelMap(M.MapParams(voxel_size_m=vs, min_hits=1, initial_blocks=4))
    rmap = ref.ReferenceMap(voxel_size_m=vs, min_hits=1)
    # a sphere of 18 voxels' radius seen densely (~6000 rays) from near its centre: the blocks inside are all free
    q = np.arange(6000) + 0.5
    z = 1.0 - 2.0 * q / q.size
    phi = q * math.pi * (3.0 - math.sqrt(5.0))
    sphere = np.column_stack([np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z]) * 18 * vs
    for o in rng.uniform(-0.5, 0.5, (2, 3)) * vs:
        pts = o + sphere
        M.integrate_cloud(vmap, pts, o, 30 * vs)
        rmap.integrate(pts, o, 30 * vs)
    n = vmap.n_blocks
    assert (vmap.blk[:n, 7] == K.BLOCK_VOXELS).sum() >= 1  # the case under test exists
    side = K.BLOCK_SIDE * vs
    corner = np.round(rng.uniform(-1.0, 1.0, 3)) * side  # a block corner near the centre
    for o in (rng.uniform(-3.0, 3.0, 3) * vs, corner):
        d = np.vstack([rng.normal(size=(50, 3)), [[1, 0, 0], [0, -1, 0], [0, 0, 1], [1, 1, 0], [1, 1, 1],
                                                   [-1, 2, 2]]])
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        r = np.concatenate([rng.uniform(2.0, 14.0, 30), rng.uniform(14.0, 25.0, len(d) - 30)]) * vs
        pts = o + d * r[:, None]  # ends in free space (hits there), at the sphere, and beyond max range
        for mr in (9 * vs, 30 * vs):
            M.integrate_cloud(vmap, pts, o, mr)
            rmap.integrate(pts, o, mr)
            _assert_same(vmap, rmap)
    n = vmap.n_blocks
    f = vmap.flags[: n * K.BLOCK_VOXELS].reshape(n, K.BLOCK_VOXELS)
    assert np.array_equal(vmap.blk[:n, 7], ((f & K.FREE) != 0).sum(axis=1))


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), vs=VOXELS, frames=st.integers(1, 3))
def test_states_and_raycast_match_reference(seed, vs, frames):
    rng, vmap, rmap = _build_pair(seed, vs, 1, frames)
    q = rng.uniform(-4, 4, (200, 3))
    exp = np.array([rmap.state(tuple(math.floor(c * (1.0 / vs)) for c in p)) for p in q])
    assert np.array_equal(M.states_at(vmap, q), exp)
    O = rng.uniform(-1.5, 1.5, (150, 3))
    D = rng.normal(size=(150, 3))
    D[:10, 1:] = 0.0  # axis-aligned rays
    D[10] = 0.0  # zero direction: no hit
    for origins in (O, O[:1]):
        res = M.raycast(vmap, origins, D, 4.0)
        for r in range(D.shape[0]):
            got = rmap.first_occupied(origins[r if len(origins) > 1 else 0], D[r], 4.0)
            if got is None:
                assert not res.hit[r]
            else:
                assert res.hit[r] and tuple(res.ijk[r]) == got[0] and res.distance_m[r] == got[1]



@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), vs=VOXELS)
def test_long_rays_through_a_sparse_map_match_reference(seed, vs):
    """Rays of 30 m through a map of a few scattered surface points: runs of skipped blocks (free-only and
    missing), rays along the axes and through block edges and corners (ties between the axes' events)."""
    rng = np.random.default_rng(seed)
    vmap = M.VoxelMap(M.MapParams(voxel_size_m=vs, min_hits=1))
    rmap = ref.ReferenceMap(voxel_size_m=vs, min_hits=1)
    for _ in range(2):
        o = rng.uniform(-2.0, 2.0, 3)
        d = rng.normal(size=(40, 3))
        pts = o + d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(6.0, 24.0, (40, 1))
        M.integrate_cloud(vmap, pts, o, 28.0)
        rmap.integrate(pts, o, 28.0)
    side = K.BLOCK_SIDE * vs
    corner = np.floor(rng.uniform(-3, 3, 3) / side) * side  # a block corner
    O = np.vstack([rng.uniform(-3, 3, (60, 3)), np.repeat(corner[None], 12, 0)])
    D = np.vstack([rng.normal(size=(60, 3)),
                   [[1, 1, 0], [1, 1, 1], [-1, -1, -1], [1, 0, 0], [0, -1, 0], [0, 0, 1], [1, -1, 1], [2, 1, 0],
                    [-1, 1, 1], [1, 2, 2], [0, 1, -1], [-3, -3, 1]]]).astype(np.float64)
    # the reference's own hits as targets too: rays aimed at occupied voxels far away
    occ = np.array([k for k, v in rmap.vox.items() if rmap.state(k) == 2], dtype=np.float64)
    if len(occ):
        tgt = (occ[rng.integers(0, len(occ), 30)] + 0.5) * vs
        O = np.vstack([O, np.zeros((30, 3))])
        D = np.vstack([D, tgt])
    res = M.raycast(vmap, O, D, 30.0)
    hits = 0
    for r in range(D.shape[0]):
        got = rmap.first_occupied(O[r], D[r], 30.0)
        if got is None:
            assert not res.hit[r], r
        else:
            hits += 1
            assert res.hit[r] and tuple(res.ijk[r]) == got[0] and res.distance_m[r] == got[1], r
    if len(occ):
        assert hits > 0
    # non-finite rays end (no hit), they do not hang the walk (an inf direction normalises to nan, whose voxel
    # index is -2^63: a walk of ~2^63 steps where the origin's block holds occupied voxels)
    bad_d = np.array([[np.inf, 0.0, 0.0], [np.nan, 1.0, 0.0], [1.0, -np.inf, 2.0], [1.0, 0.0, 0.0]])
    for o in [*occ[:3] * vs, np.zeros(3)]:
        bad = M.raycast(vmap, np.vstack([np.repeat(o[None], 3, 0), [np.nan, 0.0, 0.0]]), bad_d, 30.0)
        assert not bad.hit.any()
        assert M.mark_inspected(vmap, o, bad_d[:3], 30.0, 25.0, np.array([0]), count_only=True) == 0
    g = M.mark_inspected(vmap, O[:1], D[:72], 30.0, 25.0, np.array([0]), count_only=True)
    assert g == rmap.mark_inspected(O[0], D[:72], 30.0, 25.0, np.array([0]), count_only=True)


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), vs=VOXELS, d_sensed=st.sampled_from([1.5, 2.5, 3.5]),
       near=st.sampled_from([0.0, 0.3, 0.75]))
def test_mark_inspected_matches_reference(seed, vs, d_sensed, near):
    rng, vmap, rmap = _build_pair(seed, vs, 1, 3)
    for call in range(3):
        o = rng.uniform(-1.5, 1.5, 3)
        D = rng.normal(size=(120, 3))
        cam = rng.integers(0, 4, 120) if call % 2 else np.array([call])
        g1 = M.mark_inspected(vmap, o, D, 5.0, d_sensed, cam, count_only=True, near_m=near)
        assert g1 == rmap.mark_inspected(o, D, 5.0, d_sensed, cam, count_only=True, near_m=near)
        rc = M.raycast(vmap, o, D, 5.0)
        if call == 1:  # the shared walk returns raycast's hits, and the same gain and map update
            g2, hits = M.mark_inspected(vmap, o, D, 5.0, d_sensed, cam, hits=True, near_m=near)
            if near == 0.0:
                assert np.array_equal(hits.hit, rc.hit) and np.array_equal(hits.ijk[rc.hit], rc.ijk[rc.hit])
                assert np.array_equal(hits.distance_m, rc.distance_m)
            else:  # the same first hits where raycast's is beyond the near limit, none nearer
                far = rc.distance_m >= near
                assert np.array_equal(hits.ijk[far], rc.ijk[far]) and np.all(hits.distance_m >= near)
        else:
            g2 = M.mark_inspected(vmap, o, D, 5.0, d_sensed, cam, near_m=near)
        assert g2 == rmap.mark_inspected(o, D, 5.0, d_sensed, cam, near_m=near)
        assert g1 == g2  # count_only predicts the update
        _assert_same(vmap, rmap)
    assert not np.any(vmap.flags & K.SEEN)  # the per-call SEEN bits are all cleared


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), unknown=st.sampled_from(list(M.UnknownPolicy)),
       radius=st.sampled_from([0.0, 0.3, 1.0]))
def test_segments_free_matches_brute_force(seed, unknown, radius):
    rng, vmap, rmap = _build_pair(seed, 0.2, 1, 3)
    A = rng.uniform(-2, 2, (25, 3))
    B = A + rng.normal(size=(25, 3)) * rng.uniform(0, 2, (25, 1))
    B[0] = A[0]
    got = M.segments_free(vmap, A, B, radius, unknown)
    exp = [rmap.segment_free(A[s], B[s], radius, unknown.value) for s in range(25)]
    assert list(got) == exp


def test_hash_table_survives_growth_and_negative_coordinates():
    """Voxblox test_tsdf_map: index look-ups across block boundaries and negative coordinates."""
    vmap = M.VoxelMap(M.MapParams(initial_blocks=1))
    keys = {}
    rng = np.random.default_rng(5)
    for b in rng.integers(-300, 300, (3000, 3)):
        s = K.alloc_slot(vmap.hkeys, vmap.hvals, vmap.blk, vmap.dlist, vmap.meta, *map(int, b))
        if s == -2:
            vmap._grow()
            s = K.alloc_slot(vmap.hkeys, vmap.hvals, vmap.blk, vmap.dlist, vmap.meta, *map(int, b))
        keys.setdefault(tuple(b), s)
        assert keys[tuple(b)] == s
    for b, s in keys.items():
        assert K.get_slot(vmap.hkeys, vmap.hvals, *b) == s
    assert K.get_slot(vmap.hkeys, vmap.hvals, 999, 999, 999) == -1
    # voxel -1 is in block -1, voxel -8 too, voxel -9 in block -2
    assert ((-1) >> K.BLOCK_SHIFT, (-8) >> K.BLOCK_SHIFT, (-9) >> K.BLOCK_SHIFT) == (-1, -1, -2)


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), vs=VOXELS)
def test_lookup_and_gather_surface_match_reference(seed, vs):
    rng, vmap, rmap = _build_pair(seed, vs, 1, 3)
    a = rmap.to_arrays()
    ijk = np.concatenate([a["ijk"].astype(np.int64), rng.integers(-30, 30, (50, 3))])
    f = M.voxel_fields(vmap, ijk)
    for q, key in enumerate(map(tuple, ijk)):
        v = rmap.vox.get(key, ref.RefVoxel())
        assert f.state[q] == rmap.state(key) and f.hits[q] == v.hits
        assert f.weight[q] * 65536 == v.weight_q and f.surface_class[q] == rmap.surface_class(key)
    lo = rng.integers(-20, 0, 3)
    hi = lo + rng.integers(0, 30, 3)
    g_ijk, g_nrm, g_cls = K.gather_surface(vmap.hkeys, vmap.hvals, vmap.blk, vmap.flags, lo, hi)
    exp = sorted(k for k, v in rmap.vox.items() if v.occ and all(lo[c] <= k[c] <= hi[c] for c in range(3)))
    order = np.lexsort((g_ijk[:, 2], g_ijk[:, 1], g_ijk[:, 0]))
    assert [tuple(v) for v in g_ijk[order]] == exp
    for q, key in zip(order, exp, strict=True):
        assert tuple(g_nrm[q]) == rmap.normal(key)[:3] and g_cls[q] == rmap.surface_class(key)


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 300))
def test_bundle_points_tf_matches_reference(seed, n):
    rng = np.random.default_rng(seed)
    p_s = _points_cloud(rng, np.zeros(3), n, 3.0)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    t = rng.uniform(-2, 2, 3)
    e, h, c = K.bundle_points_tf(p_s, R, t, 3.0, 5.0)
    p_w = np.stack([R[a, 0] * p_s[:, 0] + R[a, 1] * p_s[:, 1] + R[a, 2] * p_s[:, 2] + t[a] for a in range(3)], -1)
    re_, rh, rc = ref.bundle_ref(p_w, t, 3.0, 5.0)
    assert np.array_equal(e, re_) and np.array_equal(h, rh) and np.array_equal(c, rc)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(-7.0, 7.0))
def test_yaw_and_pose_rays_match_references(seed, yaw):
    """yaw_rays against the reference; pose_rays against numpy, and on a level pose exactly yaw_rays."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    ob, db = rng.normal(0, 0.3, (50, 3)), rng.normal(0, 1, (50, 3))
    p = rng.normal(0, 20, 3)
    O, D = np.empty_like(ob), np.empty_like(db)
    K.yaw_rays(ob, db, p[0], p[1], p[2], yaw, O, D)
    Or, Dr = ref.yaw_rays(ob, db, p, yaw)
    assert np.allclose(O, Or, atol=1e-12) and np.allclose(D, Dr, atol=1e-12)
    R = Rotation.from_quat(rng.normal(size=4)).as_matrix()
    K.pose_rays(ob, db, R, p, O, D)
    assert np.allclose(O, ob @ R.T + p, rtol=0, atol=1e-12) and np.allclose(D, db @ R.T, rtol=0, atol=1e-12)
    c, s = math.cos(yaw), math.sin(yaw)  # a level pose: exactly the planner's yawed rays
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    K.pose_rays(ob, db, Rz, p, O, D)
    Oy, Dy = np.empty_like(ob), np.empty_like(db)
    K.yaw_rays(ob, db, p[0], p[1], p[2], yaw, Oy, Dy)
    assert np.array_equal(O, Oy) and np.array_equal(D, Dy)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 2**31 - 1))
def test_posed_marks_equal_world_rays_and_mark_inspected(seed):
    """PosedMarks (the replay's per-trigger marking: rays posed and walked in one kernel, buffers reused) gives
    mark_inspected(hits=True)'s gain, hits and map changes for the same rays, pose after pose."""
    from scipy.spatial.transform import Rotation

    rng, vmap, _ = _build_pair(seed, 0.2, 1, 3)
    twin = copy.deepcopy(vmap)
    ob = rng.normal(0, 0.2, (4, 3)).repeat(30, axis=0)  # four cameras' centres, 30 rays each
    db = rng.normal(0, 1, (120, 3))
    cam = np.repeat(np.arange(4), 30)
    marks = M.PosedMarks(ob, db, cam, 4.0, 1.5, near_m=0.3)
    for _ in range(4):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat(rng.normal(size=4)).as_matrix()
        T[:3, 3] = rng.uniform(-1.0, 1.0, 3)
        O, D = np.empty_like(ob), np.empty_like(db)
        K.pose_rays(ob, db, np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]), O, D)
        g, rc = M.mark_inspected(twin, O, D, 4.0, 1.5, cam, hits=True, near_m=0.3)
        assert marks(vmap, T) == g
        assert np.array_equal(marks.ijk, rc.ijk) and np.array_equal(marks.distance_m, rc.distance_m)
        assert np.array_equal(marks.origins, O) and np.array_equal(marks.dirs, D)
        assert np.isfinite(rc.distance_m).any()
    for f in ("min_mm", "cam", "nviews", "flags"):
        assert np.array_equal(getattr(vmap, f), getattr(twin, f)), f
    with pytest.raises(BadInput, match="finite"):
        marks(vmap, np.full((4, 4), np.nan))


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), d_sensed=st.sampled_from([1.5, 2.5]), near=st.sampled_from([0.2, 0.4, 0.6]))
def test_drift_aware_gain_matches_reference(seed, d_sensed, near):
    rng, vmap, rmap = _build_pair(seed, 0.2, 1, 3)
    n = M.near_steps(vmap, near)
    for _ in range(3):
        o = rng.uniform(-1.5, 1.5, 3)
        D = rng.normal(size=(120, 3))
        g = M.mark_inspected(vmap, o, D, 5.0, d_sensed, 0, count_only=True, sensed_near_m=near)
        assert g == rmap.mark_inspected(o, D, 5.0, d_sensed, 0, count_only=True, near_n=n)
        assert g <= M.mark_inspected(vmap, o, D, 5.0, d_sensed, 0, count_only=True)
        M.mark_inspected(vmap, o, D, 5.0, d_sensed, 0)  # sense: the next calls see sensed voxels
        rmap.mark_inspected(o, D, 5.0, d_sensed, 0)


def test_drift_aware_gain_on_a_wall_mapped_again_off_by_drift():
    """A wall at x = 2 m is sensed; the same wall is then mapped again 0.2 / 0.4 m nearer (odometry drifted by
    one or two voxels; occupied voxels stay occupied, so a copy beyond the first face stays hidden behind it)
    and 0.6 m nearer. Eq. 6 gives the copy full gain; the drift-aware gain with 0.4 m gives none to the
    copies within 0.4 m and full gain to the one beyond."""
    rng = np.random.default_rng(1)
    yz = rng.uniform(-1.5, 1.5, (6000, 2))
    g1 = np.linspace(-0.5, 0.5, 41)  # 5 cm apart on the wall: every voxel of the footprint is hit
    dirs = np.column_stack([np.ones(g1.size**2), np.repeat(g1, g1.size), np.tile(g1, g1.size)])
    inner = dirs[np.all(np.abs(dirs[:, 1:]) < 0.4, axis=1)]  # inside the first footprint, rim excluded
    for x_new, near, expect_zero in [(1.8, 0.4, True), (1.6, 0.4, True), (1.4, 0.4, False), (1.8, 0.0, False)]:
        vm = M.VoxelMap(M.MapParams(voxel_size_m=0.2, min_hits=1))
        M.integrate_cloud(vm, np.column_stack([np.full(len(yz), 2.0), yz]), np.zeros(3), 6.0)
        first = M.mark_inspected(vm, np.zeros(3), dirs, 4.0, 3.0, 0)
        assert first > 80  # the 2 x 2 m patch the rays cover: about 100 voxels
        M.integrate_cloud(vm, np.column_stack([np.full(len(yz), x_new), yz]), np.zeros(3), 6.0)
        g = M.mark_inspected(vm, np.zeros(3), inner, 4.0, 3.0, 0, count_only=True, sensed_near_m=near)
        plain = M.mark_inspected(vm, np.zeros(3), inner, 4.0, 3.0, 0, count_only=True)
        assert plain > 30  # Eq. 6: the copy is all new
        assert g == (0 if expect_zero else plain), (x_new, near)
    with pytest.raises(BadInput):
        M.near_steps(vm, -0.1)


def test_yawed_gain_equals_mark_inspected_count(seed=3):
    from tunnelreport.mapping.voxel_map import YawedGain

    rng = np.random.default_rng(seed)
    vm = M.VoxelMap(M.MapParams(voxel_size_m=0.2))
    # a wall at x = 2 m seen from the origin
    yz = rng.uniform(-2, 2, (4000, 2))
    M.integrate_cloud(vm, np.column_stack([np.full(4000, 2.0), yz]), np.zeros(3), 6.0)
    ob = np.zeros((300, 3))
    db = rng.normal(0, 1, (300, 3))
    db[:, 0] = np.abs(db[:, 0]) + 1.0
    cam = np.repeat(np.arange(3), 100)
    g = YawedGain(ob, db, cam, 2.7, 2.5)
    g_near = YawedGain(ob, db, cam, 2.7, 2.5, near_m=2.1)  # the wall is nearer than 2.1 m along some rays
    for yaw in (0.0, 0.3, -0.4, 3.0):
        c, s = math.cos(yaw), math.sin(yaw)
        R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        want = M.mark_inspected(vm, ob @ R.T, db @ R.T, 2.7, 2.5, cam, count_only=True)
        assert g(vm, np.zeros(3), yaw) == want
        want = M.mark_inspected(vm, ob @ R.T, db @ R.T, 2.7, 2.5, cam, count_only=True, near_m=2.1)
        assert g_near(vm, np.zeros(3), yaw) == want
    assert g(vm, np.zeros(3), 0.0) > 50  # the wall is there
    assert 0 < g_near(vm, np.zeros(3), 0.0) < g(vm, np.zeros(3), 0.0)


def _free_by_calls(vmap, a, b, robot, r, rc, mr, mm, ru, trust):
    """The planner's edge check spelled out as is_free_segment calls (what SegmentChecker fuses)."""
    if not M.is_free_segment(vmap, a, b, r, M.UnknownPolicy.FREE):
        return False
    start = a
    if robot is not None:
        d = b - a
        L = float(np.linalg.norm(d))
        if L > 1e-9:
            f = a - robot
            A, B, C = L * L, 2 * float(f @ d), float(f @ f) - rc**2
            disc = B * B - 4 * A * C
            if C <= 0 and disc >= 0:
                t_exit = (-B + math.sqrt(disc)) / (2 * A)
                if t_exit >= 1.0:
                    return True
                start = a + max(0.0, t_exit) * d
    if mr > 0 and mm > 0 and not M.is_free_segment(vmap, start, b, r, M.UnknownPolicy.FREE, margin_per_m=mr,
                                                    margin_max_m=mm):
        return False
    if ru >= 0.5 * math.sqrt(3.0) * vmap.voxel_size_m:
        return M.is_free_segment(vmap, start, b, ru, M.UnknownPolicy.OCCUPIED, trust)
    if not M.is_free_segment(vmap, start, b, 0.0, M.UnknownPolicy.CENTRELINE, trust):
        return False
    return ru <= 0 or M.is_free_segment(vmap, start, b, ru, M.UnknownPolicy.OCCUPIED, trust)


def _checker_cases(seed, radius, clearance, margins, trust, with_robot):
    """(SegmentChecker answer, is_free_segment sequence answer) for 30 random segments on a random map."""
    from tunnelreport.mapping.voxel_map import SegmentChecker

    rng = np.random.default_rng(seed)
    vmap = M.VoxelMap(M.MapParams(voxel_size_m=0.2, min_hits=1))
    for _ in range(4):  # frames from origins a few metres apart: blocks seen and hit at different odometers
        o = rng.uniform(-2.0, 2.0, 3)
        M.integrate_cloud(vmap, _points_cloud(rng, o, int(rng.integers(20, 250)), 3.0), o, 3.0)
    chk = SegmentChecker(radius, 1.0, *margins, clearance, trust)
    robot = rng.uniform(-1.5, 1.5, 3) if with_robot else None
    out = []
    for _ in range(30):
        a = robot + rng.normal(size=3) * 0.5 if with_robot and rng.random() < 0.5 else rng.uniform(-2, 2, 3)
        b = a + rng.normal(size=3) * rng.uniform(0, 2)
        out.append((chk(vmap, a, b, robot), _free_by_calls(vmap, a, b, robot, radius, 1.0, *margins, clearance,
                                                           trust)))
    return out


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), radius=st.sampled_from([0.0, 0.3, 1.0]),
       clearance=st.sampled_from([0.0, 0.1, 0.6]), margins=st.sampled_from([(0.0, 0.0), (0.05, 0.5)]),
       trust=st.sampled_from([math.inf, 2.0]), with_robot=st.booleans())
def test_segment_checker_matches_the_sequence_of_checks(seed, radius, clearance, margins, trust, with_robot):
    for got, exp in _checker_cases(seed, radius, clearance, margins, trust, with_robot):
        assert got == exp


def test_segment_checker_cases_are_mixed():
    """The equivalence above is not vacuous: the planner's settings give both free and blocked edges."""
    answers = [exp for s in range(4) for _, exp in _checker_cases(s, 1.0, 0.6, (0.01, 0.5), 2.0, True)]
    answers += [exp for s in range(4) for _, exp in _checker_cases(s, 0.3, 0.0, (0.0, 0.0), math.inf, False)]
    assert 0 < sum(answers) < len(answers)


def test_segment_checker_refuses_bad_parameters():
    from tunnelreport.errors import BadInput
    from tunnelreport.mapping.voxel_map import SegmentChecker

    for args in [(-1.0, 1.0), (1.0, math.nan), (1.0, 1.0, 0.0, 0.0, 0.0, 0.0)]:
        with pytest.raises(BadInput):
            SegmentChecker(*args)


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), radius=st.sampled_from([0.3, 1.0, 2.5]))
def test_nearest_occupied_matches_brute_force(seed, radius):
    rng, vmap, _ = _build_pair(seed, 0.2, 1, 3)
    a = M.to_arrays(vmap)
    occ = a["centre_m"][a["state"] == 2]
    for p in rng.uniform(-3.0, 3.0, (10, 3)):
        got = M.nearest_occupied(vmap, p, radius)
        d = np.linalg.norm(occ - p, axis=1) if len(occ) else np.zeros(0)
        if not np.any(d <= radius):
            assert got is None
        else:
            assert got is not None and got[0] == pytest.approx(d.min(), abs=1e-9)
            assert np.linalg.norm(got[1] - p) == pytest.approx(d.min(), abs=1e-9)


@SETTINGS
@given(st.one_of(st.floats(-K.VOXEL_LIMIT * 0.2 + 1.0, K.VOXEL_LIMIT * 0.2 - 1.0, allow_nan=False),
                 st.integers(-K.VOXEL_LIMIT + 1, K.VOXEL_LIMIT - 1).map(lambda q: q * 0.2)), VOXELS)
def test_vidx_lanes_is_vidx_within_the_map_extent(x, vs):
    """The vectorisable voxel index (floor through int32) equals the scalar one wherever a map reaches."""
    inv = 1.0 / vs
    for y in (x, math.nextafter(x, -math.inf), math.nextafter(x, math.inf)):
        assert _vidx_lanes(y, inv) == _vidx(y, inv) == math.floor(y * inv)


@njit_plain
def _vidx_lanes(x, inv):
    return K.vidx_lanes(x, inv)


@njit_plain
def _vidx(x, inv):
    return K.vidx(x, inv)


def test_numba_cache_is_keyed_by_every_jitted_source():
    """numba does not invalidate a cached kernel when a jitted function it calls from another file changes;
    the package keys its cache directory by all files with jitted code, so the list must be complete."""
    import re
    from pathlib import Path

    import tunnelreport

    root = Path(tunnelreport.__file__).parent
    jitted = {str(p.relative_to(root)) for p in root.rglob("*.py") if re.search(r"^\s*@(njit|jit)\b|from numba import",
                                                                            p.read_text(), re.M)}
    assert jitted <= set(tunnelreport._JIT_SOURCES), jitted - set(tunnelreport._JIT_SOURCES)
    d = tunnelreport._numba_cache_dir()
    assert Path(d).parent.name == "numba" and len(Path(d).name) == 16
