"""Short closed loops: the inspection planner approaches the wall of a straight tunnel; the oracle's
coverage path keeps its standoff and is flown without collision."""

from __future__ import annotations

import numpy as np
import pytest

from tunnelreport.geometry.tunnel import Tunnel
from tunnelreport.sim.closed_loop import run_flight
from tunnelreport.sim.world import SimConfig, build_world

STRAIGHT = """
name = "straight-test"
description = "straight 7 x 9 m horseshoe, 60 m"
seed = 1

[profile]
kind = "horseshoe"
width_m = 7.0
height_m = 9.0

[[centreline]]
kind = "straight"
length_m = 60.0

[mesh]
ds_m = 0.5
du_m = 0.15
"""


class _Null:
    def write_window(self, w) -> None:
        pass


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    p = tmp_path_factory.mktemp("tunnel") / "straight.toml"
    p.write_text(STRAIGHT)
    return str(p)


def _fly(tunnel: str, planner: str, d_sensed: float, duration: float):
    from tunnelreport.evaluate.runner import _load_planners

    _load_planners()
    cfg = SimConfig(tunnel=tunnel, planner=planner, d_sensed_m=d_sensed, duration_s=duration, images=False, seed=0)
    w = build_world(cfg)
    return w, run_flight(cfg, w, _Null())


def test_inspection_planner_approaches_the_wall(straight):
    # with map matching (the default) it comes within 2 m at about 20 s; without, within 8 s, to 0.87 m: inside
    # the 1 m collision radius, on an estimate that had drifted
    w, r = _fly(straight, "ours", 2.5, 22.0)
    _, y, _ = w.tunnel.local_coordinates(r.true_positions)
    wall_dist = 3.5 - np.abs(y)  # take-off on the centreline: 3.5 m from both walls
    assert r.collisions == 0
    assert wall_dist[0] == pytest.approx(3.5, abs=0.05)
    assert wall_dist.min() < 2.0  # within d_sensed = 2.5 m of a wall, with margin
    assert sum(n for _, n in r.sensed_series) > 0


def test_oracle_passes_sit_at_the_standoff():
    from tunnelreport.planner.oracle import pass_positions

    t = Tunnel.from_preset("rome-sim")
    for d in (1.5, 2.5, 3.5):
        pos = pass_positions(t, d)
        walls = pos[pos[:, 1] < 5.5]  # below the spring line: vertical walls at y = +-3.5
        np.testing.assert_allclose(3.5 - np.abs(walls[:, 0]), 0.75 * d, atol=1e-9)
        arch = pos[pos[:, 1] > 5.5 + 1e-6]
        np.testing.assert_allclose(3.5 - np.hypot(arch[:, 0], arch[:, 1] - 5.5), 0.75 * d, atol=5e-3)  # polyline arch
        assert pos[:, 1].min() >= 1.0 - 1e-9
        assert np.all(np.diff(pos[:, 0]) >= -1e-9)  # right wall -> crown -> left wall


def test_oracle_flies_its_path_without_collision(straight):
    w, r = _fly(straight, "oracle", 1.5, 12.0)
    assert r.collisions == 0
    _, y, z = w.tunnel.local_coordinates(r.true_positions[-100:])
    # first pass: along the right wall at 0.75 * 1.5 m, 1 m above the floor
    assert np.all(np.abs((3.5 - np.abs(y)) - 1.125) < 0.35)
    assert sum(n for _, n in r.sensed_series) > 0



def test_goal_return_reaches_the_goal_and_comes_back(straight):
    """The real test's mission, shortened: a goal 8 m ahead, then back to take-off; the flight ends 2 s after
    the planner reports it complete, well before the cap."""
    from tunnelreport.evaluate.runner import _load_planners
    from tunnelreport.planner.base import Limits

    _load_planners()
    cfg = SimConfig(tunnel=straight, planner="ours", mission="goal-return", goal_distance_m=8.0, d_sensed_m=2.5,
                    duration_s=300.0, images=False, seed=0,
                    limits=Limits(v_max_m_s=1.0, max_height_m=5.0, collision_radius_m=1.0, safety_distance_m=1.0))
    w = build_world(cfg)
    r = run_flight(cfg, w, _Null())
    s, _, _ = w.tunnel.local_coordinates(r.true_positions)
    assert r.collisions == 0
    assert [e.kind for e in r.events] == ["mission-complete"]
    assert r.duration_s < 300.0
    assert s.max() >= s[0] + 8.0 - 1.5  # within 1.5 m of the goal (the planner's switching radius)
    assert abs(s[-1] - s[0]) < 1.5  # back at take-off


def test_a_face_across_the_tunnel_does_not_turn_the_axis_round():
    """rome-sim, ours at 1.5 m, seed 10: the first wall check after take-off (2 m inside the portal) saw faces
    across the tunnel and took their axis (88.6 deg off, then reversed), which reversed the geofence; the
    vehicle flew out of the portal at 16 s. detect_walls now keeps the axis for such estimates."""
    from tunnelreport.evaluate.runner import _load_planners

    _load_planners()
    cfg = SimConfig(planner="ours", d_sensed_m=1.5, duration_s=25.0, images=False, seed=10)
    w = build_world(cfg)
    r = run_flight(cfg, w, _Null())
    s, _, _ = w.tunnel.local_coordinates(r.true_positions)
    assert r.collisions == 0 and r.duration_s == pytest.approx(25.0)
    assert s.min() > 0.9  # the geofence: take-off at s = 2 m, nodes at most 1 m behind it
    assert r.stats["axis_rejects"] >= 1
    ax = w.planner.axis
    assert ax[0] > 0.99  # still along the tunnel (rome-sim starts along +x), not reversed
