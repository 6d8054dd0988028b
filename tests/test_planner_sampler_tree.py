"""Guided sampler (Eq. 8 update and reset) and the RRT* tree (re-rooting keeps the subtree and costs)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tunnelreport.planner.inspection import GuidedSampler, InspectionParams, InspectionPlanner, Tree
from tunnelreport.rig import load_rig


def test_eq8_accumulates_and_normalises():
    p = InspectionParams(n_bins=5, P_thr=500.0, p_update=1.0)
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


def test_eq8_p_update_weights_the_gain():
    s = GuidedSampler(InspectionParams(n_bins=4, p_update=0.5))
    s.update(2, 10.0)
    assert s.weights[2] == pytest.approx(5.0)


def test_reset_to_uniform_when_a_bin_passes_P_thr():
    s = GuidedSampler(InspectionParams(n_bins=4, P_thr=500.0))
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
