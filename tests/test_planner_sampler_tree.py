"""Guided sampler (Eq. 8 update and reset) and the RRT* tree (re-rooting keeps the subtree and costs)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tunnelreport.planner.inspection import GuidedSampler, InspectionParams, InspectionPlanner, Tree
from tunnelreport.rig import load_rig


def test_eq8_accumulates_and_normalises():
    p = InspectionParams(n_bins=5, P_thr=500.0, p_update=1.0, uniform_mix=0.0)
    s = GuidedSampler(p)
    assert np.allclose(s.probabilities(), 0.2)  # uniform before any gain
    for b, g in [(1, 10.0), (3, 30.0), (1, 20.0), (0, 0.0)]:
        s.update(b, g)
    # Eq. 8: w_i = (w_i + gamma_i) / sum_j (w_j + gamma_j) -> accumulated gains normalised
    assert np.allclose(s.probabilities(), [0.0, 0.5, 0.0, 0.5, 0.0])
    assert s.weights.tolist() == [0.0, 30.0, 0.0, 30.0, 0.0]
    # sampling follows the distribution: only bins 1 and 3, about half each
    rng = np.random.default_rng(3)
    bins = np.array([s.sample(rng)[1] for _ in range(2000)])
    assert set(np.unique(bins)) == {1, 3}
    assert abs((bins == 1).mean() - 0.5) < 0.05


def test_uniform_share_keeps_every_bin_alive():
    s = GuidedSampler(InspectionParams(n_bins=4, uniform_mix=0.2))
    s.update(1, 40.0)  # Eq. 8 alone would give bin 1 all the probability
    assert np.allclose(s.probabilities(), [0.05, 0.85, 0.05, 0.05])
    rng = np.random.default_rng(1)
    bins = np.array([s.sample(rng)[1] for _ in range(4000)])
    assert abs((bins == 1).mean() - 0.85) < 0.03 and set(np.unique(bins)) == {0, 1, 2, 3}


def test_eq8_p_update_weights_the_gain():
    s = GuidedSampler(InspectionParams(n_bins=4, p_update=0.5))
    s.update(2, 10.0)
    assert s.weights[2] == pytest.approx(5.0)


def test_reset_to_uniform_when_a_bin_passes_P_thr():
    s = GuidedSampler(InspectionParams(n_bins=4, P_thr=500.0, uniform_mix=0.0))
    s.update(0, 499.0)
    assert s.guided and s.resets == 0 and s.probabilities()[0] == 1.0
    s.update(0, 2.0)  # 501 > P_thr
    assert s.resets == 1 and not s.guided
    assert np.allclose(s.weights, 0.0) and np.allclose(s.probabilities(), 0.25)


def test_samples_stay_in_the_volume():
    s = GuidedSampler(InspectionParams(n_bins=50, sample_ahead_m=6, sample_behind_m=6))
    yaw = 0.7
    axis = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    s.set_volume(np.array([10.0, 5.0, 2.0]), axis, -2.0, 3.0, 1.0, 4.0)
    rng = np.random.default_rng(0)
    left = np.array([-axis[1], axis[0], 0.0])
    for _ in range(500):
        x, b = s.sample(rng)
        rel = x - np.array([10.0, 5.0, 2.0])
        lat = rel @ left
        assert -2.0 - 1e-9 <= lat <= 3.0 + 1e-9 and 1.0 <= x[2] <= 4.0 and -6 - 1e-9 <= rel @ axis <= 6 + 1e-9
        assert b == min(49, int((lat + 2.0) / 5.0 * 50))


def _tree_planner():
    pl = InspectionPlanner(load_rig())
    tr = pl.tree
    # root 0 at the origin; chain 0 -> 1 -> 2, 1 -> 3, and 0 -> 4
    pts = {0: (0, 0, 2), 1: (2, 0, 2), 2: (4, 0, 2), 3: (2, 2, 2), 4: (-2, 0, 2)}
    par = {0: -1, 1: 0, 2: 1, 3: 1, 4: 0}
    for i in range(5):
        p = np.array(pts[i], float)
        seg = 0.0 if par[i] < 0 else float(np.linalg.norm(p - np.array(pts[par[i]], float)))
        tr.add(p, 0.0, par[i], float(10 * i), seg, 0)
    return pl


def _edges(tr: Tree) -> set[tuple[tuple, tuple]]:
    return {(tuple(tr.pos[tr.parent[i]]), tuple(tr.pos[i])) for i in range(tr.n) if tr.parent[i] >= 0}


def test_reroot_keeps_the_subtree_and_costs():
    pl = _tree_planner()
    tr = pl.tree
    before = _edges(tr)
    pl._reroot(1)
    assert tr.n == 5 and tuple(tr.pos[0]) == (2.0, 0.0, 2.0) and tr.parent[0] == -1
    after = _edges(tr)
    # the old root's edge is reversed, every other edge is kept
    assert after == (before - {((0.0, 0.0, 2.0), (2.0, 0.0, 2.0))}) | {((2.0, 0.0, 2.0), (0.0, 0.0, 2.0))}
    # costs-to-come are path lengths from the new root
    want = {(2.0, 0.0, 2.0): 0.0, (4.0, 0.0, 2.0): 2.0, (2.0, 2.0, 2.0): 2.0, (0.0, 0.0, 2.0): 2.0,
            (-2.0, 0.0, 2.0): 4.0}
    for i in range(tr.n):
        assert tr.cost_to_come[i] == pytest.approx(want[tuple(tr.pos[i])])
    # gains of the kept nodes are kept; the new root and the old root carry none
    g = {tuple(tr.pos[i]): tr.gain[i] for i in range(tr.n)}
    assert g[(4.0, 0.0, 2.0)] == 20.0 and g[(2.0, 2.0, 2.0)] == 30.0 and g[(-2.0, 0.0, 2.0)] == 40.0
    assert g[(2.0, 0.0, 2.0)] == 0.0 and g[(0.0, 0.0, 2.0)] == 0.0


def test_keep_drops_whole_subtrees():
    pl = _tree_planner()
    tr = pl.tree
    mask = np.ones(tr.n, bool)
    mask[1] = False  # node 1 and its children 2 and 3 go
    tr.keep(mask)
    assert tr.n == 2 and {tuple(tr.pos[i]) for i in range(2)} == {(0.0, 0.0, 2.0), (-2.0, 0.0, 2.0)}
    assert tr.parent[1] == 0


def test_next_best_is_the_root_child_of_the_best_branch():
    pl = _tree_planner()
    # Eq. 3 and 7 summed along branches: node i has gain 10 i and a 2 m segment
    acc = pl.branch_values()
    assert acc[1:].tolist() == [8.0, 26.0, 36.0, 38.0]
    assert pl._next_best() == 4  # 0 -> 4 (38) beats 0 -> 1 -> 3 (36)
    pl.tree.gain[4] = 0.0
    assert pl._next_best() == 1  # now the best node is 3, whose root child is 1


def test_reconstruction_value_is_gain_over_time_from_the_root():
    from tunnelreport.planner.base import Limits
    from tunnelreport.planner.reconstruction import ReconstructionPlanner

    pl = ReconstructionPlanner(load_rig(), limits=Limits(v_max_m_s=2.0))
    tr = pl.tree
    tr.add(np.array([0.0, 0.0, 2.0]), 0.0, -1, 0.0, 0.0, 0)
    tr.add(np.array([2.0, 0.0, 2.0]), 0.0, 0, 10.0, 2.0, 0)  # 1 s at v_max
    tr.add(np.array([6.0, 0.0, 2.0]), 0.0, 1, 30.0, 4.0, 0)  # 2 s more
    tr.add(np.array([-1.0, 0.0, 2.0]), 0.0, 0, 6.0, 1.0, 0)  # 0.5 s
    v = pl.branch_values()
    # MA3P GlobalNormalizedGain: sum G / sum T along the branch
    assert v.tolist() == [0.0, 10.0, 40.0 / 3.0, 12.0]
    assert pl._next_best() == 1  # node 2 (13.3) is best; its root child is 1


def _bare_planner(**kw):
    import dataclasses

    pl = InspectionPlanner(load_rig(), dataclasses.replace(InspectionParams(), **kw))
    pl._free = lambda vmap, a, b: True  # tree logic only: free space everywhere
    return pl


def _consistent(tr: Tree) -> bool:
    """A tree rooted at 0: every node reaches the root, and cost = parent's cost + segment length."""
    for i in range(1, tr.n):
        seen, k = set(), i
        while k != 0:
            if k in seen or k < 0:
                return False
            seen.add(k)
            k = int(tr.parent[k])
        par = int(tr.parent[i])
        seg = float(np.linalg.norm(tr.pos[i] - tr.pos[par]))
        if abs(tr.seg_len[i] - seg) > 1e-9 or abs(tr.cost_to_come[i] - tr.cost_to_come[par] - seg) > 1e-9:
            return False
    return True


