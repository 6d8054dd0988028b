"""The paper's inspection planner: a single RRT* tree in receding horizon with guided sampling.

PAPER.md section 2. One tree is kept across iterations; its root is the vehicle's current goal.
Each iteration draws a sample from the guided sampler, steers it 1-4 m from its nearest node,
checks the segment against the onboard map with the collision radius, connects it to the
neighbour with the lowest cost-to-come (RRT*), evaluates its gain (Eq. 4-6) along the segment,
and rewires neighbours whose cost-to-come drops through it. The value of a node is
``V = G - C`` (Eq. 3) with ``C = p_distance * length`` (Eq. 7); the value of a branch is the sum of
its nodes' values, and the next goal is the root child whose subtree holds the best branch (the
"first node of the best branch"). The tree is re-rooted there and the rest of it kept: the old
root becomes a child of the new root. Gains go stale as the map fills in, so a few of the oldest
gains are re-evaluated every iteration.

Guided sampling (section 2 of the paper): samples are drawn in a box around the vehicle aligned
with the local tunnel axis — along the axis within ``sample_ahead_m``/``sample_behind_m``, across it
within the tunnel width (a rough guess until both walls are seen, then the measured width minus
the collision radius, re-measured continuously), and vertically within the height limits. Across
the width the density is a discrete distribution over I = 50 bins. Our reading of Eq. 8: each bin
accumulates the gain gamma_i of the samples evaluated in it (weighted by p_update); the sampling
probability is the normalised accumulated weight; when a bin's accumulated gain exceeds P_thr the
distribution is reset to uniform (documented in PAPER.md "Our reading").

Collision checks (``_free``, beyond the paper's occupied-only radius check): a segment keeps the
collision radius from occupied voxels; beyond ``clearing_radius_m`` of the vehicle it must also run
through observed free space and keep ``unknown_clearance_m`` from unknown voxels (the arch a level
depth camera never saw). Odometry drifts about 1 % of the distance, so a part of the map seen 100 m
ago is offset by a metre or more in the vehicle's current frame (a 1.84 m lateral error on a
reconstruction-baseline flight that hit the lining at a revisit). Beyond the clearing radius, then,
occupied voxels last hit by a depth ray ``a`` metres flown ago keep ``min(drift_margin_max_m,
drift_margin_per_m * a)`` more than the collision radius, and free space that no depth ray has passed
in the last ``map_trust_m`` metres counts as unknown (the map's per-block odometers).

An edge is checked when it is added, against the map as it was then; the guard (``_guard``, ours,
``guard_fraction``) re-checks the one being flown at every call against the map as it is now. A wall met
again after many metres is mapped again where the drifted estimate now puts it, nearer than the old
copy the edge was checked against (a 1.2 m lateral error brought a vehicle within 0.45 m of the lining at
302 s, 0.5 m from voxels its depth camera had just mapped). Blocked, the vehicle stops where it is and the
tree is re-rooted there; inside the collision radius, it first backs straight away from the nearest surface.

The parts (sampler, gain, cost, value, selector) are small classes so the reconstruction-gain
baseline shares the tree and the harness with only another gain.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from tunnelreport.planner.base import Limits, PlannerInput, Setpoint, register


@dataclass(frozen=True)
class InspectionParams:
    """Planner parameters (paper Table 3 and section 2); units in the names."""

    d_sensed: float = 2.5
    p_sensed: float = 1.0
    p_distance: float = 1.0
    p_update: float = 1.0
    P_thr: float = 500.0
    n_bins: int = 50  # I
    uniform_mix: float = 0.25  # share of uniform lateral sampling mixed into Eq. 8 (GuidedSampler.probabilities)
    max_sample_dist_m: float = 4.0
    min_sample_dist_m: float = 1.0
    rewire_radius_m: float = 4.0
    n_traj_points: int = 2  # N in Eq. 4
    rays_x: int = 16
    rays_y: int = 12
    sensed_near_m: float = 0.6  # ours: drift-aware gain (mapping.near_steps; 0: Eq. 6 as in the paper)
    samples_per_plan: int = 4
    refresh_per_plan: int = 2
    max_nodes: int = 400
    prune_distance_m: float = 25.0
    frontier_keep: int = 10  # ours: far nodes of highest gain kept through pruning (the frontier); 0: the paper
    frontier_keep_gain: float = 3.0  # ... if their gain is at least this x the gain floor
    frontier_band_m: float = 6.0  # ... and they lie at most this far behind the farthest point flown
    sample_ahead_m: float = 6.0
    sample_behind_m: float = 6.0
    rough_width_m: float = 10.0
    min_height_m: float = 1.0
    rough_height_m: float = 8.0
    goal_reached_m: float = 0.3
    clearing_radius_m: float = 1.5
    unknown_clearance_m: float = 0.6  # ours: keep this far from unknown space too (0: the optimistic check)
    map_trust_m: float = 40.0  # ours: free space no ray passed in the last 40 m flown counts as unknown (inf: off)
    drift_margin_per_m: float = 0.01  # ours: + 1 cm of collision radius per metre flown since a surface was seen
    drift_margin_max_m: float = 0.5  # ... at most this much (0: off)
    guard_fraction: float = 0.8  # ours: re-check the edge flown with this x the collision radius (0: off)
    takeoff_height_m: float = 2.5
    min_node_spacing_m: float = 0.5
    walls_every: int = 5  # wall detection every this many planner calls (2 Hz at 10 Hz; it costs ~1.4 ms)
    # gains below this many voxels count as none (8 voxels = 0.32 m^2 of lining; a full view near a wall is
    # 100-200): crumbs just beyond d_sensed otherwise keep the vehicle shuttling between two nodes
    min_gain: float = 8.0
    # ... and below min_gain_per_d2 x d_sensed^2 (a view's footprint grows with d^2: 8 / 22 / 43 voxels at
    # 1.5 / 2.5 / 3.5 m; at 3.5 m a floor of 8 left the vehicle chasing crumbs near take-off for ~1000 s);
    # 0 = min_gain alone
    min_gain_per_d2: float = 3.5
    lazy_rounds: int = 8  # re-evaluations of the best branch before committing (see _next_best)
    root_rewire_checks: int = 300  # collision checks per rewire-from-root pass (see _rewire_from_root)
    # goal-return missions: value per metre of progress towards the mission goal. A viewpoint near the
    # wall gains up to ~200 voxels per camera (16 x 12 rays), so 25 per metre (100 per 4 m segment)
    # makes progress matter without drowning the inspection gain.
    p_goal: float = 5.0
    mission_behind_m: float = 1.0  # goal-return: samples at most this far behind the vehicle
    # geofence along the tunnel (the operator's survey section, as the wall follower's): no node more than
    # this far behind the take-off point (the take-off is near the portal; beyond it is open air)
    fence_behind_takeoff_m: float = 1.0
    # ours: the geofence is measured on the drifting odometry, so its take-off (portal) end is pulled in by
    # fence_drift_per_sqrt_m x sqrt(m flown) + fence_drift_scale x (m from take-off along the axis); 0, 0: off
    fence_drift_per_sqrt_m: float = 0.08
    fence_drift_scale: float = 0.01
    goal_fence_margin_m: float = 1.0  # goal-return: the geofence ends this far beyond the goal
    seed: int = 0

    def __post_init__(self) -> None:
        from tunnelreport.errors import ConfigError

        if not (self.fence_drift_per_sqrt_m >= 0.0 and self.fence_drift_scale >= 0.0):
            raise ConfigError(f"inspection.fence_drift_per_sqrt_m and fence_drift_scale must be >= 0 (0: off), got "
                              f"{self.fence_drift_per_sqrt_m}, {self.fence_drift_scale}")
        if not 0.0 <= self.guard_fraction <= 1.0:
            raise ConfigError(f"inspection.guard_fraction must be in [0, 1] (0: off), got {self.guard_fraction}")
        from tunnelreport.mapping.voxel_map import SENSED_NEAR_MAX_M

        if not 0.0 <= self.sensed_near_m <= SENSED_NEAR_MAX_M:
            raise ConfigError(f"inspection.sensed_near_m must be in [0, {SENSED_NEAR_MAX_M:g}] m (0: Eq. 6), "
                              f"got {self.sensed_near_m}")

    @property
    def gain_floor(self) -> float:
        """Gains below this count as none: max(min_gain, min_gain_per_d2 * d_sensed^2) voxels."""
        return max(self.min_gain, self.min_gain_per_d2 * self.d_sensed ** 2)


def load_inspection_params(preset: str = "ours") -> InspectionParams:
    """InspectionParams from a planner preset name (``presets/planner/<name>.toml``, table ``[inspection]``)
    or a TOML path; unknown keys are an error naming them."""
    from tunnelreport.config import load_dataclass, read_toml

    data, where = read_toml(preset, "planner")
    return load_dataclass(InspectionParams, data.get("inspection", data), where)


class Sampler(Protocol):
    def sample(self, rng: np.random.Generator) -> tuple[np.ndarray, int]: ...

    def update(self, bin_idx: int, gain: float) -> None: ...


@dataclass
class GuidedSampler:
    """Box around the vehicle, aligned with the tunnel axis; I lateral bins weighted by Eq. 8."""

    params: InspectionParams
    centre: np.ndarray = field(default_factory=lambda: np.zeros(3))
    axis: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0]))
    lateral_lo_m: float = -5.0  # relative to the centre, along left = z x axis
    lateral_hi_m: float = 5.0
    z_lo_m: float = 1.0
    z_hi_m: float = 8.0
    weights: np.ndarray = field(default_factory=lambda: np.zeros(0))
    resets: int = 0
    guided: bool = False
    behind_m: float = -1.0

    def __post_init__(self) -> None:
        self.weights = np.zeros(self.params.n_bins)
        if self.behind_m < 0:
            self.behind_m = self.params.sample_behind_m

    def set_volume(self, centre, axis, lat_lo, lat_hi, z_lo, z_hi) -> None:
        self.centre, self.axis = np.asarray(centre, float), np.asarray(axis, float)
        self.lateral_lo_m, self.lateral_hi_m = float(lat_lo), float(min(lat_hi, lat_lo + 50.0))
        self.z_lo_m, self.z_hi_m = float(z_lo), float(max(z_hi, z_lo + 0.1))

    def probabilities(self) -> np.ndarray:
        """Eq. 8's normalised weights, mixed with ``uniform_mix`` of the uniform distribution. Eq. 8 alone is
        degenerate: the first bin that yields any gain takes all the probability until it passes P_thr,
        and at small d_sensed (gains of a few voxels) that takes minutes, during which the sampler never
        looks elsewhere; the uniform share keeps every bin alive (an epsilon-greedy floor)."""
        w = self.weights
        total = w.sum()
        n = len(w)
        if not self.guided or total <= 0:
            return np.full(n, 1.0 / n)
        eps = self.params.uniform_mix
        return (1.0 - eps) * w / total + eps / n

    def sample(self, rng: np.random.Generator) -> tuple[np.ndarray, int]:
        p = self.params
        b = int(rng.choice(len(self.weights), p=self.probabilities())) if self.guided else int(
            rng.integers(len(self.weights)))
        width = self.lateral_hi_m - self.lateral_lo_m
        lat = self.lateral_lo_m + (b + rng.random()) * width / len(self.weights)
        along = rng.uniform(-self.behind_m, p.sample_ahead_m)
        z = rng.uniform(self.z_lo_m, self.z_hi_m)
        left = np.array([-self.axis[1], self.axis[0], 0.0])
        x = self.centre + along * self.axis + lat * left
        x[2] = z
        return x, b

    def update(self, bin_idx: int, gain: float) -> None:
        """Eq. 8, accumulated form: add the bin's gain; reset to uniform when a bin passes P_thr."""
        if gain <= 0 or bin_idx < 0:
            return
        self.guided = True
        self.weights[bin_idx] += self.params.p_update * gain
        if self.weights[bin_idx] > self.params.P_thr:
            self.weights[:] = 0.0
            self.guided = False
            self.resets += 1


