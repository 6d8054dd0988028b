"""Numba kernels of the image renderer: hashed noise, lining albedo, defects, thermal field, ray casting.

Every kernel has a plain-numpy reference in this module (``*_ref``) or an independent reference
elsewhere (the hybrid caster is checked against :meth:`Tunnel.cast`, i.e. Open3D); tests compare them.

Anti-aliasing is analytic: each pixel carries its footprint on the surface (``fp``, metres, the
GSD of Equation 1 generalised to off-axis and oblique rays). Noise octaves with a wavelength below
two footprints are faded to their mean, and thin features (joints, cracks, tape, tag cells) are drawn
with their exact 1D box-filter coverage of the footprint, so a 0.3 mm crack at 1 mm GSD renders at
30 % contrast and a 3 mm crack is solid.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

# ----------------------------------------------------------------------------------------------
# Hashing and value noise
# ----------------------------------------------------------------------------------------------

# Lattice hashing: multiply each coordinate by a large odd constant, xor, then one xorshift-multiply
# round (half of MurmurHash3's fmix64; only the well-mixed top bits are used). Non-periodic over the
# whole tunnel, unlike a permutation table, so the texture never repeats (repeats would give false
# matches in photogrammetry).
_P1 = np.uint64(0x9E3779B97F4A7C15)
_P2 = np.uint64(0xC2B2AE3D27D4EB4F)
_F1 = np.uint64(0xFF51AFD7ED558CCD)
_S32 = np.uint64(32)
_S29 = np.uint64(29)
_S40 = np.uint64(40)
_OFF = 1 << 30  # keeps lattice indices positive before the unsigned conversion
_INV24 = 1.0 / 16777216.0

# Fast-math without the no-NaN / no-inf assumptions (misses are inf and must compare as such)
_FM = {"nsz", "arcp", "contract", "afn", "reassoc"}

REGION_FLOOR, REGION_WALL, REGION_CEILING, REGION_CATENARY, REGION_TAG = 0, 1, 2, 3, 4


@njit(cache=True, inline="always")
def _hash(ix, iy, salt):
    h = (np.uint64(ix + _OFF) * _P1) ^ (np.uint64(iy + _OFF) * _P2) ^ salt
    h ^= h >> _S32
    h *= _F1
    h ^= h >> _S29
    return h


@njit(cache=True, inline="always")
def _u01(h):
    return float(np.int64(h >> _S40)) * _INV24  # signed: one cvtsi2sd, unsigned is slow on x86


@njit(cache=True, inline="always", fastmath=_FM)
def value_noise(x, y, salt):
    """Smooth value noise in [0, 1] on the integer lattice (smoothstep-interpolated hashes)."""
    fx = math.floor(x)
    fy = math.floor(y)
    ix = np.int64(fx)
    iy = np.int64(fy)
    tx = x - fx
    ty = y - fy
    tx = tx * tx * (3.0 - 2.0 * tx)
    ty = ty * ty * (3.0 - 2.0 * ty)
    a = _u01(_hash(ix, iy, salt))
    b = _u01(_hash(ix + 1, iy, salt))
    c = _u01(_hash(ix, iy + 1, salt))
    d = _u01(_hash(ix + 1, iy + 1, salt))
    return a + (b - a) * tx + (c - a) * ty + (a - b - c + d) * tx * ty


def _hash_ref(ix: np.ndarray, iy: np.ndarray, salt: np.uint64) -> np.ndarray:
    with np.errstate(over="ignore"):
        h = ((ix + _OFF).astype(np.uint64) * _P1) ^ ((iy + _OFF).astype(np.uint64) * _P2) ^ np.uint64(salt)
        h ^= h >> _S32
        h *= _F1
        h ^= h >> _S29
    return h


def value_noise_ref(x: np.ndarray, y: np.ndarray, salt: int) -> np.ndarray:
    """Numpy reference of :func:`value_noise` for arrays."""
    salt = np.uint64(salt)
    fx, fy = np.floor(x), np.floor(y)
    ix, iy = fx.astype(np.int64), fy.astype(np.int64)
    tx, ty = x - fx, y - fy
    tx = tx * tx * (3.0 - 2.0 * tx)
    ty = ty * ty * (3.0 - 2.0 * ty)

    def u(h):
        return (h >> _S40).astype(np.float64) * _INV24

    a, b = u(_hash_ref(ix, iy, salt)), u(_hash_ref(ix + 1, iy, salt))
    c, d = u(_hash_ref(ix, iy + 1, salt)), u(_hash_ref(ix + 1, iy + 1, salt))
    return a + (b - a) * tx + (c - a) * ty + (a - b - c + d) * tx * ty


@njit(cache=True, inline="always", fastmath=_FM)
def fbm(x, y, fp, salt, wl0, n_oct, lacunarity, gain):
    """Fractal sum of ``n_oct`` value-noise octaves from wavelength ``wl0`` (m) down by ``lacunarity``.

    An octave of wavelength wl is at full strength when wl >= 2 fp and fades linearly to its mean
    (0.5) at wl = fp (Nyquist: a pattern needs two samples per period). Returns [0, 1], mean 0.5.
    """
    total = 0.0
    norm = 0.0
    amp = 1.0
    wl = wl0
    f = 1.0 / wl0
    inv_lac = 1.0 / lacunarity
    inv_fp = 1.0 / fp if fp > 0.0 else 1e300
    off = 0.0
    for k in range(n_oct):
        w = min(wl * inv_fp - 1.0, 1.0)
        if w > 0.0:
            # per-octave offset decorrelates the lattices of successive octaves
            v = value_noise(x * f + 0.37 * off, y * f + 0.61 * off, salt + np.uint64(k))
            total += amp * (0.5 + w * (v - 0.5))
        else:
            total += amp * 0.5
        norm += amp
        amp *= gain
        wl *= inv_lac
        f *= lacunarity
        off += 1.0
    return total / norm


def fbm_ref(x, y, fp, salt, wl0, n_oct, lacunarity, gain):
    """Numpy reference of :func:`fbm` (arrays x, y, fp)."""
    x, y, fp = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float), np.asarray(fp, float))
    total = np.zeros(x.shape)
    norm, amp, wl, f = 0.0, 1.0, wl0, 1.0 / wl0
    for k in range(n_oct):
        with np.errstate(divide="ignore", over="ignore"):
            w = np.where(fp > 0, np.minimum(wl * (1.0 / np.where(fp > 0, fp, 1.0)) - 1.0, 1.0), 1.0)
        v = value_noise_ref(x * f + 0.37 * k, y * f + 0.61 * k, int(salt) + k)
        total += amp * np.where(w > 0, 0.5 + np.maximum(w, 0) * (v - 0.5), 0.5)
        norm += amp
        amp *= gain
        wl *= 1.0 / lacunarity
        f *= lacunarity
    return total / norm


# Cached variants: neighbouring pixels mostly fall in the same lattice cell of the coarser octaves,
# so each octave keeps the last cell and its 4 corner values (a row of ``cache``: fx, fy, a, b, c, d).
# The values are those of the uncached functions (same hashes), only fewer of them are computed.
N_CACHE = 16


def new_cache() -> np.ndarray:
    return np.full((N_CACHE, 6), np.nan)


@njit(cache=True, inline="always", fastmath=_FM)
def _vn_c(x, y, salt, cache, slot):
    fx = math.floor(x)
    fy = math.floor(y)
    if cache[slot, 0] != fx or cache[slot, 1] != fy:
        ix = np.int64(fx)
        iy = np.int64(fy)
        cache[slot, 0] = fx
        cache[slot, 1] = fy
        cache[slot, 2] = _u01(_hash(ix, iy, salt))
        cache[slot, 3] = _u01(_hash(ix + 1, iy, salt))
        cache[slot, 4] = _u01(_hash(ix, iy + 1, salt))
        cache[slot, 5] = _u01(_hash(ix + 1, iy + 1, salt))
    tx = x - fx
    ty = y - fy
    tx = tx * tx * (3.0 - 2.0 * tx)
    ty = ty * ty * (3.0 - 2.0 * ty)
    a = cache[slot, 2]
    b = cache[slot, 3]
    c = cache[slot, 4]
    d = cache[slot, 5]
    return a + (b - a) * tx + (c - a) * ty + (a - b - c + d) * tx * ty


@njit(cache=True, inline="always", fastmath=_FM)
def _fbm_c(x, y, fp, salt, wl0, n_oct, lacunarity, gain, cache, slot0):
    """:func:`fbm` with per-octave lattice caching (octave k uses cache row slot0 + k)."""
    total = 0.0
    norm = 0.0
    amp = 1.0
    wl = wl0
    f = 1.0 / wl0
    inv_lac = 1.0 / lacunarity
    inv_fp = 1.0 / fp if fp > 0.0 else 1e300
    off = 0.0
    for k in range(n_oct):
        w = min(wl * inv_fp - 1.0, 1.0)
        if w > 0.0:
            v = _vn_c(x * f + 0.37 * off, y * f + 0.61 * off, salt + np.uint64(k), cache, slot0 + k)
            total += amp * (0.5 + w * (v - 0.5))
        else:
            total += amp * 0.5
        norm += amp
        amp *= gain
        wl *= inv_lac
        f *= lacunarity
        off += 1.0
    return total / norm


# ----------------------------------------------------------------------------------------------
# Coverage helpers (exact 1D box filter of a band by the pixel footprint)
# ----------------------------------------------------------------------------------------------


@njit(cache=True, inline="always")
def box_coverage(d, half_w, fp):
    """Fraction of a footprint of width ``fp`` centred at signed distance ``d`` from the axis of a
    band of half-width ``half_w`` that lies inside the band (1D box filter)."""
    if fp <= 1e-12:
        return 1.0 if abs(d) <= half_w else 0.0
    lo = max(d - 0.5 * fp, -half_w)
    hi = min(d + 0.5 * fp, half_w)
    return max(hi - lo, 0.0) / fp


def box_coverage_ref(d, half_w, fp):
    d, half_w, fp = np.broadcast_arrays(np.asarray(d, float), np.asarray(half_w, float), np.asarray(fp, float))
    lo = np.maximum(d - 0.5 * fp, -half_w)
    hi = np.minimum(d + 0.5 * fp, half_w)
    with np.errstate(divide="ignore", invalid="ignore"):
        cov = np.maximum(hi - lo, 0.0) / fp
    return np.where(fp <= 1e-12, (np.abs(d) <= half_w).astype(float), cov)


@njit(cache=True, inline="always")
def seg_distance(ps, pu, as_, au, bs, bu):
    """Distance from (ps, pu) to segment a-b and the parameter t in [0, 1] of the closest point."""
    es = bs - as_
    eu = bu - au
    ll = es * es + eu * eu
    t = 0.0
    if ll > 0.0:
        t = ((ps - as_) * es + (pu - au) * eu) / ll
        t = min(max(t, 0.0), 1.0)
    ds = ps - (as_ + t * es)
    du = pu - (au + t * eu)
    return math.sqrt(ds * ds + du * du), t


def seg_distance_ref(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Numpy reference: p (N,2), a (M,2), b (M,2) -> distances (N,M) and parameters (N,M)."""
    e = b - a
    ll = np.einsum("ij,ij->i", e, e)
    rel = p[:, None, :] - a[None]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(ll > 0, np.einsum("nmk,mk->nm", rel, e) / np.where(ll > 0, ll, 1.0), 0.0)
    t = np.clip(t, 0.0, 1.0)
    q = a[None] + t[..., None] * e[None]
    return np.linalg.norm(p[:, None, :] - q, axis=2), t


