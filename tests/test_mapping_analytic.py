"""The voxel map against analytic geometry: planes, a cylinder, a box tunnel, known gains and collisions."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from tunnelreport import mapping as M
from tunnelreport.errors import BadInput
from tunnelreport.mapping import kernels as K

VS = 0.2
HALF_DIAG_YZ = VS * math.sqrt(2) / 2


def wall_cloud(x: float = 5.03, half: float = 3.0, step: float = 0.05) -> np.ndarray:
    """Points on the plane x = const, |y|, |z| <= half."""
    g = np.arange(-half, half + 1e-9, step)
    y, z = np.meshgrid(g, g)
    return np.column_stack([np.full(y.size, x), y.ravel(), z.ravel()])


def cylinder_cloud(origin: np.ndarray, radius: float, n: int, rng: np.random.Generator, max_range: float):
    """Returns of rays from ``origin`` (inside) on the cylinder y^2 + z^2 = radius^2 (axis x)."""
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    a = d[:, 1] ** 2 + d[:, 2] ** 2
    b = 2 * (origin[1] * d[:, 1] + origin[2] * d[:, 2])
    c = origin[1] ** 2 + origin[2] ** 2 - radius**2
    s = (-b + np.sqrt(b * b - 4 * a * c)) / (2 * a)
    pts = origin + d * s[:, None]
    return pts[s <= max_range]


PLANE_ORIGINS = [np.array([0.0, 0.0, 0.0]), np.array([0.3, 1.1, 0.5]), np.array([1.0, -1.3, -0.4])]


def plane_map(order=(0, 1, 2), **kw) -> M.VoxelMap:
    vmap = M.VoxelMap(M.MapParams(**kw))
    pts = wall_cloud()
    for q in order:
        M.integrate_cloud(vmap, pts, PLANE_ORIGINS[q], 8.0)
    return vmap


def test_plane_occupied_near_surface_and_no_free_behind():
    a = M.to_arrays(plane_map())
    occ = a["centre_m"][a["state"] == M.VoxelState.OCCUPIED]
    free = a["centre_m"][a["state"] == M.VoxelState.FREE]
    assert len(occ) > 500
    assert np.all(np.abs(occ[:, 0] - 5.03) <= VS)  # within one voxel of the surface
    assert free[:, 0].max() < 5.03  # no free voxel behind the wall
    assert np.all(a["hits"][a["state"] == 2] >= 1)


def test_same_map_whatever_the_frame_order():
    ref = plane_map((0, 1, 2))
    for order in [(2, 1, 0), (1, 0, 2), (2, 0, 1)]:
        assert M.maps_equal(ref, plane_map(order))
    # growth/resume path (pool of one block) gives the same map as a roomy pool
    assert M.maps_equal(ref, plane_map((0, 1, 2), initial_blocks=1))
    # the state is idempotent (hits and weights accumulate, the state does not)
    twice = plane_map((0, 1, 2, 0, 1, 2))
    assert np.array_equal(M.to_arrays(twice)["state"], M.to_arrays(ref)["state"])
    assert not M.maps_equal(ref, twice)


def test_cylinder_from_inside():
    """OctoMap test_raycasting / note section 2: occupied within half a voxel diagonal of the surface,
    no free voxel entirely outside, rays from inside hit at the radius."""
    rng = np.random.default_rng(11)
    R = 3.0
    frames = [(np.array([x, y, z]), None) for x, y, z in [(0, 0, 0), (1.5, 0.8, -0.5), (3, -1, 1), (4.5, 0, 0.7)]]
    frames = [(o, cylinder_cloud(o, R, 20000, rng, 6.0)) for o, _ in frames]
    vmap = M.VoxelMap()
    for o, p in frames:
        M.integrate_cloud(vmap, p, o, 6.0)
    a = M.to_arrays(vmap)
    r = np.hypot(a["centre_m"][:, 1], a["centre_m"][:, 2])
    occ = a["state"] == 2
    assert occ.sum() > 1000
    assert np.all(np.abs(r[occ] - R) <= HALF_DIAG_YZ + 1e-9)
    assert np.all(r[a["state"] == 1] - HALF_DIAG_YZ < R)
    # reverse order: same map
    vmap2 = M.VoxelMap()
    for o, p in frames[::-1]:
        M.integrate_cloud(vmap2, p, o, 6.0)
    assert M.maps_equal(vmap, vmap2)
    # rays cast from the axis hit the wall at the radius (within a voxel diagonal)
    d = rng.normal(size=(500, 3))
    d[:, 0] *= 0.2  # mostly across the tunnel, where it is mapped
    res = M.raycast(vmap, np.array([2.0, 0.0, 0.0]), d, 6.0)
    assert res.hit.mean() > 0.95
    rr = res.distance_m[res.hit] * np.hypot(d[res.hit, 1], d[res.hit, 2]) / np.linalg.norm(d[res.hit], axis=1)
    assert np.all(np.abs(rr - R) < VS * math.sqrt(3))


def test_points_beyond_max_range_only_free():
    vmap = M.VoxelMap()
    st = M.integrate_cloud(vmap, wall_cloud(x=5.03, half=0.5), np.zeros(3), 3.0)
    a = M.to_arrays(vmap)
    assert st.n_new_occupied == 0 and (a["state"] == 2).sum() == 0
    # free up to max range only
    assert a["centre_m"][a["state"] == 1][:, 0].max() <= 3.0 + VS
    assert np.linalg.norm(a["centre_m"][a["state"] == 1], axis=1).max() <= 3.0 + VS * math.sqrt(3)


def pinhole_dirs(hfov_deg: float, vfov_deg: float, nu: int, nv: int) -> np.ndarray:
    """Rays (x forward) at the pixel centres of an nu x nv pinhole image."""
    u = ((np.arange(nu) + 0.5) / nu * 2 - 1) * math.tan(math.radians(hfov_deg) / 2)
    v = ((np.arange(nv) + 0.5) / nv * 2 - 1) * math.tan(math.radians(vfov_deg) / 2)
    uu, vv = np.meshgrid(u, v)
    return np.column_stack([np.ones(uu.size), uu.ravel(), vv.ravel()])


def test_gain_on_a_known_wall():
    """Wall at D = 2.03 m: the gain is the number of wall voxels whose ray entry is within d_sensed."""
    vmap = M.VoxelMap()
    M.integrate_cloud(vmap, wall_cloud(x=2.03, half=2.5, step=0.04), np.zeros(3), 8.0)
    d = pinhole_dirs(60, 45, 24, 18)
    x_face = math.floor(2.03 / VS) * VS  # the ray enters the wall voxel through its x = 2.0 face
    p = d * (x_face / d[:, :1])
    dist = np.linalg.norm(p, axis=1)
    for d_sensed in (2.05, 2.2, 2.5):
        ok = np.round(dist * 1000) <= round(d_sensed * 1000)
        jk = {(math.floor(y / VS), math.floor(z / VS)) for y, z in p[ok, 1:]}
        expected = len(jk)
        assert expected > 0
        assert M.mark_inspected(vmap, np.zeros(3), d, 6.0, d_sensed, 0, count_only=True) == expected
    assert M.mark_inspected(vmap, np.zeros(3), d, 6.0, 1.9, 0, count_only=True) == 0  # sensor too short
    # record with d_sensed = 2.2: same count, the same voxels become inspected, then no gain is left
    ok = np.round(dist * 1000) <= 2200
    expected_set = {(10, math.floor(y / VS), math.floor(z / VS)) for y, z in p[ok, 1:]}
    assert M.mark_inspected(vmap, np.zeros(3), d, 6.0, 2.2, 3) == len(expected_set)
    a = M.to_arrays(vmap)
    assert {tuple(v) for v in a["ijk"][a["inspected"]]} == expected_set
    seen = a["n_views"] > 0
    assert np.all(a["camera_idx"][seen] == 3) and np.all(a["min_dist_m"][seen] >= 2.0 - 1e-3)
    assert M.mark_inspected(vmap, np.zeros(3), d, 6.0, 2.2, 0, count_only=True) == 0
    # voxels hit beyond 2.2 m keep their (larger) sensing distance but are not inspected; for a 2.5 m
    # d_sensed they already count as sensed (min distance <= d_sensed), so they give no gain either
    far = seen & ~a["inspected"]
    assert far.sum() > 0 and np.all(a["min_dist_m"][far] > 2.2)
    assert M.mark_inspected(vmap, np.zeros(3), d, 6.0, 2.5, 0, count_only=True) == 0


def test_near_limit_passes_a_wall_the_camera_is_inside():
    """Two walls, x = 0.1 m (a copy mapped where the camera now is, as drifting odometry leaves one) and
    x = 2.03 m. From a camera centre inside the first wall's voxel, every ray "senses" that voxel at 0 m;
    with a 0.3 m near limit the rays pass through it and sense the far wall, as from free space."""
    far = M.VoxelMap()
    M.integrate_cloud(far, wall_cloud(x=2.03, half=2.5, step=0.04), np.zeros(3) - [0.5, 0, 0], 8.0)
    both = copy.deepcopy(far)
    M.integrate_cloud(both, wall_cloud(x=0.1, half=2.5, step=0.04), np.zeros(3) - [0.5, 0, 0], 8.0)
    o = np.array([0.05, 0.01, 0.02])  # inside the first wall's voxel (x in [0, 0.2))
    d = pinhole_dirs(60, 45, 24, 18)
    _, hit0 = M.mark_inspected(copy.deepcopy(both), o, d, 6.0, 2.2, 0, hits=True)
    assert np.all(hit0.distance_m == 0.0) and np.all(hit0.ijk[:, 0] == 0)
    # with the near limit: the far wall's voxels and distances, exactly as without the near copy
    g_far, hit_far = M.mark_inspected(copy.deepcopy(far), o, d, 6.0, 2.2, 0, hits=True)
    g, hit = M.mark_inspected(both, o, d, 6.0, 2.2, 0, hits=True, near_m=0.3)
    assert g == g_far > 0
    assert np.array_equal(hit.ijk, hit_far.ijk) and np.array_equal(hit.distance_m, hit_far.distance_m)
    assert np.all(hit.ijk[:, 0] == 10) and np.all(hit.distance_m >= 1.95 - 1e-9)
    a = M.to_arrays(both)
    near_wall = a["ijk"][:, 0] == 0
    assert near_wall.any() and np.all(a["n_views"][near_wall] == 0)  # the copy was not sensed
    assert M.mark_inspected(both, o, d, 6.0, 2.2, 0, count_only=True, near_m=0.3) == 0  # nothing left
    from tunnelreport.errors import BadInput

    for bad in (-0.1, math.nan, 2.2):
        with pytest.raises(BadInput, match="near_m"):
            M.mark_inspected(both, o, d, 6.0, 2.2, 0, near_m=bad)


def floor_and_shelf_map() -> M.VoxelMap:
    g = np.arange(-3, 3 + 1e-9, 0.05)
    x, y = np.meshgrid(g, g)
    floor = np.column_stack([x.ravel(), y.ravel(), np.full(x.size, -1.53)])
    gs = np.arange(2.0, 3.0, 0.04)
    xs, ys = np.meshgrid(gs, np.arange(-0.5, 0.5, 0.04))
    shelf = np.column_stack([xs.ravel(), ys.ravel(), np.full(xs.size, 0.53)])
    vmap = M.VoxelMap()
    for o in ([0.0, 0.0, 0.0], [1.0, 0.5, 0.2]):
        M.integrate_cloud(vmap, floor[(floor[:, 0] < 1.9) | (np.abs(floor[:, 1]) > 0.6)], np.array(o), 8.0)
    M.integrate_cloud(vmap, shelf, np.array([2.5, 0.0, 2.0]), 8.0)  # the shelf's top, seen from above
    M.integrate_cloud(vmap, floor, np.array([2.5, 0.0, -0.5]), 8.0)  # the floor under it, from below
    return vmap


def test_floor_classification_and_no_floor_gain():
    vmap = floor_and_shelf_map()
    a = M.to_arrays(vmap)
    occ = a["state"] == 2
    z = a["centre_m"][:, 2]
    cls = a["surface_class"]
    on_floor = occ & (np.abs(z + 1.5) < 0.15)
    assert np.mean(cls[on_floor] == M.SurfaceClass.FLOOR) > 0.95
    # the shelf is up-facing but 2 m above the floor: not floor (height rule)
    on_shelf = occ & (np.abs(z - 0.5) < 0.15)
    assert on_shelf.sum() >= 25 and np.mean(cls[on_shelf] == M.SurfaceClass.WALL) > 0.9
    # a downward camera over the floor: no gain; over the shelf: gain
    down = pinhole_dirs(30, 30, 10, 10)[:, [1, 2, 0]] * np.array([1, 1, -1])
    assert M.mark_inspected(vmap, np.array([-1.0, 0.0, 0.0]), down, 5.0, 3.0, 0, count_only=True) == 0
    assert M.mark_inspected(vmap, np.array([2.5, 0.0, 1.5]), down, 5.0, 3.0, 0, count_only=True) > 0


def test_collision_check_against_a_wall():
    vmap = plane_map()
    o = np.zeros(3)
    assert M.is_free_segment(vmap, o, [3.5, 0, 0], 1.0)
    assert not M.is_free_segment(vmap, o, [4.5, 0, 0], 1.0)  # ends 0.6 m from the wall voxels
    assert M.is_free_segment(vmap, o, [4.5, 0, 0], 0.3)
    # parallel to the wall: blocked at 0.9 m from the voxel centres (x = 5.1), free at 1.2 m
    assert not M.is_free_segment(vmap, [4.2, -0.5, 0], [4.2, 0.5, 0], 1.0, M.UnknownPolicy.FREE)
    assert M.is_free_segment(vmap, [3.9, -0.5, 0], [3.9, 0.5, 0], 1.0, M.UnknownPolicy.FREE)
    # into never-observed space (behind the sensors)
    behind = [-3.0, 0.0, 0.0]
    assert not M.is_free_segment(vmap, o, behind, 1.0, M.UnknownPolicy.CENTRELINE)
    assert M.is_free_segment(vmap, o, behind, 1.0, M.UnknownPolicy.FREE)
    assert not M.is_free_segment(vmap, o, behind, 1.0, M.UnknownPolicy.OCCUPIED)
    A = np.array([o, o, o])
    B = np.array([[3.5, 0, 0], [4.5, 0, 0], behind])
    assert list(M.segments_free(vmap, A, B, 1.0)) == [True, False, False]


def _wall_ahead(rng):
    """cloud_at(x0): 3000 points of a 6 x 6 m wall 5 m ahead of a sensor at (x0, 0, 0)."""

    def cloud_at(x0):
        yz = rng.uniform(-3, 3, (3000, 2))
        return np.column_stack([np.full(3000, x0 + 5.0), yz])

    return cloud_at


def test_free_space_not_seen_for_trust_m_counts_as_unknown():
    """The map's odometer is the path length of the integrated sensor origins; free space of blocks no ray
    has passed in the last ``trust_m`` metres blocks the unknown-aware checks (not FREE), until seen again."""
    cloud_at = _wall_ahead(np.random.default_rng(0))
    vmap = M.VoxelMap()
    M.integrate_cloud(vmap, cloud_at(0.0), np.zeros(3), 8.0)
    seg = ([1.5, 0, 0], [2.0, 0, 0])  # inside the cone of rays
    assert M.is_free_segment(vmap, *seg, 0.6, M.UnknownPolicy.OCCUPIED, trust_m=40.0)
    for x0 in np.arange(100.0, 160.1, 10.0):  # fly 160 m elsewhere (the first hop counts too)
        M.integrate_cloud(vmap, cloud_at(x0), np.array([x0, 0.0, 0.0]), 8.0)
    assert vmap.odometer_m == pytest.approx(160.0)
    for pol in (M.UnknownPolicy.OCCUPIED, M.UnknownPolicy.CENTRELINE):
        assert M.is_free_segment(vmap, *seg, 0.6 if pol is M.UnknownPolicy.OCCUPIED else 0.0, pol)
        assert not M.is_free_segment(vmap, *seg, 0.6 if pol is M.UnknownPolicy.OCCUPIED else 0.0, pol,
                                     trust_m=40.0)
        assert M.is_free_segment(vmap, *seg, 0.6 if pol is M.UnknownPolicy.OCCUPIED else 0.0, pol,
                                 trust_m=200.0)
    assert M.is_free_segment(vmap, *seg, 0.6, M.UnknownPolicy.FREE, trust_m=40.0)  # FREE ignores age
    # seen again (the odometer moves 160 m back to x = 0): free again
    M.integrate_cloud(vmap, cloud_at(0.0), np.zeros(3), 8.0)
    assert M.is_free_segment(vmap, *seg, 0.6, M.UnknownPolicy.OCCUPIED, trust_m=40.0)
    with pytest.raises(BadInput):
        M.segments_free(vmap, np.zeros((1, 3)), np.ones((1, 3)), 1.0, trust_m=0.0)


def test_surfaces_hit_long_ago_keep_a_drift_margin():
    """Occupied voxels of a block last hit ``a`` odometer metres ago block within radius + rate * a (capped)."""
    cloud_at = _wall_ahead(np.random.default_rng(1))
    vmap = M.VoxelMap()
    M.integrate_cloud(vmap, cloud_at(0.0), np.zeros(3), 8.0)
    # parallel to the wall (voxel centres at x = 5.1), 1.3 m from them
    seg = ([3.8, -0.5, 0.0], [3.8, 0.5, 0.0])
    pol = M.UnknownPolicy.FREE
    assert M.is_free_segment(vmap, *seg, 1.0, pol, margin_per_m=0.01, margin_max_m=0.5)  # fresh: 1.0 m
    for x0 in (40.0, 70.0):  # the odometer runs 70 m while the wall is not seen
        M.integrate_cloud(vmap, cloud_at(x0), np.array([x0, 0.0, 0.0]), 8.0)
    assert M.is_free_segment(vmap, *seg, 1.0, pol)  # no margin asked
    assert M.is_free_segment(vmap, *seg, 1.0, pol, margin_per_m=0.002, margin_max_m=0.5)  # 1.14 m < 1.3
    assert not M.is_free_segment(vmap, *seg, 1.0, pol, margin_per_m=0.01, margin_max_m=0.5)  # 1.5 m
    assert M.is_free_segment(vmap, *seg, 1.0, pol, margin_per_m=0.01, margin_max_m=0.2)  # capped at 1.2 m
    M.integrate_cloud(vmap, cloud_at(0.0), np.zeros(3), 8.0)  # seen (hit) again
    assert M.is_free_segment(vmap, *seg, 1.0, pol, margin_per_m=0.01, margin_max_m=0.5)
    with pytest.raises(BadInput):
        M.segments_free(vmap, np.zeros((1, 3)), np.ones((1, 3)), 1.0, margin_per_m=-1.0)


def box_tunnel_map(theta: float, half_width: float = 3.5, height: float = 6.0, both: bool = True):
    """Straight box tunnel (walls y = +-half_width, floor z = 0, ceiling z = height) along yaw theta."""
    rng = np.random.default_rng(3)
    c, s = math.cos(theta), math.sin(theta)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    vmap = M.VoxelMap()
    for x in np.arange(-6.0, 6.01, 1.5):
        o_t = np.array([x, 0.4, 2.0])
        d = rng.normal(size=(30000, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        with np.errstate(divide="ignore", invalid="ignore"):
            ty = np.where(d[:, 1] > 0, (half_width - o_t[1]) / d[:, 1], (-half_width - o_t[1]) / d[:, 1])
            tz = np.where(d[:, 2] > 0, (height - o_t[2]) / d[:, 2], (0.0 - o_t[2]) / d[:, 2])
        t = np.minimum(ty, tz)
        keep = t <= 6.0
        if not both:
            keep &= ~((ty < tz) & (d[:, 1] < 0))
        p_t = o_t + d[keep] * t[keep, None]
        M.integrate_cloud(vmap, p_t @ R.T, R @ o_t, 6.0)
    return vmap, R


@pytest.mark.parametrize("theta_deg", [0.0, 30.0, -115.0])
def test_detect_walls_and_classes_in_a_box_tunnel(theta_deg):
    th = math.radians(theta_deg)
    vmap, R = box_tunnel_map(th)
    pos = R @ np.array([0.0, 0.4, 2.0])
    hint = R @ np.array([1.0, 0.2, 0.0])
    w = M.detect_walls(vmap, pos, hint)
    assert w.seen_left and w.seen_right
    ang = math.degrees(math.acos(min(1.0, abs(float(w.axis_dir @ R[:, 0])))))
    assert ang < 3.0 and w.axis_dir @ R[:, 0] > 0
    assert abs(w.left_offset_m - 3.1) < VS and abs(w.right_offset_m - 3.9) < VS
    assert abs(w.width_m - 7.0) < 1.5 * VS
    a = M.to_arrays(vmap)
    occ = a["state"] == 2
    z = a["centre_m"][:, 2]
    cls = a["surface_class"]
    assert np.mean(cls[occ & (z < 0.2)] == M.SurfaceClass.FLOOR) > 0.9
    assert np.mean(cls[occ & (z > 5.8)] == M.SurfaceClass.CEILING) > 0.9
    assert np.mean(cls[occ & (z > 1.0) & (z < 5.0)] == M.SurfaceClass.WALL) > 0.95


def test_detect_walls_one_wall_seen():
    vmap, R = box_tunnel_map(0.0, both=False)
    w = M.detect_walls(vmap, np.array([0.0, 0.4, 2.0]), np.array([1.0, 0.0, 0.0]))
    assert w.seen_left and not w.seen_right and math.isnan(w.width_m)
    assert abs(w.left_offset_m - 3.1) < VS
    empty = M.detect_walls(M.VoxelMap(), np.zeros(3), np.array([0.0, 2.0, 0.0]))
    assert not (empty.seen_left or empty.seen_right) and np.allclose(empty.axis_dir, [0, 1, 0])


def transverse_face_map() -> M.VoxelMap:
    """Only a face across the x axis (the plane x = 3, seen from the origin): a portal or a recess, no walls."""
    vmap = M.VoxelMap()
    o = np.array([0.0, 0.0, 2.0])
    yy, zz = np.meshgrid(np.linspace(-2.5, 2.5, 60), np.linspace(0.5, 3.5, 40))
    pts = np.column_stack([np.full(yy.size, 3.0), yy.ravel(), zz.ravel()])
    for _ in range(2):
        M.integrate_cloud(vmap, pts, o, 8.0)
    return vmap


def test_detect_walls_keeps_the_hint_when_the_faces_are_across_it():
    # the faces' normals all point along x, so their "axis" is y: 90 deg from the hint. A tunnel does not turn
    # 90 deg between two checks; the hint is kept (ours 1.5 m seed 10 took the estimate, flipped its axis
    # and its geofence with it, and flew out of the portal at 16 s)
    vmap = transverse_face_map()
    pos = np.array([0.0, 0.0, 2.0])
    hint = np.array([1.0, 0.0, 0.0])
    w = M.detect_walls(vmap, pos, hint)
    assert w.axis_rejected and np.allclose(w.axis_dir, hint)
    free = M.detect_walls(vmap, pos, hint, M.WallParams(max_axis_turn_deg=90.0))  # gate off: the y axis
    assert not free.axis_rejected and abs(free.axis_dir[1]) > 0.99


@pytest.mark.parametrize("theta_deg", [20.0, -25.0])
def test_detect_walls_follows_a_turn_within_the_gate(theta_deg):
    vmap, R = box_tunnel_map(math.radians(theta_deg))
    w = M.detect_walls(vmap, R @ np.array([0.0, 0.4, 2.0]), np.array([1.0, 0.0, 0.0]))
    assert not w.axis_rejected and float(w.axis_dir @ R[:, 0]) > math.cos(math.radians(3.0))
    with pytest.raises(BadInput):
        M.detect_walls(vmap, np.zeros(3), np.array([1.0, 0.0, 0.0]), M.WallParams(max_axis_turn_deg=0.0))


def test_snapshot_round_trip_and_replay_equality():
    vmap = plane_map()
    M.mark_inspected(vmap, np.zeros(3), pinhole_dirs(60, 45, 24, 18), 8.0, 5.5, 1)
    arrays = M.to_arrays(vmap)
    back = M.from_arrays(arrays)
    assert M.maps_equal(vmap, back)
    # both continue identically
    for m in (vmap, back):
        M.integrate_cloud(m, wall_cloud(x=4.43, half=0.5), np.array([0.0, 0.0, 1.0]), 8.0)
        M.mark_inspected(m, np.array([0.0, 0.0, 1.0]), pinhole_dirs(40, 40, 8, 8), 8.0, 5.0, 2)
    assert M.maps_equal(vmap, back)
    arrays = M.to_arrays(back)
    arrays["hits"] = arrays["hits"].copy()
    arrays["hits"][0] += 1
    assert not M.maps_equal(back, M.from_arrays(arrays))
    assert set(M.voxel_map.SNAPSHOT_FIELDS) <= set(arrays)


def test_depth_image_path_equals_cloud_path():
    rng = np.random.default_rng(2)
    H, W = 48, 64
    K_px = np.array([[52.5, 0, 31.5], [0, 52.5, 23.5], [0, 0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = np.array([[0, 0, 1.0], [-1, 0, 0], [0, -1, 0]])  # optical z along world +x
    T[:3, 3] = [0.3, -0.2, 1.1]
    depth = rng.uniform(1.0, 7.0, (H, W)).astype(np.float32)
    depth[rng.random((H, W)) < 0.1] = 0
    vd = M.VoxelMap()
    M.integrate_depth(vd, depth, K_px, T, 6.0)
    # back-projection written with the kernel's expression order, so the points are bit-identical
    v, u = np.mgrid[0:H, 0:W]
    zc = depth.astype(np.float64)
    xc = ((u - K_px[0, 2]) / K_px[0, 0]) * zc
    yc = ((v - K_px[1, 2]) / K_px[1, 1]) * zc
    Rm, t = T[:3, :3], T[:3, 3]
    pts = np.stack([Rm[q, 0] * xc + Rm[q, 1] * yc + Rm[q, 2] * zc + t[q] for q in range(3)], -1)[zc > 0]
    vc = M.VoxelMap()
    M.integrate_cloud(vc, pts, t, 6.0)
    assert M.maps_equal(vd, vc)
    vu = M.VoxelMap()
    M.integrate_depth(vu, np.round(depth * 1000).astype(np.uint16), K_px, T, 6.0, depth_scale=1e-3)
    occ_u, occ_d = ({tuple(v) for v in a["ijk"][a["state"] == 2]} for a in (M.to_arrays(vu), M.to_arrays(vd)))
    assert len(occ_u & occ_d) / len(occ_u | occ_d) > 0.9  # mm quantisation moves a few points across faces


def test_bad_input_is_one_line():
    vmap = M.VoxelMap()
    with pytest.raises(BadInput, match="shape"):
        M.integrate_cloud(vmap, np.zeros((5, 2)), np.zeros(3), 5.0)
    with pytest.raises(BadInput, match="origin_world"):
        M.integrate_cloud(vmap, np.zeros((5, 3)), [0, np.nan, 0], 5.0)
    with pytest.raises(BadInput, match="max_range"):
        M.integrate_cloud(vmap, np.zeros((5, 3)), np.zeros(3), -1.0)
    with pytest.raises(BadInput, match="index range"):
        M.integrate_cloud(vmap, np.zeros((5, 3)), [1e6, 0, 0], 5.0)
    with pytest.raises(BadInput, match="camera_idx"):
        M.mark_inspected(vmap, np.zeros(3), np.ones((4, 3)), 5.0, 2.0, 300)
    with pytest.raises(BadInput, match="camera_idx"):  # negative indices too (one unsigned reduction)
        M.mark_inspected(vmap, np.zeros(3), np.ones((4, 3)), 5.0, 2.0, [0, 1, -1, 2])
    with pytest.raises(BadInput, match="origins"):
        M.raycast(vmap, np.zeros((2, 3)), np.ones((4, 3)), 5.0)
    with pytest.raises(BadInput, match="voxel_size_m"):
        M.MapParams(voxel_size_m=0.0)
    assert K.EMPTY == -1


def test_voxel_fields_report_weights_and_sensing():
    """The TSDF-style weight of a wall voxel is the sum of 1/r^2 over the points that ended in it."""
    vmap = M.VoxelMap()
    pts = np.array([[2.05, 0.05, 0.05], [2.07, 0.06, 0.02], [2.09, 0.11, 0.13]])
    M.integrate_cloud(vmap, pts, np.zeros(3), 6.0)
    f = M.voxel_fields(vmap, np.array([[10, 0, 0], [0, 0, 0], [50, 50, 50]]))
    r2 = float(pts[0] @ pts[0])  # bundled: all three points weighted at the first one's range
    assert f.state.tolist() == [2, 1, 0]
    assert abs(f.weight[0] - 3.0 / r2) < 2**-15 and f.weight[1] == 0.0
    assert math.isnan(f.min_dist_m[0])
    M.mark_inspected(vmap, np.zeros(3), np.array([[1.0, 0.03, 0.03]]), 6.0, 2.5, 1)
    f = M.voxel_fields(vmap, np.array([[10, 0, 0]]))
    assert abs(f.min_dist_m[0] - 2.0) < 0.002


def test_fov_ray_grid():
    d = M.fov_ray_grid(84.0, 68.0, 24, 18)
    assert d.shape == (432, 3) and np.allclose(np.linalg.norm(d, axis=1), 1.0) and np.all(d[:, 2] > 0)
    half_h = math.degrees(math.atan2(np.abs(d[:, 0]).max(), d[np.abs(d[:, 0]).argmax(), 2]))
    assert 40.0 < half_h < 42.0  # outermost pixel centre is just inside the 42 deg half FOV
    with pytest.raises(BadInput):
        M.fov_ray_grid(190.0, 10.0)


def test_sensor_cloud_path_equals_world_cloud_path():
    rng = np.random.default_rng(8)
    p_s = rng.normal(size=(3000, 3)) * np.array([1.0, 1.0, 0.3]) + np.array([0.0, 0.0, 4.0])
    p_s[::50] = np.nan
    T = np.eye(4)
    a = 0.7
    T[:3, :3] = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    T[:3, 3] = [1.0, -2.0, 0.5]
    va = M.VoxelMap()
    M.integrate_sensor_cloud(va, p_s, T, 5.0)
    R, t = T[:3, :3], T[:3, 3]
    p_w = np.stack([R[q, 0] * p_s[:, 0] + R[q, 1] * p_s[:, 1] + R[q, 2] * p_s[:, 2] + t[q] for q in range(3)], -1)
    vb = M.VoxelMap()
    M.integrate_cloud(vb, p_w, t, 5.0)
    assert M.maps_equal(va, vb)