class Tree:
    """Nodes in flat arrays; node 0 is the root."""

    def __init__(self, capacity: int):
        self.pos = np.zeros((capacity, 3))
        self.yaw = np.zeros(capacity)
        self.parent = np.full(capacity, -1, dtype=np.int64)
        self.gain = np.zeros(capacity)
        self.seg_len = np.zeros(capacity)
        self.cost_to_come = np.zeros(capacity)
        self.gain_iter = np.zeros(capacity, dtype=np.int64)
        self.goal_progress = np.zeros(capacity)
        self.visited = np.zeros(capacity, dtype=bool)  # the vehicle has stood here (see _evaluate)
        self.n = 0

    def add(self, p, yaw, parent, gain, seg_len, it, progress=0.0) -> int:
        i = self.n
        if i >= len(self.yaw):
            raise IndexError("tree full")
        self.pos[i], self.yaw[i], self.parent[i], self.gain[i] = p, yaw, parent, gain
        self.seg_len[i] = seg_len
        self.cost_to_come[i] = (self.cost_to_come[parent] + seg_len) if parent >= 0 else 0.0
        self.gain_iter[i] = it
        self.goal_progress[i] = progress
        self.visited[i] = False
        self.n += 1
        return i

    def keep(self, mask: np.ndarray) -> None:
        """Drop nodes where mask is False (and their subtrees); reindex parents."""
        n = self.n
        alive = mask[:n].copy()
        changed = True
        while changed:  # a node whose parent died dies too
            par = self.parent[:n]
            dead_parent = (par >= 0) & ~alive[np.clip(par, 0, n - 1)]
            newly = alive & dead_parent
            changed = bool(newly.any())
            alive &= ~newly
        idx = np.flatnonzero(alive)
        remap = np.full(n, -1, dtype=np.int64)
        remap[idx] = np.arange(len(idx))
        for a in (self.pos, self.yaw, self.gain, self.seg_len, self.cost_to_come, self.gain_iter, self.goal_progress,
                  self.visited):
            a[: len(idx)] = a[idx]
        par = self.parent[idx]
        self.parent[: len(idx)] = np.where(par >= 0, remap[np.clip(par, 0, n - 1)], -1)
        self.n = len(idx)

    def recompute_costs(self) -> None:
        order = self.topological()
        for i in order:
            p = self.parent[i]
            self.cost_to_come[i] = 0.0 if p < 0 else self.cost_to_come[p] + self.seg_len[i]

    def topological(self) -> list[int]:
        children: dict[int, list[int]] = {}
        for i in range(1, self.n):
            children.setdefault(int(self.parent[i]), []).append(i)
        out, stack = [], [0]
        while stack:
            i = stack.pop()
            out.append(i)
            stack.extend(children.get(i, []))
        return out

    def is_ancestor(self, a: int, b: int) -> bool:
        """True if a is an ancestor of b (or b itself)."""
        while b >= 0:
            if b == a:
                return True
            b = int(self.parent[b])
        return False


