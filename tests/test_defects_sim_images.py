"""Crack detection on the simulator's own lining images: joints and aggregate are not cracks, cracks are.

The right camera (Basler, scale 0.5) 2 m from the right wall of a horseshoe tunnel, looking at two
transverse formwork joints and the spring-line joint (two T-junctions) and the aggregate pits of the
texture. Before the joint-stub and centre-line-support rules, this view gave two false cracks: the
stub of a transverse joint above the spring line and a chain of pits.
"""

from __future__ import annotations

import numpy as np
import pytest

from tunnelreport.defects import cracks as C
from tunnelreport.geometry.tunnel import ProfileSpec, SegmentSpec, Tunnel, TunnelSpec
from tunnelreport.rig import load_rig
from tunnelreport.sim.defects import Crack, DefectSet
from tunnelreport.sim.render import render_image

pytestmark = pytest.mark.skipif(not C.model_available(), reason="no crack model file")


@pytest.fixture(scope="module")
def tunnel():
    return Tunnel(TunnelSpec(name="wall", centreline=(SegmentSpec("straight", 30.0),),
                             profile=ProfileSpec("horseshoe", 7.0, 9.0), seed=3))


def _right_wall_view(s: float, d: float, z: float) -> np.ndarray:
    """Optical frame looking at the right wall (y = -3.5) from ``d`` m, image up = +z."""
    T = np.eye(4)
    T[:3, 0] = (-1.0, 0.0, 0.0)
    T[:3, 1] = (0.0, 0.0, -1.0)
    T[:3, 2] = (0.0, -1.0, 0.0)
    T[:3, 3] = (s, -3.5 + d, z)
    return T


def _render(tunnel, cracks=()):
    ds = DefectSet("wall", 0, (0.0, 30.0), tunnel.profile.lining_length, cracks=tuple(cracks))
    return render_image(tunnel, ds, load_rig().camera("right"), _right_wall_view(10.2, 2.0, 4.6), 0.5,
                        rng=np.random.default_rng(1))


def test_joints_and_aggregate_give_no_crack(tunnel):
    res = C.detect_cracks(_render(tunnel))
    assert C.measure_cracks(res, 1.0) == []


def test_a_thin_crack_on_the_same_wall_is_found_whole(tunnel):
    cam = load_rig().camera("right")
    gsd_mm = 2000.0 / (cam.fx_px * 0.5)  # 2 m, scale 0.5: 1.72 mm
    t = np.linspace(0, 1, 60)
    pl = np.stack([9.7 + 0.5 * t, 4.0 + 0.06 * np.sin(2 * np.pi * 2 * t) + 0.03 * np.sin(2 * np.pi * 7 * t)], 1)
    true_len_mm = float(np.hypot(*np.diff(pl, axis=0).T).sum()) * 1000  # 1070 mm
    crack = Crack(0, pl, np.full(len(pl), 0.6), "wall")  # 0.6 mm: a third of a pixel wide
    res = C.detect_cracks(_render(tunnel, [crack]))
    found = C.measure_cracks(res, gsd_mm)
    assert len(found) == 1
    assert found[0].length_mm == pytest.approx(true_len_mm, rel=0.15)
    # where it is: image x runs along -s from s = 10.2 at the centre column, y along -z from z = 4.6
    x0, y0, x1, y1 = found[0].bbox
    cx, cy = 1024, 750
    assert x0 == pytest.approx(cx, abs=15) and x1 == pytest.approx(cx + 500 / gsd_mm, abs=15)
    assert cy + 480 / gsd_mm < y0 and y1 < cy + 720 / gsd_mm  # u = 4.0 +- 0.09 m, the mask grown by 2 px