def test_rewire_from_root_cuts_the_branch_that_retraces_the_route():
    pl = _bare_planner(rewire_radius_m=4.0)
    tr = pl.tree
    # after re-rootings the node 1 m from the root hangs at the end of the route flown: 0 -> A -> B -> C
    for p, par in [((0, 0, 2), -1), ((3, 0, 2), 0), ((3, 3, 2), 1), ((0, 1, 2), 2)]:
        q = np.array(p, float)
        seg = 0.0 if par < 0 else float(np.linalg.norm(q - tr.pos[par]))
        tr.add(q, 0.0, par, 5.0, seg, 0)
    assert tr.cost_to_come[3] == pytest.approx(6.0 + math.sqrt(13.0))
    changed = pl._rewire_from_root(None, max_checks=100)
    assert changed >= 2
    assert tr.parent[3] == 0 and tr.cost_to_come[3] == pytest.approx(1.0)
    assert tr.parent[2] == 3 and tr.cost_to_come[2] == pytest.approx(1.0 + math.sqrt(13.0))  # root: 4.24 m > radius
    assert _consistent(tr)


def test_rewire_from_root_keeps_a_tree_and_never_raises_a_cost():
    rng = np.random.default_rng(7)
    for _ in range(20):
        pl = _bare_planner(rewire_radius_m=3.0)
        tr = pl.tree
        tr.add(np.array([0.0, 0.0, 2.0]), 0.0, -1, 0.0, 0.0, 0)
        for _ in range(60):  # a random tree: each node hangs on a random earlier node
            par = int(rng.integers(tr.n))
            q = tr.pos[par] + rng.normal(0, 1.5, 3)
            tr.add(q, 0.0, par, 1.0, float(np.linalg.norm(q - tr.pos[par])), 0)
        before = tr.cost_to_come[: tr.n].copy()
        pl._rewire_from_root(None, max_checks=10_000)
        assert _consistent(tr)
        assert np.all(tr.cost_to_come[: tr.n] <= before + 1e-9)
        # no node within the radius of another offers a cheaper way in than its parent (one full pass)
        pos, c = tr.pos[: tr.n], tr.cost_to_come[: tr.n]
        d = np.linalg.norm(pos[:, None] - pos[None], axis=2)
        assert np.all((d > 3.0) | (c[:, None] + d >= c[None] - 1e-6) | (np.arange(tr.n)[None] == 0))


