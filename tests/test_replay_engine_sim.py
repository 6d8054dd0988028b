"""Replaying a simulated log rebuilds the simulation's onboard map and coverage exactly; the shadow runs;
z correction from the rangefinder reduces the z error of a drifting flight."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tunnelreport.config import to_dict
from tunnelreport.errors import BadInput
from tunnelreport.mapping.voxel_map import maps_equal, to_arrays
from tunnelreport.replay.engine import ReplayOptions, replay
from tunnelreport.sim.sensors import OdometryDrift
from tunnelreport.sim.world import SimConfig, build_world


def simulate_with_world(cfg: SimConfig, out):
    """simulate_to_log, keeping the world (its onboard map) and the flight result."""
    from tunnelreport.replay.writer import FlightLogWriter
    from tunnelreport.sim.closed_loop import run_flight
    from tunnelreport.sim.logsink import LogSink

    world = build_world(cfg)
    meta = {"tunnel": cfg.tunnel, "seed": str(cfg.seed), "planner": cfg.planner, "mission": cfg.mission,
            "d_sensed_m": str(cfg.d_sensed_m), "config": json.dumps(to_dict(cfg), sort_keys=True),
            "source": "simulation"}
    with FlightLogWriter(out, meta) as w:
        w.add_attachment("tunnel_spec.json", json.dumps(to_dict(world.tunnel.spec)).encode(), "application/json")
        res = run_flight(cfg, world, LogSink(w, world.rig.rangefinder))
    return world, res


# The default VIO output jitter stays on: the onboard stack maps with exactly the attitude it logs, so
# the replay must rebuild its map bit for bit. A strong z bias (3 cm per m flown) so that the same log
# shows the z correction.
# The simulator's defaults, online range z correction included: the replay (z correction "auto" = as
# recorded in the log) must rebuild its map bit for bit.
EXACT = SimConfig(duration_s=8.0, images=False, drift=OdometryDrift(z_bias_sigma_m_per_m=0.03))


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory):
    p = tmp_path_factory.mktemp("sim") / "exact.mcap"
    world, res = simulate_with_world(EXACT, p)
    return p, world, res


def test_replay_reproduces_the_onboard_map_and_coverage(sim_log):
    p, world, res = sim_log
    r = replay(p, ReplayOptions())
    assert maps_equal(r.map, world.onboard_map)
    # the coverage marks: same triggers, same newly sensed voxels per trigger
    assert [t for t, _ in r.sensed_series] == [t for t, _ in res.sensed_series]
    assert [n for _, n in r.sensed_series] == [n for _, n in res.sensed_series]
    a = to_arrays(world.onboard_map)
    occ = (a["state"] == 2) & (a["surface_class"] != 1)
    assert r.summary["voxels_sensed"] == int((occ & (a["min_dist_m"] <= EXACT.d_sensed_m)).sum()) > 0
    # the per-voxel table's distances are the map's (mm rounding), camera of the best view the map's
    cov = r.coverage
    seen = np.isfinite(cov["min_dist_m"])
    np.testing.assert_allclose(cov["min_dist_m"][seen], cov["map_min_dist_m"][seen], atol=5.1e-4)
    assert r.summary["triggers"] == len(res.trigger_stamps)
    # the poses the replay used at the triggers are the simulator's estimates
    i = np.searchsorted(r.poses.stamp_ns, res.trigger_stamps[-1])
    if i < len(r.poses.stamp_ns) and r.poses.stamp_ns[i] == res.trigger_stamps[-1]:
        np.testing.assert_allclose(r.poses.raw_position[i], res.trigger_p_raw[-1], atol=1e-12)  # the odometry's
        # the reported pose table samples the z offset as odometry arrives (not at the exact stamp): the map,
        # checked above, is exact; the table's corrected z is within a millimetre
        np.testing.assert_allclose(r.poses.corrected_position[i], res.trigger_T_est[-1][:3, 3], atol=1e-3)
    # chainage of the seen voxels lies along the flown section
    s = cov["chainage_m"][seen]
    assert np.isfinite(s).all() and s.min() > 0 and s.max() < world.tunnel.length
    assert set(np.unique(cov["surface_class"])) <= {0, 1, 2, 3}


def test_ground_truth_is_decoded_only_at_the_pose_table_rate(sim_log):
    """Without images, ground truth only fills the pose table: the reader decodes one message per table
    period, and the table's true poses are the logged ones at its stamps."""
    from tunnelreport.replay import contract as C
    from tunnelreport.replay.reader import open_log

    p, _, _ = sim_log
    r = replay(p, ReplayOptions(shadow=False))
    with open_log(p) as log:
        gt = {x.stamp_ns: x.position for _, x in log.messages([C.GROUND_TRUTH_ODOMETRY])}
    n_gt = len(gt)
    assert r.summary["input"]["thinned"] >= n_gt // 2  # 200 Hz ground truth, 50 Hz table
    ok = np.isfinite(r.poses.true_position[:, 0])
    assert ok.mean() > 0.99
    want = np.array([gt[int(t)] for t in r.poses.stamp_ns[ok]])
    np.testing.assert_array_equal(r.poses.true_position[ok], want)