class InspectionPlanner:
    """RRT*-inspired receding-horizon inspection planner (see module docstring)."""

    name = "ours"
    yaw_follows_motion = True  # a node's yaw is set by its edge's direction (_yaw_for)

    def __init__(self, rig, params: InspectionParams | None = None, limits: Limits | None = None,
                 axis_yaw: float = 0.0, gain=None, mission: str = "explore", goal_distance_m: float = 25.0,
                 initial_turn: bool = False, extent_m: float = math.inf):
        from tunnelreport.planner.gain import InspectionGain, make_bundle

        self.p = params or InspectionParams()
        self.limits = limits or Limits()
        self.rng = np.random.default_rng(self.p.seed)
        self.bundle = make_bundle(rig.visual, self.p.rays_x, self.p.rays_y, rig.inspection_near_m)
        self.gain = gain or InspectionGain(self.bundle, self.p.d_sensed, self.p.p_sensed, self.p.sensed_near_m)
        self.sampler = GuidedSampler(self.p)
        self.tree = Tree(self.p.max_nodes + 64)
        self.axis = np.array([math.cos(axis_yaw), math.sin(axis_yaw), 0.0])
        self.mission = mission
        self.goal_distance_m = goal_distance_m
        self.mission_goal: np.ndarray | None = None
        self.takeoff: np.ndarray | None = None
        self.returning = False
        self.goal_idx = 0
        self.iteration = 0
        self.iter_times: list[float] = []
        self.gain_times: list[float] = []
        self.walls = None
        self.done = False
        self._robot: np.ndarray | None = None
        self.phase = "takeoff"
        self._turned = 0.0 if initial_turn else 2 * math.pi
        self.backtracks = 0
        self.turnbacks = 0
        self.explore_sign = 1.0
        self.extent_m = float(extent_m)  # geofence: the survey section's length ahead of take-off (m)
        self._s_est = 0.0  # distance flown along the tunnel axis from take-off (m), for the geofence
        self._s_max = 0.0  # the farthest of it so far: the explored section's leading edge
        self._p_prev: np.ndarray | None = None
        self._flown = 0.0  # distance flown (m, estimated), for the geofence's drift allowance
        self._fence_sign = 1.0
        self._checker = None  # mapping.SegmentChecker, made at the first check (limits and params are final)
        self.guard_stops = 0  # the edge flown ran into the map as it is now: stopped and re-rooted (_guard)
        self.guard_retreats = 0  # the vehicle was within the collision radius of a surface: backed away
        self.axis_rejects = 0  # wall checks whose axis estimate turned too far from the axis (kept; detect_walls)

    # -- helpers ------------------------------------------------------------------------------
    def _free(self, vmap, a: np.ndarray, b: np.ndarray) -> bool:
        """Collision-free with the collision radius, and through observed free space — except within
        ``clearing_radius_m`` of the vehicle, where unknown counts as free (the depth camera cannot see
        the vehicle's own surroundings; MA3P's ``clearing_radius`` does the same). Beyond it: a surface
        last seen many metres ago was mapped in a frame the odometry has drifted from since (a revisit
        after 100 m can be 1-2 m off), so keep a radius growing with that distance from it; and unknown
        space near the path may be a surface the depth camera never saw (the arch above a level camera):
        keep ``unknown_clearance_m`` from it too, counting free space no ray has passed in the last
        ``map_trust_m`` metres as unknown. One kernel call (``mapping.SegmentChecker``)."""
        chk = self._checker
        if chk is None:
            from tunnelreport.mapping.voxel_map import SegmentChecker

            p = self.p
            chk = self._checker = SegmentChecker(self.limits.collision_radius_m, p.clearing_radius_m,
                                                 p.drift_margin_per_m, p.drift_margin_max_m,
                                                 p.unknown_clearance_m, p.map_trust_m)
        return chk(vmap, np.ascontiguousarray(a, dtype=np.float64), np.ascontiguousarray(b, dtype=np.float64),
                   self._robot)

    def _in_fence(self, x: np.ndarray) -> bool:
        """Inside the survey section: from ``fence_behind_takeoff_m`` behind take-off to ``extent_m`` ahead,
        measured along the tunnel axis from the vehicle's own along-axis distance flown, the take-off end
        pulled in by a drift allowance (:meth:`fence_allowance`). Only that end: take-off is near a portal,
        with open air a metre or two behind the fence, while the far end is where the survey stops inside the
        tunnel (rome-sim: 8 m before the far portal). And at most up to the take-off point itself: at both
        ends and uncapped the allowance cost scenario I 7 points, at the take-off end uncapped 6 (68.5 +- 4.3
        and 69.4 +- 5.0 % against 75.5 +- 3.6 over the protocol's 10 seeds)."""
        if self._robot is None:
            return True
        s = self._s_est + float((x - self._robot) @ self.axis) * self._fence_sign
        behind = self.p.fence_behind_takeoff_m
        return -behind + min(behind, self.fence_allowance(s)) <= s <= self.extent_m

    def fence_allowance(self, s: float) -> float:
        """How far (m) the geofence is pulled in at along-axis distance ``s`` from take-off: the odometry's
        along-axis error is bounded by nothing the planner sees (no relocalisation), and grows like a random
        walk with the distance flown plus a scale error with the distance from take-off (T265 class: ~1 %).
        ours 2.5 m in a 4.5 m sewer with a 40 m bend (seed 0) had its estimate 1.5 m off along the axis after
        278 m of flight and flew out of the portal it took off 2 m inside of; 0.08 x sqrt(278) = 1.3 m."""
        return self.p.fence_drift_per_sqrt_m * math.sqrt(self._flown) + self.p.fence_drift_scale * abs(s)

    def _yaw_for(self, a: np.ndarray, b: np.ndarray) -> float:
        """Face along the tunnel axis in the direction of motion (so the depth camera looks ahead)."""
        fwd = 1.0 if (b - a) @ self.axis >= 0 else -1.0
        return math.atan2(fwd * self.axis[1], fwd * self.axis[0])

    def _progress(self, a: np.ndarray, b: np.ndarray) -> float:
        if self.mission_goal is None:
            return 0.0
        return float(np.linalg.norm(self.mission_goal[:2] - a[:2]) - np.linalg.norm(self.mission_goal[:2] - b[:2]))

    def _update_volume(self, vmap, p: np.ndarray) -> None:
        from tunnelreport.mapping.voxel_map import detect_walls

        w = detect_walls(vmap, p, self.axis)
        self.walls = w
        self.axis_rejects += int(w.axis_rejected)
        if w.seen_left or w.seen_right:
            self.axis = w.axis_dir / np.linalg.norm(w.axis_dir)
        margin = self.limits.collision_radius_m
        half = self.p.rough_width_m / 2
        lo = -(w.right_offset_m - margin) if w.seen_right else -half
        hi = (w.left_offset_m - margin) if w.seen_left else half
        if hi <= lo:
            lo, hi = -0.1, 0.1
        z_hi = min(self.limits.max_height_m, self.p.rough_height_m)
        self.sampler.set_volume(p, self.axis, lo, hi, self.p.min_height_m, z_hi)

    def _move_volume(self, p: np.ndarray) -> None:
        """Between wall checks: re-centre the sampling volume on the vehicle, walls where they were."""
        sp = self.sampler
        shift = float((p - sp.centre) @ np.array([-self.axis[1], self.axis[0], 0.0]))
        lo, hi = getattr(sp, "lateral_lo_m", 0.0) - shift, getattr(sp, "lateral_hi_m", 0.0) - shift
        sp.set_volume(p, self.axis, lo, max(hi, lo + 0.2), sp.z_lo_m, sp.z_hi_m)

    def _guard(self, vmap, p: np.ndarray, yaw: float) -> Setpoint | None:
        """Re-check the edge being flown (vehicle -> root) against the map as it is now (see the module
        docstring). Within the collision radius of an occupied voxel, the vehicle backs straight away from
        the nearest one to 0.1 m beyond the radius, and the root moves there (the returned set-point; every
        edge from a root inside the radius would fail the check, and the tree could not grow again). Else if
        occupied voxels lie within ``guard_fraction`` x the radius of the straight line to the root, the root
        moves to the vehicle: it stops, and the next calls plan from there. Children of a moved root whose
        edges from it are not free are dropped with their subtrees."""
        from tunnelreport.mapping.voxel_map import UnknownPolicy, is_free_segment, nearest_occupied

        r = self.limits.collision_radius_m
        rg = self.p.guard_fraction * r
        tr = self.tree
        if rg <= 0 or tr.n == 0:
            return None
        near = nearest_occupied(vmap, p, r)
        if near is not None:
            d, q = near
            away = p - q
            n = float(np.linalg.norm(away))
            away = away / n if n > 1e-9 else np.array([-self.axis[1], self.axis[0], 0.0])
            target = q + away * (r + 0.1)
            target[2] = min(max(target[2], self.p.min_height_m), self.limits.max_height_m)
            self.guard_retreats += 1
            self._move_root(vmap, target)
            return Setpoint(target, np.zeros(3), yaw, info={"phase": "retreat"})
        goal = tr.pos[0]
        if float(np.linalg.norm(goal - p)) > self.p.goal_reached_m and not is_free_segment(
                vmap, p, goal, rg, UnknownPolicy.FREE):
            self.guard_stops += 1
            self._move_root(vmap, p.copy())
        return None

    def _reyaw(self, c: int, parent_pos: np.ndarray) -> None:
        """Node ``c`` has a new parent edge: with yaw following the motion its yaw may flip, and its gain, of
        the old yaw, is then marked stale (re-evaluated before its branch is chosen)."""
        if not self.yaw_follows_motion:
            return
        tr = self.tree
        yaw = self._yaw_for(parent_pos, tr.pos[c])
        if yaw != tr.yaw[c]:
            tr.yaw[c] = yaw
            tr.gain_iter[c] = -1

    def _move_root(self, vmap, x: np.ndarray) -> None:
        """Put the root at ``x``; keep the children whose edges from there are free (with their subtrees)."""
        tr = self.tree
        tr.pos[0] = x
        keep = np.ones(tr.n, dtype=bool)
        for c in np.flatnonzero(tr.parent[: tr.n] == 0):
            c = int(c)
            if not self._free(vmap, x, tr.pos[c]):
                keep[c] = False
                continue
            tr.seg_len[c] = float(np.linalg.norm(tr.pos[c] - x))
            self._reyaw(c, x)
        tr.keep(keep)
        tr.recompute_costs()
        self._recompute_progress()

    # -- tree operations ----------------------------------------------------------------------
    def _expand(self, vmap) -> None:
        t0 = time.perf_counter()
        tr, p = self.tree, self.p
        if tr.n >= p.max_nodes:
            return
        x, b = self.sampler.sample(self.rng)
        if not self._in_fence(x):
            return
        pos = tr.pos[: tr.n]
        d = np.linalg.norm(pos - x, axis=1)
        j = int(np.argmin(d))
        if d[j] < p.min_sample_dist_m:
            return
        if d[j] > p.max_sample_dist_m:
            x = pos[j] + (x - pos[j]) * (p.max_sample_dist_m / d[j])
        if np.min(np.linalg.norm(pos - x, axis=1)) < p.min_node_spacing_m:
            return
        # RRT*: lowest cost-to-come parent among collision-free neighbours
        dn = np.linalg.norm(pos - x, axis=1)
        cand = np.flatnonzero(dn <= p.rewire_radius_m)
        cand = cand[np.argsort(tr.cost_to_come[cand] + dn[cand])]
        parent = -1
        for c in cand[:8]:
            if self._free(vmap, pos[c], x):
                parent = int(c)
                break
        if parent < 0:
            self.iter_times.append(time.perf_counter() - t0)
            return
        yaw = self._yaw_for(pos[parent], x)
        tg = time.perf_counter()
        g = self.gain.trajectory(vmap, pos[parent], x, yaw, p.n_traj_points)
        self.gain_times.append((time.perf_counter() - tg) / max(1, p.n_traj_points))
        g = g if g >= p.gain_floor else 0.0
        self.sampler.update(b, g)
        i = tr.add(x, yaw, parent, g, float(dn[parent]), self.iteration, self._progress(pos[parent], x))
        # rewire: neighbours whose cost-to-come drops through the new node
        for c in cand[:8]:
            c = int(c)
            if c == parent or c == 0 or tr.is_ancestor(c, i):
                continue
            new_cost = tr.cost_to_come[i] + dn[c]
            if new_cost + 1e-9 < tr.cost_to_come[c] and self._free(vmap, x, pos[c]):
                tr.parent[c] = i
                tr.seg_len[c] = float(dn[c])
                tr.cost_to_come[c] = new_cost
                tr.goal_progress[c] = self._progress(x, pos[c])
        self.iter_times.append(time.perf_counter() - t0)

    def _refresh(self, vmap) -> None:
        tr = self.tree
        if tr.n <= 1:
            return
        oldest = np.argsort(tr.gain_iter[1: tr.n])[: self.p.refresh_per_plan] + 1
        for i in oldest:
            self._evaluate(vmap, int(i))

    def branch_values(self) -> np.ndarray:
        """Accumulated value (sum of G - C, Eq. 3 and 7) from the root to each node."""
        tr = self.tree
        own = tr.gain[: tr.n] - self.p.p_distance * tr.seg_len[: tr.n]
        if self.mission_goal is not None:
            own = own + self.p.p_goal * tr.goal_progress[: tr.n]
        own[0] = 0.0
        acc = np.zeros(tr.n)
        for i in tr.topological()[1:]:
            acc[i] = acc[tr.parent[i]] + own[i]
        return acc

    def _next_best(self, vmap=None) -> int:
        """The root child on the path to the best node, or -1 if no branch has positive value.

        Lazy re-evaluation: gains are cached and go stale as the map fills in (the vehicle has usually
        sensed, on its way, much of what an old node promised). Before committing, every node on the
        best branch whose gain predates this iteration is re-evaluated, the branch values recomputed,
        and the selection repeated until the best branch is fresh (at most ``lazy_rounds`` rounds).
        Without this the vehicle chases gains it has already collected and oscillates in place.
        """
        tr = self.tree
        if tr.n <= 1:
            return -1
        rounds = self.p.lazy_rounds if vmap is not None else 0
        for r in range(rounds + 1):  # the last selection is taken as it is
            acc = self.branch_values()
            best = int(np.argmax(acc[1:]) + 1)
            if acc[best] <= 0:
                return -1
            if r == rounds:
                break
            path = []
            k = best
            while k > 0:
                path.append(k)
                k = int(tr.parent[k])
            stale = [i for i in path if tr.gain_iter[i] < self.iteration]
            if not stale:
                break
            for i in stale:
                self._evaluate(vmap, i)
        while tr.parent[best] != 0:
            best = int(tr.parent[best])
        return best

    def _rewire_from_root(self, vmap, max_checks: int) -> int:
        """RRT* rewiring propagated from the root over the whole tree (RT-RRT*'s "rewire from root",
        Naderi et al. 2015). A receding-horizon tree keeps the vehicle's history as branches: after each
        re-rooting the old root hangs below the new one, so a node beside the vehicle can sit at the end
        of a branch that retraces the whole route flown. Expansion rewires only a new sample's
        neighbours and never repairs that; without this pass the vehicle follows such branches and
        cycles between old nodes. Breadth-first from the root, each node offers itself as parent to
        its neighbours within ``rewire_radius_m`` whose cost-to-come it lowers (largest gain first,
        collision-checked, at most ``max_checks`` checks). A rewired node's yaw may flip, so its gain
        is marked stale for the lazy re-evaluation. Returns the number of edges changed."""
        from collections import deque

        tr, n = self.tree, self.tree.n
        if n <= 2:
            return 0
        children: list[list[int]] = [[] for _ in range(n)]
        for i in range(1, n):
            children[int(tr.parent[i])].append(i)
        pos, cost = tr.pos[:n], tr.cost_to_come[:n]
        R = self.p.rewire_radius_m
        queue, checks, changed = deque([0]), 0, 0
        while queue and checks < max_checks:
            x = queue.popleft()
            d = np.linalg.norm(pos - pos[x], axis=1)
            better = cost[x] + d
            cand = np.flatnonzero((d <= R) & (better < cost - 1e-6))
            cand = cand[cand != 0]
            for c in cand[np.argsort(better[cand] - cost[cand])]:
                if checks >= max_checks:
                    break
                checks += 1
                c = int(c)
                if not self._free(vmap, pos[x], pos[c]):
                    continue
                # no cycle: every descendant of c costs >= cost[c] > cost[x]
                children[int(tr.parent[c])].remove(c)
                children[x].append(c)
                delta = better[c] - cost[c]
                stack = [c]
                while stack:
                    k = stack.pop()
                    cost[k] += delta
                    stack.extend(children[k])
                tr.parent[c], tr.seg_len[c] = x, float(d[c])
                tr.goal_progress[c] = self._progress(pos[x], pos[c])
                self._reyaw(c, pos[x])
                changed += 1
            queue.extend(children[x])
        return changed

    def _evaluate(self, vmap, i: int) -> None:
        """Fresh gain of node ``i`` (Eq. 4-6), with two guards against chasing crumbs: a node the vehicle
        has stood on keeps no gain (what is left there are voxels just beyond d_sensed from the planned
        point that the real pose, within ``goal_reached_m`` of it, keeps missing), and a gain below
        ``InspectionParams.gain_floor`` voxels counts as none (NBVP's zero-gain threshold)."""
        tr = self.tree
        tr.gain_iter[i] = self.iteration
        if tr.visited[i]:
            tr.gain[i] = 0.0
            return
        g = self.gain.trajectory(vmap, tr.pos[tr.parent[i]], tr.pos[i], tr.yaw[i], self.p.n_traj_points)
        tr.gain[i] = g if g >= self.p.gain_floor else 0.0

    def _reroot(self, new_root: int) -> None:
        """Make ``new_root`` the root; the old root becomes its child (the edge is reversed)."""
        tr = self.tree
        old = 0
        tr.parent[old] = new_root
        tr.seg_len[old] = tr.seg_len[new_root]
        tr.gain[old] = 0.0
        tr.parent[new_root] = -1
        tr.seg_len[new_root] = 0.0
        tr.gain[new_root] = 0.0
        order = np.arange(tr.n)
        order[0], order[new_root] = new_root, 0
        remap = np.empty(tr.n, dtype=np.int64)
        remap[order] = np.arange(tr.n)
        for a in (tr.pos, tr.yaw, tr.gain, tr.seg_len, tr.gain_iter, tr.goal_progress, tr.visited):
            a[: tr.n] = a[order]
        par = tr.parent[order]
        tr.parent[: tr.n] = np.where(par >= 0, remap[np.clip(par, 0, tr.n - 1)], -1)
        tr.recompute_costs()
        self._recompute_progress()

    def _recompute_progress(self) -> None:
        """Goal progress of every edge from its (possibly new or reversed) parent."""
        tr = self.tree
        tr.goal_progress[0] = 0.0
        for i in range(1, tr.n):
            tr.goal_progress[i] = self._progress(tr.pos[tr.parent[i]], tr.pos[i])

    def _backtrack(self, p: np.ndarray, yaw: float) -> Setpoint | None:
        """No branch has positive value: rotate in place to map the surroundings (MA3P's RotateReverse
        back-tracker turns at 1.6 rad/s), and after a full turn without gain, advance to the tree node
        farthest along the exploration direction."""
        tr = self.tree
        if self._turned < 2 * math.pi:
            step = 0.6  # rad per planner call; the MPC's yaw loop limits the rate to 1.6 rad/s
            self._turned += step
            self.backtracks += 1
            return Setpoint(tr.pos[0].copy(), yaw=yaw + step, info={"phase": "rotate"})
        if tr.n > 1:
            along = (tr.pos[1: tr.n] - p) @ (self.axis * self.explore_sign)
            k = int(np.argmax(along)) + 1
            if along[k - 1] > 0.5:
                while tr.parent[k] != 0:
                    k = int(tr.parent[k])
                self._reroot(k)
                self._turned = 0.0
                return None
        # nothing ahead (the end of the survey section, or a dead end): turn back along the tunnel; what the
        # way out left unsensed (the other wall, other heights) is the gain on the way back
        self.explore_sign = -self.explore_sign
        self.turnbacks += 1
        self._turned = 0.0
        return None

    def _prune(self, p: np.ndarray) -> None:
        """Drop nodes farther than ``prune_distance_m``, except the frontier: the ``frontier_keep`` unvisited far
        nodes of highest gain (at least ``frontier_keep_gain`` x the gain floor) that lie at the leading edge of
        the section explored (within ``frontier_band_m`` behind the farthest point flown, or beyond it), and
        the branches leading to them.

        Without the exception the receding horizon forgets the frontier: after the value (Eq. 3) has taken
        the vehicle back for a patch it missed, the unexplored tunnel ahead is out of the tree and out of
        the sampling volume, and nearby leftovers above the gain floor keep it in the explored section
        (measured on rome-sim: two of three seeds shuttled within the first 30-35 m for 900 s). A kept
        frontier node competes by its value like any other (AEP's cached frontier, Selin et al. 2019).
        Far leftovers behind are not kept: kept, they pulled the vehicle back and forth at 3.5 m."""
        tr = self.tree
        n = tr.n
        far = np.linalg.norm(tr.pos[:n] - p, axis=1) > self.p.prune_distance_m
        far[0] = False
        if not far.any():
            return
        keep = ~far
        k = self.p.frontier_keep
        if k > 0:
            floor = self.p.frontier_keep_gain * self.p.gain_floor
            s_node = self._s_est + ((tr.pos[:n] - p) @ self.axis) * self._fence_sign
            lead = s_node >= self._s_max - self.p.frontier_band_m
            strong = np.flatnonzero(far & lead & ~tr.visited[:n] & (tr.gain[:n] >= floor))
            for i in strong[np.argsort(-tr.gain[strong], kind="stable")][:k]:
                j = int(i)
                while j > 0 and not keep[j]:  # the node and its branch back to the kept part of the tree
                    keep[j] = True
                    j = int(tr.parent[j])
        tr.keep(keep)

    # -- the planner interface ----------------------------------------------------------------
    def plan(self, inp: PlannerInput) -> Setpoint:
        vmap = inp.onboard_map
        p = np.asarray(inp.position, float)
        tr = self.tree
        if self.takeoff is None:
            self.takeoff = p.copy()
            if self.mission == "goal-return":
                self.mission_goal = p + self.axis * self.goal_distance_m
                # the mission's section ends at the goal: gain beyond it would pull the vehicle past it
                self.extent_m = min(self.extent_m, self.goal_distance_m + self.p.goal_fence_margin_m)
                self.sampler.behind_m = self.p.mission_behind_m
        if self._p_prev is not None:
            self._s_est += float((p - self._p_prev) @ self.axis) * self._fence_sign
            self._flown += float(np.linalg.norm(p - self._p_prev))
            self._s_max = max(self._s_max, self._s_est)
        self._p_prev = p.copy()
        self._robot = p
        if self.phase == "takeoff":  # climb vertically clear of the floor before planning
            h = min(self.p.takeoff_height_m, self.limits.max_height_m)
            if abs(p[2] - h) > 0.2 or vmap is None:
                return Setpoint(np.array([self.takeoff[0], self.takeoff[1], h]), yaw=inp.yaw,
                                info={"phase": "takeoff"})
            self.phase = "inspect"
        if tr.n == 0:
            tr.add(p, inp.yaw, -1, 0.0, 0.0, 0)
        self.iteration += 1
        guard = self._guard(vmap, p, inp.yaw)
        if guard is not None:
            return guard
        if self.walls is None or self.iteration % self.p.walls_every == 1 or self.p.walls_every <= 1:
            self._update_volume(vmap, p)
        else:  # between wall checks the volume follows the vehicle
            self._move_volume(p)
        for _ in range(self.p.samples_per_plan):
            self._expand(vmap)
        self._refresh(vmap)
        # mission goal switching (goal-return): towards the goal, then back to take-off
        if self.mission_goal is not None and np.linalg.norm(p[:2] - self.mission_goal[:2]) < 1.5:
            if not self.returning:
                self.returning = True
                self.mission_goal = self.takeoff.copy()
                self.axis = -self.axis
                self._fence_sign = -self._fence_sign  # keep s_est measured from take-off
                self._recompute_progress()  # progress is measured towards the new goal now
            else:
                self.done = True
        root = tr.pos[0]
        if np.linalg.norm(p - root) < self.p.goal_reached_m or self.iteration == 1:
            tr.visited[0] = True
            self._rewire_from_root(vmap, self.p.root_rewire_checks)
            nb = self._next_best(vmap)
            if nb > 0:
                self._reroot(nb)
                self._prune(p)
                self._turned = 0.0
            else:
                bt = self._backtrack(p, inp.yaw)
                if bt is not None:
                    return bt
        goal = tr.pos[0].copy()
        goal[2] = min(goal[2], self.limits.max_height_m)
        if self.done:
            goal = self.takeoff.copy()
        return Setpoint(goal, np.zeros(3), float(tr.yaw[0]), done=self.done,
                        info={"nodes": int(tr.n), "resets": self.sampler.resets})

    def stats(self) -> dict:
        it = np.asarray(self.iter_times)
        gt = np.asarray(self.gain_times)
        return {"planner_iteration_ms_median": float(np.median(it) * 1e3) if it.size else None,
                "gain_eval_us_median": float(np.median(gt) * 1e6) if gt.size else None,
                "sampler_resets": int(self.sampler.resets), "tree_nodes": int(self.tree.n),
                "backtrack_steps": int(self.backtracks), "turnbacks": int(self.turnbacks),
                "guard_stops": int(self.guard_stops), "guard_retreats": int(self.guard_retreats),
                "axis_rejects": int(self.axis_rejects)}


@register("ours")
def _make(d_sensed: float = 2.5, limits: Limits | None = None, rig=None, axis_yaw: float = 0.0,
          mission: str = "explore", goal_distance_m: float = 25.0, seed: int = 0, initial_turn: bool = False,
          planner_preset: str = "ours", extent_m: float = math.inf, **kw) -> InspectionPlanner:
    import dataclasses

    from tunnelreport.rig import load_rig

    params = dataclasses.replace(load_inspection_params(planner_preset), d_sensed=d_sensed, seed=seed)
    return InspectionPlanner(rig or load_rig(), params, limits, axis_yaw, mission=mission,
                             goal_distance_m=goal_distance_m, initial_turn=initial_turn,
                             extent_m=extent_m)
