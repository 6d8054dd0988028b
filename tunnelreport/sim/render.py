"""Inspection-camera images rendered on request: ray cast -> surface coordinates -> texture and defects.

Pipeline (:func:`render_image`):

1. Pixel rays through the pixel centres of ``camera.K(scale)`` (OpenCV convention), in the map frame.
2. Hits: Open3D casts a coarse grid of rays (every ``coarse_stride_px`` pixels); each pixel is then
   intersected exactly (Moller-Trumbore, float64) with the triangles its four surrounding grid rays
   hit. Pixels none of those triangles contains, and cells touching the catenary or a tag, are cast
   by Open3D. The result equals :meth:`Tunnel.cast` per pixel (tested) at a fraction of the cost.
   Rays are processed in bands of at most ``chunk_px`` pixels, so full resolution (Basler 12.3 Mpx)
   runs in bounded memory.
3. Visual cameras: albedo (texture, joints, stains, inlets, cracks, reference tape, AprilTags)
   anti-aliased with the pixel footprint, lit by 4 LEDs around the lens (irradiance cos(incidence)
   / d^2 each, cos^m beam), ``fixed`` or ``auto`` exposure, motion blur, shot and read noise,
   8-bit quantisation -> ``mono8`` (the paper's IDS -M- and Basler -um- cameras are monochrome).
   Thermal: the lining temperature field with the inlet anomalies, NETD noise -> ``mono16`` in
   centi-kelvin. A ray that escapes (beyond a portal) is black (0).

Exposure (``ExposureSpec``): the sensor collects ``reference_fill`` of its full well from an
albedo-1 surface, fronto-parallel, on axis at ``reference_distance_m``, for ``exposure_s`` =
``reference_exposure_s`` at gain 1; signal scales with albedo, LED irradiance and exposure time.
``fixed`` applies ``gain``; ``auto`` picks the gain (within ``gain_range``) that puts the
``auto_percentile`` of the lit pixels at ``auto_target`` of full scale, like a camera's AE settled on
this frame. Motion blur: the image-plane velocity of the image centre (at the median scene depth)
from the vehicle's linear and angular velocity, integrated over the exposure as a line kernel
(one kernel per image: exact for translation parallel to a fronto-parallel wall, an approximation
for rotation and depth variation).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from tunnelreport.errors import BadInput
from tunnelreport.geometry.tunnel import Region, Tunnel
from tunnelreport.rig import CameraSpec
from tunnelreport.sim import kernels as K
from tunnelreport.sim.defects import DefectSet
from tunnelreport.sim.texture import LiningTexture, TagArrays, joint_u, tag_arrays
from tunnelreport.sim.thermal import ThermalField


@dataclass(frozen=True)
class LedSpec:
    """The 4 LEDs flashing with the shutter (paper section 1), placed around the lens."""

    ring_radius_m: float = 0.08  # LED offset from the lens on the optical x and y axes (our choice)
    beam_exponent: float = 1.0  # irradiance profile cos^m of the angle to the optical axis
    ambient: float = 0.0  # uniform ambient irradiance, relative to one LED ring at 1 m (dark tunnel: 0)


@dataclass(frozen=True)
class ExposureSpec:
    mode: Literal["auto", "fixed"] = "auto"
    # 15 Hz trigger x ~5 % LED duty cycle (paper section 1) = 3.3 ms flash; the exposure matches it
    exposure_s: float = 0.0033
    gain: float = 1.0  # used when mode = "fixed"
    reference_distance_m: float = 2.5
    reference_fill: float = 0.9
    reference_exposure_s: float = 0.0033
    auto_percentile: float = 98.0
    auto_target: float = 0.8
    gain_range: tuple[float, float] = (1.0 / 16.0, 16.0)


@dataclass(frozen=True)
class SensorNoiseSpec:
    """Sony IMX250 / IMX304 class global-shutter CMOS (EMVA 1288 sheets of the IDS UI-3251LE and the
    Basler acA4112-20um: ~10.5 ke- saturation capacity, ~2.5 e- temporal dark noise)."""

    full_well_e: float = 10500.0
    read_noise_e: float = 2.5
    netd_k: float = 0.05  # FLIR Tau 640: < 50 mK NETD


@dataclass(frozen=True)
class RenderSettings:
    led: LedSpec = field(default_factory=LedSpec)
    exposure: ExposureSpec = field(default_factory=ExposureSpec)
    noise: SensorNoiseSpec = field(default_factory=SensorNoiseSpec)
    vignetting: bool = False  # cos^4 natural vignetting on top of the LED beam falloff
    motion_blur: bool = True
    thermal_time_constant_s: float = 0.010  # microbolometer response (Tau 640: ~10 ms) smears like an exposure
    coarse_stride_px: int = 4
    chunk_px: int = 1 << 20
    o3d_threads: int = 0  # Open3D threads for the ray casts (0 = all)


@dataclass
class RenderScene:
    """Everything the kernels need about a tunnel and its defects, packed once."""

    tunnel: Tunnel
    defects: DefectSet
    verts: np.ndarray
    tris: np.ndarray
    tri_region: np.ndarray
    tri_normal: np.ndarray
    vertex_su: np.ndarray
    tri_adj: np.ndarray
    tex: np.ndarray
    joint_u: np.ndarray
    tags: TagArrays
    thermal: np.ndarray

    @classmethod
    def build(cls, tunnel: Tunnel, defects: DefectSet | None = None, texture: LiningTexture | None = None,
              thermal: ThermalField | None = None) -> RenderScene:
        m = tunnel.mesh
        v = m.vertices.astype(np.float64)
        tri = m.triangles.astype(np.int64)
        nrm = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])
        nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-300)
        ds = defects if defects is not None else DefectSet(tunnel.spec.name, 0, (0.0, tunnel.length),
                                                           tunnel.profile.perimeter)
        tex = texture or LiningTexture.for_tunnel(tunnel)
        th = thermal or ThermalField.for_tunnel(tunnel)
        return cls(tunnel, ds, v, tri, m.triangle_region.astype(np.int64), nrm,
                   np.ascontiguousarray(m.vertex_su, np.float64), triangle_adjacency(tri), tex.pack(tunnel),
                   joint_u(tunnel),
                   tag_arrays(tunnel), th.pack(tunnel))


def triangle_adjacency(tris: np.ndarray) -> np.ndarray:
    """(T, 3) index of the triangle across edge e (vertices e, e+1) of each triangle, -1 if none."""
    T = len(tris)
    a = tris[:, [0, 1, 2]].ravel()
    b = tris[:, [1, 2, 0]].ravel()
    key = np.minimum(a, b).astype(np.int64) * (int(tris.max()) + 1) + np.maximum(a, b)
    order = np.argsort(key, kind="stable")
    ks = key[order]
    adj = np.full(3 * T, -1, np.int64)
    same = np.flatnonzero(ks[1:] == ks[:-1])  # manifold mesh: each shared edge appears exactly twice
    e0, e1 = order[same], order[same + 1]
    adj[e0] = e1 // 3
    adj[e1] = e0 // 3
    return adj.reshape(T, 3)


_SCENES: list[tuple[Tunnel, DefectSet | None, RenderScene]] = []


def scene_for(tunnel: Tunnel, defects: DefectSet | None) -> RenderScene:
    """The packed scene of (tunnel, defects), cached by identity (the last 4)."""
    for t, d, sc in _SCENES:
        if t is tunnel and d is defects:
            return sc
    sc = RenderScene.build(tunnel, defects)
    _SCENES.append((tunnel, defects, sc))
    del _SCENES[:-4]
    return sc


@dataclass
class _Band:
    y0: int
    rows: int
    t: np.ndarray
    s: np.ndarray
    u: np.ndarray
    reg: np.ndarray
    n: np.ndarray


def _pixel_dirs(xs: np.ndarray, ys: np.ndarray, Km: np.ndarray, R: np.ndarray) -> np.ndarray:
    d = np.column_stack([(xs - Km[0, 2]) / Km[0, 0], (ys - Km[1, 2]) / Km[1, 1], np.ones(len(xs))])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d @ R.T


def _o3d_cast(tunnel: Tunnel, o: np.ndarray, d: np.ndarray, threads: int, want_uv: bool = True):
    """Open3D cast on the tunnel's scene (Tunnel.cast without its per-ray Python post-processing)."""
    import open3d as o3d

    rays = np.empty((len(d), 6), np.float32)
    rays[:, :3] = o
    rays[:, 3:] = d
    ans = tunnel._scene.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=threads)
    t = ans["t_hit"].numpy().astype(np.float64)
    prim = ans["primitive_ids"].numpy().astype(np.int64)
    prim[~np.isfinite(t)] = -1
    return t, prim, (ans["primitive_uvs"].numpy().astype(np.float64) if want_uv else None)