class _TableGain:
    """Gain by end point: a dict from position tuple to gain; counts calls."""

    def __init__(self, table):
        self.table, self.calls = table, 0

    def trajectory(self, vmap, a, b, yaw, n_points=2):
        self.calls += 1
        return self.table.get(tuple(np.round(b, 3)), 0.0)


def test_lazy_reevaluation_drops_a_stale_branch():
    pl = _bare_planner()
    tr = pl.tree
    tr.add(np.array([0.0, 0.0, 2.0]), 0.0, -1, 0.0, 0.0, 0)
    tr.add(np.array([2.0, 0.0, 2.0]), 0.0, 0, 100.0, 2.0, 0)  # promised 100 long ago; sensed since: 0
    tr.add(np.array([-2.0, 0.0, 2.0]), 0.0, 0, 30.0, 2.0, 0)  # still 30
    pl.gain = _TableGain({(2.0, 0.0, 2.0): 0.0, (-2.0, 0.0, 2.0): 30.0})
    pl.iteration = 5
    assert pl._next_best() == 1  # cached gains only: the stale branch wins
    assert pl._next_best(vmap=object()) == 2  # re-evaluated: node 1 is worth nothing now
    assert tr.gain[1] == 0.0 and tr.gain_iter[1] == 5 and tr.gain_iter[2] == 5
    calls = pl.gain.calls
    assert pl._next_best(vmap=object()) == 2 and pl.gain.calls == calls  # fresh gains are not re-evaluated


