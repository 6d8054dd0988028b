"""Procedural concrete lining texture in surface coordinates (s, u), deterministic from the tunnel seed.

Layers (kernels.albedo_px): large-scale unevenness of the casting (value-noise octaves 2 m and 0.45 m),
fine cement-paste texture (60 mm .. 1.4 mm), aggregate speckle (discs in 5 mm cells), air voids
(dark pores of 2-8 mm in 12 mm cells), dark
stains (1-4 m) and efflorescence (white deposits), formwork joints every ``joint_spacing_m`` along s
and longitudinal construction joints at the spring lines and the wall bases, a few mm wide and
darker. Octaves and discs finer than the pixel footprint fade to their mean (anti-aliasing), so the
same surface renders consistently at any GSD, and at the paper's 1-2 mm GSD it carries the
blob-like detail SIFT needs. The floor uses the same generator with a darker base.

AprilTags (36h11, OpenCV's ``DICT_APRILTAG_36h11``) are painted on their plates from the tag-frame
coordinates of the hit point (the plates' (s, u) are NaN in :class:`RayHits`), with a white margin
of one cell on the floor around each plate so detectors see the quiet zone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tunnelreport.errors import BadInput
from tunnelreport.geometry.tunnel import Region, Tunnel
from tunnelreport.sim import kernels as K


@dataclass(frozen=True)
class LiningTexture:
    """Appearance parameters (albedo is the diffuse reflectance in [0, 1]).

    Concrete albedo ~0.3-0.5 (weathered grey concrete; e.g. ASHRAE's 0.35-0.5 for new concrete
    surfaces, darker once soiled); floor ballast/invert ~0.3.
    """

    seed: int = 0
    base_lining: float = 0.46
    base_floor: float = 0.30
    large_amplitude: float = 0.18  # relative, of the 2 m .. 0.17 m unevenness
    fine_amplitude: float = 0.30  # relative, of the 40 mm .. 1 mm paste texture
    dot_amplitude: float = 0.3  # relative contrast of aggregate speckle
    joint_spacing_m: float = 1.5  # formwork / segment length along s (issue: ~1.5 m)
    joint_offset_m: float = 0.4
    joint_width_m: float = 0.004  # "a few mm"
    joint_darkening: float = 0.45
    stain_amplitude: float = 0.25
    efflorescence_amplitude: float = 0.5
    pore_density: float = 0.12  # fraction of 12 mm cells holding an air void
    pore_darkening: float = 0.5
    catenary_albedo: float = 0.12  # weathered copper / bronze contact wire
    tag_margin_albedo: float = 0.9  # white paint of the quiet zone

    def pack(self, tunnel: Tunnel | None = None) -> np.ndarray:
        """Parameters as the float64 vector the kernels read (layout: kernels.T_*)."""
        t = np.zeros(K.T_SIZE)
        # the salt is a small positive integer so it survives the float64 round trip exactly
        t[K.T_SALT] = float((self.seed * 2654435761 + 12345) % (1 << 40))
        t[K.T_BASE_LINING] = self.base_lining
        t[K.T_BASE_FLOOR] = self.base_floor
        t[K.T_LARGE_AMP] = self.large_amplitude
        t[K.T_FINE_AMP] = self.fine_amplitude
        t[K.T_DOT_AMP] = self.dot_amplitude
        t[K.T_JOINT_SPACING] = self.joint_spacing_m
        t[K.T_JOINT_OFFSET] = self.joint_offset_m
        t[K.T_JOINT_HALF_W] = self.joint_width_m / 2
        t[K.T_JOINT_DARK] = self.joint_darkening
        t[K.T_STAIN_AMP] = self.stain_amplitude
        t[K.T_EFFL_AMP] = self.efflorescence_amplitude
        t[K.T_LINING_END] = tunnel.profile.lining_length if tunnel is not None else np.inf
        t[K.T_CATENARY_ALBEDO] = self.catenary_albedo
        t[K.T_MARGIN_ALBEDO] = self.tag_margin_albedo
        t[K.T_PORE_DENSITY] = self.pore_density
        t[K.T_PORE_DARK] = self.pore_darkening
        return t

    @classmethod
    def for_tunnel(cls, tunnel: Tunnel) -> LiningTexture:
        return cls(seed=int(tunnel.spec.seed))


def joint_u(tunnel: Tunnel) -> np.ndarray:
    """Ring coordinates (m) of the longitudinal joints: the wall/arch boundaries (spring lines) and
    the base of each wall, where cast-in-place linings have their construction joints."""
    p = tunnel.profile
    reg = p.region
    out = []
    for i in range(len(reg)):
        a, b = reg[i - 1], reg[i]
        if a != b and (a in (Region.WALL, Region.CEILING)) and (b in (Region.WALL, Region.CEILING)):
            out.append(p.u[i])
    # a joint 0.3 m above each wall base (kicker joint)
    out += [0.3, p.lining_length - 0.3]
    return np.array(sorted(out), dtype=np.float64)


def albedo(s, u, footprint_m=0.0, region: Region | int = Region.WALL, texture: LiningTexture | None = None,
           tunnel: Tunnel | None = None) -> np.ndarray:
    """Albedo (float32 in [0, 1]) of the lining at surface coordinates (s, u) (m), arrays of one shape.

    ``footprint_m`` is the pixel footprint on the surface (GSD in m; 0 = unfiltered); detail finer
    than it is faded out. ``region`` is the surface region (FLOOR gets the floor's base albedo).
    ``tunnel`` supplies the joint positions (none without it) and the default texture seed.
    """
    tex = texture or (LiningTexture.for_tunnel(tunnel) if tunnel is not None else LiningTexture())
    s, u, fp, rg = np.broadcast_arrays(np.asarray(s, np.float64), np.asarray(u, np.float64),
                                       np.asarray(footprint_m, np.float64), np.asarray(region, np.int64))
    if np.any(fp < 0):
        raise BadInput("albedo: footprint_m must be >= 0")
    shape = s.shape
    ju = joint_u(tunnel) if tunnel is not None else np.zeros(0)
    out = K.albedo_many(np.ascontiguousarray(s.ravel()), np.ascontiguousarray(u.ravel()),
                        np.ascontiguousarray(fp.ravel()), np.ascontiguousarray(rg.ravel()),
                        tex.pack(tunnel), ju)
    return out.reshape(shape)


@dataclass(frozen=True)
class TagArrays:
    """Floor AprilTags packed for the kernels (see kernels.tag_px)."""

    s: np.ndarray  # (n,)
    centre: np.ndarray  # (n, 3) map
    x_axis: np.ndarray  # (n, 3)
    y_axis: np.ndarray  # (n, 3)
    half_m: np.ndarray  # (n,)
    bits: np.ndarray  # (n, 8, 8) uint8 marker images (0 black, 255 white), border included
    margin_cells: float = 1.0


def tag_arrays(tunnel: Tunnel) -> TagArrays:
    """AprilTag 36h11 marker images for the tunnel's floor tags (id k -> marker k mod 587)."""
    poses = tunnel.tag_poses()
    n = len(poses)
    if n == 0:
        z3 = np.zeros((0, 3))
        return TagArrays(np.zeros(0), z3, z3, z3, np.zeros(0), np.zeros((0, 8, 8), np.uint8))
    import cv2

    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    n_markers = d.bytesList.shape[0]
    # 36h11: 6x6 data bits + a one-cell black border = 8 cells across
    bits = np.stack([cv2.aruco.generateImageMarker(d, p["id"] % n_markers, 8, borderBits=1) for p in poses])
    return TagArrays(
        s=np.array([p["s"] for p in poses], np.float64),
        centre=np.array([p["centre"] for p in poses], np.float64),
        x_axis=np.array([p["x_axis"] for p in poses], np.float64),
        y_axis=np.array([p["y_axis"] for p in poses], np.float64),
        half_m=np.array([p["size_m"] / 2 for p in poses], np.float64),
        bits=np.ascontiguousarray(bits.astype(np.uint8)),
    )