def cast_bands(scene: RenderScene, Km: np.ndarray, w: int, h: int, T_map_from_optical: np.ndarray,
               settings: RenderSettings, timings: dict | None = None):
    """Yield the hits of the image in bands of rows (see module doc, step 2), and the median depth.

    ``timings`` (optional) accumulates seconds per stage: ``coarse``, ``hybrid``, ``fallback`` and
    the fallback pixel count ``fallback_px``."""
    tm = timings if timings is not None else {}
    tic = time.process_time()
    R = np.ascontiguousarray(T_map_from_optical[:3, :3], np.float64)
    o = np.ascontiguousarray(T_map_from_optical[:3, 3], np.float64)
    k = max(1, int(settings.coarse_stride_px))
    node_x = np.unique(np.minimum(np.arange(0, w - 1 + k, k), w - 1)).astype(np.int64)
    node_y = np.unique(np.minimum(np.arange(0, h - 1 + k, k), h - 1)).astype(np.int64)
    fx, fy, cx, cy = Km[0, 0], Km[1, 1], Km[0, 2], Km[1, 2]
    nd = np.empty((len(node_x) * len(node_y), 3))
    K.grid_dirs(node_x, node_y, fx, fy, cx, cy, R, nd)
    node_prim = np.empty(len(nd), np.int64)
    node_t = np.empty(len(nd))
    for a in range(0, len(nd), settings.chunk_px):
        t, prim, _ = _o3d_cast(scene.tunnel, o, nd[a:a + settings.chunk_px], settings.o3d_threads, want_uv=False)
        node_prim[a:a + len(t)] = prim
        node_t[a:a + len(t)] = t
    node_prim = node_prim.reshape(len(node_y), len(node_x))
    sub = node_t[::5]  # the median depth drives only the blur length: a subsample is plenty
    finite = sub[np.isfinite(sub)]
    median_t = float(np.median(finite)) if finite.size else math.inf
    rows_per = max(1, settings.chunk_px // w)
    tm["coarse"] = tm.get("coarse", 0.0) + time.process_time() - tic

    def gen():
        for y0 in range(0, h, rows_per):
            nr = min(rows_per, h - y0)
            n = nr * w
            t = np.full(n, np.inf)
            s = np.full(n, np.nan)
            u = np.full(n, np.nan)
            reg = np.full(n, -1, np.int64)
            nrm = np.zeros((n, 3))
            ok = np.zeros(n, np.uint8)
            tic = time.process_time()
            K.cast_hybrid(y0, nr, w, fx, fy, cx, cy, R, o, node_x, node_y, node_prim, k, scene.verts, scene.tris,
                          scene.tri_region, scene.tri_normal, scene.vertex_su, scene.tri_adj, t, s, u, reg, nrm, ok)
            sel = np.flatnonzero(ok == 0)
            toc = time.process_time()
            tm["hybrid"] = tm.get("hybrid", 0.0) + toc - tic
            tm["fallback_px"] = tm.get("fallback_px", 0) + int(sel.size)
            if sel.size:
                d = np.empty((sel.size, 3))
                K.pixel_dirs(sel, w, y0, fx, fy, cx, cy, R, d)
                tt, prim, uv = _o3d_cast(scene.tunnel, o, d, settings.o3d_threads)
                K.fill_from_o3d(sel, tt, prim, uv, d, scene.tris, scene.tri_region, scene.tri_normal,
                                scene.vertex_su, t, s, u, reg, nrm)
            tm["fallback"] = tm.get("fallback", 0.0) + time.process_time() - toc
            yield _Band(y0, nr, t, s, u, reg, nrm)

    return gen(), median_t


def cast_image(tunnel: Tunnel, camera: CameraSpec, T_map_from_optical: np.ndarray, scale: float = 1.0,
               settings: RenderSettings | None = None, scene: RenderScene | None = None) -> dict[str, np.ndarray]:
    """Per-pixel hits of a camera image: t, s, u (H, W) float64, region (H, W) int64, normal (H, W, 3)."""
    _check(scale, T_map_from_optical)
    st = settings or RenderSettings()
    sc = scene or scene_for(tunnel, None)
    w, h = camera.scaled_size(scale)
    bands, _ = cast_bands(sc, camera.K(scale), w, h, np.asarray(T_map_from_optical, float), st)
    parts = list(bands)
    return {"t": np.concatenate([b.t for b in parts]).reshape(h, w),
            "s": np.concatenate([b.s for b in parts]).reshape(h, w),
            "u": np.concatenate([b.u for b in parts]).reshape(h, w),
            "region": np.concatenate([b.reg for b in parts]).reshape(h, w),
            "normal": np.concatenate([b.n for b in parts]).reshape(h, w, 3)}


def _check(scale: float, T: np.ndarray) -> None:
    if not (isinstance(scale, int | float) and math.isfinite(scale) and 0.0 < scale <= 1.0):
        raise BadInput(f"image scale {scale!r} must be in (0, 1] (1 = full sensor resolution)")
    T = np.asarray(T)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise BadInput(f"T_map_from_optical must be a finite 4x4 transform, got shape {T.shape}")


def _blur_kernel(bx: float, by: float) -> np.ndarray | None:
    """Normalised line kernel of the blur vector (bx, by) px, bilinear-splatted; None if < 0.3 px."""
    length = math.hypot(bx, by)
    if length < 0.3:
        return None
    r = int(math.ceil(length / 2)) + 1
    ker = np.zeros((2 * r + 1, 2 * r + 1), np.float32)
    n = max(16, int(8 * math.ceil(length)))
    for f in (np.arange(n) + 0.5) / n - 0.5:
        x, y = r + f * bx, r + f * by
        x0, y0 = int(math.floor(x)), int(math.floor(y))
        ax, ay = x - x0, y - y0
        ker[y0, x0] += (1 - ax) * (1 - ay)
        ker[y0, x0 + 1] += ax * (1 - ay)
        ker[y0 + 1, x0] += (1 - ax) * ay
        ker[y0 + 1, x0 + 1] += ax * ay
    return ker / ker.sum()


def motion_blur_px(Km: np.ndarray, T_map_from_optical: np.ndarray, depth_m: float, velocity_map, angular_velocity_map,
                   duration_s: float) -> tuple[float, float]:
    """Image-plane displacement (px) of the image centre at ``depth_m`` during ``duration_s``.

    A static point P (camera frame) moves as dP/dt = -v_c - w_c x P for a camera with linear
    velocity v_c and angular velocity w_c (both in the camera frame; inputs are in the map frame).
    """
    if not math.isfinite(depth_m) or duration_s <= 0:
        return 0.0, 0.0
    R = np.asarray(T_map_from_optical, float)[:3, :3]
    v_c = R.T @ np.asarray(velocity_map if velocity_map is not None else np.zeros(3), float)
    w_c = R.T @ np.asarray(angular_velocity_map if angular_velocity_map is not None else np.zeros(3), float)
    P = np.array([0.0, 0.0, depth_m])
    dP = -v_c - np.cross(w_c, P)
    return (float(Km[0, 0] * dP[0] / depth_m * duration_s), float(Km[1, 1] * dP[1] / depth_m * duration_s))


def render_image(tunnel: Tunnel, defects: DefectSet | None, camera: CameraSpec, T_map_from_optical: np.ndarray,
                 scale: float = 1.0, *, velocity_map=None, angular_velocity_map=None, exposure_s: float | None = None,
                 rng: np.random.Generator | None = None, settings: RenderSettings | None = None,
                 scene: RenderScene | None = None, return_signal: bool = False,
                 timings: dict | None = None) -> np.ndarray:
    """Render one image of ``camera`` at pose ``T_map_from_optical`` (4x4, optical frame in map).

    Returns (H, W) uint8 for visual cameras, (H, W) uint16 centi-kelvin for the thermal camera
    (H, W from ``camera.scaled_size(scale)``). ``velocity_map`` (3,) m/s and
    ``angular_velocity_map`` (3,) rad/s (map frame) drive the motion blur over the exposure
    (``exposure_s`` overrides ``settings.exposure.exposure_s``). ``rng`` draws the sensor noise
    (None: noiseless). ``return_signal``: the float image before noise and quantisation instead
    (visual: photo-electrons after gain; thermal: kelvin). ``timings``: a dict that receives the
    seconds spent per stage (coarse, hybrid, fallback, shade, blur, noise).
    """
    tm = timings if timings is not None else {}
    _check(scale, T_map_from_optical)
    st = settings or RenderSettings()
    if scene is not None and (scene.tunnel is not tunnel or scene.defects is not defects and defects is not None):
        raise BadInput("render_image: the given scene was built for another tunnel or defect set")
    sc = scene or scene_for(tunnel, defects)
    T = np.asarray(T_map_from_optical, np.float64)
    R = np.ascontiguousarray(T[:3, :3])
    o = np.ascontiguousarray(T[:3, 3])
    w, h = camera.scaled_size(scale)
    Km = camera.K(scale)
    fx, fy, cx, cy = Km[0, 0], Km[1, 1], Km[0, 2], Km[1, 2]
    exp = st.exposure
    t_exp = float(exp.exposure_s if exposure_s is None else exposure_s)
    if not t_exp > 0:
        raise BadInput(f"exposure_s must be positive, got {t_exp}")
    bands, median_t = cast_bands(sc, Km, w, h, T, st, tm)
    pk = sc.defects.packed
    shade = 0.0
    tg = sc.tags
    out = np.empty(h * w, np.float64 if camera.thermal else np.float32)
    if camera.thermal:
        for b in bands:
            tag_px = np.flatnonzero(b.reg == Region.TAG)
            if tag_px.size:  # tag plates have no (s, u): use their chainage for the floor temperature
                xs, ys = (tag_px % w).astype(float), (b.y0 + tag_px // w).astype(float)
                p = o + b.t[tag_px, None] * _pixel_dirs(xs, ys, Km, R)
                b.s[tag_px] = sc.tunnel.centreline.project(p)[0]
            seg = out[b.y0 * w:(b.y0 + b.rows) * w]
            tic = time.process_time()
            K.shade_thermal(b.t, b.s, b.u, b.reg, sc.thermal, pk.grid, pk.inlet_cell_start, pk.inlet_cell_items,
                            pk.inlets, seg)
            shade += time.process_time() - tic
        img = out.reshape(h, w)
        hit = img > 0
        duration = st.thermal_time_constant_s
    else:
        led = st.led
        cal = (exp.reference_fill * st.noise.full_well_e * exp.reference_distance_m ** 2
               * t_exp / exp.reference_exposure_s)
        vis = np.array([led.ring_radius_m, led.beam_exponent, led.ambient, cal, 1.0 if st.vignetting else 0.0])
        for b in bands:
            seg = out[b.y0 * w:(b.y0 + b.rows) * w]
            tic = time.process_time()
            K.shade_visual(b.y0, b.rows, w, fx, fy, cx, cy, R, o, b.t, b.s, b.u, b.reg, b.n, vis, sc.tex,
                           sc.joint_u, pk.grid, pk.seg_cell_start, pk.seg_cell_items, pk.seg, pk.seg_hw, pk.seg_kind,
                           pk.inlet_cell_start, pk.inlet_cell_items, pk.inlets, tg.s, tg.centre, tg.x_axis, tg.y_axis,
                           tg.half_m, tg.bits, tg.margin_cells, seg)
            shade += time.process_time() - tic
        img = out.reshape(h, w)
        hit = img > 0
        duration = t_exp
    tm["shade"] = tm.get("shade", 0.0) + shade
    tic = time.process_time()
    if st.motion_blur and (velocity_map is not None or angular_velocity_map is not None):
        ker = _blur_kernel(*motion_blur_px(Km, T, median_t, velocity_map, angular_velocity_map, duration))
        if ker is not None:
            import cv2

            img = cv2.filter2D(img, -1, ker, borderType=cv2.BORDER_REPLICATE)
    tm["blur"] = tm.get("blur", 0.0) + time.process_time() - tic
    tic = time.process_time()
    try:
        return _finish(img, hit, camera, st, exp, rng, return_signal)
    finally:
        tm["noise"] = tm.get("noise", 0.0) + time.process_time() - tic


def _finish(img, hit, camera, st, exp, rng, return_signal):
    if camera.thermal:
        if return_signal:
            return img
        if rng is not None:
            img = img + st.noise.netd_k * rng.standard_normal(img.shape)
        ck = np.where(hit, np.rint(img * 100.0), 0.0)
        return np.clip(ck, 0, 65535).astype(np.uint16)
    full = st.noise.full_well_e
    if exp.mode == "auto":
        # percentile of every 7th pixel: the same figure to a fraction of a percent, 7x cheaper
        lit = img.ravel()[::7][hit.ravel()[::7]]
        ref = float(np.percentile(lit, exp.auto_percentile)) if lit.size else 0.0
        gain = exp.auto_target * full / ref if ref > 0 else exp.gain_range[1]
        gain = float(np.clip(gain, *exp.gain_range))
    elif exp.mode == "fixed":
        gain = float(exp.gain)
    else:
        raise BadInput(f"exposure mode {exp.mode!r} must be 'auto' or 'fixed'")
    if return_signal:
        return img * np.float32(gain)
    noise = rng.standard_normal(img.size, dtype=np.float32) if rng is not None else np.zeros(0, np.float32)
    out = np.empty(img.size, np.uint8)
    K.finish_visual(img.ravel(), noise, gain, st.noise.read_noise_e ** 2, 255.0 / full, out)
    return out.reshape(img.shape)
