"""z drift correction: the rangefinder over flat floor (with outliers), floor AprilTags over the uneven floor
of italy-real (IR render -> cv2.aruco 36h11 -> solvePnP -> ZCorrector), detection accuracy."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tunnelreport import messages as M
from tunnelreport.errors import BadInput
from tunnelreport.geometry.tunnel import Tunnel
from tunnelreport.localization.apriltag import detect_tags
from tunnelreport.localization.zcorrect import ZCorrectionParams, ZCorrector
from tunnelreport.rig import Mount, load_rig
from tunnelreport.sim.ir import render_ir
from tunnelreport.sim.sensors import Rangefinder

Z_RATE = 0.02  # m of z drift per m flown (5x the T265-class default, so the effect is large)
TILT = Mount((0.15, 0.0, 0.05), (0.0, 45.0, 0.0))  # IR camera pitched 45 deg down (see sim/ir.py)


def _straight(tunnel, n, s0, s1, lateral, height):
    s = np.linspace(s0, s1, n)
    c, t, nrm = tunnel.centreline.frame(s)
    p = c + lateral * nrm + np.array([0.0, 0.0, height])
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, 3] = p
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    T_est = T.copy()
    T_est[:, 2, 3] += Z_RATE * dist
    return T, T_est


@pytest.fixture(scope="module")
def rig():
    return load_rig("paper")


def test_range_correction_over_flat_floor_rejects_outliers(rig):
    tunnel = Tunnel.from_preset("rome-sim")
    T, T_est = _straight(tunnel, 1500, 3.0, 33.0, -1.0, 1.5)  # 30 m at 50 Hz readings (1 m/s)
    rng = np.random.default_rng(1)
    r = Rangefinder(rig.rangefinder).measure_many(tunnel, T, rng)
    # 20 % of the readings hit something 0.6 m above the floor (a cable tray, a trolley)
    bad = rng.random(len(r)) < 0.2
    bad[:20] = False
    r[bad] -= 0.6
    zc = ZCorrector.for_rig(rig, ZCorrectionParams(mode="range"))
    after = []
    for i in range(len(r)):
        off = zc.update(M.Range(i, float(r[i])), T_est[i])
        after.append(T_est[i, 2, 3] + off - T[i, 2, 3])
    before = T_est[:, 2, 3] - T[:, 2, 3]
    assert before[-1] == pytest.approx(Z_RATE * 30.0, rel=1e-6)
    assert abs(after[-1]) < 0.03 and np.max(np.abs(after)) < 0.05
    # outliers are gated out (or the window is flagged as uneven and not used)
    assert zc.stats.range_rejected + zc.stats.range_rough >= 0.9 * bad.sum()


def test_range_off_mode_and_bad_mode(rig):
    zc = ZCorrector.for_rig(rig, ZCorrectionParams(mode="off"))
    assert zc.update(M.Range(0, 1.0), np.eye(4)) == 0.0
    with pytest.raises(BadInput):
        ZCorrectionParams(mode="sonar")  # type: ignore[arg-type]


def test_apriltag_detection_pose(rig):
    tunnel = Tunnel.from_preset("italy-real")
    tag = tunnel.tag_poses()[3]
    T = np.eye(4)
    T[:3, 3] = tag["centre"] + np.array([-1.5, 0.0, 1.5])
    img, K, T_opt = render_ir(tunnel, rig.depth, T, np.random.default_rng(0), mount=TILT)
    assert img.shape == (240, 320)
    dets = detect_tags(img, K, tag["size_m"])
    assert [d.tag_id for d in dets] == [tag["id"]]
    p_map = T_opt[:3, :3] @ dets[0].position + T_opt[:3, 3]
    assert np.linalg.norm(p_map - tag["centre"]) < 0.05
    # no tag in view (looking at the crown): nothing detected
    T_up = T.copy()
    T_up[:3, :3] = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])  # pitched 90 deg up
    img2, K2, _ = render_ir(tunnel, rig.depth, T_up, np.random.default_rng(0), mount=TILT)
    assert detect_tags(img2, K2, 0.4) == []


def test_apriltag_correction_on_italy_real(rig):
    """Uneven floor (10 cm bumps, 2.5 m wavelength): the surveyed floor tags fix z."""
    tunnel = Tunnel.from_preset("italy-real")
    spec = tunnel.spec.apriltags
    T, T_est = _straight(tunnel, 600, 2.0, 26.0, spec.lateral_m, 1.5)  # 24 m
    T_bo = TILT.T_base_from_optical()
    zc_tag = ZCorrector.for_rig(rig, ZCorrectionParams(mode="apriltag"), tunnel)
    zc_rng = ZCorrector.for_rig(rig, ZCorrectionParams(mode="range"))
    ranges = Rangefinder(rig.rangefinder).measure_many(tunnel, T, np.random.default_rng(2))
    scene = None
    n_det = 0
    err_rng, err_tag = [], []
    for i in range(len(T)):
        zc_rng.update(M.Range(i, float(ranges[i])), T_est[i])
        e = T_est[i, 2, 3] - T[i, 2, 3]
        err_rng.append(e + zc_rng.offset_m)
        err_tag.append(e + zc_tag.offset_m)
        if i % 10:
            continue  # an IR frame every 0.4 m
        img, K, _ = render_ir(tunnel, rig.depth, T[i], np.random.default_rng(i), mount=TILT, scene=scene)
        for d in detect_tags(img, K, spec.size_m):
            n_det += 1
            zc_tag.update_tag(d.tag_id, d.position, T_est[i] @ T_bo)
    before = T_est[-1, 2, 3] - T[-1, 2, 3]
    after_tag = before + zc_tag.offset_m
    after_rng = before + zc_rng.offset_m
    assert before == pytest.approx(Z_RATE * 24.0, rel=1e-6)
    assert n_det >= 5 and zc_tag.stats.tag_accepted >= 5
    assert abs(after_tag) < 0.25 * abs(before) and abs(after_tag) < 0.06
    half = len(T) // 2
    rms_before = float(np.sqrt(np.mean(np.square(T_est[half:, 2, 3] - T[half:, 2, 3]))))
    assert np.sqrt(np.mean(np.square(err_tag[half:]))) < 0.25 * rms_before
    assert np.isfinite(after_rng) and np.isfinite(err_rng).all()


class _RangeFilterRef:
    """The range filter as it was written before its kernel (statistics.median over deques): the reference."""

    def __init__(self, zc: ZCorrector) -> None:
        from collections import deque

        p = zc.params
        self.p, self.rf = p, (zc.T_base_from_rangefinder[:3, 0], zc.T_base_from_rangefinder[:3, 3])
        self.floor, self.ref, self.offset = None, [], 0.0
        self.acc, self.recent = deque(maxlen=p.window), deque(maxlen=p.rough_window)
        self.counts = [0, 0, 0]  # accepted, rejected, rough

    def update(self, range_m, pz, q, lo, hi):
        import math
        from statistics import median

        from tunnelreport.geometry.se3 import quat_xyzw_z_row

        if not (math.isfinite(range_m) and lo <= range_m <= hi):
            return self.offset
        r20, r21, r22 = quat_xyzw_z_row(q)
        (bx, by, bz), (tx, ty, tz) = (tuple(map(float, v)) for v in self.rf)
        beam_z = r20 * bx + r21 * by + r22 * bz
        if beam_z > -math.cos(self.p.max_tilt_rad):
            return self.offset
        z = pz + (r20 * tx + r21 * ty + r22 * tz) + range_m * beam_z
        if self.floor is None:
            self.ref.append(z)
            if len(self.ref) >= self.p.ref_samples:
                self.floor = float(median(self.ref))
            return self.offset
        s = self.floor - z
        self.recent.append(s)
        if len(self.recent) >= 5:
            m = median(self.recent)
            if median([abs(x - m) for x in self.recent]) > self.p.rough_mad_m:
                self.counts[2] += 1
                return self.offset
        if abs(s - self.offset) > self.p.gate_m:
            self.counts[1] += 1
            return self.offset
        self.counts[0] += 1
        self.acc.append(s)
        self.offset = float(median(self.acc))
        return self.offset


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(1, 400), window=st.integers(1, 30), rough=st.integers(1, 20),
       ref=st.integers(1, 12))
def test_range_kernel_equals_the_python_filter(rig, seed, n, window, rough, ref):
    """The kernel (in random runs, and one reading at a time) gives the reference's offsets and counts
    exactly: readings over a drifting floor with outliers, rough patches, tilts, out-of-range and nan values."""
    rng = np.random.default_rng(seed)
    params = ZCorrectionParams(mode="range", window=window, rough_window=rough, ref_samples=ref)
    zc, one = ZCorrector.for_rig(rig, params), ZCorrector.for_rig(rig, params)
    reference = _RangeFilterRef(zc)
    pz = 1.5 + np.cumsum(rng.normal(0.0, 0.004, n))
    r = 1.5 + rng.normal(0.0, 0.02, n)
    r[rng.random(n) < 0.15] -= rng.choice([0.6, 0.1, -0.05])  # outliers and small bumps
    r[rng.random(n) < 0.05] = rng.choice([np.nan, np.inf, 0.01, 50.0])  # invalid / out of range
    r = np.round(r, 3)  # ties in the medians
    q = np.column_stack([rng.normal(0, 0.08, (n, 3)), np.ones(n)]) * rng.uniform(0.5, 2.0, (n, 1))  # any norm
    q[rng.random(n) < 0.05, :3] += 0.5  # tilted beyond max_tilt
    P = np.column_stack([np.zeros((n, 2)), pz])
    want = [reference.update(float(r[i]), float(pz[i]), q[i], 0.1, 12.0) for i in range(n)]
    got, i = [], 0
    while i < n:  # random runs
        k = int(rng.integers(1, 60))
        got.extend(zc.update_range_many(r[i:i + k], P[i:i + k], q[i:i + k], 0.1, np.full(len(r[i:i + k]), 12.0)))
        i += k
    single = [one.update_range_pose(float(r[i]), P[i], q[i], 0.1, 12.0) for i in range(n)]
    assert got == want and single == want
    for c in (zc, one):
        assert [c.stats.range_accepted, c.stats.range_rejected, c.stats.range_rough] == reference.counts
        assert c.offset_m == reference.offset
