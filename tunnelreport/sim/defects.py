"""Ground-truth defects on the lining, placed by seed: cracks, water inlets and reference elements.

Everything lives in surface coordinates (s, u) in metres (see geometry.tunnel). The renderer reads
the packed, binned arrays of :meth:`DefectSet.packed`; the log stores :meth:`DefectSet.to_json`
(with 3D points in the map frame) as the ``ground_truth_defects.json`` attachment.

- Cracks: tortuous polylines from a persistent random walk (heading noise pulled back to a main
  direction), 0.1-3 m long (log-uniform), maximum width 0.1-5 mm (log-uniform, so most are thin),
  widest in the middle and tapering to the ends; drawn dark with a soft edge.
- Water inlets: wet, darker patches with an irregular elliptical edge (radius modulated by
  harmonics 2-5), a wet streak running down the lining from the inlet, a white efflorescence rim,
  and a thermal offset of -3 .. -0.5 K (evaporative cooling; shared/notes/defects.md).
- Reference elements "1" (1.5 m, horizontal) and "2" (0.8 m, vertical): bright tape bars with end
  ticks on the right wall at 1.7-2.5 m height, like the elements measured in the paper's Table 6
  (Basler, right camera, ~2.5 m). The element length is between the centres of its end ticks,
  which are the bar's end points.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from tunnelreport.errors import BadInput
from tunnelreport.geometry.tunnel import Region, Tunnel
from tunnelreport.sim import kernels as K

GRID_CELL_M = 0.1  # defect lookup bins in (s, u); small enough that a pixel visits few items


@dataclass(frozen=True)
class Crack:
    id: int
    polyline_su: np.ndarray  # (n, 2) metres
    width_mm: np.ndarray  # (n,) full width at each vertex
    region: str

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(np.diff(self.polyline_su, axis=0), axis=1).sum())


@dataclass(frozen=True)
class WaterInlet:
    id: int
    centre_su: tuple[float, float]
    radii_m: tuple[float, float]  # semi-axes along s and u
    edge_harmonics: np.ndarray  # (4, 2): amplitude, phase of harmonics k = 2..5 of the edge radius
    wetness: float  # darkening of the albedo (fraction) at full wetness
    down: float  # +1 or -1: the direction of increasing or decreasing u that runs down the lining
    streak_length_m: float
    streak_width_m: float  # Gaussian sigma at the inlet
    meander: tuple[float, float, float]  # amplitude (m), wavelength (m), phase (rad) of the streak
    thermal_offset_k: float
    region: str

    def outline_su(self, n: int = 64) -> np.ndarray:
        """The patch edge (rho = 1) as a closed polygon (n, 2) in (s, u)."""
        th = np.linspace(0, 2 * np.pi, n, endpoint=False)
        edge = 1.0 + sum(a * np.cos((k + 2) * th + ph) for k, (a, ph) in enumerate(self.edge_harmonics))
        return np.column_stack([self.centre_su[0] + self.radii_m[0] * edge * np.cos(th),
                                self.centre_su[1] + self.radii_m[1] * edge * np.sin(th)])

    @property
    def patch_area_m2(self) -> float:
        p = self.outline_su(256)
        x, y = p[:, 0], p[:, 1]
        return float(0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))

    def params(self) -> np.ndarray:
        p = np.zeros(K.I_SIZE)
        p[K.I_S], p[K.I_U] = self.centre_su
        p[K.I_AS], p[K.I_AU] = self.radii_m
        p[K.I_WET] = self.wetness
        p[K.I_DOWN] = self.down
        p[K.I_SLEN] = self.streak_length_m
        p[K.I_SW] = self.streak_width_m
        p[K.I_DT] = self.thermal_offset_k
        p[K.I_PH0:K.I_PH0 + K.I_NHARM] = self.edge_harmonics[:, 0]
        p[K.I_PH0 + K.I_NHARM:K.I_PH0 + 2 * K.I_NHARM] = self.edge_harmonics[:, 1]
        p[K.I_MEANDER_A], p[K.I_MEANDER_WL], p[K.I_MEANDER_PH] = self.meander
        return p


@dataclass(frozen=True)
class ReferenceElement:
    name: str  # "1" or "2" (Table 6)
    a_su: tuple[float, float]  # end points (tick centres)
    b_su: tuple[float, float]
    bar_width_m: float = 0.02
    tick_length_m: float = 0.12
    tick_width_m: float = 0.012

    @property
    def length_m(self) -> float:
        return float(math.dist(self.a_su, self.b_su))


@dataclass(frozen=True)
class PackedDefects:
    grid: np.ndarray  # (5,) s0, u0, cell, ns, nu
    seg: np.ndarray  # (n, 4)
    seg_hw: np.ndarray  # (n, 2)
    seg_kind: np.ndarray  # (n,) int64
    seg_cell_start: np.ndarray
    seg_cell_items: np.ndarray
    inlets: np.ndarray  # (m, I_SIZE)
    inlet_cell_start: np.ndarray
    inlet_cell_items: np.ndarray


def _bin(boxes: np.ndarray, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """CSR lists of the items whose (s0, u0, s1, u1) boxes overlap each grid cell."""
    s0, u0, cell, ns, nu = grid[0], grid[1], grid[2], int(grid[3]), int(grid[4])
    cells: list[list[int]] = [[] for _ in range(ns * nu)]
    for i, (a, b, c, d) in enumerate(boxes):
        i0 = max(int(math.floor((a - s0) / cell)), 0)
        i1 = min(int(math.floor((c - s0) / cell)), ns - 1)
        j0 = max(int(math.floor((b - u0) / cell)), 0)
        j1 = min(int(math.floor((d - u0) / cell)), nu - 1)
        for ci in range(i0, i1 + 1):
            for cj in range(j0, j1 + 1):
                cells[ci * nu + cj].append(i)
    start = np.zeros(ns * nu + 1, np.int64)
    start[1:] = np.cumsum([len(c) for c in cells])
    items = np.array([i for c in cells for i in c], np.int64)
    return start, items


@dataclass(frozen=True)
class DefectSet:
    """All ground-truth defects of one simulated tunnel."""

    tunnel_name: str
    seed: int
    s_range: tuple[float, float]
    perimeter_m: float
    cracks: tuple[Crack, ...] = ()
    inlets: tuple[WaterInlet, ...] = ()
    references: tuple[ReferenceElement, ...] = ()
    params: dict = field(default_factory=dict)
    # the tunnel the set was placed in (not compared, not serialised): to_json's default for map points
    tunnel: Tunnel | None = field(default=None, compare=False, repr=False)

    # -- renderer arrays -------------------------------------------------------------------
    @cached_property
    def packed(self) -> PackedDefects:
        cell = GRID_CELL_M
        s0 = self.s_range[0] - 1.0
        ns = int(math.ceil((self.s_range[1] + 1.0 - s0) / cell)) + 1
        nu = int(math.ceil(self.perimeter_m / cell)) + 1
        grid = np.array([s0, 0.0, cell, ns, nu], np.float64)
        segs, hws, kinds = [], [], []
        for c in self.cracks:
            p = c.polyline_su
            w = c.width_mm / 2000.0
            segs.append(np.hstack([p[:-1], p[1:]]))
            hws.append(np.column_stack([w[:-1], w[1:]]))
            kinds.append(np.full(len(p) - 1, K.KIND_CRACK))
        for r in self.references:
            a, b = np.array(r.a_su), np.array(r.b_su)
            e = (b - a) / max(np.linalg.norm(b - a), 1e-12)
            nrm = np.array([-e[1], e[0]]) * r.tick_length_m / 2
            for q0, q1, hw in ((a, b, r.bar_width_m / 2), (a - nrm, a + nrm, r.tick_width_m / 2),
                               (b - nrm, b + nrm, r.tick_width_m / 2)):
                segs.append(np.array([[*q0, *q1]]))
                hws.append(np.array([[hw, hw]]))
                kinds.append(np.array([K.KIND_TAPE]))
        if segs:
            seg = np.vstack(segs).astype(np.float64)
            seg_hw = np.vstack(hws).astype(np.float64)
            seg_kind = np.concatenate(kinds).astype(np.int64)
        else:
            seg, seg_hw, seg_kind = np.zeros((0, 4)), np.zeros((0, 2)), np.zeros(0, np.int64)
        # a footprint of up to 5 cm still sees a segment from the neighbouring cell
        pad = 3.0 * seg_hw.max(axis=1) + 0.05 if len(seg) else np.zeros(0)
        boxes = np.column_stack([np.minimum(seg[:, 0], seg[:, 2]) - pad, np.minimum(seg[:, 1], seg[:, 3]) - pad,
                                 np.maximum(seg[:, 0], seg[:, 2]) + pad, np.maximum(seg[:, 1], seg[:, 3]) + pad])
        ss, si = _bin(boxes, grid)
        inl = np.array([w.params() for w in self.inlets], np.float64).reshape(-1, K.I_SIZE)
        iboxes = []
        for w in self.inlets:
            ext = 1.6 * max(1.0 + np.abs(w.edge_harmonics[:, 0]).sum(), 1.0)
            sa, ua = w.radii_m[0] * ext, w.radii_m[1] * ext
            cs, cu = w.centre_su
            sw = 3.0 * w.streak_width_m + abs(w.meander[0])
            u_end = cu + w.down * w.streak_length_m
            iboxes.append([min(cs - sa, cs - sw), min(cu - ua, u_end), max(cs + sa, cs + sw), max(cu + ua, u_end)])
        ist, iit = _bin(np.array(iboxes).reshape(-1, 4), grid)
        return PackedDefects(grid, seg, seg_hw, seg_kind, ss, si, inl, ist, iit)

    # -- ground truth JSON ---------------------------------------------------------------
    def to_json(self, tunnel: Tunnel | None = None) -> str:
        """Ground truth: per defect its (s, u) geometry and its map-frame points (``tunnel`` defaults to
        the tunnel the set was placed in; without one the points are null)."""
        tunnel = tunnel if tunnel is not None else self.tunnel

        def pts(su):
            if tunnel is None:
                return None
            su = np.asarray(su, float).reshape(-1, 2)
            return np.round(tunnel.surface_point(su[:, 0], su[:, 1]), 6).tolist()

        cracks = []
        for c in self.cracks:
            seg_len = np.linalg.norm(np.diff(c.polyline_su, axis=0), axis=1)
            mean_w = float(np.sum(seg_len * 0.5 * (c.width_mm[:-1] + c.width_mm[1:])) / max(seg_len.sum(), 1e-12))
            cracks.append({
                "id": c.id, "type": "crack", "region": c.region,
                "polyline_su": c.polyline_su.tolist(),
                "width_profile_mm": c.width_mm.tolist(),
                "points_map": pts(c.polyline_su),
                "length_mm": round(c.length_m * 1000, 2),
                "width_mm": round(float(c.width_mm.max()), 3),
                "width_mean_mm": round(mean_w, 3),
                "area_m2": round(c.length_m * mean_w / 1000, 6),
            })
        inlets = []
        for w in self.inlets:
            outline = w.outline_su(64)
            inlets.append({
                "id": w.id, "type": "water_inlet", "region": w.region,
                "centre_su": list(w.centre_su), "radii_m": list(w.radii_m),
                "edge_harmonics": w.edge_harmonics.tolist(),
                "outline_su": np.round(outline, 6).tolist(),
                "centre_map": pts([w.centre_su])[0] if tunnel is not None else None,
                "outline_map": pts(outline),
                "wetness": w.wetness, "down": w.down,
                "streak_length_m": w.streak_length_m, "streak_width_m": w.streak_width_m,
                "meander": list(w.meander),
                "thermal_offset_k": w.thermal_offset_k,
                "area_m2": round(w.patch_area_m2, 6),
                "length_mm": round(2000 * max(w.radii_m), 2),
                "width_mm": round(2000 * min(w.radii_m), 2),
            })
        refs = [{"name": r.name, "type": "reference", "a_su": list(r.a_su), "b_su": list(r.b_su),
                 "points_map": pts([r.a_su, r.b_su]), "length_mm": round(r.length_m * 1000, 3),
                 "bar_width_m": r.bar_width_m, "tick_length_m": r.tick_length_m,
                 "tick_width_m": r.tick_width_m} for r in self.references]
        doc = {"format": "tunnelreport.ground_truth_defects/1", "tunnel": self.tunnel_name, "seed": self.seed,
               "s_range": list(self.s_range), "perimeter_m": self.perimeter_m, "params": self.params,
               "cracks": cracks, "water_inlets": inlets, "references": refs}
        return json.dumps(doc, indent=1, sort_keys=True)

    @classmethod
    def from_json(cls, text: str | bytes) -> DefectSet:
        try:
            d = json.loads(text)
            if d.get("format") != "tunnelreport.ground_truth_defects/1":
                raise BadInput(f"ground truth defects: unknown format {d.get('format')!r}")
            cracks = tuple(Crack(c["id"], np.array(c["polyline_su"], float), np.array(c["width_profile_mm"], float),
                                 c["region"]) for c in d["cracks"])
            inlets = tuple(WaterInlet(w["id"], tuple(w["centre_su"]), tuple(w["radii_m"]),
                                      np.array(w["edge_harmonics"], float).reshape(-1, 2), w["wetness"], w["down"],
                                      w["streak_length_m"], w["streak_width_m"], tuple(w["meander"]),
                                      w["thermal_offset_k"], w["region"]) for w in d["water_inlets"])
            refs = tuple(ReferenceElement(r["name"], tuple(r["a_su"]), tuple(r["b_su"]), r["bar_width_m"],
                                          r["tick_length_m"], r["tick_width_m"]) for r in d["references"])
            return cls(d["tunnel"], d["seed"], tuple(d["s_range"]), d["perimeter_m"], cracks, inlets, refs,
                       d.get("params", {}))
        except (KeyError, TypeError, ValueError) as e:
            raise BadInput(f"ground truth defects: malformed JSON ({type(e).__name__}: {e})") from e


# ----------------------------------------------------------------------------------------------
# Placement
# ----------------------------------------------------------------------------------------------


def u_at_height(tunnel: Tunnel, z_m: float, side: str = "right") -> float:
    """Ring coordinate of the lining point at height z_m (above the floor level) on a wall."""
    p = tunnel.profile
    iu = np.searchsorted(p.u, p.u_crown)
    if side == "right":
        uu, zz = p.u[: iu + 1], p.yz[: iu + 1, 1]
    else:
        uu, zz = p.u[iu:], p.yz[iu:, 1]
        if p.lining_length < p.perimeter:
            keep = uu <= p.lining_length + 1e-9
            uu, zz = uu[keep], zz[keep]
        uu, zz = uu[::-1], zz[::-1]
    if not zz.min() - 1e-9 <= z_m <= zz.max() + 1e-9:
        raise BadInput(f"reference height {z_m} m is outside the {side} wall ({zz.min():.2f}-{zz.max():.2f} m)")
    return float(np.interp(z_m, zz, uu))


def _region_name(tunnel: Tunnel, u: float) -> str:
    return Region(int(tunnel.region_at_u(u))).name.lower()


def _crack(rng: np.random.Generator, cid: int, tunnel: Tunnel, s_lo: float, s_hi: float, u_lo: float,
           u_hi: float) -> Crack:
    length = float(np.exp(rng.uniform(np.log(0.1), np.log(3.0))))
    w_max = float(np.exp(rng.uniform(np.log(0.1), np.log(5.0))))
    n = int(np.clip(length / 0.01, 12, 300))  # ~1 cm steps: tortuous at the scale of a few pixels
    step = length / n
    c = np.array([rng.uniform(s_lo, s_hi), rng.uniform(u_lo, u_hi)])
    # cracks on the arch tend to run along the tunnel (longitudinal), on walls any direction
    reg = _region_name(tunnel, c[1])
    theta0 = rng.normal(0.0, 0.35) if reg == "ceiling" and rng.uniform() < 0.7 else rng.uniform(0, np.pi)
    th = theta0
    pts = [np.zeros(2)]
    for _ in range(n):
        th += rng.normal(0.0, 0.35) - 0.25 * (th - theta0)  # persistence: pulled back to theta0
        pts.append(pts[-1] + step * np.array([math.cos(th), math.sin(th)]))
    poly = np.array(pts)
    poly += c - poly.mean(axis=0)
    poly[:, 0] = np.clip(poly[:, 0], s_lo, s_hi)
    poly[:, 1] = np.clip(poly[:, 1], u_lo, u_hi)
    x = np.linspace(0, 1, len(poly))
    wiggle = 1.0 + 0.25 * np.sin(2 * np.pi * (rng.uniform(1, 3) * x + rng.uniform(0, 1)))
    width = np.clip(w_max * (0.3 + 0.7 * np.sin(np.pi * x) ** 0.5) * wiggle, 0.1, w_max)
    return Crack(cid, poly, width, reg)


def place_defects(tunnel: Tunnel, seed: int | None = None, cracks_per_100m2: float = 1.0,
                  inlets_per_100m: float = 4.0, s_range: tuple[float, float] | None = None,
                  reference_s_m: float | None = None, reference_heights_m: tuple[float, float] = (1.8, 2.5),
                  references: bool = True) -> DefectSet:
    """Place defects deterministically from ``seed`` (default: the tunnel's seed).

    Cracks: ``cracks_per_100m2`` per 100 m^2 of lining (walls and arch), anywhere on the ring.
    Water inlets: ``inlets_per_100m`` per 100 m of tunnel, on the walls and the lower arch.
    References: element "1" (1.5 m, horizontal at ``reference_heights_m[0]``) starting at
    ``reference_s_m`` (default: 30 % along ``s_range``), element "2" (0.8 m, vertical, top at
    ``reference_heights_m[1]``) 2.0 m further along, both on the right wall.
    """
    if cracks_per_100m2 < 0 or inlets_per_100m < 0:
        raise BadInput("place_defects: densities must be >= 0")
    seed = int(tunnel.spec.seed if seed is None else seed)
    rng = np.random.default_rng([seed, 0x5EED])
    p = tunnel.profile
    s_lo, s_hi = s_range if s_range is not None else (0.5, tunnel.length - 0.5)
    if not s_hi > s_lo:
        raise BadInput(f"place_defects: empty s_range {s_range}")
    lining = p.lining_length
    area = (s_hi - s_lo) * lining
    n_cracks = int(rng.poisson(cracks_per_100m2 * area / 100.0))
    cracks = tuple(_crack(rng, i, tunnel, s_lo, s_hi, 0.05, lining - 0.05) for i in range(n_cracks))
    n_inlets = int(rng.poisson(inlets_per_100m * (s_hi - s_lo) / 100.0))
    inlets = []
    for i in range(n_inlets):
        u = float(rng.uniform(0.8, lining - 0.8))
        s = float(rng.uniform(s_lo + 0.5, s_hi - 0.5))
        a_s, a_u = float(rng.uniform(0.1, 0.6)), float(rng.uniform(0.1, 0.5))
        harm = np.column_stack([rng.uniform(0.0, 0.12, 4) / np.arange(1, 5), rng.uniform(0, 2 * np.pi, 4)])
        down = -1.0 if u < p.u_crown else 1.0
        room = u if down < 0 else lining - u  # the streak stops at the wall base
        inlets.append(WaterInlet(
            id=i, centre_su=(s, u), radii_m=(a_s, a_u), edge_harmonics=harm,
            wetness=float(rng.uniform(0.3, 0.55)),  # wet concrete reflects 30-55 % less (water film)
            down=down, streak_length_m=float(min(rng.uniform(0.5, 2.5), max(room - 0.05, 0.1))),
            streak_width_m=float(0.25 * a_s), meander=(float(rng.uniform(0.0, 0.05)), float(rng.uniform(0.3, 1.0)),
                                                       float(rng.uniform(0, 2 * np.pi))),
            thermal_offset_k=float(rng.uniform(-3.0, -0.5)), region=_region_name(tunnel, u)))
    refs: tuple[ReferenceElement, ...] = ()
    if references:
        s_ref = float(reference_s_m if reference_s_m is not None else s_lo + 0.3 * (s_hi - s_lo))
        u1 = u_at_height(tunnel, reference_heights_m[0], "right")
        u2_top = u_at_height(tunnel, reference_heights_m[1], "right")
        refs = (ReferenceElement("1", (s_ref, u1), (s_ref + 1.5, u1)),
                ReferenceElement("2", (s_ref + 2.0, u2_top - 0.8), (s_ref + 2.0, u2_top)))
    params = {"cracks_per_100m2": cracks_per_100m2, "inlets_per_100m": inlets_per_100m,
              "reference_s_m": refs[0].a_su[0] if refs else None,
              "reference_heights_m": list(reference_heights_m)}
    return DefectSet(tunnel.spec.name, seed, (float(s_lo), float(s_hi)), float(p.perimeter), cracks,
                     tuple(inlets), refs, params, tunnel=tunnel)