def test_geofence_rejects_samples_behind_take_off_and_beyond_the_section():
    pl = InspectionPlanner(load_rig(), InspectionParams(fence_behind_takeoff_m=1.0, fence_drift_per_sqrt_m=0.0,
                                                        fence_drift_scale=0.0), extent_m=20.0)
    pl._robot = np.array([5.0, 0.0, 2.0])
    pl._s_est = 3.0  # the vehicle has flown 3 m along the axis (+x) from take-off
    assert pl._in_fence(np.array([2.5, 0.0, 2.0]))  # 0.5 m ahead of take-off
    assert pl._in_fence(np.array([1.1, 3.0, 5.0]))  # 0.9 m behind: inside the 1 m margin
    assert not pl._in_fence(np.array([0.5, 0.0, 2.0]))  # 1.5 m behind take-off
    assert pl._in_fence(np.array([21.9, 0.0, 2.0])) and not pl._in_fence(np.array([22.5, 0.0, 2.0]))


def test_geofence_drift_allowance_pulls_the_take_off_end_in():
    pl = InspectionPlanner(load_rig(), InspectionParams(fence_behind_takeoff_m=1.0, fence_drift_per_sqrt_m=0.08,
                                                        fence_drift_scale=0.01), extent_m=20.0)
    pl._robot = np.array([5.0, 0.0, 2.0])
    pl._s_est = 3.0
    pl._flown = 100.0  # allowance 0.8 m + 1 % of the distance from take-off
    assert pl.fence_allowance(-1.0) == pytest.approx(0.81) and pl.fence_allowance(19.0) == pytest.approx(0.99)
    assert pl._in_fence(np.array([1.9, 0.0, 2.0]))  # 0.1 m behind take-off: -1 + 0.801 = -0.199 <= -0.1
    assert not pl._in_fence(np.array([1.7, 0.0, 2.0]))  # 0.3 m behind
    # the far end (inside the tunnel) keeps the section's extent: 19.9 m ahead is in, 20.1 m is out
    assert pl._in_fence(np.array([21.9, 0.0, 2.0])) and not pl._in_fence(np.array([22.1, 0.0, 2.0]))
    pl._flown = 0.0
    assert pl._in_fence(np.array([1.1, 0.0, 2.0]))  # at take-off nothing has drifted yet: 0.9 m behind is in
    pl._flown = 10000.0  # 8 m of allowance: capped at the take-off point itself
    assert pl._in_fence(np.array([2.05, 0.0, 2.0])) and not pl._in_fence(np.array([1.95, 0.0, 2.0]))