def test_shadow_planner_and_mpc(sim_log):
    p, _, _ = sim_log
    r = replay(p, ReplayOptions(shadow_planner_every_s=1.0, shadow_mpc_every_s=2.0, shadow_mpc_window_s=1.5))
    pl = r.shadow["planner"]
    assert pl["error"] is None and pl["n"] >= 4
    assert all("goal_distance_m" in d for d in pl["decisions"])
    mpc = r.shadow["mpc"]
    assert mpc["error"] is None and mpc["matched"] > 20
    # the same MPC on nearly the same inputs (logged velocity noise): commands agree closely
    assert max(mpc["command_rms_diff"].values()) < 0.1
    assert "planner" in r.summary["shadow"] and "decisions" not in r.summary["shadow"]["planner"]


def test_shadow_at_every_decision_reproduces_the_logged_goals(sim_log):
    """Re-run at every logged decision, with the inputs the simulator gave its planner (the depth returns since
    its last call, no far-clip points), the wall follower keeps the onboard planner's state: every shadow goal
    is the logged one. (At a sparse period it diverges after its first turn: docs/metrics.md.)"""
    p, _, _ = sim_log
    r = replay(p, ReplayOptions(shadow_planner_every_s=0.0, shadow_mpc_window_s=0.0))
    pl = r.shadow["planner"]
    assert pl["error"] is None and pl["n"] >= 70  # every logged decision: 10 Hz over the 8 s flight
    d = np.array([x["goal_distance_m"] for x in pl["decisions"]])
    yaw = np.array([x["shadow_yaw"] - x["logged_yaw"] for x in pl["decisions"]])
    assert d.max() < 1e-6 and np.abs(yaw).max() < 1e-9
    with pytest.raises(BadInput, match="shadow-every"):
        ReplayOptions(shadow_planner_every_s=-1.0)


def test_range_z_correction_reduces_drift(sim_log):
    p, _, _ = sim_log
    r = replay(p, ReplayOptions(z_correction="range", shadow=False))
    z = r.summary["z_correction"]
    before, after = z["z_error_before_m"], z["z_error_after_m"]
    assert abs(before["final"]) > 0.05  # the flight drifted
    assert abs(after["final"]) < 0.5 * abs(before["final"])
    assert after["rms"] < before["rms"]
    zc = r.poses.corrected_position[:, 2] - r.poses.raw_position[:, 2]
    assert np.ptp(zc) > 0.02  # the correction was applied to the poses the replay used