@njit(cache=True, inline="always")
def _smoothstep(e0, e1, x):
    t = min(max((x - e0) / (e1 - e0), 0.0), 1.0)
    return t * t * (3.0 - 2.0 * t)


@njit(cache=True, inline="always", fastmath=_FM)
def _dots(x, y, fp, cell, salt, density, cache, slot):
    """Aggregate speckle: at most one disc per lattice cell of size ``cell`` (m).

    Returns (coverage, brightness in [0,1]). The disc radius is 0.15-0.35 cell and its centre keeps
    it inside its cell, so no neighbour lookup is needed. Faded out when the cell is under 2 fp.
    """
    fade = cell / fp - 1.0 if fp > 0.0 else 1.0
    if fade <= 0.0:
        return 0.0, 0.5
    fade = min(fade, 1.0)
    gx = x / cell
    gy = y / cell
    fx = math.floor(gx)
    fy = math.floor(gy)
    if cache[slot, 0] != fx or cache[slot, 1] != fy:
        cache[slot, 0] = fx
        cache[slot, 1] = fy
        cache[slot, 2] = float(np.int64(_hash(np.int64(fx), np.int64(fy), salt) >> np.uint64(24)))
    h = np.int64(cache[slot, 2])  # 40 well-mixed bits, exact in a float64
    if float(h & 255) * (1.0 / 256.0) >= density:
        return 0.0, 0.5
    r = 0.15 + 0.2 * float((h >> 8) & 255) * (1.0 / 256.0)
    cx = fx + r + (1.0 - 2.0 * r) * float((h >> 16) & 255) * (1.0 / 256.0)
    cy = fy + r + (1.0 - 2.0 * r) * float((h >> 24) & 255) * (1.0 / 256.0)
    b = float((h >> 32) & 255) * (1.0 / 256.0)
    dx = gx - cx
    dy = gy - cy
    d = math.sqrt(dx * dx + dy * dy) * cell
    cov = box_coverage(d, r * cell, fp)
    return cov * fade, b


