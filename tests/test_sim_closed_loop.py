"""The closed loop end to end: wall following in a straight tunnel, determinism, collisions."""

import json
import math

import numpy as np
import pytest

from tunnelreport.planner.base import Limits
from tunnelreport.sim.closed_loop import run_flight
from tunnelreport.sim.world import SimConfig, build_world


class ListSink:
    def __init__(self):
        self.windows = []

    def write_window(self, w):
        self.windows.append(w)


@pytest.fixture(scope="module")
def flight():
    cfg = SimConfig(tunnel="rome-sim", duration_s=40.0, images=False, d_sensed_m=1.5, seed=3)
    world = build_world(cfg)
    sink = ListSink()
    return cfg, world, sink, run_flight(cfg, world, sink)


def test_wall_following_holds_table4_distance_and_height(flight):
    cfg, world, _, res = flight
    assert res.collisions == 0
    s, y, z = world.tunnel.local_coordinates(res.true_positions)
    settled = slice(int(20 * cfg.mpc_rate_hz), None)  # after climbing and approaching the wall
    dist_to_right_wall = 3.5 + y[settled]
    # Table 4, scenario I: 1.12 m from the wall at 5.0 m; the estimate drifts, so allow 0.3 m
    assert np.median(dist_to_right_wall) == pytest.approx(1.12, abs=0.3)
    assert np.median(z[settled]) == pytest.approx(5.0, abs=0.3)
    assert s[-1] - s[0] > 20.0  # it makes progress along the tunnel


def test_limits_hold_over_the_flight(flight):
    cfg, _, sink, _ = flight
    gt = np.vstack([w.gt_lin for w in sink.windows])  # body-frame velocity
    speed = np.linalg.norm(gt, axis=1)
    assert speed.max() <= cfg.limits.v_max_m_s * 1.05
    cmds = np.vstack([w.cmds for w in sink.windows])
    assert np.abs(cmds[:, 2]).max() <= cfg.limits.yaw_rate_max_rad_s + 1e-9


def test_messages_are_time_ordered_per_window(flight):
    _, _, sink, _ = flight
    t = np.concatenate([w.odom_stamps for w in sink.windows])
    assert np.all(np.diff(t) > 0)
    assert len(t) == pytest.approx(40.0 * 200, abs=2)
    r = np.concatenate([w.range_stamps for w in sink.windows])
    assert len(r) == pytest.approx(40.0 * 50, abs=2)


def test_same_seed_same_flight():
    cfg = SimConfig(duration_s=4.0, images=False, seed=11)
    a = run_flight(cfg, build_world(cfg), ListSink())
    b = run_flight(cfg, build_world(cfg), ListSink())
    np.testing.assert_array_equal(a.true_positions, b.true_positions)
    np.testing.assert_array_equal(a.est_positions, b.est_positions)
    assert json.dumps(a.topics) == json.dumps(b.topics)


def test_flying_into_the_wall_is_a_collision_event():
    """A carrot beyond the lining must end in a logged collision, never a pass through the wall."""
    from tunnelreport.planner.base import Setpoint

    class IntoTheWall:
        name = "into-the-wall"

        def plan(self, inp):
            return Setpoint(np.array([inp.position[0], -10.0, 3.0]), yaw=0.0)

    cfg = SimConfig(duration_s=20.0, images=False, limits=Limits(v_max_m_s=2.0))
    world = build_world(cfg)
    world.planner = IntoTheWall()
    res = run_flight(cfg, world, ListSink())
    assert res.collisions == 1
    assert res.events[0].kind == "collision"
    assert res.duration_s < 20.0
    s, y, z = world.tunnel.local_coordinates(res.true_positions[-1:])
    assert y[0] > -3.5  # stopped at the lining, not beyond it
    assert math.isfinite(res.path_length_m)


def test_online_range_z_correction_reduces_z_error():
    """A strong z bias (2 cm per m flown) over the flat floor of rome-sim: the rangefinder correction
    brings the onboard height back to within a few cm of the truth."""
    import dataclasses

    from tunnelreport.sim.run import flight_metrics
    from tunnelreport.sim.sensors import OdometryDrift

    cfg = SimConfig(duration_s=30.0, images=False, seed=4, z_correction="range",
                    drift=dataclasses.replace(OdometryDrift(), z_bias_sigma_m_per_m=0.0))
    world = build_world(cfg)
    world_drift = dataclasses.replace(cfg.drift, z_bias_sigma_m_per_m=0.02)
    cfg = dataclasses.replace(cfg, drift=world_drift)
    res = run_flight(cfg, world, ListSink())
    z = flight_metrics(cfg, world, res)["z_error_m"]
    assert z["raw_rms"] > 0.05  # the bias is there
    assert z["corrected_rms"] < 0.5 * z["raw_rms"]
    assert abs(z["corrected_final"]) < 0.06