def test_visited_nodes_and_crumbs_carry_no_gain():
    pl = _bare_planner(min_gain=8.0, min_gain_per_d2=0.0)
    tr = pl.tree
    tr.add(np.array([0.0, 0.0, 2.0]), 0.0, -1, 0.0, 0.0, 0)
    tr.add(np.array([2.0, 0.0, 2.0]), 0.0, 0, 50.0, 2.0, 0)
    tr.add(np.array([0.0, 2.0, 2.0]), 0.0, 0, 50.0, 2.0, 0)
    tr.add(np.array([0.0, -2.0, 2.0]), 0.0, 0, 50.0, 2.0, 0)
    pl.gain = _TableGain({(2.0, 0.0, 2.0): 40.0, (0.0, 2.0, 2.0): 7.0, (0.0, -2.0, 2.0): 8.0})
    tr.visited[1] = True  # the vehicle stood there: what is left are voxels its real pose keeps missing
    pl.iteration = 3
    for i in (1, 2, 3):
        pl._evaluate(object(), i)
    assert tr.gain[1:4].tolist() == [0.0, 0.0, 8.0]  # visited; below min_gain; at the threshold
    pl._reroot(3)  # visited survives the re-indexing
    assert tr.visited[[i for i in range(tr.n) if tuple(tr.pos[i]) == (2.0, 0.0, 2.0)][0]]


def test_prune_keeps_the_frontier_and_its_branch():
    """Far nodes are pruned, except the strongest unvisited one at the leading edge (the frontier) and the
    branch leading to it; a stronger leftover far behind the farthest point flown goes."""
    pl = _bare_planner(prune_distance_m=10.0, frontier_keep=1, frontier_keep_gain=3.0, min_gain=8.0,
                       min_gain_per_d2=0.0, frontier_band_m=6.0)
    tr = pl.tree
    tr.add(np.array([0.0, 0.0, 2.0]), 0.0, -1, 0.0, 0.0, 0)  # 0: root, at the vehicle
    for x, par, g in [(8.0, 0, 10.0), (16.0, 1, 5.0), (24.0, 2, 200.0), (30.0, 3, 0.0),  # 1-4: a branch ahead
                      (-15.0, 0, 100.0), (-20.0, 0, 20.0),  # 5: strong but visited, 6: weak
                      (-12.0, 0, 500.0)]:  # 7: the strongest, but a leftover 12 m behind the leading edge
        tr.add(np.array([x, 0.0, 2.0]), 0.0, par, g, abs(x - tr.pos[par][0]), 0)
    tr.visited[5] = True  # the vehicle stood there: not a frontier
    pl._prune(np.array([0.0, 0.0, 2.0]))
    xs = sorted(float(v) for v in tr.pos[: tr.n, 0])
    assert xs == [0.0, 8.0, 16.0, 24.0]  # the 200-voxel node 24 m ahead and its branch; its child and the rest go
    pl2 = _bare_planner(prune_distance_m=10.0, frontier_keep=0)
    for p, par, g in [((0.0, 0.0, 2.0), -1, 0.0), ((24.0, 0.0, 2.0), 0, 200.0)]:
        pl2.tree.add(np.array(p), 0.0, par, g, 0.0, 0)
    pl2._prune(np.zeros(3))
    assert pl2.tree.n == 1  # frontier_keep = 0: the paper's receding horizon


def test_segments_keep_clear_of_unknown_space_beyond_the_clearing_sphere():
    """A depth frame carves a pyramid of free space towards a wall 8 m ahead; around it all is unknown. A segment
    down the pyramid's axis is free on its centreline, but near the apex unknown space (possibly a surface never
    seen) lies within unknown_clearance_m of it: blocked; far from the apex, or with the optimistic check, free."""
    from tunnelreport.mapping.voxel_map import MapParams, VoxelMap, integrate_cloud

    vmap = VoxelMap(MapParams(voxel_size_m=0.2))
    g = np.linspace(-1.5, 1.5, 31)
    yy, zz = np.meshgrid(g, g)
    wall = np.column_stack([np.full(yy.size, 8.0), yy.ravel(), zz.ravel()])
    for _ in range(3):
        integrate_cloud(vmap, wall, np.zeros(3), 10.0)
    for ru, near, far in ((0.6, False, True), (0.0, True, True)):
        pl = InspectionPlanner(load_rig(), InspectionParams(unknown_clearance_m=ru))
        pl._robot = np.array([-20.0, 0.0, 0.0])  # the clearing sphere is elsewhere
        # half-width of the free pyramid: 1.5 / 8 of the range (0.4 m at 2 m, 1.1 m at 6 m)
        assert pl._free(vmap, np.array([2.0, 0.0, 0.0]), np.array([3.0, 0.0, 0.0])) is near
        assert pl._free(vmap, np.array([5.5, 0.0, 0.0]), np.array([6.0, 0.0, 0.0])) is far