# ----------------------------------------------------------------------------------------------
# Lining albedo
# ----------------------------------------------------------------------------------------------

# Layout of the packed texture parameters (see texture.LiningTexture.pack)
T_SALT, T_BASE_LINING, T_BASE_FLOOR, T_LARGE_AMP, T_FINE_AMP, T_DOT_AMP = 0, 1, 2, 3, 4, 5
T_JOINT_SPACING, T_JOINT_OFFSET, T_JOINT_HALF_W, T_JOINT_DARK = 6, 7, 8, 9
T_STAIN_AMP, T_EFFL_AMP, T_LINING_END, T_CATENARY_ALBEDO, T_MARGIN_ALBEDO = 10, 11, 12, 13, 14
T_PORE_DENSITY, T_PORE_DARK = 15, 16
T_SIZE = 17


@njit(cache=True, fastmath=_FM)
def albedo_px(s, u, fp, region, tex, joint_u, cache):
    """Diffuse albedo in [0, 1] of the lining or floor at surface coordinates (s, u) (m)."""
    salt = np.uint64(np.int64(tex[T_SALT]))
    floor = region == REGION_FLOOR
    base = tex[T_BASE_FLOOR] if floor else tex[T_BASE_LINING]
    # large-scale unevenness of the casting, 2 m and 0.45 m (lacunarity 4.5)
    large = _fbm_c(s, u, fp, salt, 2.0, 2, 4.5, 0.6, cache, 0)
    # fine texture of the cement paste, 45 mm .. 2 mm (lacunarity 2.8, nearly flat spectrum so that
    # the 2-6 mm scales carry contrast at the paper's 1-2 mm GSD; the pores below add the blobs)
    fine = _fbm_c(s, u, fp, salt + np.uint64(101), 0.045, 4, 2.8, 0.85, cache, 2)
    a = base * (1.0 + tex[T_LARGE_AMP] * (large - 0.5) * 2.0) * (1.0 + tex[T_FINE_AMP] * (fine - 0.5) * 2.0)
    # aggregate speckle: discs in 5 mm cells, darker or lighter than the paste
    cov, b = _dots(s, u, fp, 0.005, salt + np.uint64(202), 0.5, cache, 7)
    if cov > 0.0:
        a += cov * tex[T_DOT_AMP] * (b - 0.5) * base * 2.0
    # air voids ("bug holes", 2-8 mm): dark pores in 12 mm cells, the blobs SIFT keys on
    cov, b = _dots(s, u, fp, 0.012, salt + np.uint64(606), tex[T_PORE_DENSITY], cache, 8)
    if cov > 0.0:
        a *= 1.0 - cov * tex[T_PORE_DARK] * (0.5 + 0.5 * b)
    # stains (dark) and efflorescence (white deposits) from one slow noise: its high and low tails
    st = _vn_c(s * (1.0 / 3.1) + 11.3, u * (1.0 / 2.3) + 7.7, salt + np.uint64(404), cache, 9)
    stain = _smoothstep(0.62, 0.85, st)
    if stain > 0.0:
        a *= 1.0 - tex[T_STAIN_AMP] * stain * (0.6 + 0.4 * fine)
    if not floor:
        effl = _smoothstep(0.25, 0.1, st)
        if effl > 0.0:
            a += (0.85 - a) * tex[T_EFFL_AMP] * effl * fine
        # joints: transverse formwork joints every T_JOINT_SPACING in s, longitudinal ones at joint_u
        if u <= tex[T_LINING_END]:
            sp = tex[T_JOINT_SPACING]
            q = (s - tex[T_JOINT_OFFSET]) / sp
            d = (q - math.floor(q + 0.5)) * sp
            hw = tex[T_JOINT_HALF_W]
            reach = hw + 0.5 * fp
            cj = box_coverage(d, hw, fp) if abs(d) < reach else 0.0
            for k in range(joint_u.shape[0]):
                dj = u - joint_u[k]
                if abs(dj) < reach:
                    cj = max(cj, box_coverage(dj, hw, fp))
            if cj > 0.0:
                a *= 1.0 - tex[T_JOINT_DARK] * cj
    return min(max(a, 0.0), 1.0)


@njit(cache=True, parallel=True, fastmath=_FM)
def albedo_many(s, u, fp, region, tex, joint_u):
    n = s.shape[0]
    out = np.empty(n, np.float32)
    nchunk = (n + 4095) // 4096
    for c in prange(nchunk):
        cache = np.full((N_CACHE, 6), np.nan)
        for i in range(c * 4096, min(n, (c + 1) * 4096)):
            out[i] = albedo_px(s[i], u[i], fp[i], region[i], tex, joint_u, cache)
    return out


