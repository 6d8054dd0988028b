"""Developed-view lining mosaic: the images projected onto the tunnel model, unrolled to chainage x ring.

The mosaic is a regular grid over surface coordinates (s, u) of the tunnel model (chainage along
the centreline, ring coordinate around the profile; ``geometry/tunnel.py``) at a chosen GSD: cell
(row i, column j) has its centre at ``s = s0 + j * gsd``, ``u = u0 + i * gsd`` (columns run along
the tunnel, rows around the ring from the base of the right wall over the crown). Each cell takes
the image that sees it best, i.e. with the smallest footprint ``distance / cos(incidence)`` (the
oblique GSD of Equation 1), sampled bilinearly. Inside a convex profile the lining cannot occlude
itself, so no visibility test is made (a bench or the catenary can occlude a little: a limitation).

Core (:func:`develop`) is pure: arrays in, arrays out. :func:`write_mosaic` writes tiled PNGs
(``<layer>/r<row>_c<col>.png``; visual mono8, thermal mono16 centi-kelvin; 0 = no data), an overview
PNG per layer and ``georeference.json``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tunnelreport.errors import BadInput


@dataclass(frozen=True)
class MosaicOptions:
    """gsd_mm : cell size (None: the reconstruction's best achieved GSD, else 5 mm).
    s_range_m / u_range_m : extent (None: the flown chainage +- ``margin_m``; the lining, floor excluded).
    max_distance_m : ignore views farther than this. tile_px : tile edge. max_cells : refuse bigger mosaics.
    """

    gsd_mm: float | None = None
    s_range_m: tuple[float, float] | None = None
    u_range_m: tuple[float, float] | None = None
    margin_m: float = 2.0
    max_distance_m: float = 6.0
    tile_px: int = 1024
    max_cells: int = 400_000_000


@dataclass
class View:
    """One image and its pose: pixels (H, W), K (3, 3, pixel-centre convention), T_world_from_cam (4, 4)."""

    pixels: np.ndarray
    K: np.ndarray
    T_world_from_cam: np.ndarray


def ring_normals(tunnel: Any, u: np.ndarray) -> np.ndarray:
    """(M, 2) unit normals (y_l, z_l) of the profile at ring coordinates u (M,), from its polyline."""
    p = tunnel.profile
    uu = np.append(p.u, p.perimeter)
    yy = np.append(p.yz[:, 0], p.yz[0, 0])
    zz = np.append(p.yz[:, 1], p.yz[0, 1])
    du = 1e-3
    y1, y0 = np.interp(u + du, uu, yy), np.interp(u - du, uu, yy)
    z1, z0 = np.interp(u + du, uu, zz), np.interp(u - du, uu, zz)
    n = np.stack([-(z1 - z0), y1 - y0], -1)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def footprint(tunnel: Any, view: View, grid: int = 9) -> tuple[float, float, float, float] | None:
    """(s_min, s_max, u_min, u_max) of a view's hits on the lining (a grid of rays), or None."""
    h, w = view.pixels.shape[:2]
    xs = np.linspace(-0.5, w - 0.5, grid)
    ys = np.linspace(-0.5, h - 0.5, grid)
    X, Y = np.meshgrid(xs, ys)
    K = view.K
    d = np.stack([(X - K[0, 2]) / K[0, 0], (Y - K[1, 2]) / K[1, 1], np.ones_like(X)], -1).reshape(-1, 3)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    T = view.T_world_from_cam
    dw = d @ T[:3, :3].T
    hits = tunnel.cast(np.broadcast_to(T[:3, 3], dw.shape), dw)
    ok = hits.hit & np.isfinite(hits.s)
    if not ok.any():
        return None
    s, u = hits.s[ok], hits.u[ok]
    pad = 0.05
    return float(s.min() - pad), float(s.max() + pad), float(u.min() - pad), float(u.max() + pad)


def develop(tunnel: Any, views: list[View], s0: float, u0: float, gsd_m: float, shape: tuple[int, int],
            max_distance_m: float = 6.0, dtype: Any = np.uint8) -> tuple[np.ndarray, np.ndarray]:
    """The developed view (rows = ring, columns = chainage).

    Returns
    -------
    mosaic : (rows, cols) ``dtype``, 0 where no view sees the cell.
    footprint_mm : (rows, cols) float32 oblique GSD of the chosen view (inf where none).
    """
    import cv2

    rows, cols = shape
    out = np.zeros(shape, dtype=dtype)
    best = np.full(shape, np.inf, np.float32)
    for v in views:
        fp = footprint(tunnel, v)
        if fp is None:
            continue
        j0 = max(0, int(math.floor((fp[0] - s0) / gsd_m)))
        j1 = min(cols, int(math.ceil((fp[1] - s0) / gsd_m)) + 1)
        i0 = max(0, int(math.floor((fp[2] - u0) / gsd_m)))
        i1 = min(rows, int(math.ceil((fp[3] - u0) / gsd_m)) + 1)
        if j1 <= j0 or i1 <= i0:
            continue
        s = s0 + gsd_m * np.arange(j0, j1)
        u = u0 + gsd_m * np.arange(i0, i1)
        S, U = np.meshgrid(s, u)  # (ni, nj)
        P = tunnel.surface_point(S.ravel(), U.ravel())
        _, _, n_left = tunnel.centreline.frame(s)
        nr = ring_normals(tunnel, u)  # (ni, 2)
        N = (nr[:, None, 0:1] * n_left[None, :, :] + nr[:, None, 1:2] * np.array([0.0, 0.0, 1.0])).reshape(-1, 3)
        T = v.T_world_from_cam
        pc = (P - T[:3, 3]) @ T[:3, :3]
        z = pc[:, 2]
        dist = np.linalg.norm(pc, axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            x = v.K[0, 0] * pc[:, 0] / z + v.K[0, 2]
            y = v.K[1, 1] * pc[:, 1] / z + v.K[1, 2]
        h, w = v.pixels.shape[:2]
        ray = (P - T[:3, 3]) / np.maximum(dist[:, None], 1e-9)
        cosi = np.abs(np.einsum("ij,ij->i", N, ray))
        ok = (z > 0.05) & (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1) & (dist <= max_distance_m) & (cosi > 0.1)
        score = np.where(ok, dist * 1000.0 / (v.K[0, 0] * np.maximum(cosi, 1e-3)), np.inf).reshape(S.shape)
        sub = best[i0:i1, j0:j1]
        better = score < sub
        if not better.any():
            continue
        mx = np.where(ok, x, -1).reshape(S.shape).astype(np.float32)
        my = np.where(ok, y, -1).reshape(S.shape).astype(np.float32)
        src = v.pixels if v.pixels.dtype != np.uint16 else v.pixels.astype(np.float32)
        val = cv2.remap(src, mx, my, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        val = np.clip(np.round(val), np.iinfo(dtype).min, np.iinfo(dtype).max).astype(dtype)
        # a sampled value of exactly 0 means "no data": keep it distinguishable
        val = np.where(val == 0, 1, val).astype(dtype)
        o = out[i0:i1, j0:j1]
        o[better] = val[better]
        sub[better] = score[better]
    return out, best


def surface_to_pixel(s_m: float, u_m: float, geo: dict[str, Any]) -> tuple[float, float]:
    """(column, row) of surface coordinates in a mosaic described by ``georeference.json``."""
    g = geo["gsd_m"]
    return (s_m - geo["s0_m"]) / g, (u_m - geo["u0_m"]) / g


def pixel_to_surface(col: float, row: float, geo: dict[str, Any]) -> tuple[float, float]:
    g = geo["gsd_m"]
    return geo["s0_m"] + col * g, geo["u0_m"] + row * g


def mosaic_from_reconstruction(recon_dir: Path, out_dir: Path, opts: MosaicOptions = MosaicOptions(),
                               tunnel: Any = None, pose_source: str = "auto") -> dict[str, Any]:
    """Mosaic of a ``reconstruct`` output folder (frames.json, images/, trajectory_tum.txt).

    pose_source : ``corrected`` (the TUM trajectory), ``odometry``, ``ground_truth``, or ``auto``
    (corrected when the folder has an sfm trajectory, else odometry). The tunnel model is the log's
    ``tunnel_spec.json`` unless ``tunnel`` (a Tunnel) is given.
    """
    import json

    import cv2

    from tunnelreport.config import load_dataclass
    from tunnelreport.geometry.tunnel import Tunnel, TunnelSpec
    from tunnelreport.photogrammetry.frames import FRAMES_FILE, FrameSet
    from tunnelreport.photogrammetry.pipeline import read_tum

    recon_dir = Path(recon_dir)
    if not (recon_dir / FRAMES_FILE).exists():
        raise BadInput(f"{recon_dir}: no {FRAMES_FILE}; run `tunnelreport reconstruct` into it first")
    fs = FrameSet.load(recon_dir / FRAMES_FILE)
    if tunnel is None:
        if fs.tunnel_spec is None:
            raise BadInput(f"{recon_dir}: the log has no tunnel_spec.json; pass --tunnel PRESET|FILE")
        tunnel = Tunnel(load_dataclass(TunnelSpec, fs.tunnel_spec, "tunnel_spec.json"))
    summary = {}
    if (recon_dir / "summary.json").exists():
        summary = json.loads((recon_dir / "summary.json").read_text())
    if pose_source == "auto":
        pose_source = "corrected" if summary.get("mode") == "sfm" and (recon_dir / "trajectory_tum.txt").exists() \
            else "odometry"
    poses: dict[int, np.ndarray] = {}
    if pose_source == "corrected":
        st, T = read_tum(recon_dir / "trajectory_tum.txt")
        poses = {int(a): T[i] for i, a in enumerate(st)}
    elif pose_source == "ground_truth":
        poses = {f.stamp_ns: f.T_world_from_base_true for f in fs.frames if f.T_world_from_base_true is not None}
    elif pose_source == "odometry":
        poses = {f.stamp_ns: f.T_world_from_base for f in fs.frames}
    else:
        raise BadInput(f"pose source must be auto, corrected, odometry or ground_truth, got '{pose_source}'")
    gsd_mm = opts.gsd_mm or summary.get("gsd_best_mm") or 5.0
    gsd_m = float(gsd_mm) / 1000.0
    frames = [f for f in fs.frames if _near(poses, f.stamp_ns) is not None]
    if not frames:
        raise BadInput(f"{recon_dir}: no frame has a {pose_source} pose")
    if opts.s_range_m is not None:
        s_lo, s_hi = opts.s_range_m
    else:
        s_b, _, _ = tunnel.local_coordinates(np.array([_near(poses, f.stamp_ns)[:3, 3] for f in frames]))
        s_lo, s_hi = float(s_b.min() - opts.margin_m), float(s_b.max() + opts.margin_m)
    u_lo, u_hi = opts.u_range_m if opts.u_range_m is not None else (0.0, tunnel.profile.lining_length)
    cols = int(math.ceil((s_hi - s_lo) / gsd_m))
    rows = int(math.ceil((u_hi - u_lo) / gsd_m))
    if rows * cols > opts.max_cells:
        raise BadInput(f"mosaic of {cols} x {rows} cells at {gsd_mm:g} mm exceeds {opts.max_cells}; use a larger "
                       f"--gsd or a smaller range")
    s0, u0 = s_lo + gsd_m / 2, u_lo + gsd_m / 2
    layers: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for layer, thermal in (("visual", False), ("thermal", True)):
        views = []
        for f in frames:
            T_base = _near(poses, f.stamp_ns)
            for c, name in f.images.items():
                cam = fs.cameras[c]
                if cam.thermal != thermal:
                    continue
                px = cv2.imread(str(recon_dir / "images" / name), cv2.IMREAD_UNCHANGED)
                if px is None:
                    continue
                views.append(View(px, cam.K, T_base @ cam.T_base_from_optical))
        if views:
            layers[layer] = develop(tunnel, views, s0, u0, gsd_m, (rows, cols), opts.max_distance_m,
                                    np.uint16 if thermal else np.uint8)
    geo = {"s0_m": s0, "u0_m": u0, "gsd_m": gsd_m, "gsd_mm": gsd_mm, "rows": rows, "cols": cols,
           "tile_px": opts.tile_px, "pose_source": pose_source, "tunnel": tunnel.spec.name,
           "convention": "cell (row i, col j) centre: s = s0_m + j * gsd_m (chainage), u = u0_m + i * gsd_m "
                         "(ring, from the base of the right wall); tiles <layer>/r<I>_c<J>.png cover rows "
                         "I*tile_px.., cols J*tile_px..; 0 = no data; thermal in centi-kelvin",
           "layers": {}}
    for layer, (img, fp) in layers.items():
        geo["layers"][layer] = write_layer(out_dir, layer, img, opts.tile_px)
        seen = np.isfinite(fp)
        geo["layers"][layer]["covered_pct"] = round(100.0 * float(seen.mean()), 3)
        geo["layers"][layer]["median_footprint_mm"] = round(float(np.median(fp[seen])), 3) if seen.any() else None
    from tunnelreport.atomic import write_json

    write_json(Path(out_dir) / "georeference.json", geo)
    return geo


def _near(poses: dict[int, np.ndarray], stamp_ns: int, tol_ns: int = 2_000_000) -> np.ndarray | None:
    T = poses.get(stamp_ns)
    if T is not None:
        return T
    for k, v in poses.items():
        if abs(k - stamp_ns) <= tol_ns:
            return v
    return None


def write_layer(out_dir: Path, layer: str, img: np.ndarray, tile_px: int) -> dict[str, Any]:
    """Tiles and an overview (longest side <= 2000 px) of one layer, written atomically."""
    import cv2

    from tunnelreport.atomic import atomic_path

    d = Path(out_dir) / layer
    d.mkdir(parents=True, exist_ok=True)
    tiles = []
    for I in range(0, img.shape[0], tile_px):  # noqa: E741 - tile row index, as in the file names
        for J in range(0, img.shape[1], tile_px):
            t = img[I:I + tile_px, J:J + tile_px]
            if not t.any():
                continue
            name = f"r{I // tile_px}_c{J // tile_px}.png"
            with atomic_path(d / name) as tmp:
                tmp.write_bytes(cv2.imencode(".png", t)[1].tobytes())
            tiles.append(name)
    k = max(1, int(math.ceil(max(img.shape) / 2000)))
    ov = cv2.resize(img, (max(1, img.shape[1] // k), max(1, img.shape[0] // k)), interpolation=cv2.INTER_AREA)
    with atomic_path(Path(out_dir) / f"{layer}_overview.png") as tmp:
        tmp.write_bytes(cv2.imencode(".png", ov)[1].tobytes())
    return {"tiles": tiles, "overview": f"{layer}_overview.png", "overview_step": k}