def test_planner_preset_loads_and_names_a_bad_key(tmp_path):
    from tunnelreport.errors import ConfigError
    from tunnelreport.planner.inspection import load_inspection_params

    assert load_inspection_params("ours") == InspectionParams()  # the preset is the documented default
    bad = tmp_path / "p.toml"
    bad.write_text("[inspection]\nP_thr = 300.0\nsamples_per_plan = 8\nmax_sampel_dist_m = 3.0\n")
    with pytest.raises(ConfigError, match="max_sampel_dist_m"):
        load_inspection_params(str(bad))
    good = tmp_path / "g.toml"
    good.write_text("[inspection]\nP_thr = 300.0\nsamples_per_plan = 8\n")
    p = load_inspection_params(str(good))
    assert p.P_thr == 300.0 and p.samples_per_plan == 8 and p.n_bins == 50


def test_backtrack_turns_back_when_nothing_is_ahead():
    """No branch with value and no node ahead (the far end of the section): rotate once, then turn back
    along the tunnel and advance to the farthest node the other way, instead of hovering for ever."""
    pl = _bare_planner()
    tr = pl.tree
    for p, par in [((10, 0, 2), -1), ((8, 0, 2), 0), ((6, 0, 2), 1), ((9, 1, 2), 0)]:
        q = np.array(p, float)
        tr.add(q, 0.0, par, 0.0, 0.0 if par < 0 else float(np.linalg.norm(q - tr.pos[par])), 0)
    here = np.array([10.0, 0.0, 2.0])
    pl._turned = 2 * math.pi  # the full turn without gain is done
    assert pl._backtrack(here, 0.0) is None and pl.explore_sign == -1.0 and pl.turnbacks == 1
    assert tuple(tr.pos[0]) == (10.0, 0.0, 2.0)  # nothing ahead: no re-rooting yet
    steps = 0
    while pl._backtrack(here, 0.0) is not None:  # a new turn in place
        steps += 1
    assert steps >= 10
    # then it advances towards -x: the root becomes the first node of the branch to (6, 0, 2)
    assert tuple(tr.pos[0]) == (8.0, 0.0, 2.0) and pl.turnbacks == 1


def test_gain_floor_grows_with_the_footprint():
    p = InspectionParams(min_gain=8.0, min_gain_per_d2=3.5)
    floors = [dataclasses_replace(p, d_sensed=d).gain_floor for d in (1.5, 2.5, 3.5)]
    assert floors[0] == 8.0 and floors[1] == pytest.approx(21.875) and floors[2] == pytest.approx(42.875)
    assert dataclasses_replace(p, min_gain_per_d2=0.0, d_sensed=3.5).gain_floor == 8.0


def dataclasses_replace(p, **kw):
    import dataclasses

    return dataclasses.replace(p, **kw)


def _wall_map(x: float):
    """A 4 x 4 m wall at x (m) seen from the origin, three frames (occupied, free space in front of it)."""
    from tunnelreport.mapping.voxel_map import MapParams, VoxelMap, integrate_cloud

    vmap = VoxelMap(MapParams(voxel_size_m=0.2))
    g = np.linspace(-2.0, 2.0, 41)
    yy, zz = np.meshgrid(g, g)
    wall = np.column_stack([np.full(yy.size, x), yy.ravel(), zz.ravel() + 2.0])
    for _ in range(3):
        integrate_cloud(vmap, wall, np.array([0.0, 0.0, 2.0]), 10.0)
    return vmap


