"""Lateral drift correction against the tunnel model (localization/lateral.py), alone and in replay."""

from __future__ import annotations

import numpy as np
import pytest
from test_localization_replay import write_level_flight

from tunnelreport import messages as M
from tunnelreport.errors import BadInput, LogError
from tunnelreport.geometry.tunnel import Tunnel
from tunnelreport.localization.lateral import LateralCorrectionParams, LateralCorrector
from tunnelreport.replay.engine import ReplayOptions, replay
from tunnelreport.rig import load_rig

NS = 1_000_000_000


@pytest.fixture(scope="module")
def tunnel() -> Tunnel:
    return Tunnel.from_preset("italy-real")


def _depth_frame(tunnel: Tunnel, body: np.ndarray, rig, step: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """The depth camera's points (optical frame) from a level body at ``body`` facing +x, and T_map_from_optical."""
    d = rig.depth
    T = np.eye(4)
    T[:3, 3] = body
    T = T @ d.mount.T_base_from_optical()
    K = d.K()
    u, v = np.meshgrid(np.arange(0, d.width_px, step), np.arange(0, d.height_px, step))
    rays = np.column_stack([(u.ravel() - K[0, 2]) / K[0, 0], (v.ravel() - K[1, 2]) / K[1, 1], np.ones(u.size)])
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    t = tunnel.cast_distance(np.broadcast_to(T[:3, 3], rays.shape), rays @ T[:3, :3].T)
    ok = np.isfinite(t) & (t < d.max_range_m)
    return (rays[ok] * t[ok, None]).astype(np.float32), T


def _placed(pts_opt: np.ndarray, T: np.ndarray, shift: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return pts_opt.astype(float) @ T[:3, :3].T + T[:3, 3] + shift, T[:3, 3] + shift


@pytest.mark.parametrize("lateral_m", [-0.25, 0.12])
def test_a_sideways_placement_error_is_measured_to_a_few_mm(tunnel, lateral_m):
    rig = load_rig("paper")
    body = np.array([20.0, 0.7, 1.8])
    pts, T = _depth_frame(tunnel, body, rig)
    lc = LateralCorrector(tunnel)
    lat = lc.lateral_axis(body)
    assert abs(lat[2]) < 1e-9 and abs(np.linalg.norm(lat) - 1) < 1e-9
    # drift across the tunnel, plus some vertical drift the fit must not confuse with it
    P, o = _placed(pts, T, lateral_m * lat + np.array([0.0, 0.0, 0.08]))
    d, n, info = lc.measure(P, o)
    assert n >= 100 and info > 20
    assert d == pytest.approx(-lateral_m, abs=0.005)
    # along the axis the tunnel gives nothing: a shift along it is not mistaken for a lateral one
    P2, o2 = _placed(pts, T, np.array([0.6, 0.0, 0.0]))
    d2, _, _ = lc.measure(P2, o2)
    assert d2 == pytest.approx(0.0, abs=0.005)


def test_outliers_within_the_gate_do_not_pull_the_fit(tunnel):
    rig = load_rig("paper")
    pts, T = _depth_frame(tunnel, np.array([20.0, 0.7, 1.8]), rig)
    lc = LateralCorrector(tunnel)
    lat = lc.lateral_axis(T[:3, 3])
    P, o = _placed(pts, T, 0.1 * lat)
    rng = np.random.default_rng(0)
    junk = rng.choice(len(P), len(P) // 5, replace=False)
    P[junk] += rng.normal(0.0, 0.15, (len(junk), 3))  # equipment / noise not in the model
    d, _, _ = lc.measure(P, o)
    assert d == pytest.approx(-0.1, abs=0.01)


def test_a_frame_without_walls_is_not_used(tunnel):
    rig = load_rig("paper")
    pts, T = _depth_frame(tunnel, np.array([20.0, 0.7, 1.8]), rig)
    P, o = _placed(pts, T, np.zeros(3))
    floor = P[:, 2] < 0.2
    lc = LateralCorrector(tunnel)
    d, _, info = lc.measure(P[floor], o)
    assert d is None and info < lc.params.min_lateral_info
    off = lc.update(P[floor], o)
    assert np.all(off == 0.0) and lc.stats.frames_weak == 1


def test_update_follows_the_median_and_gates_jumps(tunnel):
    rig = load_rig("paper")
    pts, T = _depth_frame(tunnel, np.array([20.0, 0.7, 1.8]), rig)
    lc = LateralCorrector(tunnel, LateralCorrectionParams(window=3, gate_m=0.3))
    lat = lc.lateral_axis(T[:3, 3])
    for e in (0.05, 0.06, 0.07):
        off = lc.update(*_placed(pts, T, e * lat))
    assert float(off @ lat) == pytest.approx(-0.06, abs=0.003)
    off2 = lc.update(*_placed(pts, T, 0.9 * lat))  # a 0.84 m jump is not drift: the points miss the model
    assert np.array_equal(off2, off) and lc.stats.frames_accepted == 3
    assert lc.stats.frames_rejected + lc.stats.frames_weak == 1


@pytest.mark.parametrize("kw", [{"gate_m": 0.0}, {"max_range_m": float("nan")}, {"window": 0},
                                {"min_range_m": 7.0}])
def test_bad_parameters_are_refused(kw):
    with pytest.raises(BadInput):
        LateralCorrectionParams(**kw)


def _drift_log(path, tunnel, rig, lateral_rate: float, with_depth: bool = True):
    """A drone flying 1 m/s along italy-real at y = 0.7, z = 1.8; its odometry drifts sideways at
    ``lateral_rate`` m per m; depth 10 Hz from the true pose, triggers 5 Hz."""
    n = 200 * 12
    st = np.arange(1, n + 1, dtype=np.int64) * (NS // 200)
    x = 5.0 + st / NS
    p_true = np.column_stack([x, np.full(n, 0.7), np.full(n, 1.8)])
    p_est = p_true.copy()
    p_est[:, 1] += lateral_rate * (x - x[0])

    def depth(w, i, stamp):
        if with_depth:
            w.write(M.PointCloud(stamp, _depth_frame(tunnel, p_true[i], rig, step=1)[0]))

    write_level_flight(path, rig, p_true, p_est, depth)


def test_replay_with_lateral_correction_follows_the_true_track(tmp_path, tunnel):
    rig = load_rig("paper")
    p = tmp_path / "drift.mcap"
    _drift_log(p, tunnel, rig, 0.03)  # 0.33 m sideways after 11 m
    r = replay(p, ReplayOptions(tunnel="italy-real", z_correction="off", lateral_correction="model", shadow=False))
    lc = r.summary["lateral_correction"]
    assert lc["mode"] == "model" and lc["frames_accepted"] > 90
    assert abs(lc["lateral_error_before_m"]["final"]) > 0.3
    assert abs(lc["lateral_error_after_m"]["final"]) < 0.02
    assert lc["lateral_error_after_m"]["rms"] < 0.1 * lc["lateral_error_before_m"]["rms"]
    # captures and the map use the corrected poses
    cap = r.captures[-1]
    assert abs(cap.T_map_from_optical[1, 3] - cap.T_map_from_optical_true[1, 3]) < 0.03
    # off by default: the summary says so and the poses are the logged ones
    r0 = replay(p, ReplayOptions(tunnel="italy-real", z_correction="off", shadow=False))
    assert r0.summary["lateral_correction"] is None
    assert np.array_equal(r0.poses.corrected_position, r0.poses.raw_position)


def test_lateral_correction_without_depth_is_a_clear_error(tmp_path, tunnel):
    rig = load_rig("paper")
    p = tmp_path / "nodepth.mcap"
    _drift_log(p, tunnel, rig, 0.0, with_depth=False)
    with pytest.raises(LogError, match="lateral-correction model needs /depth/points"):
        replay(p, ReplayOptions(tunnel="italy-real", lateral_correction="model", shadow=False))
    with pytest.raises(BadInput, match="--lateral-correction"):
        ReplayOptions(lateral_correction="icp")  # type: ignore[arg-type]


def test_cli_replay_with_lateral_correction(tmp_path, tunnel):
    import json

    from typer.testing import CliRunner

    from tunnelreport.cli import app

    p = tmp_path / "drift.mcap"
    _drift_log(p, tunnel, load_rig("paper"), 0.02)
    res = CliRunner().invoke(app, ["replay", str(p), "-o", str(tmp_path / "o"), "--tunnel", "italy-real",
                                   "--lateral-correction", "model", "--no-shadow", "--json"])
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout[res.stdout.index("{"):])
    assert s["lateral_correction"]["mode"] == "model"
    assert abs(s["lateral_correction"]["lateral_error_after_m"]["final"]) < 0.02
    # no tunnel model (the log carries none): exit 2 naming what is missing, nothing written
    res = CliRunner().invoke(app, ["replay", str(p), "-o", str(tmp_path / "o2"), "--lateral-correction", "model",
                                   "--no-shadow"])
    assert res.exception is not None and res.exception.exit_code == 2 and "tunnel model" in str(res.exception)
    assert not (tmp_path / "o2" / "summary.json").exists()
    res = CliRunner().invoke(app, ["replay", str(p), "-o", str(tmp_path / "o3"), "--lateral-correction", "icp"])
    assert res.exception is not None and res.exception.exit_code == 2
    assert "--lateral-correction" in str(res.exception)