def test_replay_reproduces_a_map_matched_flight_and_its_shadow(tmp_path):
    """Online map matching (x, y against the onboard map): the replay recomputes the same corrections from the
    logged clouds (map_matching "auto" = as recorded) and so the same map, bit for bit; the planner and MPC
    shadow run on the corrected poses. Ours at 1.5 m hugs a wall, so the matcher works from the start."""
    import dataclasses

    cfg = dataclasses.replace(EXACT, planner="ours", d_sensed_m=1.5, duration_s=10.0, map_matching="on")
    p = tmp_path / "mm.mcap"
    world, res = simulate_with_world(cfg, p)
    st = res.stats["map_matching"]
    assert st["updates"] > 20 and (st["x_m"], st["y_m"]) != (0.0, 0.0)
    r = replay(p, ReplayOptions(shadow_planner_every_s=2.0, shadow_mpc_every_s=4.0, shadow_mpc_window_s=1.5))
    assert maps_equal(r.map, world.onboard_map)
    assert [n for _, n in r.sensed_series] == [n for _, n in res.sensed_series]
    mm = r.summary["map_matching"]
    assert mm["updates"] == st["updates"] and mm["skipped"] == st["skipped"]
    assert mm["x_m"] == round(st["x_m"], 4) and mm["y_m"] == round(st["y_m"], 4)
    # the MPC shadow starts from the corrected state: commands agree as closely as without matching
    assert r.shadow["mpc"]["error"] is None and max(r.shadow["mpc"]["command_rms_diff"].values()) < 0.1
    assert r.shadow["planner"]["error"] is None and r.shadow["planner"]["n"] >= 3
    # replaying without matching gives another map: the option matters
    r_off = replay(p, ReplayOptions(map_matching="off", shadow=False))
    assert r_off.summary["map_matching"] is None and not maps_equal(r_off.map, world.onboard_map)


def test_odometry_batches_replay_as_messages_one_by_one(sim_log, monkeypatch):
    """The engine's batched odometry path (the reader's OdometryBatch per chunk) gives the replay of
    odometry messages handled one at a time: the same map, coverage, pose table and shadow decisions."""
    from tunnelreport.replay import reader

    p, world, _ = sim_log
    a = replay(p, ReplayOptions())
    plain = reader.FlightLog.messages

    def one_by_one(self, *args, odometry_batches=False, **kw):
        return plain(self, *args, **kw)

    monkeypatch.setattr(reader.FlightLog, "messages", one_by_one)
    b = replay(p, ReplayOptions())
    assert maps_equal(a.map, b.map) and maps_equal(b.map, world.onboard_map)
    assert a.sensed_series == b.sensed_series
    for k in a.coverage:
        np.testing.assert_array_equal(a.coverage[k], b.coverage[k], err_msg=k)
    for k in ("stamp_ns", "raw_position", "raw_quat_xyzw", "corrected_position", "corrected_quat_xyzw",
              "true_position"):
        np.testing.assert_array_equal(getattr(a.poses, k), getattr(b.poses, k), err_msg=k)
    assert a.summary["path_length_m"] == b.summary["path_length_m"]
    da, db = a.shadow["planner"]["decisions"], b.shadow["planner"]["decisions"]
    assert [d["stamp_ns"] for d in da] == [d["stamp_ns"] for d in db] and len(da) > 0
    assert [d["shadow_goal"] for d in da] == [d["shadow_goal"] for d in db]
    assert a.shadow["mpc"]["command_rms_diff"] == b.shadow["mpc"]["command_rms_diff"]


@settings(max_examples=80, deadline=None)
@given(st.lists(st.integers(-50, 400), max_size=40), st.lists(st.integers(0, 40), max_size=4),
       st.integers(1, 30))
def test_vectorised_thinning_and_pose_acceptance_answer_as_one_by_one(ts, cuts, period):
    """_FirstPerPeriod.mask over successive arrays answers as successive calls; PoseBuffer.accepted says
    which stamps successive adds take (duplicates and late ones refused)."""
    from tunnelreport.replay.engine import PoseBuffer, _FirstPerPeriod

    t = np.array(ts, np.int64)
    one, many = _FirstPerPeriod(period), _FirstPerPeriod(period)
    want = [one(int(x)) for x in ts]
    edges = sorted({0, len(ts), *[min(c, len(ts)) for c in cuts]})
    got = np.concatenate([many.mask(t[a:b]) for a, b in zip(edges[:-1], edges[1:], strict=True)] or [[]])
    assert got.tolist() == want
    a, b = PoseBuffer(), PoseBuffer()
    z = np.zeros(3)
    want = [a.add(int(x), z, z) for x in ts]
    acc = b.accepted(t)
    b.add_many(t[acc], np.zeros((int(acc.sum()), 3)), np.zeros((int(acc.sum()), 4)))
    assert acc.tolist() == want and b.t == a.t