def test_guard_stops_when_the_edge_flown_runs_into_a_wall_mapped_since():
    """The vehicle flies from (0, 0, 2) to the root at (4, 0, 2); a wall appears at x = 2 m across the edge.
    Before: the guard leaves the tree alone. After: the root moves to the vehicle, the child beyond the wall
    is dropped, the child beside the vehicle is kept, and with guard_fraction = 0 nothing happens."""
    from tunnelreport.mapping.voxel_map import MapParams, VoxelMap

    for fraction, stops in ((0.8, True), (0.0, False)):
        pl = InspectionPlanner(load_rig(), InspectionParams(guard_fraction=fraction))
        p = np.array([0.0, 0.0, 2.0])
        pl._robot = p
        tr = pl.tree
        tr.add(np.array([4.0, 0.0, 2.0]), 0.0, -1, 0.0, 0.0, 0)
        tr.add(np.array([6.0, 0.0, 2.0]), 0.0, 0, 30.0, 2.0, 0)
        tr.add(np.array([-1.0, 0.5, 2.0]), 0.0, 0, 20.0, 5.0, 0)
        assert pl._guard(VoxelMap(MapParams(voxel_size_m=0.2)), p, 0.0) is None  # empty map: nothing to fear
        assert tr.n == 3 and np.array_equal(tr.pos[0], [4.0, 0.0, 2.0])
        assert pl._guard(_wall_map(2.0), p, 0.0) is None
        if stops:
            assert pl.guard_stops == 1 and np.array_equal(tr.pos[0], p)
            assert tr.n == 2 and np.allclose(tr.pos[1], [-1.0, 0.5, 2.0])
            assert tr.seg_len[1] == pytest.approx(math.hypot(1.0, 0.5))
            assert tr.cost_to_come[1] == pytest.approx(math.hypot(1.0, 0.5))
        else:
            assert pl.guard_stops == 0 and tr.n == 3 and np.array_equal(tr.pos[0], [4.0, 0.0, 2.0])


def test_guard_backs_away_from_a_surface_too_close():
    """0.5 m from the wall's face (collision radius 1 m): the set-point backs straight away from the nearest
    voxel centre, to 0.1 m beyond the collision radius, and becomes the root; from there the tree can grow
    again along the wall."""
    from tunnelreport.mapping.voxel_map import nearest_occupied

    vmap = _wall_map(2.0)
    pl = InspectionPlanner(load_rig(), InspectionParams())
    pl.tree.add(np.array([1.6, 3.0, 2.0]), 0.0, -1, 0.0, 0.0, 0)
    p = np.array([1.6, 0.0, 2.0])
    pl._robot = p
    d, q = nearest_occupied(vmap, p, 1.0)
    assert d == pytest.approx(math.sqrt(0.5**2 + 2 * 0.1**2)) and q[0] == pytest.approx(2.1)  # a voxel centre
    sp = pl._guard(vmap, p, 0.3)
    assert sp is not None and sp.info["phase"] == "retreat" and sp.yaw == 0.3
    assert np.linalg.norm(sp.position - q) == pytest.approx(1.1)  # straight away from it, to 1 + 0.1 m
    assert sp.position[0] < 1.1 and abs(sp.position[1]) < 0.2
    assert nearest_occupied(vmap, sp.position, 1.0) is None
    pl._robot = sp.position
    along = sp.position + np.array([0.0, 1.0, 0.0])  # within the clearing sphere: only the radius check
    assert pl._free(vmap, sp.position, along)
    assert np.array_equal(pl.tree.pos[0], sp.position) and pl.guard_retreats == 1


def test_guard_and_drift_aware_gain_parameters_are_checked():
    from tunnelreport.errors import ConfigError

    for bad in ({"guard_fraction": 1.5}, {"guard_fraction": -0.1}, {"sensed_near_m": -0.2}, {"sensed_near_m": 5.0}):
        with pytest.raises(ConfigError, match=next(iter(bad))):
            InspectionParams(**bad)
    assert InspectionParams(guard_fraction=0.0, sensed_near_m=0.0).gain_floor > 0  # both off is valid
