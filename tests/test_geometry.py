"""Tunnel geometry against analytic answers."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tunnelreport.errors import ConfigError
from tunnelreport.geometry import se3
from tunnelreport.geometry.tunnel import (
    ProfileSpec,
    Region,
    SegmentSpec,
    Tunnel,
    TunnelSpec,
    load_tunnel_spec,
)


def straight(kind="horseshoe", w=7.0, h=9.0, length=20.0, **kw):
    return Tunnel(TunnelSpec(name="t", centreline=(SegmentSpec("straight", length),),
                             profile=ProfileSpec(kind=kind, width_m=w, height_m=h), **kw))


def test_horseshoe_perimeter_and_area_are_analytic():
    t = straight()
    # walls 2 x 5.5 m, semicircle pi * 3.5, floor 7 m
    perim = 2 * 5.5 + math.pi * 3.5 + 7.0
    assert t.profile.perimeter == pytest.approx(perim, rel=2e-4)  # polyline of a circle: chord error
    lining = t.mesh.area(Region.WALL) + t.mesh.area(Region.CEILING)
    assert lining == pytest.approx(20.0 * (11.0 + math.pi * 3.5), rel=2e-4)
    assert t.mesh.area(Region.FLOOR) == pytest.approx(20.0 * 7.0, rel=1e-9)
    assert t.surface_area() == pytest.approx(t.mesh.area(), rel=1e-9)


def test_circular_profile_clear_height():
    t = straight("circular", w=6.0, h=5.0)
    assert t.profile.yz[:, 1].max() == pytest.approx(5.0, abs=1e-9)
    assert t.profile.yz[:, 1].min() == pytest.approx(0.0, abs=1e-9)
    chord = 2 * math.sqrt(3.0**2 - 2.0**2)
    floor_len = t.mesh.area(Region.FLOOR) / 20.0
    assert floor_len == pytest.approx(chord, rel=1e-9)


def test_cast_hits_known_distances():
    t = straight()
    o = np.array([[10.0, 0.0, 3.0]] * 4)
    d = np.array([[0, -1, 0], [0, 1, 0], [0, 0, 1], [0, 0, -1.0]])
    hits = t.cast(o, d)
    np.testing.assert_allclose(hits.t, [3.5, 3.5, 6.0, 3.0], atol=1e-4)
    assert list(hits.region) == [Region.WALL, Region.WALL, Region.CEILING, Region.FLOOR]
    np.testing.assert_allclose(hits.s, 10.0, atol=1e-5)
    # u: right wall base is u=0, so the right wall at z=3 has u=3; the crown is the apex
    assert hits.u[0] == pytest.approx(3.0, abs=1e-4)
    assert hits.u[2] == pytest.approx(t.profile.u_crown, abs=1e-3)
    # normals face the ray origin
    assert np.all(np.einsum("ij,ij->i", hits.normal, d) < 0)


@settings(max_examples=40, deadline=None)
@given(s=st.floats(1.0, 150.0), frac=st.floats(0.01, 0.99))
def test_surface_point_roundtrips_through_cast(s, frac):
    t = Tunnel.from_preset("rome-sim")
    u = frac * t.profile.perimeter
    p = t.surface_point(s, u)[0]
    c, _, _ = t.centreline.frame(s)
    axis_pt = c[0] + np.array([0, 0, 4.0])
    d = p - axis_pt
    rng = np.linalg.norm(d)
    hits = t.cast(axis_pt[None], (d / rng)[None])
    assert hits.t[0] == pytest.approx(rng, abs=2e-3)
    assert hits.s[0] == pytest.approx(s, abs=0.02)
    du = (hits.u[0] - u + t.profile.perimeter / 2) % t.profile.perimeter - t.profile.perimeter / 2
    assert abs(du) < 0.02


def test_centreline_projection_inverts_frame():
    t = Tunnel.from_preset("rome-sim")
    rng = np.random.default_rng(0)
    s = rng.uniform(0, t.length, 200)
    y = rng.uniform(-3, 3, 200)
    z = rng.uniform(0, 8, 200)
    c, _, n = t.centreline.frame(s)
    p = c + y[:, None] * n + z[:, None] * np.array([0, 0, 1.0])
    s2, y2, z2 = t.local_coordinates(p)
    np.testing.assert_allclose(s2, s, atol=1e-6)
    np.testing.assert_allclose(y2, y, atol=1e-6)
    np.testing.assert_allclose(z2, z, atol=1e-6)


def test_curve_heading_matches_arc_angle():
    t = Tunnel.from_preset("rome-sim")
    assert t.length == pytest.approx(160.0)
    assert t.centreline.heading(t.length)[0] == pytest.approx(60.0 / 600.0)


def test_italy_real_has_bench_catenary_tags_and_uneven_floor():
    t = Tunnel.from_preset("italy-real")
    assert t.length >= 60
    # bench top on the right at 1.2 m: a ray down at y = -3 hits 1.2 m above the nominal floor
    hits = t.cast(np.array([[10.0, -3.0, 4.0], [10.0, 2.5, 4.0]]), np.array([[0, 0, -1.0]] * 2))
    assert hits.t[0] == pytest.approx(4.0 - 1.2, abs=1e-3)
    assert abs(hits.t[1] - 4.0) > 1e-3  # uneven floor
    assert abs(hits.t[1] - 4.0) < 0.15
    # the catenary wire at 6 m, 1.6 m to the right of the axis
    up = t.cast(np.array([[10.0, -1.6, 4.0]]), np.array([[0, 0, 1.0]]))
    assert up.region[0] == Region.CATENARY and up.t[0] == pytest.approx(2.0 - 0.015, abs=1e-3)
    tags = t.tag_poses()
    assert len(tags) >= 10 and all(abs(tg["centre"][1] - 1.5) < 1e-9 for tg in tags)


def test_inside():
    t = straight()
    pts = np.array([[5, 0, 4.0], [5, 3.6, 2.0], [5, 0, 9.5], [-1, 0, 2]])
    assert list(t.inside(pts)) == [True, False, False, False]


def test_bad_specs_name_the_key(tmp_path):
    with pytest.raises(ConfigError, match="unknown tunnel preset 'nope'"):
        load_tunnel_spec("nope")
    f = tmp_path / "t.toml"
    f.write_text('name="x"\n[profile]\nwidht_m = 3\n[[centreline]]\nlength_m = 5\n')
    with pytest.raises(ConfigError, match="unknown key 'widht_m'"):
        load_tunnel_spec(f)
    f.write_text('name="x"\n[profile]\nwidth_m = "a"\n[[centreline]]\nlength_m = 5\n')
    with pytest.raises(ConfigError, match="profile.width_m"):
        load_tunnel_spec(f)
    f.write_text('name="x"\n[[centreline]]\nkind="arc"\nlength_m = 5\nradius_m=1\n')
    with pytest.raises(ConfigError, match="radius_m"):
        load_tunnel_spec(f)


def test_quaternion_roundtrip():
    rng = np.random.default_rng(1)
    rpy = rng.uniform(-1, 1, (50, 3))
    q = se3.rpy_to_quat_xyzw(rpy[:, 0], rpy[:, 1], rpy[:, 2])
    R = se3.quat_xyzw_to_matrix(q)
    R2 = np.stack([se3.rpy_to_matrix(*r) for r in rpy])
    np.testing.assert_allclose(R, R2, atol=1e-12)
    np.testing.assert_allclose(se3.matrix_to_rpy(R), rpy, atol=1e-9)
    q2 = se3.matrix_to_quat_xyzw(R)
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", q, q2)), 1.0, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(rpy=st.lists(st.floats(-7.0, 7.0), min_size=3, max_size=3))
def test_scalar_attitude_helpers_equal_the_vectorised_ones(rpy):
    """The per-tick scalar forms (quaternion, rotation) compute what the vectorised ones do. Bit for bit where
    numpy's trigonometry is the C library's (as on this machine); to 1e-15 anywhere."""
    from tunnelreport.sim.closed_loop import _R_batch, _R_one

    r, p, y = rpy
    q = se3.rpy_to_quat_xyzw(np.array([r]), np.array([p]), np.array([y]))[0]
    np.testing.assert_allclose(se3.rpy_to_quat_xyzw_one(r, p, y), q, rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.array(_R_one(r, p, y)), _R_batch(np.array([r]), np.array([p]), np.array([y]))[0],
                               rtol=0, atol=1e-15)


@pytest.fixture(scope="module")
def italy():
    return Tunnel.from_preset("italy-real")  # curved, bench, catenary, tags, uneven floor


@settings(max_examples=60, deadline=None)
@given(s=st.floats(0.0, 60.0), lat=st.floats(-2.5, 2.5), h=st.floats(0.6, 6.0), yaw=st.floats(-3.2, 3.2),
       pitch=st.floats(-1.5, 1.5), max_dist=st.floats(0.5, 20.0), seed=st.integers(0, 2**31))
def test_near_scene_cast_equals_the_whole_mesh_within_max_dist(italy, s, lat, h, yaw, pitch, max_dist, seed):
    """cast_distance(max_dist=...) casts on the triangles near the origin: every distance equals the whole
    mesh's, bit for bit, where that is within max_dist, and is inf where it is not."""
    c, _, n = italy.centreline.frame(s)
    o = c[0] + lat * n[0] + np.array([0.0, 0.0, h])
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(500, 3)) + 2.0 * np.array([math.cos(yaw) * math.cos(pitch), math.sin(yaw) * math.cos(pitch),
                                                    math.sin(pitch)])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    full = italy.cast_distance(o[None], d, nthreads=1)
    near = italy.cast_distance(o[None], d, nthreads=1, max_dist=max_dist)
    inside = full <= max_dist
    np.testing.assert_array_equal(near[inside], full[inside])
    assert np.isinf(near[~inside]).all()
    assert italy._near.scene(o[None].astype(np.float32), max_dist) is not None  # the near path was taken


def test_near_scenes_fall_back_to_the_whole_mesh_and_stay_bounded(italy):
    """Origins in two cells (or not finite) use the whole mesh; at most ``keep`` scenes are kept."""
    near = italy._near
    o2 = np.array([[10.0, 0.0, 2.0], [10.0 + 2 * near.cell_m, 0.0, 2.0]], np.float32)
    assert near.scene(o2, 8.0) is None
    assert near.scene(np.array([[np.nan, 0.0, 2.0]], np.float32), 8.0) is None
    d = np.array([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]])
    t = italy.cast_distance(o2, d, nthreads=1, max_dist=8.0)
    np.testing.assert_array_equal(t, np.where(italy.cast_distance(o2, d, nthreads=1) <= 8.0,
                                              italy.cast_distance(o2, d, nthreads=1), np.inf))
    for x in np.arange(0.0, 20 * near.cell_m, near.cell_m):
        near.scene(np.array([[x, 0.0, 2.0]], np.float32), 8.0)
    assert len(near._scenes) <= near.keep