# ----------------------------------------------------------------------------------------------
# Defects: strokes (cracks, tape) and water inlets, binned on a coarse (s, u) grid
# ----------------------------------------------------------------------------------------------

# grid = (s0, u0, cell, ns, nu) as float64[5]; items of cell c are cell_items[cell_start[c]:cell_start[c+1]]
KIND_CRACK, KIND_TAPE = 0, 1
# inlet parameter columns (see defects.DefectSet.packed)
I_S, I_U, I_AS, I_AU, I_WET, I_DOWN, I_SLEN, I_SW, I_DT, I_PH0 = 0, 1, 2, 3, 4, 5, 6, 7, 8, 9
I_NHARM = 4  # edge harmonics k = 2..5: amplitude columns I_PH0 .. +3, phase columns +4 .. +7
I_MEANDER_A, I_MEANDER_WL, I_MEANDER_PH = 18, 19, 20
I_SIZE = 21


@njit(cache=True, inline="always")
def _cell_of(s, u, grid):
    cs = np.int64(math.floor((s - grid[0]) / grid[2]))
    cu = np.int64(math.floor((u - grid[1]) / grid[2]))
    ns = np.int64(grid[3])
    nu = np.int64(grid[4])
    if cs < 0 or cu < 0 or cs >= ns or cu >= nu:
        return -1
    return cs * nu + cu


@njit(cache=True, fastmath=_FM)
def strokes_px(s, u, fp, grid, cell_start, cell_items, seg, seg_hw, seg_kind):
    """Coverage of cracks (core, halo) and of tape marks at (s, u) for footprint fp.

    seg (n,4): s0,u0,s1,u1 (m); seg_hw (n,2): half-widths at both ends (m); seg_kind (n,).
    Returns (crack_core, crack_halo, tape) coverages in [0, 1] (max over segments).
    """
    c = _cell_of(s, u, grid)
    core = 0.0
    halo = 0.0
    tape = 0.0
    if c < 0:
        return core, halo, tape
    for j in range(cell_start[c], cell_start[c + 1]):
        i = cell_items[j]
        # reject by bounding box first (most segments of a cell are far from the pixel)
        reach = 3.0 * max(seg_hw[i, 0], seg_hw[i, 1]) + fp
        if (s < min(seg[i, 0], seg[i, 2]) - reach or s > max(seg[i, 0], seg[i, 2]) + reach
                or u < min(seg[i, 1], seg[i, 3]) - reach or u > max(seg[i, 1], seg[i, 3]) + reach):
            continue
        d, t = seg_distance(s, u, seg[i, 0], seg[i, 1], seg[i, 2], seg[i, 3])
        hw = seg_hw[i, 0] + t * (seg_hw[i, 1] - seg_hw[i, 0])
        if seg_kind[i] == KIND_CRACK:
            # the soft edge: a halo three times as wide (spalled, dirty lips of the crack)
            if d > 3.0 * hw + fp:
                continue
            core = max(core, box_coverage(d, hw, fp))
            halo = max(halo, box_coverage(d, 3.0 * hw, fp))
        else:
            if d > hw + fp:
                continue
            tape = max(tape, box_coverage(d, hw, fp))
    return core, halo, tape


@njit(cache=True, fastmath=_FM)
def inlet_rho(ds, du, p):
    """Normalised radius of (ds, du) relative to the inlet's irregular elliptical edge (1 = edge)."""
    rs = ds / p[I_AS]
    ru = du / p[I_AU]
    r = math.sqrt(rs * rs + ru * ru)
    th = math.atan2(ru, rs)
    edge = 1.0
    for k in range(I_NHARM):
        edge += p[I_PH0 + k] * math.cos((k + 2) * th + p[I_PH0 + I_NHARM + k])
    return r / edge


@njit(cache=True, fastmath=_FM)
def inlets_px(s, u, grid, cell_start, cell_items, inl):
    """Wetness in [0,1], efflorescence rim in [0,1] and temperature offset (K) at (s, u)."""
    c = _cell_of(s, u, grid)
    wet = 0.0
    rim = 0.0
    dT = 0.0
    if c < 0:
        return wet, rim, dT
    for j in range(cell_start[c], cell_start[c + 1]):
        p = inl[cell_items[j]]
        ds = s - p[I_S]
        du = u - p[I_U]
        rho = inlet_rho(ds, du, p)
        w = p[I_WET] * (1.0 - _smoothstep(0.85, 1.05, rho))
        if rho < 1.6:
            rim = max(rim, 1.0 - abs(rho - 1.06) / 0.07 if abs(rho - 1.06) < 0.07 else 0.0)
        # cold core with a Gaussian falloff: exp(-rho^2 / (2 * 0.6^2)), 0.25 x offset at the edge
        t_off = p[I_DT] * math.exp(-1.3888888888888888 * rho * rho)  # 0.5 / 0.6^2
        # the streak runs "down" the lining (towards the base of the nearer wall)
        along = du * p[I_DOWN]
        if 0.0 < along < p[I_SLEN]:
            f = along / p[I_SLEN]
            mid = p[I_MEANDER_A] * math.sin(2.0 * math.pi * along / p[I_MEANDER_WL] + p[I_MEANDER_PH])
            width = p[I_SW] * (1.0 - 0.6 * f)
            x = (ds - mid * min(1.0, along / p[I_AU])) / width
            if abs(x) < 3.0:
                g = math.exp(-0.5 * x * x) * (1.0 - f) ** 0.7 * _smoothstep(0.0, 0.6 * p[I_AU], along)
                w = max(w, p[I_WET] * g)
                t_off = min(t_off, p[I_DT] * 0.4 * g) if p[I_DT] < 0 else max(t_off, p[I_DT] * 0.4 * g)
        wet = max(wet, w)
        dT = min(dT, t_off) if p[I_DT] < 0 else max(dT, t_off)
    return wet, rim, dT


# ----------------------------------------------------------------------------------------------
# AprilTags on the floor
# ----------------------------------------------------------------------------------------------


@njit(cache=True, fastmath=_FM)
def tag_px(px, py, pz, s, fp, tag_s, tag_centre, tag_x, tag_y, tag_half, tag_bits, margin_cells):
    """Tag texture at map point p (chainage s, NaN if unknown): (inside, value). ``inside`` is 0
    outside, 1 on the marker, 2 on its white margin. tag_bits (n, c, c) uint8 is the marker image
    (row 0 at +x, column 0 at +y, i.e. corners TL, TR, BR, BL of :meth:`Tunnel.tag_poses`). Cells
    are box-filtered. Tags are sorted by chainage; with s known only the two nearest are tested."""
    n = tag_s.shape[0]
    if n == 0:
        return 0, 0.0
    k0 = 0
    k1 = n
    if s == s:  # not NaN
        j = np.searchsorted(tag_s, s)
        k0 = max(j - 1, 0)
        k1 = min(j + 1, n)
    for k in range(k0, k1):
        qx = px - tag_centre[k, 0]
        qy = py - tag_centre[k, 1]
        qz = pz - tag_centre[k, 2]
        lx = qx * tag_x[k, 0] + qy * tag_x[k, 1] + qz * tag_x[k, 2]
        ly = qx * tag_y[k, 0] + qy * tag_y[k, 1] + qz * tag_y[k, 2]
        h = tag_half[k]
        nc = tag_bits.shape[1]
        cell = 2.0 * h / nc
        m = margin_cells * cell
        if abs(lx) > h + m or abs(ly) > h + m:
            continue
        if abs(lx) > h or abs(ly) > h:
            return 2, 1.0
        # continuous cell coordinates: row from +x edge, column from +y edge
        r = (h - lx) / cell
        c = (h - ly) / cell
        f = fp / cell
        r0 = np.int64(math.floor(r - 0.5))
        c0 = np.int64(math.floor(c - 0.5))
        fr = r - 0.5 - r0
        fc = c - 0.5 - c0
        # linear ramp of width fp across each cell edge = box filter of a step edge
        wr = min(max(0.5 + (fr - 0.5) / max(f, 1e-9), 0.0), 1.0) if f < 1.0 else fr
        wc = min(max(0.5 + (fc - 0.5) / max(f, 1e-9), 0.0), 1.0) if f < 1.0 else fc
        v = 0.0
        for dr in range(2):
            for dc in range(2):
                rr = min(max(r0 + dr, 0), nc - 1)
                cc = min(max(c0 + dc, 0), nc - 1)
                w = (wr if dr else 1.0 - wr) * (wc if dc else 1.0 - wc)
                v += w * (tag_bits[k, rr, cc] / 255.0)
        return 1, v
    return 0, 0.0


# ----------------------------------------------------------------------------------------------
# Thermal field
# ----------------------------------------------------------------------------------------------


@njit(cache=True, fastmath=_FM)
def temperature_px(s, u, region, th, grid, cell_start, cell_items, inl, cache):
    """Lining temperature (K): th = (mean_K, amp_s_K, wl_s_m, amp_u_K, u_crown, floor_offset_K,
    catenary_K, salt). Smooth variation along s (value noise of wavelength wl_s), a gradient up the
    ring (warmer towards the crown: warm air rises), plus the inlet anomalies."""
    if region == REGION_CATENARY:
        return th[6]
    salt = np.uint64(np.int64(th[7]))
    ts = (_fbm_c(s, 0.0, 0.0, salt, th[2], 3, 2.0, 0.5, cache, 10) - 0.5) * 2.0
    tu = (_fbm_c(s + 17.0, u, 0.0, salt + np.uint64(7), 4.0, 2, 2.0, 0.5, cache, 13) - 0.5) * 2.0
    if region == REGION_FLOOR or region == REGION_TAG:
        ring = th[5]
    else:
        ring = th[3] * (1.0 - abs(u - th[4]) / max(th[4], 1e-9))  # +amp at the crown, -0 at the bases
    t = th[0] + th[1] * ts + 0.3 * th[1] * tu + ring
    if region != REGION_TAG:
        wet, rim, dT = inlets_px(s, u, grid, cell_start, cell_items, inl)
        t += dT
    return t


# ----------------------------------------------------------------------------------------------
# Ray casting: Open3D on a coarse grid of pixels, exact ray-triangle tests per pixel
# ----------------------------------------------------------------------------------------------


@njit(cache=True, inline="always")
def _ray_dir(x, y, fx, fy, cx, cy, R):
    dx = (x - cx) / fx
    dy = (y - cy) / fy
    n = math.sqrt(dx * dx + dy * dy + 1.0)
    dx /= n
    dy /= n
    dz = 1.0 / n
    return (R[0, 0] * dx + R[0, 1] * dy + R[0, 2] * dz,
            R[1, 0] * dx + R[1, 1] * dy + R[1, 2] * dz,
            R[2, 0] * dx + R[2, 1] * dy + R[2, 2] * dz, dz)


@njit(cache=True, inline="always")
def _ray_tri(ox, oy, oz, dx, dy, dz, verts, tris, k):
    """Moller-Trumbore; returns (t, b1, b2) with t = inf if the ray misses triangle k."""
    i0 = tris[k, 0]
    i1 = tris[k, 1]
    i2 = tris[k, 2]
    e1x = verts[i1, 0] - verts[i0, 0]
    e1y = verts[i1, 1] - verts[i0, 1]
    e1z = verts[i1, 2] - verts[i0, 2]
    e2x = verts[i2, 0] - verts[i0, 0]
    e2y = verts[i2, 1] - verts[i0, 1]
    e2z = verts[i2, 2] - verts[i0, 2]
    px = dy * e2z - dz * e2y
    py = dz * e2x - dx * e2z
    pz = dx * e2y - dy * e2x
    det = e1x * px + e1y * py + e1z * pz
    if abs(det) < 1e-15:
        return np.inf, 0.0, 0.0
    inv = 1.0 / det
    tx = ox - verts[i0, 0]
    ty = oy - verts[i0, 1]
    tz = oz - verts[i0, 2]
    b1 = (tx * px + ty * py + tz * pz) * inv
    eps = 1e-9
    if b1 < -eps or b1 > 1.0 + eps:
        return np.inf, 0.0, 0.0
    qx = ty * e1z - tz * e1y
    qy = tz * e1x - tx * e1z
    qz = tx * e1y - ty * e1x
    b2 = (dx * qx + dy * qy + dz * qz) * inv
    if b2 < -eps or b1 + b2 > 1.0 + eps:
        return np.inf, 0.0, 0.0
    t = (e2x * qx + e2y * qy + e2z * qz) * inv
    if t <= 1e-6:
        return np.inf, 0.0, 0.0
    return t, b1, b2


@njit(cache=True, parallel=True)
def cast_hybrid(y0, h, w, fx, fy, cx, cy, R, o, node_x, node_y, node_prim, stride,
                verts, tris, tri_region, tri_normal, vertex_su, tri_adj,
                out_t, out_s, out_u, out_reg, out_n, out_ok):
    """Hits for pixel rows [y0, y0+h) of a w-wide image, from the triangles the 4 surrounding
    coarse-grid rays hit (``node_prim`` (ny, nx), -1 for a miss; node_x/node_y the node pixel
    coordinates, every ``stride`` px). A pixel is resolved (out_ok = 1) when one of those
    candidate triangles contains its ray's hit (nearest such); failing that, their edge neighbours
    (``tri_adj`` (T, 3), -1 on open edges) are tried. Cells with a missing corner or a
    corner on the catenary or a tag (thin or raised objects that could hide in between) are left
    to the caller (out_ok = 0), as are pixels no candidate contains (an edge between triangles
    that no corner saw). Outputs are (h*w,) arrays, normals (h*w, 3) face the camera."""
    ny = node_y.shape[0]
    nx = node_x.shape[0]
    ox = o[0]
    oy = o[1]
    oz = o[2]
    for r in prange(h):
        y = y0 + r
        cyi = min(y // stride, ny - 2)
        for x in range(w):
            idx = r * w + x
            out_ok[idx] = 0
            if nx < 2 or ny < 2:
                continue
            cxi = min(x // stride, nx - 2)
            c0 = node_prim[cyi, cxi]
            c1 = node_prim[cyi, cxi + 1]
            c2 = node_prim[cyi + 1, cxi]
            c3 = node_prim[cyi + 1, cxi + 1]
            if c0 < 0 or c1 < 0 or c2 < 0 or c3 < 0:
                continue
            bad = False
            for c in (c0, c1, c2, c3):
                rg = tri_region[c]
                if rg == REGION_CATENARY or rg == REGION_TAG:
                    bad = True
            if bad:
                continue
            dx, dy, dz, _ = _ray_dir(x, y, fx, fy, cx, cy, R)
            best = np.inf
            bk = -1
            bb1 = 0.0
            bb2 = 0.0
            for j in range(4):
                c = c0 if j == 0 else (c1 if j == 1 else (c2 if j == 2 else c3))
                if (j >= 1 and c == c0) or (j >= 2 and c == c1) or (j == 3 and c == c2):
                    continue
                t, b1, b2 = _ray_tri(ox, oy, oz, dx, dy, dz, verts, tris, c)
                if t < best:
                    best = t
                    bk = c
                    bb1 = b1
                    bb2 = b2
            if bk < 0:
                # the hit lies on a triangle between the corners' ones (far, grazing surfaces)
                for j in range(4):
                    c = c0 if j == 0 else (c1 if j == 1 else (c2 if j == 2 else c3))
                    if (j >= 1 and c == c0) or (j >= 2 and c == c1) or (j == 3 and c == c2):
                        continue
                    for e in range(3):
                        nb = tri_adj[c, e]
                        if nb < 0 or nb == c0 or nb == c1 or nb == c2 or nb == c3:
                            continue
                        t, b1, b2 = _ray_tri(ox, oy, oz, dx, dy, dz, verts, tris, nb)
                        if t < best:
                            best = t
                            bk = nb
                            bb1 = b1
                            bb2 = b2
            if bk < 0:
                continue
            w0 = 1.0 - bb1 - bb2
            i0 = tris[bk, 0]
            i1 = tris[bk, 1]
            i2 = tris[bk, 2]
            out_t[idx] = best
            out_s[idx] = w0 * vertex_su[i0, 0] + bb1 * vertex_su[i1, 0] + bb2 * vertex_su[i2, 0]
            out_u[idx] = w0 * vertex_su[i0, 1] + bb1 * vertex_su[i1, 1] + bb2 * vertex_su[i2, 1]
            out_reg[idx] = tri_region[bk]
            nxv = tri_normal[bk, 0]
            nyv = tri_normal[bk, 1]
            nzv = tri_normal[bk, 2]
            if nxv * dx + nyv * dy + nzv * dz > 0:
                nxv = -nxv
                nyv = -nyv
                nzv = -nzv
            out_n[idx, 0] = nxv
            out_n[idx, 1] = nyv
            out_n[idx, 2] = nzv
            out_ok[idx] = 1


@njit(cache=True, parallel=True)
def fill_from_o3d(sel, t_hit, prim, uv, d, tris, tri_region, tri_normal, vertex_su,
                  out_t, out_s, out_u, out_reg, out_n):
    """Write Open3D answers for the pixels ``sel`` (what :meth:`Tunnel.cast` computes, per pixel)."""
    for j in prange(sel.shape[0]):
        idx = sel[j]
        t = t_hit[j]
        if not np.isfinite(t):
            out_t[idx] = np.inf
            out_reg[idx] = -1
            out_s[idx] = np.nan
            out_u[idx] = np.nan
            continue
        k = prim[j]
        out_t[idx] = t
        out_reg[idx] = tri_region[k]
        b1 = uv[j, 0]
        b2 = uv[j, 1]
        w0 = 1.0 - b1 - b2
        i0 = tris[k, 0]
        i1 = tris[k, 1]
        i2 = tris[k, 2]
        out_s[idx] = w0 * vertex_su[i0, 0] + b1 * vertex_su[i1, 0] + b2 * vertex_su[i2, 0]
        out_u[idx] = w0 * vertex_su[i0, 1] + b1 * vertex_su[i1, 1] + b2 * vertex_su[i2, 1]
        nxv = tri_normal[k, 0]
        nyv = tri_normal[k, 1]
        nzv = tri_normal[k, 2]
        if nxv * d[j, 0] + nyv * d[j, 1] + nzv * d[j, 2] > 0:
            nxv = -nxv
            nyv = -nyv
            nzv = -nzv
        out_n[idx, 0] = nxv
        out_n[idx, 1] = nyv
        out_n[idx, 2] = nzv


# ----------------------------------------------------------------------------------------------
# Shading
# ----------------------------------------------------------------------------------------------

# visual shading parameters (render.py packs them): LED ring radius, beam exponent, ambient, and
# the calibration constant electrons per unit (albedo * irradiance)
V_LED_R, V_LED_M, V_AMBIENT, V_CAL, V_VIGNETTE = 0, 1, 2, 3, 4


@njit(cache=True, parallel=True, fastmath=_FM)
def shade_visual(y0, h, w, fx, fy, cx, cy, R, o, t_arr, s_arr, u_arr, reg_arr, n_arr, vis, tex, joint_u,
                 grid, cs_seg, ci_seg, seg, seg_hw, seg_kind, cs_inl, ci_inl, inl,
                 tag_s, tag_centre, tag_x, tag_y, tag_half, tag_bits, margin_cells, out):
    """Photo-electrons (before noise) per pixel for rows [y0, y0+h): albedo x LED irradiance."""
    f_px = math.sqrt(fx * fy)
    led_r = vis[V_LED_R]
    m = vis[V_LED_M]
    for r in prange(h):
        y = y0 + r
        cache = np.full((N_CACHE, 6), np.nan)
        for x in range(w):
            idx = r * w + x
            t = t_arr[idx]
            rg = reg_arr[idx]
            if not (t < np.inf) or rg < 0:
                out[idx] = 0.0
                continue
            dx, dy, dz, cos_a = _ray_dir(x, y, fx, fy, cx, cy, R)
            nx_ = n_arr[idx, 0]
            ny_ = n_arr[idx, 1]
            nz_ = n_arr[idx, 2]
            cos_i = -(nx_ * dx + ny_ * dy + nz_ * dz)
            cos_i = max(cos_i, 1e-3)
            # pixel footprint: t / f_px is the fronto-parallel GSD of Equation 1 on the optical axis;
            # off axis a pixel subtends cos^2 (radial) x cos (tangential); oblique incidence
            # stretches one axis by 1/cos_i. Geometric mean of the two axes.
            fp = t * cos_a * math.sqrt(cos_a) / (f_px * math.sqrt(max(cos_i, 0.05)))
            px = o[0] + t * dx
            py = o[1] + t * dy
            pz = o[2] + t * dz
            if rg == REGION_CATENARY:
                a = tex[T_CATENARY_ALBEDO]
            elif rg == REGION_TAG:
                inside, v = tag_px(px, py, pz, np.nan, fp, tag_s, tag_centre, tag_x, tag_y, tag_half, tag_bits,
                                   margin_cells)
                a = 0.04 + 0.86 * v if inside == 1 else tex[T_MARGIN_ALBEDO]
            else:
                s = s_arr[idx]
                u = u_arr[idx]
                a = albedo_px(s, u, fp, rg, tex, joint_u, cache)
                if rg == REGION_FLOOR and tag_s.shape[0] > 0:
                    inside, v = tag_px(px, py, pz, s, fp, tag_s, tag_centre, tag_x, tag_y, tag_half, tag_bits,
                                       margin_cells)
                    if inside == 1:
                        a = 0.04 + 0.86 * v
                    elif inside == 2:
                        a = tex[T_MARGIN_ALBEDO]
                c = _cell_of(s, u, grid)
                if c >= 0 and cs_inl[c] != cs_inl[c + 1]:  # most cells hold no inlet: skip the call
                    wet, rim, dT = inlets_px(s, u, grid, cs_inl, ci_inl, inl)
                    if wet > 0.0:
                        a *= 1.0 - wet
                    if rim > 0.0:
                        a += (0.8 - a) * 0.2 * rim
                if c >= 0 and cs_seg[c] != cs_seg[c + 1]:
                    core, halo, tape = strokes_px(s, u, fp, grid, cs_seg, ci_seg, seg, seg_hw, seg_kind)
                    if tape > 0.0:
                        a += (0.92 - a) * tape
                    if halo > 0.0 or core > 0.0:
                        a *= 1.0 - max(0.88 * core, 0.22 * halo)
            # 4 LEDs around the lens at +-led_r on the optical x and y axes, beams along the optical
            # axis with a cos^m profile; irradiance cos(incidence) / d^2 each. Beyond 10 ring radii
            # the ring acts as one source at the lens (relative error O((led_r / t)^2) < 1 %), whose
            # incidence and beam angles are those of the pixel ray: no extra square roots.
            if t > 10.0 * led_r:
                e = 4.0 * cos_i * (cos_a if m == 1.0 else cos_a ** m) / (t * t)
            else:
                e = 0.0
                zx = R[0, 2]
                zy = R[1, 2]
                zz = R[2, 2]
                for k in range(4):
                    ax = led_r if k == 0 else (-led_r if k == 1 else 0.0)
                    ay = led_r if k == 2 else (-led_r if k == 3 else 0.0)
                    lx = px - (o[0] + R[0, 0] * ax + R[0, 1] * ay)
                    ly = py - (o[1] + R[1, 0] * ax + R[1, 1] * ay)
                    lz = pz - (o[2] + R[2, 0] * ax + R[2, 1] * ay)
                    d2 = lx * lx + ly * ly + lz * lz
                    dd = math.sqrt(d2)
                    ci = -(nx_ * lx + ny_ * ly + nz_ * lz) / dd
                    cb = (zx * lx + zy * ly + zz * lz) / dd
                    if ci > 0.0 and cb > 0.0:
                        # pow() is ~20 ns: avoid it for the Lambertian default m = 1
                        e += ci * (cb if m == 1.0 else cb ** m) / d2
            val = a * (0.25 * e + vis[V_AMBIENT]) * vis[V_CAL]
            if vis[V_VIGNETTE] > 0.0:
                c2 = cos_a * cos_a
                val *= c2 * c2
            out[idx] = val


@njit(cache=True, parallel=True, fastmath=_FM)
def shade_thermal(t_arr, s_arr, u_arr, reg_arr, th, grid, cs_inl, ci_inl, inl, out):
    """Temperature (K) per pixel, 0 where the ray escapes."""
    n = t_arr.shape[0]
    nchunk = (n + 4095) // 4096
    for c in prange(nchunk):
        cache = np.full((N_CACHE, 6), np.nan)
        for i in range(c * 4096, min(n, (c + 1) * 4096)):
            rg = reg_arr[i]
            if not (t_arr[i] < np.inf) or rg < 0:
                out[i] = 0.0
                continue
            s = s_arr[i]
            u = u_arr[i]
            if rg == REGION_TAG:
                u = th[8]  # thin plates on the floor: the floor's temperature at their chainage
            out[i] = temperature_px(s, u, rg, th, grid, cs_inl, ci_inl, inl, cache)


@njit(cache=True, parallel=True, fastmath=_FM)
def finish_visual(sig, noise, gain, read_var, dn_per_e, out):
    """Gain, shot + read noise (Gaussian approximation of Poisson: sigma^2 = signal + read^2) and
    8-bit quantisation: out = clip(rint((g*sig + n*sqrt(g*sig + read^2)) * dn_per_e), 0, 255).
    ``noise`` may be empty (noiseless); rays that escape stay 0 before noise, like a dark pixel."""
    has_noise = noise.shape[0] == sig.shape[0]
    for i in prange(sig.shape[0]):
        e = sig[i] * gain
        if has_noise:
            e += noise[i] * math.sqrt(max(e, 0.0) + read_var)
        v = math.floor(e * dn_per_e + 0.5)
        out[i] = np.uint8(min(max(v, 0.0), 255.0))


def finish_visual_ref(sig, noise, gain, read_var, dn_per_e):
    e = sig.astype(np.float64) * gain
    if noise.shape[0] == sig.shape[0]:
        e = e + noise * np.sqrt(np.maximum(e, 0.0) + read_var)
    return np.clip(np.floor(e * dn_per_e + 0.5), 0, 255).astype(np.uint8)


@njit(cache=True, parallel=True)
def pixel_dirs(sel, w, y0, fx, fy, cx, cy, R, out):
    """Unit map-frame ray directions (n, 3) of the pixels ``sel`` (flat indices of rows from y0)."""
    for j in prange(sel.shape[0]):
        x = sel[j] % w
        y = y0 + sel[j] // w
        dx, dy, dz, _ = _ray_dir(x, y, fx, fy, cx, cy, R)
        out[j, 0] = dx
        out[j, 1] = dy
        out[j, 2] = dz


@njit(cache=True, parallel=True)
def grid_dirs(node_x, node_y, fx, fy, cx, cy, R, out):
    """Unit map-frame ray directions (ny * nx, 3) of the coarse grid nodes, row-major."""
    nx = node_x.shape[0]
    for j in prange(node_y.shape[0]):
        for i in range(nx):
            dx, dy, dz, _ = _ray_dir(node_x[i], node_y[j], fx, fy, cx, cy, R)
            out[j * nx + i, 0] = dx
            out[j * nx + i, 1] = dy
            out[j * nx + i, 2] = dz


# ---------------------------------------------------------------------------------------------------
# Odometry drift (sim/sensors.py DriftingOdometry): one call per control tick
# ---------------------------------------------------------------------------------------------------


@njit(cache=True)
def drift_update_kernel(last_true, est, dyaw, p_true, normals, scale, z_rate, sig_p, sig_yaw, out_est, out_dyaw):
    """Integrate true increments into the drifting estimate.

    last_true (3,), est (3,): previous true and estimated positions (updated in place); dyaw: yaw error;
    p_true (N, 3) consecutive true positions; normals (N, 4) standard normal draws (yaw, x, y, z);
    writes out_est (N, 3) and out_dyaw (N,); returns the new yaw error.
    """
    for i in range(p_true.shape[0]):
        dx = p_true[i, 0] - last_true[0]
        dy = p_true[i, 1] - last_true[1]
        dz = p_true[i, 2] - last_true[2]
        dist = np.sqrt(dx * dx + dy * dy + dz * dz)
        sq = np.sqrt(dist)
        dyaw += normals[i, 0] * sig_yaw * sq
        c, s = np.cos(dyaw), np.sin(dyaw)
        est[0] += scale * (c * dx - s * dy) + normals[i, 1] * sig_p * sq
        est[1] += scale * (s * dx + c * dy) + normals[i, 2] * sig_p * sq
        est[2] += scale * dz + normals[i, 3] * sig_p * sq + z_rate * dist
        out_est[i, 0], out_est[i, 1], out_est[i, 2] = est[0], est[1], est[2]
        out_dyaw[i] = dyaw
        last_true[0], last_true[1], last_true[2] = p_true[i, 0], p_true[i, 1], p_true[i, 2]
    return dyaw


def drift_update_ref(last_true, est, dyaw, p_true, normals, scale, z_rate, sig_p, sig_yaw):
    """Plain-numpy reference of :func:`drift_update_kernel` (returns est (N,3), dyaws (N,))."""
    prev = np.vstack([last_true, p_true[:-1]])
    dp = p_true - prev
    dist = np.linalg.norm(dp, axis=1)
    sq = np.sqrt(dist)
    dyaws = dyaw + np.cumsum(normals[:, 0] * sig_yaw * sq)
    c, s = np.cos(dyaws), np.sin(dyaws)
    dp_rot = np.column_stack([c * dp[:, 0] - s * dp[:, 1], s * dp[:, 0] + c * dp[:, 1], dp[:, 2]])
    dp_est = scale * dp_rot + normals[:, 1:] * (sig_p * sq)[:, None]
    dp_est[:, 2] += z_rate * dist
    return est + np.cumsum(dp_est, axis=0), dyaws
